//! A derivative checker: compares a model's exact derivatives with central finite differences.
//!
//! For every point and every block it reports the worst entry-wise error
//! `|exact − fd| / max(1, |exact|)` (relative for entries above one, absolute below), with
//! `fd = (f(z + h e_j) − f(z − h e_j)) / 2h`, `h = 1e-6 · max(1, |z_j|)`. Gradients are
//! differenced from values, Hessians from the exact gradients (so a wrong Hessian cannot hide
//! behind a wrong gradient: both are checked). Gauss-Newton Hessians are approximations by
//! design and are not compared (see [`SwitchedSystem::cost_hessian_is_exact`]).

use crate::problem::{
    CostQuadratic, FlowLinear, InequalityLq, Mode, ModelError, StateEqualityLq,
    StateInputEqualityLq, SwitchedSystem, TerminalQuadratic,
};
use nalgebra::{DVector, SVector};

/// Where to check: a mode, a time, a state and an input.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalPoint<const NX: usize, const NU: usize> {
    /// Active mode.
    pub mode: Mode,
    /// Time.
    pub t: f64,
    /// State.
    pub x: SVector<f64, NX>,
    /// Input.
    pub u: SVector<f64, NU>,
}

/// Worst error per block over all points checked (see module docs for the error measure).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DerivativeReport {
    /// Points checked.
    pub points: usize,
    /// Real parts of the derivative evaluations against the plain `f64` evaluations.
    pub values: f64,
    /// `A = ∂f/∂x`.
    pub a: f64,
    /// `B = ∂f/∂u`.
    pub b: f64,
    /// `C = ∂g₁/∂x`.
    pub c: f64,
    /// `D = ∂g₁/∂u`.
    pub d: f64,
    /// `F = ∂g₂/∂x`.
    pub f: f64,
    /// `∂h/∂x` of the inequalities.
    pub ineq_x: f64,
    /// `∂h/∂u` of the inequalities.
    pub ineq_u: f64,
    /// Running cost gradient `[𝐪; 𝐫]`.
    pub cost_gradient: f64,
    /// Running cost Hessian `[Q P; Pᵀ R]` (0 when not compared).
    pub cost_hessian: f64,
    /// Terminal cost gradient.
    pub terminal_gradient: f64,
    /// Terminal cost Hessian (0 when not compared).
    pub terminal_hessian: f64,
    /// Hessian of the costate-weighted flow `λᵀf` (0 when the model does not provide it),
    /// against differences of `[A B]ᵀλ`, with `λ_i = 1 + i/NX`.
    pub flow_costate_hessian: f64,
}

impl DerivativeReport {
    /// `(block name, worst error)` for every block.
    pub fn blocks(&self) -> [(&'static str, f64); 13] {
        [
            ("values", self.values),
            ("A", self.a),
            ("B", self.b),
            ("C", self.c),
            ("D", self.d),
            ("F", self.f),
            ("inequality_x", self.ineq_x),
            ("inequality_u", self.ineq_u),
            ("cost_gradient", self.cost_gradient),
            ("cost_hessian", self.cost_hessian),
            ("terminal_gradient", self.terminal_gradient),
            ("terminal_hessian", self.terminal_hessian),
            ("flow_costate_hessian", self.flow_costate_hessian),
        ]
    }

    /// The worst error of any block.
    pub fn worst(&self) -> f64 {
        self.blocks().iter().map(|b| b.1).fold(0.0, f64::max)
    }
}

impl std::fmt::Display for DerivativeReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "derivative check over {} points:", self.points)?;
        for (name, e) in self.blocks() {
            write!(f, " {name} {e:.1e}")?;
        }
        Ok(())
    }
}

fn err(slot: &mut f64, exact: f64, fd: f64) {
    let e = (exact - fd).abs() / exact.abs().max(1.0);
    // A NaN must show up as a failure, not vanish in `max`.
    *slot = if e.is_nan() {
        f64::INFINITY
    } else {
        slot.max(e)
    };
}

