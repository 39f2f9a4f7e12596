//! The discrete backward pass (`BackwardForm::Discrete`, one stiff-stable step per grid
//! segment) against the adaptive continuous-time one: the same converged answers to within
//! the grid's discretisation, closing in as the grid is refined, in SLQ and FastSLQ.

use ocs::models::legged::Hyq;
use ocs::models::Cartpole;
use ocs::slq::BackwardForm;
use ocs::{
    BackwardPass, HessianApproximation, Mode, ModeSchedule, Problem, Slq, SlqSettings, Start,
};

fn cartpole_cost(form: BackwardForm, grid: f64) -> f64 {
    // Without the input limit: the projection method's end point depends on the path (see
    // `InequalityMethod::Projection`), the unconstrained optimum does not.
    let cp = Cartpole {
        input_limit: None,
        ..Cartpole::default()
    };
    let problem = Problem::new(cp, ModeSchedule::single(), 5.0).unwrap();
    let mut settings = SlqSettings {
        hessian: HessianApproximation::Hamiltonian,
        max_iterations: 100,
        backward_form: form,
        ..SlqSettings::default()
    };
    settings.forward.max_step = grid;
    let mut solver = Slq::new(settings).unwrap();
    let sol = solver
        .solve(&problem, 0.0, &Cartpole::initial_state(), None)
        .unwrap();
    println!("{form:?} at {grid}: {:?}, cost {:.8}", sol.status, sol.cost);
    sol.cost
}

#[test]
fn discrete_and_adaptive_reach_the_same_cartpole_optimum_as_the_grid_is_refined() {
    let mut gaps = Vec::new();
    for grid in [0.02, 0.01, 0.005] {
        let a = cartpole_cost(BackwardForm::Adaptive, grid);
        let d = cartpole_cost(BackwardForm::Discrete, grid);
        gaps.push(((d - a) / a).abs());
    }
    // Both converge to the optimum of the same problem; what differs is only how well the
    // backward pass sees it between grid points.
    // (Measured: 4.9e-5, 2.8e-6, 1.9e-7; both tend to the independent optimum 4.0607598, the
    // discrete pass from closer: 4.0608193 against the adaptive 4.0610172 at 0.02.)
    assert!(
        gaps[1] < gaps[0] && gaps[2] < gaps[1],
        "relative gaps {gaps:?}"
    );
    assert!(gaps[2] < 1e-6, "relative gaps {gaps:?}");
}

#[test]
fn discrete_fastslq_and_slq_plan_the_same_hyq_trot() {
    let hyq = Hyq::default();
    let problem = hyq.trot_problem(2, 0.0).unwrap();
    let x0 = hyq.standing_state();
    let operating = |_t: f64, mode: Mode| hyq.gravity_compensating_input(mode);
    let mut costs = Vec::new();
    for (form, pass) in [
        (BackwardForm::Adaptive, BackwardPass::Sequential),
        (BackwardForm::Discrete, BackwardPass::Sequential),
        (BackwardForm::Discrete, BackwardPass::Partitioned),
    ] {
        let settings = SlqSettings {
            max_iterations: 15,
            backward_form: form,
            backward_pass: pass,
            threads: 1,
            ..SlqSettings::default()
        };
        let mut solver = Slq::new(settings).unwrap();
        let sol = solver
            .solve_from(&problem, 0.0, &x0, Start::Operating(&operating))
            .unwrap();
        let roll = sol
            .trajectory
            .states
            .iter()
            .fold(0.0f64, |m, x| m.max(x[2].abs()));
        println!(
            "{form:?} {pass:?}: {:?} after {} iterations, cost {:.6}, max |roll| {:.3}°",
            sol.status,
            sol.iterations.len(),
            sol.cost,
            roll.to_degrees()
        );
        assert!(roll.to_degrees() < 5.0);
        costs.push(sol.cost);
    }
    for c in &costs[1..] {
        assert!(
            ((c - costs[0]) / costs[0]).abs() < 2e-3,
            "costs {costs:?} (adaptive sequential first)"
        );
    }
}
