//! The projection of [`ProjectedLq::project`] for a diagonal `R`, by the blocks of `D`'s
//! sparsity: algebraically the general path's result, not its rounding.
//!
//! With `R` diagonal, `DR⁻¹Dᵀ` is block diagonal when the rows of `D` fall into groups that
//! share no input column, and so are `D†`, `W` and the rows of `C̃`. Three kinds of input
//! column occur in a legged model:
//! - **free** columns no constraint row touches (a stance foot's force): `W = R⁻¹` there,
//!   `C̃` and `ẽ` are zero;
//! - **singleton** rows, one nonzero `d` in a column no other row touches (a swing foot's
//!   force held at zero): `D† = 1/d`, so `C̃`'s row is `C`'s row over `d`, `ẽ = e/d`, `W = 0`;
//! - the **coupled** rest (the feet's velocities, through the joint velocities that move the
//!   base): one dense `m × n` projection on the compacted rows and columns.
//!
//! The products with `C̃` (`Ã = A − BC̃`, `C̃ᵀRC̃`, `PC̃`) then run over its nonzero rows only:
//! on a HyQ trot point 12 of 24, with `DR⁻¹Dᵀ` factorised at 8 × 8 rather than 14 × 14.

use super::{ProjectedLq, ProjectionFailure, RANK_TOLERANCE};
use crate::problem::LqPoint;
use nalgebra::{ComplexField, SMatrix};

/// Whether the off-diagonal entries of `m` are all exactly zero.
pub(super) fn is_diagonal<const N: usize>(m: &SMatrix<f64, N, N>) -> bool {
    // Without early exits, so the compiler vectorises the comparisons.
    m.data.0.iter().enumerate().fold(true, |ok, (j, col)| {
        col.iter()
            .enumerate()
            .fold(ok, |ok, (i, &v)| ok & (i == j || v == 0.0))
    })
}

/// Whether rows `from..` of `m` are all exactly zero.
pub(super) fn rows_are_zero<const R: usize, const C: usize>(
    m: &SMatrix<f64, R, C>,
    from: usize,
) -> bool {
    // (A fold without early exits, so that it vectorises.)
    m.data.0.iter().fold(true, |ok, col| {
        col[from.min(R)..].iter().fold(ok, |ok, &v| ok & (v == 0.0))
    })
}

/// `y += a x`.
#[inline(always)]
fn axpy<const N: usize>(y: &mut [f64; N], a: f64, x: &[f64; N]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += a * x;
    }
}

crate::dispatch::avx2_dispatch! {
    /// The projection for a diagonal `R` whose constraint rows from `count` on are zero
    /// (checked by the caller), by the blocks of `D` (module docs). Compiled a second time for
    /// AVX2 where the processor has it (the same operations, unfused).
    pub(super) fn project_sparse[const NX: usize, const NU: usize](
        p: &mut ProjectedLq<NX, NU>,
        lq: &LqPoint<NX, NU>,
        rho: f64,
    ) -> Result<(), ProjectionFailure>
    where [] => project_sparse_body;
}

