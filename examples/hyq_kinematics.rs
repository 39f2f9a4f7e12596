//! Quadruped kinematics at one joint configuration, printed as one JSON object in the layout of
//! a configuration in `ocs-models/data/hyq/reference.json` (plus `total_mass` and the joint
//! mapping `joints`), so it can be compared with Pinocchio or any other rigid-body library.
//! Which URDF joint was taken as which leg joint, with its limits, goes to stderr as a table.
//!
//! ```text
//! cargo run --release --example hyq_kinematics -- \
//!     --q=-0.2,0.75,-1.5,-0.2,0.75,-1.5,-0.2,-0.75,1.5,-0.2,-0.75,1.5
//! cargo run --release --example hyq_kinematics -- --urdf go1.urdf \
//!     --feet FL_foot,FR_foot,RL_foot,RR_foot
//! ```
//!
//! Defaults: without `--urdf`, the embedded HyQ with its base link, feet and standing angles.
//! With `--urdf`, nothing of HyQ's is assumed: `--feet` is required (the error lists the
//! candidate links, in the right order when it can tell), the base defaults to the URDF's root
//! link (below a floating joint if the root is a `world` link) and `q` to the middle of each
//! joint's URDF limits, each default noted on stderr. `--q` outside the URDF limits is an
//! error naming the joint. Feet in the wrong order or naming the knee link are rejected by the
//! library's checks. See `docs/own_quadruped.md`.

use clap::Parser;
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use ocs_models::legged::{
    foot_candidates, KinematicsError, Leg, LegFrames, QuadrupedKinematics, UrdfRobot,
    HYQ_STANDING_Q, HYQ_URDF,
};
use serde_json::{json, Map, Value};
use std::error::Error;
use std::fmt::{self, Write as _};
use std::io::{self, Write};
use std::path::PathBuf;

/// Foot positions and Jacobians, CoM, composite inertia and centroidal momentum matrix of a
/// quadruped (HyQ by default), base frame, as JSON on stdout; the joint mapping on stderr.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// The 12 joint angles [rad], comma-separated, ordered LF, RF, LH, RH × (HAA, HFE, KFE).
    /// Default: HyQ standing for the embedded HyQ; with --urdf, the middle of each joint's
    /// URDF limits (0 for continuous joints). Checked against the URDF limits.
    #[arg(long, allow_hyphen_values = true)]
    q: Option<String>,
    /// A quadruped URDF file (default: the embedded HyQ description).
    #[arg(long)]
    urdf: Option<PathBuf>,
    /// Base link name; all output is in its frame (x forward, y left, z up). Default:
    /// `base_link` for HyQ; with --urdf, the URDF's root link (the link below a floating joint
    /// when the root is a `world` link).
    #[arg(long)]
    base: Option<String>,
    /// Foot link names (contact points), comma-separated, in the order LF,RF,LH,RH. Default
    /// for HyQ: lf_foot,rf_foot,lh_foot,rh_foot; required with --urdf.
    #[arg(long, value_delimiter = ',')]
    feet: Option<Vec<String>>,
    /// Evaluate a --q outside the URDF joint limits instead of rejecting it (warns on stderr).
    #[arg(long)]
    ignore_limits: bool,
}

/// A command-line error; its `Debug` (what a failing `main` prints) is the plain message.
struct CliError(String);

impl fmt::Debug for CliError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl fmt::Display for CliError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl Error for CliError {}

impl From<fmt::Error> for CliError {
    fn from(e: fmt::Error) -> Self {
        CliError(e.to_string())
    }
}

/// Parses `q1,...,q12` into the joint vector.
fn parse_q(text: &str) -> Result<SVector<f64, 12>, CliError> {
    let values = text
        .split(',')
        .map(|s| {
            s.trim()
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| CliError(format!("--q: `{}` is not a finite number", s.trim())))
        })
        .collect::<Result<Vec<f64>, CliError>>()?;
    if values.len() != 12 {
        return Err(CliError(format!(
            "--q: expected 12 comma-separated joint angles \
             (LF, RF, LH, RH x HAA, HFE, KFE), got {}",
            values.len()
        )));
    }
    Ok(SVector::from_column_slice(&values))
}

