//! The HyQ LQ model at one point (`SwitchedSystem::lq_model`: flow, every active constraint
//! and the cost, with all derivatives) in a trot mode, fast model against the macro reference,
//! with a per-block breakdown.
//!
//! Run: `cargo bench -p ocs-models --bench hyq_lq`

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{DVector, SVector};
use num_dual::DualSVec64;
use ocs_core::slq::riccati::ProjectedLq;
use ocs_core::{
    CostQuadratic, FlowLinear, InequalityLq, Mode, StateInputEqualityLq, SwitchedSystem,
};
use ocs_models::legged::{Hyq, HYQ_INEQUALITY_CAPACITY};
use std::hint::black_box;

/// A point near standing in the LF-RH trot phase, mid-swing of RF and LH.
fn point(hyq: &Hyq) -> (Mode, f64, SVector<f64, 24>, SVector<f64, 24>) {
    let mode = Mode(9);
    let mut x = hyq.standing_state();
    let mut u = hyq.gravity_compensating_input(mode);
    for i in 0..24 {
        let s = ((i as f64) * 1.7).sin();
        x[i] += 0.05 * s;
        u[i] += if i < 12 { 10.0 * s } else { 0.3 * s };
    }
    for i in [3, 4, 5, 6, 7, 8] {
        u[i] = 0.0;
    }
    (mode, 0.13, x, u)
}

fn bench(c: &mut Criterion) {
    let hyq = Hyq::default();
    let reference = hyq.reference();
    let (mode, t, x, u) = point(&hyq);

    let mut g = c.benchmark_group("hyq_lq_model");
    let mut lq = hyq.create_lq_point();
    g.bench_function("fast", |b| {
        b.iter(|| hyq.lq_model(mode, t, black_box(&x), black_box(&u), &mut lq))
    });
    // The trait's default composition: every block evaluates the kinematics on its own.
    let mut lq2 = hyq.create_lq_point();
    g.bench_function("fast_unshared_kinematics", |b| {
        b.iter(|| {
            let (x, u) = (black_box(&x), black_box(&u));
            hyq.flow_linear(mode, t, x, u, &mut lq2.flow);
            hyq.running_cost_quadratic(mode, t, x, u, &mut lq2.cost);
            hyq.state_input_equality_linear(mode, t, x, u, &mut lq2.state_input_eq)?;
            hyq.inequality_linear(mode, t, x, u, &mut lq2.ineq)
        })
    });
    let mut lq_ref = reference.create_lq_point();
    g.bench_function("reference", |b| {
        b.iter(|| reference.lq_model(mode, t, black_box(&x), black_box(&u), &mut lq_ref))
    });
    g.finish();

    // The solver's constraint projection of that point (`ProjectedLq::project`: HyQ's
    // diagonal R takes the sparse path, by the blocks of D), against the dense reference path.
    let mut g = c.benchmark_group("hyq_projection");
    hyq.lq_model(mode, t, &x, &u, &mut lq).unwrap();
    let mut proj = ProjectedLq::default();
    g.bench_function("sparse", |b| {
        b.iter(|| proj.project(black_box(&lq), 0.0).unwrap())
    });
    g.bench_function("dense", |b| {
        b.iter(|| proj.project_dense(black_box(&lq), 0.0).unwrap())
    });
    g.finish();

    // Per block, each computing its own kinematics (lq_model shares one evaluation).
    let mut g = c.benchmark_group("hyq_blocks");
    let mut flow = FlowLinear::<24, 24>::default();
    let mut eq = StateInputEqualityLq::<24, 24>::default();
    let mut ineq = InequalityLq::new(HYQ_INEQUALITY_CAPACITY, 24, 24);
    let mut cost = CostQuadratic::<24, 24>::default();
    for (name, sys) in [
        ("fast", &hyq as &dyn SwitchedSystem<24, 24>),
        ("reference", &reference),
    ] {
        g.bench_function(format!("{name}/flow_value"), |b| {
            b.iter(|| sys.flow(mode, t, black_box(&x), black_box(&u)))
        });
        g.bench_function(format!("{name}/flow_linear"), |b| {
            b.iter(|| sys.flow_linear(mode, t, black_box(&x), black_box(&u), &mut flow))
        });
        g.bench_function(format!("{name}/state_input_equality_linear"), |b| {
            b.iter(|| {
                sys.state_input_equality_linear(mode, t, black_box(&x), black_box(&u), &mut eq)
            })
        });
        g.bench_function(format!("{name}/inequality_linear"), |b| {
            b.iter(|| sys.inequality_linear(mode, t, black_box(&x), black_box(&u), &mut ineq))
        });
        g.bench_function(format!("{name}/running_cost_quadratic"), |b| {
            b.iter(|| sys.running_cost_quadratic(mode, t, black_box(&x), black_box(&u), &mut cost))
        });
    }
    let mut h = DVector::zeros(HYQ_INEQUALITY_CAPACITY);
    g.bench_function("fast/inequality_value", |b| {
        b.iter(|| hyq.inequality(mode, t, black_box(&x), black_box(&u), &mut h))
    });
    g.finish();

    // The kinematics terms the reference differentiates, in f64 and in one 8-direction pass.
    let mut g = c.benchmark_group("hyq_kinematics_terms");
    let kin = hyq.kinematics();
    let q = x.fixed_rows::<12>(12).into_owned();
    g.bench_function("f64", |b| b.iter(|| kin.terms::<f64>(black_box(&q))));
    let qd: SVector<DualSVec64<8>, 12> = SVector::from_fn(|i, _| {
        let d = DualSVec64::<8>::from_re(q[i]);
        if i < 8 {
            d.derivative(i)
        } else {
            d
        }
    });
    g.bench_function("dual8", |b| {
        b.iter(|| kin.terms::<DualSVec64<8>>(black_box(&qd)))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
