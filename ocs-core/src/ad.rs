//! Exact derivatives by forward-mode dual numbers (num-dual), seeded in chunks.
//!
//! A Jacobian of a function of `n = NX + NU` variables is taken in `⌈n / W⌉` passes, each
//! propagating `W` directional derivatives ([`DualSVec64<W>`](num_dual::DualSVec64)). One pass
//! of width `n` costs more than several narrow passes once `n` is large (every operation then
//! touches `n` derivative entries and the working set leaves the registers), so the width is a
//! compile-time choice: [`chunk_width`] by default (measured), `#[ocs::system(chunk = W)]` to
//! override.
//! Hessians use hyper-dual numbers over pairs of chunks (only the upper block triangle is
//! evaluated); least-squares costs can use the Gauss-Newton Hessian `JᵀJ` instead.
//!
//! These functions are what `#[ocs::system]` generates calls to; they are public so that a
//! hand-written [`SwitchedSystem`](crate::SwitchedSystem) can use them too. None allocates.

use crate::problem::{ConstraintValues, CostQuadratic};
use crate::Scalar;
use nalgebra::{SMatrix, SVector};
use num_dual::{Derivative, DualSVec64, HyperDualSVec64};

/// Default number of directions per forward pass for a function of `n` variables.
///
/// All at once up to 8, else 6: measured on the macro-defined HyQ flow map (48 variables,
/// `cargo bench -p ocs-models --bench flow_jacobian -- chunk`), a Jacobian took 358, 134, 184,
/// 160, 168, 322 and 504 µs with 4, 6, 8, 12, 16, 24 and 48 directions per pass: wide passes
/// spill the derivative parts out of registers and cache, narrow ones repeat the value work.
pub const fn chunk_width(n: usize) -> usize {
    if n == 0 {
        1
    } else if n <= 8 {
        n
    } else {
        6
    }
}

/// Whether `#[ocs::system]` differentiates a function of `n` variables from a recorded tape
/// ([`trace`](crate::trace)) by default: when dual numbers need more than one pass.
///
/// With one pass (`n ≤ 8`) the dual evaluation is already a single run of the function and
/// the tape's capture run plus its passes cost more (cartpole and the switched linear
/// system stay on dual numbers); `#[ocs::system(tape = true | false)]` overrides.
pub const fn use_tape(n: usize) -> bool {
    n > 8
}

/// [`jacobian`] from the function's tape when `tapes` is given and the structure can be taped
/// ([`trace::jacobian`](crate::trace::jacobian)), else by dual numbers. Same contract.
#[inline]
pub fn jacobian_with<F, const NX: usize, const NU: usize, const W: usize>(
    tapes: Option<&crate::trace::TapeCache>,
    f: &F,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    mut value: impl FnMut(usize, f64),
    mut deriv: impl FnMut(usize, usize, f64),
) -> (usize, usize)
where
    F: XuFunction<NX, NU>,
{
    if let Some(tapes) = tapes {
        if let Some(r) = crate::trace::jacobian(tapes, f, x, u, &mut value, &mut deriv) {
            return r;
        }
    }
    jacobian::<F, NX, NU, W>(f, x, u, value, deriv)
}

/// A function of `(x, u)` that can be evaluated with any [`Scalar`]; `#[ocs::system]` wraps each
/// model function (with its mode and time fixed) in one of these.
pub trait XuFunction<const NX: usize, const NU: usize> {
    /// What it returns for scalar `S`: a vector, a [`ConstraintVec`](crate::ConstraintVec) or
    /// one scalar.
    type Output<S: Scalar>: ConstraintValues<S>;
    /// Evaluates the function.
    fn eval<S: Scalar>(&self, x: &SVector<S, NX>, u: &SVector<S, NU>) -> Self::Output<S>;
}

