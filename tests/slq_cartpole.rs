//! SLQ on OCS2's cartpole swing-up. The optimum of the 5 s problem without input limit,
//! 4.0607598, was computed independently by direct multiple shooting on a fine grid (issue
//! figure); it does not reach the upright: θ(T) ≈ 0.30 rad.

use ocs::models::Cartpole;
use ocs::{
    HessianApproximation, InequalityMethod, Mode, ModeSchedule, Problem, Slq, SlqSettings,
    Solution, Status, SwitchedSystem,
};

const REFERENCE_COST: f64 = 4.0607598;

fn solve(cp: Cartpole, horizon: f64, settings: SlqSettings) -> Solution<4, 1> {
    let problem = Problem::new(cp, ModeSchedule::single(), horizon).unwrap();
    let mut solver = Slq::new(settings).unwrap();
    let sol = solver
        .solve(&problem, 0.0, &Cartpole::initial_state(), None)
        .unwrap();
    for it in &sol.iterations {
        println!(
            "{:3} cost {:.7} merit {:.7} alpha {:.4} predicted {:.7} points {}",
            it.iteration, it.cost, it.merit, it.alpha, it.predicted_cost, it.grid_points
        );
    }
    println!(
        "status {:?}, final state {:?}",
        sol.status,
        sol.trajectory.states.last().unwrap().as_slice()
    );
    sol.clone()
}

fn hamiltonian() -> SlqSettings {
    SlqSettings {
        hessian: HessianApproximation::Hamiltonian,
        max_iterations: 100,
        ..SlqSettings::default()
    }
}

fn assert_merit_never_increases(sol: &Solution<4, 1>) {
    for w in sol.iterations.windows(2) {
        assert!(
            w[1].merit <= w[0].merit,
            "merit rose from {} to {}",
            w[0].merit,
            w[1].merit
        );
    }
}

fn assert_reaches_reference(sol: &Solution<4, 1>, tolerance: f64, theta_tolerance: f64) {
    let rel = (sol.cost - REFERENCE_COST) / REFERENCE_COST;
    assert!(
        rel.abs() < tolerance,
        "cost {} is {:.4} % from the optimum",
        sol.cost,
        rel * 100.0
    );
    let theta_t = sol.trajectory.states.last().unwrap()[0];
    assert!((theta_t - 0.30).abs() < theta_tolerance, "θ(T) = {theta_t}");
    assert_merit_never_increases(sol);
}

#[test]
fn gauss_newton_slq_reaches_the_optimum_within_half_a_percent() {
    let cp = Cartpole {
        input_limit: None,
        ..Cartpole::default()
    };
    let sol = solve(
        cp,
        5.0,
        SlqSettings {
            max_iterations: 60,
            ..SlqSettings::default()
        },
    );
    // The cost is flat in θ(T) near the optimum: 0.5 % of cost leaves θ(T) within 0.1 rad.
    assert_reaches_reference(&sol, 5e-3, 0.1);
}

#[test]
fn hamiltonian_slq_converges_to_the_optimum() {
    let cp = Cartpole {
        input_limit: None,
        ..Cartpole::default()
    };
    let sol = solve(cp, 5.0, hamiltonian());
    assert_eq!(sol.status, Status::Converged);
    assert!(
        sol.iterations.len() < 40,
        "{} iterations",
        sol.iterations.len()
    );
    // 1e-4: the remaining gap is the time grid's (0.01 s) discretisation of the cost.
    assert_reaches_reference(&sol, 1e-4, 0.01);
}

fn long_horizon_task() -> Cartpole {
    limited_task(5.0)
}

fn limited_task(limit: f64) -> Cartpole {
    let mut cp = Cartpole {
        input_limit: Some(limit),
        ..Cartpole::default()
    };
    cp.final_weight.iter_mut().for_each(|w| *w *= 3.0);
    cp
}

