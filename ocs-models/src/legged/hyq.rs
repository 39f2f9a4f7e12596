//! HyQ as a switched system: CoM dynamics plus full kinematics (the paper, section III-B),
//! 24 states, 24 inputs, contact constraints per mode, and the tracking cost of section IV-A.
//!
//! Two implementations of one model: [`Hyq`], hand-written and structure-exploiting (the one
//! to solve with), and [`HyqReference`], the same functions written once
//! in scalar-generic code for the `#[system]` macro (exact dual-number derivatives, slow), the
//! ground truth the tests hold [`Hyq`] to.
//!
//! # State, input, frames
//!
//! ```text
//! x = [θ, p, ω, v, q] ∈ ℝ²⁴         u = [λ_LF, λ_RF, λ_LH, λ_RH, q̇] ∈ ℝ²⁴
//! ```
//!
//! - `θ = (ψ, ϑ, φ)`: ZYX Euler angles (yaw, pitch, roll) of the base,
//!   `R(θ) = Rz(ψ) Ry(ϑ) Rx(φ)` maps base to world ([`euler`](super::euler)).
//! - `p`: whole-body CoM position, world frame.
//! - `ω`: the CoM ("average", locked-body) angular velocity, **base frame**:
//!   `ω = I_c(q)⁻¹ h_B` with `h_B` the angular momentum about the CoM in base axes.
//! - `v`: CoM linear velocity, **world frame**.
//! - `q`, `q̇`: joint angles and velocities, legs LF, RF, LH, RH × (HAA, HFE, KFE).
//! - `λ_i`: contact force on foot `i`, **world frame**.
//! - Kinematic terms in the base frame with the base at rest
//!   ([`kinematics`](super::kinematics)): feet `p_{f,i}(q)`, CoM `c(q)`, composite inertia
//!   `I_c(q)` about the CoM, `A_ang(q)`, `A_lin(q) = M ∂c/∂q`, `J^ω_com = I_c⁻¹ A_ang`;
//!   `r_i = p_{f,i} − c`.
//!
//! # Flow map, from momentum balance
//!
//! The base turns at `ω_B` (base frame). Joint motion adds angular momentum `A_ang q̇` about
//! the CoM, so `h_B = I_c ω_B + A_ang q̇ = I_c (ω_B + J^ω_com q̇)`; with `ω := I_c⁻¹ h_B`,
//!
//! ```text
//! ω_B = ω − J^ω_com(q) q̇,        θ̇ = T(θ) ω_B                                   (1)
//! ```
//!
//! Gravity has no moment about the CoM, so the world-frame angular momentum obeys
//! `ḣ_W = Σ_i (R r_i) × λ_i`. With `h_W = R h_B` and `Ṙ = R [ω_B]×`,
//! `ḣ_B = Rᵀ ḣ_W − ω_B × h_B`, and `ḣ_B = d/dt (I_c ω) = İ_c ω + I_c ω̇`:
//!
//! ```text
//! ω̇ = I_c⁻¹ [ Σ_i r_i × (Rᵀ λ_i) − İ_c(q, q̇) ω − ω_B × (I_c ω) ],   İ_c = Σ_k q̇_k ∂I_c/∂q_k   (2)
//! ```
//!
//! Linear momentum `M ṗ` with world-frame `v = ṗ`: `M v̇ = M g + Σ_i λ_i`, `g = (0, 0, −g)`:
//!
//! ```text
//! ṗ = v,      v̇ = g + (1/M) Σ_i λ_i,      q̇ = u_q̇                                  (3)
//! ```
//!
//! The sums run over all four feet (the flow does not depend on the mode); swing feet have
//! `λ_i = 0` by constraint.
//!
//! **Choices where the printed equation is ambiguous.** (a) The paper prints `+İ(q, u)` in the
//! `ω̇` row; momentum balance gives `−İ_c ω` (an inertia rate times the angular velocity), used
//! here, exact. (b) The gyroscopic term is `ω_B × I_c ω` with the *base* angular velocity
//! `ω_B = ω − J^ω q̇` (the frame of `h_B` turns with the base); the printed `ω × I ω` is the
//! special case `q̇ = 0`. (c) `ω` is in the base frame (as `T` and `I_c(q)` are), as printed.
//! (d) `v` and `λ` are in the world frame, where the printed `ṗ = R v`, `v̇ = g(θ) + Σλ/m` uses
//! body axes: in body axes the exact equation needs the transport term `−ω_B × v` (dropped in
//! the print), and world-frame forces make the contact constraints (unilateral, friction
//! cone about a world-fixed terrain normal) and the gravity-compensating input independent of
//! the orientation. With these choices (1)–(3) are exact for the centroidal model.
//!
//! # Constraints of a mode
//!
//! A mode is the set of feet in contact, bit `i` = leg `i` ([`gait`](super::gait)). The world
//! velocity of foot `i` (its position is `p + R r_i`) is
//!
//! ```text
//! u_{f,i} = v + R [ ω_B × r_i + J_i q̇_i − A_lin q̇ / M ]
//! ```
//!
//! State-input equalities, per leg in leg order: a stance foot has `u_{f,i} = 0` (3 rows); a
//! swing foot has `n̂ · u_{f,i} = c(t)` (1 row, `c` the [`SwingProfile`] of its current swing,
//! looked up in the model's [`GaitSchedule`]) then `λ_i = 0` (3 rows). A mode with `s` swing
//! legs has `12 + s` equalities (at most [`HYQ_STATE_INPUT_CAPACITY`]).
//!
//! **Swing-foot tracking** ([`HyqSettings::swing_foothold_tracking`], off by default). A swing
//! foot then also has its world `x` and `y` velocity prescribed, `e_x · u_{f,i} = Δ_x σ̇(t)`,
//! `e_y · u_{f,i} = Δ_y σ̇(t)`, before its normal row: the foot moves by the planned step `Δ`
//! (lift-off point to foothold, [`StepPlan`], set by a planner such as the MPC; `Δ = 0` for a
//! swing the plan does not list) along the smooth profile of [`SwingProfile::step_rate`], and
//! touches down with zero horizontal speed. A swing leg has 6 rows, a mode with `s` swing legs
//! `12 + 3s` (at most [`HYQ_STATE_INPUT_CAPACITY_TRACKING`]). [`HyqReference`] implements it
//! too (and [`HyqSettings::stance_load_ramp`]).
//!
//! Inequalities `h ≥ 0`, in this order: per stance leg the unilateral constraint
//! `λ_n = n̂ · λ_i ≥ 0` and the smoothed friction cone
//! `μ λ_n − √(‖λ_i‖² − λ_n² + ε²) + ε ≥ 0` (exact cone for `ε → 0`; the smoothing widens it by at
//! most `ε` tangentially and keeps it differentiable at the apex); then per joint
//! `q_j − q_min ≥ 0`, `q_max − q_j ≥ 0`, then `q̇_max − q̇_j ≥ 0`, `q̇_max + q̇_j ≥ 0` (URDF
//! limits, each family switchable, infinite limits skipped). At most
//! [`HYQ_INEQUALITY_CAPACITY`].
//!
//! # Cost
//!
//! `L = ½‖x − x_d‖²_Q + ½‖u − u_d(σ)‖²_R` and `Φ = ½‖x − x_d‖²_{Q_f}` at the end of every mode
//! ([`cost`](super::cost)), with the gravity-compensating input `u_d(σ)`: each of the `n`
//! stance feet carries `M g / n` straight up, zero joint velocities. [`Hyq`] returns the exact
//! (constant) Hessians; the reference uses the least-squares form, whose Gauss-Newton Hessian
//! is exact for this quadratic.
//!
//! # Derivatives of the fast model
//!
//! [`Hyq`] assembles the LQ model analytically: the inputs enter (1)–(3) and the equalities
//! affinely, `R(θ)` and `T(θ)` have closed-form derivatives, and the joint-angle derivatives
//! of the kinematics come from [`centroidal`](super::centroidal) (per-leg three-direction jets,
//! exact second derivatives). No heap allocation.

