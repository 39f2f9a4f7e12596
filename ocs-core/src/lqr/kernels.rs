//! Dense kernels of the CARE solver, allocation-free on caller-owned buffers: LU with partial
//! pivoting on column-major slices, Householder least squares, the structured (Byers) sign
//! iteration of the Hamiltonian and the sign-function Lyapunov solver of the Newton step.

use nalgebra::{DMatrix, SMatrix};

/// A pivot of an LU factorisation was (numerically) zero.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Singular;

/// Largest absolute entry (NaN-propagating: a NaN entry gives NaN).
fn max_abs(a: &[f64]) -> f64 {
    a.iter().fold(0.0f64, |m, v| {
        if v.is_nan() || m.is_nan() {
            f64::NAN
        } else {
            m.max(v.abs())
        }
    })
}

/// In-place LU factorisation `PA = LU` of the column-major `n × n` matrix `a` with partial
/// pivoting; `piv[k]` is the row swapped with row `k` at step `k`. Returns `ln|det A|`.
///
/// A pivot of magnitude `≤ n ε maxᵢⱼ|aᵢⱼ|` (or NaN) counts as zero.
pub(super) fn lu_factor(a: &mut [f64], n: usize, piv: &mut [usize]) -> Result<f64, Singular> {
    debug_assert_eq!(a.len(), n * n);
    let scale = max_abs(a);
    if !(scale.is_finite() && scale > 0.0) {
        return Err(Singular);
    }
    let tiny = n as f64 * f64::EPSILON * scale;
    let mut log_det = 0.0;
    for k in 0..n {
        let col = k * n;
        let (mut p, mut big) = (k, a[col + k].abs());
        for i in k + 1..n {
            let v = a[col + i].abs();
            if v > big {
                big = v;
                p = i;
            }
        }
        piv[k] = p;
        if big.is_nan() || big <= tiny {
            return Err(Singular);
        }
        if p != k {
            for j in 0..n {
                a.swap(j * n + k, j * n + p);
            }
        }
        let d = a[col + k];
        log_det += d.abs().ln();
        let inv = 1.0 / d;
        for v in &mut a[col + k + 1..col + n] {
            *v *= inv;
        }
        let (left, right) = a.split_at_mut((k + 1) * n);
        let lk = &left[col + k + 1..col + n];
        for j in 0..n - k - 1 {
            let cj = &mut right[j * n..(j + 1) * n];
            let akj = cj[k];
            if akj != 0.0 {
                for (x, l) in cj[k + 1..].iter_mut().zip(lk) {
                    *x -= l * akj;
                }
            }
        }
    }
    Ok(log_det)
}

/// `out ← A⁻¹` from the factorisation of [`lu_factor`].
pub(super) fn lu_inverse(lu: &[f64], n: usize, piv: &[usize], out: &mut [f64]) {
    out.fill(0.0);
    for i in 0..n {
        out[i * n + i] = 1.0;
    }
    for (k, &p) in piv.iter().enumerate().take(n) {
        if p != k {
            for j in 0..n {
                out.swap(j * n + k, j * n + p);
            }
        }
    }
    for j in 0..n {
        let x = &mut out[j * n..(j + 1) * n];
        for k in 0..n {
            let xk = x[k];
            if xk != 0.0 {
                for (xi, l) in x[k + 1..].iter_mut().zip(&lu[k * n + k + 1..(k + 1) * n]) {
                    *xi -= l * xk;
                }
            }
        }
        for k in (0..n).rev() {
            x[k] /= lu[k * n + k];
            let xk = x[k];
            if xk != 0.0 {
                for (xi, u) in x[..k].iter_mut().zip(&lu[k * n..k * n + k]) {
                    *xi -= u * xk;
                }
            }
        }
    }
}

/// Why the sign iteration stopped without a sign.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum SignFailure {
    /// An iterate was singular: an eigenvalue (numerically) at 0.
    Singular {
        /// Iterations done before.
        iterations: usize,
    },
    /// No convergence within the limit (eigenvalues on or near the imaginary axis).
    NotConverged {
        /// Iterations done.
        iterations: usize,
    },
}

/// Relative change of the sign iterate below which it has converged. The Newton iteration
/// converges quadratically, so the iterate after a change of `1e-9` is accurate to roundoff
/// (times the conditioning); the Newton–Kleinman refinement removes what is left.
const SIGN_TOL: f64 = 1e-9;
/// Relative change below which the determinant scaling is switched off (near convergence it
/// only perturbs the quadratic rate).
const SCALING_OFF: f64 = 1e-2;

