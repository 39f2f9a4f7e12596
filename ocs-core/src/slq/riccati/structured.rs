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
//!
//! What the kernels do change is the layout: matrices are taken by their columns (fixed-length
//! arrays), and each product runs over many independent output entries at once (a column sum
//! scaled by single entries, the two triangular solves on all columns of the inverse, a `dot`
//! for all entries of a row), so the compiler vectorises across entries while every entry keeps
//! its own sequence. A zero term may also be kept (adding `0·x` is what nalgebra does), e.g.
//! inside a group of four column terms that is not all zero. Entries no later operation reads
//! (the upper triangle of `DR⁻¹Dᵀ`, which the factorisation ignores) are not computed, and the
//! two halves of a symmetrised matrix are one sum each, `a + b` being `b + a`.

use super::{rank_deficient, ProjectedLq, ProjectionFailure};
use crate::problem::LqPoint;
use nalgebra::{ComplexField, SMatrix, SVector};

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
    let s = m.as_slice();
    (0..C).all(|j| s[j * R + from..(j + 1) * R].iter().all(|&v| v == 0.0))
}

/// `Σₖ cols[k]·coef(k)` (k ascending) as nalgebra's `gemv` adds the columns of a product
/// (`y = x c` for the first column, `y += x c` after; here from zero, `0 + x c = x c`),
/// leaving out groups of four consecutive terms whose coefficients are all zero (terms with a
/// zero coefficient inside a group are added, as nalgebra adds them). Four terms are added to
/// each entry per pass over `out`: the compiler vectorises that loop across the entries, and
/// the accumulator goes through memory once per four terms rather than once per term.
#[inline(always)]
fn combine_into<const R: usize>(
    out: &mut [f64; R],
    cols: &[[f64; R]],
    coef: impl Fn(usize) -> f64,
) {
    combine_rows_into(out, cols, 0, coef);
}

/// [`combine_into`] for the rows `lo..lo + out.len()` only.
#[inline(always)]
fn combine_rows_into<const R: usize>(
    out: &mut [f64],
    cols: &[[f64; R]],
    lo: usize,
    coef: impl Fn(usize) -> f64,
) {
    let hi = lo + out.len();
    out.fill(0.0);
    let groups = cols.chunks_exact(4);
    let tail = groups.remainder();
    for (g, c) in groups.enumerate() {
        let k = 4 * g;
        let v = [coef(k), coef(k + 1), coef(k + 2), coef(k + 3)];
        if v != [0.0; 4] {
            for ((((y, a), b), c), d) in out
                .iter_mut()
                .zip(&c[0][lo..hi])
                .zip(&c[1][lo..hi])
                .zip(&c[2][lo..hi])
                .zip(&c[3][lo..hi])
            {
                *y = (((*y + a * v[0]) + b * v[1]) + c * v[2]) + d * v[3];
            }
        }
    }
    let k0 = cols.len() - tail.len();
    for (k, col) in tail.iter().enumerate() {
        let v = coef(k0 + k);
        if v != 0.0 {
            out.iter_mut()
                .zip(&col[lo..hi])
                .for_each(|(y, x)| *y += x * v);
        }
    }
}

/// [`combine_into`] into a fresh array.
#[inline(always)]
fn combine<const R: usize>(cols: &[[f64; R]], coef: impl Fn(usize) -> f64) -> [f64; R] {
    let mut acc = [0.0; R];
    combine_into(&mut acc, cols, coef);
    acc
}

