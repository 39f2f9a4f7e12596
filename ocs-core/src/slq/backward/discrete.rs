//! The discrete backward pass: one stiff-stable step of the Riccati-like equations per grid
//! segment, no step-size control.
//!
//! **The equations in reduced form.** Completing the square in `M = Pᵀ + BᵀS` of
//! [`riccati`](crate::slq::riccati) (`MᵀWM = PWPᵀ + FᵀS + SF + SES` with `F = BWPᵀ`) gives,
//! with the per-point data
//!
//! ```text
//! Â = Ã − BWPᵀ,   Q̂ = Q̃ − PWPᵀ,   E = BWBᵀ  (symmetric, ⪰ 0),
//! b_r = BWr,   l_s = PWr − q̃,   b_e = Bẽ,   l_e = Pẽ − C̃ᵀRẽ,
//! ```
//!
//! the same right-hand side as [`riccati_rhs`](crate::slq::riccati::riccati_rhs) (σ = 𝐬 + 𝐬ₑ):
//!
//! ```text
//! Ṡ  = −ÂᵀS − SÂ − Q̂ + SES
//! ṡ  = −Âᵀ𝐬 − S d + l_s + S(E𝐬 + b_r)
//! ṡₑ = −Âᵀ𝐬ₑ + S b_e + l_e + SE𝐬ₑ
//! ṡ₀ = ẽᵀr − ½ẽᵀRẽ + b_eᵀσ − σᵀd + ½rᵀWr + b_rᵀσ + ½σᵀEσ.
//! ```
//!
//! The stiffness (HyQ: `Q ~ 10³` against `R ~ 10⁻³`, so `E` is large) sits entirely in the last
//! terms of each line, the control part `C`; the rest, `L`, is linear in the value function
//! with the open-loop-like drift `Â`.
//!
//! **The step (Strang splitting).** Over a segment `[t_k, t_{k+1}]` of length `h`, backward:
//! half a step of `C` solved exactly with the data at `t_{k+1}`, a full step of `L` (`S` by one
//! Heun step from the data at `t_{k+1}` to that at `t_k`, the vectors by two Heun half steps
//! through the midpoint data, [`linear_step`]), half a step of `C` with the data at `t_k`. The
//! composition is symmetric and each part second-order in its data (the trapezoidal rule in
//! time), so the step is second-order accurate in `h` and the discrete pass converges to the
//! continuous one as the grid is refined (tested). The exact flow of `C` over a backward time
//! `τ`, with `Y = I + τSE`:
//!
//! ```text
//! S ← Y⁻¹S = S(I + τES)⁻¹,   𝐬 ← Y⁻¹(𝐬 − τ S b_r),   𝐬ₑ ← Y⁻¹𝐬ₑ,
//! s₀ ← s₀ − τ (H(σ) − ½ τ gᵀ S⁺ g),   H(σ) = ½rᵀWr + b_rᵀσ + ½σᵀEσ,  g = Eσ + b_r
//! ```
//!
//! (`S⁺` the new `S`; the `s₀` line is the exact minimum of the control sub-problem, by the
//! push-through identity). `S(I + τES)⁻¹` is the discrete Riccati map: it keeps `S` symmetric
//! positive semi-definite for any `τ` (unconditionally stable where the explicit integrator
//! needs steps below the closed loop's time constant).
//!
//! **Low rank.** `E = BWBᵀ` has the rank `r` of `W`, the number of free input directions (HyQ
//! in a trot: 10 of 24, the contact constraints fix the rest). Each point factorises `W = ZZᵀ`
//! once (pivoted Cholesky) and keeps `G = BZ` (`NX × r`), so `E = GGᵀ` and `Y⁻¹` follows from
//! an `r × r` Cholesky factorisation ([`control_step`]). A segment then costs two `NX³`
//! products (`ÂᵀS` in the two evaluations of `L`) and about `5 NX² r` for the two control
//! steps, where the adaptive Dormand–Prince pass takes six or more evaluations of the
//! continuous right-hand side.

use super::{non_finite_value, Charges};
use crate::integrate::{IntegrationStats, OdeState};
use crate::problem::{SwitchedSystem, TerminalQuadratic};
#[cfg(test)]
use crate::slq::riccati::low_rank_factor;
use crate::slq::riccati::{axpy, dot, factor_and_map, mul_to, ProjectedLq, RiccatiState};
use crate::slq::SolverError;
use crate::trajectory::Trajectory;
use nalgebra::{SMatrix, SVector};

/// The reduced data of one point (module docs).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ReducedLq<const NX: usize, const NU: usize> {
    /// `Âᵀ`, stored transposed: every product takes it from the left.
    pub at: SMatrix<f64, NX, NX>,
    pub q: SMatrix<f64, NX, NX>,
    /// `G = BZ` in its first `rank` columns, `E = GGᵀ` (`W = ZZᵀ`, module docs).
    pub g: SMatrix<f64, NX, NU>,
    /// Free input directions: the rank of `W`.
    pub rank: usize,
    pub br: SVector<f64, NX>,
    pub ls: SVector<f64, NX>,
    pub be: SVector<f64, NX>,
    pub le: SVector<f64, NX>,
    pub bias: SVector<f64, NX>,
    /// `½rᵀWr`.
    pub half_rwr: f64,
    /// `ẽᵀr − ½ẽᵀRẽ`.
    pub er: f64,
}

