//! The constrained LQ subproblem at a grid point and the Riccati-like equations of
//! Algorithm 1 (lines 11–26 and 31–32).
//!
//! Per point, with `R⁻¹` from a Cholesky factorisation and the `R⁻¹`-weighted pseudo-inverse
//! `D† = R⁻¹Dᵀ(DR⁻¹Dᵀ)⁻¹` of the state-input constraint Jacobian:
//!
//! ```text
//! C̃ = D†C,  D̃ = D†D,  ẽ = D†e,  Ã = A − BC̃,
//! Q̃ = Q + C̃ᵀRC̃ − PC̃ − (PC̃)ᵀ + ρFᵀF,   q̃ = 𝐪 − C̃ᵀ𝐫 + ρFᵀh,   R̃ = (I − D̃)ᵀR(I − D̃).
//! ```
//!
//! With `M = Pᵀ + BᵀS` (so `L̃ = R⁻¹M`) and `W = R⁻¹R̃R⁻¹ = (I − D̃)R⁻¹` (symmetric; the
//! projector `I − D̃` is `R`-orthogonal, so `R̃ = R(I − D̃)`), the equations of lines 23–26 read
//!
//! ```text
//! −Ṡ  = ÃᵀS + SÃ − MᵀWM + Q̃
//! −ṡ  = Ãᵀ𝐬 − MᵀW(𝐫 + Bᵀ𝐬) + q̃
//! −ṡₑ = Ãᵀ𝐬ₑ − MᵀWBᵀ𝐬ₑ + C̃ᵀRẽ − Mᵀẽ                       ((C̃ − L̃)ᵀRẽ)
//! −ṡ₀ = q + ½ρ‖h‖² − ½ mᵀWm + ½ ẽᵀRẽ − ẽᵀm,   m = 𝐫 + Bᵀ(𝐬 + 𝐬ₑ),
//! ```
//!
//! With a nominal that does not satisfy the dynamics (an operating-point start), the LQ dynamics
//! carry the bias `d = f(x̄, ū) − dx̄/dt`: `δẋ = Aδx + Bδu + d`, which adds `S d` to `−ṡ` and
//! `(𝐬 + 𝐬ₑ)ᵀd` to `−ṡ₀` (zero along a rollout).
//!
//! The scalar is the exact constant of the LQ value function (the paper prints only its
//! leading terms). Its first part, `∫ q + ½ρ‖h‖²`, is the nominal cost-to-go: the solver takes
//! it from the rollout's own quadrature rather than from the LQ data interpolated linearly
//! between grid points (which on a 0.05 s grid misjudges it by percents), so the backward pass
//! integrates only the predicted change `ṡ₀ = ½ mᵀWm − ½ ẽᵀRẽ + ẽᵀm`. The controller of lines 31–32 is `L = −WM − C̃`, `l = −W(𝐫 + Bᵀ𝐬)`,
//! `lₑ = −WBᵀ𝐬ₑ − ẽ`, applied as `u = ū + αl + lₑ + L(x − x̄)`.

mod sparse;

use crate::integrate::{scaled_error_slice, OdeState};
use crate::problem::LqPoint;
use nalgebra::{SMatrix, SVector};

/// The projected LQ data of one grid point (see module docs), what the Riccati right-hand
/// side and the controller update read.
#[derive(Clone, Debug, PartialEq)]
pub struct ProjectedLq<const NX: usize, const NU: usize> {
    /// `Ã`.
    pub a: SMatrix<f64, NX, NX>,
    /// `B`.
    pub b: SMatrix<f64, NX, NU>,
    /// `Q̃` (symmetric).
    pub q: SMatrix<f64, NX, NX>,
    /// `q̃`.
    pub qv: SVector<f64, NX>,
    /// `Pᵀ`.
    pub pt: SMatrix<f64, NU, NX>,
    /// `𝐫`.
    pub r: SVector<f64, NU>,
    /// `W = (I − D̃)R⁻¹` (symmetric).
    pub w: SMatrix<f64, NU, NU>,
    /// `C̃`.
    pub c: SMatrix<f64, NU, NX>,
    /// `ẽ`.
    pub e: SVector<f64, NU>,
    /// `C̃ᵀRẽ`.
    pub cre: SVector<f64, NX>,
    /// `ẽᵀRẽ`.
    pub ere: f64,
    /// Dynamics bias `d = f(x̄, ū) − dx̄/dt` (zero along a rollout).
    pub bias: SVector<f64, NX>,
    /// `Z` with `W = ZZᵀ` in its first `r` columns, where `w_rank = Some(r)`
    /// ([`ProjectedLq::factor_w`]).
    pub w_factor: SMatrix<f64, NU, NU>,
    /// `G = BZ` in its first `r` columns.
    pub bz: SMatrix<f64, NX, NU>,
    /// The rank `r` of `W` (free input directions) once factorised; `None` after every
    /// projection and interpolation.
    pub w_rank: Option<usize>,
}

impl<const NX: usize, const NU: usize> ProjectedLq<NX, NU> {
    /// `max |entry|` over all the data (NaN if any entry is NaN), for error messages.
    pub fn largest_entry(&self) -> f64 {
        let m = |it: &mut dyn Iterator<Item = &f64>| {
            it.fold(0.0_f64, |a, &v| {
                if v.is_nan() || a.is_nan() {
                    f64::NAN
                } else {
                    a.max(v.abs())
                }
            })
        };
        [
            m(&mut self.a.iter()),
            m(&mut self.b.iter()),
            m(&mut self.q.iter()),
            m(&mut self.qv.iter()),
            m(&mut self.pt.iter()),
            m(&mut self.r.iter()),
            m(&mut self.w.iter()),
            m(&mut self.c.iter()),
            m(&mut self.e.iter()),
            m(&mut self.cre.iter()),
            m(&mut std::iter::once(&self.ere)),
            m(&mut self.bias.iter()),
        ]
        .into_iter()
        .fold(0.0, |a, v| {
            if v.is_nan() || a.is_nan() {
                f64::NAN
            } else {
                a.max(v)
            }
        })
    }
}

