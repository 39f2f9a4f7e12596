//! The HyQ MPC in closed loop, deterministic simulated time: trot in place, a lateral push,
//! and the failure paths (NaN measurement, forced solver failure).

use ocs::models::legged::{Gait, Hyq};
use ocs::mpc::{
    run, stand_then, summarize, Clock, HyqMpc, HyqPlant, HyqPlantSettings, MpcError, MpcSettings,
    Plan, Planner, Plant, PlantError, Push, RunLog, RunOptions, StepReport, Summary, Task,
};
use ocs::nalgebra::{SVector, Vector2};
use ocs::SolverError;
use std::sync::Arc;

/// Stand for 0.4 s, then trot (0.4 s phases).
fn model() -> Hyq {
    Hyq::default().with_gait_schedule(stand_then(Gait::trot(), 0.0, 0.4))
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
}

fn push_recovery(plant: HyqPlantSettings, name: &str) {
    let push = Push::lateral(150.0, 1.2, 0.2);
    let (hyq, mut mpc, mut plant, s) = setup(
        Task::TrotInPlace,
        HyqPlantSettings {
            push: Some(push),
            ..plant
        },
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
}

#[test]
fn recovers_from_a_lateral_push() {
    push_recovery(HyqPlantSettings::default(), "push 150 N");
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
}

#[test]
fn tracked_swing_feet_land_still_on_their_footholds() {
    let hyq = Hyq::with_settings(ocs::models::legged::HyqSettings {
        swing_foothold_tracking: true,
        ..Default::default()
    })
    .unwrap()
    .with_gait_schedule(stand_then(Gait::trot(), 0.0, 0.4));
    let x0 = hyq.standing_state();
    let s = settings();
    let mut mpc = HyqMpc::new(hyq.clone(), s.clone(), Task::TrotInPlace, x0).unwrap();
    let mut plant = HyqPlant::new(hyq.clone(), HyqPlantSettings::default(), 0.0, x0);
    let log = run_sim(&mut mpc, &mut plant, &hyq, &s, 3.6);
    let sum = summarize(&log, &hyq, Vector2::new(x0[3], x0[4]));
    report("footholds", &sum);
    println!(
        "{} touch-downs: speed ≤ {:.3} m/s, foothold error ≤ {:.3} m",
        sum.touchdowns, sum.touchdown_speed_max_mps, sum.foothold_error_max_m
    );
    assert!(!sum.fell);
    assert!(sum.touchdowns >= 12, "{} touch-downs", sum.touchdowns);
    assert!(sum.max_abs_roll_deg < 5.0 && sum.max_abs_pitch_deg < 5.0);
    assert!(sum.com_xy_drift_m < 0.05, "drift {}", sum.com_xy_drift_m);
    assert!(
        sum.touchdown_speed_max_mps <= 0.05,
        "{}",
        sum.touchdown_speed_max_mps
    );
    assert!(
        sum.foothold_error_max_m <= 0.02,
        "{}",
        sum.foothold_error_max_m
    );
    assert_eq!(sum.mpc_failures, 0);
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
        let hyq = Hyq::with_settings(ocs::models::legged::HyqSettings {
            stance_load_ramp: ramp,
            ..Default::default()
        })
        .unwrap()
        .with_gait_schedule(stand_then(Gait::trot(), 0.0, 0.4));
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
    assert!(
        jumps[1] < 0.05,
        "with the ramp no leg's load jumps ({} M g)",
        jumps[1]
    );
}
