//! The HyQ MPC in closed loop, deterministic simulated time: trot in place, a lateral push,
//! and the failure paths (NaN measurement, forced solver failure).

use ocs::models::legged::{Gait, Hyq, HyqSettings};
use ocs::mpc::{
    run, stand_then, summarize, Clock, HyqMpc, HyqPlant, HyqPlantSettings, MpcError, MpcSettings,
    Plan, Planner, Plant, PlantError, Push, RunLog, RunOptions, SolverKind, StepReport, Summary,
    Task,
};
use ocs::nalgebra::{SVector, Vector2};
use ocs::SolverError;
use std::sync::Arc;

/// Stand for 0.4 s, then trot (0.4 s phases), with the MPC's model settings (swing feet
/// track footholds, the stance load ramps: `HyqSettings::walking`).
fn model() -> Hyq {
    model_with(HyqSettings::walking())
}

fn model_with(settings: HyqSettings) -> Hyq {
    Hyq::with_settings(settings)
        .unwrap()
        .with_gait_schedule(stand_then(Gait::trot(), 0.0, 0.4))
}

/// Feet land like feet: every touch-down at most 0.05 m/s horizontally, within 0.02 m of its
/// planned foothold.
fn assert_feet_land(name: &str, s: &Summary, touchdowns: usize) {
    println!(
        "{name}: {} touch-downs, speed ≤ {:.3} m/s, foothold error ≤ {:.3} m",
        s.touchdowns, s.touchdown_speed_max_mps, s.foothold_error_max_m
    );
    assert!(
        s.touchdowns >= touchdowns,
        "{name}: {} touch-downs",
        s.touchdowns
    );
    assert!(
        s.touchdown_speed_max_mps <= 0.05,
        "{name}: touch-down at {} m/s",
        s.touchdown_speed_max_mps
    );
    assert!(
        s.foothold_error_max_m <= 0.02,
        "{name}: {} m from the foothold",
        s.foothold_error_max_m
    );
}

fn settings() -> MpcSettings {
    MpcSettings {
        threads: 1,
        ..MpcSettings::default()
    }
}

fn setup(task: Task, plant: HyqPlantSettings) -> (Hyq, HyqMpc, HyqPlant, MpcSettings) {
    let hyq = model();
    let x0 = hyq.standing_state();
    let s = settings();
    let mpc = HyqMpc::new(hyq.clone(), s.clone(), task, x0).unwrap();
    let plant = HyqPlant::new(hyq.clone(), plant, 0.0, x0);
    (hyq, mpc, plant, s)
}

fn report(name: &str, s: &Summary) {
    println!(
        "{name}: {:.2} s simulated in {:.1} s, {} calls ({} failed), solve p50 {:.1} ms p99 {:.1} ms, \
         |roll| ≤ {:.2}°, |pitch| ≤ {:.2}°, drift {:.3} m, height {:.3}–{:.3} m, final speed {:.3} m/s, \
         slip {:.1e} m, projection ≤ {:.2}, touchdown ≤ {:.2} m/s, fell {}",
        s.sim_time_s,
        s.wall_s,
        s.mpc_calls,
        s.mpc_failures,
        s.solve_ms_p50,
        s.solve_ms_p99,
        s.max_abs_roll_deg,
        s.max_abs_pitch_deg,
        s.com_xy_drift_m,
        s.base_height_min,
        s.base_height_max,
        s.com_speed_final_mps,
        s.stance_slip_max_m,
        s.projection_correction_max,
        s.touchdown_speed_max_mps,
        s.fell
    );
}

fn run_sim(
    planner: &mut dyn Planner<24, 24>,
    plant: &mut dyn Plant<24, 24>,
    hyq: &Hyq,
    s: &MpcSettings,
    duration: f64,
) -> RunLog {
    let h = hyq.standing_state()[5];
    let options = RunOptions {
        clock: Clock::Simulated,
        duration,
        standing_height: h,
        keep_plans: true,
    };
    run(hyq, planner, plant, s, &options, &mut |_| {})
}

/// Largest horizontal CoM speed over `[t0, t1]`.
fn max_speed(log: &RunLog, t0: f64, t1: f64) -> f64 {
    log.steps
        .iter()
        .filter(|st| st.t >= t0 && st.t <= t1)
        .map(|st| st.x.fixed_rows::<2>(9).norm())
        .fold(0.0, f64::max)
}