use super::centroidal::{Centroidal, CentroidalSecond, CentroidalTerms};
use super::cost::{HyqWeights, WeightsError};
use super::euler::{euler_maps, euler_rates_jacobian};
use super::gait::{ContactFlags, Gait, GaitError, GaitSchedule};
use super::kinematics::{Leg, QuadrupedKinematics, HYQ_STANDING_Q};
use super::swing::SwingProfile;
use super::HyqReference;
use nalgebra::{DVector, Matrix3, SMatrix, SVector, Vector3};
use ocs_core::{
    ConstraintCapacities, CostQuadratic, FlowLinear, InequalityLq, LqPoint, Mode, ModeSchedule,
    ModelError, Problem, ProblemError, ScheduleError, StateInputEqualityLq, SwitchedSystem,
    TerminalQuadratic,
};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;
use thiserror::Error;

/// Number of states of the HyQ model.
pub const HYQ_NX: usize = 24;
/// Number of inputs of the HyQ model.
pub const HYQ_NU: usize = 24;
/// Most state-input equalities of any mode (four swing legs: 4 × 4).
pub const HYQ_STATE_INPUT_CAPACITY: usize = 16;
/// Most state-input equalities of any mode with swing-foot tracking (four swing legs: 4 × 6).
pub const HYQ_STATE_INPUT_CAPACITY_TRACKING: usize = 24;
/// Most inequalities of any mode (4 × 2 contact + 24 position + 24 velocity limits).
pub const HYQ_INEQUALITY_CAPACITY: usize = 56;

/// Why a HyQ model could not be built or used.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum HyqError {
    /// A setting is out of range.
    #[error("setting `{field}` {reason}")]
    InvalidSetting {
        /// The field.
        field: &'static str,
        /// What is wrong.
        reason: &'static str,
    },
    /// A weight is invalid.
    #[error(transparent)]
    Weights(#[from] WeightsError),
    /// A gait or gait schedule is invalid.
    #[error(transparent)]
    Gait(#[from] GaitError),
    /// The gait schedule did not expand into a mode schedule.
    #[error(transparent)]
    Schedule(#[from] ScheduleError),
    /// The optimal control problem was rejected.
    #[error(transparent)]
    Problem(#[from] ProblemError),
    /// The settings TOML does not parse.
    #[error("settings TOML: {0}")]
    Toml(String),
    /// A settings file could not be read.
    #[error("cannot read settings file {path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        message: String,
    },
}

/// Model and task settings (TOML: `data/hyq/task.toml` holds the defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HyqSettings {
    /// Gravitational acceleration `g` \[m/s²\], along `−z` of the world. Default 9.81.
    pub gravity: f64,
    /// Friction coefficient `μ` of the friction cone. Default 0.7.
    pub friction_coefficient: f64,
    /// Smoothing `ε` of the friction cone \[N\]: larger is smoother near zero tangential force
    /// and more permissive there (by at most `ε`). The cone is OCS2's
    /// `μ λ_n − √(‖λ_t‖² + ε²)` shifted by `+ε` so that it still contains `λ = 0`. Default 5.
    pub friction_regularization: f64,
    /// Apex height of the swing profile \[m\]. Default 0.1.
    pub swing_height: f64,
    /// Terrain normal `n̂` in the world (normalised on use): the direction of the swing
    /// profile, the unilateral constraint and the friction cone. Default `(0, 0, 1)`.
    pub contact_normal: [f64; 3],
    /// Enforce the URDF joint position limits. Default true.
    pub joint_position_limits: bool,
    /// Enforce the URDF joint velocity limits on `q̇`. Default true.
    pub joint_velocity_limits: bool,
    /// Joint angles of the standing configuration (the default goal) \[rad\]. Default
    /// [`HYQ_STANDING_Q`].
    pub standing_joint_angles: [f64; 12],
    /// Cost weights. Default: OCS2's 2017 HyQ task ([`HyqWeights::default`]).
    pub weights: HyqWeights,
    /// Prescribe the swing feet's horizontal velocity too, so that they move by the planned
    /// step ([`StepPlan`]) and land without horizontal speed (module docs). Costs the
    /// optimiser the freedom of the swing legs' joint velocities. Default false (the paper's
    /// model: the normal velocity only).
    pub swing_foothold_tracking: bool,
    /// Seconds before a lift-off from a stance the cost's desired input starts moving the
    /// load off the feet that will lift ([`Hyq::desired_input`]), e.g. 0.3 for trotting from
    /// standing without a leg's load jumping from a quarter to half of the weight. Default 0
    /// (off: the paper's cost).
    pub stance_load_ramp: f64,
}

impl Default for HyqSettings {
    fn default() -> Self {
        Self {
            gravity: 9.81,
            friction_coefficient: 0.7,
            friction_regularization: 5.0,
            swing_height: 0.1,
            contact_normal: [0.0, 0.0, 1.0],
            joint_position_limits: true,
            joint_velocity_limits: true,
            standing_joint_angles: HYQ_STANDING_Q,
            weights: HyqWeights::default(),
            swing_foothold_tracking: false,
            stance_load_ramp: 0.0,
        }
    }
}

impl HyqSettings {
    /// The settings the closed-loop MPC runs with by default (`ocs_mpc::MpcConfig`, the
    /// `hyq_trot`/`hyq_goto` examples and their tests): the defaults (the paper's model) plus
    /// swing-foot tracking, so that swing feet land on their footholds without horizontal
    /// speed, and a 0.3 s stance load ramp, so that trotting from standing unloads the lifting
    /// feet gradually.
    pub fn walking() -> Self {
        Self {
            swing_foothold_tracking: true,
            stance_load_ramp: 0.3,
            ..Self::default()
        }
    }

    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), HyqError> {
        let bad = |field, reason| Err(HyqError::InvalidSetting { field, reason });
        if !(self.gravity.is_finite() && self.gravity >= 0.0) {
            return bad("gravity", "must be finite and non-negative");
        }
        if !(self.friction_coefficient.is_finite() && self.friction_coefficient > 0.0) {
            return bad("friction_coefficient", "must be finite and positive");
        }
        if !(self.friction_regularization.is_finite() && self.friction_regularization > 0.0) {
            return bad("friction_regularization", "must be finite and positive");
        }
        if !(self.stance_load_ramp.is_finite() && self.stance_load_ramp >= 0.0) {
            return bad("stance_load_ramp", "must be finite and non-negative");
        }
        if !(self.swing_height.is_finite() && self.swing_height >= 0.0) {
            return bad("swing_height", "must be finite and non-negative");
        }
        let n = Vector3::from(self.contact_normal).norm();
        if !(n.is_finite() && n > 1e-9) {
            return bad("contact_normal", "must be a finite non-zero vector");
        }
        if self.standing_joint_angles.iter().any(|q| !q.is_finite()) {
            return bad("standing_joint_angles", "must be finite");
        }
        self.weights.validate()?;
        Ok(())
    }

    /// Parses settings from TOML (omitted fields keep their defaults) and validates them.
    pub fn from_toml_str(text: &str) -> Result<Self, HyqError> {
        let s: Self = toml::from_str(text).map_err(|e| HyqError::Toml(e.to_string()))?;
        s.validate()?;
        Ok(s)
    }

    /// Reads a settings TOML file.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self, HyqError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| HyqError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text)
    }

    /// The settings as TOML text.
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| unreachable!("settings serialise: {e}"))
    }
}