/// Upright within 0.05 rad and 0.05 m, inputs within the limit up to `violation`.
fn assert_swung_up_within_limits(sol: &Solution<4, 1>, limit: f64, violation: f64) -> f64 {
    let xf = sol.trajectory.states.last().unwrap();
    assert!(xf[0].abs() < 0.05, "θ(T) = {}", xf[0]);
    assert!(xf[1].abs() < 0.05, "p(T) = {}", xf[1]);
    let cp = limited_task(limit);
    let mut h = ocs::nalgebra::DVector::zeros(2);
    let mut worst: f64 = 0.0;
    for (k, &t) in sol.trajectory.times.iter().enumerate() {
        let n = cp
            .inequality(
                Mode(0),
                t,
                &sol.trajectory.states[k],
                &sol.trajectory.inputs[k],
                &mut h,
            )
            .unwrap();
        assert_eq!(n, 2);
        worst = worst.max(-h.min());
    }
    assert!(worst <= violation, "|u| exceeds the limit by {worst:e}");
    assert_merit_never_increases(sol);
    let umax = sol
        .trajectory
        .inputs
        .iter()
        .map(|u| u[0].abs())
        .fold(0.0, f64::max);
    println!("max |u| = {umax}, worst violation {worst:e}");
    umax
}

#[test]
fn input_limited_swing_up_by_projection_reaches_the_upright() {
    let sol = solve(long_horizon_task(), 15.0, hamiltonian());
    assert_swung_up_within_limits(&sol, 5.0, 1e-6);
}

/// With |u| ≤ 3 the limit binds at the optimum (the |u| ≤ 5 optimum peaks at 3.5).
#[test]
fn a_binding_limit_stays_satisfied_by_projection_and_is_optimised_by_the_barrier() {
    let limit = 3.0;
    // The paper's projection keeps every rollout feasible, but it is a heuristic: it does not
    // find the constrained optimum (the paper says as much), so only feasibility and descent
    // are asserted for it.
    let sol = solve(limited_task(limit), 15.0, hamiltonian());
    let umax = sol
        .trajectory
        .inputs
        .iter()
        .map(|u| u[0].abs())
        .fold(0.0, f64::max);
    assert!(
        umax <= limit + 1e-6 && umax > limit - 1e-6,
        "max |u| = {umax}"
    );
    assert_merit_never_increases(&sol);
    let projected_cost = sol.cost;
    let settings = SlqSettings {
        inequality: InequalityMethod::RelaxedBarrier {
            mu: 0.01,
            delta: 0.1,
        },
        ..hamiltonian()
    };
    let sol = solve(limited_task(limit), 15.0, settings);
    assert_swung_up_within_limits(&sol, limit, 1e-3);
    assert!(sol.cost < projected_cost);
}

#[test]
fn input_limited_swing_up_by_relaxed_barrier_reaches_the_upright() {
    let settings = SlqSettings {
        inequality: InequalityMethod::RelaxedBarrier {
            mu: 0.01,
            delta: 0.1,
        },
        ..hamiltonian()
    };
    let sol = solve(long_horizon_task(), 15.0, settings);
    // Stated tolerance of the relaxed barrier here: 1e-3 (its quadratic extension below
    // δ lets a constraint be violated a little where the cost pushes hard).
    assert_swung_up_within_limits(&sol, 5.0, 1e-3);
}

#[test]
fn both_inequality_methods_find_the_same_optimum() {
    let a = solve(long_horizon_task(), 15.0, hamiltonian());
    let settings = SlqSettings {
        inequality: InequalityMethod::RelaxedBarrier {
            mu: 0.001,
            delta: 0.05,
        },
        ..hamiltonian()
    };
    let b = solve(long_horizon_task(), 15.0, settings);
    assert!(
        (a.cost - b.cost).abs() / a.cost < 2e-3,
        "projection {} vs barrier {}",
        a.cost,
        b.cost
    );
}

#[test]
fn ocs2_task_with_its_input_limit_stays_feasible_with_both_methods() {
    // OCS2's task as defined: 5 s, |u| ≤ 5, binding during the swing.
    let projected = solve(Cartpole::default(), 5.0, hamiltonian());
    let barrier = solve(
        Cartpole::default(),
        5.0,
        SlqSettings {
            inequality: InequalityMethod::relaxed_barrier(),
            ..hamiltonian()
        },
    );
    for (sol, violation) in [(&projected, 1e-6), (&barrier, 1e-3)] {
        let umax = sol
            .trajectory
            .inputs
            .iter()
            .map(|u| u[0].abs())
            .fold(0.0, f64::max);
        assert!(umax <= 5.0 + violation, "max |u| = {umax}");
        assert!(
            sol.cost > REFERENCE_COST,
            "a limited optimum cannot beat the unlimited one"
        );
        assert_merit_never_increases(sol);
    }
    assert!(
        (projected.cost - barrier.cost).abs() / barrier.cost < 0.02,
        "{} vs {}",
        projected.cost,
        barrier.cost
    );
}
