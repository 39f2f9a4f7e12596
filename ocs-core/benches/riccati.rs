//! The Riccati right-hand side at HyQ size (24 states, 24 inputs, 14 state-input constraints as
//! in a trot mode): the hot spot of the backward pass.
//!
//! `cargo bench -p ocs-core --bench riccati`

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{SMatrix, SVector};
use ocs_core::__private::bench::DiscreteSegment;
use ocs_core::slq::riccati::{riccati_rhs, ControllerUpdate, ProjectedLq, RiccatiState};
use ocs_core::LqPoint;
use std::hint::black_box;

const N: usize = 24;

fn data() -> (ProjectedLq<N, N>, RiccatiState<N>) {
    // Deterministic, well-conditioned dense data.
    let f = |i: usize, j: usize, k: f64| ((i * 31 + j * 17) as f64 * k).sin();
    let mut lq = LqPoint::<N, N>::new(0);
    lq.flow.a = SMatrix::from_fn(|i, j| 0.1 * f(i, j, 0.3));
    lq.flow.b = SMatrix::from_fn(|i, j| 0.1 * f(i, j, 0.7));
    let r = SMatrix::<f64, N, N>::from_fn(|i, j| 0.01 * f(i, j, 0.11));
    lq.cost.duu = r * r.transpose() + SMatrix::identity();
    let q = SMatrix::<f64, N, N>::from_fn(|i, j| 0.01 * f(i, j, 0.13));
    lq.cost.dxx = q * q.transpose() + SMatrix::identity();
    lq.cost.dx = SVector::from_fn(|i, _| f(i, 1, 0.2));
    lq.cost.du = SVector::from_fn(|i, _| f(i, 2, 0.2));
    lq.state_input_eq.count = 14;
    for i in 0..14 {
        for j in 0..N {
            lq.state_input_eq.d[(i, j)] = f(i, j, 0.37) + if i == j { 2.0 } else { 0.0 };
            lq.state_input_eq.c[(i, j)] = 0.1 * f(i, j, 0.41);
        }
        lq.state_input_eq.e[i] = 0.01 * f(i, 3, 0.5);
    }
    let mut p = ProjectedLq::default();
    p.project(&lq, 0.0).unwrap();
    let s = SMatrix::<f64, N, N>::from_fn(|i, j| 0.01 * f(i, j, 0.19));
    let v = RiccatiState {
        s_mat: s * s.transpose() + SMatrix::identity(),
        s: SVector::from_fn(|i, _| f(i, 4, 0.3)),
        se: SVector::from_fn(|i, _| f(i, 5, 0.3)),
        s0: 1.0,
    };
    (p, v)
}

/// The LQ point of `data` with a diagonal R and no cross term (as HyQ's).
fn hyq_like_point() -> LqPoint<N, N> {
    let f = |i: usize, j: usize, k: f64| ((i * 31 + j * 17) as f64 * k).sin();
    let mut lq = LqPoint::<N, N>::new(0);
    lq.flow.a = SMatrix::from_fn(|i, j| 0.1 * f(i, j, 0.3));
    lq.flow.b = SMatrix::from_fn(|i, j| 0.1 * f(i, j, 0.7));
    lq.cost.duu = SMatrix::from_diagonal(&SVector::from_fn(|i, _| 1e-3 * (1.0 + 0.1 * i as f64)));
    let q = SMatrix::<f64, N, N>::from_fn(|i, j| 0.01 * f(i, j, 0.13));
    lq.cost.dxx = q * q.transpose() + SMatrix::identity();
    lq.state_input_eq.count = 14;
    for i in 0..14 {
        for j in 0..N {
            lq.state_input_eq.d[(i, j)] = f(i, j, 0.37) + if i == j { 2.0 } else { 0.0 };
            lq.state_input_eq.c[(i, j)] = 0.1 * f(i, j, 0.41);
        }
    }
    lq
}

