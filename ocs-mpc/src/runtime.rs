//! The closed loop: MPC, policy buffer, controller and plant, on a simulated or a wall clock.
//!
//! ```text
//! planner (MPC)  (t, x̃) ─► Plan ─► PolicyBuffer ─► Controller: u = u_ff(t) + K(t) x̃ ─► Plant
//!      ▲                                                                            │
//!      └──────────────────── measurement x̃ (noise) ◄───────────────────────────────┘
//! ```
//!
//! - [`Clock::Simulated`]: one thread, bit-reproducible. The planner is called every
//!   `1 / mpc_rate_hz` seconds of simulated time; its plan reaches the buffer `delay_s` later
//!   (the modelled computation delay), whatever the call really took.
//! - [`Clock::RealTime`]: the planner runs in its own thread as fast as it can, on the newest
//!   measurement; the plant steps at `sim_dt` paced to the wall clock and sees the true
//!   computation delay.
//!
//! In both, the first plan is computed before the clock starts (the robot stands meanwhile).
//! A failed call (typed error, non-finite plan, missed deadline) changes nothing the controller
//! sees: it is counted and logged, and the last valid plan stays in use. A non-finite
//! measurement is rejected before it reaches the planner. Nothing in the loop panics on bad
//! data; a plant failure ends the run, reported.

use crate::buffer::PolicyBuffer;
use crate::controller::Controller;
use crate::mpc::{MpcError, PhaseMs, Plan};
use crate::plant::{Plant, PlantError};
use crate::settings::MpcSettings;
use crate::task::Planner;
use nalgebra::SVector;
use ocs_core::{Mode, Status};
use ocs_models::legged::Hyq;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

/// Which clock drives the loop.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Clock {
    /// Simulated time: fixed MPC rate and modelled delay, reproducible.
    #[default]
    Simulated,
    /// Wall-clock time, the MPC in its own thread.
    RealTime,
}

/// One plant step of the log.
#[derive(Clone, Debug)]
pub struct StepLog {
    /// Time at the start of the step.
    pub t: f64,
    /// Mode during the step.
    pub mode: Mode,
    /// True state at `t`.
    pub x: SVector<f64, 24>,
    /// The controller's input.
    pub commanded: SVector<f64, 24>,
    /// The input the plant applied.
    pub applied: SVector<f64, 24>,
    /// The plan in use at `t`: its planned state and input there (NaN before any plan).
    pub planned_x: SVector<f64, 24>,
    /// Planned input at `t`.
    pub planned_u: SVector<f64, 24>,
    /// Measurement time of the plan in use (NaN before any plan).
    pub plan_t0: f64,
}

/// One planner call of the log.
#[derive(Clone, Debug)]
pub struct CallLog {
    /// Call number.
    pub call: u64,
    /// Measurement time (simulated or loop time).
    pub t: f64,
    /// Horizon end (NaN for a failed call).
    pub tf: f64,
    /// Wall time of the call \[ms\].
    pub solve_ms: f64,
    /// Wall-clock start of the call since the loop started \[s\].
    pub wall_start_s: f64,
    /// Solver status (`None` for a failed call).
    pub status: Option<Status>,
    /// Iterations run.
    pub iterations: usize,
    /// Cost of the plan.
    pub cost: f64,
    /// Step of the last iteration.
    pub alpha: f64,
    /// Grid points of the last iteration's nominal (0 for a failed call).
    pub grid_points: usize,
    /// Line-search rollouts of the call.
    pub line_search_rollouts: usize,
    /// Partitioned backward pass in the last iteration.
    pub partitioned: bool,
    /// The LQR terminal value was in the problem.
    pub lqr_terminal: bool,
    /// The solver's downgrades in the last iteration.
    pub fallbacks: ocs_core::Fallbacks,
    /// The solve's time by phase (zero for a failed call).
    pub phase_ms: PhaseMs,
    /// The failure, if the call failed.
    pub error: Option<MpcError>,
}

/// What a closed-loop run produced.
#[derive(Clone, Debug, Default)]
pub struct RunLog {
    /// Every plant step.
    pub steps: Vec<StepLog>,
    /// Every planner call.
    pub calls: Vec<CallLog>,
    /// Every valid plan that reached the controller, in order (for plots of the plans).
    pub plans: Vec<Arc<Plan<24, 24>>>,
    /// Measurements rejected as non-finite before the planner.
    pub rejected_measurements: usize,
    /// The plant failure that ended the run early, if any.
    pub plant_error: Option<PlantError>,
    /// Whether the run stopped because the robot fell (see [`fallen`]).
    pub fell: bool,
    /// Wall time of the run \[s\].
    pub wall_s: f64,
    /// The planner's footholds ([`Planner::footholds`]) at the end of the run.
    pub footholds: Vec<(usize, f64, [f64; 2])>,
}