#[test]
fn trots_in_place_upright_without_drift() {
    let (hyq, mut mpc, mut plant, s) = setup(Task::TrotInPlace, HyqPlantSettings::default());
    let log = run_sim(&mut mpc, &mut plant, &hyq, &s, 3.6);
    let sum = summarize(
        &log,
        &hyq,
        Vector2::new(hyq.standing_state()[3], hyq.standing_state()[4]),
    );
    report("trot in place", &sum);
    assert!(!sum.fell);
    assert!(
        (sum.sim_time_s - 3.6).abs() < 0.01,
        "ran {} s",
        sum.sim_time_s
    );
    assert!(sum.max_abs_roll_deg < 5.0 && sum.max_abs_pitch_deg < 5.0);
    assert!(sum.com_xy_drift_m < 0.05, "drift {}", sum.com_xy_drift_m);
    assert_eq!(sum.mpc_failures, 0);
    assert!(
        sum.stance_slip_max_m < 1e-3,
        "stance feet slip {} m",
        sum.stance_slip_max_m
    );
    // 3.2 s of trotting: 8 phases of two touch-downs each (the last may fall past the end).
    assert_feet_land("trot in place", &sum, 14);
}

fn push_recovery(plant: HyqPlantSettings, name: &str) {
    let log = push_recovery_with(settings(), plant, name);
    // The warm calls search their step unless it is predicted to change the merit by less
    // than 1 % (`line_search_skip_below`): both happen, and the push is searched.
    let warm = &log.plans[1..];
    let searched = |p: &&Arc<Plan<24, 24>>| p.line_search_rollouts >= 1;
    let skipped = warm.iter().filter(|p| !searched(p)).count();
    println!("{name}: {skipped} of {} warm calls unsearched", warm.len());
    assert!(skipped > 0 && skipped < warm.len());
    assert!(warm.iter().all(|p| searched(&p) || p.alpha == 1.0));
    assert!(warm
        .iter()
        .any(|p| searched(&p) && p.t0 > 1.2 && p.t0 < 1.6));
}

fn push_recovery_with(s: MpcSettings, plant: HyqPlantSettings, name: &str) -> RunLog {
    let push = Push::lateral(150.0, 1.2, 0.2);
    let hyq = model();
    let x0 = hyq.standing_state();
    let mut mpc = HyqMpc::new(hyq.clone(), s.clone(), Task::TrotInPlace, x0).unwrap();
    let mut plant = HyqPlant::new(
        hyq.clone(),
        HyqPlantSettings {
            push: Some(push),
            ..plant
        },
        0.0,
        x0,
    );
    let end = push.start + push.duration + 3.0;
    let log = run_sim(&mut mpc, &mut plant, &hyq, &s, end + 0.2);
    let home = Vector2::new(hyq.standing_state()[3], hyq.standing_state()[4]);
    let sum = summarize(&log, &hyq, home);
    report(name, &sum);
    let before = max_speed(&log, 0.8, push.start);
    let peak = max_speed(&log, push.start, push.start + push.duration + 0.3);
    let after = max_speed(&log, end - 0.4, end + 0.2);
    println!("{name}: horizontal CoM speed ≤ {before:.3} m/s before, peak {peak:.3}, ≤ {after:.3} m/s 3 s after the push");
    assert!(!sum.fell, "fell");
    assert!(peak > 0.1, "the push did push ({peak} m/s)");
    assert!(after < 0.05, "still moving at {after} m/s");
    assert_eq!(sum.mpc_failures, 0);
    assert_feet_land(name, &sum, 18);
    log
}

#[test]
fn recovers_from_a_lateral_push() {
    push_recovery(HyqPlantSettings::default(), "push 150 N");
}

/// The real-time iteration without the line search (`MpcSettings::line_search = false`): full
/// steps, each checked only by the next call's rollout, recover as the searched ones do.
#[test]
fn recovers_from_a_lateral_push_with_unsearched_full_steps() {
    let s = MpcSettings {
        line_search: false,
        ..settings()
    };
    let log = push_recovery_with(s, HyqPlantSettings::default(), "push 150 N, no line search");
    // The first call searches (from the operating point), the warm ones take α = 1 unrolled.
    assert!(log.plans[0].line_search_rollouts >= 1);
    assert!(log.plans.len() > 200);
    assert!(log.plans[1..]
        .iter()
        .all(|p| p.line_search_rollouts == 0 && p.alpha == 1.0));
}

