//! CARE tests against closed forms, a null-space reduction, the SLQ Riccati ODE run to steady
//! state, and the error cases.

use super::*;
use crate::problem::LqPoint;
use crate::slq::riccati::{riccati_rhs, RiccatiState};
use nalgebra::{SMatrix, SymmetricEigen};

/// Tiny deterministic generator (Knuth's MMIX LCG), uniform in `[-1, 1)`.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
    fn matrix<const R: usize, const C: usize>(&mut self, scale: f64) -> SMatrix<f64, R, C> {
        SMatrix::from_fn(|_, _| scale * self.next())
    }
    /// `XXᵀ + shift I`.
    fn spd<const N: usize>(&mut self, shift: f64) -> SMatrix<f64, N, N> {
        let x = self.matrix::<N, N>(1.0);
        x * x.transpose() + SMatrix::identity() * shift
    }
}

fn settings() -> CareSettings {
    CareSettings::default()
}

/// Residual of the standard-form CARE computed from scratch (explicit `R⁻¹`), relative.
fn std_residual<const NX: usize, const NU: usize>(
    a: &SMatrix<f64, NX, NX>,
    b: &SMatrix<f64, NX, NU>,
    q: &SMatrix<f64, NX, NX>,
    r: &SMatrix<f64, NU, NU>,
    n: &SMatrix<f64, NX, NU>,
    s: &SMatrix<f64, NX, NX>,
) -> f64 {
    let r_inv = r.try_inverse().unwrap();
    let sbn = s * b + n;
    let quad = sbn * r_inv * sbn.transpose();
    let res = a.transpose() * s + s * a - quad + q;
    res.norm() / (q.norm() + 2.0 * (a.transpose() * s).norm() + quad.norm())
}

/// With nalgebra's Schur decomposition (independent of the solver's QR kernel).
fn abscissa<const N: usize>(m: &SMatrix<f64, N, N>) -> f64 {
    nalgebra::DMatrix::from_column_slice(N, N, m.as_slice())
        .complex_eigenvalues()
        .iter()
        .fold(f64::NEG_INFINITY, |acc, z| acc.max(z.re))
}

fn rel_err<const R: usize, const C: usize>(x: &SMatrix<f64, R, C>, y: &SMatrix<f64, R, C>) -> f64 {
    (x - y).norm() / y.norm().max(1e-300)
}

#[test]
fn scalar_closed_form() {
    for &(a, b, q, r) in &[
        (1.3, 0.7, 2.0, 0.5),
        (-2.0, 1.0, 1.0, 1.0),
        (0.0, 3.0, 0.1, 4.0),
        (10.0, 0.01, 1e-3, 1e2),
    ] {
        let sol = care(
            &SMatrix::<f64, 1, 1>::new(a),
            &SMatrix::<f64, 1, 1>::new(b),
            &SMatrix::<f64, 1, 1>::new(q),
            &SMatrix::<f64, 1, 1>::new(r),
            None,
            &settings(),
        )
        .unwrap();
        let s_ref: f64 = (a * r + (a * a * r * r + b * b * q * r).sqrt()) / (b * b);
        let k_ref = -b * s_ref / r;
        let err = (sol.s[(0, 0)] - s_ref).abs() / s_ref;
        assert!(
            err < 1e-12,
            "a={a}: s={} vs {s_ref}: {err:e}",
            sol.s[(0, 0)]
        );
        assert!((sol.gain[(0, 0)] - k_ref).abs() <= 1e-12 * k_ref.abs());
        assert!((sol.spectral_abscissa - (a + b * k_ref)).abs() < 1e-10);
        assert!(sol.spectral_abscissa < 0.0);
        assert_eq!(sol.start, CareStart::Cold);
    }
}