/// Dynamic buffers of the `2n × 2n` sign iteration, allocated once.
#[derive(Clone, Debug)]
pub(super) struct SignWorkspace {
    z: DMatrix<f64>,
    lu: DMatrix<f64>,
    inv: DMatrix<f64>,
    piv: Vec<usize>,
    m: DMatrix<f64>,
    rhs: DMatrix<f64>,
}

impl SignWorkspace {
    pub(super) fn new(n: usize) -> Self {
        Self {
            z: DMatrix::zeros(2 * n, 2 * n),
            lu: DMatrix::zeros(2 * n, 2 * n),
            inv: DMatrix::zeros(2 * n, 2 * n),
            piv: vec![0; 2 * n],
            m: DMatrix::zeros(2 * n, n),
            rhs: DMatrix::zeros(2 * n, n),
        }
    }
}

/// Why the stable invariant subspace gave no `S`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum SubspaceFailure {
    /// See [`SignFailure`].
    Sign(SignFailure),
    /// The stable invariant subspace is not a graph `[I; S]` (its upper block `U₁` is singular):
    /// a stable Hamiltonian eigenvector `[0; y]` comes from an uncontrollable unstable mode.
    NotGraph,
}

/// Relative size of the smallest `R` pivot of the least-squares solve below which `U₁` counts
/// as singular.
const GRAPH_TOL: f64 = 1e-13;

/// `S` from the stable invariant subspace of `H = [Â −G; −Q̂ −Âᵀ]` (module docs), by the sign
/// iteration in Byers' symmetric form on `Z = JH = [−Q̂ −Âᵀ; −Â G]`. Returns `S` (symmetrised)
/// and the number of sign iterations.
pub(super) fn stable_subspace<const N: usize>(
    ws: &mut SignWorkspace,
    a: &SMatrix<f64, N, N>,
    g: &SMatrix<f64, N, N>,
    q: &SMatrix<f64, N, N>,
    max_iterations: usize,
) -> Result<(SMatrix<f64, N, N>, usize), SubspaceFailure> {
    let n = N;
    let nn = 2 * n;
    for j in 0..n {
        for i in 0..n {
            ws.z[(i, j)] = -q[(i, j)];
            ws.z[(i, n + j)] = -a[(j, i)];
            ws.z[(n + i, j)] = -a[(i, j)];
            ws.z[(n + i, n + j)] = g[(i, j)];
        }
    }
    let mut scaling = true;
    let mut iterations = 0;
    loop {
        if iterations >= max_iterations {
            return Err(SubspaceFailure::Sign(SignFailure::NotConverged {
                iterations,
            }));
        }
        ws.lu.copy_from(&ws.z);
        let log_det = lu_factor(ws.lu.as_mut_slice(), nn, &mut ws.piv)
            .map_err(|_| SubspaceFailure::Sign(SignFailure::Singular { iterations }))?;
        lu_inverse(ws.lu.as_slice(), nn, &ws.piv, ws.inv.as_mut_slice());
        iterations += 1;
        // H_{k+1} = ½(H_k/c + c H_k⁻¹), c = |det H_k|^{1/2n}; in Z = JH form
        // Z_{k+1} = ½(Z_k/c + c J Z_k⁻¹ J) with J Y J = [−Y₂₂ Y₂₁; Y₁₂ −Y₁₁].
        let c = if scaling {
            (log_det / nn as f64).exp()
        } else {
            1.0
        };
        let c = if c.is_finite() && c > 0.0 { c } else { 1.0 };
        let (mut diff, mut norm) = (0.0f64, 0.0f64);
        for j in 0..nn {
            for i in j..nn {
                let jyj = |r: usize, s: usize| -> f64 {
                    let inv = &ws.inv;
                    match (r < n, s < n) {
                        (true, true) => -inv[(r + n, s + n)],
                        (true, false) => inv[(r + n, s - n)],
                        (false, true) => inv[(r - n, s + n)],
                        (false, false) => -inv[(r - n, s - n)],
                    }
                };
                // Symmetrise: the exact iterate is symmetric.
                let y = 0.5 * (jyj(i, j) + jyj(j, i));
                let old = ws.z[(i, j)];
                let new = 0.5 * (old / c + c * y);
                ws.z[(i, j)] = new;
                ws.z[(j, i)] = new;
                let w = if i == j { 1.0 } else { 2.0 };
                diff += w * (new - old) * (new - old);
                norm += w * new * new;
            }
        }
        let rel = (diff / norm).sqrt();
        if !rel.is_finite() {
            return Err(SubspaceFailure::Sign(SignFailure::NotConverged {
                iterations,
            }));
        }
        if rel < SCALING_OFF {
            scaling = false;
        }
        if rel <= SIGN_TOL {
            break;
        }
    }
    // sign(H) = −JZ = [−Z₂₁ −Z₂₂; Z₁₁ Z₁₂]. The stable subspace is ker(sign H + I) ∋ [I; S]:
    // [W₁₂; W₂₂ + I] S = −[W₁₁ + I; W₂₁], i.e. [−Z₂₂; Z₁₂ + I] S = [Z₂₁ − I; −Z₁₁].
    for j in 0..n {
        for i in 0..n {
            ws.m[(i, j)] = -ws.z[(n + i, n + j)];
            ws.m[(n + i, j)] = ws.z[(i, n + j)] + if i == j { 1.0 } else { 0.0 };
            ws.rhs[(i, j)] = ws.z[(n + i, j)] - if i == j { 1.0 } else { 0.0 };
            ws.rhs[(n + i, j)] = -ws.z[(i, j)];
        }
    }
    let s = least_squares::<N>(&mut ws.m, &mut ws.rhs).ok_or(SubspaceFailure::NotGraph)?;
    Ok(((s + s.transpose()) * 0.5, iterations))
}