/// Checks every derivative block of `sys` at every point.
pub fn check_derivatives<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    points: &[EvalPoint<NX, NU>],
) -> Result<DerivativeReport, ModelError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let caps = sys.capacities();
    let mut rep = DerivativeReport {
        points: points.len(),
        ..Default::default()
    };
    let mut flow = FlowLinear::<NX, NU>::default();
    let mut cost = CostQuadratic::<NX, NU>::default();
    let mut cost_p = cost.clone();
    let mut cost_m = cost.clone();
    let mut term = TerminalQuadratic::<NX>::default();
    let mut term_p = term.clone();
    let mut term_m = term.clone();
    let mut g1 = StateInputEqualityLq::<NX, NU>::default();
    let mut g2 = StateEqualityLq::<NX>::default();
    let mut ineq = InequalityLq::new(caps.inequality, NX, NU);
    let (mut e_p, mut e_m) = (SVector::<f64, NU>::zeros(), SVector::<f64, NU>::zeros());
    let (mut h_p, mut h_m) = (SVector::<f64, NX>::zeros(), SVector::<f64, NX>::zeros());
    let (mut i_p, mut i_m) = (
        DVector::zeros(caps.inequality),
        DVector::zeros(caps.inequality),
    );
    let mut tmp_u = SVector::<f64, NU>::zeros();
    let mut tmp_x = SVector::<f64, NX>::zeros();
    let mut tmp_i = DVector::zeros(caps.inequality);
    let exact_hessian = sys.cost_hessian_is_exact();
    let costate = SVector::<f64, NX>::from_fn(|i, _| 1.0 + i as f64 / NX as f64);
    let mut flow_h = CostQuadratic::<NX, NU>::default();
    let (mut flow_p, mut flow_m) = (flow.clone(), flow.clone());

    for p in points {
        let (mode, t) = (p.mode, p.t);
        sys.flow_linear(mode, t, &p.x, &p.u, &mut flow);
        sys.running_cost_quadratic(mode, t, &p.x, &p.u, &mut cost);
        sys.terminal_cost_quadratic(mode, t, &p.x, &mut term);
        sys.state_input_equality_linear(mode, t, &p.x, &p.u, &mut g1)?;
        sys.state_equality_linear(mode, t, &p.x, &mut g2)?;
        sys.inequality_linear(mode, t, &p.x, &p.u, &mut ineq)?;
        let has_costate = sys.flow_costate_quadratic(mode, t, &p.x, &p.u, &costate, &mut flow_h);

        // Real parts equal the f64 evaluation.
        let fx = sys.flow(mode, t, &p.x, &p.u);
        for i in 0..NX {
            err(&mut rep.values, flow.value[i], fx[i]);
        }
        err(
            &mut rep.values,
            cost.value,
            sys.running_cost(mode, t, &p.x, &p.u),
        );
        err(
            &mut rep.values,
            term.value,
            sys.terminal_cost(mode, t, &p.x),
        );
        let n1 = sys.state_input_equality(mode, t, &p.x, &p.u, &mut tmp_u)?;
        let n2 = sys.state_equality(mode, t, &p.x, &mut tmp_x)?;
        let n3 = sys.inequality(mode, t, &p.x, &p.u, &mut tmp_i)?;
        if n1 != g1.count || n2 != g2.count || n3 != ineq.count {
            // Counts disagreeing between the two evaluations is itself a failure.
            rep.values = f64::INFINITY;
        }
        for i in 0..n1.min(g1.count) {
            err(&mut rep.values, g1.e[i], tmp_u[i]);
        }
        for i in 0..n2.min(g2.count) {
            err(&mut rep.values, g2.h[i], tmp_x[i]);
        }
        for i in 0..n3.min(ineq.count) {
            err(&mut rep.values, ineq.value[i], tmp_i[i]);
        }

        for j in 0..NX + NU {
            let (mut xp, mut xm, mut up, mut um) = (p.x, p.x, p.u, p.u);
            let is_x = j < NX;
            let z = if is_x { p.x[j] } else { p.u[j - NX] };
            let h = 1e-6 * z.abs().max(1.0);
            if is_x {
                xp[j] += h;
                xm[j] -= h;
            } else {
                up[j - NX] += h;
                um[j - NX] -= h;
            }
            let d = |a: f64, b: f64| (a - b) / (2.0 * h);

            let fp = sys.flow(mode, t, &xp, &up);
            let fm = sys.flow(mode, t, &xm, &um);
            if has_costate {
                sys.flow_linear(mode, t, &xp, &up, &mut flow_p);
                sys.flow_linear(mode, t, &xm, &um, &mut flow_m);
                let (gp_x, gm_x) = (flow_p.a.tr_mul(&costate), flow_m.a.tr_mul(&costate));
                let (gp_u, gm_u) = (flow_p.b.tr_mul(&costate), flow_m.b.tr_mul(&costate));
                for i in 0..NX + NU {
                    let (gp, gm) = if i < NX {
                        (gp_x[i], gm_x[i])
                    } else {
                        (gp_u[i - NX], gm_u[i - NX])
                    };
                    let exact = match (i < NX, is_x) {
                        (true, true) => flow_h.dxx[(i, j)],
                        (true, false) => flow_h.dxu[(i, j - NX)],
                        (false, true) => flow_h.dxu[(j, i - NX)],
                        (false, false) => flow_h.duu[(i - NX, j - NX)],
                    };
                    err(&mut rep.flow_costate_hessian, exact, d(gp, gm));
                }
            }
            for i in 0..NX {
                if is_x {
                    err(&mut rep.a, flow.a[(i, j)], d(fp[i], fm[i]));
                } else {
                    err(&mut rep.b, flow.b[(i, j - NX)], d(fp[i], fm[i]));
                }
            }

            let gfd = d(
                sys.running_cost(mode, t, &xp, &up),
                sys.running_cost(mode, t, &xm, &um),
            );
            let g = if is_x { cost.dx[j] } else { cost.du[j - NX] };
            err(&mut rep.cost_gradient, g, gfd);
            if exact_hessian {
                sys.running_cost_quadratic(mode, t, &xp, &up, &mut cost_p);
                sys.running_cost_quadratic(mode, t, &xm, &um, &mut cost_m);
                for i in 0..NX + NU {
                    // Row i of the Hessian, column j, against the differenced gradient.
                    let (gp, gm) = if i < NX {
                        (cost_p.dx[i], cost_m.dx[i])
                    } else {
                        (cost_p.du[i - NX], cost_m.du[i - NX])
                    };
                    let exact = match (i < NX, is_x) {
                        (true, true) => cost.dxx[(i, j)],
                        (true, false) => cost.dxu[(i, j - NX)],
                        (false, true) => cost.dxu[(j, i - NX)],
                        (false, false) => cost.duu[(i - NX, j - NX)],
                    };
                    err(&mut rep.cost_hessian, exact, d(gp, gm));
                }
            }

            let n_p = sys.state_input_equality(mode, t, &xp, &up, &mut e_p)?;
            let n_m = sys.state_input_equality(mode, t, &xm, &um, &mut e_m)?;
            for i in 0..g1.count.min(n_p).min(n_m) {
                if is_x {
                    err(&mut rep.c, g1.c[(i, j)], d(e_p[i], e_m[i]));
                } else {
                    err(&mut rep.d, g1.d[(i, j - NX)], d(e_p[i], e_m[i]));
                }
            }
            let n_p = sys.inequality(mode, t, &xp, &up, &mut i_p)?;
            let n_m = sys.inequality(mode, t, &xm, &um, &mut i_m)?;
            for i in 0..ineq.count.min(n_p).min(n_m) {
                if is_x {
                    err(&mut rep.ineq_x, ineq.dx[(i, j)], d(i_p[i], i_m[i]));
                } else {
                    err(&mut rep.ineq_u, ineq.du[(i, j - NX)], d(i_p[i], i_m[i]));
                }
            }

            if is_x {
                let n_p = sys.state_equality(mode, t, &xp, &mut h_p)?;
                let n_m = sys.state_equality(mode, t, &xm, &mut h_m)?;
                for i in 0..g2.count.min(n_p).min(n_m) {
                    err(&mut rep.f, g2.f[(i, j)], d(h_p[i], h_m[i]));
                }
                let tfd = d(
                    sys.terminal_cost(mode, t, &xp),
                    sys.terminal_cost(mode, t, &xm),
                );
                err(&mut rep.terminal_gradient, term.dx[j], tfd);
                if exact_hessian {
                    sys.terminal_cost_quadratic(mode, t, &xp, &mut term_p);
                    sys.terminal_cost_quadratic(mode, t, &xm, &mut term_m);
                    for i in 0..NX {
                        err(
                            &mut rep.terminal_hessian,
                            term.dxx[(i, j)],
                            d(term_p.dx[i], term_m.dx[i]),
                        );
                    }
                }
            }
        }
    }
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::{CostQuadratic, FlowLinear};

    /// ẋ = sin(x)·u with a deliberately wrong B (cos instead of sin): the checker must see it.
    struct Wrong;
    impl SwitchedSystem<1, 1> for Wrong {
        fn flow(
            &self,
            _: Mode,
            _: f64,
            x: &SVector<f64, 1>,
            u: &SVector<f64, 1>,
        ) -> SVector<f64, 1> {
            SVector::from([x[0].sin() * u[0]])
        }
        fn flow_linear(
            &self,
            m: Mode,
            t: f64,
            x: &SVector<f64, 1>,
            u: &SVector<f64, 1>,
            out: &mut FlowLinear<1, 1>,
        ) {
            out.value = self.flow(m, t, x, u);
            out.a[(0, 0)] = x[0].cos() * u[0];
            out.b[(0, 0)] = x[0].cos();
        }
        fn running_cost(&self, _: Mode, _: f64, _: &SVector<f64, 1>, u: &SVector<f64, 1>) -> f64 {
            u[0] * u[0]
        }
        fn running_cost_quadratic(
            &self,
            _: Mode,
            _: f64,
            _: &SVector<f64, 1>,
            u: &SVector<f64, 1>,
            out: &mut CostQuadratic<1, 1>,
        ) {
            out.value = u[0] * u[0];
            out.du[0] = 2.0 * u[0];
            out.duu[(0, 0)] = 2.0;
        }
    }

    #[test]
    fn a_wrong_jacobian_is_reported_in_its_block_only() {
        let p = EvalPoint {
            mode: Mode(0),
            t: 0.0,
            x: SVector::from([0.4]),
            u: SVector::from([1.5]),
        };
        let rep = check_derivatives(&Wrong, &[p]).unwrap();
        assert!(rep.b > 0.1, "{rep}");
        assert!(
            rep.a < 1e-8 && rep.cost_gradient < 1e-8 && rep.cost_hessian < 1e-8,
            "{rep}"
        );
        assert_eq!(rep.worst(), rep.b);
    }
}