/// Values and first derivatives of `F` at `(x, u)`.
///
/// Calls `value(i, y_i)` for every output and `deriv(i, j, ∂y_i/∂z_j)` for every output and
/// variable of `z = [x; u]` (`j < NX` for states, `NX + k` for input `k`). Returns the output
/// count and how many outputs overflowed their capacity.
#[inline]
pub fn jacobian<F, const NX: usize, const NU: usize, const W: usize>(
    f: &F,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    mut value: impl FnMut(usize, f64),
    mut deriv: impl FnMut(usize, usize, f64),
) -> (usize, usize)
where
    F: XuFunction<NX, NU>,
{
    let n = NX + NU;
    let mut xd: SVector<DualSVec64<W>, NX> = x.map(DualSVec64::from_re);
    let mut ud: SVector<DualSVec64<W>, NU> = u.map(DualSVec64::from_re);
    let mut count = 0;
    let mut overflow = 0;
    let mut start = 0;
    loop {
        let end = (start + W).min(n);
        for j in start..end {
            seed(&mut xd, &mut ud, x, u, j, Some(j - start));
        }
        let y = f.eval(&xd, &ud);
        if start == 0 {
            count = y.count();
            overflow = y.overflow();
            for i in 0..count {
                value(i, y.get(i).re);
            }
        }
        for i in 0..count {
            match y.get(i).eps.0 {
                Some(eps) => {
                    for j in start..end {
                        deriv(i, j, eps[j - start]);
                    }
                }
                None => {
                    for j in start..end {
                        deriv(i, j, 0.0);
                    }
                }
            }
        }
        for j in start..end {
            seed(&mut xd, &mut ud, x, u, j, None);
        }
        if end >= n {
            break;
        }
        start = end;
    }
    (count, overflow)
}

#[inline(always)]
fn seed<const NX: usize, const NU: usize, const W: usize>(
    xd: &mut SVector<DualSVec64<W>, NX>,
    ud: &mut SVector<DualSVec64<W>, NU>,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    j: usize,
    direction: Option<usize>,
) {
    let (slot, re) = if j < NX {
        (&mut xd[j], x[j])
    } else {
        (&mut ud[j - NX], u[j - NX])
    };
    *slot = match direction {
        Some(k) => DualSVec64::from_re(re).derivative(k),
        None => DualSVec64::from_re(re),
    };
}

/// Value, gradient and Hessian of a scalar function `F` of `z = [x; u]`.
///
/// Hyper-dual numbers carry two chunks of directions `(I, J)` and give the Hessian block
/// `∂²F/∂z_I∂z_J`; only blocks with `I ≤ J` are evaluated (`k(k+1)/2` passes for `k` chunks).
/// Calls `grad(j, ∂F/∂z_j)` once per variable and `hess(i, j, ∂²F/∂z_i∂z_j)` for every `i, j`.
#[inline]
pub fn hessian<F, const NX: usize, const NU: usize, const W: usize>(
    f: &F,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    mut grad: impl FnMut(usize, f64),
    mut hess: impl FnMut(usize, usize, f64),
) -> f64
where
    F: XuFunction<NX, NU>,
{
    type H<const W: usize> = HyperDualSVec64<W, W>;
    let n = NX + NU;
    let mut xd: SVector<H<W>, NX> = x.map(H::from_re);
    let mut ud: SVector<H<W>, NU> = u.map(H::from_re);
    let chunks = n.div_ceil(W).max(1);
    let mut value = 0.0;
    let mut e1 = SVector::<f64, W>::zeros();
    let mut e2 = SMatrix::<f64, 1, W>::zeros();
    for bi in 0..chunks {
        for bj in bi..chunks {
            let (si, ei) = (bi * W, ((bi + 1) * W).min(n));
            let (sj, ej) = (bj * W, ((bj + 1) * W).min(n));
            // Seed: z_j carries eps1 direction (j − si) if in chunk I, eps2 (j − sj) if in J.
            for j in si.min(sj)..ei.max(ej) {
                let in_i = j >= si && j < ei;
                let in_j = j >= sj && j < ej;
                if !(in_i || in_j) {
                    continue;
                }
                e1.fill(0.0);
                e2.fill(0.0);
                if in_i {
                    e1[j - si] = 1.0;
                }
                if in_j {
                    e2[j - sj] = 1.0;
                }
                let re = if j < NX { x[j] } else { u[j - NX] };
                let d = H::new(
                    re,
                    if in_i {
                        Derivative::some(e1)
                    } else {
                        Derivative::none()
                    },
                    if in_j {
                        Derivative::some(e2)
                    } else {
                        Derivative::none()
                    },
                    Derivative::none(),
                );
                if j < NX {
                    xd[j] = d;
                } else {
                    ud[j - NX] = d;
                }
            }
            let y = f.eval(&xd, &ud).get(0);
            if bi == 0 && bj == 0 {
                value = y.re;
            }
            if bi == bj {
                for j in si..ei {
                    grad(j, y.eps1.0.map_or(0.0, |g| g[j - si]));
                }
            }
            for i in si..ei {
                for j in sj..ej {
                    let h = y.eps1eps2.0.map_or(0.0, |m| m[(i - si, j - sj)]);
                    hess(i, j, h);
                    if bi != bj {
                        hess(j, i, h);
                    }
                }
            }
            for j in si.min(sj)..ei.max(ej) {
                if j < NX {
                    xd[j] = H::from_re(x[j]);
                } else {
                    ud[j - NX] = H::from_re(u[j - NX]);
                }
            }
        }
    }
    value
}