/// One planned swing of a leg: its lift-off and touch-down times and the horizontal step `Δ`
/// from the lift-off point to the foothold (world frame).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannedStep {
    /// Lift-off time \[s\] (as in the gait schedule).
    pub lift_off: f64,
    /// Touch-down time \[s\].
    pub touch_down: f64,
    /// Step `(Δx, Δy)` \[m\].
    pub step: [f64; 2],
}

/// The planned steps of each leg (swing-foot tracking); swings it does not list have `Δ = 0`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepPlan {
    /// Per leg (LF, RF, LH, RH), in any order.
    pub legs: [Vec<PlannedStep>; 4],
}

impl StepPlan {
    /// The step of the swing of `leg` that lifts off at `lift_off` (within 1e-6 s).
    pub fn step(&self, leg: Leg, lift_off: f64) -> Option<[f64; 2]> {
        self.legs[leg.index()]
            .iter()
            .find(|s| (s.lift_off - lift_off).abs() < 1e-6)
            .map(|s| s.step)
    }
}

/// Everything both HyQ implementations share, immutable.
#[derive(Debug)]
pub(crate) struct HyqCore {
    pub settings: HyqSettings,
    pub kinematics: QuadrupedKinematics,
    pub centroidal: Centroidal,
    pub mass: f64,
    pub gravity: Vector3<f64>,
    pub normal: Vector3<f64>,
    pub swing: SwingProfile,
    pub q_diag: SVector<f64, 24>,
    pub r_diag: SVector<f64, 24>,
    pub qf_diag: SVector<f64, 24>,
    pub lower: [f64; 12],
    pub upper: [f64; 12],
    pub velocity: [f64; 12],
    pub standing: SVector<f64, 24>,
}

impl HyqCore {
    fn new(kinematics: QuadrupedKinematics, settings: HyqSettings) -> Result<Self, HyqError> {
        settings.validate()?;
        let centroidal = Centroidal::new(&kinematics);
        let limits = kinematics.joint_limits();
        let q = SVector::<f64, 12>::from(settings.standing_joint_angles);
        let terms = kinematics.terms::<f64>(&q);
        // Base height that puts the feet on z = 0 on average, level base.
        let height = -terms.feet_pos.iter().map(|f| f[2]).sum::<f64>() / 4.0;
        let mut standing = SVector::<f64, 24>::zeros();
        for i in 0..3 {
            standing[3 + i] = terms.com[i];
        }
        standing[5] += height;
        standing.fixed_rows_mut::<12>(12).copy_from(&q);
        let w = &settings.weights;
        Ok(Self {
            mass: kinematics.total_mass(),
            gravity: Vector3::new(0.0, 0.0, -settings.gravity),
            normal: Vector3::from(settings.contact_normal).normalize(),
            swing: SwingProfile::new(settings.swing_height),
            q_diag: w.state.diagonal(),
            r_diag: w.input.diagonal(),
            qf_diag: w.final_state.diagonal(),
            lower: limits.map(|l| l.lower),
            upper: limits.map(|l| l.upper),
            velocity: limits.map(|l| l.velocity),
            standing,
            centroidal,
            kinematics,
            settings,
        })
    }

    /// `u_d(σ)`: `M g / n` up on each of the `n` stance feet, zero joint velocities.
    pub fn gravity_compensating_input(&self, mode: Mode) -> SVector<f64, 24> {
        let flags = ContactFlags::from_mode(mode);
        let n = flags.stance_count();
        let mut u = SVector::<f64, 24>::zeros();
        if n > 0 {
            let f = -self.gravity * (self.mass / n as f64);
            for leg in flags.stance_legs() {
                u.fixed_rows_mut::<3>(3 * leg.index()).copy_from(&f);
            }
        }
        u
    }

    /// Number of inequalities in a mode.
    pub fn inequality_count(&self, mode: Mode) -> usize {
        let mut n = 2 * ContactFlags::from_mode(mode).stance_count();
        for j in 0..12 {
            if self.settings.joint_position_limits {
                n +=
                    usize::from(self.lower[j].is_finite()) + usize::from(self.upper[j].is_finite());
            }
            if self.settings.joint_velocity_limits && self.velocity[j].is_finite() {
                n += 2;
            }
        }
        n
    }
}

/// Swing target `c(t)` of a swing leg from the gait schedule (0 where the schedule has no
/// swing of this leg at `t`).
pub(crate) fn swing_target(core: &HyqCore, gait: &GaitSchedule, leg: Leg, t: f64) -> f64 {
    swing_target_in(core, gait.swing_interval(leg, t), t)
}

/// [`swing_target`] from the swing interval ([`GaitSchedule::swing_interval`]) at `t`.
fn swing_target_in(core: &HyqCore, interval: Option<(f64, f64)>, t: f64) -> f64 {
    interval.map_or(0.0, |(lo, td)| core.swing.velocity(lo, td, t))
}

/// The horizontal velocity target `Δ σ̇(t)` of swing `leg` at `t` from the planned steps
/// (zero in stance, for an unplanned swing, or without tracking), world frame.
pub(crate) fn swing_horizontal_target(
    core: &HyqCore,
    gait: &GaitSchedule,
    steps: &StepPlan,
    leg: Leg,
    t: f64,
) -> [f64; 2] {
    if !core.settings.swing_foothold_tracking {
        return [0.0, 0.0];
    }
    swing_horizontal_target_in(core, steps, leg, gait.swing_interval(leg, t), t)
}

/// [`swing_horizontal_target`] from the swing interval at `t`, with tracking on.
fn swing_horizontal_target_in(
    core: &HyqCore,
    steps: &StepPlan,
    leg: Leg,
    interval: Option<(f64, f64)>,
    t: f64,
) -> [f64; 2] {
    match interval {
        Some((lo, td)) => {
            let d = steps.step(leg, lo).unwrap_or([0.0, 0.0]);
            let r = core.swing.step_rate(lo, td, t);
            [d[0] * r, d[1] * r]
        }
        None => [0.0, 0.0],
    }
}

