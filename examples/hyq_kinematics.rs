//! Quadruped kinematics at one joint configuration, printed as one JSON object in the layout of
//! a configuration in `ocs-models/data/hyq/reference.json` (plus `total_mass`), so it can be
//! compared with Pinocchio or any other rigid-body library.
//!
//! ```text
//! cargo run --release --example hyq_kinematics -- \
//!     --q=-0.2,0.75,-1.5,-0.2,0.75,-1.5,-0.2,-0.75,1.5,-0.2,-0.75,1.5
//! cargo run --release --example hyq_kinematics -- --urdf my_robot.urdf \
//!     --base base --feet LF_FOOT,RF_FOOT,LH_FOOT,RH_FOOT
//! ```
//!
//! Without `--q` the HyQ standing configuration is used.

use clap::Parser;
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use ocs_models::legged::{Leg, LegFrames, QuadrupedKinematics, HYQ_STANDING_Q, HYQ_URDF};
use serde_json::{json, Map, Value};
use std::error::Error;
use std::fmt;
use std::path::PathBuf;

/// Foot positions and Jacobians, CoM, composite inertia and centroidal momentum matrix of a
/// quadruped (HyQ by default), base frame, as JSON on stdout.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// The 12 joint angles [rad], comma-separated, ordered LF, RF, LH, RH × (HAA, HFE, KFE).
    /// Default: HyQ standing.
    #[arg(long, allow_hyphen_values = true)]
    q: Option<String>,
    /// A quadruped URDF file (default: the embedded HyQ description).
    #[arg(long)]
    urdf: Option<PathBuf>,
    /// Base link name.
    #[arg(long, default_value = "base_link")]
    base: String,
    /// Foot link names, comma-separated, LF,RF,LH,RH.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "lf_foot,rf_foot,lh_foot,rh_foot"
    )]
    feet: Vec<String>,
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

fn main() -> Result<(), Box<dyn Error>> {
    let args = Args::parse();
    let q = match &args.q {
        Some(text) => parse_q(text)?,
        None => SVector::from(HYQ_STANDING_Q),
    };
    let feet: [String; 4] = args.feet.clone().try_into().map_err(|f: Vec<String>| {
        format!(
            "--feet: expected 4 comma-separated link names, got {}",
            f.len()
        )
    })?;
    let frames = LegFrames {
        base: args.base.clone(),
        feet,
    };
    let kin = match &args.urdf {
        Some(path) => QuadrupedKinematics::from_urdf_file(path, &frames),
        None => QuadrupedKinematics::from_urdf_str(HYQ_URDF, &frames),
    }
    .map_err(|e| CliError(e.to_string()))?;
    let t = kin.terms(&q);

    let mut q_by_leg = Map::new();
    let mut feet = Map::new();
    for leg in Leg::ALL {
        let l = leg.index();
        q_by_leg.insert(
            leg.name().into(),
            json!([q[3 * l], q[3 * l + 1], q[3 * l + 2]]),
        );
        feet.insert(
            leg.name().into(),
            json!({ "pos_base": vector(&t.feet_pos[l]), "jac_base": rows(&t.feet_jac[l]) }),
        );
    }
    let out = json!({
        "name": "cli",
        "q_by_leg": q_by_leg,
        "q_lf_rf_lh_rh": q.iter().copied().collect::<Vec<f64>>(),
        "feet": feet,
        "com_base": vector(&t.com),
        "composite_inertia_about_com_base": rows(&t.inertia),
        "Ag_angular_joints_by_leg": by_leg(&t.a_angular),
        "Ag_linear_joints_by_leg": by_leg(&t.a_linear),
        "total_mass": kin.total_mass(),
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