impl<const NX: usize, const NU: usize> Default for ReducedLq<NX, NU> {
    fn default() -> Self {
        Self {
            at: SMatrix::zeros(),
            q: SMatrix::zeros(),
            g: SMatrix::zeros(),
            rank: 0,
            br: SVector::zeros(),
            ls: SVector::zeros(),
            be: SVector::zeros(),
            le: SVector::zeros(),
            bias: SVector::zeros(),
            half_rwr: 0.0,
            er: 0.0,
        }
    }
}

impl<const NX: usize, const NU: usize> ReducedLq<NX, NU> {
    /// From the projected data of a point.
    #[inline(always)]
    pub fn assign(&mut self, p: &ProjectedLq<NX, NU>) {
        if let Some(r) = p.w_rank {
            self.rank = r;
            self.g.as_mut_slice()[..r * NX].copy_from_slice(&p.bz.as_slice()[..r * NX]);
        } else {
            let mut z = SMatrix::<f64, NU, NU>::zeros();
            self.rank = factor_and_map(&p.w, &p.b, &mut z, &mut self.g);
        }
        let wr = p.w * p.r;
        self.br = p.b * wr;
        p.b.mul_to(&p.e, &mut self.be);
        if all_zero(p.pt.as_slice()) {
            // No state-input cross term (HyQ): Â = Ã, Q̂ = Q̃.
            p.a.transpose_to(&mut self.at);
            self.q.copy_from(&p.q);
            self.ls.copy_from(&p.qv);
            self.ls.neg_mut();
            self.le.copy_from(&p.cre);
            self.le.neg_mut();
        } else {
            let bw = p.b * p.w;
            let pw = p.pt.transpose() * p.w;
            (p.a - bw * p.pt).transpose_to(&mut self.at);
            self.q = p.q - pw * p.pt;
            symmetrize(&mut self.q);
            self.ls = pw * p.r - p.qv;
            self.le = p.pt.tr_mul(&p.e) - p.cre;
        }
        self.bias = p.bias;
        self.half_rwr = 0.5 * p.r.dot(&wr);
        self.er = p.e.dot(&p.r) - 0.5 * p.ere;
    }

    /// `self ← ½(a + b)` in the fields the linear part reads.
    #[inline(always)]
    fn midpoint_linear(&mut self, a: &Self, b: &Self) {
        mean_to(&a.at, &b.at, &mut self.at);
        mean_to(&a.ls, &b.ls, &mut self.ls);
        mean_to(&a.le, &b.le, &mut self.le);
        mean_to(&a.be, &b.be, &mut self.be);
        mean_to(&a.bias, &b.bias, &mut self.bias);
        self.er = 0.5 * (a.er + b.er);
    }

    /// The free columns of `G`.
    #[inline]
    fn free(&self) -> &[f64] {
        &self.g.as_slice()[..self.rank * NX]
    }

    /// `Gᵀv` into the first `rank` entries of `out`.
    #[inline]
    fn gt_mul(&self, v: &SVector<f64, NX>, out: &mut SVector<f64, NU>) {
        for (o, g) in out.iter_mut().zip(self.free().chunks_exact(NX)) {
            *o = dot(g, v.as_slice());
        }
    }

    /// `E v = G(Gᵀv)`.
    #[cfg(test)]
    fn e_mul(&self, v: &SVector<f64, NX>) -> SVector<f64, NX> {
        let mut gv = SVector::<f64, NU>::zeros();
        self.gt_mul(v, &mut gv);
        let mut out = SVector::<f64, NX>::zeros();
        for (c, g) in self.free().chunks_exact(NX).enumerate() {
            axpy(out.as_mut_slice(), gv[c], g);
        }
        out
    }

    /// `E = GGᵀ`, densely (the fallback of the control step, and tests).
    fn e_dense(&self) -> SMatrix<f64, NX, NX> {
        let mut e = SMatrix::<f64, NX, NX>::zeros();
        for g in self.free().chunks_exact(NX) {
            for (j, col) in e.as_mut_slice().chunks_exact_mut(NX).enumerate() {
                axpy(col, g[j], g);
            }
        }
        e
    }
}

/// Whether every entry is ±0 (a NaN is not), branch-free so that it vectorises.
#[inline]
fn all_zero(v: &[f64]) -> bool {
    v.iter().fold(0u64, |acc, x| acc | (x.to_bits() << 1)) == 0
}

/// `out ← ½(a + b)`, in place.
#[inline]
fn mean_to<const R: usize, const C: usize>(
    a: &SMatrix<f64, R, C>,
    b: &SMatrix<f64, R, C>,
    out: &mut SMatrix<f64, R, C>,
) {
    for ((o, x), y) in out.iter_mut().zip(a.iter()).zip(b.iter()) {
        *o = (x + y) * 0.5;
    }
}

/// `m ← ½(m + mᵀ)`, in place.
#[inline]
fn symmetrize<const N: usize>(m: &mut SMatrix<f64, N, N>) {
    for j in 0..N {
        for i in 0..j {
            let v = (m[(i, j)] + m[(j, i)]) * 0.5;
            m[(i, j)] = v;
            m[(j, i)] = v;
        }
    }
}

