//! A `CareSolver` solve allocates nothing: the sign function's `2NX × 2NX` buffers are made
//! once by `CareSolver::new`, everything else is fixed-size. Checked with a counting global
//! allocator (its own test binary, so no other test's allocations are counted).

use nalgebra::SMatrix;
use ocs_core::lqr::{CareSettings, CareSolver, CareStart};
use ocs_core::slq::riccati::ProjectedLq;
use ocs_core::LqPoint;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn count<T>(f: impl FnOnce() -> T) -> (T, usize) {
    ALLOCATIONS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    let out = f();
    COUNTING.store(false, Ordering::SeqCst);
    (out, ALLOCATIONS.load(Ordering::SeqCst))
}

fn point() -> ProjectedLq<12, 8> {
    // Knuth's MMIX LCG, uniform in [-1, 1).
    let mut state = 11u64;
    let mut next = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let mut lq = LqPoint::<12, 8>::new(0);
    lq.flow.a = SMatrix::from_fn(|_, _| 0.3 * next());
    lq.flow.b = SMatrix::from_fn(|_, _| next());
    lq.cost.dxx = SMatrix::identity();
    lq.cost.duu = SMatrix::identity() * 0.1;
    lq.state_input_eq.count = 3;
    for i in 0..3 {
        for j in 0..8 {
            lq.state_input_eq.d[(i, j)] = next() + if i == j { 3.0 } else { 0.0 };
        }
        for j in 0..12 {
            lq.state_input_eq.c[(i, j)] = 0.3 * next();
        }
    }
    let mut p = ProjectedLq::default();
    p.project(&lq, 0.0).unwrap();
    p
}

#[test]
fn solves_allocate_nothing() {
    let mut p = point();
    let mut solver = CareSolver::<12, 8>::new(CareSettings::default()).unwrap();
    let (cold, n) = count(|| solver.solve_projected(&p, None).unwrap());
    assert_eq!(n, 0, "cold solve allocated {n} times");
    assert_eq!(cold.start, CareStart::Cold);
    p.a[(3, 4)] += 1e-3;
    let (warm, n) = count(|| solver.solve_projected(&p, Some(&cold.s)).unwrap());
    assert_eq!(n, 0, "warm solve allocated {n} times");
    assert_eq!(warm.start, CareStart::Warm);
    // A failing solve allocates nothing either.
    p.w.fill(0.0);
    p.a.fill(0.0);
    let (err, n) = count(|| solver.solve_projected(&p, None));
    assert!(err.is_err());
    assert_eq!(n, 0);
}
