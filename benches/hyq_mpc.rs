//! The HyQ trot MPC's kernels users care about, timed by criterion: one warm MPC call (SLQ on
//! one thread, FastSLQ on two) and one rollout of the MPC's horizon. The closed-loop rates of
//! the paper's Table I are `cargo run --release --example bench_mpc`; the LQ point, the
//! projection, a Riccati segment of each form and the controller update are the `hyq_lq`
//! (ocs-models) and `riccati` (ocs-core) benches.
//!
//! `cargo bench --bench hyq_mpc`

use criterion::{criterion_group, criterion_main, Criterion};
use ocs::models::legged::Hyq;
use ocs::mpc::{stand_then, HyqMpc, MpcConfig, MpcSettings, Planner, SolverKind, Task};
use ocs::nalgebra::SVector;
use ocs::replay;
use std::hint::black_box;

/// The MPC's rate and the closed loop of `bench_mpc`, with a perfect plant: each call
/// measures the previous plan's own prediction.
const DT: f64 = 1.0 / 60.0;

fn model() -> Hyq {
    let cfg = MpcConfig::default();
    Hyq::with_settings(cfg.model)
        .expect("the default model settings are valid")
        .with_gait_schedule(stand_then(cfg.gait, 0.0, 0.4))
}

/// An MPC after 1 s of calls (the trot has started), with its next measurement.
fn warm(settings: MpcSettings) -> (HyqMpc, f64, SVector<f64, 24>) {
    let hyq = model();
    let x0 = hyq.standing_state();
    let mut mpc = HyqMpc::new(hyq, settings, Task::TrotInPlace, x0).expect("valid settings");
    let (mut t, mut x) = (0.0, x0);
    for _ in 0..60 {
        let plan = mpc.plan(t, &x).expect("the warm-up calls succeed");
        t += DT;
        x = plan.trajectory.state_at(t);
    }
    (mpc, t, x)
}

fn bench(c: &mut Criterion) {
    for (name, solver, threads) in [
        ("hyq_mpc_call_warm_slq_1_thread", SolverKind::Slq, 1),
        (
            "hyq_mpc_call_warm_fastslq_2_threads",
            SolverKind::FastSlq,
            2,
        ),
    ] {
        let settings = MpcSettings {
            solver,
            threads,
            ..MpcSettings::default()
        };
        let (mut mpc, mut t, mut x) = warm(settings);
        c.bench_function(name, |b| {
            b.iter(|| {
                let plan = mpc.plan(t, &x).expect("a warm call succeeds");
                t += DT;
                x = plan.trajectory.state_at(t);
                black_box(plan.cost)
            })
        });
    }

    // One rollout of a warm plan's policy over its horizon, with the MPC's forward settings
    // (`replay` allocates its buffers; the solver's rollouts reuse theirs).
    let (mut mpc, t, x) = warm(MpcSettings::default());
    let plan = mpc.plan(t, &x).expect("a warm call succeeds");
    let hyq = model();
    let problem = hyq.problem(t, plan.tf).expect("a valid horizon");
    let settings = MpcSettings::default().solver_settings(false);
    c.bench_function("hyq_rollout_mpc_horizon", |b| {
        b.iter(|| {
            let r = replay(&problem, &settings, None, t, black_box(&x), &plan.policy)
                .expect("the plan's own policy rolls out");
            black_box(r.cost)
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
