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
//! half a step of `L` (Heun, with the data at `t_{k+1}` and at the midpoint), a full step of
//! `C` solved exactly with the midpoint data, half a step of `L` (midpoint and `t_k` data). The
//! exact flow of `C` over a backward time `τ`, with `Y = I + τSE`:
//!
//! ```text
//! S ← Y⁻¹S = S(I + τES)⁻¹,   𝐬 ← Y⁻¹(𝐬 − τ S b_r),   𝐬ₑ ← Y⁻¹𝐬ₑ,
//! s₀ ← s₀ − τ (H(σ) − ½ τ gᵀ S⁺ g),   H(σ) = ½rᵀWr + b_rᵀσ + ½σᵀEσ,  g = Eσ + b_r
//! ```
//!
//! (`S⁺` the new `S`; the `s₀` line is the exact minimum of the control sub-problem, by the
//! push-through identity). `S(I + τES)⁻¹` is the discrete Riccati map: it keeps `S` symmetric
//! positive semi-definite for any `τ` (unconditionally stable where the explicit integrator
//! needs steps below the closed loop's time constant). The splitting is second-order accurate
//! in `h`, so the discrete pass converges to the continuous one as the grid is refined (tested);
//! each segment costs about six `NX³` products, about one and a half evaluations of the
//! continuous right-hand side, where the adaptive Dormand–Prince pass takes six or more.

use super::{non_finite_value, Charges};
use crate::integrate::{IntegrationStats, OdeState};
use crate::problem::{SwitchedSystem, TerminalQuadratic};
use crate::slq::riccati::{ProjectedLq, RiccatiState};
use crate::slq::SolverError;
use crate::trajectory::Trajectory;
use nalgebra::{SMatrix, SVector};

/// The reduced data of one point (module docs).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ReducedLq<const NX: usize> {
    /// `Âᵀ`, stored transposed: every product takes it from the left.
    pub at: SMatrix<f64, NX, NX>,
    pub q: SMatrix<f64, NX, NX>,
    pub e: SMatrix<f64, NX, NX>,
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

