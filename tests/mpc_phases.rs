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
    let mut warm_shares = Vec::new();
    for k in 0..6 {
        let plan = mpc.plan(k as f64 / 60.0, &x0).unwrap();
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
        if k > 0 {
            warm_shares.push(sum / plan.solve_ms);
        }
    }
    // The phases are most of a warm call (the rest: horizon, terminal value, warm start). Not
    // of the first: ~40 % of its ~35 ms here is outside the phases, mostly the first touch of
    // the new solver workspace (page faults, perf). Judged on the best of five warm calls: a
    // preemption outside the phases (this machine under load) makes any single call's share
    // fall to ~0.5, a structural cost outside them would lower all five.
    let best = warm_shares.iter().fold(0.0f64, |m, &v| m.max(v));
    assert!(best > 0.6, "phase shares of the warm calls {warm_shares:?}");
}
