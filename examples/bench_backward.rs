//! Backward-pass and iteration times of SLQ and FastSLQ with 1, 2 and 4 threads.
//!
//! `cargo run --release --example bench_backward -- [--iterations N] [--repeats R]`
//!
//! Three problems: the cartpole swing-up over a long horizon (20 s, no input limit, ~2000 grid
//! points, four equal-time partitions), a switched linear system with 40 modes over 20 s
//! (partitions at the switches, 10 modes each with `--partitions 4`), and HyQ trotting for
//! eight phases (at most 3 iterations, a fifth of the repeats: its iterations are ~100× dearer). Each configuration runs
//! `repeats` solves of `iterations` iterations (Gauss-Newton, a fixed iteration count so all
//! configurations do the same work) and reports the mean time of the backward pass's Riccati
//! integration per iteration (the partitioned iterations only for FastSLQ; the controller
//! update after it is parallel in both solvers and not included) and of the whole iteration.

use clap::Parser;
use ocs::models::legged::Hyq;
use ocs::models::{Cartpole, SwitchedLinear};
use ocs::nalgebra::SVector;
use ocs::{BackwardPass, Mode, ModeSchedule, Problem, Slq, SlqSettings, Start, SwitchedSystem};
use std::error::Error;

#[derive(Parser, Debug, Clone, Copy)]
#[command(about = "SLQ vs FastSLQ backward-pass timing")]
struct Args {
    /// Iterations per solve.
    #[arg(long, default_value_t = 8)]
    iterations: usize,
    /// Solves per configuration.
    #[arg(long, default_value_t = 10)]
    repeats: usize,
    /// FastSLQ partitions.
    #[arg(long, default_value_t = 4)]
    partitions: usize,
}

struct Timing {
    backward_ms: f64,
    iteration_ms: f64,
}

/// How a configuration's solves start (HyQ needs its standing operating point).
type StartFn<'a, const NU: usize> = Option<&'a (dyn Fn(f64, Mode) -> SVector<f64, NU> + Sync)>;

fn time<Sys: SwitchedSystem<NX, NU>, const NX: usize, const NU: usize>(
    problem: &Problem<Sys>,
    x0: &SVector<f64, NX>,
    start: StartFn<'_, NU>,
    fast: bool,
    threads: usize,
    args: &Args,
) -> Result<Timing, Box<dyn Error>> {
    let run = |solver: &mut Slq<NX, NU>| -> Result<(), Box<dyn Error>> {
        match start {
            Some(u) => solver.solve_from(problem, 0.0, x0, Start::Operating(u))?,
            None => solver.solve(problem, 0.0, x0, None)?,
        };
        Ok(())
    };
    let mut settings = SlqSettings {
        threads,
        max_iterations: args.iterations,
        ..SlqSettings::default()
    };
    settings.partitions.count = args.partitions;
    if fast {
        settings.backward_pass = BackwardPass::Partitioned;
    }
    // Only the line search would stop early; a tolerance of 0 is not valid, so use a tiny one.
    settings.cost_tolerance = 1e-300;
    let mut solver = Slq::new(settings)?;
    run(&mut solver)?; // warm-up: workspace and pool
    let (mut backward, mut nb, mut total, mut nt) = (0.0, 0usize, 0.0, 0usize);
    for _ in 0..args.repeats {
        run(&mut solver)?;
        let sol = solver.solution().ok_or("the solve failed")?;
        for it in &sol.iterations {
            if !fast || it.partitioned {
                backward += it.riccati_ms;
                nb += 1;
            }
            total += it.lq_ms + it.backward_ms + it.line_search_ms;
            nt += 1;
        }
    }
    if fast && threads == 2 {
        let sol = solver.solution().ok_or("the solve failed")?;
        let p = sol.partition_starts.len();
        let rows = sol.partition_backward_ms.chunks(p);
        let mean: Vec<f64> = (0..p)
            .map(|j| rows.clone().map(|r| r[j]).sum::<f64>() / sol.iterations.len() as f64)
            .collect();
        ocs::outln!(
            "  FastSLQ, 2 threads: mean Riccati time per partition [ms] {mean:.3?} (starts {:?})",
            sol.partition_starts
        );
    }
    Ok(Timing {
        backward_ms: backward / nb.max(1) as f64,
        iteration_ms: total / nt.max(1) as f64,
    })
}

fn table<Sys: SwitchedSystem<NX, NU>, const NX: usize, const NU: usize>(
    name: &str,
    problem: &Problem<Sys>,
    x0: &SVector<f64, NX>,
    start: StartFn<'_, NU>,
    args: &Args,
) -> Result<(), Box<dyn Error>> {
    ocs::outln!("\n{name}");
    ocs::outln!("| solver | threads | Riccati integration [ms] | speed-up vs 1 thread | iteration [ms] | speed-up vs SLQ 1 thread |");
    ocs::outln!("|---|---|---|---|---|---|");
    let base = time(problem, x0, start, false, 1, args)?;
    for fast in [false, true] {
        let mut one = None;
        for threads in [1, 2, 4] {
            let t = if !fast && threads == 1 {
                Timing { ..base }
            } else {
                time(problem, x0, start, fast, threads, args)?
            };
            let one_b = *one.get_or_insert(t.backward_ms);
            ocs::outln!(
                "| {} | {threads} | {:.3} | {:.2}× | {:.3} | {:.2}× |",
                if fast { "FastSLQ" } else { "SLQ" },
                t.backward_ms,
                one_b / t.backward_ms,
                t.iteration_ms,
                base.iteration_ms / t.iteration_ms
            );
        }
    }
    Ok(())
}

fn main() -> Result<(), Box<dyn Error>> {
    let args = Args::parse();
    let cp = Cartpole {
        input_limit: None,
        ..Cartpole::default()
    };
    let problem = Problem::new(cp, ModeSchedule::single(), 20.0)?;
    table(
        "cartpole, 20 s horizon",
        &problem,
        &Cartpole::initial_state(),
        None,
        &args,
    )?;

    let modes: Vec<Mode> = (0..40).map(|i| Mode(i % 3)).collect();
    let times: Vec<f64> = (1..40).map(|i| i as f64 * 0.5).collect();
    let schedule = ModeSchedule::new(modes, times)?;
    let problem = Problem::new(SwitchedLinear::default(), schedule, 20.0)?;
    let x0 = SVector::from([0.5, 1.0, -1.0]);
    table(
        "switched linear, 40 modes over 20 s",
        &problem,
        &x0,
        None,
        &args,
    )?;

    // HyQ trotting, eight phases (3.2 s): 24 states and inputs, a stiff Riccati equation that
    // needs about one step per grid segment, the size FastSLQ is for.
    let hyq = Hyq::default();
    let problem = hyq.trot_problem(8, 0.0)?;
    let operating = |_t: f64, mode: Mode| hyq.gravity_compensating_input(mode);
    let hyq_args = Args {
        iterations: args.iterations.min(3),
        repeats: args.repeats.div_ceil(5),
        ..args
    };
    let x0 = hyq.standing_state();
    table(
        "HyQ, 8 trot phases (3.2 s)",
        &problem,
        &x0,
        Some(&operating),
        &hyq_args,
    )?;
    Ok(())
}
