//! The linear-quadratic model of a switched system at one point, equations (2)–(3) of the paper.

use super::Mode;
use nalgebra::{DMatrix, DVector, SMatrix, SVector};

/// Second-order expansion of a running cost around `(x̄, ū)`, the `L̃_i` of equation (2):
///
/// `L̃(δx, δu) = q + 𝐪ᵀδx + 𝐫ᵀδu + δxᵀPδu + ½δxᵀQδx + ½δuᵀRδu`.
#[derive(Clone, Debug, PartialEq)]
pub struct CostQuadratic<const NX: usize, const NU: usize> {
    /// `q`: the cost value.
    pub value: f64,
    /// `𝐪 = ∂L/∂x`.
    pub dx: SVector<f64, NX>,
    /// `𝐫 = ∂L/∂u`.
    pub du: SVector<f64, NU>,
    /// `Q = ∂²L/∂x²`.
    pub dxx: SMatrix<f64, NX, NX>,
    /// `R = ∂²L/∂u²`.
    pub duu: SMatrix<f64, NU, NU>,
    /// `P = ∂²L/∂x∂u`.
    pub dxu: SMatrix<f64, NX, NU>,
}

impl<const NX: usize, const NU: usize> Default for CostQuadratic<NX, NU> {
    fn default() -> Self {
        Self {
            value: 0.0,
            dx: SVector::zeros(),
            du: SVector::zeros(),
            dxx: SMatrix::zeros(),
            duu: SMatrix::zeros(),
            dxu: SMatrix::zeros(),
        }
    }
}

/// Second-order expansion of a terminal cost, `Φ̃(δx) = q_f + 𝐪_fᵀδx + ½δxᵀQ_fδx`.
#[derive(Clone, Debug, PartialEq)]
pub struct TerminalQuadratic<const NX: usize> {
    /// `q_f`.
    pub value: f64,
    /// `𝐪_f = ∂Φ/∂x`.
    pub dx: SVector<f64, NX>,
    /// `Q_f = ∂²Φ/∂x²`.
    pub dxx: SMatrix<f64, NX, NX>,
}

impl<const NX: usize> Default for TerminalQuadratic<NX> {
    fn default() -> Self {
        Self {
            value: 0.0,
            dx: SVector::zeros(),
            dxx: SMatrix::zeros(),
        }
    }
}

/// Linearised state-input equality constraints `C δx + D δu + e = 0` (equation (3)).
///
/// Only the first `count ≤ NU` rows are active; the rest are kept zero.
#[derive(Clone, Debug, PartialEq)]
pub struct StateInputEqualityLq<const NX: usize, const NU: usize> {
    /// Number of active rows.
    pub count: usize,
    /// `C = ∂g₁/∂x`.
    pub c: SMatrix<f64, NU, NX>,
    /// `D = ∂g₁/∂u`.
    pub d: SMatrix<f64, NU, NU>,
    /// `e = g₁(x̄, ū)`.
    pub e: SVector<f64, NU>,
}

impl<const NX: usize, const NU: usize> Default for StateInputEqualityLq<NX, NU> {
    fn default() -> Self {
        Self {
            count: 0,
            c: SMatrix::zeros(),
            d: SMatrix::zeros(),
            e: SVector::zeros(),
        }
    }
}

/// Linearised state-only equality constraints `F δx + h = 0` (equation (3)); first `count ≤ NX`
/// rows active.
#[derive(Clone, Debug, PartialEq)]
pub struct StateEqualityLq<const NX: usize> {
    /// Number of active rows.
    pub count: usize,
    /// `F = ∂g₂/∂x`.
    pub f: SMatrix<f64, NX, NX>,
    /// `h = g₂(x̄)`.
    pub h: SVector<f64, NX>,
}

impl<const NX: usize> Default for StateEqualityLq<NX> {
    fn default() -> Self {
        Self {
            count: 0,
            f: SMatrix::zeros(),
            h: SVector::zeros(),
        }
    }
}