impl<const NX: usize, const NU: usize> Default for ProjectedLq<NX, NU> {
    fn default() -> Self {
        Self {
            a: SMatrix::zeros(),
            b: SMatrix::zeros(),
            q: SMatrix::zeros(),
            qv: SVector::zeros(),
            pt: SMatrix::zeros(),
            r: SVector::zeros(),
            w: SMatrix::zeros(),
            c: SMatrix::zeros(),
            e: SVector::zeros(),
            cre: SVector::zeros(),
            ere: 0.0,
            bias: SVector::zeros(),
            w_factor: SMatrix::zeros(),
            bz: SMatrix::zeros(),
            w_rank: None,
        }
    }
}

/// Why a point's LQ subproblem cannot be projected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProjectionFailure {
    /// `R` is not positive definite.
    InputCost,
    /// `DR⁻¹Dᵀ` is singular (constraints not of full row rank in `u`).
    Constraints,
}

/// Relative pivot threshold below which `DR⁻¹Dᵀ` counts as singular.
const RANK_TOLERANCE: f64 = 1e-10;

/// Whether the Cholesky factor `l` of `DR⁻¹Dᵀ` has a pivot among its first `nc` below the
/// relative threshold (also catches NaN pivots).
fn rank_deficient<const NU: usize>(l: &SMatrix<f64, NU, NU>, nc: usize) -> bool {
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for i in 0..nc {
        lo = lo.min(l[(i, i)].abs());
        hi = hi.max(l[(i, i)].abs());
    }
    lo.is_nan() || lo * lo <= RANK_TOLERANCE * hi * hi
}

impl<const NX: usize, const NU: usize> ProjectedLq<NX, NU> {
    /// Projects the LQ model of one point (module docs); `rho` is the state-only penalty.
    ///
    /// A diagonal `R` (HyQ's, the cartpole's) takes a path that splits `D` into its blocks
    /// (`riccati/sparse.rs`): the numbers of [`ProjectedLq::project_dense`] to rounding (bit
    /// for bit without constraints and with one input). On a HyQ trot point ~5 µs, against
    /// ~12 µs for the previous zero-skipping kernel and ~46 µs for the dense path (`cargo bench
    /// -p ocs-models --bench hyq_lq -- hyq_projection`).
    pub fn project(&mut self, lq: &LqPoint<NX, NU>, rho: f64) -> Result<(), ProjectionFailure> {
        self.w_rank = None;
        let eq = &lq.state_input_eq;
        if sparse::is_diagonal(&lq.cost.duu)
            && eq.count <= NU
            && sparse::rows_are_zero(&eq.d, eq.count)
        {
            sparse::project_sparse(self, lq, rho)
        } else {
            self.project_dense(lq, rho)
        }
    }

    /// [`ProjectedLq::project`] for any `R`, with dense products: the reference the sparse
    /// path is tested against.
    pub fn project_dense(
        &mut self,
        lq: &LqPoint<NX, NU>,
        rho: f64,
    ) -> Result<(), ProjectionFailure> {
        let cost = &lq.cost;
        let r_mat = (cost.duu + cost.duu.transpose()) * 0.5;
        let chol = r_mat.cholesky().ok_or(ProjectionFailure::InputCost)?;
        let r_inv = chol.inverse();
        self.w_rank = None;
        let a = &lq.flow.a;
        let b = &lq.flow.b;
        let p = &cost.dxu;
        self.copy_unprojected(lq);
        let nc = lq.state_input_eq.count;
        if nc == 0 {
            self.set_unconstrained(lq, &r_inv);
        } else {
            let eq = &lq.state_input_eq;
            // Rows ≥ nc of D are zero; pad DR⁻¹Dᵀ with identity there so one fixed-size
            // factorisation serves every count (the padding leaves D† unchanged).
            let d_rinv = eq.d * r_inv;
            let mut drd = d_rinv * eq.d.transpose();
            for i in nc..NU {
                drd[(i, i)] = 1.0;
            }
            let drd_chol = drd.cholesky().ok_or(ProjectionFailure::Constraints)?;
            if rank_deficient(drd_chol.l_dirty(), nc) {
                return Err(ProjectionFailure::Constraints);
            }
            let drd_inv = drd_chol.inverse();
            let d_dag = d_rinv.transpose() * drd_inv;
            self.c = d_dag * eq.c;
            self.e = d_dag * eq.e;
            self.w = r_inv - d_dag * d_rinv;
            self.w = (self.w + self.w.transpose()) * 0.5;
            self.a = a - b * self.c;
            let pc = p * self.c;
            let rc = r_mat * self.c;
            self.q = cost.dxx + self.c.tr_mul(&rc) - pc - pc.transpose();
            self.set_constraint_terms(lq, &r_mat);
        }
        self.finish(lq, rho);
        Ok(())
    }

    /// What both projection paths copy unchanged: `B`, `Pᵀ`, `𝐫`, and a zero bias.
    fn copy_unprojected(&mut self, lq: &LqPoint<NX, NU>) {
        self.b = lq.flow.b;
        self.pt = lq.cost.dxu.transpose();
        self.r = lq.cost.du;
        self.bias.fill(0.0);
    }

    /// The projection without state-input constraints: `W = R⁻¹`, no `C̃`, `ẽ`.
    fn set_unconstrained(&mut self, lq: &LqPoint<NX, NU>, r_inv: &SMatrix<f64, NU, NU>) {
        self.a = lq.flow.a;
        self.q = lq.cost.dxx;
        self.qv = lq.cost.dx;
        self.w = *r_inv;
        self.c.fill(0.0);
        self.e.fill(0.0);
        self.cre.fill(0.0);
        self.ere = 0.0;
    }

    /// `q̃ = 𝐪 − C̃ᵀ𝐫`, `C̃ᵀRẽ` and `ẽᵀRẽ` from `C̃` and `ẽ`.
    fn set_constraint_terms(&mut self, lq: &LqPoint<NX, NU>, r_mat: &SMatrix<f64, NU, NU>) {
        self.qv = lq.cost.dx - self.c.tr_mul(&lq.cost.du);
        let re = r_mat * self.e;
        self.cre = self.c.tr_mul(&re);
        self.ere = self.e.dot(&re);
    }

