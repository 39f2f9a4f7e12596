//! The paper's Table I and Fig. 8 (section IV-B) in closed loop: the HyQ trot-in-place MPC,
//! timed per call, for each modes-ahead × thread count.
//!
//! `cargo run --release --example bench_mpc -- [--iterations N] [--threads 1,2,4]
//! [--modes 2,4] [--solver slq|fastslq] [--form adaptive|discrete] [--max-rollouts K]
//! [--config FILE] [--out DIR]` (without `--solver`: SLQ on 1 thread, FastSLQ on more)
//!
//! Each configuration runs the closed loop of `hyq_trot` (standing 0.4 s, then trotting in
//! place) on the deterministic simulated clock, so every configuration sees the same sequence
//! of measurement times; `N` MPC calls (default 1500, as the paper) after the first, which
//! starts cold from the operating point with more iterations and is left out of the figures.
//! One thread runs SLQ, more run FastSLQ (as in the paper). The other MPC settings are the
//! defaults (`ocs-mpc/data/hyq_mpc.toml`) or `--config`'s; `--form` and `--max-rollouts` set
//! the solver's backward-pass form and line-search cap (`MpcSettings::backward_form`,
//! `MpcSettings::line_search_max_rollouts`, issue 10's two speed options).
//!
//! Printed:
//! - **Table I**: MPC frequency (`1000 / solve_ms` per call, mean ± std), rows = modes ahead,
//!   columns = threads, with the paper's figures (Intel i7-4790, 3.6 GHz) and our ratio;
//! - **Fig. 8**: mean time per call of forward pass, LQ approximation, backward pass and line
//!   search, for SLQ on 1 thread and FastSLQ on the most threads, also as
//!   `DIR/phases.svg`;
//! - each run's health (fell, roll/pitch range, MPC failures), so that a fast but broken
//!   configuration cannot win.
//!
//! The header names the CPU and its cores; thread counts above the core count still run and
//! are marked oversubscribed. `DIR/bench_mpc.json` (default `out/bench_mpc`) holds one object
//! per configuration.