#[test]
fn recovers_from_a_push_with_mass_mismatch_and_noise() {
    push_recovery(
        HyqPlantSettings {
            mass_scale: 1.1,
            inertia_scale: 1.1,
            noise_sigma: 1e-3,
            seed: 42,
            ..HyqPlantSettings::default()
        },
        "push 150 N, +10 % mass and inertia, noise 1e-3",
    );
}

#[test]
fn a_one_iteration_fastslq_mpc_runs_partitioned_from_its_second_call_on() {
    let hyq = model();
    let x0 = hyq.standing_state();
    // The offline solver's time grid (0.01 s, 1e-7 / 1e-5), not the MPC's coarser default:
    // what is tested is the hand-over of the value function between calls, and on the
    // coarser grid the rollouts' noise floor (below) is higher. Measured: with the MPC's
    // defaults (0.02 s, 1e-5 / 1e-3) calls 10 and 11 fall back for it, on this grid none.
    let s = MpcSettings {
        solver: SolverKind::FastSlq,
        forward_max_step: 0.01,
        forward_abs_tol: 1e-7,
        forward_rel_tol: 1e-5,
        ..settings()
    };
    assert_eq!(s.iterations_per_call, 1);
    let mut mpc = HyqMpc::new(hyq.clone(), s.clone(), Task::TrotInPlace, x0).unwrap();
    let mut plant = HyqPlant::new(hyq.clone(), HyqPlantSettings::default(), 0.0, x0);
    let log = run_sim(&mut mpc, &mut plant, &hyq, &s, 1.0);
    assert!(!log.fell);
    assert_eq!(log.failures(), 0);
    let (mut partitioned, mut grown, mut redone) = (0, 0, 0);
    for w in log.calls.windows(2) {
        let (prev, c) = (&w[0], &w[1]);
        let f = c.fallbacks;
        // A partitioned direction whose line search finds no step is redone sequentially. At
        // most one call may, and may then take no step: these one-iteration calls sit at the
        // rollouts' noise floor. Measured (call 10 at 0.167 s, after the policy learned to
        // track its reference): every candidate, down to α = 1/1024, sits 2e-3 to 5e-3 above
        // m₀ = 11.510 against a predicted gain of 3e-3, on both directions; with the forward
        // tolerances 100× tighter no call falls back, but the MPC runs at half the rate
        // (22.4 → 10.7 Hz, `bench_mpc --iterations 200 --threads 1 --modes 2`).
        if f.partitioned_to_sequential {
            redone += 1;
            println!("call {} at {} s fell back to sequential", c.call, c.t);
            continue;
        }
        if (c.tf - prev.tf).abs() > 1e-9 {
            // The horizon grew by a mode: no previous value there, sequential, and logged so.
            assert!(
                !c.partitioned && f.no_previous_value,
                "call {}: {f:?}",
                c.call
            );
            grown += 1;
        } else {
            assert!(
                c.partitioned && !f.no_previous_value,
                "call {}: {f:?}",
                c.call
            );
            partitioned += 1;
        }
        assert!(c.alpha > 0.0, "call {} took no step", c.call);
    }
    println!("{partitioned} partitioned calls, {grown} with a grown horizon, {redone} redone");
    // 60 calls: the first (cold), one at each of the two appends (0.4 s, 0.8 s), the rest.
    assert_eq!(grown, 2);
    assert!(redone <= 1, "{redone} calls fell back to sequential");
    assert!(partitioned + redone >= 56, "{partitioned}");
    // The solver's default merit weight, every step searched, no slack: many calls take no
    // step and fall back for nothing (the step's constraint correction costs more than the
    // ISE it removes is worth at w = 100).
    let mut s100 = s.clone();
    s100.constraint_merit_weight = 100.0;
    s100.line_search_merit_slack = 0.0;
    s100.line_search_skip_below = 0.0;
    let mut mpc = HyqMpc::new(hyq.clone(), s100.clone(), Task::TrotInPlace, x0).unwrap();
    let mut plant = HyqPlant::new(hyq.clone(), HyqPlantSettings::default(), 0.0, x0);
    let log = run_sim(&mut mpc, &mut plant, &hyq, &s100, 1.0);
    let wasted = log
        .calls
        .iter()
        .skip(1)
        .filter(|c| c.fallbacks.partitioned_to_sequential && c.alpha == 0.0)
        .count();
    println!("merit weight 100: {wasted} calls fell back and took no step");
    assert!(wasted >= 5, "{wasted}");
}

