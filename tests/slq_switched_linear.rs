//! SLQ on switched linear-quadratic problems with equality constraints, against an
//! independent solution: the constraints eliminated by a null-space parametrisation
//! `u = −D⁺C x + N v` (unweighted pseudo-inverse, orthonormal null space, unlike the solver's
//! R-weighted projection), the reduced unconstrained affine LQ solved by fine fixed-step RK4 of
//! its Riccati equations, mode by mode with the terminal costs added at every switch.

use ocs::models::SwitchedLinear;
use ocs::nalgebra::{SMatrix, SVector};
use ocs::{Mode, ModeSchedule, Problem, Slq, SlqSettings, Solution};

type M3 = SMatrix<f64, 3, 3>;
type V3 = SVector<f64, 3>;

/// One mode's reduced LQ: ẋ = Ax + Bv, L = ½xᵀQx + qᵀx + q0 + xᵀPv + ½vᵀRv, with v of size
/// `nv` (≤ 2) stored in the first columns.
struct Reduced {
    a: M3,
    b: SMatrix<f64, 3, 2>,
    q: M3,
    qv: V3,
    q0: f64,
    p: SMatrix<f64, 3, 2>,
    r: SMatrix<f64, 2, 2>,
    nv: usize,
}

fn reduce(sys: &SwitchedLinear, mode: usize, rho: f64) -> Reduced {
    let (a, b) = (sys.a[mode], sys.b[mode]);
    let (mut q, mut qv, mut q0) = (sys.q, V3::zeros(), 0.0);
    if sys.state_constraint && mode == 2 {
        // ½ρ (x₂ − 0.1)²
        q[(2, 2)] += rho;
        qv[2] -= 0.1 * rho;
        q0 += 0.5 * rho * 0.01;
    }
    if sys.input_constraint && mode == 1 {
        // u₀ + u₁ − 0.5 x₀ = 0: u = G x + N v, G = −D⁺C, N = [1, −1]/√2.
        let g = SMatrix::<f64, 2, 3>::new(0.25, 0.0, 0.0, 0.25, 0.0, 0.0);
        let n = SMatrix::<f64, 2, 1>::new(1.0, -1.0) / 2f64.sqrt();
        let rn = sys.r * n;
        let mut bb = SMatrix::<f64, 3, 2>::zeros();
        bb.set_column(0, &(b * n));
        let mut p = SMatrix::<f64, 3, 2>::zeros();
        p.set_column(0, &(g.transpose() * rn));
        let mut r = SMatrix::<f64, 2, 2>::identity();
        r[(0, 0)] = (n.transpose() * rn)[0];
        return Reduced {
            a: a + b * g,
            b: bb,
            q: q + g.transpose() * sys.r * g,
            qv,
            q0,
            p,
            r,
            nv: 1,
        };
    }
    Reduced {
        a,
        b,
        q,
        qv,
        q0,
        p: SMatrix::zeros(),
        r: sys.r,
        nv: 2,
    }
}

/// (S, s, c) derivative of the reduced Riccati equations.
fn rhs(m: &Reduced, s: &M3, sv: &V3) -> (M3, V3, f64) {
    let mut rinv = SMatrix::<f64, 2, 2>::zeros();
    if m.nv == 1 {
        rinv[(0, 0)] = 1.0 / m.r[(0, 0)];
    } else {
        rinv = m.r.try_inverse().unwrap();
    }
    let k = s * m.b + m.p;
    let ds = -(m.q + m.a.transpose() * s + s * m.a - k * rinv * k.transpose());
    let dsv = -(m.qv + m.a.transpose() * sv - k * rinv * m.b.transpose() * sv);
    let bs = m.b.transpose() * sv;
    let dc = -(m.q0 - 0.5 * bs.dot(&(rinv * bs)));
    (ds, dsv, dc)
}

/// Optimal cost from x0 over the schedule's intervals on [0, tf].
fn reference_cost(
    sys: &SwitchedLinear,
    schedule: &ModeSchedule,
    tf: f64,
    x0: &V3,
    rho: f64,
) -> f64 {
    let intervals: Vec<_> = schedule.intervals(0.0, tf).collect();
    let (mut s, mut sv, mut c) = (M3::zeros(), V3::zeros(), 0.0);
    for &(_, mode, a, b) in intervals.iter().rev() {
        s += sys.qf; // terminal cost at the end of every mode
        let m = reduce(sys, mode.0 as usize, rho);
        let n = ((b - a) / 1e-4).ceil() as usize;
        let h = (b - a) / n as f64;
        for _ in 0..n {
            // RK4 backward in time: y(t − h) = y(t) − h·ẏ averaged.
            let (k1s, k1v, k1c) = rhs(&m, &s, &sv);
            let (k2s, k2v, k2c) = rhs(&m, &(s - k1s * (h / 2.0)), &(sv - k1v * (h / 2.0)));
            let (k3s, k3v, k3c) = rhs(&m, &(s - k2s * (h / 2.0)), &(sv - k2v * (h / 2.0)));
            let (k4s, k4v, k4c) = rhs(&m, &(s - k3s * h), &(sv - k3v * h));
            s -= (k1s + k2s * 2.0 + k3s * 2.0 + k4s) * (h / 6.0);
            sv -= (k1v + k2v * 2.0 + k3v * 2.0 + k4v) * (h / 6.0);
            c -= (k1c + 2.0 * k2c + 2.0 * k3c + k4c) * (h / 6.0);
        }
    }
    c + sv.dot(x0) + 0.5 * x0.dot(&(s * x0))
}