/// [`hessian`] of a scalar function of `(x, u)` into the blocks of a [`CostQuadratic`]:
/// value, `𝐪 = ∂F/∂x`, `𝐫 = ∂F/∂u`, `Q`, `R`, `P = ∂²F/∂x∂u`.
#[inline]
pub fn quadratic_into<F, const NX: usize, const NU: usize, const W: usize>(
    f: &F,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    out: &mut CostQuadratic<NX, NU>,
) where
    F: XuFunction<NX, NU>,
{
    let CostQuadratic {
        value,
        dx,
        du,
        dxx,
        duu,
        dxu,
    } = out;
    *value = hessian::<F, NX, NU, W>(
        f,
        x,
        u,
        |j, v| {
            if j < NX {
                dx[j] = v
            } else {
                du[j - NX] = v
            }
        },
        |i, j, v| match (i < NX, j < NX) {
            (true, true) => dxx[(i, j)] = v,
            (false, false) => duu[(i - NX, j - NX)] = v,
            (true, false) => dxu[(i, j - NX)] = v,
            // The (u, x) block is Pᵀ, written as P.
            (false, true) => {}
        },
    );
}

/// Gauss-Newton expansion of `½‖r(z)‖²` for a residual with `M` entries: value `½rᵀr`,
/// gradient `Jᵀr`, Hessian `JᵀJ` (exact when `r` is affine in `z`).
///
/// Writes the blocks of `z = [x; u]` separately: returns `(value, J_x, J_u, r)` for the caller
/// to assemble; `J_x`, `J_u` are `M × NX`, `M × NU`.
#[inline]
pub fn residual_jacobian<F, const NX: usize, const NU: usize, const M: usize, const W: usize>(
    f: &F,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    jx: &mut SMatrix<f64, M, NX>,
    ju: &mut SMatrix<f64, M, NU>,
    r: &mut SVector<f64, M>,
) where
    F: XuFunction<NX, NU>,
{
    residual_jacobian_with::<F, NX, NU, M, W>(None, f, x, u, jx, ju, r)
}