/// The cost's desired input `u_d(σ, t)` of [`Hyq::desired_input`].
pub(crate) fn desired_input(
    core: &HyqCore,
    gait: &GaitSchedule,
    mode: Mode,
    t: f64,
) -> SVector<f64, 24> {
    let ud = core.gravity_compensating_input(mode);
    let ramp = core.settings.stance_load_ramp;
    if ramp <= 0.0 {
        return ud;
    }
    let phase = gait.phase_at(t);
    let left = phase.end - t;
    if !(left.is_finite() && left < ramp) {
        return ud;
    }
    let next = gait.mode_at(phase.end);
    // Only lift-offs: the next stance set inside the current one, and smaller.
    if next.0 & !mode.0 != 0 || next == mode || next.0 == 0 {
        return ud;
    }
    let s = (1.0 - left / ramp).clamp(0.0, 1.0);
    // Smoothstep: the blend starts and ends with zero rate.
    let w = s * s * (3.0 - 2.0 * s);
    ud * (1.0 - w) + core.gravity_compensating_input(next) * w
}

/// HyQ, fast: the switched model of the [module docs](self) with hand-assembled derivatives.
///
/// Immutable, `Send + Sync`, cheap to clone (two `Arc`s and the goal state). The gait schedule
/// (for the swing profiles) and the goal state can be replaced between solves, e.g. by the
/// MPC through [`Problem::system`].
#[derive(Clone, Debug)]
pub struct Hyq {
    pub(crate) core: Arc<HyqCore>,
    pub(crate) gait: Arc<GaitSchedule>,
    pub(crate) goal: SVector<f64, 24>,
    pub(crate) steps: Arc<StepPlan>,
}

impl Default for Hyq {
    /// HyQ from the embedded URDF, default settings, trotting from `t = 0`, standing goal.
    fn default() -> Self {
        Self::with_settings(HyqSettings::default())
            .unwrap_or_else(|e| unreachable!("default HyQ settings are valid: {e}"))
    }
}

impl Hyq {
    /// A model of the quadruped `kinematics` (three joints per leg) with `settings`, swing
    /// profiles from `gait`, and the standing state as goal.
    pub fn new(
        kinematics: QuadrupedKinematics,
        settings: HyqSettings,
        gait: GaitSchedule,
    ) -> Result<Self, HyqError> {
        let core = HyqCore::new(kinematics, settings)?;
        Ok(Self {
            goal: core.standing,
            core: Arc::new(core),
            gait: Arc::new(gait),
            steps: Arc::default(),
        })
    }

    /// HyQ (embedded URDF) with `settings`, trotting from `t = 0`.
    pub fn with_settings(settings: HyqSettings) -> Result<Self, HyqError> {
        let gait = GaitSchedule::periodic(Gait::trot(), 0.0)?;
        Self::new(QuadrupedKinematics::hyq(), settings, gait)
    }

    /// The settings.
    pub fn settings(&self) -> &HyqSettings {
        &self.core.settings
    }

    /// The kinematics.
    pub fn kinematics(&self) -> &QuadrupedKinematics {
        &self.core.kinematics
    }

    /// Total mass `M` \[kg\].
    pub fn mass(&self) -> f64 {
        self.core.mass
    }

    /// The gait schedule the swing profiles come from.
    pub fn gait_schedule(&self) -> &GaitSchedule {
        &self.gait
    }

    /// Replaces the gait schedule (the MPC does this every cycle; cheap, no model rebuild).
    pub fn set_gait_schedule(&mut self, gait: impl Into<Arc<GaitSchedule>>) {
        self.gait = gait.into();
    }

    /// The model with another gait schedule.
    pub fn with_gait_schedule(mut self, gait: impl Into<Arc<GaitSchedule>>) -> Self {
        self.set_gait_schedule(gait);
        self
    }

    /// The planned steps of the swing feet (used with swing-foot tracking).
    pub fn step_plan(&self) -> &StepPlan {
        &self.steps
    }

    /// Replaces the planned steps (the MPC does this every cycle; cheap).
    pub fn set_step_plan(&mut self, plan: impl Into<Arc<StepPlan>>) {
        self.steps = plan.into();
    }

    /// The planned steps, to change in place: the MPC swaps in each call's plan without
    /// allocating. Shared with clones of the model until changed (copied on the first change).
    pub fn step_plan_mut(&mut self) -> &mut StepPlan {
        Arc::make_mut(&mut self.steps)
    }

    /// The horizontal velocity target `Δ σ̇(t)` of swing `leg` at `t` (zero in stance or
    /// without tracking), world frame.
    pub fn swing_horizontal_velocity(&self, leg: Leg, t: f64) -> [f64; 2] {
        swing_horizontal_target(&self.core, &self.gait, &self.steps, leg, t)
    }

    /// The goal state `x_d` of the cost.
    pub fn goal(&self) -> &SVector<f64, 24> {
        &self.goal
    }

    /// Replaces the goal state `x_d`.
    pub fn set_goal(&mut self, goal: SVector<f64, 24>) {
        self.goal = goal;
    }

    /// Standing still: level base (`θ = 0`) with its origin above the world origin, at the
    /// height that puts the feet on `z = 0` (on average); standing joint angles
    /// ([`HyqSettings::standing_joint_angles`]); `p` the CoM of that pose; zero velocities.
    pub fn standing_state(&self) -> SVector<f64, 24> {
        self.core.standing
    }

    /// The input the cost tracks in `mode`: each of the `n` stance feet pushes `M g / n`
    /// straight up, swing feet nothing, joints still. (It balances gravity; it balances the
    /// moment about the CoM only for a symmetric stance.)
    pub fn gravity_compensating_input(&self, mode: Mode) -> SVector<f64, 24> {
        self.core.gravity_compensating_input(mode)
    }

    /// The input the cost tracks at `t` in `mode`: the gravity-compensating input, except in
    /// the last [`HyqSettings::stance_load_ramp`] seconds of a phase after which some stance
    /// feet lift off (and none touches down): there it blends smoothly into the next mode's,
    /// so that the feet about to lift unload gradually and the others take their share.
    pub fn desired_input(&self, mode: Mode, t: f64) -> SVector<f64, 24> {
        desired_input(&self.core, &self.gait, mode, t)
    }

    /// The swing target `c(t)` (normal foot velocity) of `leg`, 0 when it is in contact.
    pub fn swing_velocity(&self, leg: Leg, t: f64) -> f64 {
        swing_target(&self.core, &self.gait, leg, t)
    }

    /// The mode schedule of the gait schedule on `[t0, tf]`.
    pub fn mode_schedule(&self, t0: f64, tf: f64) -> Result<ModeSchedule, HyqError> {
        Ok(self.gait.mode_schedule(t0, tf)?)
    }

    /// The optimal control problem on `[t0, tf]` with this model and its gait's modes.
    pub fn problem(&self, t0: f64, tf: f64) -> Result<Problem<Hyq>, HyqError> {
        let schedule = self.mode_schedule(t0, tf)?;
        Ok(Problem::new(self.clone(), schedule, tf)?)
    }