#[test]
fn double_integrator_closed_form() {
    let a = SMatrix::<f64, 2, 2>::new(0.0, 1.0, 0.0, 0.0);
    let b = SMatrix::<f64, 2, 1>::new(0.0, 1.0);
    let q = SMatrix::<f64, 2, 2>::identity();
    let r = SMatrix::<f64, 1, 1>::new(1.0);
    let sol = care(&a, &b, &q, &r, None, &settings()).unwrap();
    let r3 = 3f64.sqrt();
    let s_ref = SMatrix::<f64, 2, 2>::new(r3, 1.0, 1.0, r3);
    let err = rel_err(&sol.s, &s_ref);
    assert!(err < 1e-14, "{err:e}");
    // K = −[1, √3]; closed-loop poles −(√3 ± i)/2.
    let k_err = rel_err(&sol.gain, &SMatrix::<f64, 1, 2>::new(-1.0, -r3));
    assert!(k_err < 1e-14, "{k_err:e}");
    assert!((sol.spectral_abscissa + r3 / 2.0).abs() < 1e-12);
}

/// Integrates the SLQ solver's own Riccati-like ODE (`slq::riccati::riccati_rhs`) backward
/// from `S = 0` by RK4 until it is stationary: an independent reference for the projected form.
fn riccati_steady_state<const NX: usize, const NU: usize>(
    p: &ProjectedLq<NX, NU>,
    h: f64,
    max_steps: usize,
) -> SMatrix<f64, NX, NX> {
    let mut y = RiccatiState::<NX>::default();
    let mut k = [
        RiccatiState::<NX>::default(),
        RiccatiState::default(),
        RiccatiState::default(),
        RiccatiState::default(),
    ];
    // Backward in time: dS/dτ = −Ṡ.
    let f = |y: &RiccatiState<NX>, dy: &mut RiccatiState<NX>| {
        riccati_rhs(p, y, dy);
        dy.s_mat = -dy.s_mat;
    };
    for _ in 0..max_steps {
        let mut tmp = y.clone();
        f(&y, &mut k[0]);
        tmp.s_mat = y.s_mat + k[0].s_mat * (0.5 * h);
        f(&tmp, &mut k[1]);
        tmp.s_mat = y.s_mat + k[1].s_mat * (0.5 * h);
        f(&tmp, &mut k[2]);
        tmp.s_mat = y.s_mat + k[2].s_mat * h;
        f(&tmp, &mut k[3]);
        let ds = (k[0].s_mat + k[1].s_mat * 2.0 + k[2].s_mat * 2.0 + k[3].s_mat) * (h / 6.0);
        y.s_mat += ds;
        if ds.norm() <= 1e-15 * y.s_mat.norm() {
            break;
        }
    }
    y.s_mat
}

#[test]
fn random_stabilisable_systems_residual_and_stability() {
    let mut worst = 0.0f64;
    for seed in 1..=20u64 {
        let mut rng = Lcg(seed);
        // Open-loop unstable in general: entries of size 1.
        let a = rng.matrix::<6, 6>(1.0);
        let b = rng.matrix::<6, 3>(1.0);
        let q = rng.spd::<6>(0.1);
        let r = rng.spd::<3>(0.5);
        let sol = care(&a, &b, &q, &r, None, &settings()).unwrap();
        let rel = std_residual(&a, &b, &q, &r, &SMatrix::zeros(), &sol.s);
        worst = worst.max(rel);
        assert!(rel <= 1e-9, "seed {seed}: {rel:e}");
        assert!(sol.relative_residual <= 1e-11);
        let acl = a + b * sol.gain;
        let abs = abscissa(&acl);
        assert!(abs < 0.0, "seed {seed}: {abs}");
        assert!((abs - sol.spectral_abscissa).abs() < 1e-9);
        assert!(rel_err(&sol.s, &sol.s.transpose()) == 0.0);
        let min_eig = SymmetricEigen::new(sol.s).eigenvalues.min();
        assert!(min_eig > 0.0, "seed {seed}: S not pd ({min_eig})");
    }
    eprintln!("random 6×3: worst relative residual {worst:e}");
}

#[test]
fn random_system_matches_riccati_ode_steady_state() {
    let mut rng = Lcg(42);
    let a = rng.matrix::<6, 6>(0.5);
    let b = rng.matrix::<6, 3>(1.0);
    let q = rng.spd::<6>(0.5);
    let r = rng.spd::<3>(0.5);
    let sol = care(&a, &b, &q, &r, None, &settings()).unwrap();
    let p = ProjectedLq::<6, 3> {
        a,
        b,
        q,
        w: r.try_inverse().unwrap(),
        ..Default::default()
    };
    let s_ode = riccati_steady_state(&p, 2e-3, 200_000);
    let err = rel_err(&sol.s, &s_ode);
    assert!(err < 1e-10, "{err:e}");
}

