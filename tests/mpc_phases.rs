//! A plan reports where its solve spent its time (the paper's Fig. 8, `bench_mpc`): the
//! phases are the solver's iteration log summed, and they fit inside the call's wall time.

use ocs::models::legged::Hyq;
use ocs::mpc::{HyqMpc, MpcSettings, Planner, Task};

#[test]
fn a_plans_phase_times_are_its_solves_and_fit_in_the_call() {
    let hyq = Hyq::default();
    let x0 = hyq.standing_state();
    let settings = MpcSettings {
        threads: 1,
        ..MpcSettings::default()
    };
    let mut mpc = HyqMpc::new(hyq, settings, Task::TrotInPlace, x0).unwrap();
    for (k, t) in [0.0, 1.0 / 60.0, 2.0 / 60.0].into_iter().enumerate() {
        let plan = mpc.plan(t, &x0).unwrap();
        let p = plan.phase_ms;
        let sum = p.forward + p.lq + p.backward + p.line_search;
        println!(
            "call {k}: {p:?}, sum {sum:.3} ms of {:.3} ms",
            plan.solve_ms
        );
        for v in [p.forward, p.lq, p.backward, p.line_search] {
            assert!(v.is_finite() && v >= 0.0, "{p:?}");
        }
        // Every iteration builds an LQ model and runs a backward pass.
        assert!(p.lq > 0.0 && p.backward > 0.0, "{p:?}");
        assert!(
            sum <= plan.solve_ms,
            "{sum} ms of phases in a {} ms call",
            plan.solve_ms
        );
        // The phases are most of a warm call (the rest: horizon, terminal value, warm start).
        // Not of the first: ~40 % of its ~35 ms here is outside the phases, mostly the first
        // touch of the new solver workspace (page faults, perf); under load it crossed half.
        if k > 0 {
            assert!(sum > 0.5 * plan.solve_ms, "{sum} of {}", plan.solve_ms);
        }
    }
}
