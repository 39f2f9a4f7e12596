//! Junction conditions of the state-only equalities (augmented-Lagrangian method only).
//!
//! A state-only equality `g₂(x, t) = 0` held over a whole mode `[t_a, t_b]` holds with its
//! time derivative at both ends: `g₂ = 0` and, for every row whose derivative
//! `ġ₂ = ∂g₂/∂x f(x, u, t) + ∂g₂/∂t` does not depend on the input (relative degree two or
//! more, e.g. a position held by a force), `ġ₂ = 0`. The exact optimum's multiplier of such a
//! row is a measure with an impulse (on `g₂`) and a dipole (on `ġ₂`) at each junction, which
//! a multiplier function on the time grid can only approximate, and which a grid-point
//! penalty lets the optimizer cheat (arrive at the rail's height with a velocity across it).
//! So the augmented Lagrangian also charges these conditions as point terms at every mode
//! boundary inside the horizon and at `t_f`, `νᵀc + ½ρ‖c‖²` with `c = [g₂; ġ₂]` of the mode
//! that ends and of the mode that starts there, with their own multipliers (updated with
//! the others, `ν ← ν + ρ c(x̄)`). The start of the horizon is not charged: `x₀` is given.
//!
//! `ġ₂`'s Jacobian is `∂g₂/∂x A + ∂²g₂/∂x² f + ∂²g₂/∂x∂t`; the model gives first derivatives
//! only, so the second-order terms are central differences of `∂g₂/∂x` along `f` and in `t`
//! (exact for constraints linear in x and t, as a rail; `O(ε²)` otherwise). The multiplier
//! update uses the exact values, so the differences only shape the path, not the fixed point
//! beyond their `O(ε²)`.

use super::multipliers::{JunctionBlock, Multipliers};
use crate::problem::{
    FlowLinear, Mode, ModelError, StateEqualityLq, SwitchedSystem, TerminalQuadratic,
};
use crate::trajectory::Trajectory;
use nalgebra::{SMatrix, SVector};

/// The junction conditions of one mode at one of its ends.
#[derive(Clone, Debug)]
pub(crate) struct JunctionRows<const NX: usize> {
    /// Number of state-only rows of the mode.
    pub count: usize,
    /// `g₂`.
    pub g: SVector<f64, NX>,
    /// `ġ₂` in the rows whose derivative is input-free, 0 elsewhere.
    pub dg: SVector<f64, NX>,
    /// Whether row `r` of `ġ₂` is charged (input-free).
    pub derivative: [bool; NX],
    /// `∂g₂/∂x`.
    pub g_x: SMatrix<f64, NX, NX>,
    /// `∂ġ₂/∂x` in the charged rows.
    pub dg_x: SMatrix<f64, NX, NX>,
}

impl<const NX: usize> Default for JunctionRows<NX> {
    fn default() -> Self {
        Self {
            count: 0,
            g: SVector::zeros(),
            dg: SVector::zeros(),
            derivative: [false; NX],
            g_x: SMatrix::zeros(),
            dg_x: SMatrix::zeros(),
        }
    }
}

/// Scratch of one junction evaluation (kept off the heap, allocated by the caller once).
#[derive(Clone, Debug)]
pub(crate) struct JunctionScratch<const NX: usize, const NU: usize> {
    pub rows: JunctionRows<NX>,
    lin: StateEqualityLq<NX>,
    plus: StateEqualityLq<NX>,
    minus: StateEqualityLq<NX>,
    flow: FlowLinear<NX, NU>,
    gp: SVector<f64, NX>,
    gm: SVector<f64, NX>,
}

impl<const NX: usize, const NU: usize> Default for JunctionScratch<NX, NU> {
    fn default() -> Self {
        Self {
            rows: JunctionRows::default(),
            lin: StateEqualityLq::default(),
            plus: StateEqualityLq::default(),
            minus: StateEqualityLq::default(),
            flow: FlowLinear::default(),
            gp: SVector::zeros(),
            gm: SVector::zeros(),
        }
    }
}

/// Relative step of the central differences (`ε ≈ ∛(machine ε)` balances truncation and
/// rounding for a first derivative of a first derivative).
const STEP: f64 = 1e-5;

