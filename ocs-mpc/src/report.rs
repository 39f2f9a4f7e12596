//! Logs and figures of a HyQ closed-loop run: CSV files, SVG plots after the paper's
//! Figs. 3–6, foot positions, and `summary.json`.
//!
//! Written into one directory:
//! - `state.csv` (true state, mode, planned CoM and orientation), `input.csv` (the
//!   controller's input), `applied.csv` (the plant's input after the contact projection, and
//!   the projection's change), `feet.csv` (world foot positions), `mpc.csv` (one line per
//!   call: times, solve time, status, step, failure);
//! - `com.svg` (Fig. 3: CoM x, y and roll, pitch, planned vs actual), `forces.svg` (Fig. 4:
//!   planned vs applied contact forces of LF and RH, with the weight line), `overhead.svg`
//!   (Fig. 5: the CoM path with the successive MPC plans), `push.svg` (Fig. 6, when there is a
//!   push: CoM velocity, LH contact force and foot position around it), `feet.svg` (x and z of
//!   every foot, stance shaded);
//! - `summary.json` ([`Summary`]).

use crate::plant::Push;
use crate::runtime::RunLog;
use crate::summary::Summary;
use ocs_core::Mode;
use ocs_models::legged::{ContactFlags, Hyq, Leg};
use ocs_plot::{figure, Curve, Figure, HLine, Panel, PlotError, Span};
use std::fmt::Write as _;
use std::path::Path;
use thiserror::Error;

