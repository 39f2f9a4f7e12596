//! FastSLQ against SLQ: same optimum, thread-count independence, and what the boundary
//! correction does.

use ocs::models::{Cartpole, SwitchedLinear};
use ocs::nalgebra::SVector;
use ocs::{
    HessianApproximation, Mode, ModeSchedule, Problem, Slq, SlqSettings, Solution, Status,
    SwitchedSystem,
};

fn solve<Sys: SwitchedSystem<NX, NU>, const NX: usize, const NU: usize>(
    problem: &Problem<Sys>,
    x0: &SVector<f64, NX>,
    settings: SlqSettings,
) -> Solution<NX, NU> {
    let mut solver = Slq::new(settings).unwrap();
    let sol = solver.solve(problem, 0.0, x0, None).unwrap().clone();
    for it in &sol.iterations {
        println!(
            "{:3} cost {:.10} alpha {:.4} partitioned {} points {}",
            it.iteration, it.cost, it.alpha, it.partitioned, it.grid_points
        );
    }
    println!("{:?} after {} iterations", sol.status, sol.iterations.len());
    sol
}

fn max_gain_difference<const NX: usize, const NU: usize>(
    a: &Solution<NX, NU>,
    b: &Solution<NX, NU>,
) -> f64 {
    // Compare the policies on a common set of times (their grids may differ slightly).
    let tf = *a.policy.times().last().unwrap();
    let mut worst: f64 = 0.0;
    for i in 0..=200 {
        let t = tf * i as f64 / 200.0;
        let x = a.trajectory.state_at(t);
        let ua = a.policy.input(t, &x, false);
        let ub = b.policy.input(t, &x, false);
        worst = worst.max((ua - ub).abs().max());
    }
    worst
}

fn cartpole() -> (Problem<Cartpole>, SVector<f64, 4>) {
    let cp = Cartpole {
        input_limit: None,
        ..Cartpole::default()
    };
    (
        Problem::new(cp, ModeSchedule::single(), 5.0).unwrap(),
        Cartpole::initial_state(),
    )
}

/// Converged tightly on a fine grid, so that what remains of the optimum's discretisation
/// (partition boundaries add grid points) is below the 1e-6 being compared.
fn converged(settings: SlqSettings) -> SlqSettings {
    let mut s = SlqSettings {
        hessian: HessianApproximation::Hamiltonian,
        max_iterations: 100,
        cost_tolerance: 1e-9,
        ..settings
    };
    let step: f64 = std::env::var("STEP")
        .map(|v| v.parse().unwrap())
        .unwrap_or(0.005);
    let tol: f64 = std::env::var("TOL")
        .map(|v| v.parse().unwrap())
        .unwrap_or(1e-9);
    s.forward.max_step = step;
    s.forward.abs_tol = tol;
    s.forward.rel_tol = tol;
    s.backward.abs_tol = tol;
    s.backward.rel_tol = tol;
    s
}

#[test]
fn fastslq_reaches_slq_s_optimum_on_the_cartpole() {
    let (problem, x0) = cartpole();
    let slq = solve(&problem, &x0, converged(SlqSettings::default()));
    let fast = solve(&problem, &x0, converged(SlqSettings::fast()));
    assert_eq!(fast.partition_starts, vec![0.0, 1.25, 2.5, 3.75]);
    assert!(
        fast.iterations.iter().skip(1).any(|it| it.partitioned),
        "later iterations run partitioned"
    );
    assert!(
        !fast.iterations[0].partitioned,
        "the first iteration sweeps sequentially"
    );
    let rel = (fast.cost - slq.cost).abs() / slq.cost;
    let du = max_gain_difference(&slq, &fast);
    println!("relative cost difference {rel:e}, max policy difference {du:e} N");
    assert!(rel <= 1e-6, "SLQ {} vs FastSLQ {}", slq.cost, fast.cost);
    assert!(du < 1e-2, "policies differ by up to {du} N");
}

fn switched() -> (Problem<SwitchedLinear>, SVector<f64, 3>) {
    let modes = vec![
        Mode(0),
        Mode(1),
        Mode(2),
        Mode(0),
        Mode(1),
        Mode(2),
        Mode(0),
        Mode(1),
    ];
    let times = vec![0.5, 1.0, 1.6, 2.1, 2.5, 3.2, 3.6];
    let schedule = ModeSchedule::new(modes, times).unwrap();
    let sys = SwitchedLinear {
        state_constraint: false,
        ..SwitchedLinear::default()
    };
    (
        Problem::new(sys, schedule, 4.0).unwrap(),
        SVector::from([0.5, 1.0, -1.0]),
    )
}

#[test]
fn fastslq_reaches_slq_s_optimum_on_a_switched_system() {
    let (problem, x0) = switched();
    let slq = solve(&problem, &x0, converged(SlqSettings::default()));
    let fast = solve(&problem, &x0, converged(SlqSettings::fast()));
    // Eight modes, four partitions at the switches, two modes each.
    assert_eq!(fast.partition_starts, vec![0.0, 1.0, 2.1, 3.2]);
    let rel = (fast.cost - slq.cost).abs() / slq.cost;
    let du = max_gain_difference(&slq, &fast);
    println!("relative cost difference {rel:e}, max policy difference {du:e}");
    assert!(rel <= 1e-6);
    assert!(du < 1e-4, "policies differ by up to {du}");
    assert_eq!(fast.status, Status::Converged);
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let (problem, x0) = cartpole();
    let run = |threads| {
        solve(
            &problem,
            &x0,
            SlqSettings {
                threads,
                max_iterations: 12,
                ..converged(SlqSettings::fast())
            },
        )
    };
    let one = run(1);
    for threads in [2, 4] {
        let other = run(threads);
        assert_eq!(one.iterations.len(), other.iterations.len());
        let rel = (one.cost - other.cost).abs() / one.cost;
        assert!(rel <= 1e-12, "{threads} threads: cost differs by {rel:e}");
        for (a, b) in one.trajectory.states.iter().zip(&other.trajectory.states) {
            assert!((a - b).abs().max() <= 1e-12 * a.abs().max().max(1.0));
        }
    }
}