/// The continuous right-hand side in reduced form (module docs): equal to
/// [`riccati_rhs`](crate::slq::riccati::riccati_rhs) on the same point.
#[cfg(test)]
pub(crate) fn reduced_rhs<const NX: usize, const NU: usize>(
    d: &ReducedLq<NX, NU>,
    y: &RiccatiState<NX>,
    dy: &mut RiccatiState<NX>,
) {
    linear_rhs(d, y, dy);
    let es = d.e_dense() * y.s_mat;
    dy.s_mat += y.s_mat * es;
    dy.s += y.s_mat * (d.e_mul(&y.s) + d.br);
    dy.se += y.s_mat * d.e_mul(&y.se);
    let sigma = y.s + y.se;
    dy.s0 += d.half_rwr + d.br.dot(&sigma) + 0.5 * sigma.dot(&d.e_mul(&sigma));
}

/// The linear part `L` of the right-hand side (module docs).
#[cfg(test)]
fn linear_rhs<const NX: usize, const NU: usize>(
    d: &ReducedLq<NX, NU>,
    y: &RiccatiState<NX>,
    dy: &mut RiccatiState<NX>,
) {
    matrix_rhs(d, &y.s_mat, &mut dy.s_mat);
    let k = vector_rhs(d, &y.s_mat, &Vectors::of(y));
    dy.s = k.s;
    dy.se = k.se;
    dy.s0 = k.s0;
}

/// The matrix line of `L`: `−(ÂᵀS + SÂ) − Q̂`.
#[inline(always)]
fn matrix_rhs<const NX: usize, const NU: usize>(
    d: &ReducedLq<NX, NU>,
    s: &SMatrix<f64, NX, NX>,
    out: &mut SMatrix<f64, NX, NX>,
) {
    // ÂᵀS formed in `out`, the symmetric sum taken in place.
    mul_to(&d.at, s, out);
    for j in 0..NX {
        for i in 0..j {
            let v = -(out[(i, j)] + out[(j, i)]) - d.q[(i, j)];
            out[(i, j)] = v;
            out[(j, i)] = v;
        }
        out[(j, j)] = -(out[(j, j)] + out[(j, j)]) - d.q[(j, j)];
    }
}

/// The vector lines of `L` at the matrix `s_mat`.
#[inline(always)]
fn vector_rhs<const NX: usize, const NU: usize>(
    d: &ReducedLq<NX, NU>,
    s_mat: &SMatrix<f64, NX, NX>,
    v: &Vectors<NX>,
) -> Vectors<NX> {
    let mut s = d.ls;
    s.gemv(-1.0, &d.at, &v.s, 1.0);
    s.gemv(-1.0, s_mat, &d.bias, 1.0);
    let mut se = d.le;
    se.gemv(-1.0, &d.at, &v.se, 1.0);
    se.gemv(1.0, s_mat, &d.be, 1.0);
    let sigma = v.s + v.se;
    Vectors {
        s,
        se,
        s0: d.er + d.be.dot(&sigma) - sigma.dot(&d.bias),
    }
}

/// Scratch of one discrete step.
pub(crate) struct DiscreteScratch<const NX: usize, const NU: usize> {
    /// Reduced data at the segment's two ends.
    pub(crate) lo: ReducedLq<NX, NU>,
    pub(crate) hi: ReducedLq<NX, NU>,
    pub(crate) linear: LinearScratch<NX, NU>,
    pub(crate) control: ControlScratch<NX, NU>,
}

impl<const NX: usize, const NU: usize> Default for DiscreteScratch<NX, NU> {
    fn default() -> Self {
        Self {
            lo: ReducedLq::default(),
            hi: ReducedLq::default(),
            linear: LinearScratch::default(),
            control: ControlScratch::default(),
        }
    }
}

/// Scratch of the control step: `SG`, the Cholesky factor `L` of `I/τ + GᵀSG`, `SGL⁻ᵀ`.
pub(crate) struct ControlScratch<const NX: usize, const NU: usize> {
    sg: SMatrix<f64, NX, NU>,
    chol: SMatrix<f64, NU, NU>,
    xt: SMatrix<f64, NX, NU>,
}

impl<const NX: usize, const NU: usize> Default for ControlScratch<NX, NU> {
    fn default() -> Self {
        Self {
            sg: SMatrix::zeros(),
            chol: SMatrix::zeros(),
            xt: SMatrix::zeros(),
        }
    }
}

/// The step of `L` backward over `h` from the data `d1` at the segment's end to `d0` at its
/// start: `S` by Heun's method (two products `ÂᵀS`), the vectors by two Heun half steps through
/// the midpoint data with `S` linear between its two ends (matrix-vector products only). The
/// vectors carry the costate, which sets where SLQ converges: with one full Heun step they
/// moved the cartpole swing-up's optimum 40× further from the continuous one at a 0.02 s grid
/// (`tests/backward_forms.rs`).
#[inline(always)]
fn linear_step<const NX: usize, const NU: usize>(
    d0: &ReducedLq<NX, NU>,
    d1: &ReducedLq<NX, NU>,
    h: f64,
    y: &mut RiccatiState<NX>,
    w: &mut LinearScratch<NX, NU>,
) {
    let s_end = &mut w.s_end;
    // S: Heun.
    matrix_rhs(d1, &y.s_mat, &mut w.f0);
    s_end.copy_from(&y.s_mat);
    axpy(s_end.as_mut_slice(), -h, w.f0.as_slice());
    matrix_rhs(d0, s_end, &mut w.f1);
    s_end.copy_from(&y.s_mat);
    axpy(s_end.as_mut_slice(), -0.5 * h, w.f0.as_slice());
    axpy(s_end.as_mut_slice(), -0.5 * h, w.f1.as_slice());
    // The vectors: two half steps, S at the midpoint the mean of its ends.
    mean_to(&y.s_mat, s_end, &mut w.s_mid);
    w.mid.midpoint_linear(d0, d1);
    let half = 0.5 * h;
    let mut v = Vectors::of(y);
    for (da, db, sa, sb) in [
        (d1, &w.mid, &y.s_mat, &w.s_mid),
        (&w.mid, d0, &w.s_mid, &*s_end),
    ] {
        let k0 = vector_rhs(da, sa, &v);
        let k1 = vector_rhs(db, sb, &v.plus(-half, &k0));
        v = v.plus(-0.5 * half, &k0).plus(-0.5 * half, &k1);
    }
    y.s_mat.copy_from(s_end);
    y.s = v.s;
    y.se = v.se;
    y.s0 = v.s0;
}