/// Solves the overdetermined `M X = R` (`M` is `2n × n`) in the least-squares sense by
/// Householder QR, overwriting both. `None` if `M` is (numerically) rank-deficient.
fn least_squares<const N: usize>(
    m: &mut DMatrix<f64>,
    rhs: &mut DMatrix<f64>,
) -> Option<SMatrix<f64, N, N>> {
    let rows = m.nrows();
    let n = N;
    let mut rmax = 0.0f64;
    let mut rmin = f64::INFINITY;
    for k in 0..n {
        let mut sq = 0.0;
        for i in k..rows {
            sq += m[(i, k)] * m[(i, k)];
        }
        let norm = sq.sqrt();
        let alpha = if m[(k, k)] > 0.0 { -norm } else { norm };
        rmax = rmax.max(norm);
        rmin = rmin.min(norm);
        if norm == 0.0 || !norm.is_finite() {
            return None;
        }
        // v = x − αe₁, stored in column k rows k..; H = I − 2vvᵀ/vᵀv.
        m[(k, k)] -= alpha;
        let mut vtv = 0.0;
        for i in k..rows {
            vtv += m[(i, k)] * m[(i, k)];
        }
        for j in k + 1..n {
            let mut dot = 0.0;
            for i in k..rows {
                dot += m[(i, k)] * m[(i, j)];
            }
            let f = 2.0 * dot / vtv;
            for i in k..rows {
                let v = m[(i, k)];
                m[(i, j)] -= f * v;
            }
        }
        for j in 0..n {
            let mut dot = 0.0;
            for i in k..rows {
                dot += m[(i, k)] * rhs[(i, j)];
            }
            let f = 2.0 * dot / vtv;
            for i in k..rows {
                rhs[(i, j)] -= f * m[(i, k)];
            }
        }
        m[(k, k)] = alpha;
    }
    if rmin <= GRAPH_TOL * rmax {
        return None;
    }
    let mut x = SMatrix::<f64, N, N>::zeros();
    for j in 0..n {
        for k in (0..n).rev() {
            let mut v = rhs[(k, j)];
            for i in k + 1..n {
                v -= m[(k, i)] * x[(i, j)];
            }
            x[(k, j)] = v / m[(k, k)];
        }
    }
    Some(x)
}

/// Why the Lyapunov solve failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum LyapunovFailure {
    /// `F` has an eigenvalue with non-negative real part (the sign of `F` is not `−I`), or an
    /// iterate was singular.
    Unstable,
    /// No convergence: eigenvalues of `F` on or near the imaginary axis.
    NotConverged,
}