/// [`residual_jacobian`], from the function's tape when `tapes` is given (see
/// [`jacobian_with`]).
#[inline]
pub fn residual_jacobian_with<F, const NX: usize, const NU: usize, const M: usize, const W: usize>(
    tapes: Option<&crate::trace::TapeCache>,
    f: &F,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    jx: &mut SMatrix<f64, M, NX>,
    ju: &mut SMatrix<f64, M, NU>,
    r: &mut SVector<f64, M>,
) where
    F: XuFunction<NX, NU>,
{
    r.fill(0.0);
    jx.fill(0.0);
    ju.fill(0.0);
    jacobian_with::<F, NX, NU, W>(
        tapes,
        f,
        x,
        u,
        |i, v| {
            if i < M {
                r[i] = v
            }
        },
        |i, j, v| {
            if i < M {
                if j < NX {
                    jx[(i, j)] = v
                } else {
                    ju[(i, j - NX)] = v
                }
            }
        },
    );
}

/// The Gauss-Newton expansion of `½‖r‖²` from the residual's Jacobian blocks `J_x`, `J_u`:
/// value `½rᵀr`, `𝐪 = J_xᵀr`, `𝐫 = J_uᵀr`, `Q = J_xᵀJ_x`, `R = J_uᵀJ_u`, `P = J_xᵀJ_u`.
///
/// Row by row over each row's nonzero entries only: tracking residuals (one variable per row)
/// cost `O(M)` instead of the dense products' `O(M (NX + NU)²)`. A zero entry contributes
/// nothing (an infinite or NaN entry is kept, so it still poisons the blocks it touches).
pub fn gauss_newton_into<const NX: usize, const NU: usize, const M: usize>(
    jx: &SMatrix<f64, M, NX>,
    ju: &SMatrix<f64, M, NU>,
    r: &SVector<f64, M>,
    out: &mut CostQuadratic<NX, NU>,
) {
    out.value = r.norm_squared() * 0.5;
    out.dx.fill(0.0);
    out.du.fill(0.0);
    out.dxx.fill(0.0);
    out.duu.fill(0.0);
    out.dxu.fill(0.0);
    let mut ix = [0usize; NX];
    let mut iu = [0usize; NU];
    for i in 0..M {
        let mut nx = 0;
        for j in 0..NX {
            if jx[(i, j)] != 0.0 {
                ix[nx] = j;
                nx += 1;
            }
        }
        let mut nu = 0;
        for j in 0..NU {
            if ju[(i, j)] != 0.0 {
                iu[nu] = j;
                nu += 1;
            }
        }
        for &a in &ix[..nx] {
            let va = jx[(i, a)];
            out.dx[a] += va * r[i];
            for &b in &ix[..nx] {
                out.dxx[(a, b)] += va * jx[(i, b)];
            }
            for &b in &iu[..nu] {
                out.dxu[(a, b)] += va * ju[(i, b)];
            }
        }
        for &a in &iu[..nu] {
            let va = ju[(i, a)];
            out.du[a] += va * r[i];
            for &b in &iu[..nu] {
                out.duu[(a, b)] += va * ju[(i, b)];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::vector;

    struct Rosen;
    impl XuFunction<2, 1> for Rosen {
        type Output<S: Scalar> = S;
        fn eval<S: Scalar>(&self, x: &SVector<S, 2>, u: &SVector<S, 1>) -> S {
            let a = S::c(1.0) - x[0];
            let b = x[1] - x[0] * x[0];
            a * a + b * b * 100.0 + (x[0] * u[0]).sin() + u[0] * u[0] * u[0]
        }
    }

    fn rosen_hessian(z: [f64; 3]) -> [[f64; 3]; 3] {
        let [x0, x1, u] = z;
        let s = (x0 * u).sin();
        let c = (x0 * u).cos();
        [
            [
                2.0 - 400.0 * (x1 - x0 * x0) + 800.0 * x0 * x0 - u * u * s,
                -400.0 * x0,
                c - x0 * u * s,
            ],
            [-400.0 * x0, 200.0, 0.0],
            [c - x0 * u * s, 0.0, -x0 * x0 * s + 6.0 * u],
        ]
    }

    fn check_hessian<const W: usize>() {
        let (x, u) = (vector![0.3, -0.7], vector![1.1]);
        let mut g = [0.0; 3];
        let mut h = [[f64::NAN; 3]; 3];
        hessian::<_, 2, 1, W>(&Rosen, &x, &u, |j, v| g[j] = v, |i, j, v| h[i][j] = v);
        let exact = rosen_hessian([0.3, -0.7, 1.1]);
        for i in 0..3 {
            for j in 0..3 {
                assert!((h[i][j] - exact[i][j]).abs() < 1e-10, "W={W} H[{i}][{j}]");
            }
        }
        let gx0 = -2.0 * 0.7 - 400.0 * 0.3 * (-0.7 - 0.09) + 1.1 * (0.33f64).cos();
        assert!((g[0] - gx0).abs() < 1e-10);
    }

    #[test]
    fn hessian_is_exact_for_every_chunk_width() {
        check_hessian::<1>();
        check_hessian::<2>();
        check_hessian::<3>();
    }

    struct Lin;
    impl XuFunction<3, 2> for Lin {
        type Output<S: Scalar> = SVector<S, 2>;
        fn eval<S: Scalar>(&self, x: &SVector<S, 3>, u: &SVector<S, 2>) -> SVector<S, 2> {
            SVector::from([x[0] * u[1] + x[2] * 2.0, x[1] * x[1] - u[0]])
        }
    }

    fn check_jacobian<const W: usize>() {
        let (x, u) = (vector![1.0, 2.0, 3.0], vector![4.0, 5.0]);
        let mut jac = [[f64::NAN; 5]; 2];
        let mut val = [0.0; 2];
        let (n, o) =
            jacobian::<_, 3, 2, W>(&Lin, &x, &u, |i, v| val[i] = v, |i, j, v| jac[i][j] = v);
        assert_eq!((n, o), (2, 0));
        assert_eq!(val, [11.0, 0.0]);
        assert_eq!(jac, [[5.0, 0.0, 2.0, 0.0, 1.0], [0.0, 4.0, 0.0, -1.0, 0.0]]);
    }

    #[test]
    fn sparse_gauss_newton_equals_the_dense_products() {
        let jx = SMatrix::<f64, 4, 3>::from_fn(|i, j| {
            if (i + j) % 3 == 0 {
                0.0
            } else {
                (i * 3 + j) as f64 * 0.7 - 2.0
            }
        });
        let ju = SMatrix::<f64, 4, 2>::from_fn(|i, j| {
            if i == j {
                1.5
            } else if i == 3 {
                -0.3
            } else {
                0.0
            }
        });
        let r = SVector::<f64, 4>::from([0.3, -1.2, 2.0, 0.5]);
        let mut out = CostQuadratic::<3, 2>::default();
        gauss_newton_into(&jx, &ju, &r, &mut out);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-13 * (1.0 + b.abs());
        assert!(close(out.value, 0.5 * r.norm_squared()));
        assert!(out
            .dx
            .iter()
            .zip((jx.transpose() * r).iter())
            .all(|(a, b)| close(*a, *b)));
        assert!(out
            .du
            .iter()
            .zip((ju.transpose() * r).iter())
            .all(|(a, b)| close(*a, *b)));
        assert!(out
            .dxx
            .iter()
            .zip((jx.transpose() * jx).iter())
            .all(|(a, b)| close(*a, *b)));
        assert!(out
            .duu
            .iter()
            .zip((ju.transpose() * ju).iter())
            .all(|(a, b)| close(*a, *b)));
        assert!(out
            .dxu
            .iter()
            .zip((jx.transpose() * ju).iter())
            .all(|(a, b)| close(*a, *b)));
    }

    #[test]
    fn jacobian_is_exact_for_every_chunk_width() {
        check_jacobian::<1>();
        check_jacobian::<2>();
        check_jacobian::<4>();
        check_jacobian::<5>();
        check_jacobian::<8>();
    }
}