/// The vector part `(𝐬, 𝐬ₑ, s₀)` of a Riccati state.
#[derive(Clone, Copy)]
struct Vectors<const NX: usize> {
    s: SVector<f64, NX>,
    se: SVector<f64, NX>,
    s0: f64,
}

impl<const NX: usize> Vectors<NX> {
    fn of(y: &RiccatiState<NX>) -> Self {
        Self {
            s: y.s,
            se: y.se,
            s0: y.s0,
        }
    }

    /// `self + a·k`.
    #[inline]
    fn plus(&self, a: f64, k: &Self) -> Self {
        Self {
            s: self.s + k.s * a,
            se: self.se + k.se * a,
            s0: self.s0 + a * k.s0,
        }
    }
}

/// Scratch of the linear part's step.
pub(crate) struct LinearScratch<const NX: usize, const NU: usize> {
    f0: SMatrix<f64, NX, NX>,
    f1: SMatrix<f64, NX, NX>,
    s_end: SMatrix<f64, NX, NX>,
    s_mid: SMatrix<f64, NX, NX>,
    /// The segment's midpoint data (the linear part's fields only).
    mid: ReducedLq<NX, NU>,
}

impl<const NX: usize, const NU: usize> Default for LinearScratch<NX, NU> {
    fn default() -> Self {
        Self {
            f0: SMatrix::zeros(),
            f1: SMatrix::zeros(),
            s_end: SMatrix::zeros(),
            s_mid: SMatrix::zeros(),
            mid: ReducedLq::default(),
        }
    }
}

/// The exact step of the control part `C` backward over `tau` (module docs), in the low-rank
/// form: with `E = GGᵀ` (`G` of `r` columns) and `M = I/τ + GᵀSG` (`r × r`), the push-through
/// identity gives `Y⁻¹ = I − SGM⁻¹Gᵀ`, so with `M = LLᵀ` and `X = SGL⁻ᵀ`
///
/// ```text
/// S ← S − XXᵀ,   v ← v − X L⁻¹Gᵀv   (v = 𝐬 − τSb_r, 𝐬ₑ)
/// ```
///
/// about `2.5 NX² r` multiplications against `NX³` for `SE` and `⅔NX³ + 2NX³` for the dense
/// solve with `Y`. Where `M` is not positive definite (`S` indefinite) the dense solve is taken
/// instead. `false` if `Y` is singular (not for `S ⪰ 0`); `y` is then left partly updated.
#[inline(always)]
fn control_step<const NX: usize, const NU: usize>(
    d: &ReducedLq<NX, NU>,
    tau: f64,
    y: &mut RiccatiState<NX>,
    w: &mut ControlScratch<NX, NU>,
) -> bool {
    let r = d.rank;
    let sigma = y.s + y.se;
    let mut gs = SVector::<f64, NU>::zeros();
    d.gt_mul(&sigma, &mut gs);
    // g = Eσ + b_r, H(σ) = ½rᵀWr + b_rᵀσ + ½σᵀEσ.
    let mut g = d.br;
    for (c, gc) in d.free().chunks_exact(NX).enumerate() {
        axpy(g.as_mut_slice(), gs[c], gc);
    }
    let h = d.half_rwr + d.br.dot(&sigma) + 0.5 * gs.rows(0, r).norm_squared();
    y.s.gemv(-tau, &y.s_mat, &d.br, 1.0);
    if r > 0 {
        // SG, column by column.
        for (c, gc) in d.free().chunks_exact(NX).enumerate() {
            let out = &mut w.sg.as_mut_slice()[c * NX..(c + 1) * NX];
            out.fill(0.0);
            for (k, &gk) in gc.iter().enumerate() {
                if gk != 0.0 {
                    axpy(out, gk, &y.s_mat.as_slice()[k * NX..(k + 1) * NX]);
                }
            }
        }
        // The lower triangle of M = I/τ + GᵀSG, factorised in place (column-oriented).
        let inv_tau = 1.0 / tau;
        for j in 0..r {
            let sgj = &w.sg.as_slice()[j * NX..(j + 1) * NX];
            for i in j..r {
                let gi = &d.g.as_slice()[i * NX..(i + 1) * NX];
                w.chol[(i, j)] = dot(gi, sgj) + if i == j { inv_tau } else { 0.0 };
            }
        }
        if !cholesky_lower(&mut w.chol, r) {
            return dense_control_step(d, tau, y, g, h);
        }
        // X = SG L⁻ᵀ: column j is (SG_j − Σ_{i<j} X_i L_ji) / L_jj.
        for j in 0..r {
            let (done, rest) = w.xt.as_mut_slice().split_at_mut(j * NX);
            let xj = &mut rest[..NX];
            xj.copy_from_slice(&w.sg.as_slice()[j * NX..(j + 1) * NX]);
            for (i, xi) in done.chunks_exact(NX).enumerate() {
                axpy(xj, -w.chol[(j, i)], xi);
            }
            let inv = 1.0 / w.chol[(j, j)];
            xj.iter_mut().for_each(|v| *v *= inv);
        }
        // v ← v − X L⁻¹Gᵀv for 𝐬 and 𝐬ₑ.
        for v in [&mut y.s, &mut y.se] {
            let mut gv = SVector::<f64, NU>::zeros();
            d.gt_mul(v, &mut gv);
            for j in 0..r {
                let mut a = gv[j];
                for i in 0..j {
                    a -= w.chol[(j, i)] * gv[i];
                }
                gv[j] = a / w.chol[(j, j)];
                axpy(
                    v.as_mut_slice(),
                    -gv[j],
                    &w.xt.as_slice()[j * NX..(j + 1) * NX],
                );
            }
        }
        // S ← S − XXᵀ (each entry the same sum as its mirror: symmetric).
        for (c, col) in y.s_mat.as_mut_slice().chunks_exact_mut(NX).enumerate() {
            for xj in w.xt.as_slice()[..r * NX].chunks_exact(NX) {
                axpy(col, -xj[c], xj);
            }
        }
    }
    y.s0 -= tau * (h - 0.5 * tau * g.dot(&(y.s_mat * g)));
    true
}

