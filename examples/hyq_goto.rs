//! HyQ's go-to task (section IV-A): trot to a commanded displacement under the
//! real-time-iteration MPC, in closed loop with the contact-consistent simulator.
//!
//! `cargo run --release --example hyq_goto -- [--x M] [--y M] [--stride M] [--start S]
//! [--duration S] [--realtime] [--threads N] [--no-footholds] [--load-ramp S] [--config FILE] [--out DIR]`
//!
//! The robot stands for 0.4 s, then trots; at `--start` (default 0.8 s) the goal starts moving
//! to `(x, y)` (default 1 m forward) over `⌈|d| / stride⌉` gait cycles (stride 0.35 m, as in
//! the paper), and the robot trots in place at the goal. Simulated clock by default. Prints a
//! status line and a summary; writes CSV logs, SVG plots (the overhead path with the MPC's
//! plans is the paper's Fig. 5) and `summary.json` into `--out` (default `out/hyq_goto`);
//! `goal_error_m` is the final horizontal CoM distance from the goal, "fell" as in `hyq_trot`.

use clap::Parser;
use ocs::models::legged::Hyq;
use ocs::mpc::{
    run, stand_then, summarize, write_report, Clock, HyqMpc, HyqPlant, HyqPlantSettings, MpcConfig,
    RunLog, RunOptions, Task,
};
use std::error::Error;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(about = "HyQ goes to a goal by trotting, under the real-time-iteration MPC")]
struct Args {
    /// Commanded displacement forward [m].
    #[arg(long, default_value_t = 1.0)]
    x: f64,
    /// Commanded displacement to the left [m].
    #[arg(long, default_value_t = 0.0)]
    y: f64,
    /// Average stride length [m] (sets the number of steps).
    #[arg(long, default_value_t = 0.35)]
    stride: f64,
    /// When the command arrives [s].
    #[arg(long, default_value_t = 0.8)]
    start: f64,
    /// Simulated duration [s].
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Wall clock, the MPC in its own thread (default: simulated clock).
    #[arg(long)]
    realtime: bool,
    /// Solver threads (0 = all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// No swing-foot tracking (the paper's model: only the swing feet's normal speed is
    /// constrained, they may land sliding). By default swing feet track footholds from
    /// Raibert's heuristic and land on them without horizontal speed
    /// (`model.swing_foothold_tracking`).
    #[arg(long)]
    no_footholds: bool,
    /// Seconds over which the standing phase moves the load off the feet that lift first
    /// (sets `model.stance_load_ramp`, default 0.3; 0 = the paper's cost, the load jumps at
    /// lift-off).
    #[arg(long)]
    load_ramp: Option<f64>,
    /// MPC, model and gait settings (TOML with [mpc], [model], [gait], e.g.
    /// `ocs-mpc/data/hyq_mpc.toml`); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output directory.
    #[arg(long, default_value = "out/hyq_goto")]
    out: PathBuf,
}

/// One status line from the log so far.
fn status(log: &RunLog) {
    let Some(st) = log.steps.last() else { return };
    let recent: Vec<_> = log.calls.iter().rev().take(30).collect();
    let ms = recent.iter().map(|c| c.solve_ms).sum::<f64>() / recent.len().max(1) as f64;
    let span = match (recent.last(), recent.first()) {
        (Some(a), Some(b)) if b.wall_start_s > a.wall_start_s => {
            (recent.len() - 1) as f64 / (b.wall_start_s - a.wall_start_s)
        }
        _ => f64::NAN,
    };
    ocs::outln!(
        "t {:5.2} s | MPC {:5.1} calls/s wall, solve {:5.1} ms | roll {:+5.2}° pitch {:+5.2}° z {:.3} m | failures {}",
        st.t,
        span,
        ms,
        st.x[2].to_degrees(),
        st.x[1].to_degrees(),
        st.x[5],
        log.failures()
    );
}