#[test]
fn cross_term_scalar_closed_form_and_matrix_residual() {
    // Scalar: completing the square, a' = a − bn/r, q' = q − n²/r.
    let (a, b, q, r, n) = (0.8, 1.5, 3.0, 0.7, 0.4);
    let sol = care(
        &SMatrix::<f64, 1, 1>::new(a),
        &SMatrix::<f64, 1, 1>::new(b),
        &SMatrix::<f64, 1, 1>::new(q),
        &SMatrix::<f64, 1, 1>::new(r),
        Some(&SMatrix::<f64, 1, 1>::new(n)),
        &settings(),
    )
    .unwrap();
    let (ap, qp) = (a - b * n / r, q - n * n / r);
    let s_ref: f64 = (ap * r + (ap * ap * r * r + b * b * qp * r).sqrt()) / (b * b);
    let k_ref = -(b * s_ref + n) / r;
    assert!(
        (sol.s[(0, 0)] - s_ref).abs() < 1e-13 * s_ref,
        "{}",
        sol.s[(0, 0)]
    );
    assert!((sol.gain[(0, 0)] - k_ref).abs() < 1e-13 * k_ref.abs());

    // Matrix: convex joint cost [Q N; Nᵀ R] = XXᵀ + 0.1 I.
    for seed in 100..110u64 {
        let mut rng = Lcg(seed);
        let a = rng.matrix::<5, 5>(1.0);
        let b = rng.matrix::<5, 2>(1.0);
        let j = rng.spd::<7>(0.1);
        let q: SMatrix<f64, 5, 5> = j.fixed_view::<5, 5>(0, 0).into();
        let n: SMatrix<f64, 5, 2> = j.fixed_view::<5, 2>(0, 5).into();
        let r: SMatrix<f64, 2, 2> = j.fixed_view::<2, 2>(5, 5).into();
        let sol = care(&a, &b, &q, &r, Some(&n), &settings()).unwrap();
        let rel = std_residual(&a, &b, &q, &r, &n, &sol.s);
        assert!(rel <= 1e-9, "seed {seed}: {rel:e}");
        let k_ref = -r.try_inverse().unwrap() * (b.transpose() * sol.s + n.transpose());
        assert!(rel_err(&sol.gain, &k_ref) < 1e-12);
        assert!(abscissa(&(a + b * sol.gain)) < 0.0);
        // Against the reduction without cross term (a', q') by hand.
        let r_inv = r.try_inverse().unwrap();
        let sol2 = care(
            &(a - b * r_inv * n.transpose()),
            &b,
            &(q - n * r_inv * n.transpose()),
            &r,
            None,
            &settings(),
        )
        .unwrap();
        assert!(rel_err(&sol.s, &sol2.s) < 1e-11);
    }
}

/// An LQ point with `nc` state-input constraints (rows of `D` of full rank).
fn constrained_point<const NX: usize, const NU: usize>(seed: u64, nc: usize) -> LqPoint<NX, NU> {
    let mut rng = Lcg(seed);
    let mut lq = LqPoint::<NX, NU>::new(0);
    lq.flow.a = rng.matrix(1.0);
    lq.flow.b = rng.matrix(1.0);
    lq.cost.dxx = rng.spd(0.2);
    lq.cost.duu = rng.spd(0.5);
    lq.cost.dxu = rng.matrix(0.1);
    lq.state_input_eq.count = nc;
    for i in 0..nc {
        for j in 0..NU {
            lq.state_input_eq.d[(i, j)] = rng.next() + if i == j { 2.0 } else { 0.0 };
        }
        for j in 0..NX {
            lq.state_input_eq.c[(i, j)] = rng.next();
        }
    }
    lq
}