    /// The state-only penalty `ρFᵀF`, `ρFᵀh` and `Q̃` made exactly symmetric.
    fn finish(&mut self, lq: &LqPoint<NX, NU>, rho: f64) {
        let st = &lq.state_eq;
        if st.count > 0 {
            self.q += st.f.tr_mul(&st.f) * rho;
            self.qv += st.f.tr_mul(&st.h) * rho;
        }
        self.q = (self.q + self.q.transpose()) * 0.5;
    }

    /// `self ← (1 − w) a + w b` for every field the Riccati right-hand side reads (`C̃` is only
    /// needed at grid points, by the controller update, and is not interpolated).
    #[inline]
    pub fn lerp_from(&mut self, a: &Self, b: &Self, w: f64) {
        let v = 1.0 - w;
        self.a = a.a * v + b.a * w;
        self.b = a.b * v + b.b * w;
        self.q = a.q * v + b.q * w;
        self.qv = a.qv * v + b.qv * w;
        self.pt = a.pt * v + b.pt * w;
        self.r = a.r * v + b.r * w;
        self.w = a.w * v + b.w * w;
        self.e = a.e * v + b.e * w;
        self.cre = a.cre * v + b.cre * w;
        self.ere = a.ere * v + b.ere * w;
        self.bias = a.bias * v + b.bias * w;
        self.w_rank = None;
    }

    /// Factorises `W = ZZᵀ` (a pivoted Cholesky factorisation) and forms `G = BZ`, for the low-rank forms
    /// of the discrete backward pass and of [`ControllerUpdate::compute`].
    pub fn factor_w(&mut self) {
        let r = factor_and_map(&self.w, &self.b, &mut self.w_factor, &mut self.bz);
        self.w_rank = Some(r);
    }
}

/// `Z` of `W = ZZᵀ` ([`low_rank_factor`]) and `G = BZ` in the first `r` columns of `z` and
/// `g`; returns `r`. `G` is summed over the nonzeros of `Z` (HyQ: most of each column).
pub(crate) fn factor_and_map<const NX: usize, const NU: usize>(
    w: &SMatrix<f64, NU, NU>,
    b: &SMatrix<f64, NX, NU>,
    z: &mut SMatrix<f64, NU, NU>,
    g: &mut SMatrix<f64, NX, NU>,
) -> usize {
    let r = low_rank_factor(w, z);
    for c in 0..r {
        let gc = &mut g.as_mut_slice()[c * NX..(c + 1) * NX];
        gc.fill(0.0);
        for (k, &zk) in z.column(c).iter().enumerate() {
            if zk != 0.0 {
                axpy(gc, zk, &b.as_slice()[k * NX..(k + 1) * NX]);
            }
        }
    }
    r
}

/// Diagonal left in the pivoted Cholesky factorisation of `W`, relative to its largest
/// diagonal entry, below which the remaining directions count as constrained (rounding).
const FACTOR_TOLERANCE: f64 = 1e-12;

/// A factor `Z` of the symmetric positive semi-definite `w` (`W = ZZᵀ` to rounding) in the
/// first `r` columns of `z`, by Cholesky factorisation with diagonal pivoting that stops where
/// the remaining diagonal falls below [`FACTOR_TOLERANCE`] of the largest; returns `r`, the
/// number of free input directions (HyQ in a trot: 10 of 24). A non-finite diagonal gives one
/// NaN column. Left-looking:
/// `z_k = (W e_p − Σ_{j<k} z_j z_j[p]) / √d_p` for the pivot `p` of largest remaining
/// diagonal `d`, then `d_i −= z_k[i]²`.
pub(crate) fn low_rank_factor<const N: usize>(
    w: &SMatrix<f64, N, N>,
    z: &mut SMatrix<f64, N, N>,
) -> usize {
    let mut d: [f64; N] = std::array::from_fn(|i| w[(i, i)]);
    if !d.iter().all(|v| v.is_finite()) {
        // Never drop a non-finite direction silently: a NaN factor makes the backward pass
        // report a non-finite value function.
        z.column_mut(0).fill(f64::NAN);
        return 1;
    }
    let largest = d.iter().fold(0.0f64, |m, &v| m.max(v));
    if largest <= 0.0 {
        return 0;
    }
    let floor = FACTOR_TOLERANCE * largest;
    let mut used = [false; N];
    for k in 0..N {
        let (mut p, mut best) = (N, floor);
        for (i, (&di, &u)) in d.iter().zip(&used).enumerate() {
            if !u && di > best {
                (p, best) = (i, di);
            }
        }
        if p == N {
            return k;
        }
        used[p] = true;
        let inv = 1.0 / best.sqrt();
        let (done, rest) = z.as_mut_slice().split_at_mut(k * N);
        let col = &mut rest[..N];
        col.copy_from_slice(&w.as_slice()[p * N..(p + 1) * N]);
        for zj in done.chunks_exact(N) {
            axpy(col, -zj[p], zj);
        }
        for (i, v) in col.iter_mut().enumerate() {
            // Pivoted rows are eliminated: exact zeros, so that G = BZ skips them.
            *v = if used[i] && i != p { 0.0 } else { *v * inv };
        }
        for (di, v) in d.iter_mut().zip(col.iter()) {
            *di -= v * v;
        }
    }
    N
}

/// `y ← y + a x` (equal lengths).
#[inline]
pub(crate) fn axpy(y: &mut [f64], a: f64, x: &[f64]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += a * x;
    }
}