/// The report could not be written.
#[derive(Debug, Error)]
pub enum ReportError {
    /// A file could not be written.
    #[error("cannot write {path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
    /// A plot failed.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// The 3D replay could not be built or written.
    #[error(transparent)]
    Replay(#[from] ocs_viewer::ReplayError),
}

fn write(dir: &Path, name: &str, text: &str) -> Result<(), ReportError> {
    let path = dir.join(name);
    std::fs::write(&path, text).map_err(|e| ReportError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Time spans where `leg` is in stance, from the logged modes.
fn stance_spans(log: &RunLog, leg: Leg, label: &str) -> Vec<Span> {
    let mut spans = Vec::new();
    let mut start: Option<f64> = None;
    let in_contact = |m: Mode| ContactFlags::from_mode(m).in_contact(leg);
    for st in &log.steps {
        match (start, in_contact(st.mode)) {
            (None, true) => start = Some(st.t),
            (Some(a), false) => {
                spans.push(Span {
                    x0: a,
                    x1: st.t,
                    label: label.to_string(),
                    strong: false,
                });
                start = None;
            }
            _ => {}
        }
    }
    if let (Some(a), Some(last)) = (start, log.steps.last()) {
        spans.push(Span {
            x0: a,
            x1: last.t,
            label: label.to_string(),
            strong: false,
        });
    }
    spans
}

/// Writes every log and figure of the run into `dir` (created if needed).
pub fn write_report(
    dir: &Path,
    log: &RunLog,
    hyq: &Hyq,
    summary: &Summary,
    push: Option<Push>,
) -> Result<(), ReportError> {
    std::fs::create_dir_all(dir).map_err(|e| ReportError::Io {
        path: dir.display().to_string(),
        message: e.to_string(),
    })?;
    write_csv(dir, log, hyq)?;
    let json =
        serde_json::to_string_pretty(summary).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    write(dir, "summary.json", &json)?;
    if log.steps.len() < 2 {
        return Ok(());
    }
    plot_com(dir, log)?;
    plot_forces(dir, log, hyq)?;
    plot_overhead(dir, log)?;
    if let Some(p) = push {
        plot_push(dir, log, hyq, p)?;
    }
    plot_feet(dir, log, hyq)?;
    write_replay(&dir.join("replay.html"), log, hyq, summary, push)?;
    Ok(())
}

/// Frames per second of the replay (the log has one step per millisecond).
const REPLAY_FPS: f64 = 100.0;
/// Most points drawn of one MPC plan.
const REPLAY_PLAN_POINTS: usize = 50;

/// Writes the run as a self-contained 3D replay (see `ocs_viewer`): the true state and the
/// applied input at 100 frames per second, the push while it acts, and every plan's CoM path.
pub fn write_replay(
    path: &Path,
    log: &RunLog,
    hyq: &Hyq,
    summary: &Summary,
    push: Option<Push>,
) -> Result<(), ReportError> {
    let mut replay = ocs_viewer::Replay::new(hyq.kinematics());
    replay.set_title("HyQ under the real-time-iteration MPC");
    replay.set_mpc_rate(
        summary
            .mpc_hz_mean
            .is_finite()
            .then_some(summary.mpc_hz_mean),
    );
    let mut next = f64::NEG_INFINITY;
    for step in &log.steps {
        if step.t + 1e-9 < next || !step.x.iter().all(|v| v.is_finite()) {
            continue;
        }
        next = step.t + 1.0 / REPLAY_FPS;
        let force = push.map(|p| p.force(step.t)).filter(|f| f.norm() > 0.0);
        replay.push_frame(step.t, &step.x, &step.applied, step.mode, force)?;
    }
    for plan in &log.plans {
        let states = &plan.trajectory.states;
        let stride = states.len().div_ceil(REPLAY_PLAN_POINTS).max(1);
        replay.add_plan_states(plan.t0, states.iter().step_by(stride))?;
    }
    replay.write_html(path)?;
    Ok(())
}

fn write_csv(dir: &Path, log: &RunLog, hyq: &Hyq) -> Result<(), ReportError> {
    const X: [&str; 24] = [
        "yaw", "pitch", "roll", "com_x", "com_y", "com_z", "wx", "wy", "wz", "vx", "vy", "vz",
        "q_lf_haa", "q_lf_hfe", "q_lf_kfe", "q_rf_haa", "q_rf_hfe", "q_rf_kfe", "q_lh_haa",
        "q_lh_hfe", "q_lh_kfe", "q_rh_haa", "q_rh_hfe", "q_rh_kfe",
    ];
    let u_names: Vec<String> = ["lf", "rf", "lh", "rh"]
        .iter()
        .flat_map(|l| ["x", "y", "z"].map(|a| format!("{l}_f{a}")))
        .chain(
            X[12..]
                .iter()
                .map(|q| format!("{}_rate", q.replace("q_", "qd_"))),
        )
        .collect();
    let mut state = format!(
        "t,mode,{},plan_com_x,plan_com_y,plan_com_z,plan_roll,plan_pitch,plan_t0\n",
        X.join(",")
    );
    let mut input = format!("t,mode,{}\n", u_names.join(","));
    let mut applied = format!(
        "t,mode,{},force_correction_max_n,joint_velocity_correction_max_radps\n",
        u_names.join(",")
    );
    let mut feet =
        String::from("t,mode,lf_x,lf_y,lf_z,rf_x,rf_y,rf_z,lh_x,lh_y,lh_z,rh_x,rh_y,rh_z\n");
    let join = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x}"))
            .collect::<Vec<_>>()
            .join(",")
    };
    for st in &log.steps {
        let p = &st.planned_x;
        let _ = writeln!(
            state,
            "{},{},{},{},{},{},{},{},{}",
            st.t,
            st.mode.0,
            join(st.x.as_slice()),
            p[3],
            p[4],
            p[5],
            p[2],
            p[1],
            st.plan_t0
        );
        let _ = writeln!(
            input,
            "{},{},{}",
            st.t,
            st.mode.0,
            join(st.commanded.as_slice())
        );
        let d = st.applied - st.commanded;
        let _ = writeln!(
            applied,
            "{},{},{},{},{}",
            st.t,
            st.mode.0,
            join(st.applied.as_slice()),
            d.fixed_rows::<12>(0).amax(),
            d.fixed_rows::<12>(12).amax()
        );
        let f = hyq.feet_positions(&st.x);
        let flat: Vec<f64> = f.iter().flat_map(|v| [v[0], v[1], v[2]]).collect();
        let _ = writeln!(feet, "{},{},{}", st.t, st.mode.0, join(&flat));
    }
    let mut mpc = String::from(
        "call,t,tf,solve_ms,status,iterations,cost,alpha,partitioned,lqr_terminal,fallback_partitioned_to_sequential,fallback_no_previous_value,fallback_hamiltonian_to_gauss_newton,error\n",
    );
    for c in &log.calls {
        let _ = writeln!(
            mpc,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            c.call,
            c.t,
            c.tf,
            c.solve_ms,
            c.status.map_or("failed".to_string(), |s| format!("{s:?}")),
            c.iterations,
            c.cost,
            c.alpha,
            c.partitioned,
            c.lqr_terminal,
            c.fallbacks.partitioned_to_sequential,
            c.fallbacks.no_previous_value,
            c.fallbacks.hamiltonian_to_gauss_newton,
            c.error.as_ref().map_or(String::new(), |e| format!(
                "\"{}\"",
                e.to_string().replace('"', "'")
            ))
        );
    }
    write(dir, "state.csv", &state)?;
    write(dir, "input.csv", &input)?;
    write(dir, "applied.csv", &applied)?;
    write(dir, "feet.csv", &feet)?;
    write(dir, "mpc.csv", &mpc)?;
    Ok(())
}

fn series(log: &RunLog, f: impl Fn(&crate::runtime::StepLog) -> f64) -> Vec<(f64, f64)> {
    log.steps.iter().map(|st| (st.t, f(st))).collect()
}

fn plot_com(dir: &Path, log: &RunLog) -> Result<(), ReportError> {
    let pair = |label: &str, idx: usize, scale: f64| Panel {
        y_label: label.to_string(),
        curves: vec![
            Curve::new("planned", series(log, |s| s.planned_x[idx] * scale)).dashed(),
            Curve::new("actual", series(log, |s| s.x[idx] * scale)).color(1),
        ],
        spans: stance_spans(log, Leg::Lf, "LF in stance"),
        ..Panel::default()
    };
    figure(
        &dir.join("com.svg"),
        &Figure {
            title: "CoM position and base orientation: planned vs actual".into(),
            x_label: "t [s]".into(),
            panels: vec![
                pair("CoM x [m]", 3, 1.0),
                pair("CoM y [m]", 4, 1.0),
                pair("roll [°]", 2, 180.0 / std::f64::consts::PI),
                pair("pitch [°]", 1, 180.0 / std::f64::consts::PI),
            ],
            panel_height: 220,
            ..Figure::default()
        },
    )?;
    Ok(())
}

fn plot_forces(dir: &Path, log: &RunLog, hyq: &Hyq) -> Result<(), ReportError> {
    let weight = hyq.mass() * hyq.settings().gravity;
    let mut panels = Vec::new();
    for (leg, name) in [(Leg::Lf, "LF"), (Leg::Rh, "RH")] {
        let i = 3 * leg.index();
        for (axis, a) in [("z", 2), ("y", 1)] {
            panels.push(Panel {
                y_label: format!("{name} λ_{axis} [N]"),
                curves: vec![
                    Curve::new("planned", series(log, |s| s.planned_u[i + a]))
                        .dashed()
                        .color(3),
                    Curve::new("applied", series(log, |s| s.applied[i + a])).color(2),
                ],
                spans: stance_spans(log, leg, &format!("{name} stance")),
                hlines: if a == 2 {
                    vec![HLine {
                        y: 0.5 * weight,
                        label: "½ weight (M g / 2)".into(),
                    }]
                } else {
                    Vec::new()
                },
                ..Panel::default()
            });
        }
    }
    figure(
        &dir.join("forces.svg"),
        &Figure {
            title: "contact forces of LF and RH: planned vs applied (world frame)".into(),
            x_label: "t [s]".into(),
            panels,
            panel_height: 220,
            ..Figure::default()
        },
    )?;
    Ok(())
}

fn plot_overhead(dir: &Path, log: &RunLog) -> Result<(), ReportError> {
    let mut curves = vec![Curve::new(
        "executed CoM path",
        log.steps.iter().map(|s| (s.x[3], s.x[4])).collect(),
    )
    .color(1)
    .width(3)];
    // Every 6th plan, its first half (as in the paper's Fig. 5).
    for (k, p) in log.plans.iter().enumerate().filter(|(k, _)| k % 6 == 0) {
        let tr = &p.trajectory;
        let half = 0.5 * (p.t0 + p.tf);
        let pts: Vec<(f64, f64)> = tr
            .times
            .iter()
            .zip(&tr.states)
            .filter(|(t, _)| **t <= half)
            .map(|(_, x)| (x[3], x[4]))
            .collect();
        curves.push(
            Curve::new(if k == 0 { "MPC plans (first half)" } else { "" }, pts)
                .dashed()
                .width(1),
        );
    }
    figure(
        &dir.join("overhead.svg"),
        &Figure {
            title: "overhead CoM path and the successive MPC plans".into(),
            x_label: "x [m]".into(),
            panels: vec![Panel {
                y_label: "y [m]".into(),
                curves,
                equal_aspect: true,
                ..Panel::default()
            }],
            panel_height: 600,
            ..Figure::default()
        },
    )?;
    Ok(())
}

fn plot_push(dir: &Path, log: &RunLog, hyq: &Hyq, push: Push) -> Result<(), ReportError> {
    let (a, b) = (push.start - 0.5, push.start + push.duration + 2.5);
    let shade = vec![Span {
        x0: push.start,
        x1: push.start + push.duration,
        label: format!("push {:.0} N", push.magnitude),
        strong: true,
    }];
    let lh = 3 * Leg::Lh.index();
    let window = |v: Vec<(f64, f64)>| -> Vec<(f64, f64)> {
        v.into_iter().filter(|p| p.0 >= a && p.0 <= b).collect()
    };
    let foot = |k: usize| {
        window(
            log.steps
                .iter()
                .map(|s| (s.t, hyq.feet_positions(&s.x)[Leg::Lh.index()][k]))
                .collect(),
        )
    };
    let mut lh_stance = stance_spans(log, Leg::Lh, "LH stance");
    lh_stance.extend(shade.clone());
    let panels = vec![
        Panel {
            y_label: "CoM velocity [m/s]".into(),
            curves: vec![
                Curve::new("v_x", window(series(log, |s| s.x[9]))),
                Curve::new("v_y", window(series(log, |s| s.x[10]))).color(1),
            ],
            spans: shade.clone(),
            ..Panel::default()
        },
        Panel {
            y_label: "LH contact force [N]".into(),
            curves: vec![
                Curve::new("λ_x applied", window(series(log, |s| s.applied[lh]))),
                Curve::new("λ_y applied", window(series(log, |s| s.applied[lh + 1]))).color(1),
                Curve::new("λ_y planned", window(series(log, |s| s.planned_u[lh + 1])))
                    .color(3)
                    .dashed(),
            ],
            spans: lh_stance.clone(),
            ..Panel::default()
        },
        Panel {
            y_label: "LH foot position [m]".into(),
            curves: vec![Curve::new("x", foot(0)), Curve::new("y", foot(1)).color(1)],
            spans: lh_stance,
            ..Panel::default()
        },
    ];
    figure(
        &dir.join("push.svg"),
        &Figure {
            title: "around the push: CoM velocity, LH contact force and foot position".into(),
            x_label: "t [s]".into(),
            panels,
            panel_height: 240,
            x_range: Some((a, b)),
            ..Figure::default()
        },
    )?;
    Ok(())
}

fn plot_feet(dir: &Path, log: &RunLog, hyq: &Hyq) -> Result<(), ReportError> {
    let feet: Vec<[nalgebra::Vector3<f64>; 4]> =
        log.steps.iter().map(|s| hyq.feet_positions(&s.x)).collect();
    let mut panels = Vec::new();
    for (leg, name) in [
        (Leg::Lf, "LF"),
        (Leg::Rf, "RF"),
        (Leg::Lh, "LH"),
        (Leg::Rh, "RH"),
    ] {
        for (axis, k) in [("x", 0), ("z", 2)] {
            let pts = log
                .steps
                .iter()
                .zip(&feet)
                .map(|(s, f)| (s.t, f[leg.index()][k]))
                .collect();
            panels.push(Panel {
                y_label: format!("{name} foot {axis} [m]"),
                curves: vec![Curve::new(format!("{name} {axis}"), pts).color(leg.index())],
                spans: stance_spans(log, leg, "stance"),
                ..Panel::default()
            });
        }
    }
    figure(
        &dir.join("feet.svg"),
        &Figure {
            title: "foot positions (world), stance shaded".into(),
            x_label: "t [s]".into(),
            panels,
            panel_height: 160,
            ..Figure::default()
        },
    )?;
    Ok(())
}
