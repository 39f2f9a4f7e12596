//! The projection of [`ProjectedLq::project`] for a diagonal `R`, bitwise equal to the general
//! path ([`ProjectedLq::project_dense`]) on finite data.
//!
//! The general path spends ~10 dense 24 × 24 products and two Cholesky inverses per HyQ point,
//! mostly on zeros: `R` is diagonal, `P = 0`, the rows of `D` beyond the constraint count are
//! zero, `D` and `B` are sparse. Reordering these sums to exploit that changes their rounding,
//! and path-dependent tests (the augmented Lagrangian's 200 iterations, FastSLQ on the projection
//! cartpole) end elsewhere when the LQ data move in the last bit. So the kernels here compute
//! every entry with nalgebra's own sequence of operations (products summed over `k` ascending,
//! `dot` with its eight accumulators, the Cholesky factorisation and triangular solves as
//! nalgebra writes them) and only leave out terms that are exact zeros: `s + 0·x = s` in IEEE
//! arithmetic for finite `x`, so the result is the same number (at most the sign of a zero
//! entry differs, which no later operation of the solver can see).

use super::{rank_deficient, ProjectedLq, ProjectionFailure};
use crate::problem::LqPoint;
use nalgebra::{ComplexField, SMatrix};

/// Whether the off-diagonal entries of `m` are all exactly zero.
pub(super) fn is_diagonal<const N: usize>(m: &SMatrix<f64, N, N>) -> bool {
    let s = m.as_slice();
    (0..N).all(|j| (0..N).all(|i| i == j || s[j * N + i] == 0.0))
}

/// Whether rows `from..` of `m` are all exactly zero.
pub(super) fn rows_are_zero<const R: usize, const C: usize>(
    m: &SMatrix<f64, R, C>,
    from: usize,
) -> bool {
    let s = m.as_slice();
    (0..C).all(|j| s[j * R + from..(j + 1) * R].iter().all(|&v| v == 0.0))
}

/// One term of a column sum as nalgebra's `gemv` adds it: `col = x v` for the first term,
/// `col += x v` after.
#[inline(always)]
fn add_term(col: &mut [f64], x: &[f64], v: f64, first: &mut bool) {
    if std::mem::take(first) {
        col.iter_mut().zip(x).for_each(|(y, x)| *y = x * v);
    } else {
        col.iter_mut().zip(x).for_each(|(y, x)| *y += x * v);
    }
}

/// `a b` as nalgebra sums it, `out[:, j] = Σₖ a[:, k] b[k, j]` (k ascending), without the terms
/// where `b[k, j] = 0` or `k ≥ k_end` (columns of `a` from `k_end` on must be zero).
#[inline]
pub(crate) fn mul_sparse_right<const R: usize, const K: usize, const C: usize>(
    a: &SMatrix<f64, R, K>,
    b: &SMatrix<f64, K, C>,
    k_end: usize,
    out: &mut SMatrix<f64, R, C>,
) {
    let (a, b) = (a.as_slice(), b.as_slice());
    for (j, col) in out.as_mut_slice().chunks_exact_mut(R).enumerate() {
        let mut first = true;
        for (k, &v) in b[j * K..j * K + k_end].iter().enumerate() {
            if v != 0.0 {
                add_term(col, &a[k * R..(k + 1) * R], v, &mut first);
            }
        }
        if first {
            col.fill(0.0);
        }
    }
}

/// `(a b)ᵀ` from `bt = bᵀ`, each entry summed as nalgebra's `a b` sums it (k ascending),
/// without the terms where `a[i, k] = 0`: for a sparse left factor. Transposed so the inner
/// loop runs over contiguous memory.
#[inline]
pub(crate) fn mul_sparse_left_t<const R: usize, const K: usize, const C: usize>(
    a: &SMatrix<f64, R, K>,
    bt: &SMatrix<f64, C, K>,
    ot: &mut SMatrix<f64, C, R>,
) {
    let (a, bt) = (a.as_slice(), bt.as_slice());
    for (i, col) in ot.as_mut_slice().chunks_exact_mut(C).enumerate() {
        let mut first = true;
        for k in 0..K {
            let v = a[k * R + i];
            if v != 0.0 {
                add_term(col, &bt[k * C..(k + 1) * C], v, &mut first);
            }
        }
        if first {
            col.fill(0.0);
        }
    }
}