/// Solves `FᵀX + XF + C = 0` for a stable `F` by the sign function of `[F 0; C −Fᵀ]`, whose
/// iterates keep the block form: `F ← ½(F/c + cF⁻¹)`, `C ← ½(C/c + cF⁻ᵀCF⁻¹)`, with
/// `F → sign F = −I` and `C → 2X` (Roberts 1971; Benner & Quintana-Ortí 1999). Fails, instead
/// of returning a meaningless `X`, when `F` is not stable: that is the Newton step's
/// certificate that the current closed loop is stabilising.
pub(super) fn lyapunov<const N: usize>(
    f: &SMatrix<f64, N, N>,
    c: &SMatrix<f64, N, N>,
    max_iterations: usize,
) -> Result<SMatrix<f64, N, N>, LyapunovFailure> {
    let mut fk = *f;
    let mut ck = (c + c.transpose()) * 0.5;
    let mut lu = SMatrix::<f64, N, N>::zeros();
    let mut inv = SMatrix::<f64, N, N>::zeros();
    let mut piv = [0usize; N];
    let mut scaling = true;
    for _ in 0..max_iterations {
        lu.copy_from(&fk);
        let log_det =
            lu_factor(lu.as_mut_slice(), N, &mut piv).map_err(|_| LyapunovFailure::Unstable)?;
        lu_inverse(lu.as_slice(), N, &piv, inv.as_mut_slice());
        let s = if scaling {
            (log_det / N as f64).exp()
        } else {
            1.0
        };
        let s = if s.is_finite() && s > 0.0 { s } else { 1.0 };
        let fnew = (fk / s + inv * s) * 0.5;
        let cinv = ck * inv;
        let cnew = (ck / s + inv.tr_mul(&cinv) * s) * 0.5;
        ck = (cnew + cnew.transpose()) * 0.5;
        let rel = (fnew - fk).norm() / fnew.norm();
        fk = fnew;
        if !rel.is_finite() {
            return Err(LyapunovFailure::NotConverged);
        }
        if rel < SCALING_OFF {
            scaling = false;
        }
        if rel <= SIGN_TOL {
            // sign F = −I iff F is stable; any eigenvalue in the right half plane leaves a +1.
            let mut e = fk;
            for i in 0..N {
                e[(i, i)] += 1.0;
            }
            return if e.norm() <= 1e-6 * (N as f64).sqrt() {
                Ok(ck * 0.5)
            } else {
                Err(LyapunovFailure::Unstable)
            };
        }
    }
    Err(LyapunovFailure::NotConverged)
}

/// `(v, β)` of the Householder reflector `I − βvvᵀ` mapping `w` onto a multiple of `e₁`
/// (`β = 0`: identity).
fn house<const K: usize>(w: [f64; K]) -> ([f64; K], f64) {
    let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
    if norm == 0.0 {
        return (w, 0.0);
    }
    let mut v = w;
    v[0] += if w[0] >= 0.0 { norm } else { -norm };
    let vtv: f64 = v.iter().map(|x| x * x).sum();
    (v, 2.0 / vtv)
}

/// Applies `I − βvvᵀ` to rows `r0..r0 + K` of columns `cols` from the left.
fn reflect_rows<const K: usize>(
    h: &mut [f64],
    n: usize,
    r0: usize,
    cols: std::ops::Range<usize>,
    v: &[f64; K],
    beta: f64,
) {
    for j in cols {
        let col = &mut h[j * n + r0..j * n + r0 + K];
        let d: f64 = col.iter().zip(v).map(|(a, b)| a * b).sum::<f64>() * beta;
        for (a, b) in col.iter_mut().zip(v) {
            *a -= d * b;
        }
    }
}

/// Applies `I − βvvᵀ` to columns `c0..c0 + K` of rows `rows` from the right.
fn reflect_cols<const K: usize>(
    h: &mut [f64],
    n: usize,
    c0: usize,
    rows: std::ops::Range<usize>,
    v: &[f64; K],
    beta: f64,
) {
    for i in rows {
        let mut d = 0.0;
        for (k, vk) in v.iter().enumerate() {
            d += h[(c0 + k) * n + i] * vk;
        }
        d *= beta;
        for (k, vk) in v.iter().enumerate() {
            h[(c0 + k) * n + i] -= d * vk;
        }
    }
}