/// A plant whose measurements are NaN in a time window.
struct NanSensor {
    inner: HyqPlant,
    window: (f64, f64),
}

impl Plant<24, 24> for NanSensor {
    fn time(&self) -> f64 {
        self.inner.time()
    }
    fn state(&self) -> &SVector<f64, 24> {
        self.inner.state()
    }
    fn measure(&mut self) -> SVector<f64, 24> {
        let t = self.time();
        let mut y = self.inner.measure();
        if t >= self.window.0 && t < self.window.1 {
            y[5] = f64::NAN;
        }
        y
    }
    fn step(&mut self, u: &SVector<f64, 24>, dt: f64) -> Result<StepReport<24>, PlantError> {
        self.inner.step(u, dt)
    }
}

/// A planner that fails on chosen calls: twice with a solver error, once with a NaN plan.
struct Faulty {
    inner: HyqMpc,
    call: u64,
}

impl Planner<24, 24> for Faulty {
    fn plan(&mut self, t: f64, x: &SVector<f64, 24>) -> Result<Arc<Plan<24, 24>>, MpcError> {
        let call = self.call;
        self.call += 1;
        match call {
            30 | 31 => Err(MpcError::Solver {
                t,
                source: SolverError::NonFiniteValueFunction {
                    t,
                    mode: ocs::Mode::default(),
                    largest_lq_entry: f64::NAN,
                },
            }),
            40 => {
                let mut p = (*self.inner.plan(t, x)?).clone();
                p.trajectory.states[3][0] = f64::NAN;
                Ok(Arc::new(p))
            }
            _ => self.inner.plan(t, x),
        }
    }
}

/// A planner that stops answering (every call fails) on `[from, to)`.
struct Outage {
    inner: HyqMpc,
    from: f64,
    to: f64,
}

impl Planner<24, 24> for Outage {
    fn plan(&mut self, t: f64, x: &SVector<f64, 24>) -> Result<Arc<Plan<24, 24>>, MpcError> {
        if t >= self.from && t < self.to {
            return Err(MpcError::Solver {
                t,
                source: SolverError::NonFiniteValueFunction {
                    t,
                    mode: ocs::Mode::default(),
                    largest_lq_entry: f64::NAN,
                },
            });
        }
        self.inner.plan(t, x)
    }
    fn footholds(&self) -> Vec<(usize, f64, [f64; 2])> {
        self.inner.footholds()
    }
}

/// Trot in place with no plan arriving on `[1.0, 2.3)` s, the LQR tail `tail_s` long; run to
/// 2.9 s (or the fall).
fn outage_run(tail_s: f64) -> (RunLog, Summary, f64, f64) {
    let (hyq, mut mpc, mut plant, mut s) = setup(Task::TrotInPlace, HyqPlantSettings::default());
    s.terminal.tail_s = tail_s;
    mpc.mpc.update_settings(s.clone()).unwrap();
    let mut planner = Outage {
        inner: mpc,
        from: 1.0,
        to: 2.3,
    };
    let log = run_sim(&mut planner, &mut plant, &hyq, &s, 2.9);
    let home = Vector2::new(hyq.standing_state()[3], hyq.standing_state()[4]);
    let sum = summarize(&log, &hyq, home);
    report(&format!("outage, tail {tail_s} s"), &sum);
    let (t0, tf) = log
        .calls
        .iter()
        .filter(|c| c.error.is_none() && c.t < 1.0)
        .map(|c| (c.t, c.tf))
        .next_back()
        .unwrap();
    (log, sum, t0, tf)
}