/// The error for `--urdf` without `--feet`: the leaf links three joints below the base, in the
/// order LF, RF, LH, RH when the library's leg-order check can tell it.
fn feet_required(robot: &UrdfRobot, base: &str) -> CliError {
    let candidates = match foot_candidates(robot, base) {
        Ok(c) => c,
        Err(e) => return CliError(e.to_string()),
    };
    let mut msg = String::from(
        "--feet is required with --urdf (the default names are HyQ's): give the foot links, \
         comma-separated, in the order LF,RF,LH,RH",
    );
    if candidates.is_empty() {
        msg += &format!("; no leaf link hangs three revolute joints below `{base}`");
        return CliError(msg);
    }
    msg += &format!(
        "; leaf links three revolute joints below `{base}`: {}",
        candidates.join(", ")
    );
    if let Ok(feet) = <[String; 4]>::try_from(candidates) {
        let frames = LegFrames {
            base: base.to_owned(),
            feet: feet.clone(),
        };
        let ordered = match QuadrupedKinematics::from_urdf(robot, &frames) {
            Ok(_) => Some(feet),
            Err(KinematicsError::LegOrder { suggested, .. }) => Some(suggested),
            Err(_) => None,
        };
        if let Some(f) = ordered {
            msg += &format!("; by hip position: --feet {}", f.join(","));
        }
    }
    CliError(msg)
}

/// Writes `text`; a closed reader (`BrokenPipe`, e.g. `| head`) is a quiet success, so the
/// program ends without a panic or a message.
fn emit(out: &mut impl Write, text: &str) -> io::Result<()> {
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() == io::ErrorKind::BrokenPipe => Ok(()),
        other => other,
    }
}

fn rows(m: &Matrix3<f64>) -> Value {
    json!((0..3)
        .map(|r| (0..3).map(|c| m[(r, c)]).collect::<Vec<f64>>())
        .collect::<Vec<_>>())
}

fn vector(v: &Vector3<f64>) -> Value {
    json!([v[0], v[1], v[2]])
}

/// `{lf: 3×3 rows, rf: ..., lh: ..., rh: ...}` from the 3×12 matrix's per-leg blocks.
fn by_leg(m: &SMatrix<f64, 3, 12>) -> Value {
    let mut out = Map::new();
    for leg in Leg::ALL {
        let block: Matrix3<f64> = m.fixed_view::<3, 3>(0, 3 * leg.index()).into_owned();
        out.insert(leg.name().into(), rows(&block));
    }
    Value::Object(out)
}

/// A limit for JSON: `null` for ±∞.
fn finite_or_null(x: f64) -> Value {
    if x.is_finite() {
        json!(x)
    } else {
        Value::Null
    }
}

/// `x` for printing with 3 decimals: below 5e-4 in magnitude it is 0 (no `-0.000`).
fn clean(x: f64) -> f64 {
    if x.abs() < 5e-4 {
        0.0
    } else {
        x
    }
}

/// The human-readable summary for stderr: robot, frames, where `q` came from, and per joint
/// its role, axis, limits and angle.
fn summary(
    kin: &QuadrupedKinematics,
    q: &SVector<f64, 12>,
    notes: &[String],
) -> Result<String, fmt::Error> {
    let mut s = String::new();
    writeln!(
        s,
        "robot `{}`: base link `{}`, total mass {:.3} kg, feet (LF, RF, LH, RH) {}",
        kin.robot_name(),
        kin.base_link(),
        kin.total_mass(),
        kin.foot_links().join(", ")
    )?;
    for n in notes {
        writeln!(s, "note: {n}")?;
    }
    let mapping = kin.joint_mapping();
    let width = mapping
        .iter()
        .map(|j| j.name.len())
        .max()
        .unwrap_or(5)
        .max(5);
    writeln!(
        s,
        "leg role  {:<width$}  {:<24}   {:<20}  q [rad]",
        "joint", "axis (base, q = 0)", "limits [rad]"
    )?;
    for j in &mapping {
        let limits = if j.continuous {
            "continuous".to_owned()
        } else {
            format!("[{:+.4}, {:+.4}]", j.limits.lower, j.limits.upper)
        };
        writeln!(
            s,
            "{:<3} {:<4}  {:<width$}  ({:+.3}, {:+.3}, {:+.3})   {:<20}  {:+.4}",
            j.leg.name(),
            j.role.name(),
            j.name,
            clean(j.axis.x),
            clean(j.axis.y),
            clean(j.axis.z),
            limits,
            q[j.index]
        )?;
    }
    Ok(s)
}