use clap::{Parser, ValueEnum};
use ocs::models::legged::Hyq;
use ocs::mpc::{
    run, stand_then, summarize, CallLog, Clock, HyqMpc, HyqPlant, HyqPlantSettings, MpcConfig,
    RunOptions, SolverKind, Task,
};
use ocs::nalgebra::Vector2;
use ocs::plot::{bar_chart, BarGroup};
use ocs::slq::BackwardForm;
use serde::Serialize;
use std::error::Error;
use std::path::PathBuf;

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum Form {
    /// The Riccati-like equations by the adaptive integrator (the offline solver's default).
    Adaptive,
    /// One stiff-stable discrete step per grid segment (the MPC's default).
    Discrete,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum Solver {
    /// The sequential backward pass on every thread count (the LQ model still in parallel).
    Slq,
    /// The partitioned backward pass on every thread count.
    Fastslq,
}

#[derive(Parser, Debug)]
#[command(about = "Table I and Fig. 8 of the paper: the HyQ MPC's rate in closed loop")]
struct Args {
    /// MPC calls timed per configuration (after the cold first call).
    #[arg(long, default_value_t = 1500)]
    iterations: usize,
    /// Solver threads (1: SLQ; more: FastSLQ).
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    threads: Vec<usize>,
    /// Complete modes in the horizon after the current one.
    #[arg(long, value_delimiter = ',', default_value = "2,4")]
    modes: Vec<usize>,
    /// Solver on every thread count (default: the paper's Table I, SLQ on 1 thread and
    /// FastSLQ on more).
    #[arg(long, value_enum)]
    solver: Option<Solver>,
    /// Backward-pass form (default: the configuration's).
    #[arg(long, value_enum)]
    form: Option<Form>,
    /// Line-search rollouts per iteration at most (0 = no cap; default: the configuration's).
    #[arg(long)]
    max_rollouts: Option<usize>,
    /// MPC, model and gait settings (TOML with [mpc], [model], [gait]).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output directory.
    #[arg(long, default_value = "out/bench_mpc")]
    out: PathBuf,
}

/// The paper's Table I [Hz] (Intel i7-4790, 3.6 GHz): modes ahead → (threads, Hz).
const PAPER: [(usize, [(usize, f64); 3]); 2] = [
    (2, [(1, 31.9), (2, 40.4), (4, 61.7)]),
    (4, [(1, 17.5), (2, 25.2), (4, 32.3)]),
];

fn paper_hz(modes: usize, threads: usize) -> Option<f64> {
    PAPER
        .iter()
        .find(|(m, _)| *m == modes)
        .and_then(|(_, row)| row.iter().find(|(t, _)| *t == threads))
        .map(|&(_, hz)| hz)
}

/// Time by phase [ms], mean per call.
#[derive(Clone, Copy, Debug, Default, Serialize)]
struct Phases {
    forward: f64,
    lq: f64,
    backward: f64,
    line_search: f64,
}

/// One configuration's result, as written to the JSON file.
#[derive(Clone, Debug, Serialize)]
struct Row {
    modes_ahead: usize,
    threads: usize,
    solver: &'static str,
    oversubscribed: bool,
    calls: usize,
    hz_mean: f64,
    hz_std: f64,
    solve_ms_p50: f64,
    solve_ms_p99: f64,
    phase_ms: Phases,
    /// Calls whose last iteration ran the partitioned backward pass.
    partitioned_calls: usize,
    /// Mean grid points of a call's nominal (the size of its LQ and backward passes).
    grid_points_mean: f64,
    /// Mean line-search rollouts per call.
    rollouts_mean: f64,
    /// Calls that took the full step α = 1, and calls that took no step.
    full_steps: usize,
    no_steps: usize,
    fell: bool,
    max_abs_roll_deg: f64,
    max_abs_pitch_deg: f64,
    mpc_failures: usize,
    paper_hz: Option<f64>,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn machine() -> (String, usize) {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    (cpu, cores)
}

fn measure(
    base: &MpcConfig,
    modes: usize,
    threads: usize,
    iterations: usize,
    cores: usize,
    solver: Option<Solver>,
) -> Result<Row, Box<dyn Error>> {
    let mut cfg = base.clone();
    cfg.mpc.modes_ahead = modes;
    cfg.mpc.threads = threads;
    cfg.mpc.solver = match solver {
        Some(Solver::Slq) => SolverKind::Slq,
        Some(Solver::Fastslq) => SolverKind::FastSlq,
        None if threads == 1 => SolverKind::Slq,
        None => SolverKind::FastSlq,
    };
    cfg.validate()?;
    let hyq = Hyq::with_settings(cfg.model.clone())?.with_gait_schedule(stand_then(
        cfg.gait.clone(),
        0.0,
        0.4,
    ));
    let x0 = hyq.standing_state();
    let mut planner = HyqMpc::new(hyq.clone(), cfg.mpc.clone(), Task::TrotInPlace, x0)?;
    let mut plant = HyqPlant::new(hyq.clone(), HyqPlantSettings::default(), 0.0, x0);
    // Calls happen at the simulated MPC rate: N + 1 calls take (N + 1) / rate seconds.
    let duration = (iterations as f64 + 1.0) / cfg.mpc.mpc_rate_hz;
    let options = RunOptions {
        clock: Clock::Simulated,
        duration,
        standing_height: x0[5],
        keep_plans: false,
    };
    let log = run(
        &hyq,
        &mut planner,
        &mut plant,
        &cfg.mpc,
        &options,
        &mut |_| {},
    );
    let summary = summarize(&log, &hyq, Vector2::new(x0[3], x0[4]));
    let timed: Vec<&CallLog> = log
        .calls
        .iter()
        .skip(1)
        .filter(|c| c.error.is_none())
        .collect();
    let n = timed.len().max(1) as f64;
    let hz: Vec<f64> = timed.iter().map(|c| 1e3 / c.solve_ms).collect();
    let hz_mean = hz.iter().sum::<f64>() / n;
    let hz_std = (hz.iter().map(|h| (h - hz_mean).powi(2)).sum::<f64>() / n).sqrt();
    let mut ms: Vec<f64> = timed.iter().map(|c| c.solve_ms).collect();
    ms.sort_by(f64::total_cmp);
    let mut phases = Phases::default();
    for c in &timed {
        phases.forward += c.phase_ms.forward / n;
        phases.lq += c.phase_ms.lq / n;
        phases.backward += c.phase_ms.backward / n;
        phases.line_search += c.phase_ms.line_search / n;
    }
    Ok(Row {
        modes_ahead: modes,
        threads,
        solver: if threads == 1 { "SLQ" } else { "FastSLQ" },
        oversubscribed: threads > cores,
        calls: timed.len(),
        hz_mean,
        hz_std,
        solve_ms_p50: percentile(&ms, 0.5),
        solve_ms_p99: percentile(&ms, 0.99),
        phase_ms: phases,
        partitioned_calls: timed.iter().filter(|c| c.partitioned).count(),
        grid_points_mean: timed.iter().map(|c| c.grid_points as f64).sum::<f64>() / n,
        rollouts_mean: timed
            .iter()
            .map(|c| c.line_search_rollouts as f64)
            .sum::<f64>()
            / n,
        full_steps: timed.iter().filter(|c| c.alpha == 1.0).count(),
        no_steps: timed.iter().filter(|c| c.alpha == 0.0).count(),
        fell: summary.fell,
        max_abs_roll_deg: summary.max_abs_roll_deg,
        max_abs_pitch_deg: summary.max_abs_pitch_deg,
        mpc_failures: log.failures(),
        paper_hz: paper_hz(modes, threads),
    })
}

fn main() -> Result<(), Box<dyn Error>> {
    let args = Args::parse();
    if args.iterations == 0 || args.threads.contains(&0) || args.modes.contains(&0) {
        return Err("--iterations, --threads and --modes must be ≥ 1".into());
    }
    let mut base = match &args.config {
        Some(p) => MpcConfig::from_toml_file(p)?,
        None => MpcConfig::default(),
    };
    if let Some(f) = args.form {
        base.mpc.backward_form = match f {
            Form::Adaptive => BackwardForm::Adaptive,
            Form::Discrete => BackwardForm::Discrete,
        };
    }
    if let Some(k) = args.max_rollouts {
        base.mpc.line_search_max_rollouts = k;
    }
    base.validate()?;
    let (cpu, cores) = machine();
    let cap = match base.mpc.line_search_max_rollouts {
        0 => "none".to_string(),
        k => k.to_string(),
    };
    ocs::outln!(
        "bench_mpc: HyQ trot in place, closed loop, simulated clock ({:.0} Hz calls), {} timed calls per configuration, backward form {:?}, line-search cap {cap}\nmachine: {cpu}, {cores} cores",
        base.mpc.mpc_rate_hz,
        args.iterations,
        base.mpc.backward_form,
    );
    let mut rows = Vec::new();
    for &m in &args.modes {
        for &t in &args.threads {
            let r = measure(&base, m, t, args.iterations, cores, args.solver)?;
            ocs::outln!(
                "  {m} modes ahead, {} on {t} thread(s){}: {:.1} ± {:.1} Hz, p50 {:.1} ms, p99 {:.1} ms, partitioned {}/{}, fell {}, |roll| ≤ {:.2}°, |pitch| ≤ {:.2}°, failures {}\n    grid points {:.1}, line-search rollouts {:.2} per call, α = 1 in {} calls, no step in {}",
                r.solver,
                if r.oversubscribed { " (oversubscribed)" } else { "" },
                r.hz_mean,
                r.hz_std,
                r.solve_ms_p50,
                r.solve_ms_p99,
                r.partitioned_calls,
                r.calls,
                r.fell,
                r.max_abs_roll_deg,
                r.max_abs_pitch_deg,
                r.mpc_failures,
                r.grid_points_mean,
                r.rollouts_mean,
                r.full_steps,
                r.no_steps,
            );
            rows.push(r);
        }
    }

    ocs::outln!(
        "\nTable I: MPC frequency [Hz], mean ± std (paper: i7-4790 3.6 GHz; ratio = ours / paper)"
    );
    let mut header = String::from("| modes ahead |");
    let mut rule = String::from("|---|");
    for &t in &args.threads {
        let over = if t > cores { ", oversubscribed" } else { "" };
        header += &format!(
            " {t} thread{}{over} | paper | ratio |",
            if t > 1 { "s" } else { "" }
        );
        rule += "---|---|---|";
    }
    ocs::outln!("{header}\n{rule}");
    for &m in &args.modes {
        let mut line = format!("| {m} |");
        for &t in &args.threads {
            let r = rows
                .iter()
                .find(|r| r.modes_ahead == m && r.threads == t)
                .expect("every configuration was run");
            let health = if r.fell || r.mpc_failures > 0 {
                " (fell or failed)"
            } else {
                ""
            };
            match r.paper_hz {
                Some(p) => {
                    line += &format!(
                        " {:.1} ± {:.1}{health} | {p:.1} | {:.2} |",
                        r.hz_mean,
                        r.hz_std,
                        r.hz_mean / p
                    )
                }
                None => line += &format!(" {:.1} ± {:.1}{health} | – | – |", r.hz_mean, r.hz_std),
            }
        }
        ocs::outln!("{line}");
    }

    // Fig. 8: SLQ on 1 thread against FastSLQ on the most threads, per modes ahead.
    let most = args.threads.iter().copied().max().unwrap_or(1);
    let phases = ["forward", "LQ", "backward", "line search"];
    ocs::outln!("\nFig. 8: mean time per call by phase [ms]");
    ocs::outln!("| configuration | forward | LQ | backward | line search | solve p50 |\n|---|---|---|---|---|---|");
    let mut labels = Vec::new();
    let mut values = Vec::new();
    for r in rows
        .iter()
        .filter(|r| r.threads == 1 || (r.threads == most && most > 1))
    {
        let p = r.phase_ms;
        let label = format!(
            "{} modes, {}, {} thread{}",
            r.modes_ahead,
            r.solver,
            r.threads,
            if r.threads > 1 { "s" } else { "" }
        );
        ocs::outln!(
            "| {label} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
            p.forward,
            p.lq,
            p.backward,
            p.line_search,
            r.solve_ms_p50
        );
        labels.push(label);
        values.push(vec![p.forward, p.lq, p.backward, p.line_search]);
    }
    std::fs::create_dir_all(&args.out)?;
    let groups: Vec<BarGroup<'_>> = labels
        .iter()
        .zip(&values)
        .map(|(l, v)| BarGroup {
            label: l,
            values: v,
        })
        .collect();
    let svg = args.out.join("phases.svg");
    bar_chart(
        &svg,
        &format!(
            "HyQ MPC: time per call by phase (Fig. 8), {:?} backward pass, line-search cap {cap}",
            base.mpc.backward_form
        ),
        "time per call [ms]",
        &phases,
        &groups,
    )?;
    let json = args.out.join("bench_mpc.json");
    std::fs::write(&json, serde_json::to_string_pretty(&rows)?)?;
    ocs::outln!("\nwrote {} and {}", svg.display(), json.display());
    Ok(())
}
