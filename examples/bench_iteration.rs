//! One SLQ iteration of the HyQ trot MPC problem, timed phase by phase (issue 10).
//!
//! `cargo run --release --example bench_iteration -- [--modes-ahead 2,4] [--grid 0.01]
//! [--threads 1,2] [--solver slq,fastslq] [--form adaptive,discrete] [--max-rollouts 0,2]
//! [--repeats R] [--print-grid] [--walking]`
//!
//! The MPC's problem: HyQ trotting from standing, the horizon ending `modes-ahead + 1` trot
//! phases (0.4 s each) after `--t0` (the MPC's `horizon_end`; from `t0 = 0` with two modes
//! ahead: 1.2 s, the long end of its 0.8–1.2 s range). Warm-started the way the MPC is: one
//! solve of `--warm-iterations` from the gravity-compensating operating point, then `--repeats`
//! single-iteration solves (`max_iterations = 1`) each warm-started with that solve's policy
//! (and, for FastSLQ, its value function). Every list flag (comma separated) is crossed with
//! the others, so a before/after comparison is one run. For each configuration it prints the
//! minimum and the median over the repeats of the whole solve call and of the iteration log's
//! phases: forward (the warm start's rollout), LQ, Riccati integration, controller update
//! (backward pass minus Riccati), line search, plus the line search's rollouts (`c`: capped
//! by `--max-rollouts`) and the
//! iteration's cost, and the warm solve's status and cost (to see that a faster configuration
//! gives the same answer). The timed
//! solves start from the standing state pushed sideways by `--push` (see there).