#[test]
fn the_boundary_correction_is_what_keeps_partitions_consistent() {
    // On the swing-up the nominal trajectory moves far between iterations, so the previous
    // iteration's value function at a partition boundary is taken at the wrong state unless
    // it is corrected through δx.
    let (problem, x0) = cartpole();
    let run = |correct: bool| {
        let mut s = converged(SlqSettings::fast());
        s.partitions.correct_boundaries = correct;
        s.max_iterations = 60;
        solve(&problem, &x0, s)
    };
    let with = run(true);
    let without = run(false);
    println!(
        "with correction: cost {} in {} iterations; without: cost {} in {} iterations",
        with.cost,
        with.iterations.len(),
        without.cost,
        without.iterations.len()
    );
    let after =
        |sol: &Solution<4, 1>, k: usize| sol.iterations[k.min(sol.iterations.len() - 1)].cost;
    for k in [10, 20, 30] {
        println!(
            "iteration {k}: with {} without {}",
            after(&with, k),
            after(&without, k)
        );
    }
    let mismatch = |sol: &Solution<4, 1>| {
        sol.iterations
            .iter()
            .map(|it| it.boundary_mismatch)
            .collect::<Vec<_>>()
    };
    println!("mismatch with {:?}", mismatch(&with));
    println!("mismatch without {:?}", mismatch(&without));
    // Iterations where the partitioned pass found no step and the sequential one had to.
    let fallbacks = |sol: &Solution<4, 1>| {
        sol.iterations
            .iter()
            .skip(1)
            .filter(|it| !it.partitioned)
            .count()
    };
    println!(
        "sequential fallbacks: with {}, without {}",
        fallbacks(&with),
        fallbacks(&without)
    );
    // Both reach the optimum (the fallback guarantees it), but without the correction the
    // partitions stay inconsistent: more iterations, and more of them rescued sequentially.
    assert!((with.cost - without.cost).abs() / with.cost < 1e-6);
    assert!(
        with.iterations.len() + 5 <= without.iterations.len(),
        "{} vs {} iterations",
        with.iterations.len(),
        without.iterations.len()
    );
    assert!(fallbacks(&without) >= fallbacks(&with) + 3);
}

/// FastSLQ accepts every setting SLQ accepts and agrees with it: the README demo's problem
/// (5 s, |u| ≤ 5) with its default tolerances, over Hessian × inequality method ×
/// partitions × threads.
#[test]
fn fastslq_solves_what_slq_solves_with_every_setting() {
    use ocs::InequalityMethod;
    let problem = Problem::new(Cartpole::default(), ModeSchedule::single(), 5.0).unwrap();
    let x0 = Cartpole::initial_state();
    for hessian in [
        HessianApproximation::GaussNewton,
        HessianApproximation::Hamiltonian,
    ] {
        for inequality in [
            InequalityMethod::default(),
            InequalityMethod::relaxed_barrier(),
        ] {
            let base = SlqSettings {
                hessian,
                inequality,
                max_iterations: 100,
                ..SlqSettings::default()
            };
            let slq = solve(&problem, &x0, base.clone());
            println!(
                "SLQ {hessian:?} {inequality:?}: {:?} cost {} in {}",
                slq.status,
                slq.cost,
                slq.iterations.len()
            );
            assert_eq!(
                slq.status,
                Status::Converged,
                "SLQ {hessian:?} {inequality:?}"
            );
            for count in [2, 4] {
                for threads in [1, 2] {
                    let mut s = SlqSettings {
                        threads,
                        ..SlqSettings::fast()
                    };
                    s.hessian = hessian;
                    s.inequality = inequality;
                    s.max_iterations = 100;
                    s.partitions.count = count;
                    let fast = solve(&problem, &x0, s);
                    let rel = (fast.cost - slq.cost).abs() / slq.cost;
                    println!(
                        "{hessian:?} {inequality:?} {count} partitions {threads} threads: {:?}, {} iterations, cost rel. difference {rel:.2e}",
                        fast.status,
                        fast.iterations.len()
                    );
                    assert_eq!(fast.status, Status::Converged);
                    assert!(fast.iterations.iter().any(|it| it.partitioned));
                    // The barrier problem has one optimum, which both reach. The projection
                    // method is feasible but not optimal where a bound binds: where it stops
                    // depends on the path of iterates, which partitioning changes (measured:
                    // up to 4.6 % apart with the Hamiltonian, 0.9 % with Gauss-Newton).
                    let tolerance = match inequality {
                        InequalityMethod::RelaxedBarrier { .. } => 1e-3,
                        _ => 5e-2,
                    };
                    assert!(rel < tolerance, "SLQ {} vs FastSLQ {}", slq.cost, fast.cost);
                }
            }
        }
    }
}
