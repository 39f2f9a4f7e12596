//! Warm solves allocate nothing per iteration: every buffer lives in the solver's workspace.
//!
//! The one allocation left is rayon's, outside ocs: each solve enters the solver's thread pool
//! once, which queues one job, and rayon's job queue takes a fresh 63-slot block every 63 jobs.
//! So ten solves may allocate once, never more.

use ocs::models::{Cartpole, SwitchedLinear};
use ocs::nalgebra::SVector;
use ocs::{Mode, ModeSchedule, Problem, Slq, SlqSettings};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// Counts allocations (on every thread) while `COUNTING` is set.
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

fn count(f: impl FnOnce()) -> usize {
    ALLOCATIONS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    f();
    COUNTING.store(false, Ordering::SeqCst);
    ALLOCATIONS.load(Ordering::SeqCst)
}

// One test function: the counter is global, so the cases must not run concurrently.
#[test]
fn warm_solves_allocate_nothing_per_iteration() {
    for threads in [1, 2] {
        // Cartpole with the input limit: rollouts project, the LQ pins active inequalities.
        let problem = Problem::new(Cartpole::default(), ModeSchedule::single(), 5.0).unwrap();
        let settings = SlqSettings {
            threads,
            max_iterations: 8,
            ..SlqSettings::default()
        };
        let mut solver = Slq::new(settings).unwrap();
        let x0 = Cartpole::initial_state();
        let first = solver.solve(&problem, 0.0, &x0, None).unwrap().cost;
        let mut iterations = 0;
        let n = count(|| {
            for _ in 0..10 {
                let sol = solver.solve(&problem, 0.0, &x0, None).unwrap();
                assert_eq!(sol.cost, first, "identical solves give identical results");
                iterations += sol.iterations.len();
            }
        });
        assert!(iterations >= 50);
        assert!(n <= 1, "{n} allocations in 10 warm cartpole solves ({iterations} iterations, {threads} threads)");

        // Switched, with state-input and state-only equalities.
        let schedule = ModeSchedule::new(vec![Mode(0), Mode(1), Mode(2)], vec![1.0, 2.0]).unwrap();
        let problem = Problem::new(SwitchedLinear::default(), schedule, 3.0).unwrap();
        let mut solver = Slq::new(SlqSettings {
            threads,
            ..SlqSettings::default()
        })
        .unwrap();
        let x0 = SVector::from([0.5, 1.0, -1.0]);
        solver.solve(&problem, 0.0, &x0, None).unwrap();
        let n = count(|| {
            for _ in 0..10 {
                solver.solve(&problem, 0.0, &x0, None).unwrap();
            }
        });
        assert!(
            n <= 1,
            "{n} allocations in 10 warm switched solves ({threads} threads)"
        );

        // FastSLQ: partitions, boundary values, per-partition logs.
        let settings = SlqSettings {
            threads,
            max_iterations: 6,
            ..SlqSettings::fast()
        };
        let mut solver = Slq::new(settings).unwrap();
        solver.solve(&problem, 0.0, &x0, None).unwrap();
        let mut partitioned = 0;
        let n = count(|| {
            for _ in 0..10 {
                let sol = solver.solve(&problem, 0.0, &x0, None).unwrap();
                partitioned += sol.iterations.iter().filter(|it| it.partitioned).count();
            }
        });
        assert!(partitioned > 0, "FastSLQ ran partitioned iterations");
        assert!(
            n <= 1,
            "{n} allocations in 10 warm FastSLQ solves ({threads} threads)"
        );
    }
}