/// nalgebra's `dot` (its generic loop: eight accumulators over blocks of 8, combined pairwise,
/// then the tail) of `x`, zero-padded to length `len`, with each lane `c` of `rows`
/// (`y_c[k] = rows[k][c]`), for all lanes at once. Accumulator `m` sums the terms `k ≡ m mod 8`
/// of the blocks in ascending order, as nalgebra's does; terms with `x[k] = 0` are left out.
#[inline(always)]
fn dot_lanes<const L: usize>(x: &[f64], rows: &[[f64; L]], len: usize) -> [f64; L] {
    debug_assert!(x.len() <= len && rows.len() >= x.len());
    let blocks = len / 8 * 8;
    let in_blocks = x.len().min(blocks);
    let acc: [[f64; L]; 8] = std::array::from_fn(|m| {
        let mut a = [0.0; L];
        for k in (m..in_blocks).step_by(8) {
            let v = x[k];
            if v != 0.0 {
                a.iter_mut().zip(&rows[k]).for_each(|(y, r)| *y += v * r);
            }
        }
        a
    });
    let mut res = [0.0; L];
    for (c, r) in res.iter_mut().enumerate() {
        *r += acc[0][c] + acc[4][c];
        *r += acc[1][c] + acc[5][c];
        *r += acc[2][c] + acc[6][c];
        *r += acc[3][c] + acc[7][c];
    }
    for k in blocks..x.len() {
        let v = x[k];
        if v != 0.0 {
            res.iter_mut().zip(&rows[k]).for_each(|(y, r)| *y += v * r);
        }
    }
    res
}

/// [`dot_lanes`] for a dot over the full length `K`: each lane's terms in registers, the loop
/// over the lanes vectorised (no term left out).
#[inline(always)]
fn dot_lanes_full<const K: usize, const L: usize>(
    x: &[f64; K],
    rows: &[[f64; L]; K],
    out: &mut [f64; L],
) {
    let blocks = K / 8 * 8;
    for (c, o) in out.iter_mut().enumerate() {
        let mut acc = [0.0; 8];
        for k in 0..blocks {
            acc[k % 8] += x[k] * rows[k][c];
        }
        let mut r = 0.0;
        r += acc[0] + acc[4];
        r += acc[1] + acc[5];
        r += acc[2] + acc[6];
        r += acc[3] + acc[7];
        for k in blocks..K {
            r += x[k] * rows[k][c];
        }
        *o = r;
    }
}

/// nalgebra's Cholesky factorisation of `[A 0; 0 I]` (`A` the leading `n × n` block of `m`,
/// given by columns), in place on the leading block: the zero rows and columns add only zeros,
/// and the identity factors to itself. Only the lower triangle is read. `None` where
/// nalgebra's fails.
fn cholesky_leading<const N: usize>(m: &mut [[f64; N]; N], n: usize) -> Option<()> {
    for j in 0..n {
        let (left, right) = m.split_at_mut(j);
        let col = &mut right[0][j..n];
        for lk in left.iter() {
            let factor = -lk[j];
            col.iter_mut()
                .zip(&lk[j..n])
                .for_each(|(y, x)| *y += factor * x);
        }
        let diag = col[0];
        if diag == 0.0 {
            return None;
        }
        let denom = diag.try_sqrt()?;
        col[0] = denom;
        col[1..].iter_mut().for_each(|v| *v /= denom);
    }
    Some(())
}

