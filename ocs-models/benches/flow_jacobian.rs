//! "Flow map + Jacobian" per model: `flow` (f64) and `flow_linear` (value, A, B), the
//! operations the forward pass and the LQ approximation repeat at every grid point.
//!
//! Run: `cargo bench -p ocs-models --bench flow_jacobian`

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::SVector;
use ocs_core::{FlowLinear, Mode, SwitchedSystem};
use ocs_models::legged::Hyq;
use ocs_models::{Cartpole, SwitchedLinear};
use std::hint::black_box;

fn pair<Sys: SwitchedSystem<NX, NU>, const NX: usize, const NU: usize>(
    c: &mut Criterion,
    name: &str,
    sys: &Sys,
    mode: Mode,
    x: SVector<f64, NX>,
    u: SVector<f64, NU>,
) {
    let mut g = c.benchmark_group(name);
    g.bench_function("flow", |b| {
        b.iter(|| sys.flow(mode, 0.1, black_box(&x), black_box(&u)))
    });
    let mut out = FlowLinear::default();
    g.bench_function("flow_linear", |b| {
        b.iter(|| {
            sys.flow_linear(mode, 0.1, black_box(&x), black_box(&u), &mut out);
            black_box(out.a[(0, 0)])
        })
    });
    g.finish();
}

fn bench(c: &mut Criterion) {
    pair(
        c,
        "cartpole",
        &Cartpole::default(),
        Mode(0),
        SVector::from([0.4, 0.1, -0.3, 0.2]),
        SVector::from([1.5]),
    );
    pair(
        c,
        "switched_linear",
        &SwitchedLinear::default(),
        Mode(1),
        SVector::from([0.4, 0.1, -0.3]),
        SVector::from([1.5, -0.5]),
    );
    let hyq = Hyq::default();
    let mode = Mode(9);
    let (x, u) = (hyq.standing_state(), hyq.gravity_compensating_input(mode));
    pair(c, "hyq", &hyq, mode, x, u);
    // The macro-generated reference: dual numbers, 8 directions per pass over 48 variables.
    pair(c, "hyq_reference", &hyq.reference(), mode, x, u);
}

criterion_group!(benches, bench);
criterion_main!(benches);