/// `riccati_rhs` with `a.transpose() * b` for nalgebra's entry-wise matrix `tr_mul`: measured
/// faster, not adopted (it rounds differently, and the solver's default answers must not
/// move; see BENCHMARKS.md).
fn riccati_rhs_transposed(p: &ProjectedLq<N, N>, y: &RiccatiState<N>, dy: &mut RiccatiState<N>) {
    let m_mat = p.pt + p.b.transpose() * y.s_mat;
    let wm = p.w * m_mat;
    let at_s = p.a.transpose() * y.s_mat;
    dy.s_mat = m_mat.transpose() * wm - at_s - at_s.transpose() - p.q;
    let m = p.r + p.b.tr_mul(&y.s);
    let me = p.b.tr_mul(&y.se);
    dy.s = wm.tr_mul(&m) - p.a.tr_mul(&y.s) - p.qv - y.s_mat * p.bias;
    dy.se = wm.tr_mul(&me) + m_mat.tr_mul(&p.e) - p.a.tr_mul(&y.se) - p.cre;
    let mt = m + me;
    dy.s0 = 0.5 * mt.dot(&(p.w * mt)) - 0.5 * p.ere + p.e.dot(&mt) - (y.s + y.se).dot(&p.bias);
}

fn bench(c: &mut Criterion) {
    let (p, v) = data();
    // The projection, general (dense R, cross term) and with a diagonal R and P = 0 as HyQ's,
    // which takes the sparse path; this D is dense, one coupled block (the sparse path's least
    // favourable case: a real HyQ point's D splits, `cargo bench -p ocs-models --bench hyq_lq`).
    let mut dense = hyq_like_point();
    let r = SMatrix::<f64, N, N>::from_fn(|i, j| 1e-3 * ((i * 7 + j * 3) as f64 * 0.11).sin());
    dense.cost.duu = r * r.transpose() + SMatrix::identity() * 1e-3;
    dense.cost.dxu = SMatrix::from_fn(|i, j| 1e-3 * ((i + 2 * j) as f64).cos());
    let diag = hyq_like_point();
    let mut out = ProjectedLq::default();
    c.bench_function("project_24x24_trot_dense_r", |b| {
        b.iter(|| {
            out.project(black_box(&dense), 0.0).unwrap();
            black_box(out.ere)
        })
    });
    c.bench_function("project_24x24_trot_diagonal_r", |b| {
        b.iter(|| {
            out.project(black_box(&diag), 0.0).unwrap();
            black_box(out.ere)
        })
    });
    let mut dy = RiccatiState::default();
    c.bench_function("riccati_rhs_24x24_trot", |b| {
        b.iter(|| {
            riccati_rhs(black_box(&p), black_box(&v), &mut dy);
            black_box(dy.s0)
        })
    });
    c.bench_function("riccati_rhs_24x24_trot_transpose_products", |b| {
        b.iter(|| {
            riccati_rhs_transposed(black_box(&p), black_box(&v), &mut dy);
            black_box(dy.s0)
        })
    });
    let (a, b2) = (p.clone(), p.clone());
    let mut interp = ProjectedLq::default();
    c.bench_function("projected_lq_lerp_24x24", |b| {
        b.iter(|| {
            interp.lerp_from(black_box(&a), black_box(&b2), 0.3);
            black_box(interp.ere)
        })
    });
    // One segment of each backward-pass form: the adaptive pass spends about six right-hand
    // sides (above) per segment with the Dormand–Prince step; the discrete form one step.
    let mut seg = DiscreteSegment::default();
    let mut p_diag = ProjectedLq::default();
    p_diag.project(&diag, 0.0).unwrap();
    c.bench_function("discrete_riccati_segment_24x24_trot", |b| {
        b.iter(|| {
            let mut y = v.clone();
            assert!(seg.step(black_box(&p_diag), black_box(&p_diag), 0.016, &mut y));
            black_box(y.s0)
        })
    });
    let mut up = ControllerUpdate::default();
    c.bench_function("controller_update_24x24", |b| {
        b.iter(|| {
            up.compute(black_box(&p), black_box(&v));
            black_box(up.l[0])
        })
    });
    // The discrete backward pass's form: W = ZZᵀ factorised in the LQ phase (10 free inputs).
    let mut p_factored = p.clone();
    p_factored.factor_w();
    c.bench_function("controller_update_24x24_low_rank", |b| {
        b.iter(|| {
            up.compute(black_box(&p_factored), black_box(&v));
            black_box(up.l[0])
        })
    });
    let mut q = p.clone();
    c.bench_function("factor_w_24x24_trot", |b| {
        b.iter(|| {
            black_box(&mut q).factor_w();
            black_box(q.w_rank)
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
