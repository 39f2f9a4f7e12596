//! One SLQ iteration on the cartpole swing-up (5 s horizon, |u| ≤ 5, 0.01 s grid: ~500
//! points), and where its time goes.
//!
//! `cargo bench --bench slq_iteration`

use criterion::{criterion_group, criterion_main, Criterion};
use ocs::models::Cartpole;
use ocs::{ModeSchedule, Problem, Slq, SlqSettings};
use std::hint::black_box;

fn solver(threads: usize) -> Slq<4, 1> {
    Slq::new(SlqSettings {
        threads,
        max_iterations: 1,
        ..SlqSettings::default()
    })
    .unwrap()
}

/// Mean per-phase times of one iteration over many solves, printed before criterion's figures.
fn breakdown(threads: usize) {
    let problem = Problem::new(Cartpole::default(), ModeSchedule::single(), 5.0).unwrap();
    let x0 = Cartpole::initial_state();
    let mut s = solver(threads);
    let (mut f, mut l, mut b, mut ls, mut n, mut pts) = (0.0, 0.0, 0.0, 0.0, 0, 0);
    for _ in 0..300 {
        let it = s.solve(&problem, 0.0, &x0, None).unwrap().iterations[0];
        f += it.forward_ms;
        l += it.lq_ms;
        b += it.backward_ms;
        ls += it.line_search_ms;
        pts += it.grid_points;
        n += 1;
    }
    let n = n as f64;
    let total = (f + l + b + ls) / n;
    println!(
        "cartpole SLQ iteration, {threads} thread(s), {:.0} grid points: forward {:.3} ms ({:.0} %), LQ {:.3} ms ({:.0} %), backward {:.3} ms ({:.0} %), line search {:.3} ms ({:.0} %), total {:.3} ms",
        pts as f64 / n,
        f / n,
        100.0 * f / n / total,
        l / n,
        100.0 * l / n / total,
        b / n,
        100.0 * b / n / total,
        ls / n,
        100.0 * ls / n / total,
        total
    );
}

fn bench(c: &mut Criterion) {
    let problem = Problem::new(Cartpole::default(), ModeSchedule::single(), 5.0).unwrap();
    let x0 = Cartpole::initial_state();
    for threads in [1, 2] {
        breakdown(threads);
        let mut s = solver(threads);
        c.bench_function(&format!("cartpole_slq_iteration_{threads}_threads"), |b| {
            b.iter(|| black_box(s.solve(&problem, 0.0, &x0, None).unwrap().cost))
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