/// Fills `s.rows` with the junction conditions of `mode` at `(t, x)` under input `u` (only
/// to evaluate `f`: the charged rows do not depend on it), with Jacobians if `jacobian`.
pub(crate) fn evaluate<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    mode: Mode,
    t: f64,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    jacobian: bool,
    s: &mut JunctionScratch<NX, NU>,
) -> Result<(), ModelError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    sys.state_equality_linear(mode, t, x, &mut s.lin)?;
    let n = s.lin.count;
    let rows = &mut s.rows;
    rows.count = n;
    rows.g = s.lin.h;
    rows.dg.fill(0.0);
    rows.derivative = [false; NX];
    rows.g_x = s.lin.f;
    rows.dg_x.fill(0.0);
    if n == 0 {
        return Ok(());
    }
    sys.flow_linear(mode, t, x, u, &mut s.flow);
    let (f, a, b) = (&s.flow.value, &s.flow.a, &s.flow.b);
    let fb = s.lin.f * b;
    let b_size = b.amax();
    // ∂g₂/∂t by central differences in time (0 for time-invariant constraints).
    let dt = STEP * t.abs().max(1.0);
    sys.state_equality(mode, t + dt, x, &mut s.gp)?;
    sys.state_equality(mode, t - dt, x, &mut s.gm)?;
    for r in 0..n {
        let f_r = s.lin.f.row(r);
        let coupling = fb.row(r).amax();
        // Input-free up to rounding of the product.
        rows.derivative[r] = coupling <= 1e-12 * (1.0 + f_r.amax() * b_size);
        if rows.derivative[r] {
            rows.dg[r] = (f_r * f)[0] + (s.gp[r] - s.gm[r]) / (2.0 * dt);
        }
    }
    if !jacobian {
        return Ok(());
    }
    rows.dg_x = s.lin.f * a;
    // ∂²g₂/∂x² f: the change of ∂g₂/∂x along f.
    let norm_f = f.norm();
    if norm_f > 0.0 {
        let e = STEP * x.norm().max(1.0);
        let dir = f * (e / norm_f);
        sys.state_equality_linear(mode, t, &(x + dir), &mut s.plus)?;
        sys.state_equality_linear(mode, t, &(x - dir), &mut s.minus)?;
        rows.dg_x += (s.plus.f - s.minus.f) * (norm_f / (2.0 * e));
    }
    // ∂²g₂/∂x∂t.
    sys.state_equality_linear(mode, t + dt, x, &mut s.plus)?;
    sys.state_equality_linear(mode, t - dt, x, &mut s.minus)?;
    rows.dg_x += (s.plus.f - s.minus.f) * (1.0 / (2.0 * dt));
    for r in 0..NX {
        if r >= n || !rows.derivative[r] {
            rows.dg_x.row_mut(r).fill(0.0);
        }
    }
    Ok(())
}

/// One side's point term `νᵀc + ½ρ‖c‖²` and `‖c‖²`, for the multipliers `nu_g`, `nu_dg` of
/// its `g₂` and `ġ₂` rows; with `quadratic`, adds its Gauss-Newton expansion
/// (`∇ = Jᵀ(ν + ρc)`, `∇² ≈ ρJᵀJ`).
pub(crate) fn charge<const NX: usize>(
    rows: &JunctionRows<NX>,
    nu_g: &[f64],
    nu_dg: &[f64],
    rho: f64,
    quadratic: Option<&mut TerminalQuadratic<NX>>,
) -> (f64, f64) {
    let (mut value, mut violation) = (0.0, 0.0);
    let mut q = quadratic;
    for r in 0..rows.count {
        for (c, nu, jac, on) in [
            (rows.g[r], nu_g[r], &rows.g_x, true),
            (rows.dg[r], nu_dg[r], &rows.dg_x, rows.derivative[r]),
        ] {
            if !on {
                continue;
            }
            value += nu * c + 0.5 * rho * c * c;
            violation += c * c;
            if let Some(q) = q.as_deref_mut() {
                let j = jac.row(r).transpose();
                q.value += nu * c + 0.5 * rho * c * c;
                q.dx += j * (nu + rho * c);
                q.dxx += j * j.transpose() * rho;
            }
        }
    }
    (value, violation)
}

/// The grid points of `traj` where a mode ends (a switch or `t_f`): each is a junction, with
/// the index of the next mode's first point if another mode starts there.
pub(crate) fn junctions<const NX: usize, const NU: usize>(
    traj: &Trajectory<NX, NU>,
) -> impl Iterator<Item = (usize, Option<usize>)> + '_ {
    let n = traj.len();
    (0..n)
        .filter(move |&k| traj.mode_ends[k])
        .map(move |k| (k, (k + 1 < n).then_some(k + 1)))
}

/// The two sides of the junction at grid point `k` (where a mode ends; `next` the first
/// point of the mode that starts there, if one does), with their multiplier blocks.
fn sides(
    k: usize,
    next: Option<usize>,
) -> impl Iterator<Item = (usize, JunctionBlock, JunctionBlock)> {
    [
        Some((k, JunctionBlock::EndValue, JunctionBlock::EndRate)),
        next.map(|j| (j, JunctionBlock::StartValue, JunctionBlock::StartRate)),
    ]
    .into_iter()
    .flatten()
}