/// `out ← a b` with nalgebra's own sequence of operations for `a.mul_to(b, out)`: each entry
/// `Σₖ a_ik b_kj` summed over `k` ascending, unfused, so bit for bit its result on finite data
/// (at most the sign of a zero entry differs: the sum starts from `0 + a_i0 b_0j`). Two columns
/// of the result at a time, so that each column of `a` is loaded once per pair: at 24 × 24,
/// compiled for AVX2, 0.8 µs against nalgebra's 1.5 µs on this project's machine.
#[inline(always)]
pub(crate) fn mul_to<const R: usize, const K: usize, const C: usize>(
    a: &SMatrix<f64, R, K>,
    b: &SMatrix<f64, K, C>,
    out: &mut SMatrix<f64, R, C>,
) {
    let (a, b, c) = (&a.data.0, &b.data.0, &mut out.data.0);
    let pairs = C / 2;
    for p in 0..pairs {
        let (j0, j1) = (2 * p, 2 * p + 1);
        let (mut y0, mut y1) = ([0.0; R], [0.0; R]);
        for (k, col) in a.iter().enumerate() {
            let (s0, s1) = (b[j0][k], b[j1][k]);
            for ((u, v), x) in y0.iter_mut().zip(y1.iter_mut()).zip(col) {
                *u += x * s0;
                *v += x * s1;
            }
        }
        c[j0] = y0;
        c[j1] = y1;
    }
    if C % 2 == 1 {
        let j = C - 1;
        let mut y = [0.0; R];
        for (k, col) in a.iter().enumerate() {
            let s = b[j][k];
            for (u, x) in y.iter_mut().zip(col) {
                *u += x * s;
            }
        }
        c[j] = y;
    }
}