/// The projected solution against the null-space reduction `u = −D⁺Cx + Zv` (`D⁺` the plain
/// pseudo-inverse, `Z` an orthonormal basis of `ker D`), solved as a standard CARE in `v` with
/// cross term. `NV = NU − nc`.
fn check_null_space<const NX: usize, const NU: usize, const NV: usize>(seed: u64) {
    let nc = NU - NV;
    let lq = constrained_point::<NX, NU>(seed, nc);
    let mut p = ProjectedLq::default();
    p.project(&lq, 0.0).unwrap();
    let sol = care_projected(&p, &settings()).unwrap();

    let d = lq.state_input_eq.d;
    let c = lq.state_input_eq.c;
    // D⁺ = Dᵀ(DDᵀ)⁻¹ on the active rows (the rest of D and C are zero).
    let mut ddt = d * d.transpose();
    for i in nc..NU {
        ddt[(i, i)] = 1.0;
    }
    let d_pinv = d.transpose() * ddt.try_inverse().unwrap();
    let e_mat = -(d_pinv * c);
    // ker D = range of the projector I − D⁺D: Gram–Schmidt on its columns.
    let proj = SMatrix::<f64, NU, NU>::identity() - d_pinv * d;
    let mut z = SMatrix::<f64, NU, NV>::zeros();
    let mut k = 0;
    for i in 0..NU {
        let mut col = proj.column(i).into_owned();
        for j in 0..k {
            let zj = z.column(j).into_owned();
            col -= zj * zj.dot(&col);
        }
        if col.norm() > 1e-6 && k < NV {
            z.set_column(k, &col.normalize());
            k += 1;
        }
    }
    assert_eq!(k, NV);
    assert!((d * z).norm() < 1e-12);
    let (a, b, q, r, pm) = (lq.flow.a, lq.flow.b, lq.cost.dxx, lq.cost.duu, lq.cost.dxu);
    let a_r = a + b * e_mat;
    let b_r = b * z;
    let q_r = q + e_mat.transpose() * r * e_mat + pm * e_mat + (pm * e_mat).transpose();
    let n_r = (pm + e_mat.transpose() * r) * z;
    let r_r = z.transpose() * r * z;
    let reference = care(&a_r, &b_r, &q_r, &r_r, Some(&n_r), &settings()).unwrap();
    let err = rel_err(&sol.s, &reference.s);
    assert!(err < 1e-11, "seed {seed}: S {err:e}");
    let l_ref = e_mat + z * reference.gain;
    let gerr = rel_err(&sol.gain, &l_ref);
    assert!(gerr < 1e-11, "seed {seed}: L {gerr:e}");
    // The gain satisfies the constraints: C + DL = 0.
    assert!((c + d * sol.gain).norm() < 1e-10 * c.norm());
    assert!(sol.relative_residual <= 1e-11);
    assert!(sol.spectral_abscissa < 0.0);
    assert!(abscissa(&(a + b * sol.gain)) < 0.0);
    eprintln!("null space NX={NX} NU={NU} nc={nc} seed {seed}: S {err:e}, L {gerr:e}");
}

#[test]
fn projected_matches_null_space_reduction() {
    for seed in 1..=5 {
        check_null_space::<4, 3, 2>(seed);
        check_null_space::<6, 4, 2>(seed + 10);
        check_null_space::<5, 3, 1>(seed + 20);
    }
}

#[test]
fn projected_matches_riccati_ode_steady_state() {
    let lq = constrained_point::<5, 3>(7, 1);
    let mut p = ProjectedLq::default();
    p.project(&lq, 0.0).unwrap();
    let sol = care_projected(&p, &settings()).unwrap();
    let s_ode = riccati_steady_state(&p, 2e-3, 200_000);
    let err = rel_err(&sol.s, &s_ode);
    assert!(err < 1e-10, "{err:e}");
}

#[test]
fn unconstrained_projection_equals_standard_form() {
    let lq = constrained_point::<4, 2>(3, 0);
    let mut p = ProjectedLq::default();
    p.project(&lq, 0.0).unwrap();
    let proj = care_projected(&p, &settings()).unwrap();
    let std = care(
        &lq.flow.a,
        &lq.flow.b,
        &lq.cost.dxx,
        &lq.cost.duu,
        Some(&lq.cost.dxu),
        &settings(),
    )
    .unwrap();
    assert!(rel_err(&proj.s, &std.s) < 1e-12);
    assert!(rel_err(&proj.gain, &std.gain) < 1e-12);
}