/// Largest real part of the eigenvalues of the column-major `n × n` matrix `a` (overwritten):
/// Householder reduction to Hessenberg form, then the Francis double-shift QR iteration on the
/// active window only (eigenvalues, no Schur vectors), with exceptional shifts every 10
/// iterations (Golub & Van Loan, Algorithms 7.4.2, 7.5.1–2). `v` is scratch of length `n`.
/// `None` if an eigenvalue needs more than 100 iterations or the input is not finite.
pub(super) fn spectral_abscissa(a: &mut [f64], n: usize, v: &mut [f64]) -> Option<f64> {
    let scale = max_abs(a);
    if !scale.is_finite() {
        return None;
    }
    if n == 0 {
        return Some(f64::NEG_INFINITY);
    }
    if scale == 0.0 {
        return Some(0.0);
    }
    for x in a.iter_mut() {
        *x /= scale;
    }
    let at = |i: usize, j: usize| i + j * n;
    // Hessenberg reduction.
    for k in 0..n.saturating_sub(2) {
        let len = n - k - 1;
        let x = &mut v[..len];
        for (i, xi) in x.iter_mut().enumerate() {
            *xi = a[at(k + 1 + i, k)];
        }
        let norm = x.iter().map(|y| y * y).sum::<f64>().sqrt();
        if norm == 0.0 {
            continue;
        }
        let alpha = if x[0] >= 0.0 { -norm } else { norm };
        x[0] -= alpha;
        let beta = 2.0 / x.iter().map(|y| y * y).sum::<f64>();
        for j in k..n {
            let d: f64 = (0..len).map(|i| x[i] * a[at(k + 1 + i, j)]).sum::<f64>() * beta;
            for i in 0..len {
                a[at(k + 1 + i, j)] -= d * x[i];
            }
        }
        for i in 0..n {
            let d: f64 = (0..len).map(|c| a[at(i, k + 1 + c)] * x[c]).sum::<f64>() * beta;
            for c in 0..len {
                a[at(i, k + 1 + c)] -= d * x[c];
            }
        }
        a[at(k + 1, k)] = alpha;
        for i in k + 2..n {
            a[at(i, k)] = 0.0;
        }
    }
    let norm: f64 = a.iter().map(|x| x.abs()).sum();
    let mut best = f64::NEG_INFINITY;
    let mut hi = n;
    let mut its = 0;
    while hi > 0 {
        // Deflate: the unreduced block is l..hi.
        let mut l = hi - 1;
        while l > 0 {
            let mut s = a[at(l - 1, l - 1)].abs() + a[at(l, l)].abs();
            if s == 0.0 {
                s = norm;
            }
            if a[at(l, l - 1)].abs() <= f64::EPSILON * s {
                a[at(l, l - 1)] = 0.0;
                break;
            }
            l -= 1;
        }
        if l == hi - 1 {
            best = best.max(a[at(l, l)]);
            hi -= 1;
            its = 0;
            continue;
        }
        if l == hi - 2 {
            let (p, q, r, s) = (
                a[at(l, l)],
                a[at(l, l + 1)],
                a[at(l + 1, l)],
                a[at(l + 1, l + 1)],
            );
            let half = 0.5 * (p - s);
            let disc = half * half + q * r;
            let re = 0.5 * (p + s) + if disc > 0.0 { disc.sqrt() } else { 0.0 };
            best = best.max(re);
            hi -= 2;
            its = 0;
            continue;
        }
        its += 1;
        if its > 100 {
            return None;
        }
        let m = hi - 1;
        let (s, t) = if its % 10 == 0 {
            let e = a[at(m, m - 1)].abs() + a[at(m - 1, m - 2)].abs();
            let h11 = 0.75 * e + a[at(m, m)];
            (2.0 * h11, h11 * h11 + 0.4375 * e * e)
        } else {
            (
                a[at(m - 1, m - 1)] + a[at(m, m)],
                a[at(m - 1, m - 1)] * a[at(m, m)] - a[at(m - 1, m)] * a[at(m, m - 1)],
            )
        };
        let (h00, h01, h10, h11, h21) = (
            a[at(l, l)],
            a[at(l, l + 1)],
            a[at(l + 1, l)],
            a[at(l + 1, l + 1)],
            a[at(l + 2, l + 1)],
        );
        let mut x = h00 * h00 + h01 * h10 - s * h00 + t;
        let mut y = h10 * (h00 + h11 - s);
        let mut z = h10 * h21;
        for k in l..hi - 2 {
            let (vk, beta) = house([x, y, z]);
            let c0 = if k > l { k - 1 } else { l };
            reflect_rows(a, n, k, c0..hi, &vk, beta);
            if k > l {
                a[at(k + 1, k - 1)] = 0.0;
                a[at(k + 2, k - 1)] = 0.0;
            }
            reflect_cols(a, n, k, l..(k + 4).min(hi), &vk, beta);
            x = a[at(k + 1, k)];
            y = a[at(k + 2, k)];
            if k + 3 < hi {
                z = a[at(k + 3, k)];
            }
        }
        let (vk, beta) = house([x, y]);
        reflect_rows(a, n, hi - 2, hi - 3..hi, &vk, beta);
        a[at(hi - 1, hi - 3)] = 0.0;
        reflect_cols(a, n, hi - 2, l..hi, &vk, beta);
    }
    Some(best * scale)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lu_inverse_matches_nalgebra() {
        let a = SMatrix::<f64, 5, 5>::from_fn(|i, j| {
            ((i * 7 + j * 3) as f64).sin() + if i == j { 0.5 } else { 0.0 }
        });
        let mut lu = a;
        let mut piv = [0usize; 5];
        let log_det = lu_factor(lu.as_mut_slice(), 5, &mut piv).unwrap();
        let mut inv = SMatrix::<f64, 5, 5>::zeros();
        lu_inverse(lu.as_slice(), 5, &piv, inv.as_mut_slice());
        let err = (inv * a - SMatrix::<f64, 5, 5>::identity()).norm();
        assert!(err < 1e-12, "{err}");
        let det: f64 = a.determinant();
        assert!((log_det - det.abs().ln()).abs() < 1e-12);
        let mut z = SMatrix::<f64, 3, 3>::zeros();
        z[(0, 0)] = 1.0;
        assert_eq!(lu_factor(z.as_mut_slice(), 3, &mut [0; 3]), Err(Singular));
    }

    #[test]
    fn spectral_abscissa_matches_nalgebra() {
        let mut seed = 1u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        for n in [1usize, 2, 3, 4, 7, 12, 24, 48] {
            for trial in 0..20 {
                let mut m = nalgebra::DMatrix::<f64>::from_fn(n, n, |_, _| next());
                if trial % 4 == 1 {
                    // Skew-symmetric: purely imaginary eigenvalues.
                    m = &m - m.transpose();
                }
                if trial % 4 == 2 {
                    // Repeated eigenvalues and exact zeros.
                    for j in 0..n / 2 {
                        for i in 0..n {
                            m[(i, j)] = 0.0;
                        }
                    }
                }
                if trial % 4 == 3 {
                    m *= 1e6;
                }
                let reference = m
                    .complex_eigenvalues()
                    .iter()
                    .fold(f64::NEG_INFINITY, |a, z| a.max(z.re));
                let mut work = m.clone();
                let mut v = vec![0.0; n];
                let got = spectral_abscissa(work.as_mut_slice(), n, &mut v).unwrap();
                let scale = m.norm().max(1.0);
                assert!(
                    (got - reference).abs() <= 1e-10 * scale,
                    "n={n} trial {trial}: {got} vs {reference}"
                );
            }
        }
        // Jordan block: eigenvalue 0.5 of multiplicity 5.
        let mut j = nalgebra::DMatrix::<f64>::identity(5, 5) * 0.5;
        for i in 0..4 {
            j[(i, i + 1)] = 1.0;
        }
        let got = spectral_abscissa(j.as_mut_slice(), 5, &mut [0.0; 5]).unwrap();
        assert!((got - 0.5).abs() < 1e-2, "{got}");
    }

    #[test]
    fn lyapunov_matches_kronecker_solve() {
        let f = SMatrix::<f64, 4, 4>::from_fn(|i, j| {
            0.3 * ((i * 5 + j * 11) as f64).cos() - if i == j { 2.0 } else { 0.0 }
        });
        let c = SMatrix::<f64, 4, 4>::from_fn(|i, j| 1.0 / (1.0 + i as f64 + j as f64));
        let x = lyapunov(&f, &c, 100).unwrap();
        // Independent: vec(FᵀX + XF) = (I ⊗ Fᵀ + Fᵀ ⊗ I) vec X.
        let mut k = nalgebra::DMatrix::<f64>::zeros(16, 16);
        for a in 0..4 {
            for b in 0..4 {
                for i in 0..4 {
                    // (I ⊗ Fᵀ): block (b, b) = Fᵀ; (Fᵀ ⊗ I): block (a, b) = F[b, a] I.
                    k[(b * 4 + i, b * 4 + a)] += f[(a, i)];
                    k[(a * 4 + i, b * 4 + i)] += f[(b, a)];
                }
            }
        }
        let rhs = nalgebra::DVector::from_iterator(16, c.iter().map(|v| -v));
        let xr = k.lu().solve(&rhs).unwrap();
        let err = (nalgebra::DVector::from_iterator(16, x.iter().copied()) - xr).norm();
        assert!(err < 1e-12, "{err}");
        let unstable = -f;
        assert_eq!(lyapunov(&unstable, &c, 100), Err(LyapunovFailure::Unstable));
    }
}