/// Multipliers of one block of a junction (zero where the junction has none yet).
fn block<'a>(nu: Option<&'a [f64]>, b: JunctionBlock, rows: usize, zero: &'a [f64]) -> &'a [f64] {
    nu.map_or(&zero[..rows], |v| {
        &v[b as usize * rows..(b as usize + 1) * rows]
    })
}

/// The junction terms of `traj` at the multipliers `m`: with `quadratics`, their expansions
/// by junction time are written there (for the backward pass); returns the sum of the terms
/// and of `‖c‖²` (the merit's share and the violation).
pub(crate) fn terms<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    traj: &Trajectory<NX, NU>,
    m: &Multipliers,
    rho: f64,
    s: &mut JunctionScratch<NX, NU>,
    mut quadratics: Option<&mut Vec<(f64, TerminalQuadratic<NX>)>>,
) -> Result<(f64, f64), ModelError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let rows = m.state_rows();
    let zero = [0.0; NX];
    let (mut value, mut violation) = (0.0, 0.0);
    if let Some(q) = quadratics.as_deref_mut() {
        q.clear();
    }
    for (k, next) in junctions(traj) {
        let t = traj.times[k];
        let nu = m.junction_at(t);
        let mut q = quadratics
            .as_ref()
            .map(|_| TerminalQuadratic::<NX>::default());
        for (i, vb, rb) in sides(k, next) {
            let (x, u) = (&traj.states[i], &traj.inputs[i]);
            evaluate(sys, traj.modes[i], t, x, u, q.is_some(), s)?;
            let (v, c) = charge(
                &s.rows,
                block(nu, vb, rows, &zero),
                block(nu, rb, rows, &zero),
                rho,
                q.as_mut(),
            );
            value += v;
            violation += c;
        }
        if let (Some(list), Some(q)) = (quadratics.as_deref_mut(), q) {
            list.push((t, q));
        }
    }
    Ok((value, violation))
}