#[test]
fn uncontrollable_unstable_mode_is_not_stabilisable() {
    let a = SMatrix::<f64, 2, 2>::new(1.0, 0.0, 0.0, -1.0);
    let b = SMatrix::<f64, 2, 1>::new(0.0, 1.0);
    let err = care(
        &a,
        &b,
        &SMatrix::identity(),
        &SMatrix::<f64, 1, 1>::new(1.0),
        None,
        &settings(),
    )
    .unwrap_err();
    assert_eq!(err, LqrError::NotStabilisable);
    // Coupled and in a rotated basis.
    let mut rng = Lcg(5);
    let t = rng.matrix::<3, 3>(1.0) + SMatrix::identity() * 2.0;
    let t_inv = t.try_inverse().unwrap();
    let a0 = SMatrix::<f64, 3, 3>::new(0.5, 0.0, 0.0, 1.0, -1.0, 2.0, 0.3, 0.0, 1.0);
    let b0 = SMatrix::<f64, 3, 1>::new(0.0, 1.0, 1.0);
    // x₀ obeys ẋ₀ = 0.5x₀ whatever u: unstable, uncontrollable.
    let err = care(
        &(t * a0 * t_inv),
        &(t * b0),
        &SMatrix::identity(),
        &SMatrix::<f64, 1, 1>::new(1.0),
        None,
        &settings(),
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            LqrError::NotStabilisable | LqrError::NotStabilising { .. }
        ),
        "{err:?}"
    );
}

#[test]
fn imaginary_axis_eigenvalues() {
    // An undamped oscillator with no state weight: ±i is unobservable, so the Hamiltonian keeps
    // it.
    let a = SMatrix::<f64, 2, 2>::new(0.0, 1.0, -1.0, 0.0);
    let b = SMatrix::<f64, 2, 1>::new(0.0, 1.0);
    let err = care(
        &a,
        &b,
        &SMatrix::zeros(),
        &SMatrix::<f64, 1, 1>::new(1.0),
        None,
        &settings(),
    )
    .unwrap_err();
    assert!(
        matches!(err, LqrError::ImaginaryAxisEigenvalues { .. }),
        "{err:?}"
    );
}

