//! HyQ plans a trot: one offline SLQ (or FastSLQ) solve from standing into `--phases` trot
//! phases of 0.4 s, with the paper's CoM-dynamics-plus-kinematics model.
//!
//! `cargo run --release --example hyq_plan -- [--phases N] [--solver slq|fastslq]
//! [--threads N] [--out DIR]`
//!
//! Writes `trajectory.csv`, `summary.json` and SVG plots (base orientation and CoM height,
//! vertical contact forces) into `--out` (default `out/hyq_plan`).
//! `replay.html` there is a 3D replay of the plan to open in a browser (works offline).

use clap::{Parser, ValueEnum};
use ocs::models::legged::Hyq;
use ocs::plot::{line_plot, Series};
use ocs::viewer::Replay;
use ocs::{BackwardPass, Mode, Slq, SlqSettings, Start};
use std::error::Error;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Copy, Clone, Debug, ValueEnum)]
enum Solver {
    /// Sequential backward pass.
    Slq,
    /// Partitioned backward pass (partitions at the phase switches).
    Fastslq,
}

#[derive(Parser, Debug)]
#[command(about = "HyQ trot plan by constrained SLQ")]
struct Args {
    /// Trot phases (0.4 s each).
    #[arg(long, default_value_t = 4)]
    phases: usize,
    /// Solver.
    #[arg(long, value_enum, default_value_t = Solver::Slq)]
    solver: Solver,
    /// Solver threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Most iterations.
    #[arg(long, default_value_t = 20)]
    max_iterations: usize,
    /// Output directory.
    #[arg(long, default_value = "out/hyq_plan")]
    out: PathBuf,
}