/// nalgebra's `Cholesky::inverse` (identity, then the two triangular solves column by column)
/// for the factor `l` (by columns) of `[A 0; 0 I]`, as rows: `inv[i][c]` is entry `(i, c)`.
/// The columns of the inverse are independent, so the solves run on all of them at once, each
/// column with its own sequence of operations: row `i` of the forward solve is
/// `b[i] /= l[i, i]`, then `b[r] += −b[i]·l[r, i]`; of the backward one
/// `b[i] = (b[i] − dot) / l[i, i]` with `dot` over the full length below the diagonal as
/// nalgebra takes it.
fn inverse_leading_rows<const N: usize>(l: &[[f64; N]; N], n: usize) -> [[f64; N]; N] {
    let mut b = [[0.0; N]; N];
    for (i, row) in b.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    // L Y = I.
    for i in 0..n {
        let lii = l[i][i];
        let (head, tail) = b.split_at_mut(i + 1);
        let bi = &mut head[i];
        bi.iter_mut().for_each(|v| *v /= lii);
        for (br, &lri) in tail[..n - 1 - i].iter_mut().zip(&l[i][i + 1..n]) {
            br.iter_mut()
                .zip(bi.iter())
                .for_each(|(y, c)| *y += -c * lri);
        }
    }
    // Lᵀ X = Y.
    for i in (0..n).rev() {
        let (head, tail) = b.split_at_mut(i + 1);
        let dot = dot_lanes(&l[i][i + 1..n], tail, N - 1 - i);
        let lii = l[i][i];
        head[i]
            .iter_mut()
            .zip(&dot)
            .for_each(|(v, d)| *v = (*v - d) / lii);
    }
    b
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

crate::dispatch::avx2_dispatch! {
    /// The projection for a diagonal `R` whose constraint rows from `count` on are zero (checked
    /// by the caller): the general path's operations on the nonzero entries only.
    ///
    /// Matrices are handled by their columns (`m.data.0[j]`), fixed-length arrays: the products
    /// are sums of columns (for `B C̃`, when `B` has fewer nonzeros than `C̃`, of rows of `C̃`)
    /// scaled by single entries, and the `tr_mul`s are dots for a whole row of the result at once
    /// (from `C̃ᵀ`), so the compiler vectorises across the independent output entries.
    ///
    /// Compiled a second time for AVX2 and chosen at run time where the processor has it: the
    /// same operations in the same order (no fused multiply-adds), so bit-identical results.
    pub(super) fn project_diagonal[const NX: usize, const NU: usize](
        p: &mut ProjectedLq<NX, NU>,
        lq: &LqPoint<NX, NU>,
        rho: f64,
    ) -> Result<(), ProjectionFailure>
    where [] => project_diagonal_body;
}

#[inline(always)]
fn project_diagonal_body<const NX: usize, const NU: usize>(
    p: &mut ProjectedLq<NX, NU>,
    lq: &LqPoint<NX, NU>,
    rho: f64,
) -> Result<(), ProjectionFailure> {
    let cost = &lq.cost;
    // R's Cholesky factor is diag(√r) and nalgebra's inverse of it diag((1/√r)/√r).
    let mut r = [0.0; NU];
    let mut r_inv = [0.0; NU];
    for j in 0..NU {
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
    let nc = lq.state_input_eq.count;
    if nc == 0 {
        p.set_unconstrained(lq, &SMatrix::from_diagonal(&SVector::from(r_inv)));
        finish(p, lq, rho);
        return Ok(());
    }
    let eq = &lq.state_input_eq;
    let d = &eq.d.data.0;
    // D R⁻¹: column k is D's times R⁻¹[k, k] (nalgebra's other terms are zeros); its rows from
    // nc on are zero, as D's are.
    let mut dr = [[0.0; NU]; NU];
    for ((col, dk), &v) in dr.iter_mut().zip(d).zip(&r_inv) {
        col.iter_mut().zip(dk).for_each(|(y, x)| *y = x * v);
    }
    // D R⁻¹ Dᵀ, the lower triangle of its leading nc × nc block (the rest is the identity
    // padding, and the factorisation reads no other entries), factorised.
    let mut lm = SMatrix::<f64, NU, NU>::zeros();
    for (j, col) in lm.data.0[..nc].iter_mut().enumerate() {
        combine_rows_into(&mut col[j..nc], &dr, j, |k| d[k][j]);
    }
    cholesky_leading(&mut lm.data.0, nc).ok_or(ProjectionFailure::Constraints)?;
    if rank_deficient(&lm, nc) {
        return Err(ProjectionFailure::Constraints);
    }
    let inv = inverse_leading_rows(&lm.data.0, nc);
    // D† = (D R⁻¹)ᵀ (D R⁻¹ Dᵀ)⁻¹: its columns from nc on are zero (those of the inverse's
    // leading rows are), and so are the columns of (D R⁻¹)ᵀ.
    let mut drt = [[0.0; NU]; NU];
    for (k, col) in drt[..nc].iter_mut().enumerate() {
        col.iter_mut().zip(&dr).for_each(|(y, x)| *y = x[k]);
    }
    let mut d_dag = [[0.0; NU]; NU];
    for (j, col) in d_dag[..nc].iter_mut().enumerate() {
        combine_into(col, &drt[..nc], |k| inv[k][j]);
    }
    let d_dag = &d_dag[..nc];
    let c = &eq.c.data.0;
    for (col, cj) in p.c.data.0.iter_mut().zip(c) {
        combine_into(col, d_dag, |k| cj[k]);
    }
    combine_into(&mut p.e.data.0[0], d_dag, |k| eq.e[k]);
    // W = R⁻¹ − D† (D R⁻¹), then (W + Wᵀ)/2.
    let mut w = [[0.0; NU]; NU];
    for (j, (col, drj)) in w.iter_mut().zip(&dr).enumerate() {
        combine_into(col, d_dag, |k| drj[k]);
        col.iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = (if i == j { r_inv[i] } else { 0.0 }) - *v);
    }
    let pw = &mut p.w.data.0;
    for j in 0..NU {
        for i in 0..NU {
            pw[j][i] = (w[j][i] + w[i][j]) * 0.5;
        }
    }
    // Ã = A − B C̃: by columns of C̃ or by rows of B (from C̃ᵀ), whichever factor has fewer
    // nonzeros to scale by; each entry sums over k ascending either way.
    let cm = &p.c.data.0;
    let mut ct = [[0.0; NX]; NU];
    for (j, col) in cm.iter().enumerate() {
        for (row, &v) in ct.iter_mut().zip(col) {
            row[j] = v;
        }
    }
    let nonzeros = |s: &[f64]| s.iter().filter(|&&v| v != 0.0).count();
    let bm = &lq.flow.b.data.0;
    let a_in = &lq.flow.a.data.0;
    let pa = &mut p.a.data.0;
    if nonzeros(lq.flow.b.as_slice()) < nonzeros(p.c.as_slice()) {
        for i in 0..NX {
            let row = combine(&ct, |k| bm[k][i]);
            for ((col, aj), v) in pa.iter_mut().zip(a_in).zip(&row) {
                col[i] = aj[i] - v;
            }
        }
    } else {
        for ((col, aj), cj) in pa.iter_mut().zip(a_in).zip(cm) {
            let bc = combine(bm, |k| cj[k]);
            col.iter_mut()
                .zip(aj)
                .zip(&bc)
                .for_each(|((y, a), v)| *y = a - v);
        }
    }
    // R ẽ, then q̃ = 𝐪 − C̃ᵀ𝐫, C̃ᵀRẽ, ẽᵀRẽ and Q + C̃ᵀ(R C̃); R C̃'s rows are C̃'s times r.
    let re = SVector::<f64, NU>::from_fn(|k, _| r[k] * p.e[k]);
    p.ere = p.e.dot(&re);
    if (2..=4).contains(&NU) {
        // nalgebra's `dot` special-cases these lengths.
        let r_mat = SMatrix::<f64, NU, NU>::from_diagonal(&SVector::from(r));
        let rc = r_mat * p.c;
        p.q = cost.dxx + p.c.tr_mul(&rc);
        p.qv = cost.dx - p.c.tr_mul(&cost.du);
        p.cre = p.c.tr_mul(&re);
    } else {
        let mut t = [0.0; NX];
        dot_lanes_full(&cost.du.data.0[0], &ct, &mut t);
        for ((q, x), v) in p.qv.iter_mut().zip(&cost.dx).zip(&t) {
            *q = x - v;
        }
        dot_lanes_full(&re.data.0[0], &ct, &mut p.cre.data.0[0]);
        for (row, &v) in ct.iter_mut().zip(&r) {
            row.iter_mut().for_each(|x| *x *= v);
        }
        let pq = &mut p.q.data.0;
        for (i, ci) in cm.iter().enumerate() {
            dot_lanes_full(ci, &ct, &mut t);
            for ((col, qj), v) in pq.iter_mut().zip(&cost.dxx.data.0).zip(&t) {
                col[i] = qj[i] + v;
            }
        }
    }
    let pm = &cost.dxu;
    if pm.iter().fold(false, |any, &v| any | (v != 0.0)) {
        // Otherwise P C̃ = 0 and the general path subtracts zeros.
        let pc = pm * p.c;
        p.q -= pc;
        p.q -= pc.transpose();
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