impl RunLog {
    /// Failed planner calls (any kind, deadline misses included).
    pub fn failures(&self) -> usize {
        self.calls.iter().filter(|c| c.error.is_some()).count()
    }

    /// Failed calls of one kind ([`MpcError::kind`]).
    pub fn failures_of(&self, kind: &str) -> usize {
        self.calls
            .iter()
            .filter(|c| c.error.as_ref().is_some_and(|e| e.kind() == kind))
            .count()
    }
}

/// The rule for "fell", on the true state `x` of HyQ standing with its CoM at `standing_height`:
/// the state is not finite, or `|roll| > 30°`, or `|pitch| > 30°`, or the CoM is below 60 % of
/// its standing height.
pub fn fallen(x: &SVector<f64, 24>, standing_height: f64) -> bool {
    let limit = 30f64.to_radians();
    !x.iter().all(|v| v.is_finite())
        || x[1].abs() > limit
        || x[2].abs() > limit
        || x[5] < 0.6 * standing_height
}

fn call_log(
    call: u64,
    t: f64,
    wall: f64,
    r: &Result<Arc<Plan<24, 24>>, MpcError>,
    ms: f64,
) -> CallLog {
    match r {
        Ok(p) => CallLog {
            call,
            t,
            tf: p.tf,
            solve_ms: p.solve_ms,
            wall_start_s: wall,
            status: Some(p.status),
            iterations: p.iterations,
            cost: p.cost,
            alpha: p.alpha,
            grid_points: p.grid_points,
            line_search_rollouts: p.line_search_rollouts,
            partitioned: p.partitioned,
            lqr_terminal: p.lqr_terminal,
            fallbacks: p.fallbacks,
            phase_ms: p.phase_ms,
            error: None,
        },
        Err(e) => CallLog {
            call,
            t,
            tf: f64::NAN,
            solve_ms: ms,
            wall_start_s: wall,
            status: None,
            iterations: 0,
            cost: f64::NAN,
            alpha: 0.0,
            grid_points: 0,
            line_search_rollouts: 0,
            partitioned: false,
            lqr_terminal: false,
            fallbacks: ocs_core::Fallbacks::default(),
            phase_ms: PhaseMs::default(),
            error: Some(e.clone()),
        },
    }
}

/// A call's result made safe for the controller: a plan with non-finite data is a failure.
fn checked(r: Result<Arc<Plan<24, 24>>, MpcError>, t: f64) -> Result<Arc<Plan<24, 24>>, MpcError> {
    match r {
        Ok(p) if !p.is_finite() => Err(MpcError::NonFinitePlan { t }),
        other => other,
    }
}

fn log_failure(c: &CallLog) {
    if let Some(e) = &c.error {
        eprintln!(
            "mpc call {} at t = {:.3} s failed ({}): {e}",
            c.call,
            c.t,
            e.kind()
        );
    }
}

/// How long and on which clock a closed-loop run goes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunOptions {
    /// The clock.
    pub clock: Clock,
    /// Duration from the plant's current time \[s\].
    pub duration: f64,
    /// CoM height of standing, for the [`fallen`] rule (the run stops when it fires) \[m\].
    pub standing_height: f64,
    /// Keep every plan in [`RunLog::plans`] (for the report's plots of the plans). `false`
    /// lets the MPC recycle the plans the controller is done with, so that its calls
    /// allocate nothing (a benchmark's setting: holding every plan makes each call fill a
    /// fresh one, ~5 % of a HyQ call in page faults).
    pub keep_plans: bool,
}

/// Runs the closed loop; the controller evaluates the plans' policies with `model`'s
/// inequalities and the rates and delay come from `settings`. `on_status` is called about
/// every 0.5 s of loop time with the log so far (for a live status line).
pub fn run(
    model: &Hyq,
    planner: &mut dyn Planner<24, 24>,
    plant: &mut dyn Plant<24, 24>,
    settings: &MpcSettings,
    options: &RunOptions,
    on_status: &mut dyn FnMut(&RunLog),
) -> RunLog {
    let mut log = match options.clock {
        Clock::Simulated => run_simulated(model, planner, plant, settings, options, on_status),
        Clock::RealTime => run_realtime(model, planner, plant, settings, options, on_status),
    };
    log.footholds = planner.footholds();
    log
}

