//! HyQ trots in place under the real-time-iteration MPC (Algorithm 2), in closed loop with the
//! contact-consistent simulator, optionally pushed sideways.
//!
//! `cargo run --release --example hyq_trot -- [--duration S] [--push N,START,DUR]
//! [--mass-scale K] [--noise SIGMA] [--realtime] [--solver slq|fastslq] [--threads N]
//! [--modes-ahead N] [--no-footholds] [--load-ramp S] [--config FILE] [--out DIR]`
//!
//! The robot stands for 0.4 s (four feet), then trots with 0.4 s phases. By default the clock
//! is simulated (MPC at 60 Hz of simulated time with a 15 ms modelled delay, reproducible);
//! `--realtime` runs the MPC in its own thread on the wall clock. Prints a status line every
//! 0.5 s and a summary; writes CSV logs, SVG plots and `summary.json` into `--out` (default
//! `out/hyq_trot`), see `ocs_mpc::report`. "fell" in the summary: the state became
//! non-finite, |roll| or |pitch| exceeded 30°, or the CoM dropped below 60 % of its standing
//! height (`ocs_mpc::fallen`); the run stops there.

use clap::{Parser, ValueEnum};
use ocs::models::legged::Hyq;
use ocs::mpc::{
    run, stand_then, summarize, write_report, Clock, HyqMpc, HyqPlant, HyqPlantSettings, MpcConfig,
    Push, RunLog, RunOptions, SolverKind, Task,
};
use ocs::nalgebra::Vector2;
use std::error::Error;
use std::path::PathBuf;

#[derive(Copy, Clone, Debug, ValueEnum)]
enum Solver {
    /// Sequential backward pass.
    Slq,
    /// Partitioned backward pass.
    Fastslq,
}

#[derive(Parser, Debug)]
#[command(about = "HyQ trotting in place under the real-time-iteration MPC")]
struct Args {
    /// Simulated duration [s].
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// A lateral (+y) push: force [N], start [s], duration [s].
    #[arg(long, value_parser = parse_push)]
    push: Option<Push>,
    /// True mass and inertia over the model's.
    #[arg(long, default_value_t = 1.0)]
    mass_scale: f64,
    /// Measurement noise (standard deviation on every state component).
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
    /// Noise seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Wall clock, the MPC in its own thread (default: simulated clock).
    #[arg(long)]
    realtime: bool,
    /// Solver.
    #[arg(long, value_enum)]
    solver: Option<Solver>,
    /// Solver threads (0 = all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Complete modes in the horizon after the current one.
    #[arg(long)]
    modes_ahead: Option<usize>,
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
    #[arg(long, default_value = "out/hyq_trot")]
    out: PathBuf,
}

fn parse_push(s: &str) -> Result<Push, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>().map_err(|e| format!("{p}: {e}")))
        .collect::<Result<_, _>>()?;
    match v[..] {
        [n, start, dur] if dur > 0.0 => Ok(Push::lateral(n, start, dur)),
        _ => Err("expected N,START,DUR with DUR > 0".into()),
    }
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
    if let Some(s) = args.solver {
        cfg.mpc.solver = match s {
            Solver::Slq => SolverKind::Slq,
            Solver::Fastslq => SolverKind::FastSlq,
        };
    }
    if let Some(t) = args.threads {
        cfg.mpc.threads = t;
    }
    if let Some(n) = args.modes_ahead {
        cfg.mpc.modes_ahead = n;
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
    let plant_settings = HyqPlantSettings {
        mass_scale: args.mass_scale,
        inertia_scale: args.mass_scale,
        push: args.push,
        noise_sigma: args.noise,
        seed: args.seed,
        ..HyqPlantSettings::default()
    };
    let mut planner = HyqMpc::new(hyq.clone(), cfg.mpc.clone(), Task::TrotInPlace, x0)?;
    let mut plant = HyqPlant::new(hyq.clone(), plant_settings, 0.0, x0);
    let clock = if args.realtime {
        Clock::RealTime
    } else {
        Clock::Simulated
    };
    ocs::outln!(
        "HyQ ({:.1} kg) trots in place for {:.1} s: {:?}, {} modes ahead, {} iteration(s) per call, {} thread(s), {}{}",
        hyq.mass(),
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
        },
        args.push.map_or(String::new(), |p| format!(
            ", push {:.0} N at {:.2} s for {:.2} s",
            p.magnitude, p.start, p.duration
        ))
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
    let summary = summarize(&log, &hyq, Vector2::new(x0[3], x0[4]));
    ocs::outln!(
        "summary: {:.2} s in {:.1} s wall, {} MPC calls ({} failed, {} deadline misses, {} measurements rejected)\n\
         \x20 MPC {:.1} ± {:.1} Hz, solve p50 {:.1} ms p99 {:.1} ms\n\
         \x20 |roll| ≤ {:.2}°, |pitch| ≤ {:.2}°, CoM height {:.3}–{:.3} m, drift {:.3} m, final speed {:.3} m/s\n\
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
    write_report(&args.out, &log, &hyq, &summary, args.push)?;
    ocs::outln!(
        "wrote {} (open {} in a browser to watch the run)",
        args.out.display(),
        args.out.join("replay.html").display()
    );
    Ok(())
}