fn tight() -> SlqSettings {
    let mut s = SlqSettings::default();
    s.forward.abs_tol = 1e-10;
    s.forward.rel_tol = 1e-10;
    s.backward.abs_tol = 1e-10;
    s.backward.rel_tol = 1e-10;
    s.forward.max_step = 0.005;
    s.state_penalty_growth = 1.0;
    s.cost_tolerance = 1e-9;
    s
}

fn solve(
    sys: SwitchedLinear,
    schedule: ModeSchedule,
    tf: f64,
    x0: &V3,
    settings: SlqSettings,
) -> Solution<3, 2> {
    let problem = Problem::new(sys, schedule, tf).unwrap();
    let mut solver = Slq::new(settings).unwrap();
    let sol = solver.solve(&problem, 0.0, x0, None).unwrap().clone();
    for it in &sol.iterations {
        println!(
            "{:3} cost {:.10} merit {:.10} ise {:.2e} alpha {}",
            it.iteration, it.cost, it.merit, it.ise_state_input, it.alpha
        );
    }
    sol
}

#[test]
fn equality_constrained_lq_matches_the_reduced_problem() {
    let sys = SwitchedLinear {
        state_constraint: false,
        ..SwitchedLinear::default()
    };
    let x0 = V3::new(1.0, -0.5, 0.8);
    let schedule = ModeSchedule::constant(Mode(1));
    let reference = reference_cost(&sys, &schedule, 2.0, &x0, 0.0);
    let sol = solve(sys.clone(), schedule, 2.0, &x0, tight());
    println!(
        "relative error {:e}",
        (sol.merit - reference).abs() / reference
    );
    assert!(
        (sol.merit - reference).abs() / reference < 1e-6,
        "cost {} vs reduced problem {reference}",
        sol.merit
    );
    // The constraint holds along the whole trajectory.
    for (x, u) in sol.trajectory.states.iter().zip(&sol.trajectory.inputs) {
        assert!((u[0] + u[1] - 0.5 * x[0]).abs() < 1e-8);
    }
    assert!(sol.ise_state_input < 1e-14);
}

fn four_modes() -> ModeSchedule {
    ModeSchedule::new(
        vec![Mode(0), Mode(1), Mode(2), Mode(0), Mode(1)],
        vec![0.8, 1.5, 2.4, 3.1],
    )
    .unwrap()
}

#[test]
fn switched_system_with_constraint_in_one_mode_reaches_the_independent_optimum() {
    let sys = SwitchedLinear {
        state_constraint: false,
        ..SwitchedLinear::default()
    };
    let x0 = V3::new(0.5, 1.0, -1.0);
    let reference = reference_cost(&sys, &four_modes(), 4.0, &x0, 0.0);
    let sol = solve(sys, four_modes(), 4.0, &x0, tight());
    assert!(sol.converged(), "{:?}", sol.status);
    println!(
        "relative error {:e}",
        (sol.cost - reference).abs() / reference
    );
    assert!(
        (sol.cost - reference).abs() / reference < 1e-5,
        "cost {} vs {reference}",
        sol.cost
    );
    // The state is continuous across every switch: the points at a repeated time coincide.
    let t = &sol.trajectory.times;
    let mut switches = 0;
    for k in 1..t.len() {
        if t[k] == t[k - 1] {
            switches += 1;
            assert_eq!(sol.trajectory.states[k], sol.trajectory.states[k - 1]);
            assert_ne!(sol.trajectory.modes[k], sol.trajectory.modes[k - 1]);
        }
    }
    assert_eq!(switches, 4);
}

#[test]
fn state_only_constraints_by_penalty_match_the_penalised_optimum() {
    let sys = SwitchedLinear::default();
    let x0 = V3::new(0.5, 1.0, -1.0);
    let mut settings = tight();
    settings.state_penalty = 50.0;
    let reference = reference_cost(&sys, &four_modes(), 4.0, &x0, 50.0);
    let sol = solve(sys, four_modes(), 4.0, &x0, settings);
    // With a constant ρ the merit is the penalised cost the reference minimises.
    println!(
        "relative error {:e}",
        (sol.merit - reference).abs() / reference
    );
    assert!(
        (sol.merit - reference).abs() / reference < 1e-5,
        "merit {} vs {reference}",
        sol.merit
    );
}

#[test]
fn a_growing_penalty_drives_the_state_constraint_to_zero() {
    let sys = SwitchedLinear::default();
    let x0 = V3::new(0.5, 1.0, -1.0);
    let settings = SlqSettings {
        state_penalty: 1.0,
        state_penalty_growth: 4.0,
        max_iterations: 12,
        ..SlqSettings::default()
    };
    let sol = solve(sys, four_modes(), 4.0, &x0, settings);
    let first = sol.iterations.first().unwrap().ise_state;
    let last = sol.iterations.last().unwrap().ise_state;
    assert!(
        last < first * 1e-3,
        "ISE of g₂ went from {first:e} to {last:e}"
    );
}