/// The Cholesky factorisation `M = LLᵀ` of the leading `r × r` block of `m` (lower triangle
/// read, `L` written over it); `false` unless positive definite.
#[inline(always)]
fn cholesky_lower<const N: usize>(m: &mut SMatrix<f64, N, N>, r: usize) -> bool {
    for j in 0..r {
        let mut djj = m[(j, j)];
        for k in 0..j {
            djj -= m[(j, k)] * m[(j, k)];
        }
        if !(djj > 0.0 && djj.is_finite()) {
            return false;
        }
        let ljj = djj.sqrt();
        m[(j, j)] = ljj;
        let inv = 1.0 / ljj;
        for i in j + 1..r {
            let mut v = m[(i, j)];
            for k in 0..j {
                v -= m[(i, k)] * m[(j, k)];
            }
            m[(i, j)] = v * inv;
        }
    }
    true
}

/// The control step by the dense solve with `Y = I + τSE` (`𝐬` already shifted by `−τSb_r`;
/// `g` and `h` from the step's start).
fn dense_control_step<const NX: usize, const NU: usize>(
    d: &ReducedLq<NX, NU>,
    tau: f64,
    y: &mut RiccatiState<NX>,
    g: SVector<f64, NX>,
    h: f64,
) -> bool {
    let mut yk = SMatrix::<f64, NX, NX>::zeros();
    y.s_mat.mul_to(&d.e_dense(), &mut yk);
    yk *= tau;
    for i in 0..NX {
        yk[(i, i)] += 1.0;
    }
    let RiccatiState { s_mat, s, se, .. } = y;
    if !solve_in_place(&mut yk, s_mat, s, se) {
        return false;
    }
    symmetrize(&mut y.s_mat);
    y.s0 -= tau * (h - 0.5 * tau * g.dot(&(y.s_mat * g)));
    true
}

/// Solves `A X = B`, `A x = v`, `A x' = w` in place (Gaussian elimination with partial
/// pivoting; `A` and `B` are overwritten, `B` by `X`). `false` if `A` is singular or not
/// finite. Works on the transposes, so that the row operations run down contiguous columns.
fn solve_in_place<const N: usize>(
    a: &mut SMatrix<f64, N, N>,
    b: &mut SMatrix<f64, N, N>,
    v: &mut SVector<f64, N>,
    w: &mut SVector<f64, N>,
) -> bool {
    let scale = a.amax();
    if !(scale.is_finite() && scale > 0.0) {
        return false;
    }
    a.transpose_mut();
    b.transpose_mut();
    // Row r of A is column r of `a` now.
    for c in 0..N {
        let (mut p, mut best) = (c, a[(c, c)].abs());
        for r in c + 1..N {
            if a[(c, r)].abs() > best {
                (p, best) = (r, a[(c, r)].abs());
            }
        }
        if best <= 1e-14 * scale {
            return false;
        }
        if p != c {
            a.swap_columns(c, p);
            b.swap_columns(c, p);
            v.swap_rows(c, p);
            w.swap_rows(c, p);
        }
        let inv = 1.0 / a[(c, c)];
        for r in c + 1..N {
            let f = a[(c, r)] * inv;
            if f == 0.0 {
                continue;
            }
            let (pivot, row) = two_columns(a, c, r);
            sub_scaled(&mut row[c + 1..], f, &pivot[c + 1..]);
            let (pivot, row) = two_columns(b, c, r);
            sub_scaled(row, f, pivot);
            v[r] -= f * v[c];
            w[r] -= f * w[c];
        }
    }
    for c in (0..N).rev() {
        let inv = 1.0 / a[(c, c)];
        for x in b.column_mut(c).iter_mut() {
            *x *= inv;
        }
        v[c] *= inv;
        w[c] *= inv;
        for r in 0..c {
            let f = a[(c, r)];
            if f == 0.0 {
                continue;
            }
            let (pivot, row) = two_columns(b, c, r);
            sub_scaled(row, f, pivot);
            v[r] -= f * v[c];
            w[r] -= f * w[c];
        }
    }
    b.transpose_mut();
    true
}