/// `xᵀy` (equal lengths), four accumulators so that it vectorises.
#[inline]
pub(crate) fn dot(x: &[f64], y: &[f64]) -> f64 {
    let mut acc = [0.0; 4];
    let (xc, yc) = (x.chunks_exact(4), y.chunks_exact(4));
    let tail: f64 = xc
        .remainder()
        .iter()
        .zip(yc.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in xc.zip(yc) {
        for l in 0..4 {
            acc[l] += a[l] * b[l];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// The state of the Riccati-like equations: the value function's coefficients at one time.
#[derive(Clone, Debug, PartialEq)]
pub struct RiccatiState<const NX: usize> {
    /// `S`.
    pub s_mat: SMatrix<f64, NX, NX>,
    /// `𝐬`.
    pub s: SVector<f64, NX>,
    /// `𝐬ₑ`.
    pub se: SVector<f64, NX>,
    /// `s₀`.
    pub s0: f64,
}

impl<const NX: usize> Default for RiccatiState<NX> {
    fn default() -> Self {
        Self {
            s_mat: SMatrix::zeros(),
            s: SVector::zeros(),
            se: SVector::zeros(),
            s0: 0.0,
        }
    }
}

impl<const NX: usize> OdeState for RiccatiState<NX> {
    #[inline]
    fn set_zero(&mut self) {
        self.s_mat.fill(0.0);
        self.s.fill(0.0);
        self.se.fill(0.0);
        self.s0 = 0.0;
    }
    #[inline]
    fn copy_from(&mut self, o: &Self) {
        self.s_mat = o.s_mat;
        self.s = o.s;
        self.se = o.se;
        self.s0 = o.s0;
    }
    #[inline]
    fn axpy(&mut self, a: f64, x: &Self) {
        for (d, v) in self.s_mat.iter_mut().zip(x.s_mat.iter()) {
            *d += a * v;
        }
        self.s.axpy(a, &x.s, 1.0);
        self.se.axpy(a, &x.se, 1.0);
        self.s0 += a * x.s0;
    }
    #[inline]
    fn scaled_error(&self, y0: &Self, y1: &Self, atol: f64, rtol: f64) -> (f64, usize) {
        let sum = scaled_error_slice(
            self.s_mat.as_slice(),
            y0.s_mat.as_slice(),
            y1.s_mat.as_slice(),
            atol,
            rtol,
        ) + scaled_error_slice(
            self.s.as_slice(),
            y0.s.as_slice(),
            y1.s.as_slice(),
            atol,
            rtol,
        ) + scaled_error_slice(
            self.se.as_slice(),
            y0.se.as_slice(),
            y1.se.as_slice(),
            atol,
            rtol,
        ) + scaled_error_slice(&[self.s0], &[y0.s0], &[y1.s0], atol, rtol);
        (sum, NX * NX + 2 * NX + 1)
    }
    #[inline]
    fn is_finite(&self) -> bool {
        self.s_mat.iter().all(|v| v.is_finite())
            && self.s.iter().all(|v| v.is_finite())
            && self.se.iter().all(|v| v.is_finite())
            && self.s0.is_finite()
    }
}

/// Time derivative of the value function coefficients (module docs), for integration
/// backward in time.
#[inline]
pub fn riccati_rhs<const NX: usize, const NU: usize>(
    p: &ProjectedLq<NX, NU>,
    y: &RiccatiState<NX>,
    dy: &mut RiccatiState<NX>,
) {
    let m_mat = p.pt + p.b.tr_mul(&y.s_mat);
    let wm = p.w * m_mat;
    let at_s = p.a.tr_mul(&y.s_mat);
    dy.s_mat = m_mat.tr_mul(&wm) - at_s - at_s.transpose() - p.q;
    let m = p.r + p.b.tr_mul(&y.s);
    let me = p.b.tr_mul(&y.se);
    dy.s = wm.tr_mul(&m) - p.a.tr_mul(&y.s) - p.qv - y.s_mat * p.bias;
    dy.se = wm.tr_mul(&me) + m_mat.tr_mul(&p.e) - p.a.tr_mul(&y.se) - p.cre;
    let mt = m + me;
    // Without the nominal cost-to-go, which the solver adds from the rollout (module docs).
    dy.s0 = 0.5 * mt.dot(&(p.w * mt)) - 0.5 * p.ere + p.e.dot(&mt) - (y.s + y.se).dot(&p.bias);
}

/// Controller update at one point: feedback `L`, feedforward increment `l` and constraint
/// correction `lₑ` (module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerUpdate<const NX: usize, const NU: usize> {
    /// `L`.
    pub gain: SMatrix<f64, NU, NX>,
    /// `l` (scaled by the step α).
    pub l: SVector<f64, NU>,
    /// `lₑ` (not scaled).
    pub le: SVector<f64, NU>,
    /// The step's input at the nominal state without `αl`: `ū + lₑ` (set by the solver once
    /// the nominal is known, see [`ControllerUpdate::set_feedforward`]).
    pub ff: SVector<f64, NU>,
}

impl<const NX: usize, const NU: usize> Default for ControllerUpdate<NX, NU> {
    fn default() -> Self {
        Self {
            gain: SMatrix::zeros(),
            l: SVector::zeros(),
            le: SVector::zeros(),
            ff: SVector::zeros(),
        }
    }
}

impl<const NX: usize, const NU: usize> ControllerUpdate<NX, NU> {
    /// Lines 31–32 of Algorithm 1 from the projected data and value function of one point.
    #[inline]
    pub fn compute(&mut self, p: &ProjectedLq<NX, NU>, v: &RiccatiState<NX>) {
        if let Some(r) = p.w_rank {
            self.compute_low_rank(p, v, r);
            return;
        }
        // (WM)ᵀ = MᵀW since W is symmetric; W M is the same product the Riccati takes. Bᵀ S
        // as a transpose and a plain product: nalgebra's `tr_mul` takes a dot product per
        // entry, ~1.7× slower at 24 × 24.
        let m_mat = p.pt + p.b.transpose() * v.s_mat;
        self.gain = -(p.w * m_mat) - p.c;
        self.l = -(p.w * (p.r + p.b.tr_mul(&v.s)));
        self.le = -(p.w * p.b.tr_mul(&v.se)) - p.e;
    }

    /// [`ControllerUpdate::compute`] with `W = ZZᵀ` (`r` columns) and `G = BZ`:
    /// `L = −Z(GᵀS + ZᵀPᵀ) − C̃`, `l = −Z(Zᵀ𝐫 + Gᵀ𝐬)`, `lₑ = −ZGᵀ𝐬ₑ − ẽ`, about `2 NX NU r`
    /// multiplications against `2 NX NU²` for the dense products.
    fn compute_low_rank(&mut self, p: &ProjectedLq<NX, NU>, v: &RiccatiState<NX>, r: usize) {
        let z = p.w_factor.as_slice();
        let g = p.bz.as_slice();
        let cross = !p.pt.iter().all(|&x| x == 0.0);
        // K = GᵀS + ZᵀPᵀ (r × NX), by rows: row c of GᵀS is (S g_c)ᵀ (S is symmetric), summed
        // over the nonzeros of g_c as columns of S (HyQ: G = BZ has about half its entries
        // zero), which vectorises where a dot per entry does not.
        let mut k = SMatrix::<f64, NU, NX>::zeros();
        let s = v.s_mat.as_slice();
        let mut sg = [0.0; NX];
        for c in 0..r {
            let gc = &g[c * NX..(c + 1) * NX];
            let zc = &z[c * NU..(c + 1) * NU];
            sg.fill(0.0);
            for (i, &gi) in gc.iter().enumerate() {
                if gi != 0.0 {
                    axpy(&mut sg, gi, &s[i * NX..(i + 1) * NX]);
                }
            }
            for (j, &v) in sg.iter().enumerate() {
                let mut kj = v;
                if cross {
                    kj += dot(zc, &p.pt.as_slice()[j * NU..(j + 1) * NU]);
                }
                k[(c, j)] = kj;
            }
        }
        // L = −ZK − C̃, column by column.
        for j in 0..NX {
            let col = &mut self.gain.as_mut_slice()[j * NU..(j + 1) * NU];
            for (y, c) in col.iter_mut().zip(&p.c.as_slice()[j * NU..(j + 1) * NU]) {
                *y = -c;
            }
            for c in 0..r {
                axpy(col, -k[(c, j)], &z[c * NU..(c + 1) * NU]);
            }
        }
        self.l.fill(0.0);
        self.le.copy_from(&p.e);
        self.le.neg_mut();
        for c in 0..r {
            let gc = &g[c * NX..(c + 1) * NX];
            let zc = &z[c * NU..(c + 1) * NU];
            let a = dot(zc, p.r.as_slice()) + dot(gc, v.s.as_slice());
            axpy(self.l.as_mut_slice(), -a, zc);
            axpy(self.le.as_mut_slice(), -dot(gc, v.se.as_slice()), zc);
        }
    }

    /// `ū + lₑ` at the nominal point `(x̄, ū)`: the policy of the step is then
    /// `u = ū + lₑ + αl + L (x − x̄)`, each term linear in time between grid points.
    #[inline]
    pub fn set_feedforward(&mut self, u: &SVector<f64, NU>) {
        self.ff = u + self.le;
    }
}

#[cfg(test)]
pub(crate) mod tests {
    //! The kernels against the paper's formulas computed densely and independently (explicit
    //! inverses of dynamic matrices, `D† = R⁻¹Dᵀ(DR⁻¹Dᵀ)⁻¹` and `R̃ = (I − D̃)ᵀR(I − D̃)` as
    //! printed), on seeded random data.
    use super::*;
    use nalgebra::DMatrix;

    #[test]
    fn mul_to_is_nalgebras_product_bit_for_bit() {
        fn check<const R: usize, const K: usize, const C: usize>(rng: &mut Rng) {
            let mut a: SMatrix<f64, R, K> = rng.mat(3.0);
            let b: SMatrix<f64, K, C> = rng.mat(1e3);
            // Exact zeros and a subnormal, as the structured data has them.
            a[(0, 0)] = 0.0;
            a[(R - 1, K - 1)] = 1e-310;
            let (mut ours, mut theirs) = (SMatrix::zeros(), SMatrix::zeros());
            a.mul_to(&b, &mut theirs);
            let same = |ours: &SMatrix<f64, R, C>| {
                ours.iter()
                    .zip(theirs.iter())
                    .all(|(x, y)| x.to_bits() == y.to_bits())
            };
            mul_to(&a, &b, &mut ours);
            assert!(same(&ours), "{R}x{K}x{C}: {}", (ours - theirs).amax());
            // The copy the discrete pass runs on AVX2 processors.
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                #[target_feature(enable = "avx2")]
                unsafe fn avx2<const R: usize, const K: usize, const C: usize>(
                    a: &SMatrix<f64, R, K>,
                    b: &SMatrix<f64, K, C>,
                    out: &mut SMatrix<f64, R, C>,
                ) {
                    mul_to(a, b, out);
                }
                let mut wide = SMatrix::zeros();
                // SAFETY: the processor supports the enabled feature (checked just above).
                unsafe { avx2(&a, &b, &mut wide) };
                assert!(same(&wide), "AVX2 {R}x{K}x{C}: {}", (wide - theirs).amax());
            }
        }
        let mut rng = Rng(11);
        for _ in 0..20 {
            check::<24, 24, 24>(&mut rng);
            check::<7, 5, 3>(&mut rng);
            check::<1, 9, 2>(&mut rng);
            check::<6, 6, 1>(&mut rng);
        }
    }

    /// A tiny seeded generator (splitmix64), uniform in [−1, 1).
    pub(crate) struct Rng(pub u64);
    impl Rng {
        pub(crate) fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        }
        pub(crate) fn mat<const R: usize, const C: usize>(&mut self, k: f64) -> SMatrix<f64, R, C> {
            SMatrix::from_fn(|_, _| k * self.next())
        }
    }

    /// A random LQ point with `nc` state-input equalities and `R`, `Q` positive definite.
    pub(crate) fn random_point<const NX: usize, const NU: usize>(
        rng: &mut Rng,
        nc: usize,
    ) -> LqPoint<NX, NU> {
        let mut lq = LqPoint::<NX, NU>::new(0);
        lq.flow.a = rng.mat(1.0);
        lq.flow.b = rng.mat(1.0);
        let r: SMatrix<f64, NU, NU> = rng.mat(1.0);
        lq.cost.duu = r * r.transpose() + SMatrix::identity() * 0.5;
        let q: SMatrix<f64, NX, NX> = rng.mat(1.0);
        lq.cost.dxx = q * q.transpose();
        lq.cost.dxu = rng.mat(0.3);
        lq.cost.dx = rng.mat(1.0);
        lq.cost.du = rng.mat(1.0);
        lq.state_input_eq.count = nc;
        for i in 0..nc {
            for j in 0..NX {
                lq.state_input_eq.c[(i, j)] = rng.next();
            }
            for j in 0..NU {
                lq.state_input_eq.d[(i, j)] = rng.next() + if i == j { 2.0 } else { 0.0 };
            }
            lq.state_input_eq.e[i] = rng.next();
        }
        lq
    }

    pub(crate) fn random_state<const NX: usize>(rng: &mut Rng) -> RiccatiState<NX> {
        let s: SMatrix<f64, NX, NX> = rng.mat(1.0);
        RiccatiState {
            s_mat: s * s.transpose(),
            s: rng.mat(1.0),
            se: rng.mat(1.0),
            s0: rng.next(),
        }
    }

    fn dense<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> DMatrix<f64> {
        DMatrix::from_fn(R, C, |i, j| m[(i, j)])
    }

    fn close(a: &DMatrix<f64>, b: &DMatrix<f64>, tol: f64, what: &str) {
        let scale = b.abs().max().max(1.0);
        let err = (a - b).abs().max();
        assert!(
            err <= tol * scale,
            "{what}: error {err:e} (scale {scale:e})"
        );
    }

    fn identities_hold<const NX: usize, const NU: usize>(nc: usize, seed: u64) {
        let mut rng = Rng(seed);
        let mut lq = random_point::<NX, NU>(&mut rng, nc);
        if seed.is_multiple_of(3) {
            lq.cost.duu = SMatrix::from_diagonal(&lq.cost.duu.diagonal());
        }
        let mut p = ProjectedLq::<NX, NU>::default();
        p.project(&lq, 0.0).unwrap();
        let r = lq.cost.duu;
        // W symmetric.
        assert!((p.w - p.w.transpose()).abs().max() <= 1e-12 * p.w.abs().max());
        // I − D̃ = W R; R̃ = (I − D̃)ᵀR(I − D̃) = R(I − D̃); D W = 0; W R W = W.
        let proj = p.w * r;
        let r_tilde = proj.transpose() * r * proj;
        let lhs = dense(&r_tilde);
        close(&lhs, &dense(&(r * proj)), 1e-10, "R̃ = R(I − D̃)");
        let dw = lq.state_input_eq.d * p.w;
        close(
            &DMatrix::from_fn(nc, NU, |i, j| dw[(i, j)]),
            &DMatrix::zeros(nc, NU),
            1e-10,
            "D W = 0",
        );
        close(&dense(&(p.w * r * p.w)), &dense(&p.w), 1e-10, "W R W = W");
        // The projected input satisfies the linearised constraints: D(−C̃δx − ẽ) = −(Cδx + e).
        let dc = lq.state_input_eq.d * p.c;
        let de = lq.state_input_eq.d * p.e;
        for i in 0..nc {
            for j in 0..NX {
                assert!((dc[(i, j)] - lq.state_input_eq.c[(i, j)]).abs() < 1e-10);
            }
            assert!((de[i] - lq.state_input_eq.e[i]).abs() < 1e-10);
        }
    }

    #[test]
    fn projection_identities_hold() {
        for seed in 0..20 {
            identities_hold::<6, 4>(seed as usize % 4, seed);
            identities_hold::<24, 24>(14, 100 + seed);
        }
        identities_hold::<24, 24>(0, 7);
        identities_hold::<24, 24>(24 - 1, 8);
    }

    /// A random point with HyQ's structure: diagonal `R`, sparse `B`, `C`, `D` (about half the
    /// entries exactly zero), `P = 0` unless `cross`.
    fn random_structured_point<const NX: usize, const NU: usize>(
        rng: &mut Rng,
        nc: usize,
        cross: bool,
    ) -> LqPoint<NX, NU> {
        let mut lq = random_point::<NX, NU>(rng, nc);
        lq.cost.duu = SMatrix::from_diagonal(&lq.cost.duu.diagonal());
        if !cross {
            lq.cost.dxu.fill(0.0);
        }
        let mut sparsify = |m: &mut [f64]| {
            for v in m.iter_mut() {
                if rng.next() < 0.0 {
                    *v = 0.0;
                }
            }
        };
        sparsify(lq.flow.b.as_mut_slice());
        sparsify(lq.state_input_eq.c.as_mut_slice());
        // Keep D's diagonal so the rows stay independent.
        let mut d = lq.state_input_eq.d;
        sparsify(d.as_mut_slice());
        for i in 0..nc {
            d[(i, i)] = lq.state_input_eq.d[(i, i)];
        }
        lq.state_input_eq.d = d;
        lq
    }

    /// A random point shaped like a HyQ trot's: diagonal `R`, `ns` singleton constraint rows
    /// (one nonzero, in a column of its own, `C`'s row zero as for a force held at zero), `nd`
    /// rows coupled over the last `NU / 2` columns, the remaining columns free.
    fn legged_point<const NX: usize, const NU: usize>(
        rng: &mut Rng,
        ns: usize,
        nd: usize,
    ) -> LqPoint<NX, NU> {
        let mut lq = random_structured_point::<NX, NU>(rng, ns + nd, false);
        let eq = &mut lq.state_input_eq;
        eq.d.fill(0.0);
        let half = NU / 2;
        for i in 0..ns {
            // Spread over the first half (a stance foot's forces stay free between them).
            let j = (i * half) / ns.max(1);
            eq.d[(i, j)] = 1.0 + rng.next().abs();
            eq.c.row_mut(i).fill(0.0);
        }
        for i in ns..ns + nd {
            for j in half..NU {
                eq.d[(i, j)] = rng.next();
            }
        }
        lq
    }

    /// `project` (the sparse path for a diagonal `R`) against `project_dense` to rounding.
    fn sparse_matches_dense<const NX: usize, const NU: usize>(lq: &LqPoint<NX, NU>, what: &str) {
        let (mut fast, mut slow) = (ProjectedLq::default(), ProjectedLq::default());
        fast.project(lq, 3.0).unwrap();
        slow.project_dense(lq, 3.0).unwrap();
        let check = |a: DMatrix<f64>, b: DMatrix<f64>, name: &str| {
            close(&a, &b, 1e-10, &format!("{name} {what}"))
        };
        check(dense(&fast.a), dense(&slow.a), "Ã");
        check(dense(&fast.q), dense(&slow.q), "Q̃");
        check(dense(&fast.qv), dense(&slow.qv), "q̃");
        check(dense(&fast.w), dense(&slow.w), "W");
        check(dense(&fast.c), dense(&slow.c), "C̃");
        check(dense(&fast.e), dense(&slow.e), "ẽ");
        check(dense(&fast.cre), dense(&slow.cre), "C̃ᵀRẽ");
        let scalar = |v: f64| DMatrix::from_element(1, 1, v);
        check(scalar(fast.ere), scalar(slow.ere), "ẽᵀRẽ");
        // Copied unchanged.
        assert_eq!(
            (fast.b, fast.pt, fast.r),
            (slow.b, slow.pt, slow.r),
            "{what}"
        );
        assert!(
            fast.q == fast.q.transpose() && fast.w == fast.w.transpose(),
            "{what}"
        );
    }

    fn random_sparse_matches_dense<const NX: usize, const NU: usize>(nc: usize, seed: u64) {
        let mut rng = Rng(seed);
        let mut lq = random_structured_point::<NX, NU>(&mut rng, nc, seed % 4 == 1);
        if seed % 5 == 2 {
            lq.state_eq.count = 1;
            lq.state_eq.f = rng.mat(1.0);
            lq.state_eq.h = rng.mat(1.0);
        }
        sparse_matches_dense(&lq, &format!("NX {NX}, NU {NU}, nc {nc}, seed {seed}"));
    }

    #[test]
    fn the_sparse_projection_equals_the_dense_one() {
        for seed in 0..40 {
            random_sparse_matches_dense::<24, 24>(
                [0, 1, 7, 14, 18, 23, 24][seed as usize % 7],
                seed,
            );
            random_sparse_matches_dense::<6, 4>(seed as usize % 5, seed);
            random_sparse_matches_dense::<5, 3>(seed as usize % 4, seed);
            random_sparse_matches_dense::<4, 1>(seed as usize % 2, seed);
            random_sparse_matches_dense::<9, 10>(seed as usize % 11, seed);
            random_sparse_matches_dense::<12, 17>(seed as usize % 18, seed);
        }
        // The three kinds of column at once: a trot's 6 + 8 rows, a stance's 0 + 12, a swing
        // of all four feet's 12 + 4, and singletons alone.
        for seed in 0..20 {
            for (ns, nd) in [(6, 8), (0, 12), (12, 4), (5, 0), (1, 1)] {
                let mut rng = Rng(1000 + seed);
                let lq = legged_point::<24, 24>(&mut rng, ns, nd);
                sparse_matches_dense(&lq, &format!("legged ns {ns}, nd {nd}, seed {seed}"));
            }
        }
    }

    #[test]
    fn the_sparse_projection_fails_where_the_dense_one_does() {
        let mut rng = Rng(5);
        let mut lq = random_structured_point::<6, 4>(&mut rng, 2, false);
        let mut p = ProjectedLq::default();
        for bad in [0.0, -1.0, f64::NAN] {
            let mut l = lq.clone();
            l.cost.duu[(2, 2)] = bad;
            assert_eq!(p.project(&l, 0.0), Err(ProjectionFailure::InputCost));
            assert_eq!(p.project_dense(&l, 0.0), Err(ProjectionFailure::InputCost));
        }
        // A NaN in D, in a singleton row and in a coupled one.
        for (i, j) in [(0, 0), (1, 1)] {
            let mut l = lq.clone();
            l.state_input_eq.d.row_mut(0).fill(0.0);
            l.state_input_eq.d[(0, 0)] = 1.0;
            l.state_input_eq.d[(i, j)] = f64::NAN;
            assert_eq!(p.project(&l, 0.0), Err(ProjectionFailure::Constraints));
            assert_eq!(
                p.project_dense(&l, 0.0),
                Err(ProjectionFailure::Constraints)
            );
        }
        // Dependent rows.
        for j in 0..4 {
            lq.state_input_eq.d[(1, j)] = 2.0 * lq.state_input_eq.d[(0, j)];
        }
        assert_eq!(p.project(&lq, 0.0), Err(ProjectionFailure::Constraints));
        assert_eq!(
            p.project_dense(&lq, 0.0),
            Err(ProjectionFailure::Constraints)
        );
    }

    /// `riccati_rhs` against the paper's lines 11–26 computed densely from the unprojected data.
    fn rhs_matches_dense<const NX: usize, const NU: usize>(nc: usize, seed: u64, bias: bool) {
        let mut rng = Rng(seed);
        let mut lq = random_point::<NX, NU>(&mut rng, nc);
        if seed.is_multiple_of(3) {
            // A diagonal R and no cross term: the projection's fast paths.
            lq.cost.duu = SMatrix::from_diagonal(&lq.cost.duu.diagonal());
            lq.cost.dxu.fill(0.0);
        }
        let y = random_state::<NX>(&mut rng);
        let mut p = ProjectedLq::<NX, NU>::default();
        p.project(&lq, 0.0).unwrap();
        let d: SVector<f64, NX> = if bias { rng.mat(1.0) } else { SVector::zeros() };
        p.bias = d;
        let mut dy = RiccatiState::default();
        riccati_rhs(&p, &y, &mut dy);

        let (a, b) = (dense(&lq.flow.a), dense(&lq.flow.b));
        let (q, r, pm) = (
            dense(&lq.cost.dxx),
            dense(&lq.cost.duu),
            dense(&lq.cost.dxu),
        );
        let (qv, rv) = (dense(&lq.cost.dx), dense(&lq.cost.du));
        let eq = &lq.state_input_eq;
        let dd = DMatrix::from_fn(nc, NU, |i, j| eq.d[(i, j)]);
        let cc = DMatrix::from_fn(nc, NX, |i, j| eq.c[(i, j)]);
        let ee = DMatrix::from_fn(nc, 1, |i, _| eq.e[i]);
        let r_inv = r.clone().try_inverse().unwrap();
        let d_dag = if nc > 0 {
            &r_inv * dd.transpose() * (&dd * &r_inv * dd.transpose()).try_inverse().unwrap()
        } else {
            DMatrix::zeros(NU, 0)
        };
        let c_t = &d_dag * &cc;
        let d_t = &d_dag * &dd;
        let e_t = &d_dag * &ee;
        let a_t = &a - &b * &c_t;
        let q_t = &q + c_t.transpose() * &r * &c_t - &pm * &c_t - (&pm * &c_t).transpose();
        let qv_t = &qv - c_t.transpose() * &rv;
        let i_d = DMatrix::identity(NU, NU) - &d_t;
        let r_t = i_d.transpose() * &r * &i_d;
        let (s_mat, s, se) = (dense(&y.s_mat), dense(&y.s), dense(&y.se));
        let dv = dense(&d);
        let l_t = &r_inv * (pm.transpose() + b.transpose() * &s_mat);
        let minus_s_dot =
            &q_t + a_t.transpose() * &s_mat + &s_mat * &a_t - l_t.transpose() * &r_t * &l_t;
        let minus_sv_dot = a_t.transpose() * &s
            - l_t.transpose() * &r_t * &r_inv * (&rv + b.transpose() * &s)
            + &qv_t
            + &s_mat * &dv;
        let minus_se_dot = a_t.transpose() * &se
            - l_t.transpose() * &r_t * &r_inv * b.transpose() * &se
            + (&c_t - &l_t).transpose() * &r * &e_t;
        close(&dense(&dy.s_mat), &(-minus_s_dot), 1e-9, "dS/dt");
        close(&dense(&dy.s), &(-minus_sv_dot), 1e-9, "ds/dt");
        close(&dense(&dy.se), &(-minus_se_dot), 1e-9, "dse/dt");
        // s₀ without the nominal cost: ½ mᵀWm − ½ ẽᵀRẽ + ẽᵀm − (𝐬 + 𝐬ₑ)ᵀd, W = R⁻¹R̃R⁻¹.
        let m = &rv + b.transpose() * (&s + &se);
        let w = &r_inv * &r_t * &r_inv;
        let s0_dot = 0.5 * (m.transpose() * &w * &m)[0] - 0.5 * (e_t.transpose() * &r * &e_t)[0]
            + (e_t.transpose() * &m)[0]
            - ((&s + &se).transpose() * &dv)[0];
        assert!(
            (dy.s0 - s0_dot).abs() <= 1e-9 * s0_dot.abs().max(1.0),
            "ds0/dt {} vs {s0_dot}",
            dy.s0
        );
    }

    #[test]
    fn riccati_rhs_matches_the_dense_unprojected_formula() {
        for seed in 0..10 {
            rhs_matches_dense::<6, 4>(seed as usize % 4, seed, seed % 2 == 0);
            rhs_matches_dense::<24, 24>(14, 50 + seed, seed % 2 == 1);
        }
        rhs_matches_dense::<24, 24>(0, 99, true);
    }

    fn low_rank_update_matches_dense<const NX: usize, const NU: usize>(nc: usize, seed: u64) {
        let mut rng = Rng(seed);
        let lq = random_point::<NX, NU>(&mut rng, nc);
        let mut p = ProjectedLq::<NX, NU>::default();
        p.project(&lq, 0.0).unwrap();
        let v = random_state::<NX>(&mut rng);
        let mut dense = ControllerUpdate::default();
        dense.compute(&p, &v);
        p.factor_w();
        assert_eq!(p.w_rank, Some(NU - nc));
        let mut low = ControllerUpdate::default();
        low.compute(&p, &v);
        let rel = |a: &[f64], b: &[f64]| {
            let scale = b.iter().fold(1.0f64, |m, x| m.max(x.abs()));
            a.iter()
                .zip(b)
                .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
                / scale
        };
        for (what, a, b) in [
            ("gain", low.gain.as_slice(), dense.gain.as_slice()),
            ("l", low.l.as_slice(), dense.l.as_slice()),
            ("le", low.le.as_slice(), dense.le.as_slice()),
        ] {
            assert!(
                rel(a, b) < 1e-11,
                "{what}, nc {nc}, seed {seed}: {:e}",
                rel(a, b)
            );
        }
        // A new projection drops the factor: the dense path again.
        p.project(&lq, 0.0).unwrap();
        assert_eq!(p.w_rank, None);
    }

    #[test]
    fn the_low_rank_controller_update_equals_the_dense_one() {
        for seed in 0..8 {
            // random_point has a cross term P ≠ 0.
            low_rank_update_matches_dense::<6, 4>(seed as usize % 4, seed);
            low_rank_update_matches_dense::<24, 24>(14, 30 + seed);
        }
    }
}
