//! "Flow map + Jacobian" per model: `flow` (f64) and `flow_linear` (value, A, B), the
//! operations the forward pass and the LQ approximation repeat at every grid point.
//!
//! Run: `cargo bench -p ocs-models --bench flow_jacobian`

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::SVector;
use ocs_core::Scalar;
use ocs_core::{FlowLinear, Mode, SwitchedSystem};
use ocs_models::legged::{Hyq, HyqReference};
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

/// The reference flow map differentiated with another number of directions per pass, to
/// choose the macro's default chunk width by measurement.
macro_rules! chunked {
    ($name:ident, $w:literal) => {
        struct $name(HyqReference);
        #[ocs_derive::system(states = 24, inputs = 24, chunk = $w)]
        impl $name {
            #[flow]
            fn flow<S: Scalar>(
                &self,
                m: Mode,
                t: f64,
                x: &SVector<S, 24>,
                u: &SVector<S, 24>,
            ) -> SVector<S, 24> {
                self.0.flow(m, t, x, u)
            }
            #[running_cost]
            fn cost<S: Scalar>(
                &self,
                _m: Mode,
                _t: f64,
                _x: &SVector<S, 24>,
                u: &SVector<S, 24>,
            ) -> S {
                u.norm_squared()
            }
        }
    };
}
chunked!(Chunk4, 4);
chunked!(Chunk8, 8);
chunked!(Chunk12, 12);
chunked!(Chunk16, 16);
chunked!(Chunk24, 24);
chunked!(Chunk48, 48);

fn chunk_widths(c: &mut Criterion, hyq: &Hyq) {
    let mode = Mode(9);
    let (x, u) = (hyq.standing_state(), hyq.gravity_compensating_input(mode));
    let mut g = c.benchmark_group("hyq_reference_flow_linear_by_chunk");
    let mut out = FlowLinear::default();
    macro_rules! one {
        ($label:literal, $sys:expr) => {
            let sys = $sys;
            g.bench_function($label, |b| {
                b.iter(|| {
                    sys.flow_linear(mode, 0.1, black_box(&x), black_box(&u), &mut out);
                    black_box(out.a[(0, 0)])
                })
            });
        };
    }
    one!("4", Chunk4(hyq.reference()));
    one!("8", Chunk8(hyq.reference()));
    one!("6 (the default)", hyq.reference());
    one!("12", Chunk12(hyq.reference()));
    one!("16", Chunk16(hyq.reference()));
    one!("24", Chunk24(hyq.reference()));
    one!("48", Chunk48(hyq.reference()));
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
    chunk_widths(c, &hyq);
}

criterion_group!(benches, bench);
criterion_main!(benches);