/// `row ← row − f · pivot` (equal lengths).
#[inline]
fn sub_scaled(row: &mut [f64], f: f64, pivot: &[f64]) {
    for (x, p) in row.iter_mut().zip(pivot) {
        *x -= f * p;
    }
}

/// Columns `c` (read) and `r` (written) of `m`, `c ≠ r`, as slices.
#[inline]
fn two_columns<const N: usize>(
    m: &mut SMatrix<f64, N, N>,
    c: usize,
    r: usize,
) -> (&[f64], &mut [f64]) {
    let data = m.as_mut_slice();
    if c < r {
        let (lo, hi) = data.split_at_mut(r * N);
        (&lo[c * N..(c + 1) * N], &mut hi[..N])
    } else {
        let (lo, hi) = data.split_at_mut(c * N);
        (&hi[..N], &mut lo[r * N..(r + 1) * N])
    }
}

/// One discrete step backward over the segment `[t0, t1]` (`h = t1 − t0`) with the reduced
/// data `d0` at `t0` and `d1` at `t1` (module docs): half a control step with `d1`, the linear
/// part, half a control step with `d0`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn discrete_step<const NX: usize, const NU: usize>(
    d0: &ReducedLq<NX, NU>,
    d1: &ReducedLq<NX, NU>,
    h: f64,
    y: &mut RiccatiState<NX>,
    lin: &mut LinearScratch<NX, NU>,
    control: &mut ControlScratch<NX, NU>,
) -> bool {
    if !control_step(d1, 0.5 * h, y, control) {
        return false;
    }
    linear_step(d0, d1, h, y, lin);
    if !control_step(d0, 0.5 * h, y, control) {
        return false;
    }
    symmetrize(&mut y.s_mat);
    true
}

crate::dispatch::avx2_dispatch! {
    /// One segment as [`backward_range`] takes it (both ends' reduced data, then the step), with
    /// its processor dispatch: what `bench::DiscreteSegment` times.
    pub(crate) fn segment_step[const NX: usize, const NU: usize](
        d0: &mut ReducedLq<NX, NU>,
        d1: &mut ReducedLq<NX, NU>,
        p0: &ProjectedLq<NX, NU>,
        p1: &ProjectedLq<NX, NU>,
        h: f64,
        y: &mut RiccatiState<NX>,
        scratch: &mut DiscreteScratch<NX, NU>,
    ) -> bool
    where [] => segment_step_body;
}

#[inline(always)]
fn segment_step_body<const NX: usize, const NU: usize>(
    d0: &mut ReducedLq<NX, NU>,
    d1: &mut ReducedLq<NX, NU>,
    p0: &ProjectedLq<NX, NU>,
    p1: &ProjectedLq<NX, NU>,
    h: f64,
    y: &mut RiccatiState<NX>,
    s: &mut DiscreteScratch<NX, NU>,
) -> bool {
    d0.assign(p0);
    d1.assign(p1);
    discrete_step(d0, d1, h, y, &mut s.linear, &mut s.control)
}