fn main() -> Result<(), Box<dyn Error>> {
    let args = Args::parse();
    let robot = match &args.urdf {
        Some(path) => UrdfRobot::from_file(path),
        None => UrdfRobot::parse(HYQ_URDF),
    }
    .map_err(|e| CliError(e.to_string()))?;
    let own = args.urdf.is_some();
    let mut notes = Vec::new();

    let base = match (&args.base, own) {
        (Some(b), _) => b.clone(),
        (None, false) => LegFrames::default().base,
        (None, true) => {
            let b = robot.links()[robot.floating_base()].name.clone();
            notes.push(format!("no --base: using the URDF's root link `{b}`"));
            b
        }
    };
    let feet: [String; 4] = match (&args.feet, own) {
        (Some(f), _) => f.clone().try_into().map_err(|f: Vec<String>| {
            CliError(format!(
                "--feet: expected 4 comma-separated link names (LF,RF,LH,RH), got {}",
                f.len()
            ))
        })?,
        (None, false) => LegFrames::default().feet,
        (None, true) => return Err(feet_required(&robot, &base).into()),
    };
    let frames = LegFrames { base, feet };
    let kin =
        QuadrupedKinematics::from_urdf(&robot, &frames).map_err(|e| CliError(e.to_string()))?;

    let q = match (&args.q, own) {
        (Some(text), _) => parse_q(text)?,
        (None, false) => {
            notes.push("no --q: HyQ standing angles".into());
            SVector::from(HYQ_STANDING_Q)
        }
        (None, true) => {
            notes.push(
                "no --q: the middle of each joint's URDF limits (0 for continuous joints), \
                 not a standing pose"
                    .into(),
            );
            kin.middle_of_limits()
        }
    };
    if let Err(e) = kin.check_joint_limits(&q) {
        if !args.ignore_limits {
            return Err(CliError(format!("--q: {e}")).into());
        }
        notes.push(format!("--ignore-limits: {e}"));
    }

    let t = kin.terms(&q);
    let mut q_by_leg = Map::new();
    let mut feet_out = Map::new();
    for leg in Leg::ALL {
        let l = leg.index();
        q_by_leg.insert(
            leg.name().into(),
            json!([q[3 * l], q[3 * l + 1], q[3 * l + 2]]),
        );
        feet_out.insert(
            leg.name().into(),
            json!({ "pos_base": vector(&t.feet_pos[l]), "jac_base": rows(&t.feet_jac[l]) }),
        );
    }
    let joints: Vec<Value> = kin
        .joint_mapping()
        .iter()
        .map(|j| {
            json!({
                "leg": j.leg.name(),
                "role": j.role.name(),
                "name": j.name,
                "continuous": j.continuous,
                "lower": finite_or_null(j.limits.lower),
                "upper": finite_or_null(j.limits.upper),
                "origin_base_q0": vector(&j.position),
                "axis_base_q0": vector(&j.axis),
            })
        })
        .collect();
    let out = json!({
        "name": "cli",
        "robot": kin.robot_name(),
        "base": kin.base_link(),
        "joints": joints,
        "q_by_leg": q_by_leg,
        "q_lf_rf_lh_rh": q.iter().copied().collect::<Vec<f64>>(),
        "feet": feet_out,
        "com_base": vector(&t.com),
        "composite_inertia_about_com_base": rows(&t.inertia),
        "Ag_angular_joints_by_leg": by_leg(&t.a_angular),
        "Ag_linear_joints_by_leg": by_leg(&t.a_linear),
        "total_mass": kin.total_mass(),
    });

    let report = summary(&kin, &q, &notes).map_err(CliError::from)?;
    emit(&mut io::stderr().lock(), &report)?;
    let mut text = serde_json::to_string_pretty(&out)?;
    text.push('\n');
    emit(&mut io::stdout().lock(), &text)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A writer whose reader has gone, or that fails otherwise.
    struct Closed(io::ErrorKind);

    impl Write for Closed {
        fn write(&mut self, _: &[u8]) -> io::Result<usize> {
            Err(self.0.into())
        }
        fn flush(&mut self) -> io::Result<()> {
            Err(self.0.into())
        }
    }

    #[test]
    fn a_closed_pipe_is_a_quiet_success_other_errors_are_not() {
        assert!(emit(&mut Closed(io::ErrorKind::BrokenPipe), "{}\n").is_ok());
        let e = emit(&mut Closed(io::ErrorKind::PermissionDenied), "{}\n").unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::PermissionDenied);
        let mut buf = Vec::new();
        emit(&mut buf, "abc\n").unwrap();
        assert_eq!(buf, b"abc\n");
    }

    #[test]
    fn q_needs_twelve_finite_numbers() {
        assert!(parse_q(&["0.1"; 12].join(",")).is_ok());
        assert!(parse_q(&["0.1"; 11].join(","))
            .unwrap_err()
            .0
            .contains("got 11"));
        assert!(parse_q("nan,0,0,0,0,0,0,0,0,0,0,0")
            .unwrap_err()
            .0
            .contains("`nan`"));
    }

    #[test]
    fn missing_feet_error_suggests_hyq_feet_in_order() {
        let robot = UrdfRobot::parse(HYQ_URDF).unwrap();
        let msg = feet_required(&robot, "base_link").0;
        assert!(
            msg.contains("--feet lf_foot,rf_foot,lh_foot,rh_foot"),
            "{msg}"
        );
    }

    #[test]
    fn summary_names_every_joint() {
        let kin = QuadrupedKinematics::hyq();
        let s = summary(&kin, &SVector::from(HYQ_STANDING_Q), &[]).unwrap();
        for j in kin.joint_names() {
            assert!(s.contains(j), "{j} missing from\n{s}");
        }
    }
}