/// Linearised inequality constraints `h + H_x δx + H_u δu ≥ 0`; first `count` rows active.
///
/// Storage is sized once to the model's capacity so that filling it never allocates.
#[derive(Clone, Debug, PartialEq)]
pub struct InequalityLq {
    /// Number of active rows.
    pub count: usize,
    /// `h(x̄, ū)`.
    pub value: DVector<f64>,
    /// `∂h/∂x`, `capacity × NX`.
    pub dx: DMatrix<f64>,
    /// `∂h/∂u`, `capacity × NU`.
    pub du: DMatrix<f64>,
}

impl InequalityLq {
    /// Storage for up to `capacity` inequalities.
    pub fn new(capacity: usize, nx: usize, nu: usize) -> Self {
        Self {
            count: 0,
            value: DVector::zeros(capacity),
            dx: DMatrix::zeros(capacity, nx),
            du: DMatrix::zeros(capacity, nu),
        }
    }

    /// A pair of rows that no `(x, u)` can satisfy together, as `(i, j, gap)`.
    ///
    /// Rows `i` and `j` contradict when their gradients are opposite, `∇h_i = −c ∇h_j` with
    /// `c > 0` in both `x` and `u`: then `h_i + c h_j = gap` is the same for every `(x, u)`
    /// (for rows affine in `(x, u)`, as constant limits are), and `gap < 0` means both cannot
    /// hold, e.g. `−5 − u ≥ 0` (`u ≤ −5`) next to `u − 5 ≥ 0` (`u ≥ 5`): gap −10. A single row
    /// with no gradient and a negative value is reported as `(i, i, h_i)`. Rows that depend on
    /// `(x, u)` in any other way are not judged (their feasible set moves with the state).
    pub fn contradiction(&self) -> Option<(usize, usize, f64)> {
        let n = self.count;
        let grad2 = |i: usize| self.dx.row(i).norm_squared() + self.du.row(i).norm_squared();
        // A necessary condition first, on stack buffers: opposite unit gradients have
        // opposite projections `ĝ·w` on any fixed `w`. Passing pairs get the full test.
        const FILTERED: usize = 128;
        let mut g2 = [0.0; FILTERED];
        let mut proj = [0.0; FILTERED];
        let filtered = n <= FILTERED;
        let mut w_norm = 0.0;
        if filtered {
            let cap = self.dx.nrows();
            let weight = |k: usize| 1.0 + 0.618_033_988_749_895 * ((k * 7 + 3) % 11) as f64;
            let mut k = 0;
            for m in [&self.dx, &self.du] {
                for c in 0..m.ncols() {
                    let wk = weight(k);
                    k += 1;
                    w_norm += wk * wk;
                    let col = &m.as_slice()[c * cap..c * cap + n];
                    for ((g, p), v) in g2[..n].iter_mut().zip(&mut proj[..n]).zip(col) {
                        *g += v * v;
                        *p += v * wk;
                    }
                }
            }
            for (p, g) in proj[..n].iter_mut().zip(&g2[..n]) {
                *p = if *g > 0.0 { *p / g.sqrt() } else { 0.0 };
            }
            w_norm = f64::sqrt(w_norm);
        }
        for i in 0..n {
            let gi = grad2(i);
            if gi == 0.0 {
                if self.value[i] < 0.0 {
                    return Some((i, i, self.value[i]));
                }
                continue;
            }
            for j in i + 1..n {
                // The full test below needs ‖ĝᵢ + ĝⱼ‖ ≤ 1e-6, so |(ĝᵢ + ĝⱼ)·w| ≤ 1e-6‖w‖.
                if filtered && (proj[i] + proj[j]).abs() > 1e-5 * w_norm {
                    continue;
                }
                let gj = grad2(j);
                if gj == 0.0 {
                    continue;
                }
                let dot = self.dx.row(i).dot(&self.dx.row(j)) + self.du.row(i).dot(&self.du.row(j));
                // Opposite directions to rounding: cos = −1.
                if dot >= 0.0 || (dot * dot - gi * gj).abs() > 1e-12 * gi * gj {
                    continue;
                }
                let c = (gi / gj).sqrt();
                let gap = self.value[i] + c * self.value[j];
                let scale = self.value[i].abs() + c * self.value[j].abs();
                if gap < -1e-9 * (1.0 + scale) {
                    return Some((i, j, gap));
                }
            }
        }
        None
    }
}