#[test]
fn the_lqr_tail_carries_the_robot_through_an_outage_longer_than_a_horizon() {
    // The last plan before the outage is from t ≈ 0.983 s with t_f = 2.0 s. No plan arrives
    // for 1.3 s, longer than the longest horizon (1.2 s): from 2.0 s to 2.3 s + delay the
    // controller runs on the LQR laws past t_f.
    let (log, sum, t0, tf) = outage_run(2.0);
    assert!((tf - 2.0).abs() < 1e-9, "t_f {tf}");
    let on_tail = log
        .steps
        .iter()
        .filter(|st| st.plan_t0 == t0 && st.t > tf)
        .count();
    println!("{on_tail} plant steps on the LQR tail");
    assert!(on_tail >= 300, "{on_tail} steps past t_f");
    let silent = log.calls.iter().filter(|c| c.t >= 1.0 && c.t < 2.3).count();
    assert!(silent >= 77, "{silent} calls in the outage");
    assert_eq!(log.failures_of("solver"), silent);
    assert!(!sum.fell);
    // The tail does not step: the diagonal stance tips (about 8° of pitch) until the MPC is
    // back, which then levels the base again.
    assert!(sum.max_abs_roll_deg < 10.0 && sum.max_abs_pitch_deg < 10.0);
    let end = log.steps.last().unwrap();
    assert!(end.t > 2.85, "ran to {} s", end.t);
    assert!(end.x[1].abs().to_degrees() < 2.0 && end.x[2].abs().to_degrees() < 2.0);
    // Without the tail the last plan's final input is held into the next mode: it falls.
    let (_, held, _, _) = outage_run(0.0);
    assert!(held.fell, "holding the last input past t_f did not fall");
}

#[test]
fn bad_measurements_and_failed_calls_keep_the_last_plan() {
    let (hyq, mpc, plant, s) = setup(Task::TrotInPlace, HyqPlantSettings::default());
    let mut plant = NanSensor {
        inner: plant,
        window: (0.3, 0.32),
    };
    let mut planner = Faulty {
        inner: mpc,
        call: 0,
    };
    let log = run_sim(&mut planner, &mut plant, &hyq, &s, 1.0);
    let sum = summarize(
        &log,
        &hyq,
        Vector2::new(hyq.standing_state()[3], hyq.standing_state()[4]),
    );
    report("faults", &sum);
    assert!(!sum.fell);
    assert!(
        (sum.sim_time_s - 1.0).abs() < 0.01,
        "the run went on to the end"
    );
    // One MPC call fell in the NaN window (at 0.3 s, 60 Hz) and was rejected before the solver.
    assert!(
        log.rejected_measurements >= 1,
        "{}",
        log.rejected_measurements
    );
    assert_eq!(log.failures_of("solver"), 2);
    assert_eq!(log.failures_of("non_finite_plan"), 1);
    assert_eq!(sum.mpc_failures, 3);
    // While calls failed, the controller kept the plan of the last good call.
    let failed: Vec<_> = log.calls.iter().filter(|c| c.error.is_some()).collect();
    for c in failed {
        let good = log
            .calls
            .iter()
            .filter(|g| g.error.is_none() && g.t < c.t)
            .map(|g| g.t)
            .fold(f64::NEG_INFINITY, f64::max);
        let used = log
            .steps
            .iter()
            .find(|st| st.t >= c.t + s.delay_s + 2e-3)
            .unwrap()
            .plan_t0;
        assert_eq!(
            used, good,
            "after the failed call at {} s the controller uses the plan from {used} s",
            c.t
        );
    }
    // No NaN reached the plant.
    assert!(log
        .steps
        .iter()
        .all(|st| st.applied.iter().all(|v| v.is_finite())));
}

#[test]
fn simulated_runs_are_bit_reproducible() {
    let noisy = HyqPlantSettings {
        noise_sigma: 1e-3,
        seed: 7,
        ..HyqPlantSettings::default()
    };
    let mut finals = Vec::new();
    for _ in 0..2 {
        let (hyq, mut mpc, mut plant, s) = setup(Task::TrotInPlace, noisy.clone());
        let log = run_sim(&mut mpc, &mut plant, &hyq, &s, 0.5);
        finals.push((*plant.state(), log.calls.len()));
    }
    assert_eq!(finals[0].1, finals[1].1);
    assert!(
        finals[0]
            .0
            .iter()
            .zip(finals[1].0.iter())
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "two runs differ"
    );
}