/// The method-of-multipliers step of the junction multipliers at the junctions of `traj`:
/// `ν ← ν + ρ c(x̄)` (rows not charged keep 0).
pub(crate) fn update<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    traj: &Trajectory<NX, NU>,
    m: &mut Multipliers,
    rho: f64,
    s: &mut JunctionScratch<NX, NU>,
) -> Result<(), ModelError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let rows = m.state_rows();
    m.begin_junctions();
    for (k, next) in junctions(traj) {
        let t = traj.times[k];
        let nu = m.push_junction(t);
        for (i, vb, rb) in sides(k, next) {
            let (x, u) = (&traj.states[i], &traj.inputs[i]);
            evaluate(sys, traj.modes[i], t, x, u, false, s)?;
            let r = &s.rows;
            for row in 0..rows {
                let (gv, gr) = (vb as usize * rows + row, rb as usize * rows + row);
                if row < r.count {
                    nu[gv] += rho * r.g[row];
                    nu[gr] = if r.derivative[row] {
                        nu[gr] + rho * r.dg[row]
                    } else {
                        0.0
                    };
                } else {
                    nu[gv] = 0.0;
                    nu[gr] = 0.0;
                }
            }
        }
    }
    m.finish_junctions();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::CostQuadratic;

    /// A nonlinear, time-varying state constraint of relative degree two (the second row) and
    /// one of relative degree one (the first), on `ẋ = (x₁, u − sin x₀ + x₀x₁)`.
    struct Curved;

    impl SwitchedSystem<2, 1> for Curved {
        fn flow(
            &self,
            _: Mode,
            _: f64,
            x: &SVector<f64, 2>,
            u: &SVector<f64, 1>,
        ) -> SVector<f64, 2> {
            SVector::from([x[1], u[0] - x[0].sin() + x[0] * x[1]])
        }
        fn flow_linear(
            &self,
            m: Mode,
            t: f64,
            x: &SVector<f64, 2>,
            u: &SVector<f64, 1>,
            out: &mut FlowLinear<2, 1>,
        ) {
            out.value = self.flow(m, t, x, u);
            out.a = SMatrix::<f64, 2, 2>::new(0.0, 1.0, -x[0].cos() + x[1], x[0]);
            out.b = SMatrix::<f64, 2, 1>::new(0.0, 1.0);
        }
        fn running_cost(&self, _: Mode, _: f64, _: &SVector<f64, 2>, _: &SVector<f64, 1>) -> f64 {
            0.0
        }
        fn running_cost_quadratic(
            &self,
            _: Mode,
            _: f64,
            _: &SVector<f64, 2>,
            _: &SVector<f64, 1>,
            out: &mut CostQuadratic<2, 1>,
        ) {
            *out = CostQuadratic::default();
        }
        fn state_equality(
            &self,
            _: Mode,
            t: f64,
            x: &SVector<f64, 2>,
            out: &mut SVector<f64, 2>,
        ) -> Result<usize, ModelError> {
            // Row 0 involves x₁ (relative degree one), row 1 only x₀ and t.
            out[0] = x[1] - 0.3;
            out[1] = x[0] * x[0] * (1.0 + t) - x[0].cos() - 0.5;
            Ok(2)
        }
        fn state_equality_linear(
            &self,
            m: Mode,
            t: f64,
            x: &SVector<f64, 2>,
            out: &mut StateEqualityLq<2>,
        ) -> Result<(), ModelError> {
            out.count = self.state_equality(m, t, x, &mut out.h)?;
            out.f = SMatrix::<f64, 2, 2>::new(0.0, 1.0, 2.0 * x[0] * (1.0 + t) + x[0].sin(), 0.0);
            Ok(())
        }
    }

    #[test]
    fn junction_rates_and_their_jacobian_match_finite_differences() {
        let (t, x, u) = (0.7, SVector::from([0.4, -0.9]), SVector::from([1.3]));
        let mut s = JunctionScratch::<2, 1>::default();
        evaluate(&Curved, Mode(0), t, &x, &u, true, &mut s).unwrap();
        let rows = s.rows.clone();
        assert_eq!(rows.count, 2);
        assert_eq!(rows.derivative, [false, true], "row 0's rate depends on u");
        // ġ₂ of row 1 along the flow: d/dt g(x(t), t) by a central difference of g on the
        // trajectory x ± h f.
        let g = |t: f64, x: &SVector<f64, 2>| {
            let mut o = SVector::zeros();
            Curved.state_equality(Mode(0), t, x, &mut o).unwrap();
            o[1]
        };
        let f = Curved.flow(Mode(0), t, &x, &u);
        let h = 1e-6;
        let rate = (g(t + h, &(x + f * h)) - g(t - h, &(x - f * h))) / (2.0 * h);
        assert!((rows.dg[1] - rate).abs() < 1e-7, "{} vs {rate}", rows.dg[1]);
        assert_eq!(rows.dg[0], 0.0);
        // Its Jacobian against differences of the rate in x.
        for j in 0..2 {
            let mut e = SVector::<f64, 2>::zeros();
            e[j] = 1e-6;
            let mut sp = JunctionScratch::<2, 1>::default();
            let mut sm = JunctionScratch::<2, 1>::default();
            evaluate(&Curved, Mode(0), t, &(x + e), &u, false, &mut sp).unwrap();
            evaluate(&Curved, Mode(0), t, &(x - e), &u, false, &mut sm).unwrap();
            let fd = (sp.rows.dg[1] - sm.rows.dg[1]) / 2e-6;
            assert!(
                (rows.dg_x[(1, j)] - fd).abs() < 1e-6 * fd.abs().max(1.0),
                "∂ġ/∂x{j}: {} vs {fd}",
                rows.dg_x[(1, j)]
            );
        }
        assert_eq!(rows.dg_x.row(0).amax(), 0.0);
    }

    #[test]
    fn the_point_term_and_its_expansion_agree() {
        let (t, x, u) = (0.7, SVector::from([0.4, -0.9]), SVector::from([1.3]));
        let (nu_g, nu_dg, rho) = ([0.3, -1.2], [0.0, 0.8], 50.0);
        let value = |x: &SVector<f64, 2>| {
            let mut s = JunctionScratch::<2, 1>::default();
            evaluate(&Curved, Mode(0), t, x, &u, false, &mut s).unwrap();
            charge(&s.rows, &nu_g, &nu_dg, rho, None).0
        };
        let mut s = JunctionScratch::<2, 1>::default();
        evaluate(&Curved, Mode(0), t, &x, &u, true, &mut s).unwrap();
        let mut q = TerminalQuadratic::<2>::default();
        let (v, _) = charge(&s.rows, &nu_g, &nu_dg, rho, Some(&mut q));
        assert!((q.value - v).abs() < 1e-12 && (v - value(&x)).abs() < 1e-12);
        for j in 0..2 {
            let mut e = SVector::<f64, 2>::zeros();
            e[j] = 1e-6;
            let fd = (value(&(x + e)) - value(&(x - e))) / 2e-6;
            assert!(
                (q.dx[j] - fd).abs() < 1e-5 * fd.abs().max(1.0),
                "{} vs {fd}",
                q.dx[j]
            );
        }
    }
}