use clap::{Parser, ValueEnum};
use ocs::models::legged::{Hyq, HyqSettings};
use ocs::slq::BackwardForm;
use ocs::{BackwardPass, IterationLog, Mode, Slq, SlqSettings, Start};
use std::error::Error;
use std::time::Instant;

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum Solver {
    /// Sequential backward pass.
    Slq,
    /// Partitioned backward pass (FastSLQ, partitions at the phase switches).
    Fastslq,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum Form {
    /// The Riccati-like equations by the adaptive integrator.
    Adaptive,
    /// One stiff-stable discrete step per grid segment.
    Discrete,
}

#[derive(Parser, Debug)]
#[command(about = "Time one SLQ iteration of the HyQ trot MPC problem")]
struct Args {
    /// Modes ahead of the current one (the horizon is `modes-ahead + 1` phases).
    #[arg(long, value_delimiter = ',', default_value = "2")]
    modes_ahead: Vec<usize>,
    /// Largest forward-pass step, i.e. the time grid's spacing [s].
    #[arg(long, value_delimiter = ',', default_value = "0.01")]
    grid: Vec<f64>,
    /// Forward-pass tolerances `abs:rel` (`forward.abs_tol`, `forward.rel_tol`): with the
    /// largest step they set the grid.
    #[arg(long, value_delimiter = ',', default_value = "1e-7:1e-5")]
    tol: Vec<String>,
    /// Solver threads.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    threads: Vec<usize>,
    /// Backward pass form.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "slq")]
    solver: Vec<Solver>,
    /// Backward-pass form (`SlqSettings::backward_form`).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "adaptive")]
    form: Vec<Form>,
    /// Line-search candidates per call (`line_search.max_rollouts`; 0 = no cap).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    max_rollouts: Vec<usize>,
    /// Line-search candidates rolled out at once in the timed iterations
    /// (`line_search.batch`; the MPC's default is one).
    #[arg(long, default_value_t = 2)]
    batch: usize,
    /// Relative merit slack of the timed iterations' line search (`line_search.merit_slack`;
    /// the MPC's default is 0.02).
    #[arg(long, default_value_t = 0.0)]
    slack: f64,
    /// Below this predicted relative merit change the timed iterations skip the line search
    /// (`line_search.skip_below`; the MPC's default is 0.01).
    #[arg(long, default_value_t = 0.0)]
    skip_below: f64,
    /// Timed single-iteration solves per configuration.
    #[arg(long, default_value_t = 20)]
    repeats: usize,
    /// Iterations of the warm-up solve from the operating point.
    #[arg(long, default_value_t = 20)]
    warm_iterations: usize,
    /// Start time (the gait starts at 0).
    #[arg(long, default_value_t = 0.0)]
    t0: f64,
    /// Lateral CoM velocity [m/s] added to the timed solves' initial state: the MPC measures
    /// a state off its last plan (0 times an iteration at the warm solve's own problem, whose
    /// line search finds nothing to gain when that solve stalled).
    #[arg(long, default_value_t = 0.05)]
    push: f64,
    /// Print each configuration's time grid after the warm solve: per grid point the step to
    /// the next, the mode, and the largest feedback gain on the contact forces and on the
    /// joint velocities (where the grid is fine, and why).
    #[arg(long)]
    print_grid: bool,
    /// The MPC's model (`HyqSettings::walking()`: swing-foot tracking and the stance load
    /// ramp, as in `hyq_mpc.toml`) instead of the paper's.
    #[arg(long)]
    walking: bool,
}

/// The warm solve's grid with the policy's largest gains per input group (`--print-grid`).
fn print_grid(policy: &ocs::Policy<24, 24>) {
    let (times, gains, modes) = (policy.times(), policy.gains(), policy.modes());
    println!(
        "{:>4} {:>8} {:>7} {:>5} {:>10} {:>10}",
        "k", "t", "dt", "mode", "max|K_λ|", "max|K_q̇|"
    );
    for k in 0..times.len() {
        let dt = times.get(k + 1).map_or(0.0, |t| t - times[k]);
        let g = &gains[k];
        let largest = |rows: std::ops::Range<usize>| {
            rows.flat_map(|i| (0..24).map(move |j| (i, j)))
                .fold(0.0f64, |m, (i, j)| m.max(g[(i, j)].abs()))
        };
        println!(
            "{k:>4} {:>8.4} {:>7.4} {:>5} {:>10.1} {:>10.1}",
            times[k],
            dt,
            modes[k].0,
            largest(0..12),
            largest(12..24)
        );
    }
}

#[derive(Clone, Copy, Default)]
struct Split {
    total: f64,
    forward: f64,
    lq: f64,
    riccati: f64,
    update: f64,
    line_search: f64,
}

impl Split {
    fn of(total: f64, it: &IterationLog) -> Self {
        Self {
            total,
            forward: it.forward_ms,
            lq: it.lq_ms,
            riccati: it.riccati_ms,
            update: it.backward_ms - it.riccati_ms,
            line_search: it.line_search_ms,
        }
    }
}

fn stat(v: &mut [f64]) -> (f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    (v[0], v[v.len() / 2])
}

fn main() -> Result<(), Box<dyn Error>> {
    let args = Args::parse();
    let hyq = if args.walking {
        Hyq::with_settings(HyqSettings::walking())?
    } else {
        Hyq::default()
    };
    let x0 = hyq.standing_state();
    let operating = |_t: f64, mode: Mode| hyq.gravity_compensating_input(mode);
    println!(
        "HyQ trot MPC iteration, {} repeats (min / median ms; the machine is shared: take the minimum)",
        args.repeats
    );
    println!(
        "{:>5} {:>5} {:>11} {:>7} {:>7} {:>8} {:>3} {:>3} | {:>13} {:>13} {:>13} {:>13} {:>13} {:>13} | {:>4} {:>5} {:>12} {:>10}",
        "ahead",
        "grid",
        "tol",
        "horizon",
        "solver",
        "form",
        "thr",
        "cap",
        "solve",
        "forward",
        "LQ",
        "Riccati",
        "ctrl update",
        "line search",
        "pts",
        "rolls",
        "cost",
        "warm"
    );
    let mut configs = Vec::new();
    for &ahead in &args.modes_ahead {
        for &grid in &args.grid {
            for tol in &args.tol {
                let (abs, rel) = tol
                    .split_once(':')
                    .and_then(|(a, r)| Some((a.parse::<f64>().ok()?, r.parse::<f64>().ok()?)))
                    .ok_or_else(|| format!("--tol {tol}: expected abs:rel, e.g. 1e-7:1e-5"))?;
                for &solver in &args.solver {
                    for &form in &args.form {
                        for &threads in &args.threads {
                            for &cap in &args.max_rollouts {
                                configs.push((ahead, grid, (abs, rel), solver, form, threads, cap));
                            }
                        }
                    }
                }
            }
        }
    }
    for (ahead, grid, (abs_tol, rel_tol), solver_kind, form, threads, cap) in configs {
        let tf = hyq.gait_schedule().phase_end_after(args.t0, ahead + 1);
        let problem = hyq.problem(args.t0, tf)?;
        let mut settings = SlqSettings {
            threads,
            max_iterations: args.warm_iterations,
            ..SlqSettings::default()
        };
        settings.forward.max_step = grid;
        settings.forward.abs_tol = abs_tol;
        settings.forward.rel_tol = rel_tol;
        settings.backward_form = match form {
            Form::Adaptive => BackwardForm::Adaptive,
            Form::Discrete => BackwardForm::Discrete,
        };
        if solver_kind == Solver::Fastslq {
            settings.backward_pass = BackwardPass::Partitioned;
        }
        let mut solver = Slq::new(settings.clone())?;
        let warm = solver.solve_from(&problem, args.t0, &x0, Start::Operating(&operating))?;
        let (warm_status, warm_cost) = (warm.status, warm.cost);
        let policy = warm.policy.clone();
        if args.print_grid {
            print_grid(&policy);
        }
        // Every timed solve starts from the same policy; FastSLQ's partitions from the last
        // solve's value function (after the first repeat, always the one of that policy's
        // nominal). The line-search cap applies to the timed (MPC) iterations only.
        settings.max_iterations = 1;
        settings.line_search.max_rollouts = (cap > 0).then_some(cap);
        settings.line_search.batch = args.batch;
        settings.line_search.merit_slack = args.slack;
        settings.line_search.skip_below = args.skip_below;
        solver.update_settings(settings)?;
        let mut x1 = x0;
        x1[10] += args.push;
        let mut splits = Vec::with_capacity(args.repeats);
        let mut last: Option<IterationLog> = None;
        for _ in 0..args.repeats {
            let clock = Instant::now();
            let sol = solver.solve(&problem, args.t0, &x1, Some(&policy))?;
            let total = clock.elapsed().as_secs_f64() * 1e3;
            let it = sol.iterations[0];
            splits.push(Split::of(total, &it));
            last = Some(it);
        }
        let it = last.expect("at least one repeat");
        let col = |f: fn(&Split) -> f64| {
            let mut v: Vec<f64> = splits.iter().map(f).collect();
            let (min, med) = stat(&mut v);
            format!("{min:>6.2}/{med:>6.2}")
        };
        println!(
            "{:>5} {:>5} {:>11} {:>7.2} {:>7} {:>8} {:>3} {:>3} | {} {} {} {} {} {} | {:>4} {:>5} {:>12.6} {:>10}",
            ahead,
            grid,
            format!("{abs_tol:.0e}:{rel_tol:.0e}"),
            tf - args.t0,
            format!("{solver_kind:?}"),
            format!("{form:?}"),
            threads,
            if cap > 0 { cap.to_string() } else { "-".into() },
            col(|s| s.total),
            col(|s| s.forward),
            col(|s| s.lq),
            col(|s| s.riccati),
            col(|s| s.update),
            col(|s| s.line_search),
            it.grid_points,
            format!(
                "{}{}",
                it.line_search_rollouts,
                if it.line_search_capped { "c" } else { "" }
            ),
            it.cost,
            format!("{warm_status:?} {warm_cost:.6}"),
        );
    }
    Ok(())
}
