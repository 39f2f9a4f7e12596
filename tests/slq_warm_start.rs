//! What the MPC needs of the solver between calls: a final value at `t_f`, in-place settings
//! updates, a time budget, and FastSLQ / the Hamiltonian curvature carrying their previous
//! value function into a warm-started solve, with every downgrade logged.

use ocs::models::Cartpole;
use ocs::nalgebra::{SMatrix, SVector};
use ocs::{
    FinalValue, HessianApproximation, ModeSchedule, Problem, Slq, SlqSettings, SolverError, Status,
};

fn cartpole(final_weight: [f64; 4]) -> Problem<Cartpole> {
    let cp = Cartpole {
        input_limit: None,
        final_weight,
        ..Cartpole::default()
    };
    Problem::new(cp, ModeSchedule::single(), 5.0).unwrap()
}

#[test]
fn a_final_value_acts_as_the_terminal_cost_it_equals() {
    let x0 = Cartpole::initial_state();
    // A 5 ms grid: both solves converge, and on the 10 ms default their costs differ by
    // the grid's own error (2.1e-6 once the policy tracked its reference, against 3.8e-6
    // between the 10 ms and 2.5 ms solutions; 1.3e-7 at 5 ms, 4e-15 at 2.5 ms).
    let settings = SlqSettings {
        hessian: HessianApproximation::Hamiltonian,
        max_iterations: 100,
        forward: ocs::IntegratorSettings {
            max_step: 0.005,
            ..Default::default()
        },
        ..SlqSettings::default()
    };
    let mut with_cost = Slq::new(settings.clone()).unwrap();
    let a = with_cost
        .solve(&cartpole([5.0, 1.0, 1.0, 1.0]), 0.0, &x0, None)
        .unwrap()
        .clone();
    // The same ½ xᵀ Q_f x, once as the model's terminal cost and once as the solver's final
    // value, split between the two.
    let mut with_value = Slq::new(settings).unwrap();
    let qf = SMatrix::<f64, 4, 4>::from_diagonal(&SVector::from([3.0, 0.5, 1.0, 0.25]));
    with_value
        .set_final_value(Some(FinalValue::quadratic(SVector::zeros(), qf)))
        .unwrap();
    let b = with_value
        .solve(&cartpole([2.0, 0.5, 0.0, 0.75]), 0.0, &x0, None)
        .unwrap()
        .clone();
    let rel = (a.cost - b.cost).abs() / a.cost;
    println!(
        "costs {} / {}: {rel:.2e} ({:?} in {}, {:?} in {})",
        a.cost,
        b.cost,
        a.status,
        a.iterations.len(),
        b.status,
        b.iterations.len()
    );
    assert_eq!(a.status, Status::Converged);
    assert_eq!(b.status, Status::Converged);
    assert!(rel < 1e-6);
    let end = (a.trajectory.states.last().unwrap() - b.trajectory.states.last().unwrap())
        .abs()
        .max();
    assert!(end < 1e-3, "final states differ by {end}");
    // Non-finite data is refused and the previous value kept.
    let mut bad = FinalValue::quadratic(SVector::zeros(), qf);
    bad.constant = f64::NAN;
    assert_eq!(
        with_value.set_final_value(Some(bad)),
        Err(SolverError::NonFiniteFinalValue)
    );
    assert!(with_value.final_value().is_some());
}

#[test]
fn settings_update_in_place_and_a_time_limit_ends_a_solve() {
    let problem = cartpole([5.0, 1.0, 1.0, 1.0]);
    let x0 = Cartpole::initial_state();
    let mut solver = Slq::new(SlqSettings {
        threads: 1,
        ..SlqSettings::default()
    })
    .unwrap();
    assert!(solver.solution().is_none(), "no solution before a solve");
    let full = solver.solve(&problem, 0.0, &x0, None).unwrap().clone();
    assert!(full.iterations.len() > 3);
    // A budget far below one solve's time stops it after its first iteration.
    let mut s = solver.settings().clone();
    s.time_limit = Some(1e-9);
    solver.update_settings(s.clone()).unwrap();
    assert_eq!(solver.threads(), 1);
    let cut = solver.solve(&problem, 0.0, &x0, None).unwrap();
    assert_eq!(cut.status, Status::MaxTime);
    assert_eq!(cut.iterations.len(), 1);
    // Invalid settings are refused and the old ones kept.
    s.time_limit = Some(-1.0);
    assert!(solver.update_settings(s).is_err());
    assert_eq!(solver.settings().time_limit, Some(1e-9));
    // A failed solve leaves no solution behind.
    let bad = SVector::from([f64::NAN, 0.0, 0.0, 0.0]);
    assert!(solver.solve(&problem, 0.0, &bad, None).is_err());
    assert!(solver.solution().is_none());
}

#[test]
fn a_warm_one_iteration_fastslq_solve_runs_partitioned_and_logs_why_not_when_cold() {
    let problem = cartpole([5.0, 1.0, 1.0, 1.0]);
    let x0 = Cartpole::initial_state();
    let mut settings = SlqSettings::fast();
    settings.hessian = HessianApproximation::Hamiltonian;
    settings.max_iterations = 1;
    let mut solver = Slq::new(settings).unwrap();
    let first = solver.solve(&problem, 0.0, &x0, None).unwrap().clone();
    let it = first.iterations[0];
    assert!(!it.partitioned && !it.hamiltonian);
    assert!(it.fallbacks.no_previous_value && it.fallbacks.no_costate);
    // Each following one-iteration solve, warm-started from the last policy as the MPC does,
    // starts its partitions from the previous solve's value function and takes the costate
    // from it.
    let mut policy = first.policy.clone();
    let mut partitioned = 0;
    for _ in 0..8 {
        let sol = solver.solve(&problem, 0.0, &x0, Some(&policy)).unwrap();
        let it = sol.iterations[0];
        assert!(!it.fallbacks.no_previous_value && !it.fallbacks.no_costate);
        assert!(it.hamiltonian || it.fallbacks.hamiltonian_to_gauss_newton);
        if it.partitioned {
            partitioned += 1;
        } else {
            assert!(it.fallbacks.partitioned_to_sequential, "{it:?}");
        }
        policy = sol.policy.clone();
    }
    assert!(partitioned >= 6, "{partitioned} of 8 calls ran partitioned");
}