#[test]
fn the_real_time_loop_runs_the_mpc_in_its_own_thread() {
    let (hyq, mut mpc, mut plant, s) = setup(Task::TrotInPlace, HyqPlantSettings::default());
    let options = RunOptions {
        clock: Clock::RealTime,
        duration: 0.8,
        standing_height: hyq.standing_state()[5],
        keep_plans: true,
    };
    let log = run(&hyq, &mut mpc, &mut plant, &s, &options, &mut |_| {});
    let sum = summarize(
        &log,
        &hyq,
        Vector2::new(hyq.standing_state()[3], hyq.standing_state()[4]),
    );
    report("real time", &sum);
    assert!(!sum.fell);
    assert!(log.calls.len() >= 2, "{} calls", log.calls.len());
    assert!(log.plans.len() >= 2);
    // Paced to the wall clock: 0.8 s of simulation took at least 0.8 s.
    assert!(log.wall_s >= 0.8, "{} s", log.wall_s);
    assert_eq!(sum.mpc_failures, 0);
}

#[test]
fn goes_to_a_goal_forward_and_sideways() {
    let task = Task::go_to(1.0, 0.5, 0.8);
    let (hyq, mut mpc, mut plant, s) = setup(task, HyqPlantSettings::default());
    let goal = mpc.target_xy();
    let log = run_sim(&mut mpc, &mut plant, &hyq, &s, 6.0);
    let sum = summarize(&log, &hyq, goal);
    report("go-to (1, 0.5) m", &sum);
    println!("goal error {:.3} m", sum.goal_error_m);
    assert!(!sum.fell);
    assert!(
        sum.goal_error_m < 0.05,
        "{} m from the goal",
        sum.goal_error_m
    );
    assert!(sum.max_abs_roll_deg < 10.0 && sum.max_abs_pitch_deg < 10.0);
    assert_eq!(sum.mpc_failures, 0);
    assert_feet_land("go-to", &sum, 24);
}

/// Largest jump of a leg's applied normal force between consecutive steps in `[t0, t1]`.
fn load_jump(log: &RunLog, leg: usize, t0: f64, t1: f64) -> f64 {
    log.steps
        .windows(2)
        .filter(|w| w[0].t >= t0 && w[1].t <= t1)
        .map(|w| (w[1].applied[3 * leg + 2] - w[0].applied[3 * leg + 2]).abs())
        .fold(0.0, f64::max)
}

#[test]
fn trotting_starts_from_standing_without_a_load_jump() {
    let weight = Hyq::default().mass() * 9.81;
    let mut jumps = Vec::new();
    for ramp in [0.0, 0.3] {
        let hyq = model_with(HyqSettings {
            stance_load_ramp: ramp,
            ..HyqSettings::walking()
        });
        let x0 = hyq.standing_state();
        let s = settings();
        let mut mpc = HyqMpc::new(hyq.clone(), s.clone(), Task::TrotInPlace, x0).unwrap();
        let mut plant = HyqPlant::new(hyq.clone(), HyqPlantSettings::default(), 0.0, x0);
        let log = run_sim(&mut mpc, &mut plant, &hyq, &s, 0.7);
        assert!(!log.fell);
        // LF (leg 0) stays in stance at 0.4 s, RF (leg 1) lifts off: around the lift-off.
        let lf = load_jump(&log, 0, 0.3, 0.5) / weight;
        let rf = load_jump(&log, 1, 0.3, 0.5) / weight;
        println!("load ramp {ramp} s: largest one-step load change LF {lf:.3} M g, RF {rf:.3} M g");
        jumps.push(lf.max(rf));
    }
    assert!(
        jumps[0] > 0.15,
        "without the ramp the load jumps ({})",
        jumps[0]
    );
    // The criterion is a jump of a quarter of the weight (0.25 M g). With swing-foot
    // tracking the plan still leaves 40-50 N (0.05-0.06 M g) on the
    // lifting RF at the switch, and LF takes it at once; a 0.4 s ramp leaves the same, so it
    // is not the ramp's shape. Bound: 0.1 M g, under half of the criterion.
    assert!(
        jumps[1] < 0.1,
        "with the ramp no leg's load jumps ({} M g)",
        jumps[1]
    );
}