    /// A trot of `phases` phases (0.4 s each) from `t0`: this model with the gait schedule
    /// replaced by [`Gait::trot`] starting at `t0` (LF-RH in contact first), and the problem
    /// on `[t0, t0 + 0.4 · phases]` (modes 9, 6, 9, …).
    ///
    /// ```
    /// use ocs_models::legged::Hyq;
    /// let problem = Hyq::default().trot_problem(4, 0.0)?;
    /// assert_eq!(problem.schedule().modes().len(), 4);
    /// assert!((problem.final_time() - 1.6).abs() < 1e-12);
    /// # Ok::<(), ocs_models::legged::HyqError>(())
    /// ```
    pub fn trot_problem(&self, phases: usize, t0: f64) -> Result<Problem<Hyq>, HyqError> {
        let gait = GaitSchedule::periodic(Gait::trot(), t0)?;
        let tf = gait.phase_end_after(t0, phases);
        self.clone().with_gait_schedule(gait).problem(t0, tf)
    }

    /// The reference implementation with the same settings, gait and goal.
    pub fn reference(&self) -> HyqReference {
        HyqReference {
            core: self.core.clone(),
            gait: self.gait.clone(),
            goal: self.goal,
            steps: self.steps.clone(),
        }
    }

    /// Foot positions in the world, `p + R(θ) (p_{f,i}(q) − c(q))`.
    pub fn feet_positions(&self, x: &SVector<f64, 24>) -> [Vector3<f64>; 4] {
        let pt = self.point(x, &SVector::zeros(), None);
        let p = x.fixed_rows::<3>(3).into_owned();
        pt.cen.r.map(|r| p + pt.rot * r)
    }

    /// Foot velocities in the world, `u_{f,i}` of the module docs.
    pub fn feet_velocities(&self, x: &SVector<f64, 24>, u: &SVector<f64, 24>) -> [Vector3<f64>; 4] {
        let pt = self.point(x, u, None);
        std::array::from_fn(|i| self.foot_velocity(&pt, i))
    }

    /// Decodes `(x, u)` and evaluates the kinematics (with second derivatives if asked).
    #[inline]
    fn point(
        &self,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        second: Option<&mut CentroidalSecond>,
    ) -> Point {
        let mut pt = Point::default();
        self.fill_point(x, u, second, &mut pt);
        pt
    }

    /// [`point`](Self::point) into caller storage (the kinematics terms are large). Without
    /// `second`, only the kinematics terms the values read are written (see
    /// `Centroidal::values`), not their derivatives.
    #[inline]
    fn fill_point(
        &self,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        second: Option<&mut CentroidalSecond>,
        pt: &mut Point,
    ) {
        pt.theta = x.fixed_rows::<3>(0).into_owned();
        pt.omega = x.fixed_rows::<3>(6).into_owned();
        pt.v = x.fixed_rows::<3>(9).into_owned();
        pt.qd = u.fixed_rows::<12>(12).into_owned();
        pt.lambda = [0, 1, 2, 3].map(|i| u.fixed_rows::<3>(3 * i).into_owned());
        let q = x.fixed_rows::<12>(12).into_owned();
        let cen = &self.core.centroidal;
        match second {
            Some(s) => cen.terms_and_second(&q, &pt.qd, &pt.omega, &mut pt.cen, s),
            None => cen.values(&q, &pt.qd, &mut pt.cen),
        }
        (pt.rot, pt.euler_rates, pt.body_axes) = euler_maps(&pt.theta);
        pt.omega_b = pt.omega - pt.cen.omega_joints;
    }

    /// `w_i = ω_B × r_i + J_i q̇_i − l/M` (base frame), the foot velocity relative to `v`.
    #[inline]
    fn foot_relative_velocity(&self, pt: &Point, i: usize) -> Vector3<f64> {
        pt.omega_b.cross(&pt.cen.r[i]) + pt.cen.jq[i] - pt.cen.lin_momentum / self.core.mass
    }

    #[inline]
    fn foot_velocity(&self, pt: &Point, i: usize) -> Vector3<f64> {
        pt.v + pt.rot * self.foot_relative_velocity(pt, i)
    }

