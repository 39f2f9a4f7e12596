//! The fast HyQ model allocates nothing: every `SwitchedSystem` method on warm storage, counted
//! by a global allocator (only on the measuring thread).

use nalgebra::{DVector, SVector};
use ocs_core::{Mode, SwitchedSystem};
use ocs_models::legged::{Hyq, HYQ_INEQUALITY_CAPACITY};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; the bookkeeping touches only const-initialised
// thread-locals, which never allocate.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ARMED.with(Cell::get) {
            COUNT.with(|c| c.set(c.get() + 1));
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations(f: impl FnOnce()) -> usize {
    COUNT.with(|c| c.set(0));
    ARMED.with(|a| a.set(true));
    f();
    ARMED.with(|a| a.set(false));
    COUNT.with(Cell::get)
}

#[test]
fn fast_model_methods_do_not_allocate() {
    // The counter sees allocations.
    assert!(
        allocations(|| {
            std::hint::black_box(vec![1u8; 10]);
        }) > 0
    );
    let hyq = Hyq::default();
    let x = hyq.standing_state();
    let mut lq = hyq.create_lq_point();
    let mut g = SVector::<f64, 24>::zeros();
    let mut h = DVector::zeros(HYQ_INEQUALITY_CAPACITY);
    let mut term = Default::default();
    for mode in (0..16).map(Mode) {
        let u = hyq.gravity_compensating_input(mode);
        let n = allocations(|| {
            hyq.lq_model(mode, 0.1, &x, &u, &mut lq).unwrap();
            std::hint::black_box(hyq.flow(mode, 0.1, &x, &u));
            hyq.state_input_equality(mode, 0.1, &x, &u, &mut g).unwrap();
            hyq.inequality(mode, 0.1, &x, &u, &mut h).unwrap();
            std::hint::black_box(hyq.running_cost(mode, 0.1, &x, &u));
            hyq.terminal_cost_quadratic(mode, 0.1, &x, &mut term);
            std::hint::black_box(hyq.swing_velocity(ocs_models::legged::Leg::Rf, 0.1));
        });
        assert_eq!(n, 0, "{mode:?}: {n} allocations");
    }
}

/// The macro reference differentiates from recorded tapes: recording allocates (once per
/// structure and thread), every later LQ point of a recorded structure allocates nothing.
/// (Warm-up and measurement share `t`: a swing target that is exactly 0 at one time and not
/// at another is a different structure, recorded once on first sight.)
#[test]
fn reference_model_allocates_nothing_once_its_tapes_are_recorded() {
    let hyq = Hyq::default();
    let reference = hyq.reference();
    let mut x = hyq.standing_state();
    let mut lq = reference.create_lq_point();
    let mut term = Default::default();
    for mode in (0..16).map(Mode) {
        let u = hyq.gravity_compensating_input(mode);
        reference.lq_model(mode, 0.2, &x, &u, &mut lq).unwrap();
        reference.terminal_cost_quadratic(mode, 0.2, &x, &mut term);
        x[13] += 0.01;
        let n = allocations(|| {
            reference.lq_model(mode, 0.2, &x, &u, &mut lq).unwrap();
            reference.terminal_cost_quadratic(mode, 0.2, &x, &mut term);
        });
        assert_eq!(n, 0, "{mode:?}: {n} allocations");
    }
}
