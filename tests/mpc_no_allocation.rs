//! A warm MPC call on the HyQ trot in place allocates nothing: the horizon, the warm start, the
//! terminal value and LQR tail, the solve, the plan and its hand-over to the controller all
//! reuse storage made by earlier calls.
//!
//! The loop is the closed loop of `tests/mpc_closed_loop.rs` written out (the runtime's
//! `RunLog` keeps every plan and step, which is a log, not the MPC): the plant steps at 1 kHz
//! under the controller, the MPC is called at 60 Hz and its plan published to the buffer the
//! controller reads. Counted: each call with its publication and the controller taking the
//! plan, and separately the controller's evaluations between calls.
//!
//! Set `OCS_ALLOC_TRACE=N` to print a backtrace of the first `N` allocations of the first
//! counted call (`OCS_ALLOC_TRACE_CALL=K`: of the `K`-th, from 0).

use ocs::models::legged::{Gait, Hyq, HyqSettings};
use ocs::mpc::{
    stand_then, Controller, HyqMpc, HyqPlant, HyqPlantSettings, MpcSettings, Planner, Plant,
    PolicyBuffer, SolverKind, Task,
};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// Counts allocations (on every thread) while `COUNTING` is set.
struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
/// Backtraces still to print, armed at the traced call.
static TRACES: AtomicUsize = AtomicUsize::new(0);

fn env(name: &str) -> Option<usize> {
    std::env::var(name).ok().and_then(|s| s.parse().ok())
}

thread_local! {
    /// Set while this thread prints a backtrace (which allocates, uncounted).
    static TRACING: Cell<bool> = const { Cell::new(false) };
}

fn counted(layout: Layout) {
    if !COUNTING.load(Ordering::Relaxed) || TRACING.with(Cell::get) {
        return;
    }
    ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    if TRACES.load(Ordering::Relaxed) > 0 {
        TRACES.fetch_sub(1, Ordering::Relaxed);
        TRACING.with(|f| f.set(true));
        let bt = std::backtrace::Backtrace::force_capture();
        eprintln!("allocation of {} bytes:\n{bt}", layout.size());
        TRACING.with(|f| f.set(false));
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        counted(layout);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        counted(layout);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn count<R>(f: impl FnOnce() -> R) -> (R, usize) {
    ALLOCATIONS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    let r = f();
    COUNTING.store(false, Ordering::SeqCst);
    (r, ALLOCATIONS.load(Ordering::SeqCst))
}

/// Allocations in the closed loop's warm calls: `(per call, in the controller's ticks)`.
fn closed_loop(settings: MpcSettings, warm_up_s: f64, counted_s: f64) -> (Vec<usize>, usize) {
    let hyq = Hyq::with_settings(HyqSettings::walking())
        .unwrap()
        .with_gait_schedule(stand_then(Gait::trot(), 0.0, 0.4));
    let x0 = hyq.standing_state();
    let mut mpc = HyqMpc::new(hyq.clone(), settings.clone(), Task::TrotInPlace, x0).unwrap();
    let mut plant = HyqPlant::new(hyq.clone(), HyqPlantSettings::default(), 0.0, x0);
    let mut controller = Controller::new(hyq, settings.control_rate_hz);
    let buffer = PolicyBuffer::new();
    let steps_per_call = (1.0 / (settings.mpc_rate_hz * settings.sim_dt)).round() as usize;
    let calls = ((warm_up_s + counted_s) * settings.mpc_rate_hz).round() as usize;
    let warm_calls = (warm_up_s * settings.mpc_rate_hz).round() as usize;
    let mut per_call = Vec::new();
    let mut ticks = 0;
    for call in 0..calls {
        let measuring = call >= warm_calls;
        let traced = call == warm_calls + env("OCS_ALLOC_TRACE_CALL").unwrap_or(0);
        let traces = if traced { env("OCS_ALLOC_TRACE") } else { None };
        TRACES.store(traces.unwrap_or(0), Ordering::SeqCst);
        let t = plant.time();
        let y = plant.measure();
        let (plan, n) = count(|| {
            let plan = mpc.plan(t, &y);
            if let Ok(p) = &plan {
                buffer.publish(t, p.clone());
            }
            controller.refresh(&buffer);
            plan.map(|p| p.cost)
        });
        let cost = plan.unwrap_or_else(|e| panic!("call {call} at t = {t}: {e}"));
        assert!(cost.is_finite());
        if measuring {
            per_call.push(n);
        }
        for _ in 0..steps_per_call {
            let t = plant.time();
            let y = plant.measure();
            let (u, n) = count(|| controller.input(t + 1e-9, &y));
            if measuring {
                ticks += n;
            }
            let u = u.expect("a plan is in");
            plant.step(&u, settings.sim_dt).unwrap();
        }
    }
    let x = plant.state();
    assert!(x[1].abs() < 0.05 && x[2].abs() < 0.05, "upright: {x:?}");
    (per_call, ticks)
}

// One test function: the counter is global, so the cases must not run concurrently.
#[test]
fn warm_mpc_calls_allocate_nothing() {
    let slq = MpcSettings {
        threads: 1,
        ..MpcSettings::default()
    };
    let fast = MpcSettings {
        threads: 2,
        solver: SolverKind::FastSlq,
        ..MpcSettings::default()
    };
    for (name, s) in [("SLQ, 1 thread", slq), ("FastSLQ, 2 threads", fast)] {
        // Warm: the stance, the start of trotting (0.4 s) and two trot cycles, so every
        // buffer has held the longest horizon of the cycle. Counted over 1.2 s: three
        // appended modes, each with its terminal value and LQR tail.
        let (per_call, ticks) = closed_loop(s, 1.6, 1.2);
        let total: usize = per_call.iter().sum();
        println!(
            "{name}: {} warm calls, {total} allocations (at most {} in one), {ticks} in the \
             controller's ticks",
            per_call.len(),
            per_call.iter().max().unwrap_or(&0)
        );
        // Each call enters the solver's pool once, which queues one job on rayon's injector;
        // it takes a fresh 63-slot block every 63 jobs (`tests/no_allocation.rs`).
        let rayon = per_call.len().div_ceil(63);
        assert!(
            total <= rayon && per_call.iter().all(|&n| n <= 1),
            "{name}: {total} allocations in {} warm calls (rayon's job queue: {rayon}): {per_call:?}",
            per_call.len()
        );
        assert_eq!(ticks, 0, "{name}: the controller's evaluations allocated");
    }
}