struct Stepper {
    controller: Controller<Hyq, 24, 24>,
    dt: f64,
    standing_height: f64,
}

impl Stepper {
    /// One plant step under the controller; false when the run must stop.
    fn step(
        &mut self,
        plant: &mut dyn Plant<24, 24>,
        buffer: &PolicyBuffer<Plan<24, 24>>,
        log: &mut RunLog,
    ) -> bool {
        let t = plant.time();
        let x = *plant.state();
        self.controller.refresh(buffer);
        let y = plant.measure();
        let (commanded, planned_x, planned_u, plan_t0) = match self.controller.plan().cloned() {
            Some(plan) => {
                // A non-finite measurement must not reach the policy either: hold the plan's
                // own prediction instead.
                let y = if y.iter().all(|v| v.is_finite()) {
                    y
                } else {
                    plan.trajectory.state_at(t)
                };
                // The sample at `t` belongs to the step [t, t + dt): evaluate on the right side
                // of a switch that the step-count clock may place a rounding error before `t`.
                let tc = t + 1e-9 * (1.0 + t.abs());
                let u = self.controller.input(tc, &y).unwrap_or_else(SVector::zeros);
                (
                    u,
                    plan.trajectory.state_at(t),
                    plan.trajectory.input_at(t),
                    plan.t0,
                )
            }
            None => (
                SVector::zeros(),
                SVector::from_element(f64::NAN),
                SVector::from_element(f64::NAN),
                f64::NAN,
            ),
        };
        match plant.step(&commanded, self.dt) {
            Ok(rep) => {
                log.steps.push(StepLog {
                    t,
                    mode: rep.mode,
                    x,
                    commanded,
                    applied: rep.applied,
                    planned_x,
                    planned_u,
                    plan_t0,
                });
                if fallen(plant.state(), self.standing_height) {
                    log.fell = true;
                    return false;
                }
                true
            }
            Err(e) => {
                eprintln!("plant failed at t = {t:.3} s: {e}");
                log.plant_error = Some(e);
                log.fell = fallen(plant.state(), self.standing_height);
                false
            }
        }
    }
}

fn first_plan(
    planner: &mut dyn Planner<24, 24>,
    plant: &mut dyn Plant<24, 24>,
    buffer: &PolicyBuffer<Plan<24, 24>>,
    keep: bool,
    log: &mut RunLog,
) {
    let t = plant.time();
    let y = plant.measure();
    let clock = Instant::now();
    if !y.iter().all(|v| v.is_finite()) {
        log.rejected_measurements += 1;
        return;
    }
    let r = checked(planner.plan(t, &y), t);
    let c = call_log(0, t, 0.0, &r, clock.elapsed().as_secs_f64() * 1e3);
    log_failure(&c);
    log.calls.push(c);
    if let Ok(p) = r {
        buffer.publish(t, Arc::clone(&p));
        if keep {
            log.plans.push(p);
        }
    }
}

fn run_simulated(
    model: &Hyq,
    planner: &mut dyn Planner<24, 24>,
    plant: &mut dyn Plant<24, 24>,
    s: &MpcSettings,
    options: &RunOptions,
    on_status: &mut dyn FnMut(&RunLog),
) -> RunLog {
    let (duration, standing_height, keep) = (
        options.duration,
        options.standing_height,
        options.keep_plans,
    );
    let wall = Instant::now();
    let mut log = RunLog::default();
    let buffer = PolicyBuffer::new();
    let t0 = plant.time();
    first_plan(planner, plant, &buffer, keep, &mut log);
    let mut stepper = Stepper {
        controller: Controller::new(model.clone(), s.control_rate_hz),
        dt: s.sim_dt,
        standing_height,
    };
    let steps = (duration / s.sim_dt).round() as u64;
    let period = 1.0 / s.mpc_rate_hz;
    let mut calls = 1u64;
    let mut pending: VecDeque<(f64, Arc<Plan<24, 24>>)> = VecDeque::new();
    let mut next_status = 0.5;
    for k in 0..steps {
        let t = plant.time();
        // MPC calls on a fixed grid of simulated time (from the call count: no drift).
        if k > 0 && t + 1e-9 >= t0 + calls as f64 * period {
            let y = plant.measure();
            if y.iter().all(|v| v.is_finite()) {
                let clock = Instant::now();
                let r = checked(planner.plan(t, &y), t);
                let c = call_log(
                    calls,
                    t,
                    wall.elapsed().as_secs_f64(),
                    &r,
                    clock.elapsed().as_secs_f64() * 1e3,
                );
                log_failure(&c);
                log.calls.push(c);
                if let Ok(p) = r {
                    pending.push_back((t + s.delay_s, p));
                }
            } else {
                log.rejected_measurements += 1;
                eprintln!("measurement at t = {t:.3} s is not finite: rejected before the MPC");
            }
            calls += 1;
        }
        while pending.front().is_some_and(|(at, _)| *at <= t + 1e-9) {
            if let Some((at, p)) = pending.pop_front() {
                buffer.publish(at, Arc::clone(&p));
                if keep {
                    log.plans.push(p);
                }
            }
        }
        if !stepper.step(plant, &buffer, &mut log) {
            break;
        }
        if t - t0 >= next_status {
            next_status += 0.5;
            on_status(&log);
        }
    }
    log.wall_s = wall.elapsed().as_secs_f64();
    log
}