fn main() -> Result<(), Box<dyn Error>> {
    let args = Args::parse();
    let mut cfg = match &args.config {
        Some(p) => MpcConfig::from_toml_file(p)?,
        None => MpcConfig::default(),
    };
    if let Some(t) = args.threads {
        cfg.mpc.threads = t;
    }
    if args.no_footholds {
        cfg.model.swing_foothold_tracking = false;
    }
    if let Some(r) = args.load_ramp {
        cfg.model.stance_load_ramp = r;
    }
    cfg.validate()?;
    let hyq = Hyq::with_settings(cfg.model.clone())?.with_gait_schedule(stand_then(
        cfg.gait.clone(),
        0.0,
        0.4,
    ));
    let x0 = hyq.standing_state();
    let task = Task::GoTo {
        displacement: [args.x, args.y],
        start: args.start,
        stride: args.stride,
    };
    let mut planner = HyqMpc::new(hyq.clone(), cfg.mpc.clone(), task, x0)?;
    let goal = planner.target_xy();
    let mut plant = HyqPlant::new(hyq.clone(), HyqPlantSettings::default(), 0.0, x0);
    let clock = if args.realtime {
        Clock::RealTime
    } else {
        Clock::Simulated
    };
    ocs::outln!(
        "HyQ ({:.1} kg) goes to ({:+.2}, {:+.2}) m from {:.1} s in {:.0} strides, {:.1} s: {:?}, {} modes ahead, {} iteration(s) per call, {} thread(s), {}",
        hyq.mass(),
        args.x,
        args.y,
        args.start,
        (args.x.hypot(args.y) / args.stride).ceil(),
        args.duration,
        cfg.mpc.solver,
        cfg.mpc.modes_ahead,
        cfg.mpc.iterations_per_call,
        cfg.mpc.threads,
        match clock {
            Clock::Simulated => format!(
                "simulated clock (MPC {:.0} Hz, delay {:.0} ms)",
                cfg.mpc.mpc_rate_hz,
                cfg.mpc.delay_s * 1e3
            ),
            Clock::RealTime => "real time".to_string(),
        }
    );
    let options = RunOptions {
        clock,
        duration: args.duration,
        standing_height: x0[5],
        keep_plans: true,
    };
    let log = run(
        &hyq,
        &mut planner,
        &mut plant,
        &cfg.mpc,
        &options,
        &mut status,
    );
    let summary = summarize(&log, &hyq, goal);
    ocs::outln!(
        "summary: {:.2} s in {:.1} s wall, {} MPC calls ({} failed, {} deadline misses, {} measurements rejected)\n\
         \x20 MPC {:.1} ± {:.1} Hz, solve p50 {:.1} ms p99 {:.1} ms\n\
         \x20 goal error {:.3} m, |roll| ≤ {:.2}°, |pitch| ≤ {:.2}°, CoM height {:.3}–{:.3} m, travel {:.3} m, final speed {:.3} m/s\n\
         \x20 stance slip ≤ {:.1e} m, projection change ≤ {:.1} N / {:.2} rad/s, touch-down speed ≤ {:.2} m/s, \
         foothold error ≤ {:.3} m, fell: {}",
        summary.sim_time_s,
        summary.wall_s,
        summary.mpc_calls,
        summary.mpc_failures,
        summary.deadline_misses,
        summary.rejected_measurements,
        summary.mpc_hz_mean,
        summary.mpc_hz_std,
        summary.solve_ms_p50,
        summary.solve_ms_p99,
        summary.goal_error_m,
        summary.max_abs_roll_deg,
        summary.max_abs_pitch_deg,
        summary.base_height_min,
        summary.base_height_max,
        summary.com_xy_drift_m,
        summary.com_speed_final_mps,
        summary.stance_slip_max_m,
        summary.projection_force_correction_max_n,
        summary.projection_joint_velocity_correction_max_radps,
        summary.touchdown_speed_max_mps,
        summary.foothold_error_max_m,
        summary.fell
    );
    write_report(&args.out, &log, &hyq, &summary, None)?;
    ocs::outln!(
        "wrote {} (open {} in a browser to watch the run)",
        args.out.display(),
        args.out.join("replay.html").display()
    );
    Ok(())
}