fn main() -> Result<(), Box<dyn Error>> {
    let args = Args::parse();
    let hyq = Hyq::default();
    let problem = hyq.trot_problem(args.phases, 0.0)?;
    let x0 = hyq.standing_state();
    let mut settings = SlqSettings {
        threads: args.threads,
        max_iterations: args.max_iterations,
        ..SlqSettings::default()
    };
    if let Solver::Fastslq = args.solver {
        settings.backward_pass = BackwardPass::Partitioned;
    }
    let mut solver = Slq::new(settings)?;
    ocs::outln!(
        "HyQ: standing into {} trot phases ({:.1} s) by {:?}, {} threads, mass {:.2} kg",
        args.phases,
        problem.final_time(),
        args.solver,
        solver.threads(),
        hyq.mass()
    );
    // An open-loop rollout on two feet would tip the robot over: start from standing still with
    // each mode's gravity-compensating contact forces.
    let operating = |_t: f64, mode: Mode| hyq.gravity_compensating_input(mode);
    let clock = Instant::now();
    let sol = solver.solve_from(&problem, 0.0, &x0, Start::Operating(&operating))?;
    let solve_ms = clock.elapsed().as_secs_f64() * 1e3;
    ocs::outln!(
        "{:>4} {:>12} {:>10} {:>8} {:>6} {:>8} {:>8} {:>8}",
        "iter",
        "cost",
        "violation",
        "alpha",
        "points",
        "LQ ms",
        "bwd ms",
        "ls ms"
    );
    for it in &sol.iterations {
        ocs::outln!(
            "{:>4} {:>12.6} {:>10.2e} {:>8.4} {:>6} {:>8.2} {:>8.2} {:>8.2}",
            it.iteration,
            it.cost,
            it.ise_state_input,
            it.alpha,
            it.grid_points,
            it.lq_ms,
            it.backward_ms,
            it.line_search_ms
        );
    }
    let traj = &sol.trajectory;
    let (mut roll, mut pitch, mut foot) = (0.0f64, 0.0f64, 0.0f64);
    for k in 0..traj.len() {
        let x = &traj.states[k];
        pitch = pitch.max(x[1].abs());
        roll = roll.max(x[2].abs());
        for (leg, v) in hyq.feet_velocities(x, &traj.inputs[k]).iter().enumerate() {
            if traj.modes[k].0 & (1 << leg) != 0 {
                foot = foot.max(v.norm());
            }
        }
    }
    ocs::outln!(
        "{:?} after {} iterations in {solve_ms:.0} ms: cost {:.4}, max |roll| {:.2}°, max |pitch| {:.2}°, stance feet ≤ {foot:.1e} m/s",
        sol.status,
        sol.iterations.len(),
        sol.cost,
        roll.to_degrees(),
        pitch.to_degrees()
    );

    std::fs::create_dir_all(&args.out)?;
    let mut csv = String::from("t,mode,yaw,pitch,roll,com_x,com_y,com_z,lf_fz,rf_fz,lh_fz,rh_fz\n");
    for k in 0..traj.len() {
        let (x, u) = (&traj.states[k], &traj.inputs[k]);
        writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            traj.times[k],
            traj.modes[k].0,
            x[0],
            x[1],
            x[2],
            x[3],
            x[4],
            x[5],
            u[2],
            u[5],
            u[8],
            u[11]
        )?;
    }
    std::fs::write(args.out.join("trajectory.csv"), csv)?;
    let series = |f: &dyn Fn(usize) -> f64| -> Vec<(f64, f64)> {
        (0..traj.len()).map(|k| (traj.times[k], f(k))).collect()
    };
    let (r, p, h) = (
        series(&|k| traj.states[k][2].to_degrees()),
        series(&|k| traj.states[k][1].to_degrees()),
        series(&|k| (traj.states[k][5] - x0[5]) * 100.0),
    );
    line_plot(
        &args.out.join("base.svg"),
        "base orientation and CoM height",
        "t [s]",
        "",
        &[
            Series {
                label: "roll [°]",
                points: &r,
            },
            Series {
                label: "pitch [°]",
                points: &p,
            },
            Series {
                label: "CoM height change [cm]",
                points: &h,
            },
        ],
    )?;
    let forces: Vec<Vec<(f64, f64)>> = (0..4)
        .map(|leg| series(&|k| traj.inputs[k][3 * leg + 2]))
        .collect();
    line_plot(
        &args.out.join("forces.svg"),
        "vertical contact forces",
        "t [s]",
        "λ_z [N]",
        &[
            Series {
                label: "LF",
                points: &forces[0],
            },
            Series {
                label: "RF",
                points: &forces[1],
            },
            Series {
                label: "LH",
                points: &forces[2],
            },
            Series {
                label: "RH",
                points: &forces[3],
            },
        ],
    )?;
    let summary = serde_json::json!({
        "cost": sol.cost,
        "iterations": sol.iterations.len(),
        "converged": sol.converged(),
        "status": format!("{:?}", sol.status),
        "solve_ms": solve_ms,
        "max_abs_roll_deg": roll.to_degrees(),
        "max_abs_pitch_deg": pitch.to_degrees(),
        "max_stance_foot_speed": foot,
        "grid_points": traj.len(),
    });
    std::fs::write(
        args.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    // The 3D replay: one frame per trajectory point (of points at the same time, the last: a
    // switch starts the new mode there), and the whole solution as the plan made at t = 0.
    let mut replay = Replay::new(hyq.kinematics());
    replay.set_title(format!(
        "HyQ trot plan, {} phases ({:?})",
        args.phases, args.solver
    ));
    for k in 0..traj.len() {
        if k + 1 < traj.len() && traj.times[k + 1] <= traj.times[k] {
            continue;
        }
        let (x, u) = (&traj.states[k], &traj.inputs[k]);
        replay.push_frame(traj.times[k], x, u, traj.modes[k], None)?;
    }
    replay.add_plan_states(traj.times[0], &traj.states)?;
    let replay_path = args.out.join("replay.html");
    replay.write_html(&replay_path)?;
    ocs::outln!("replay: {}", replay_path.display());
    ocs::outln!("wrote {}", args.out.display());
    Ok(())
}