fn run_realtime(
    model: &Hyq,
    planner: &mut dyn Planner<24, 24>,
    plant: &mut dyn Plant<24, 24>,
    s: &MpcSettings,
    options: &RunOptions,
    on_status: &mut dyn FnMut(&RunLog),
) -> RunLog {
    let (duration, standing_height, keep) = (
        options.duration,
        options.standing_height,
        options.keep_plans,
    );
    let mut log = RunLog::default();
    let buffer = PolicyBuffer::new();
    first_plan(planner, plant, &buffer, keep, &mut log);
    let t0 = plant.time();
    let measurement: Mutex<Option<(f64, SVector<f64, 24>)>> = Mutex::new(None);
    let stop = AtomicBool::new(false);
    let (tx, rx) = mpsc::channel::<(CallLog, Option<Arc<Plan<24, 24>>>)>();
    let wall = Instant::now();
    let mut stepper = Stepper {
        controller: Controller::new(model.clone(), s.control_rate_hz),
        dt: s.sim_dt,
        standing_height,
    };
    let steps = (duration / s.sim_dt).round() as u64;
    std::thread::scope(|scope| {
        let (buffer, measurement, stop) = (&buffer, &measurement, &stop);
        scope.spawn(move || {
            let mut last_stamp = f64::NEG_INFINITY;
            let mut call = 1u64;
            while !stop.load(Ordering::Acquire) {
                let m = *measurement.lock().unwrap_or_else(|p| p.into_inner());
                let Some((t, y)) = m.filter(|(t, _)| *t > last_stamp) else {
                    std::thread::sleep(Duration::from_micros(200));
                    continue;
                };
                last_stamp = t;
                let start = wall.elapsed().as_secs_f64();
                let clock = Instant::now();
                let r = checked(planner.plan(t, &y), t);
                let c = call_log(call, t, start, &r, clock.elapsed().as_secs_f64() * 1e3);
                call += 1;
                let plan = r.ok();
                if let Some(p) = &plan {
                    // Published at the loop time it is ready: the true computation delay.
                    buffer.publish(t0 + wall.elapsed().as_secs_f64(), Arc::clone(p));
                }
                if tx.send((c, plan)).is_err() {
                    break;
                }
            }
        });
        let mut next_status = 0.5;
        for _ in 0..steps {
            let t = plant.time();
            // Pace the plant to the wall clock.
            let ahead = (t - t0) - wall.elapsed().as_secs_f64();
            if ahead > 0.0 {
                std::thread::sleep(Duration::from_secs_f64(ahead));
            }
            let y = plant.measure();
            if y.iter().all(|v| v.is_finite()) {
                *measurement.lock().unwrap_or_else(|p| p.into_inner()) = Some((t, y));
            } else {
                log.rejected_measurements += 1;
            }
            while let Ok((c, p)) = rx.try_recv() {
                log_failure(&c);
                log.calls.push(c);
                log.plans.extend(p.filter(|_| keep));
            }
            if !stepper.step(plant, buffer, &mut log) {
                break;
            }
            if t - t0 >= next_status {
                next_status += 0.5;
                on_status(&log);
            }
        }
        // The last step started at its own time; the run ends with its simulated end.
        let ahead = (plant.time() - t0) - wall.elapsed().as_secs_f64();
        if ahead > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(ahead));
        }
        stop.store(true, Ordering::Release);
    });
    while let Ok((c, p)) = rx.try_recv() {
        log.calls.push(c);
        log.plans.extend(p.filter(|_| keep));
    }
    log.wall_s = wall.elapsed().as_secs_f64();
    log
}