    /// Flow value (and its Jacobians when `lin` is given).
    fn flow_impl(
        &self,
        pt: &Point,
        second: Option<&CentroidalSecond>,
        value: &mut SVector<f64, 24>,
        lin: Option<(&mut SMatrix<f64, 24, 24>, &mut SMatrix<f64, 24, 24>)>,
    ) {
        let c = &pt.cen;
        let m = self.core.mass;
        let tm = pt.euler_rates;
        let rt = pt.rot.transpose();
        let lb = pt.lambda.map(|l| rt * l);
        let lam_w: Vector3<f64> = pt.lambda.iter().sum();
        let iw = c.inertia * pt.omega;
        let mut tau = Vector3::zeros();
        for (r, l) in c.r.iter().zip(&lb) {
            tau += r.cross(l);
        }
        let b = tau - c.inertia_rate * pt.omega - pt.omega_b.cross(&iw);
        let wdot = c.inertia_inv * b;
        value.fixed_rows_mut::<3>(0).copy_from(&(tm * pt.omega_b));
        value.fixed_rows_mut::<3>(3).copy_from(&pt.v);
        value.fixed_rows_mut::<3>(6).copy_from(&wdot);
        value
            .fixed_rows_mut::<3>(9)
            .copy_from(&(self.core.gravity + lam_w / m));
        value.fixed_rows_mut::<12>(12).copy_from(&pt.qd);
        let (Some((a, bm)), Some(sec)) = (lin, second) else {
            return;
        };
        a.as_mut_slice().fill(0.0);
        bm.as_mut_slice().fill(0.0);
        let inv = &c.inertia_inv;
        // θ̇ = T(θ) ω_B.
        a.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&euler_rates_jacobian(&pt.theta, &pt.omega_b));
        a.fixed_view_mut::<3, 3>(0, 6).copy_from(&tm);
        // ṗ = v.
        for i in 0..3 {
            a[(3 + i, 9 + i)] = 1.0;
        }
        // ω̇, θ columns: ∂(Rᵀλ)/∂θ_k = (Rᵀλ) × E_k.
        let em = &pt.body_axes;
        for k in 0..3 {
            let ek = em.column(k).into_owned();
            let mut s = Vector3::zeros();
            for (r, l) in c.r.iter().zip(&lb) {
                s += r.cross(&l.cross(&ek));
            }
            a.fixed_view_mut::<3, 1>(6, k).copy_from(&(inv * s));
        }
        // ω̇, ω columns.
        let dw = -c.inertia_rate - skew(&pt.omega_b) * c.inertia + skew(&iw);
        a.fixed_view_mut::<3, 3>(6, 6).copy_from(&(inv * dw));
        // Joint columns of θ̇ and ω̇, q̇ columns of θ̇ and ω̇.
        let lam_b: Vector3<f64> = lb.iter().sum();
        let inv_m = 1.0 / m;
        for col in 0..12 {
            let (i, k) = (col / 3, col % 3);
            let dwj = sec.d_omega_joints.column(col).into_owned();
            a.fixed_view_mut::<3, 1>(0, 12 + col)
                .copy_from(&(-(tm * dwj)));
            let jw = c.j_com_rot.column(col).into_owned();
            bm.fixed_view_mut::<3, 1>(0, 12 + col)
                .copy_from(&(-(tm * jw)));
            let di = &c.d_inertia[col];
            let diw = di * pt.omega;
            let dc = c.a_lin.column(col) * inv_m;
            let db = c.jac[i].column(k).cross(&lb[i])
                - dc.cross(&lam_b)
                - sec.d_inertia_rate_omega.column(col)
                + dwj.cross(&iw)
                - pt.omega_b.cross(&diw);
            a.fixed_view_mut::<3, 1>(6, 12 + col)
                .copy_from(&(inv * (db - di * wdot)));
            bm.fixed_view_mut::<3, 1>(6, 12 + col)
                .copy_from(&(inv * (jw.cross(&iw) - diw)));
        }
        // Force columns of ω̇ and v̇, q̇ columns of q.
        for i in 0..4 {
            bm.fixed_view_mut::<3, 3>(6, 3 * i)
                .copy_from(&(inv * skew(&c.r[i]) * rt));
            for r in 0..3 {
                bm[(9 + r, 3 * i + r)] = inv_m;
            }
        }
        for j in 0..12 {
            bm[(12 + j, 12 + j)] = 1.0;
        }
    }

    /// State-input equality values (and Jacobians when `lin` is given); returns the count.
    fn equality_impl(
        &self,
        mode: Mode,
        t: f64,
        pt: &Point,
        second: Option<&CentroidalSecond>,
        e: &mut SVector<f64, 24>,
        mut lin: Option<(&mut SMatrix<f64, 24, 24>, &mut SMatrix<f64, 24, 24>)>,
    ) -> usize {
        let flags = ContactFlags::from_mode(mode);
        let c = &pt.cen;
        let inv_m = 1.0 / self.core.mass;
        let n = self.core.normal;
        // Leg-independent parts of the joint columns of the base-frame foot velocity:
        // ∂w_i/∂q_k = r_i × ∂(J^ω q̇)/∂q_k + [ω_B × (δ J_i − ∂c/∂q_k) + δ ∂(J_i q̇_i)/∂q_k] − ∂l/∂q_k / M
        // ∂w_i/∂q̇_j = r_i × J^ω_j + δ J_i − A_lin_j / M.
        let mut common = None;
        if let (Some(_), Some(sec)) = (&lin, second) {
            let mut cq = SMatrix::<f64, 3, 12>::zeros();
            for col in 0..12 {
                let dc = c.a_lin.column(col) * inv_m;
                cq.set_column(
                    col,
                    &(-pt.omega_b.cross(&dc) - sec.d_lin_momentum.column(col) * inv_m),
                );
            }
            common = Some((cq, -c.a_lin * inv_m, sec));
        }
        if let Some((cm, dm)) = lin.as_mut() {
            cm.as_mut_slice().fill(0.0);
            dm.as_mut_slice().fill(0.0);
        }
        e.as_mut_slice().fill(0.0);
        let mut row = 0;
        for leg in Leg::ALL {
            let i = leg.index();
            let w = self.foot_relative_velocity(pt, i);
            let uf = pt.v + pt.rot * w;
            let stance = flags.in_contact(leg);
            // Swing velocity rows: (x, y with tracking,) then the normal.
            let tracking = self.core.settings.swing_foothold_tracking;
            let nvel = if tracking { 3 } else { 1 };
            let ex = Vector3::x();
            let ey = Vector3::y();
            let dirs: [&Vector3<f64>; 3] = if tracking {
                [&ex, &ey, &n]
            } else {
                [&n, &n, &n]
            };
            if stance {
                e.fixed_rows_mut::<3>(row).copy_from(&uf);
            } else {
                // One schedule search for both targets.
                let interval = self.gait.swing_interval(leg, t);
                let vt = if tracking {
                    swing_horizontal_target_in(&self.core, &self.steps, leg, interval, t)
                } else {
                    [0.0, 0.0]
                };
                let normal = swing_target_in(&self.core, interval, t);
                for (k, d) in dirs.iter().take(nvel).enumerate() {
                    let target = if k + 1 == nvel { normal } else { vt[k] };
                    e[row + k] = d.dot(&uf) - target;
                }
                e.fixed_rows_mut::<3>(row + nvel).copy_from(&pt.lambda[i]);
            }
            if let (Some((cm, dm)), Some((cq, cu, sec))) = (lin.as_mut(), common.as_ref()) {
                // Base-frame Jacobian W of w_i: columns θ (3), ω (3), q (12), q̇ (12).
                let r = &c.r[i];
                let em = &pt.body_axes;
                let mut wm = SMatrix::<f64, 3, 30>::zeros();
                for k in 0..3 {
                    wm.set_column(k, &em.column(k).cross(&w));
                }
                wm.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew(r)));
                let rx = skew(r);
                wm.fixed_view_mut::<3, 12>(0, 6)
                    .copy_from(&(rx * sec.d_omega_joints + cq));
                wm.fixed_view_mut::<3, 12>(0, 18)
                    .copy_from(&(rx * c.j_com_rot + cu));
                for k in 0..3 {
                    let jk = c.jac[i].column(k);
                    let col = 3 * i + k;
                    let dq = pt.omega_b.cross(&jk) + sec.d_jq[i].column(k);
                    let mut cq_col = wm.column_mut(6 + col);
                    cq_col += dq;
                    let mut cu_col = wm.column_mut(18 + col);
                    cu_col += jk;
                }
                if stance {
                    let g = pt.rot * wm;
                    for rr in 0..3 {
                        let out = row + rr;
                        for k in 0..3 {
                            cm[(out, k)] = g[(rr, k)];
                            cm[(out, 6 + k)] = g[(rr, 3 + k)];
                        }
                        cm[(out, 9 + rr)] = 1.0;
                        for k in 0..12 {
                            cm[(out, 12 + k)] = g[(rr, 6 + k)];
                            dm[(out, 12 + k)] = g[(rr, 18 + k)];
                        }
                    }
                } else {
                    for (kr, d) in dirs.iter().take(nvel).enumerate() {
                        let out = row + kr;
                        let nb = pt.rot.transpose() * *d;
                        let g = nb.transpose() * wm;
                        for k in 0..3 {
                            cm[(out, k)] = g[k];
                            cm[(out, 6 + k)] = g[3 + k];
                        }
                        for rr in 0..3 {
                            cm[(out, 9 + rr)] = d[rr];
                        }
                        for k in 0..12 {
                            cm[(out, 12 + k)] = g[6 + k];
                            dm[(out, 12 + k)] = g[18 + k];
                        }
                    }
                    for rr in 0..3 {
                        dm[(row + nvel + rr, 3 * i + rr)] = 1.0;
                    }
                }
            }
            row += if stance { 3 } else { nvel + 3 };
        }
        row
    }

    /// Inequality values into `value` (and Jacobians into `lin`); returns the count.
    fn inequality_impl(
        &self,
        mode: Mode,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        value: &mut DVector<f64>,
        mut lin: Option<(&mut nalgebra::DMatrix<f64>, &mut nalgebra::DMatrix<f64>)>,
    ) -> Result<usize, ModelError> {
        let count = self.core.inequality_count(mode);
        let capacity = value.len().min(HYQ_INEQUALITY_CAPACITY);
        if count > capacity {
            return Err(ModelError::CapacityExceeded {
                function: "inequality",
                mode,
                count,
                capacity,
            });
        }
        if let Some((dx, du)) = lin.as_mut() {
            dx.as_mut_slice().fill(0.0);
            du.as_mut_slice().fill(0.0);
        }
        let s = &self.core.settings;
        let (mu, eps) = (s.friction_coefficient, s.friction_regularization);
        let n = self.core.normal;
        let flags = ContactFlags::from_mode(mode);
        let mut row = 0;
        for leg in flags.stance_legs() {
            let i = leg.index();
            let l = u.fixed_rows::<3>(3 * i).into_owned();
            let ln = n.dot(&l);
            let lt = l - n * ln;
            let root = (lt.norm_squared() + eps * eps).sqrt();
            value[row] = ln;
            value[row + 1] = mu * ln - root + eps;
            if let Some((_, du)) = lin.as_mut() {
                let g = n * mu - lt / root;
                for r in 0..3 {
                    du[(row, 3 * i + r)] = n[r];
                    du[(row + 1, 3 * i + r)] = g[r];
                }
            }
            row += 2;
        }
        let core = &self.core;
        if s.joint_position_limits {
            for j in 0..12 {
                let q = x[12 + j];
                for (bound, sign) in [(core.lower[j], 1.0), (core.upper[j], -1.0)] {
                    if bound.is_finite() {
                        value[row] = sign * (q - bound);
                        if let Some((dx, _)) = lin.as_mut() {
                            dx[(row, 12 + j)] = sign;
                        }
                        row += 1;
                    }
                }
            }
        }
        if s.joint_velocity_limits {
            for j in 0..12 {
                if core.velocity[j].is_finite() {
                    let qd = u[12 + j];
                    value[row] = core.velocity[j] - qd;
                    value[row + 1] = core.velocity[j] + qd;
                    if let Some((_, du)) = lin.as_mut() {
                        du[(row, 12 + j)] = -1.0;
                        du[(row + 1, 12 + j)] = 1.0;
                    }
                    row += 2;
                }
            }
        }
        Ok(row)
    }

    fn cost_impl(
        &self,
        weights: &SVector<f64, 24>,
        err: &SVector<f64, 24>,
        grad: Option<(&mut SVector<f64, 24>, &mut SMatrix<f64, 24, 24>)>,
    ) -> f64 {
        let wr = weights.component_mul(err);
        if let Some((g, h)) = grad {
            g.copy_from(&wr);
            h.as_mut_slice().fill(0.0);
            h.set_diagonal(weights);
        }
        0.5 * wr.dot(err)
    }
}