/// Linearised flow map `δẋ = A δx + B δu` around `(x̄, ū)`, plus the flow value itself.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowLinear<const NX: usize, const NU: usize> {
    /// `f(x̄, ū)`.
    pub value: SVector<f64, NX>,
    /// `A = ∂f/∂x`.
    pub a: SMatrix<f64, NX, NX>,
    /// `B = ∂f/∂u`.
    pub b: SMatrix<f64, NX, NU>,
}

impl<const NX: usize, const NU: usize> Default for FlowLinear<NX, NU> {
    fn default() -> Self {
        Self {
            value: SVector::zeros(),
            a: SMatrix::zeros(),
            b: SMatrix::zeros(),
        }
    }
}

/// The whole LQ model of problem (1) at one point `(t, x̄, ū)`: flow, cost and constraints with
/// their derivatives. One per time-grid point, allocated once and refilled every iteration.
#[derive(Clone, Debug, PartialEq)]
pub struct LqPoint<const NX: usize, const NU: usize> {
    /// Time of the point.
    pub t: f64,
    /// Mode active at the point.
    pub mode: Mode,
    /// Linearised dynamics.
    pub flow: FlowLinear<NX, NU>,
    /// Quadratised running cost.
    pub cost: CostQuadratic<NX, NU>,
    /// Linearised state-input equalities.
    pub state_input_eq: StateInputEqualityLq<NX, NU>,
    /// Linearised state-only equalities.
    pub state_eq: StateEqualityLq<NX>,
    /// Linearised inequalities.
    pub ineq: InequalityLq,
}

