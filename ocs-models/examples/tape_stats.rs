//! What the macro's tapes of the reference HyQ cost, and what other orders of the chain rule
//! would cost on the same graphs (issue 14's measurements).
//!
//! Run: `cargo run --release -p ocs-models --example tape_stats`
//!
//! Per model function of [`HyqReference`] in a trot mode: tape nodes, derivative entries
//! (Σ over nodes of the variables each depends on), forward steps of `LANES` lanes, and the
//! scalar multiplications of vertex elimination on the linearised graph in forward,
//! reverse and Markowitz order; then the time per call (minimum over batches, which is
//! robust to a shared machine) of the three taped Jacobians and of the whole LQ point.

use nalgebra::SVector;
use ocs_core::ad::XuFunction;
use ocs_core::trace::{self, TapeCache};
use ocs_core::{FlowLinear, Mode, StateInputEqualityLq, SwitchedSystem};
use ocs_models::legged::hyq_reference::functions::{Contact, Flow, Limits};
use ocs_models::legged::Hyq;
use std::hint::black_box;
use std::time::Instant;

fn stats<F: XuFunction<24, 24>>(name: &str, f: &F, x: &SVector<f64, 24>, u: &SVector<f64, 24>) {
    let cache = TapeCache::new();
    trace::jacobian(&cache, f, x, u, |_, _| {}, |_, _, _| {});
    for tape in cache.tapes() {
        let e = tape.elimination_costs();
        println!(
            "{name:<8} {:>6} {:>8} {:>6} × {} {:>9} {:>9} {:>9} {:>5}",
            tape.len(),
            tape.entries(),
            tape.steps(),
            trace::LANES,
            e.forward,
            e.reverse,
            e.markowitz,
            e.jacobian_entries
        );
        if std::env::args().any(|a| a == "--ops") {
            println!("         {:?}", tape.histogram());
        }
    }
}

/// Microseconds per call: the minimum over 30 batches of 200 calls.
fn time(mut f: impl FnMut()) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..30 {
        let t0 = Instant::now();
        for _ in 0..200 {
            f();
        }
        best = best.min(t0.elapsed().as_secs_f64() / 200.0 * 1e6);
    }
    best
}

fn main() {
    let hyq = Hyq::default();
    let r = hyq.reference();
    // The point of the `hyq_lq` bench's reference: a trot mode, two legs mid-swing.
    let (mode, t) = (Mode(9), 0.13);
    let x = hyq.standing_state();
    let u = hyq.gravity_compensating_input(mode);
    println!("function  nodes  entries  steps     fwd-elim  rev-elim  markowitz  nnz(J)");
    stats("flow", &Flow(&r, mode, t), &x, &u);
    stats("contact", &Contact(&r, mode, t), &x, &u);
    stats("limits", &Limits(&r, mode, t), &x, &u);

    let mut flow = FlowLinear::<24, 24>::default();
    let mut eq = StateInputEqualityLq::<24, 24>::default();
    let mut lq = r.create_lq_point();
    let tf = time(|| r.flow_linear(mode, t, black_box(&x), &u, &mut flow));
    let tc = time(|| {
        let _ = r.state_input_equality_linear(mode, t, black_box(&x), &u, &mut eq);
    });
    let tl = time(|| {
        let _ = r.lq_model(mode, t, black_box(&x), &u, &mut lq);
    });
    let th = time(|| {
        let _ = hyq.lq_model(mode, t, black_box(&x), &u, &mut lq);
    });
    println!(
        "µs per call (min of 30 × 200): flow Jacobian {tf:.2}, contact Jacobian {tc:.2}, \
         reference LQ point {tl:.2}, hand-written LQ point {th:.2}"
    );
}
