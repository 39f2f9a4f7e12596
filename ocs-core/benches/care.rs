//! The infinite-horizon LQR (CARE) at HyQ size: 24 states, 24 inputs, 14 state-input
//! constraints as in a trot mode, in the projected form the MPC solves once per cycle for its
//! terminal value. Cold (sign function of the 48 × 48 Hamiltonian) and warm (Newton–Kleinman
//! from the previous cycle's `S` after a change of 1e-4 in the drift, relative residual about
//! 1.5e-4 → two Newton steps), plain and with three
//! invariant "stance foot" states and a discount.
//!
//! `cargo bench -p ocs-core --bench care`

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::SMatrix;
use ocs_core::lqr::{CareSettings, CareSolver, CareStart};
use ocs_core::slq::riccati::ProjectedLq;
use ocs_core::LqPoint;
use std::hint::black_box;

const N: usize = 24;

/// Knuth's MMIX LCG, uniform in `[-1, 1)`.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
    fn matrix<const R: usize, const C: usize>(&mut self, scale: f64) -> SMatrix<f64, R, C> {
        SMatrix::from_fn(|_, _| scale * self.next())
    }
}

/// Dense seeded data (the same generator as the module's `hyq_size_projected` test, so the
/// figures there and here describe comparable problems).
fn data(marginal: bool) -> (ProjectedLq<N, N>, ProjectedLq<N, N>) {
    let mut rng = Lcg(2024);
    let mut lq = LqPoint::<N, N>::new(0);
    lq.flow.a = rng.matrix(0.3);
    lq.flow.b = rng.matrix(0.3);
    if marginal {
        for i in 0..3 {
            lq.flow.a.row_mut(i).fill(0.0);
            lq.flow.b.row_mut(i).fill(0.0);
        }
    }
    let x = rng.matrix::<N, N>(1.0);
    lq.cost.duu = (x * x.transpose() + SMatrix::identity()) * 0.1;
    let x = rng.matrix::<N, N>(1.0);
    lq.cost.dxx = (x * x.transpose() + SMatrix::identity()) * 0.1;
    lq.state_input_eq.count = 14;
    for i in 0..14 {
        for j in 0..N {
            lq.state_input_eq.d[(i, j)] = rng.next() + if i == j { 3.0 } else { 0.0 };
            lq.state_input_eq.c[(i, j)] = 0.3 * rng.next();
        }
    }
    let mut p = ProjectedLq::default();
    p.project(&lq, 0.0).unwrap();
    // The next cycle: the drift moved a little (not the invariant rows).
    let mut next = p.clone();
    let mut rng = Lcg(3);
    let da = rng.matrix::<N, N>(1e-4);
    for i in if marginal { 3 } else { 0 }..N {
        for j in 0..N {
            next.a[(i, j)] += da[(i, j)];
        }
    }
    (p, next)
}

fn bench(c: &mut Criterion) {
    for (name, marginal, discount) in [("plain", false, 0.0), ("stance_discounted", true, 0.05)] {
        let (p, next) = data(marginal);
        let settings = CareSettings {
            discount,
            ..CareSettings::default()
        };
        let mut solver = CareSolver::<N, N>::new(settings).unwrap();
        let prev = solver.solve_projected(&p, None).unwrap();
        let warm = solver.solve_projected(&next, Some(&prev.s)).unwrap();
        assert_eq!(warm.start, CareStart::Warm);
        c.bench_function(&format!("care_projected_24x24_{name}_cold"), |b| {
            b.iter(|| {
                let sol = solver.solve_projected(black_box(&next), None).unwrap();
                black_box(sol.s[(0, 0)])
            })
        });
        c.bench_function(&format!("care_projected_24x24_{name}_warm"), |b| {
            b.iter(|| {
                let sol = solver
                    .solve_projected(black_box(&next), Some(black_box(&prev.s)))
                    .unwrap();
                black_box(sol.s[(0, 0)])
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