/// `aᵀ b` from `bt = bᵀ` as nalgebra's `tr_mul` computes it for columns of `R ∉ {2, 3, 4}`
/// rows (`dot`'s generic loop: eight accumulators over blocks of 8, combined pairwise, then the
/// tail), without the terms where `a[k, i] = 0`, for all `j` at once.
#[inline]
pub(crate) fn tr_mul_sparse_t<const R: usize, const C1: usize, const C2: usize>(
    a: &SMatrix<f64, R, C1>,
    bt: &SMatrix<f64, C2, R>,
    out: &mut SMatrix<f64, C1, C2>,
) {
    debug_assert!(
        !(2..=4).contains(&R),
        "nalgebra special-cases dot of length 2–4"
    );
    let (a, bt) = (a.as_slice(), bt.as_slice());
    let blocks = R / 8 * 8;
    for i in 0..C1 {
        let ai = &a[i * R..(i + 1) * R];
        let mut acc = [[0.0f64; C2]; 8];
        for (k, &v) in ai[..blocks].iter().enumerate() {
            if v == 0.0 {
                continue;
            }
            let bk = &bt[k * C2..(k + 1) * C2];
            acc[k % 8].iter_mut().zip(bk).for_each(|(y, x)| *y += v * x);
        }
        let mut res = [0.0f64; C2];
        for (j, r) in res.iter_mut().enumerate() {
            *r += acc[0][j] + acc[4][j];
            *r += acc[1][j] + acc[5][j];
            *r += acc[2][j] + acc[6][j];
            *r += acc[3][j] + acc[7][j];
        }
        for (k, &v) in ai.iter().enumerate().skip(blocks) {
            if v == 0.0 {
                continue;
            }
            let bk = &bt[k * C2..(k + 1) * C2];
            res.iter_mut().zip(bk).for_each(|(y, x)| *y += v * x);
        }
        for (j, r) in res.iter().enumerate() {
            out[(i, j)] = *r;
        }
    }
}

/// nalgebra's `dot` of two dynamic vectors of length `len` (its generic loop) whose entries
/// from `x.len()` on are zero.
#[inline]
fn dot_padded(x: &[f64], y: &[f64], len: usize) -> f64 {
    let blocks = len / 8 * 8;
    let m = x.len();
    let mut acc = [0.0f64; 8];
    let bm = m.min(blocks);
    for (xc, yc) in x[..bm].chunks(8).zip(y[..bm].chunks(8)) {
        for ((a, xv), yv) in acc.iter_mut().zip(xc).zip(yc) {
            *a += xv * yv;
        }
    }
    let mut res = 0.0;
    res += acc[0] + acc[4];
    res += acc[1] + acc[5];
    res += acc[2] + acc[6];
    res += acc[3] + acc[7];
    for p in blocks..m {
        res += x[p] * y[p];
    }
    res
}

/// nalgebra's Cholesky factorisation of `[A 0; 0 I]` (`A` the leading `n × n` block of `m`),
/// in place on the leading block: the zero rows and columns add only zeros, and the identity
/// factors to itself. `None` where nalgebra's fails.
fn cholesky_leading<const N: usize>(m: &mut SMatrix<f64, N, N>, n: usize) -> Option<()> {
    let s = m.as_mut_slice();
    for j in 0..n {
        for k in 0..j {
            let factor = -s[k * N + j];
            for i in j..n {
                s[j * N + i] += factor * s[k * N + i];
            }
        }
        let diag = s[j * N + j];
        if diag == 0.0 {
            return None;
        }
        let denom = diag.try_sqrt()?;
        s[j * N + j] = denom;
        for i in j + 1..n {
            s[j * N + i] /= denom;
        }
    }
    Some(())
}

/// nalgebra's `Cholesky::inverse` (identity, then the two triangular solves column by column)
/// for the factor of `[A 0; 0 I]`: the leading `n × n` block, identity elsewhere.
fn inverse_leading<const N: usize>(l: &SMatrix<f64, N, N>, n: usize) -> SMatrix<f64, N, N> {
    let ls = l.as_slice();
    let mut inv = SMatrix::<f64, N, N>::identity();
    for c in 0..n {
        let b = &mut inv.as_mut_slice()[c * N..c * N + n];
        // L y = e_c.
        for i in 0..n {
            let coeff = b[i] / ls[i * N + i];
            b[i] = coeff;
            for r in i + 1..n {
                b[r] += -coeff * ls[i * N + r];
            }
        }
        // Lᵀ x = y, with `dot` over the full length below the diagonal as nalgebra takes it.
        for i in (0..n).rev() {
            let dot = dot_padded(&ls[i * N + i + 1..i * N + n], &b[i + 1..n], N - 1 - i);
            b[i] = (b[i] - dot) / ls[i * N + i];
        }
    }
    inv
}

