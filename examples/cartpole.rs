//! The cartpole swing-up (OCS2's definition) solved by SLQ.
//!
//! `cargo run --release --example cartpole -- [--horizon S] [--qf-scale K] [--no-input-limit]
//! [--inequality projection|barrier] [--hessian hamiltonian|gauss-newton]
//! [--solver slq|fastslq] [--partitions N] [--threads N] [--out DIR]`
//!
//! Prints the iteration table and writes into `--out` (default `out/cartpole`):
//! `trajectory.csv`, `iterations.csv`, `summary.json` and SVG plots of θ, x, u over time and of
//! the cost per iteration.

use clap::{Parser, ValueEnum};
use ocs::models::Cartpole;
use ocs::plot::{line_plot, Series};
use ocs::{
    BackwardPass, HessianApproximation, InequalityMethod, ModeSchedule, Problem, Slq, SlqSettings,
    Solution,
};
use std::error::Error;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Copy, Clone, Debug, ValueEnum)]
enum Inequality {
    /// The paper's projection of violated inputs onto the linearised constraint.
    Projection,
    /// A relaxed log-barrier added to the cost.
    Barrier,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum Hessian {
    /// The Hamiltonian's curvature (costate from the previous iteration).
    Hamiltonian,
    /// The cost's own curvature, as in the paper.
    GaussNewton,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum Solver {
    /// Sequential backward pass.
    Slq,
    /// Partitioned backward pass, partitions integrated at the same time.
    Fastslq,
}

#[derive(Parser, Debug)]
#[command(about = "Cartpole swing-up by constrained SLQ")]
struct Args {
    /// Horizon [s].
    #[arg(long, default_value_t = 5.0)]
    horizon: f64,
    /// Factor on the final-state weight Q_f = diag(5, 1, 1, 1).
    #[arg(long, default_value_t = 1.0)]
    qf_scale: f64,
    /// Drop the input limit |u| ≤ 5.
    #[arg(long)]
    no_input_limit: bool,
    /// How the input limit is handled.
    #[arg(long, value_enum, default_value_t = Inequality::Projection)]
    inequality: Inequality,
    /// Curvature of the LQ model.
    #[arg(long, value_enum, default_value_t = Hessian::Hamiltonian)]
    hessian: Hessian,
    /// Solver.
    #[arg(long, value_enum, default_value_t = Solver::Slq)]
    solver: Solver,
    /// FastSLQ partitions (equal durations; the cartpole has no switches).
    #[arg(long, default_value_t = 4)]
    partitions: usize,
    /// Solver threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Most iterations.
    #[arg(long, default_value_t = 100)]
    max_iterations: usize,
    /// Settings file (TOML, `SlqSettings` fields); flags given on the command line win.
    #[arg(long)]
    settings: Option<PathBuf>,
    /// Output directory.
    #[arg(long, default_value = "out/cartpole")]
    out: PathBuf,
}

fn main() -> Result<(), Box<dyn Error>> {
    let args = Args::parse();
    let mut cartpole = Cartpole::default();
    cartpole
        .final_weight
        .iter_mut()
        .for_each(|w| *w *= args.qf_scale);
    if args.no_input_limit {
        cartpole.input_limit = None;
    }
    let mut settings = match &args.settings {
        Some(path) => SlqSettings::from_toml(&std::fs::read_to_string(path)?)?,
        None => SlqSettings::default(),
    };
    settings.threads = args.threads;
    settings.max_iterations = args.max_iterations;
    settings.hessian = match args.hessian {
        Hessian::Hamiltonian => HessianApproximation::Hamiltonian,
        Hessian::GaussNewton => HessianApproximation::GaussNewton,
    };
    settings.inequality = match args.inequality {
        Inequality::Projection => InequalityMethod::Projection { max_passes: 5 },
        Inequality::Barrier => InequalityMethod::relaxed_barrier(),
    };
    let x0 = Cartpole::initial_state();
    let problem = Problem::new(cartpole, ModeSchedule::single(), args.horizon)?;
    if let Solver::Fastslq = args.solver {
        settings.backward_pass = BackwardPass::Partitioned;
    }
    settings.partitions.count = args.partitions;
    let mut solver = Slq::new(settings)?;
    ocs::outln!(
        "cartpole swing-up by {:?}: horizon {} s, Q_f × {}, input limit {}, {:?} inequalities, {:?} Hessian, {} threads",
        args.solver,
        args.horizon,
        args.qf_scale,
        if args.no_input_limit { "none".to_string() } else { "|u| ≤ 5".to_string() },
        args.inequality,
        args.hessian,
        solver.threads()
    );
    let clock = Instant::now();
    let sol = solver.solve(&problem, 0.0, &x0, None)?;
    let solve_ms = clock.elapsed().as_secs_f64() * 1e3;

    ocs::outln!(
        "{:>4} {:>12} {:>12} {:>10} {:>8} {:>6} {:>8}",
        "iter",
        "cost",
        "merit",
        "violation",
        "alpha",
        "points",
        "ms"
    );
    for it in &sol.iterations {
        let ms = it.lq_ms + it.backward_ms + it.line_search_ms;
        ocs::outln!(
            "{:>4} {:>12.7} {:>12.7} {:>10.2e} {:>8.4} {:>6} {:>8.2}",
            it.iteration,
            it.cost,
            it.merit,
            it.ise_state_input + it.ise_state,
            it.alpha,
            it.grid_points,
            ms
        );
    }
    let xf = sol
        .trajectory
        .states
        .last()
        .expect("a trajectory has points");
    let max_abs_input = sol
        .trajectory
        .inputs
        .iter()
        .map(|u| u[0].abs())
        .fold(0.0, f64::max);
    ocs::outln!(
        "{:?} after {} iterations in {solve_ms:.1} ms: cost {:.7}, final state [θ {:.4}, x {:.4}, θ̇ {:.4}, ẋ {:.4}], max |u| {max_abs_input:.3}",
        sol.status,
        sol.iterations.len(),
        sol.cost,
        xf[0],
        xf[1],
        xf[2],
        xf[3]
    );
    write_outputs(&args, sol, solve_ms, max_abs_input)?;
    ocs::outln!("wrote {}", args.out.display());
    Ok(())
}

fn write_outputs(
    args: &Args,
    sol: &Solution<4, 1>,
    solve_ms: f64,
    max_abs_input: f64,
) -> Result<(), Box<dyn Error>> {
    std::fs::create_dir_all(&args.out)?;
    let traj = &sol.trajectory;
    let mut csv = String::from("t,theta,x,theta_dot,x_dot,u\n");
    for (k, t) in traj.times.iter().enumerate() {
        let (x, u) = (&traj.states[k], &traj.inputs[k]);
        writeln!(csv, "{t},{},{},{},{},{}", x[0], x[1], x[2], x[3], u[0])?;
    }
    std::fs::write(args.out.join("trajectory.csv"), csv)?;
    let mut csv = String::from("iteration,cost,merit,violation,alpha,grid_points,forward_ms,lq_ms,backward_ms,line_search_ms\n");
    for it in &sol.iterations {
        writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{}",
            it.iteration,
            it.cost,
            it.merit,
            it.ise_state_input + it.ise_state,
            it.alpha,
            it.grid_points,
            it.forward_ms,
            it.lq_ms,
            it.backward_ms,
            it.line_search_ms
        )?;
    }
    std::fs::write(args.out.join("iterations.csv"), csv)?;

    let series = |f: &dyn Fn(usize) -> f64| -> Vec<(f64, f64)> {
        traj.times
            .iter()
            .enumerate()
            .map(|(k, &t)| (t, f(k)))
            .collect()
    };
    let theta = series(&|k| traj.states[k][0]);
    let pos = series(&|k| traj.states[k][1]);
    let u = series(&|k| traj.inputs[k][0]);
    line_plot(
        &args.out.join("states.svg"),
        "cartpole states",
        "t [s]",
        "",
        &[
            Series {
                label: "θ [rad]",
                points: &theta,
            },
            Series {
                label: "x [m]",
                points: &pos,
            },
        ],
    )?;
    line_plot(
        &args.out.join("input.svg"),
        "cart force",
        "t [s]",
        "u [N]",
        &[Series {
            label: "u",
            points: &u,
        }],
    )?;
    let cost: Vec<_> = sol
        .iterations
        .iter()
        .map(|it| (it.iteration as f64, it.cost))
        .collect();
    line_plot(
        &args.out.join("cost.svg"),
        "cost per iteration",
        "iteration",
        "cost",
        &[Series {
            label: "cost",
            points: &cost,
        }],
    )?;

    let xf = traj.states.last().expect("a trajectory has points");
    let summary = serde_json::json!({
        "cost": sol.cost,
        "merit": sol.merit,
        "iterations": sol.iterations.len(),
        "converged": sol.converged(),
        "status": format!("{:?}", sol.status),
        "solve_ms": solve_ms,
        "final_state": xf.as_slice(),
        "max_abs_input": max_abs_input,
        "horizon": args.horizon,
        "grid_points": traj.len(),
    });
    std::fs::write(
        args.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok(())
}