impl<const NX: usize, const NU: usize> LqPoint<NX, NU> {
    /// Zeroed storage able to hold `inequality_capacity` inequalities.
    pub fn new(inequality_capacity: usize) -> Self {
        Self {
            t: 0.0,
            mode: Mode::default(),
            flow: FlowLinear::default(),
            cost: CostQuadratic::default(),
            state_input_eq: StateInputEqualityLq::default(),
            state_eq: StateEqualityLq::default(),
            ineq: InequalityLq::new(inequality_capacity, NX, NU),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::InequalityLq;

    /// Rows `value + dx·x + du·u ≥ 0` from `(value, dx, du)` triples, 2 states and 2 inputs.
    fn rows(r: &[(f64, [f64; 2], [f64; 2])]) -> InequalityLq {
        let mut lin = InequalityLq::new(r.len(), 2, 2);
        lin.count = r.len();
        for (i, (v, dx, du)) in r.iter().enumerate() {
            lin.value[i] = *v;
            for j in 0..2 {
                lin.dx[(i, j)] = dx[j];
                lin.du[(i, j)] = du[j];
            }
        }
        lin
    }

    /// The pair test of [`InequalityLq::contradiction`] over all pairs, without its filter.
    fn contradiction_unfiltered(lin: &InequalityLq) -> Option<(usize, usize, f64)> {
        let n = lin.count;
        let g = |i: usize| lin.dx.row(i).norm_squared() + lin.du.row(i).norm_squared();
        for i in 0..n {
            if g(i) == 0.0 {
                if lin.value[i] < 0.0 {
                    return Some((i, i, lin.value[i]));
                }
                continue;
            }
            for j in i + 1..n {
                let (gi, gj) = (g(i), g(j));
                let dot = lin.dx.row(i).dot(&lin.dx.row(j)) + lin.du.row(i).dot(&lin.du.row(j));
                if gj == 0.0 || dot >= 0.0 || (dot * dot - gi * gj).abs() > 1e-12 * gi * gj {
                    continue;
                }
                let c = (gi / gj).sqrt();
                let gap = lin.value[i] + c * lin.value[j];
                if gap < -1e-9 * (1.0 + lin.value[i].abs() + c * lin.value[j].abs()) {
                    return Some((i, j, gap));
                }
            }
        }
        None
    }

    #[test]
    fn the_filtered_pair_search_finds_what_the_full_search_finds() {
        let mut state = 1u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let mut found = 0;
        for trial in 0..200 {
            let n = 3 + trial % 60;
            let mut lin = InequalityLq::new(n, 5, 4);
            lin.count = n;
            for i in 0..n {
                lin.value[i] = next();
                for k in 0..5 {
                    lin.dx[(i, k)] = if next() > 0.0 { next() } else { 0.0 };
                }
                for k in 0..4 {
                    lin.du[(i, k)] = next();
                }
            }
            // Plant an opposite pair (scaled, perturbed at 1e-8) with a negative gap.
            let (i, j) = (trial % n, (trial * 7 + 1) % n);
            if i != j {
                let c = 0.5 + next().abs();
                for k in 0..5 {
                    lin.dx[(j, k)] = -c * lin.dx[(i, k)] * (1.0 + 1e-8 * next());
                }
                for k in 0..4 {
                    lin.du[(j, k)] = -c * lin.du[(i, k)];
                }
                lin.value[j] = -lin.value[i].abs() * c - 0.1;
                lin.value[i] = lin.value[i].abs() * 0.5;
            }
            let expected = contradiction_unfiltered(&lin);
            found += usize::from(expected.is_some());
            assert_eq!(lin.contradiction(), expected, "trial {trial}");
        }
        assert!(found > 150, "{found} of 200 trials had a contradiction");
    }

    #[test]
    fn a_lower_limit_above_the_upper_one_is_a_contradiction() {
        // u₁ ≤ 1 and 2u₁ ≥ 6 (scaled row): 1·h₀ + 0.5·h₁ = 1 − 3 = −2 at any u.
        let lin = rows(&[
            (0.0, [0.0, 0.0], [1.0, 0.0]),        // u₀ ≥ 0: unrelated
            (1.0 - 0.5, [0.0, 0.0], [0.0, -1.0]), // 1 − u₁ ≥ 0, evaluated at u₁ = 0.5
            (1.0 - 6.0, [0.0, 0.0], [0.0, 2.0]),  // 2u₁ − 6 ≥ 0, at u₁ = 0.5
        ]);
        let (i, j, gap) = lin.contradiction().unwrap();
        assert_eq!((i, j), (1, 2));
        assert!((gap - (-2.0)).abs() < 1e-12, "{gap}");
    }

    #[test]
    fn feasible_or_state_dependent_limits_are_not_judged() {
        // Opposite in u but the state enters only one row: the set moves with x.
        let moving = rows(&[
            (-1.0, [1.0, 0.0], [-1.0, 0.0]),
            (-1.0, [0.0, 0.0], [1.0, 0.0]),
        ]);
        assert_eq!(moving.contradiction(), None);
        // A box 0 ≤ u₀ ≤ 0 (zero width) is feasible.
        let zero_width = rows(&[
            (0.0, [0.0, 0.0], [1.0, 0.0]),
            (0.0, [0.0, 0.0], [-1.0, 0.0]),
        ]);
        assert_eq!(zero_width.contradiction(), None);
        // A friction-cone pair is not opposite.
        let cone = rows(&[
            (1.0, [0.0, 0.0], [-1.0, 0.7]),
            (1.0, [0.0, 0.0], [1.0, 0.7]),
        ]);
        assert_eq!(cone.contradiction(), None);
        // A constant negative row is.
        let constant = rows(&[(-0.5, [0.0, 0.0], [0.0, 0.0])]);
        assert_eq!(constant.contradiction(), Some((0, 0, -0.5)));
    }
}