/// A stance-like model: `x₀` (a foot's world position) is invariant, `x₁, x₂` a controlled
/// double integrator, weights coupling them.
fn marginal_model() -> (
    SMatrix<f64, 3, 3>,
    SMatrix<f64, 3, 1>,
    SMatrix<f64, 3, 3>,
    SMatrix<f64, 1, 1>,
) {
    let a = SMatrix::<f64, 3, 3>::new(0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0);
    let b = SMatrix::<f64, 3, 1>::new(0.0, 0.0, 1.0);
    let q = SMatrix::<f64, 3, 3>::new(2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
    (a, b, q, SMatrix::<f64, 1, 1>::new(1.0))
}

#[test]
fn uncontrollable_marginal_mode_needs_discount() {
    let (a, b, q, r) = marginal_model();
    let err = care(&a, &b, &q, &r, None, &settings()).unwrap_err();
    assert!(
        matches!(err, LqrError::ImaginaryAxisEigenvalues { .. }),
        "{err:?}"
    );
    // Rotated basis and coupled weight: no exact zeros left in H.
    let mut rng = Lcg(9);
    let t = rng.matrix::<3, 3>(0.5) + SMatrix::identity() * 2.0;
    let t_inv = t.try_inverse().unwrap();
    let (at, bt) = (t * a * t_inv, t * b);
    let qt = t_inv.transpose() * rng.spd::<3>(0.5) * t_inv;
    let err = care(&at, &bt, &qt, &r, None, &settings()).unwrap_err();
    assert!(
        matches!(
            err,
            LqrError::ImaginaryAxisEigenvalues { .. } | LqrError::NotStabilising { .. }
        ),
        "{err:?}"
    );

    for eps in [0.01, 0.1, 1.0] {
        let set = CareSettings {
            discount: eps,
            ..settings()
        };
        let sol = care(&a, &b, &q, &r, None, &set).unwrap();
        // The invariant coordinate decouples: −2εs₀₀ + q₀₀ = 0.
        let s00_ref = q[(0, 0)] / (2.0 * eps);
        assert!(
            (sol.s[(0, 0)] - s00_ref).abs() < 1e-12 * s00_ref,
            "{}",
            sol.s
        );
        // The shifted equation holds.
        let a_eps = a - SMatrix::<f64, 3, 3>::identity() * eps;
        let rel = std_residual(&a_eps, &b, &q, &r, &SMatrix::zeros(), &sol.s);
        assert!(rel < 1e-12, "ε={eps}: {rel:e}");
        // The undiscounted closed loop keeps the invariant mode at 0, below ε.
        assert!(sol.spectral_abscissa.abs() < 1e-12);
        assert!(sol.spectral_abscissa < eps);

        let sol = care(&at, &bt, &qt, &r, None, &set).unwrap();
        let a_eps = at - SMatrix::<f64, 3, 3>::identity() * eps;
        let rel = std_residual(&a_eps, &bt, &qt, &r, &SMatrix::zeros(), &sol.s);
        assert!(rel < 1e-10, "rotated, ε={eps}: {rel:e}");
        assert!(SymmetricEigen::new(sol.s).eigenvalues.min() > 0.0);
        assert!(abscissa(&(a_eps + bt * sol.gain)) < 0.0);
    }
}

#[test]
fn warm_starts() {
    let mut rng = Lcg(77);
    let a = rng.matrix::<6, 6>(1.0);
    let b = rng.matrix::<6, 3>(1.0);
    let q = rng.spd::<6>(0.1);
    let r = rng.spd::<3>(0.5);
    let mut solver = CareSolver::<6, 3>::new(settings()).unwrap();
    let cold = solver.solve(&a, &b, &q, &r, None, None).unwrap();
    assert_eq!(cold.start, CareStart::Cold);
    assert!(cold.sign_iterations > 0);

    // From the exact solution: nothing to do.
    let warm = solver.solve(&a, &b, &q, &r, None, Some(&cold.s)).unwrap();
    assert_eq!(warm.start, CareStart::Warm);
    assert_eq!((warm.sign_iterations, warm.newton_iterations), (0, 0));
    assert_eq!(warm.s, cold.s);

    // Next MPC cycle: slightly different data.
    let a2 = a + rng.matrix::<6, 6>(1e-4);
    let reference = solver.solve(&a2, &b, &q, &r, None, None).unwrap();
    let warm = solver.solve(&a2, &b, &q, &r, None, Some(&cold.s)).unwrap();
    assert_eq!(warm.start, CareStart::Warm);
    assert_eq!(warm.sign_iterations, 0);
    assert!(warm.newton_iterations <= 3, "{}", warm.newton_iterations);
    assert!(rel_err(&warm.s, &reference.s) < 1e-11);

    // Far data: rejected by its residual, or used if Newton is quick; either way right.
    let a3 = a + rng.matrix::<6, 6>(0.1);
    let reference = solver.solve(&a3, &b, &q, &r, None, None).unwrap();
    let far = solver.solve(&a3, &b, &q, &r, None, Some(&cold.s)).unwrap();
    assert!(
        matches!(
            far.start,
            CareStart::WarmRejected(WarmRejection::ResidualTooLarge { relative_residual })
                if relative_residual > 5e-4
        ),
        "{:?}",
        far.start
    );
    assert!(rel_err(&far.s, &reference.s) < 1e-11);

    // A non-stabilising warm start (A has unstable modes, S₀ = 0 leaves them): too far, and
    // when tried anyway, the Lyapunov solve of the first Newton step rejects it.
    assert!(abscissa(&a) > 0.0);
    let rejected = solver
        .solve(&a, &b, &q, &r, None, Some(&SMatrix::zeros()))
        .unwrap();
    assert!(matches!(
        rejected.start,
        CareStart::WarmRejected(WarmRejection::ResidualTooLarge { .. })
    ));
    let mut always = CareSolver::<6, 3>::new(CareSettings {
        warm_start_max_residual: f64::INFINITY,
        ..settings()
    })
    .unwrap();
    let rejected = always
        .solve(&a, &b, &q, &r, None, Some(&SMatrix::zeros()))
        .unwrap();
    assert_eq!(
        rejected.start,
        CareStart::WarmRejected(WarmRejection::NotStabilising)
    );
    assert!(rel_err(&rejected.s, &cold.s) < 1e-11);

    // The anti-stabilising root of a scalar CARE solves the equation exactly: only the final
    // stability check can reject it.
    let (a1, b1, q1, r1) = (1.0f64, 1.0f64, 1.0f64, 1.0f64);
    let s_minus = (a1 * r1 - (a1 * a1 * r1 * r1 + b1 * b1 * q1 * r1).sqrt()) / (b1 * b1);
    let s_plus = (a1 * r1 + (a1 * a1 * r1 * r1 + b1 * b1 * q1 * r1).sqrt()) / (b1 * b1);
    let mut solver1 = CareSolver::<1, 1>::new(settings()).unwrap();
    let m = |v: f64| SMatrix::<f64, 1, 1>::new(v);
    let sol = solver1
        .solve(&m(a1), &m(b1), &m(q1), &m(r1), None, Some(&m(s_minus)))
        .unwrap();
    assert_eq!(
        sol.start,
        CareStart::WarmRejected(WarmRejection::NotStabilising)
    );
    assert!((sol.s[(0, 0)] - s_plus).abs() < 1e-14);

    // Projected form, warm.
    let lq = constrained_point::<6, 4>(8, 2);
    let mut p = ProjectedLq::default();
    p.project(&lq, 0.0).unwrap();
    let mut solver = CareSolver::<6, 4>::new(settings()).unwrap();
    let cold = solver.solve_projected(&p, None).unwrap();
    p.a += rng.matrix::<6, 6>(1e-4);
    let warm = solver.solve_projected(&p, Some(&cold.s)).unwrap();
    let reference = solver.solve_projected(&p, None).unwrap();
    assert_eq!(warm.start, CareStart::Warm);
    assert!(rel_err(&warm.s, &reference.s) < 1e-11);
}

#[test]
fn input_errors() {
    let a = SMatrix::<f64, 2, 2>::new(0.0, 1.0, 0.0, 0.0);
    let b = SMatrix::<f64, 2, 1>::new(0.0, 1.0);
    let q = SMatrix::<f64, 2, 2>::identity();
    let r = SMatrix::<f64, 1, 1>::new(1.0);
    let s = settings();
    let mut bad = a;
    bad[(0, 1)] = f64::NAN;
    assert_eq!(
        care(&bad, &b, &q, &r, None, &s).unwrap_err(),
        LqrError::NonFinite { input: LqrInput::A }
    );
    let inf = SMatrix::<f64, 2, 1>::new(f64::INFINITY, 0.0);
    assert_eq!(
        care(&a, &b, &q, &r, Some(&inf), &s).unwrap_err(),
        LqrError::NonFinite {
            input: LqrInput::CrossTerm
        }
    );
    for r_bad in [0.0, -1.0] {
        assert_eq!(
            care(&a, &b, &q, &SMatrix::<f64, 1, 1>::new(r_bad), None, &s).unwrap_err(),
            LqrError::InputWeightNotPositiveDefinite
        );
    }
    let mut solver = CareSolver::<2, 1>::new(s.clone()).unwrap();
    let nan_s = SMatrix::<f64, 2, 2>::from_element(f64::NAN);
    assert_eq!(
        solver
            .solve(&a, &b, &q, &r, None, Some(&nan_s))
            .unwrap_err(),
        LqrError::NonFinite {
            input: LqrInput::WarmStart
        }
    );
    let p = ProjectedLq::<2, 1> {
        a,
        b,
        q,
        w: SMatrix::<f64, 1, 1>::new(-1.0),
        ..Default::default()
    };
    assert_eq!(
        care_projected(&p, &s).unwrap_err(),
        LqrError::WeightNotPositiveSemidefinite
    );
    for (set, field) in [
        (
            CareSettings {
                discount: -0.1,
                ..settings()
            },
            CareSetting::Discount,
        ),
        (
            CareSettings {
                tolerance: 0.0,
                ..settings()
            },
            CareSetting::Tolerance,
        ),
        (
            CareSettings {
                max_sign_iterations: 0,
                ..settings()
            },
            CareSetting::MaxSignIterations,
        ),
        (
            CareSettings {
                warm_start_max_residual: f64::NAN,
                ..settings()
            },
            CareSetting::WarmStartMaxResidual,
        ),
    ] {
        assert_eq!(
            CareSolver::<2, 1>::new(set).unwrap_err(),
            LqrError::InvalidSetting { field }
        );
    }
    let set: CareSettings = toml::from_str("discount = 0.05").unwrap();
    assert_eq!(set.discount, 0.05);
    assert_eq!(set.tolerance, settings().tolerance);
}

/// HyQ-size projected LQ data: 24 states, 24 inputs, 14 state-input constraints (a trot
/// mode), dense seeded data. With `marginal`, the first 3 states are invariant (rows of `A` and
/// `B` zero), like a stance foot's world position.
pub(super) fn hyq_size_point(seed: u64, marginal: bool) -> ProjectedLq<24, 24> {
    const N: usize = 24;
    let mut rng = Lcg(seed);
    let mut lq = LqPoint::<N, N>::new(0);
    lq.flow.a = rng.matrix(0.3);
    lq.flow.b = rng.matrix(0.3);
    if marginal {
        for i in 0..3 {
            lq.flow.a.row_mut(i).fill(0.0);
            lq.flow.b.row_mut(i).fill(0.0);
        }
    }
    lq.cost.duu = rng.spd::<N>(1.0) * 0.1;
    lq.cost.dxx = rng.spd::<N>(1.0) * 0.1;
    lq.state_input_eq.count = 14;
    for i in 0..14 {
        for j in 0..N {
            lq.state_input_eq.d[(i, j)] = rng.next() + if i == j { 3.0 } else { 0.0 };
            lq.state_input_eq.c[(i, j)] = 0.3 * rng.next();
        }
    }
    let mut p = ProjectedLq::default();
    p.project(&lq, 0.0).unwrap();
    p
}

/// HyQ size, plain and with marginal modes plus discount. Prints the solve times
/// (`cargo test --release -p ocs-core lqr -- --nocapture`); the criterion bench `care` is the
/// reference measurement.
#[test]
fn hyq_size_projected() {
    for (marginal, discount) in [(false, 0.0), (true, 0.05)] {
        let mut p = hyq_size_point(2024, marginal);
        let set = CareSettings {
            discount,
            ..settings()
        };
        if marginal {
            assert!(matches!(
                care_projected(&p, &settings()),
                Err(LqrError::ImaginaryAxisEigenvalues { .. } | LqrError::NotStabilising { .. })
            ));
        }
        let mut solver = CareSolver::<24, 24>::new(set).unwrap();
        let t0 = std::time::Instant::now();
        let cold = solver.solve_projected(&p, None).unwrap();
        let t_cold = t0.elapsed();
        assert!(cold.relative_residual <= 1e-11);
        assert!(cold.spectral_abscissa < discount);
        let mut shifted = p.clone();
        for i in 0..24 {
            shifted.a[(i, i)] -= discount;
        }
        // RK4 stops at a zero of the right-hand side whatever the step, so the step only needs to
        // be stable.
        let s_ode = riccati_steady_state(&shifted, 2e-2, 200_000);
        let err = rel_err(&cold.s, &s_ode);
        assert!(err < 1e-9, "{err:e}");
        let mut rng = Lcg(3);
        let da = rng.matrix::<24, 24>(1e-4);
        for i in 0..24 {
            if !marginal || i >= 3 {
                for j in 0..24 {
                    p.a[(i, j)] += da[(i, j)];
                }
            }
        }
        let t0 = std::time::Instant::now();
        let warm = solver.solve_projected(&p, Some(&cold.s)).unwrap();
        let t_warm = t0.elapsed();
        assert_eq!(warm.start, CareStart::Warm);
        eprintln!(
            "24×24 projected (marginal {marginal}, ε = {discount}): cold {t_cold:?} ({} sign + \
             {} Newton, rel. residual {:e}, abscissa {:.3e}), warm {t_warm:?} ({} Newton, {:e}); \
             vs Riccati ODE steady state {err:e}",
            cold.sign_iterations,
            cold.newton_iterations,
            cold.relative_residual,
            cold.spectral_abscissa,
            warm.newton_iterations,
            warm.relative_residual
        );
    }
}