#[inline(always)]
fn project_sparse_body<const NX: usize, const NU: usize>(
    p: &mut ProjectedLq<NX, NU>,
    lq: &LqPoint<NX, NU>,
    rho: f64,
) -> Result<(), ProjectionFailure> {
    let cost = &lq.cost;
    let mut r = [0.0; NU];
    let mut r_inv = [0.0; NU];
    for j in 0..NU {
        // As the general path's Cholesky inverse computes it, so that without constraints the
        // result is the general path's bit for bit (path-dependent tests see the last bit).
        let d = cost.duu[(j, j)];
        let rj = (d + d) * 0.5;
        if rj == 0.0 {
            return Err(ProjectionFailure::InputCost);
        }
        let l = rj.try_sqrt().ok_or(ProjectionFailure::InputCost)?;
        r[j] = rj;
        r_inv[j] = (1.0 / l) / l;
    }
    p.copy_unprojected(lq);
    let eq = &lq.state_input_eq;
    let nc = eq.count;
    if nc == 0 {
        p.set_unconstrained(lq, &SMatrix::from_diagonal(&r_inv.into()));
        finish(p, lq, rho);
        return Ok(());
    }
    let d = &eq.d.data.0;

    // The structure: nonzeros per row and per column of D (NaN counts as nonzero).
    let mut row_nnz = [0usize; NU];
    let mut row_col = [0usize; NU];
    let mut col_nnz = [0usize; NU];
    for (j, col) in d.iter().enumerate() {
        for (i, &v) in col[..nc].iter().enumerate() {
            if v != 0.0 {
                row_nnz[i] += 1;
                row_col[i] = j;
                col_nnz[j] += 1;
            }
        }
    }
    if row_nnz[..nc].contains(&0) {
        // A zero row: DR⁻¹Dᵀ is singular.
        return Err(ProjectionFailure::Constraints);
    }
    let singleton = |i: usize| row_nnz[i] == 1 && col_nnz[row_col[i]] == 1;

    // C̃ by rows (`ct[k]` is row k), ẽ, and W, filled block by block.
    let mut ct = [[0.0; NX]; NU];
    let mut e_t = [0.0; NU];
    let mut w = [[0.0; NU]; NU];
    for j in 0..NU {
        if col_nnz[j] == 0 {
            w[j][j] = r_inv[j];
        }
    }
    let mut rows_k = [0usize; NU];
    let mut nk = 0;
    // Pivots of the Cholesky factor of DR⁻¹Dᵀ, for the general path's rank test.
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    let mut pivot = |v: f64| {
        lo = lo.min(v);
        hi = hi.max(v);
    };
    let c_of = |i: usize, c: usize| eq.c.data.0[c][i];

    // Singleton rows: D† = (d/r)(d²/r)⁻¹ = 1/d, computed as the general path does (so that with
    // one input, the cartpole's, the result is its bit for bit), W = r⁻¹ − D† d/r (zero to
    // rounding).
    let mut single_col = [false; NU];
    for i in (0..nc).filter(|&i| singleton(i)) {
        let j = row_col[i];
        single_col[j] = true;
        let dr = d[j][i] * r_inv[j];
        let l = (dr * d[j][i]).sqrt();
        if l.is_nan() {
            return Err(ProjectionFailure::Constraints);
        }
        pivot(l);
        let d_dag = dr * ((1.0 / l) / l);
        for (c, y) in ct[j].iter_mut().enumerate() {
            *y = d_dag * c_of(i, c);
        }
        e_t[j] = d_dag * eq.e[i];
        w[j][j] = r_inv[j] - d_dag * dr;
    }

    // The coupled rest, compacted: rows `br`, columns `bc`.
    let mut br = [0usize; NU];
    let mut m = 0;
    for i in (0..nc).filter(|&i| !singleton(i)) {
        br[m] = i;
        m += 1;
    }
    let mut bc = [0usize; NU];
    let mut n = 0;
    if m > 0 {
        for j in 0..NU {
            if col_nnz[j] > 0 && !single_col[j] {
                bc[n] = j;
                n += 1;
            }
        }
        // DR⁻¹ (m × n, by rows) and DR⁻¹Dᵀ's lower triangle.
        let mut dc = [[0.0; NU]; NU];
        let mut dr = [[0.0; NU]; NU];
        for a in 0..m {
            for b in 0..n {
                dc[a][b] = d[bc[b]][br[a]];
                dr[a][b] = dc[a][b] * r_inv[bc[b]];
            }
        }
        let mut l = [[0.0; NU]; NU];
        for a in 0..m {
            for a2 in 0..=a {
                l[a][a2] = dr[a][..n]
                    .iter()
                    .zip(&dc[a2][..n])
                    .map(|(x, y)| x * y)
                    .sum();
            }
        }
        // Cholesky, L Lᵀ (lower, by rows).
        for a in 0..m {
            for a2 in 0..=a {
                let s = l[a][a2]
                    - l[a][..a2]
                        .iter()
                        .zip(&l[a2][..a2])
                        .map(|(x, y)| x * y)
                        .sum::<f64>();
                if a2 == a {
                    // (Also refuses NaN.)
                    if s.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                        return Err(ProjectionFailure::Constraints);
                    }
                    l[a][a] = s.sqrt();
                    pivot(l[a][a]);
                } else {
                    l[a][a2] = s / l[a2][a2];
                }
            }
        }
        // X = (DR⁻¹Dᵀ)⁻¹ DR⁻¹ (m × n), so D† = Xᵀ: two triangular solves on all columns.
        let mut x = dr;
        for (a, la) in l[..m].iter().enumerate() {
            let (done, rest) = x.split_at_mut(a);
            let xa = &mut rest[0];
            for (xk, &f) in done.iter().zip(la) {
                xa[..n]
                    .iter_mut()
                    .zip(&xk[..n])
                    .for_each(|(y, v)| *y -= f * v);
            }
            let inv = 1.0 / la[a];
            xa[..n].iter_mut().for_each(|v| *v *= inv);
        }
        // Y = L⁻¹DR⁻¹ (so far): W = R⁻¹ − D†DR⁻¹ = R⁻¹ − YᵀY on the block, symmetric by
        // construction; its lower triangle summed row of Y by row of Y.
        let mut yty = [[0.0; NU]; NU];
        for ya in &x[..m] {
            for b in 0..n {
                let v = ya[b];
                yty[b][..=b]
                    .iter_mut()
                    .zip(&ya[..=b])
                    .for_each(|(acc, y)| *acc += v * y);
            }
        }
        for b in 0..n {
            for b2 in 0..=b {
                let diag = if b == b2 { r_inv[bc[b]] } else { 0.0 };
                let v = diag - yty[b][b2];
                w[bc[b]][bc[b2]] = v;
                w[bc[b2]][bc[b]] = v;
            }
        }
        for a in (0..m).rev() {
            let (head, tail) = x.split_at_mut(a + 1);
            let xa = &mut head[a];
            for (xk, lk) in tail[..m - a - 1].iter().zip(&l[a + 1..m]) {
                let f = lk[a];
                xa[..n]
                    .iter_mut()
                    .zip(&xk[..n])
                    .for_each(|(y, v)| *y -= f * v);
            }
            let inv = 1.0 / l[a][a];
            xa[..n].iter_mut().for_each(|v| *v *= inv);
        }
        // C̃ and ẽ on the block's columns: row bc[b] = Σ_a X[a][b] (row br[a] of C).
        let mut crow = [[0.0; NX]; NU];
        for a in 0..m {
            for (c, y) in crow[a].iter_mut().enumerate() {
                *y = c_of(br[a], c);
            }
        }
        for b in 0..n {
            let k = bc[b];
            let mut e = 0.0;
            for a in 0..m {
                axpy(&mut ct[k], x[a][b], &crow[a]);
                e += x[a][b] * eq.e[br[a]];
            }
            e_t[k] = e;
        }
    }
    if lo.is_nan() || lo * lo <= RANK_TOLERANCE * hi * hi {
        return Err(ProjectionFailure::Constraints);
    }
    // The rows of C̃ that are nonzero (a force held at zero has none), ascending.
    for j in (0..NU).filter(|&j| col_nnz[j] > 0 && ct[j].iter().any(|&v| v != 0.0)) {
        rows_k[nk] = j;
        nk += 1;
    }
    let rows_k = &rows_k[..nk];

    // The outputs: W, C̃ (column-major), ẽ.
    for (col, wj) in p.w.data.0.iter_mut().zip(&w) {
        col.copy_from_slice(wj);
    }
    let pc = &mut p.c.data.0;
    for col in pc.iter_mut() {
        col.fill(0.0);
    }
    for &k in rows_k {
        for (col, &v) in pc.iter_mut().zip(&ct[k]) {
            col[k] = v;
        }
    }
    p.e.data.0[0] = e_t;
    // Ã = A − BC̃ and Q̃ = Q + C̃ᵀRC̃, column c over the nonzero rows k of C̃, each summed in a
    // local column (kept in registers) and stored once.
    let bm = &lq.flow.b.data.0;
    for (c, (pa, aj)) in p.a.data.0.iter_mut().zip(&lq.flow.a.data.0).enumerate() {
        let mut acc = *aj;
        for &k in rows_k {
            axpy(&mut acc, -ct[k][c], &bm[k]);
        }
        *pa = acc;
    }
    for (c, (pq, qj)) in p.q.data.0.iter_mut().zip(&cost.dxx.data.0).enumerate() {
        let mut acc = *qj;
        for &k in rows_k {
            axpy(&mut acc, r[k] * ct[k][c], &ct[k]);
        }
        *pq = acc;
    }
    // q̃ = 𝐪 − C̃ᵀ𝐫, C̃ᵀRẽ, ẽᵀRẽ.
    let mut qv = cost.dx.data.0[0];
    let mut cre = [0.0; NX];
    for &k in rows_k {
        axpy(&mut qv, -cost.du[k], &ct[k]);
        let re = r[k] * e_t[k];
        axpy(&mut cre, re, &ct[k]);
    }
    // (ẽ may be nonzero where C̃'s row is zero: a force held at zero that is not.)
    let ere = (0..NU)
        .filter(|&j| col_nnz[j] > 0)
        .fold(0.0, |s, j| s + e_t[j] * (r[j] * e_t[j]));
    p.qv.data.0[0] = qv;
    p.cre.data.0[0] = cre;
    p.ere = ere;
    // − PC̃ − (PC̃)ᵀ where P ≠ 0.
    let pm = &cost.dxu.data.0;
    // (A fold without early exit, so that it vectorises.)
    if pm.iter().flatten().fold(false, |any, &v| any | (v != 0.0)) {
        let mut pct = [[0.0; NX]; NX];
        for (c, col) in pct.iter_mut().enumerate() {
            for &k in rows_k {
                axpy(col, ct[k][c], &pm[k]);
            }
        }
        let q = &mut p.q.data.0;
        for c in 0..NX {
            for i in 0..NX {
                q[c][i] = (q[c][i] - pct[c][i]) - pct[i][c];
            }
        }
    }
    finish(p, lq, rho);
    Ok(())
}

/// [`ProjectedLq::finish`] with `Q̃` made symmetric in place.
fn finish<const NX: usize, const NU: usize>(
    p: &mut ProjectedLq<NX, NU>,
    lq: &LqPoint<NX, NU>,
    rho: f64,
) {
    let st = &lq.state_eq;
    if st.count > 0 {
        p.q += st.f.tr_mul(&st.f) * rho;
        p.qv += st.f.tr_mul(&st.h) * rho;
    }
    symmetrise(&mut p.q);
}

/// `Q̃ ← (Q̃ + Q̃ᵀ)/2` in place, entry by entry as nalgebra's sum and scaling compute it (one sum
/// per pair of entries: the addition commutes).
fn symmetrise<const N: usize>(m: &mut SMatrix<f64, N, N>) {
    let s = &mut m.data.0;
    for j in 0..N {
        let (left, right) = s.split_at_mut(j);
        let col = &mut right[0];
        for (i, ci) in left.iter_mut().enumerate() {
            let v = (col[i] + ci[j]) * 0.5;
            col[i] = v;
            ci[j] = v;
        }
        col[j] = (col[j] + col[j]) * 0.5;
    }
}
