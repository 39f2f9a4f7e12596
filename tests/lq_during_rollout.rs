//! The LQ model built while the warm start's rollout integrates (`lq_during_rollout`, more
//! than one thread) gives the solver exactly the numbers of the LQ phase that waits for the
//! rollout: the same policies, trajectories and costs bit for bit, over several real-time
//! iterations of the HyQ trot (SLQ and FastSLQ).

use ocs::models::legged::Hyq;
use ocs::slq::BackwardForm;
use ocs::{BackwardPass, Mode, Slq, SlqSettings, Solution, Start};

/// Warm solve from the operating point, then `calls` one-iteration solves, each from the
/// last one's policy and a state pushed sideways a little more (as the MPC's measurements).
fn run(overlap: bool, backward_pass: BackwardPass, calls: usize) -> Vec<Solution<24, 24>> {
    let hyq = Hyq::default();
    let x0 = hyq.standing_state();
    let tf = hyq.gait_schedule().phase_end_after(0.0, 3);
    let problem = hyq.problem(0.0, tf).unwrap();
    let mut settings = SlqSettings {
        threads: 2,
        max_iterations: 5,
        backward_pass,
        backward_form: BackwardForm::Discrete,
        lq_during_rollout: overlap,
        ..SlqSettings::default()
    };
    settings.forward.max_step = 0.02;
    settings.forward.abs_tol = 1e-5;
    settings.forward.rel_tol = 1e-3;
    let mut solver = Slq::new(settings.clone()).unwrap();
    let operating = |_t: f64, mode: Mode| hyq.gravity_compensating_input(mode);
    let mut policy = solver
        .solve_from(&problem, 0.0, &x0, Start::Operating(&operating))
        .unwrap()
        .policy
        .clone();
    settings.max_iterations = 1;
    solver.update_settings(settings).unwrap();
    let mut out = Vec::new();
    for call in 0..calls {
        let mut x = x0;
        x[10] += 0.02 * (call + 1) as f64;
        let sol = solver
            .solve(&problem, 0.0, &x, Some(&policy))
            .unwrap()
            .clone();
        policy = sol.policy.clone();
        out.push(sol);
    }
    out
}

fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[test]
fn overlapped_lq_gives_the_same_iterates_bit_for_bit() {
    // How many points overlap depends on when the pool's other thread picks the consumer up
    // (on an idle machine about 50 of 86 per call; with other builds on the two cores often
    // none in a whole run). That it happens at all is asserted, so that the comparison is not
    // between two plain runs: the overlapped run is repeated (each repeat compared bit for
    // bit) until some point overlapped, at most 10 times.
    let mut overlapped = 0;
    for attempt in 0..10 {
        for pass in [BackwardPass::Sequential, BackwardPass::Partitioned] {
            overlapped += compare(pass, attempt);
        }
        if overlapped > 0 {
            break;
        }
    }
    assert!(
        overlapped > 0,
        "no point's LQ model was built during a rollout in 10 runs"
    );
}

/// Plain against overlapped solves, bit for bit; the points overlapped in all calls.
fn compare(pass: BackwardPass, attempt: usize) -> usize {
    let mut overlapped = 0;
    let plain = run(false, pass, 4);
    let with_overlap = run(true, pass, 4);
    for (call, (a, b)) in plain.iter().zip(&with_overlap).enumerate() {
        let (la, lb) = (&a.iterations[0], &b.iterations[0]);
        assert_eq!(
            la.lq_during_rollout, 0,
            "{pass:?} call {call}: off means off"
        );
        println!(
            "{pass:?} run {attempt} call {call}: {} of {} points overlapped",
            lb.lq_during_rollout, lb.grid_points
        );
        overlapped += lb.lq_during_rollout;
        assert_eq!(a.cost.to_bits(), b.cost.to_bits(), "{pass:?} call {call}");
        assert_eq!(la.alpha.to_bits(), lb.alpha.to_bits());
        assert!(same_bits(a.policy.times(), b.policy.times()));
        for (ga, gb) in a.policy.gains().iter().zip(b.policy.gains()) {
            assert!(
                same_bits(ga.as_slice(), gb.as_slice()),
                "{pass:?} call {call}"
            );
        }
        for (xa, xb) in a.trajectory.states.iter().zip(&b.trajectory.states) {
            assert!(
                same_bits(xa.as_slice(), xb.as_slice()),
                "{pass:?} call {call}"
            );
        }
    }
    overlapped
}