/// `[w]×`.
#[inline(always)]
fn skew(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w[2], w[1], w[2], 0.0, -w[0], -w[1], w[0], 0.0)
}

/// A decoded point with its kinematics.
#[derive(Default)]
struct Point {
    theta: Vector3<f64>,
    omega: Vector3<f64>,
    v: Vector3<f64>,
    qd: SVector<f64, 12>,
    lambda: [Vector3<f64>; 4],
    rot: Matrix3<f64>,
    /// `T(θ)`.
    euler_rates: Matrix3<f64>,
    /// `E(θ)`: columns are the Euler axes in the base frame.
    body_axes: Matrix3<f64>,
    omega_b: Vector3<f64>,
    cen: CentroidalTerms,
}

impl SwitchedSystem<24, 24> for Hyq {
    fn capacities(&self) -> ConstraintCapacities {
        ConstraintCapacities {
            state_input: if self.core.settings.swing_foothold_tracking {
                HYQ_STATE_INPUT_CAPACITY_TRACKING
            } else {
                HYQ_STATE_INPUT_CAPACITY
            },
            state: 0,
            inequality: HYQ_INEQUALITY_CAPACITY,
        }
    }

    fn flow(
        &self,
        _mode: Mode,
        _t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
    ) -> SVector<f64, 24> {
        let pt = self.point(x, u, None);
        let mut f = SVector::zeros();
        self.flow_impl(&pt, None, &mut f, None);
        f
    }

    fn flow_linear(
        &self,
        _mode: Mode,
        _t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        out: &mut FlowLinear<24, 24>,
    ) {
        let mut sec = CentroidalSecond::default();
        let mut pt = Point::default();
        self.fill_point(x, u, Some(&mut sec), &mut pt);
        let FlowLinear { value, a, b } = out;
        self.flow_impl(&pt, Some(&sec), value, Some((a, b)));
    }

    fn running_cost(&self, mode: Mode, t: f64, x: &SVector<f64, 24>, u: &SVector<f64, 24>) -> f64 {
        let ex = x - self.goal;
        let eu = u - self.desired_input(mode, t);
        self.cost_impl(&self.core.q_diag, &ex, None) + self.cost_impl(&self.core.r_diag, &eu, None)
    }

    fn running_cost_quadratic(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        out: &mut CostQuadratic<24, 24>,
    ) {
        let ex = x - self.goal;
        let eu = u - self.desired_input(mode, t);
        let CostQuadratic {
            value,
            dx,
            du,
            dxx,
            duu,
            dxu,
        } = out;
        *value = self.cost_impl(&self.core.q_diag, &ex, Some((dx, dxx)))
            + self.cost_impl(&self.core.r_diag, &eu, Some((du, duu)));
        dxu.as_mut_slice().fill(0.0);
    }

    fn terminal_cost(&self, _mode: Mode, _t: f64, x: &SVector<f64, 24>) -> f64 {
        self.cost_impl(&self.core.qf_diag, &(x - self.goal), None)
    }

    fn terminal_cost_quadratic(
        &self,
        _mode: Mode,
        _t: f64,
        x: &SVector<f64, 24>,
        out: &mut TerminalQuadratic<24>,
    ) {
        let TerminalQuadratic { value, dx, dxx } = out;
        *value = self.cost_impl(&self.core.qf_diag, &(x - self.goal), Some((dx, dxx)));
    }

    fn state_input_equality(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        out: &mut SVector<f64, 24>,
    ) -> Result<usize, ModelError> {
        let pt = self.point(x, u, None);
        Ok(self.equality_impl(mode, t, &pt, None, out, None))
    }

    /// The kinematics once for the flow and the contact equalities.
    fn rollout_terms(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        g1: &mut SVector<f64, 24>,
    ) -> Result<(SVector<f64, 24>, f64, usize), ModelError> {
        // Filled in place: returned by value, the point (~2.7 kB) was copied at every stage.
        let mut pt = Point::default();
        self.fill_point(x, u, None, &mut pt);
        let mut f = SVector::zeros();
        self.flow_impl(&pt, None, &mut f, None);
        let l = self.running_cost(mode, t, x, u);
        let n = self.equality_impl(mode, t, &pt, None, g1, None);
        Ok((f, l, n))
    }