/// The projection for a diagonal `R` whose constraint rows from `count` on are zero (checked
/// by the caller): the general path's operations on the nonzero entries only.
pub(super) fn project_diagonal<const NX: usize, const NU: usize>(
    p: &mut ProjectedLq<NX, NU>,
    lq: &LqPoint<NX, NU>,
    rho: f64,
) -> Result<(), ProjectionFailure> {
    let cost = &lq.cost;
    // R's Cholesky factor is diag(√r) and nalgebra's inverse of it diag((1/√r)/√r).
    let mut r_mat = SMatrix::<f64, NU, NU>::zeros();
    let mut r_inv = SMatrix::<f64, NU, NU>::zeros();
    for j in 0..NU {
        let d = cost.duu[(j, j)];
        let r = (d + d) * 0.5;
        if r == 0.0 {
            return Err(ProjectionFailure::InputCost);
        }
        let l = r.try_sqrt().ok_or(ProjectionFailure::InputCost)?;
        r_mat[(j, j)] = r;
        r_inv[(j, j)] = (1.0 / l) / l;
    }
    let a = &lq.flow.a;
    let b = &lq.flow.b;
    let pm = &cost.dxu;
    p.copy_unprojected(lq);
    let nc = lq.state_input_eq.count;
    if nc == 0 {
        p.set_unconstrained(lq, &r_inv);
    } else {
        let eq = &lq.state_input_eq;
        let mut d_rinv = SMatrix::<f64, NU, NU>::zeros();
        mul_sparse_right(&eq.d, &r_inv, NU, &mut d_rinv);
        let mut drd = SMatrix::<f64, NU, NU>::zeros();
        mul_sparse_right(&d_rinv, &eq.d.transpose(), NU, &mut drd);
        let mut l = drd;
        cholesky_leading(&mut l, nc).ok_or(ProjectionFailure::Constraints)?;
        if rank_deficient(&l, nc) {
            return Err(ProjectionFailure::Constraints);
        }
        let drd_inv = inverse_leading(&l, nc);
        // D†'s columns from nc on are zero (those rows of D are).
        let mut d_dag = SMatrix::<f64, NU, NU>::zeros();
        mul_sparse_right(&d_rinv.transpose(), &drd_inv, nc, &mut d_dag);
        mul_sparse_right(&d_dag, &eq.c, nc, &mut p.c);
        mul_sparse_right(&d_dag, &eq.e, nc, &mut p.e);
        let mut dd = SMatrix::<f64, NU, NU>::zeros();
        mul_sparse_right(&d_dag, &d_rinv, nc, &mut dd);
        p.w = r_inv - dd;
        p.w = (p.w + p.w.transpose()) * 0.5;
        // B C̃, R C̃ and C̃ᵀ(R C̃) from C̃ᵀ, each product's rows being contiguous there.
        let ct = p.c.transpose();
        let mut bct = SMatrix::<f64, NX, NX>::zeros();
        mul_sparse_left_t(b, &ct, &mut bct);
        p.a = a - bct.transpose();
        let mut rct = SMatrix::<f64, NX, NU>::zeros();
        mul_sparse_left_t(&r_mat, &ct, &mut rct);
        let mut crc = SMatrix::<f64, NX, NX>::zeros();
        if (2..=4).contains(&NU) {
            crc = p.c.tr_mul(&rct.transpose());
        } else {
            tr_mul_sparse_t(&p.c, &rct, &mut crc);
        }
        if pm.iter().all(|&v| v == 0.0) {
            // P C̃ = 0: the general path subtracts zeros.
            p.q = cost.dxx + crc;
        } else {
            let pc = pm * p.c;
            p.q = cost.dxx + crc - pc - pc.transpose();
        }
        p.set_constraint_terms(lq, &r_mat);
    }
    p.finish(lq, rho);
    Ok(())
}