crate::dispatch::avx2_dispatch! {
    /// The discrete backward pass over grid points `lo..=hi` from `end` at `hi` (plus the terminal
    /// cost if a mode ends there); `value[i]` is grid point `lo + i`. The same contract as the
    /// adaptive [`backward_range`](super::backward_range); `accepted` counts the segments.
    ///
    /// Compiled a second time for AVX2 and chosen at run time where the processor has it: the
    /// same operations in the same order (no fused multiply-adds), so bit-identical results.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn backward_range[Sys, const NX: usize, const NU: usize](
        charges: &Charges<'_, Sys, NX>,
        traj: &Trajectory<NX, NU>,
        proj: &[ProjectedLq<NX, NU>],
        value: &mut [RiccatiState<NX>],
        scratch: &mut DiscreteScratch<NX, NU>,
        term: &mut TerminalQuadratic<NX>,
        lo: usize,
        hi: usize,
        end: &RiccatiState<NX>,
    ) -> Result<IntegrationStats, SolverError>
    where [Sys: SwitchedSystem<NX, NU>] => backward_range_body;
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn backward_range_body<Sys, const NX: usize, const NU: usize>(
    charges: &Charges<'_, Sys, NX>,
    traj: &Trajectory<NX, NU>,
    proj: &[ProjectedLq<NX, NU>],
    value: &mut [RiccatiState<NX>],
    scratch: &mut DiscreteScratch<NX, NU>,
    term: &mut TerminalQuadratic<NX>,
    lo: usize,
    hi: usize,
    end: &RiccatiState<NX>,
) -> Result<IntegrationStats, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let mut stats = IntegrationStats::default();
    debug_assert_eq!(value.len(), hi - lo + 1);
    value[hi - lo].copy_from(end);
    if traj.mode_ends[hi] {
        charges.add(traj, hi, term, &mut value[hi - lo]);
    }
    let times = &traj.times;
    let DiscreteScratch {
        lo: lo_data,
        hi: hi_data,
        linear,
        control,
    } = scratch;
    let (mut d0, mut d1) = (lo_data, hi_data);
    // `d1` holds the data of point `k` when the step from `k` starts (computed once a point;
    // the two slots trade places by reference, not by copying their ~15 kB).
    let mut have_hi = false;
    for k in (lo + 1..=hi).rev() {
        let (head, tail) = value.split_at_mut(k - lo);
        let y = &mut head[k - 1 - lo];
        y.copy_from(&tail[0]);
        let h = times[k] - times[k - 1];
        if h <= 1e-14 {
            // A repeated time: carry the value across, charge a mode's terminal cost.
            if traj.mode_ends[k - 1] {
                charges.add(traj, k - 1, term, y);
            }
            have_hi = false;
        } else {
            if !have_hi {
                d1.assign(&proj[k]);
            }
            d0.assign(&proj[k - 1]);
            if !discrete_step(d0, d1, h, y, linear, control) {
                return Err(non_finite_value(traj, proj, times[k - 1]));
            }
            std::mem::swap(&mut d0, &mut d1);
            have_hi = true;
            stats.accepted += 1;
            stats.evaluations += 2;
        }
        if !y.is_finite() {
            return Err(non_finite_value(traj, proj, times[k - 1]));
        }
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::integrate::{Integrator, IntegratorError, IntegratorSettings};
    use crate::slq::riccati::riccati_rhs;
    use crate::slq::riccati::tests::{random_point, random_state, Rng};

    fn max_rel(a: &RiccatiState<6>, b: &RiccatiState<6>) -> f64 {
        let d = |x: &[f64], y: &[f64]| {
            let scale = y.iter().fold(1.0f64, |m, v| m.max(v.abs()));
            x.iter()
                .zip(y)
                .fold(0.0f64, |m, (p, q)| m.max((p - q).abs()))
                / scale
        };
        d(a.s_mat.as_slice(), b.s_mat.as_slice())
            .max(d(a.s.as_slice(), b.s.as_slice()))
            .max(d(a.se.as_slice(), b.se.as_slice()))
            .max(d(&[a.s0], &[b.s0]))
    }

    #[test]
    fn the_reduced_right_hand_side_equals_the_projected_one() {
        let mut rng = Rng(11);
        for seed in 0..20 {
            let lq = random_point::<6, 4>(&mut rng, seed % 4);
            let mut p = ProjectedLq::<6, 4>::default();
            p.project(&lq, 0.0).unwrap();
            p.bias = rng.mat(1.0);
            let y = random_state::<6>(&mut rng);
            let (mut a, mut b) = (RiccatiState::default(), RiccatiState::default());
            riccati_rhs(&p, &y, &mut a);
            let mut d = ReducedLq::default();
            d.assign(&p);
            reduced_rhs(&d, &y, &mut b);
            assert!(max_rel(&b, &a) < 1e-11, "seed {seed}: {}", max_rel(&b, &a));
        }
    }

    #[test]
    fn the_factor_of_w_has_one_column_per_free_input_and_reproduces_w() {
        let mut rng = Rng(3);
        for nc in 0..4 {
            let lq = random_point::<6, 4>(&mut rng, nc);
            let mut p = ProjectedLq::<6, 4>::default();
            p.project(&lq, 0.0).unwrap();
            let mut z = SMatrix::<f64, 4, 4>::zeros();
            let r = low_rank_factor(&p.w, &mut z);
            assert_eq!(r, 4 - nc);
            let zr = z.columns(0, r);
            let err = (zr * zr.transpose() - p.w).amax() / p.w.amax();
            assert!(err < 1e-13, "nc {nc}: ZZᵀ − W = {err:e}");
            // E = GGᵀ = BWBᵀ.
            let mut d = ReducedLq::default();
            d.assign(&p);
            let e = p.b * p.w * p.b.transpose();
            let err = (d.e_dense() - e).amax() / e.amax().max(1.0);
            assert!(err < 1e-13, "nc {nc}: GGᵀ − BWBᵀ = {err:e}");
        }
        // No free direction: W = 0.
        let mut z = SMatrix::<f64, 4, 4>::zeros();
        assert_eq!(low_rank_factor(&SMatrix::<f64, 4, 4>::zeros(), &mut z), 0);
        // A NaN on the diagonal is not dropped but poisons the factor.
        let mut w = SMatrix::<f64, 4, 4>::identity();
        w[(2, 2)] = f64::NAN;
        assert_eq!(low_rank_factor(&w, &mut z), 1);
        assert!(z[(0, 0)].is_nan());
    }

    #[test]
    fn the_low_rank_control_step_equals_the_dense_solve() {
        let mut rng = Rng(7);
        let mut scratch = ControlScratch::<6, 4>::default();
        for seed in 0..12 {
            let lq = random_point::<6, 4>(&mut rng, seed % 4);
            let mut p = ProjectedLq::<6, 4>::default();
            p.project(&lq, 0.0).unwrap();
            let mut d = ReducedLq::default();
            d.assign(&p);
            let mut y = random_state::<6>(&mut rng);
            if seed >= 8 {
                // An indefinite S where I/τ + GᵀSG is not positive definite: the dense path.
                y.s_mat = -y.s_mat * 100.0;
            }
            let tau = 0.05 + 0.1 * rng.next().abs();
            let gr = d.g.columns(0, d.rank);
            let m =
                gr.transpose() * y.s_mat * gr + nalgebra::DMatrix::identity(d.rank, d.rank) / tau;
            assert_eq!(
                m.cholesky().is_none(),
                seed >= 8 && d.rank > 0,
                "seed {seed}"
            );
            let mut dense = y.clone();
            let sigma = dense.s + dense.se;
            let g = d.e_dense() * sigma + d.br;
            let h = d.half_rwr + d.br.dot(&sigma) + 0.5 * sigma.dot(&(d.e_dense() * sigma));
            dense.s.gemv(-tau, &y.s_mat, &d.br, 1.0);
            let dense_ok = dense_control_step(&d, tau, &mut dense, g, h);
            let low_ok = control_step(&d, tau, &mut y, &mut scratch);
            assert_eq!(low_ok, dense_ok, "seed {seed}");
            if dense_ok {
                assert!(
                    max_rel(&y, &dense) < 1e-10,
                    "seed {seed}: {}",
                    max_rel(&y, &dense)
                );
            }
        }
    }

    /// Both ends of a segment: the continuous equations with the data linear in time between
    /// them, integrated with a tight adaptive tolerance, against `n` discrete steps.
    fn segment_error(n: usize, stiff: f64, seed: u64) -> f64 {
        let mut rng = Rng(seed);
        let mut lq0 = random_point::<6, 4>(&mut rng, 1);
        let mut lq1 = lq0.clone();
        let da: SMatrix<f64, 6, 6> = rng.mat(0.2);
        lq1.flow.a += da;
        lq1.cost.dx += rng.mat::<6, 1>(0.2);
        // A stiff problem: a small input cost against the state cost (without the cross term,
        // which with a small R would make the cost non-convex and the equations escape).
        if stiff != 1.0 {
            lq0.cost.duu /= stiff;
            lq1.cost.duu /= stiff;
            lq0.cost.dxu.fill(0.0);
            lq1.cost.dxu.fill(0.0);
        }
        let (mut p0, mut p1) = (ProjectedLq::<6, 4>::default(), ProjectedLq::default());
        p0.project(&lq0, 0.0).unwrap();
        p1.project(&lq1, 0.0).unwrap();
        let y_end = random_state::<6>(&mut rng);
        let t1 = 0.2;
        // Reference: Dormand–Prince at 1e-12.
        let mut integ = Integrator::new(
            IntegratorSettings {
                abs_tol: 1e-12,
                rel_tol: 1e-12,
                max_step: 1e-3,
                ..Default::default()
            },
            &y_end,
        );
        let mut interp = ProjectedLq::default();
        let mut y_ref = y_end.clone();
        integ
            .integrate::<IntegratorError, _, _>(
                &mut |t: f64, y: &RiccatiState<6>, dy: &mut RiccatiState<6>| {
                    interp.lerp_from(&p0, &p1, t / t1);
                    interp.c = p0.c;
                    riccati_rhs(&interp, y, dy);
                    Ok(())
                },
                t1,
                &mut y_ref,
                0.0,
                |_, _| Ok(()),
            )
            .unwrap();
        // Discrete: n steps, the reduced data linear in time between the ends (as the reduced
        // data of the interpolated point differs from the interpolated reduced data by O(h²),
        // interpolate the projected data and reduce it at each grid point).
        let mut y = y_end;
        let mut s = DiscreteScratch::default();
        let h = t1 / n as f64;
        for i in (0..n).rev() {
            let (ta, tb) = (i as f64 * h, (i + 1) as f64 * h);
            interp.lerp_from(&p0, &p1, ta / t1);
            s.lo.assign(&interp);
            interp.lerp_from(&p0, &p1, tb / t1);
            s.hi.assign(&interp);
            let DiscreteScratch {
                lo,
                hi,
                linear,
                control,
            } = &mut s;
            assert!(discrete_step(lo, hi, h, &mut y, linear, control));
        }
        max_rel(&y, &y_ref)
    }

    #[test]
    fn the_discrete_step_converges_to_the_continuous_equations_at_second_order() {
        for seed in [1, 2, 3] {
            let errors: Vec<f64> = [4, 8, 16, 32]
                .iter()
                .map(|&n| segment_error(n, 1.0, seed))
                .collect();
            for w in errors.windows(2) {
                // Second order: the error drops ~4× per halving (≥ 3× allowed).
                assert!(w[1] < w[0] / 3.0, "seed {seed}: errors {errors:?}");
            }
            // The largest error is in S, whose Heun step over the whole segment has four
            // times the local error of two half steps: 3.1e-5, 1.1e-4, 4.2e-5 at n = 32 for
            // the three seeds, where the midpoint splitting this step replaced (four
            // products ÂᵀS a segment instead of two) measured 2.5e-5, 2.3e-5, 7.3e-6.
            assert!(errors[3] < 2e-4, "seed {seed}: errors {errors:?}");
        }
    }

    #[test]
    fn the_discrete_step_is_stable_where_the_equations_are_stiff() {
        // R scaled down by 10⁴: the closed loop is far faster than the steps; the discrete
        // pass stays bounded and close, and converges.
        let coarse = segment_error(2, 1e4, 5);
        let fine = segment_error(64, 1e4, 5);
        assert!(coarse.is_finite() && coarse < 1.0, "coarse {coarse}");
        assert!(fine < coarse && fine < 1e-2, "fine {fine}, coarse {coarse}");
    }
}