    fn state_input_equality_linear(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        out: &mut StateInputEqualityLq<24, 24>,
    ) -> Result<(), ModelError> {
        let mut sec = CentroidalSecond::default();
        let mut pt = Point::default();
        self.fill_point(x, u, Some(&mut sec), &mut pt);
        let StateInputEqualityLq { count, c, d, e } = out;
        *count = self.equality_impl(mode, t, &pt, Some(&sec), e, Some((c, d)));
        Ok(())
    }

    fn inequality(
        &self,
        mode: Mode,
        _t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        out: &mut DVector<f64>,
    ) -> Result<usize, ModelError> {
        self.inequality_impl(mode, x, u, out, None)
    }

    fn inequality_linear(
        &self,
        mode: Mode,
        _t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        out: &mut InequalityLq,
    ) -> Result<(), ModelError> {
        let InequalityLq {
            count,
            value,
            dx,
            du,
        } = out;
        *count = self.inequality_impl(mode, x, u, value, Some((dx, du)))?;
        Ok(())
    }

    fn cost_hessian_is_exact(&self) -> bool {
        true
    }

    /// One kinematics evaluation (with second derivatives) for the flow and the equalities.
    fn lq_model(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        out: &mut LqPoint<24, 24>,
    ) -> Result<(), ModelError> {
        out.t = t;
        out.mode = mode;
        let mut sec = CentroidalSecond::default();
        let mut pt = Point::default();
        self.fill_point(x, u, Some(&mut sec), &mut pt);
        let FlowLinear { value, a, b } = &mut out.flow;
        self.flow_impl(&pt, Some(&sec), value, Some((a, b)));
        self.running_cost_quadratic(mode, t, x, u, &mut out.cost);
        let StateInputEqualityLq { count, c, d, e } = &mut out.state_input_eq;
        *count = self.equality_impl(mode, t, &pt, Some(&sec), e, Some((c, d)));
        out.state_eq.count = 0;
        self.inequality_linear(mode, t, x, u, &mut out.ineq)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_is_send_sync_and_cheap_to_clone() {
        fn check<T: Send + Sync + Clone>() {}
        check::<Hyq>();
        check::<HyqReference>();
    }

    /// A trot model with swing-foot tracking and a step of (0.1, −0.05) m for every swing.
    fn tracking_model() -> Hyq {
        let mut hyq = Hyq::with_settings(HyqSettings {
            swing_foothold_tracking: true,
            ..HyqSettings::default()
        })
        .unwrap();
        let mut plan = StepPlan::default();
        for leg in Leg::ALL {
            for k in 0..4 {
                // The trot from 0: LF and RH swing in odd phases, RF and LH in even ones.
                let first = usize::from(matches!(leg, Leg::Lf | Leg::Rh));
                let lo = 0.4 * (2 * k + first) as f64;
                plan.legs[leg.index()].push(PlannedStep {
                    lift_off: lo,
                    touch_down: lo + 0.4,
                    step: [0.1, -0.05],
                });
            }
        }
        hyq.set_step_plan(plan);
        hyq
    }

    #[test]
    fn tracking_rows_prescribe_the_swing_velocity_and_have_exact_derivatives() {
        let hyq = tracking_model();
        let x0 = hyq.standing_state();
        // Mode 6 (RF, LH stance) at t = 0.5: LF and RH swing (lift-off 0.4, touch-down 0.8).
        let (mode, t) = (Mode(6), 0.5);
        let u = hyq.gravity_compensating_input(mode);
        let mut e = SVector::<f64, 24>::zeros();
        let n = hyq.state_input_equality(mode, t, &x0, &u, &mut e).unwrap();
        assert_eq!(n, 12 + 3 * 2);
        assert_eq!(
            hyq.capacities().state_input,
            HYQ_STATE_INPUT_CAPACITY_TRACKING
        );
        // LF is leg 0, first: its rows are e_x·u_f − Δ_x σ̇, e_y·u_f − Δ_y σ̇, n·u_f − c, λ.
        let rate = SwingProfile::new(0.1).step_rate(0.4, 0.8, t);
        assert!(rate > 0.0);
        let v = hyq.feet_velocities(&x0, &u)[0];
        assert!((e[0] - (v[0] - 0.1 * rate)).abs() < 1e-12);
        assert!((e[1] - (v[1] + 0.05 * rate)).abs() < 1e-12);
        assert_eq!(
            hyq.swing_horizontal_velocity(Leg::Lf, t),
            [0.1 * rate, -0.05 * rate]
        );
        assert_eq!(hyq.swing_horizontal_velocity(Leg::Rf, t), [0.0, 0.0]);
        // Derivatives against central differences at random points of every mode.
        let mut pts = Vec::new();
        let mut seed = 3u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        for m in 0..16 {
            let mode = Mode(m);
            for _ in 0..4 {
                let mut x = x0;
                let mut u = hyq.gravity_compensating_input(mode);
                for i in 0..24 {
                    x[i] += 0.2 * rnd();
                    u[i] += if i < 12 { 50.0 * rnd() } else { rnd() };
                }
                pts.push(ocs_core::EvalPoint {
                    mode,
                    t: 0.05 + 1.5 * (0.5 + 0.5 * rnd()),
                    x,
                    u,
                });
            }
        }
        let rep = ocs_core::check_derivatives(&hyq, &pts).unwrap();
        for (block, err) in rep.blocks() {
            assert!(err <= 1e-6, "block {block}: {err:e}\n{rep}");
        }
    }

    #[test]
    fn the_load_ramp_unloads_the_feet_that_lift_next() {
        let gait = GaitSchedule::periodic(Gait::stance(), 0.0)
            .and_then(|g| g.then(0.4, Gait::trot()))
            .unwrap();
        let hyq = Hyq::with_settings(HyqSettings {
            stance_load_ramp: 0.3,
            ..HyqSettings::default()
        })
        .unwrap()
        .with_gait_schedule(gait);
        let quarter = hyq.mass() * 9.81 / 4.0;
        let all = Mode(15);
        // Before the ramp: a quarter each; near lift-off: RF (leg 1) nearly unloaded, LF
        // nearly at half; the total stays the weight.
        assert!((hyq.desired_input(all, 0.05)[2] - quarter).abs() < 1e-9);
        let u = hyq.desired_input(all, 0.399);
        assert!(
            u[5] < 0.01 * quarter && u[2] > 1.98 * quarter,
            "{} {}",
            u[5],
            u[2]
        );
        let total: f64 = (0..4).map(|i| u[3 * i + 2]).sum();
        assert!((total - 4.0 * quarter).abs() < 1e-9);
        // Between the trot's phases (a touch-down as well), no ramp.
        let trot = hyq.desired_input(Mode(9), 0.75);
        assert_eq!(trot, hyq.gravity_compensating_input(Mode(9)));
        // The cost's gradient follows the desired input.
        let mut q = CostQuadratic::default();
        let x = hyq.standing_state();
        hyq.running_cost_quadratic(all, 0.399, &x, &u, &mut q);
        assert!(q.du.norm() < 1e-12);
    }

    #[test]
    fn default_settings_are_valid_and_count_the_urdf_limits() {
        let hyq = Hyq::default();
        assert_eq!(hyq.core.inequality_count(Mode(15)), HYQ_INEQUALITY_CAPACITY);
        assert_eq!(hyq.core.inequality_count(Mode(0)), 48);
    }
}