impl<const NX: usize> Default for ReducedLq<NX> {
    fn default() -> Self {
        Self {
            at: SMatrix::zeros(),
            q: SMatrix::zeros(),
            e: SMatrix::zeros(),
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

impl<const NX: usize> ReducedLq<NX> {
    /// From the projected data of a point.
    pub fn assign<const NU: usize>(&mut self, p: &ProjectedLq<NX, NU>) {
        let bw = p.b * p.w;
        bw.mul_to(&p.b.transpose(), &mut self.e);
        symmetrize(&mut self.e);
        bw.mul_to(&p.r, &mut self.br);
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
            let pw = p.pt.transpose() * p.w;
            (p.a - bw * p.pt).transpose_to(&mut self.at);
            self.q = p.q - pw * p.pt;
            symmetrize(&mut self.q);
            self.ls = pw * p.r - p.qv;
            self.le = p.pt.tr_mul(&p.e) - p.cre;
        }
        self.bias = p.bias;
        self.half_rwr = 0.5 * p.r.dot(&(p.w * p.r));
        self.er = p.e.dot(&p.r) - 0.5 * p.ere;
    }

    /// `self ← ½(a + b)`.
    pub fn midpoint(&mut self, a: &Self, b: &Self) {
        mean_to(&a.at, &b.at, &mut self.at);
        mean_to(&a.q, &b.q, &mut self.q);
        mean_to(&a.e, &b.e, &mut self.e);
        mean_to(&a.br, &b.br, &mut self.br);
        mean_to(&a.ls, &b.ls, &mut self.ls);
        mean_to(&a.be, &b.be, &mut self.be);
        mean_to(&a.le, &b.le, &mut self.le);
        mean_to(&a.bias, &b.bias, &mut self.bias);
        self.half_rwr = 0.5 * (a.half_rwr + b.half_rwr);
        self.er = 0.5 * (a.er + b.er);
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
pub(crate) fn reduced_rhs<const NX: usize>(
    d: &ReducedLq<NX>,
    y: &RiccatiState<NX>,
    dy: &mut RiccatiState<NX>,
) {
    linear_rhs(d, y, dy);
    let es = d.e * y.s_mat;
    dy.s_mat += y.s_mat * es;
    dy.s += y.s_mat * (d.e * y.s + d.br);
    dy.se += y.s_mat * (d.e * y.se);
    let sigma = y.s + y.se;
    dy.s0 += d.half_rwr + d.br.dot(&sigma) + 0.5 * sigma.dot(&(d.e * sigma));
}

/// The linear part `L` of the right-hand side (module docs).
#[inline]
fn linear_rhs<const NX: usize>(d: &ReducedLq<NX>, y: &RiccatiState<NX>, dy: &mut RiccatiState<NX>) {
    // dS = −(ÂᵀS + (ÂᵀS)ᵀ) − Q̂, with ÂᵀS formed in dS and the sum taken in place.
    d.at.mul_to(&y.s_mat, &mut dy.s_mat);
    let m = &mut dy.s_mat;
    for j in 0..NX {
        for i in 0..j {
            let v = -(m[(i, j)] + m[(j, i)]) - d.q[(i, j)];
            m[(i, j)] = v;
            m[(j, i)] = v;
        }
        m[(j, j)] = -(m[(j, j)] + m[(j, j)]) - d.q[(j, j)];
    }
    dy.s.copy_from(&d.ls);
    dy.s.gemv(-1.0, &d.at, &y.s, 1.0);
    dy.s.gemv(-1.0, &y.s_mat, &d.bias, 1.0);
    dy.se.copy_from(&d.le);
    dy.se.gemv(-1.0, &d.at, &y.se, 1.0);
    dy.se.gemv(1.0, &y.s_mat, &d.be, 1.0);
    let sigma = y.s + y.se;
    dy.s0 = d.er + d.be.dot(&sigma) - sigma.dot(&d.bias);
}

/// Scratch of one discrete step.
pub(crate) struct DiscreteScratch<const NX: usize> {
    /// Reduced data at the segment's two ends and its midpoint.
    lo: ReducedLq<NX>,
    hi: ReducedLq<NX>,
    pub(crate) mid: ReducedLq<NX>,
    pub(crate) f0: RiccatiState<NX>,
    pub(crate) f1: RiccatiState<NX>,
    pub(crate) y1: RiccatiState<NX>,
}

impl<const NX: usize> Default for DiscreteScratch<NX> {
    fn default() -> Self {
        Self {
            lo: ReducedLq::default(),
            hi: ReducedLq::default(),
            mid: ReducedLq::default(),
            f0: RiccatiState::default(),
            f1: RiccatiState::default(),
            y1: RiccatiState::default(),
        }
    }
}

/// Heun's step of `L` backward over `tau` from data `da` (at the start) to `db` (at the end).
fn linear_step<const NX: usize>(
    da: &ReducedLq<NX>,
    db: &ReducedLq<NX>,
    tau: f64,
    y: &mut RiccatiState<NX>,
    f0: &mut RiccatiState<NX>,
    f1: &mut RiccatiState<NX>,
    y1: &mut RiccatiState<NX>,
) {
    linear_rhs(da, y, f0);
    y1.copy_from(y);
    y1.axpy(-tau, f0);
    linear_rhs(db, y1, f1);
    y.axpy(-0.5 * tau, f0);
    y.axpy(-0.5 * tau, f1);
}

/// The exact step of the control part `C` backward over `tau` (module docs). `false` if
/// `I + τSE` is singular (not for `S ⪰ 0`); `y` is then left partly updated.
fn control_step<const NX: usize>(d: &ReducedLq<NX>, tau: f64, y: &mut RiccatiState<NX>) -> bool {
    let sigma = y.s + y.se;
    let g = d.e * sigma + d.br;
    let h = d.half_rwr + d.br.dot(&sigma) + 0.5 * sigma.dot(&(d.e * sigma));
    let mut yk = SMatrix::<f64, NX, NX>::zeros();
    y.s_mat.mul_to(&d.e, &mut yk);
    yk *= tau;
    for i in 0..NX {
        yk[(i, i)] += 1.0;
    }
    y.s.gemv(-tau, &y.s_mat, &d.br, 1.0);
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
/// data `d0` at `t0` and `d1` at `t1`; `mid` receives their midpoint.
#[allow(clippy::too_many_arguments)]
pub(crate) fn discrete_step<const NX: usize>(
    d0: &ReducedLq<NX>,
    d1: &ReducedLq<NX>,
    mid: &mut ReducedLq<NX>,
    h: f64,
    y: &mut RiccatiState<NX>,
    f0: &mut RiccatiState<NX>,
    f1: &mut RiccatiState<NX>,
    y1: &mut RiccatiState<NX>,
) -> bool {
    mid.midpoint(d0, d1);
    linear_step(d1, mid, 0.5 * h, y, f0, f1, y1);
    if !control_step(mid, h, y) {
        return false;
    }
    linear_step(mid, d0, 0.5 * h, y, f0, f1, y1);
    symmetrize(&mut y.s_mat);
    true
}

/// The discrete backward pass over grid points `lo..=hi` from `end` at `hi` (plus the terminal
/// cost if a mode ends there); `value[i]` is grid point `lo + i`. The same contract as the
/// adaptive [`backward_range`](super::backward_range); `accepted` counts the segments.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward_range<Sys, const NX: usize, const NU: usize>(
    charges: &Charges<'_, Sys, NX>,
    traj: &Trajectory<NX, NU>,
    proj: &[ProjectedLq<NX, NU>],
    value: &mut [RiccatiState<NX>],
    scratch: &mut DiscreteScratch<NX>,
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
        lo: d0,
        hi: d1,
        mid,
        f0,
        f1,
        y1,
    } = scratch;
    // `d1` holds the data of point `k` when the step from `k` starts (computed once a point).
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
            if !discrete_step(d0, d1, mid, h, y, f0, f1, y1) {
                return Err(non_finite_value(traj, proj, times[k - 1]));
            }
            std::mem::swap(d0, d1);
            have_hi = true;
            stats.accepted += 1;
            stats.evaluations += 4;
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
                mid,
                f0,
                f1,
                y1,
            } = &mut s;
            assert!(discrete_step(lo, hi, mid, h, &mut y, f0, f1, y1));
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
            assert!(errors[3] < 1e-4, "seed {seed}: errors {errors:?}");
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
