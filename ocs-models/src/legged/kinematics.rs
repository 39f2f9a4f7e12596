//! Quadruped kinematics and centroidal mass properties from a URDF, generic over the scalar.
//!
//! # Conventions
//! - Legs are ordered LF, RF, LH, RH ([`Leg`]); each leg has three rotational joints, in chain
//!   order from the base: HAA (hip abduction/adduction), HFE (hip flexion/extension), KFE (knee
//!   flexion/extension) ([`LegJoint`]). Roles are assigned by chain order, not by name.
//! - The joint vector `q ∈ ℝ¹²` is ordered LF(haa, hfe, kfe), RF(…), LH(…), RH(…); joint
//!   `(leg, j)` is entry `3·leg + j` ([`joint_index`]).
//! - The base frame is the URDF base link (`base_link` by default). Every returned vector and
//!   matrix is in base-frame axes, with the base held still (zero base twist).
//! - Bodies: the base body is the base link plus every link rigidly attached to it (fixed
//!   joints, up or down the tree, e.g. HyQ's `trunk` and `trunk_imu`); each leg has three moving
//!   bodies, the child link of each leg joint plus the links fixed to it (e.g. the foot).
//!   Masses and inertias are folded into these bodies exactly (parallel-axis theorem), as
//!   Pinocchio does. A floating joint above the base ends the tree there (a `world` link is
//!   ignored); any other moving joint off the leg chains is an error.
//!
//! # Checks on the feet
//! [`QuadrupedKinematics::from_urdf`] accepts a set of feet only if, for every leg,
//! - the foot link hangs below the base through exactly three revolute or continuous joints
//!   ([`KinematicsError::WrongJointCount`]: a thigh link named as the foot has two);
//! - the foot frame origin is at least [`MIN_FOOT_TO_KNEE_AXIS`] from the knee (KFE) axis
//!   ([`KinematicsError::FootOnKneeAxis`]: the shank link, whose frame sits on the knee, named
//!   as the foot);
//! - no link hangs below the foot link ([`KinematicsError::FootNotLast`]: the foot is the end of
//!   its leg, so a fixed `*_foot` link below the shank is the one to name);
//!
//! and if the legs are in the order LF, RF, LH, RH by geometry: each hip (HAA joint origin,
//! base frame, x forward, y left) lies front/hind and left/right of the mean of the four hips
//! as its slot says ([`KinematicsError::LegOrder`], which names the misplaced feet and gives
//! the right order; [`KinematicsError::LegGeometry`] when the hips are not one per corner).
//! Judging by the hips rather than the feet makes the check independent of what `q = 0` looks
//! like; measuring from the hips' mean makes it independent of where the base origin sits.
//! [`QuadrupedKinematics::check_joint_limits`] checks a configuration against the URDF limits.
//!
//! # What is computed
//! With body `b` of mass `m_b`, CoM `c_b` and rotational inertia `I_b` about `c_b` (base axes),
//! total mass `M`, and for each leg joint `j` its position `p_j` and unit axis `a_j`:
//! - foot position `p_f` and Jacobian columns `∂p_f/∂q_j = a_j × (p_f − p_j)`;
//! - whole-body CoM `c = Σ_b m_b c_b / M`;
//! - composite (locked-joint) rotational inertia about `c`:
//!   `I_c = Σ_b [ I_b + m_b (‖c_b − c‖² 𝟙 − (c_b − c)(c_b − c)ᵀ) ]`;
//! - centroidal momentum matrix for the joint velocities (base held still). A joint velocity
//!   `q̇` gives body `b` the angular velocity `ω_b = Σ_{j ≤ b} a_j q̇_j` and CoM velocity
//!   `ċ_b = Σ_{j ≤ b} a_j × (c_b − p_j) q̇_j` (sums over the joints up `b`'s chain), hence the
//!   angular momentum about the whole-body CoM and the linear momentum
//!   `h = Σ_b [ I_b ω_b + m_b (c_b − c) × ċ_b ] = A_ang q̇`, `l = Σ_b m_b ċ_b = A_lin q̇ = M ċ`.
//!   Column `j` sums over the bodies `b ≥ j` downstream of joint `j`:
//!   `A_ang[:, j] = G_{≥j} a_j + (Σ_{b≥j} m_b (c_b − c)) × (a_j × (c − p_j))` with
//!   `G_{≥j} = Σ_{b≥j} [ I_b + m_b (‖c_b − c‖² 𝟙 − (c_b − c)(c_b − c)ᵀ) ]`, and
//!   `A_lin[:, j] = a_j × Σ_{b≥j} m_b (c_b − p_j)`;
//! - the CoM-rotation Jacobian `J^ω_com = I_c⁻¹ A_ang`: the angular velocity of the locked
//!   "average" rigid body caused by joint motion, used in the switched centroidal model
//!   `θ̇ = T(θ) (ω − J^ω_com u)`.
//!
//! One call of [`QuadrupedKinematics::terms`] computes each leg's joint transforms once and
//! derives everything from them, on the stack (no heap allocation), for `f64` and for dual
//! numbers alike.

use super::urdf::{JointType, UrdfError, UrdfRobot, HYQ_URDF};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use ocs_core::Scalar;
use std::fmt;
use std::path::Path;
use thiserror::Error;

// Entry-by-entry constructors for the fixed-size helpers at the end of the file. The entry
// expression is expanded with constant indices: a closure would not be inlined for dual
// numbers, where every entry is a large value.

/// A 3×3 matrix from an entry expression in `i, j`, expanded nine times.
macro_rules! mat3 {
    (|$i:ident, $j:ident| $e:expr) => {
        Matrix3::new(
            mat3!(@ $i, $j, 0, 0, $e),
            mat3!(@ $i, $j, 0, 1, $e),
            mat3!(@ $i, $j, 0, 2, $e),
            mat3!(@ $i, $j, 1, 0, $e),
            mat3!(@ $i, $j, 1, 1, $e),
            mat3!(@ $i, $j, 1, 2, $e),
            mat3!(@ $i, $j, 2, 0, $e),
            mat3!(@ $i, $j, 2, 1, $e),
            mat3!(@ $i, $j, 2, 2, $e),
        )
    };
    (@ $i:ident, $j:ident, $vi:literal, $vj:literal, $e:expr) => {{
        let ($i, $j): (usize, usize) = ($vi, $vj);
        $e
    }};
}

/// A 3-vector from an entry expression in `i`, expanded three times.
macro_rules! vec3 {
    (|$i:ident| $e:expr) => {
        Vector3::new(vec3!(@ $i, 0, $e), vec3!(@ $i, 1, $e), vec3!(@ $i, 2, $e))
    };
    (@ $i:ident, $v:literal, $e:expr) => {{
        let $i: usize = $v;
        $e
    }};
}

/// HyQ standing joint angles (example-robot-data `hyq.srdf`, group state "standing"),
/// ordered LF, RF, LH, RH × (HAA, HFE, KFE) \[rad\].
pub const HYQ_STANDING_Q: [f64; 12] = [
    -0.2, 0.75, -1.5, -0.2, 0.75, -1.5, -0.2, -0.75, 1.5, -0.2, -0.75, 1.5,
];

/// HyQ standing base height above flat ground \[m\]: the feet are then at `z ≈ 0`
/// (foot origins at `z = −0.57751` in the base frame for [`HYQ_STANDING_Q`]).
pub const HYQ_STANDING_BASE_HEIGHT: f64 = 0.5775;

/// A leg, in the crate-wide order LF, RF, LH, RH.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Leg {
    /// Left front.
    Lf = 0,
    /// Right front.
    Rf = 1,
    /// Left hind.
    Lh = 2,
    /// Right hind.
    Rh = 3,
}

impl Leg {
    /// All legs, in order.
    pub const ALL: [Leg; 4] = [Leg::Lf, Leg::Rf, Leg::Lh, Leg::Rh];

    /// Position in [`Leg::ALL`] (0..4).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Lower-case short name: `"lf"`, `"rf"`, `"lh"`, `"rh"`.
    pub const fn name(self) -> &'static str {
        match self {
            Leg::Lf => "lf",
            Leg::Rf => "rf",
            Leg::Lh => "lh",
            Leg::Rh => "rh",
        }
    }
}

impl fmt::Display for Leg {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A joint of a leg, in chain order from the base.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum LegJoint {
    /// Hip abduction/adduction (first rotational joint from the base).
    Haa = 0,
    /// Hip flexion/extension (second).
    Hfe = 1,
    /// Knee flexion/extension (third; the foot hangs from its body).
    Kfe = 2,
}

impl LegJoint {
    /// All leg joints, in chain order.
    pub const ALL: [LegJoint; 3] = [LegJoint::Haa, LegJoint::Hfe, LegJoint::Kfe];

    /// Position in [`LegJoint::ALL`] (0..3).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Upper-case role name: `"HAA"`, `"HFE"`, `"KFE"`.
    pub const fn name(self) -> &'static str {
        match self {
            LegJoint::Haa => "HAA",
            LegJoint::Hfe => "HFE",
            LegJoint::Kfe => "KFE",
        }
    }
}

impl fmt::Display for LegJoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Index of joint `joint` of leg `leg` in the 12-joint vector: `3·leg + joint`.
pub const fn joint_index(leg: Leg, joint: LegJoint) -> usize {
    3 * leg.index() + joint.index()
}

/// Which URDF links are the base and the feet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LegFrames {
    /// The base link; all quantities are expressed in its frame. Default `"base_link"`.
    pub base: String,
    /// Foot links (contact points are their frame origins), ordered LF, RF, LH, RH.
    /// Default `["lf_foot", "rf_foot", "lh_foot", "rh_foot"]` (HyQ naming).
    pub feet: [String; 4],
}

impl Default for LegFrames {
    fn default() -> Self {
        Self {
            base: "base_link".into(),
            feet: ["lf_foot", "rf_foot", "lh_foot", "rh_foot"].map(String::from),
        }
    }
}

/// Why a URDF could not be turned into quadruped kinematics.
#[derive(Debug, Error)]
pub enum KinematicsError {
    /// The URDF itself is malformed.
    #[error(transparent)]
    Urdf(#[from] UrdfError),
    /// The base or a foot link is not in the URDF.
    #[error("{role} link `{link}` is not in the URDF")]
    UnknownLink {
        /// `"base"` or `"foot"`.
        role: &'static str,
        /// The link name asked for.
        link: String,
    },
    /// A foot link does not hang below the base link.
    #[error("foot link `{foot}` of leg {leg} is not below base link `{base}`")]
    FootNotBelowBase {
        /// The leg.
        leg: Leg,
        /// The foot link.
        foot: String,
        /// The base link.
        base: String,
    },
    /// The chain from the base to a foot does not have exactly three rotational joints (a
    /// thigh link named as the foot has two, a link below an ankle four).
    #[error(
        "leg {leg}: the chain from the base to the foot has {} rotational joint(s) {joints:?}, \
         expected 3 (HAA, HFE, KFE): the foot must hang below the knee",
        joints.len()
    )]
    WrongJointCount {
        /// The leg.
        leg: Leg,
        /// The rotational joints found, in chain order.
        joints: Vec<String>,
    },
    /// The foot frame lies on the knee (KFE) axis: the link named as the foot is the knee or
    /// shank link, not the contact point.
    #[error(
        "leg {leg}: foot link `{foot}` is {distance:.4} m from the axis of its knee joint \
         `{knee_joint}`, so it is the knee (shank) link, not the foot; {}",
        continue_hint(below)
    )]
    FootOnKneeAxis {
        /// The leg.
        leg: Leg,
        /// The link named as the foot.
        foot: String,
        /// The leg's third rotational joint (KFE).
        knee_joint: String,
        /// Distance of the foot frame origin from the knee axis \[m\] (below
        /// [`MIN_FOOT_TO_KNEE_AXIS`]).
        distance: f64,
        /// Links hanging below the named link (its subtree), in depth-first order.
        below: Vec<String>,
    },
    /// Links hang below the link named as the foot: a foot must be the end of its leg.
    #[error(
        "leg {leg}: foot link `{foot}` is not the end of its leg, the chain continues to \
         {below:?}; name the last link (its origin is the contact point) as the foot"
    )]
    FootNotLast {
        /// The leg.
        leg: Leg,
        /// The link named as the foot.
        foot: String,
        /// Links hanging below it (its subtree), in depth-first order.
        below: Vec<String>,
    },
    /// The feet are a valid set of four legs but not in the order LF, RF, LH, RH, judged by the
    /// hip (HAA joint) positions in the base frame (x forward, y left).
    #[error(
        "feet are not in the order LF, RF, LH, RH (judged by the hip positions in the base \
         frame, x forward, y left): {}; in the order LF, RF, LH, RH the feet are {}",
        misplaced_feet(suggested, seen_as),
        suggested.join(",")
    )]
    LegOrder {
        /// The leg each given foot is, by its hip position (slot `i` holds the leg of the foot
        /// given in slot `i`; the foot given there is `suggested[seen_as[i]]`).
        seen_as: [Leg; 4],
        /// The feet in the order LF, RF, LH, RH.
        suggested: [String; 4],
    },
    /// The hips do not sit one at each corner (front/hind × left/right) around their centre,
    /// so the legs cannot be told apart.
    #[error(
        "cannot tell the legs apart: the hips (HAA joints) of the feet given as LF, RF, LH, \
         RH are at {hips:?} in the base frame; expected one hip at each corner (front/hind = \
         x above/below, left/right = y above/below the hips' mean, by more than {} m; x \
         forward, y left)",
        MIN_HIP_SEPARATION
    )]
    LegGeometry {
        /// Hip (HAA joint) positions in the base frame \[m\] of the feet given as LF, RF, LH, RH.
        hips: [[f64; 3]; 4],
    },
    /// A prismatic, planar or floating joint on a leg chain.
    #[error(
        "leg {leg}: joint `{joint}` is {joint_type:?}; leg chains may only hold revolute, \
         continuous and fixed joints"
    )]
    UnsupportedJointOnLeg {
        /// The leg.
        leg: Leg,
        /// The joint.
        joint: String,
        /// Its type.
        joint_type: JointType,
    },
    /// Two legs share a moving joint (two feet on one chain).
    #[error("joint `{joint}` is on the chains of legs {first} and {second}")]
    SharedJoint {
        /// The joint.
        joint: String,
        /// The first leg using it.
        first: Leg,
        /// The second leg using it.
        second: Leg,
    },
    /// A moving joint hangs off the base or a leg but leads to no foot.
    #[error(
        "moving ({joint_type:?}) joint `{joint}` is not on a leg chain; make it fixed in the URDF"
    )]
    MovingJointOffLegs {
        /// The joint.
        joint: String,
        /// Its type.
        joint_type: JointType,
    },
    /// The base link hangs from a moving joint other than a floating one.
    #[error("base link hangs from moving ({joint_type:?}) joint `{joint}`")]
    MovingJointAboveBase {
        /// The joint.
        joint: String,
        /// Its type.
        joint_type: JointType,
    },
    /// A leg joint axis has zero (or non-finite) length.
    #[error("joint `{joint}` has a zero or non-finite axis")]
    ZeroJointAxis {
        /// The joint.
        joint: String,
    },
    /// The composite rotational inertia at `q = 0` is not positive definite, so
    /// `J^ω_com = I_c⁻¹ A_ang` is undefined.
    #[error("composite rotational inertia at q = 0 is not positive definite: {inertia:?}")]
    SingularInertia {
        /// The composite inertia about the CoM at `q = 0`, row-major.
        inertia: [[f64; 3]; 3],
    },
}

/// Position and rate limits of one joint (`±∞` where the URDF gives none).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Lower position limit \[rad\].
    pub lower: f64,
    /// Upper position limit \[rad\].
    pub upper: f64,
    /// Velocity limit \[rad/s\].
    pub velocity: f64,
    /// Effort limit \[N m\].
    pub effort: f64,
}

/// Smallest distance \[m\] of a foot frame origin from its knee (KFE) axis; closer, the link
/// named as the foot is taken to be the knee or shank link ([`KinematicsError::FootOnKneeAxis`]).
pub const MIN_FOOT_TO_KNEE_AXIS: f64 = 1e-3;

/// Smallest offset \[m\] of a hip (HAA joint) from the hips' mean, along x and along y, for the
/// leg-order check to tell front from hind and left from right ([`KinematicsError::LegGeometry`]).
pub const MIN_HIP_SEPARATION: f64 = 1e-3;

/// The tail of [`KinematicsError::FootOnKneeAxis`]'s message.
fn continue_hint(below: &[String]) -> String {
    if below.is_empty() {
        "add a foot link at the contact point (a fixed joint from the shank) and name it".into()
    } else {
        format!("the chain continues to {below:?}; name the link at the contact point")
    }
}

/// `` `FR_foot` given as LF is RF, … `` for the feet not in their slot (`ordered` in the order
/// LF, RF, LH, RH, `seen_as` the leg of the foot given in each slot).
fn misplaced_feet(ordered: &[String; 4], seen_as: &[Leg; 4]) -> String {
    let mut parts = Vec::new();
    for (slot, seen) in Leg::ALL.into_iter().zip(seen_as) {
        if slot != *seen {
            let foot = &ordered[seen.index()];
            let (slot, seen) = (slot.name().to_uppercase(), seen.name().to_uppercase());
            parts.push(format!("`{foot}` given as {slot} is {seen}"));
        }
    }
    parts.join(", ")
}

/// The tail of [`JointLimitError`]'s message when the limits leave no range.
fn locked_hint(lower: f64, upper: f64) -> &'static str {
    if lower == upper {
        " (lower = upper: URDF reads a <limit> without lower and upper as a joint locked at 0)"
    } else {
        ""
    }
}

/// A joint angle outside its URDF position limits (or not a number).
#[derive(Debug, Clone, PartialEq, Error)]
#[error(
    "joint `{joint}` ({leg} {role}, q[{index}]) = {value} rad is outside its URDF limits \
     [{lower}, {upper}] rad{}",
    locked_hint(*lower, *upper)
)]
pub struct JointLimitError {
    /// The leg.
    pub leg: Leg,
    /// The joint's role in the leg.
    pub role: LegJoint,
    /// Index in the 12-joint vector.
    pub index: usize,
    /// The URDF joint name.
    pub joint: String,
    /// The angle given \[rad\].
    pub value: f64,
    /// Lower position limit \[rad\].
    pub lower: f64,
    /// Upper position limit \[rad\].
    pub upper: f64,
}

/// Which URDF joint was taken as which leg joint, with its geometry and limits: one entry of
/// [`QuadrupedKinematics::joint_mapping`].
#[derive(Debug, Clone, PartialEq)]
pub struct JointInfo {
    /// The leg.
    pub leg: Leg,
    /// The role, by chain order from the base (HAA, HFE, KFE).
    pub role: LegJoint,
    /// Index in the 12-joint vector, [`joint_index`]`(leg, role)`.
    pub index: usize,
    /// The URDF joint name.
    pub name: String,
    /// `true` for a URDF `continuous` joint (no position limits), `false` for `revolute`.
    pub continuous: bool,
    /// Limits from the URDF (`±∞` where it gives none).
    pub limits: JointLimits,
    /// Joint origin in the base frame at `q = 0` \[m\].
    pub position: Vector3<f64>,
    /// Unit rotation axis in base-frame axes at `q = 0`.
    pub axis: Vector3<f64>,
}

/// Mass properties of one (folded) rigid body in its own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBody {
    /// Mass \[kg\].
    pub mass: f64,
    /// Centre of mass in the body frame \[m\] (zero for a massless body).
    pub com: Vector3<f64>,
    /// Rotational inertia about `com`, body-frame axes \[kg m²\].
    pub inertia: Matrix3<f64>,
}

impl RigidBody {
    /// Combines point masses with inertia `(m_i, c_i, I_i)` (all in one frame) into one body:
    /// `m = Σ m_i`, `c = Σ m_i c_i / m`,
    /// `I = Σ [I_i + m_i (‖c_i − c‖² 𝟙 − (c_i − c)(c_i − c)ᵀ)]`.
    fn combine(parts: &[(f64, Vector3<f64>, Matrix3<f64>)]) -> Self {
        let mass: f64 = parts.iter().map(|p| p.0).sum();
        let com = if mass > 0.0 {
            parts.iter().map(|p| p.1 * p.0).sum::<Vector3<f64>>() / mass
        } else {
            Vector3::zeros()
        };
        let inertia = parts
            .iter()
            .map(|(m, c, i)| i + point_mass_inertia(*m, &(c - com)))
            .sum();
        Self { mass, com, inertia }
    }
}

/// One leg joint: the fixed placement of its frame in the previous body's frame, and its axis.
///
/// Internally each moving body uses a joint-aligned frame `k' = k · Q_k` with `Q_k e_z = a_k`
/// (`Q_k` a permutation for coordinate axes), so every joint turns about its local z axis:
/// `R'_k = R'_{k−1} M_k Rz(q_k)` with the constant `M_k = Q_{k−1}ᵀ R_origin,k Q_k` costs 12
/// scalar products instead of 27 for a general axis, and the joint axis in base axes is
/// simply column 2 of `R'_k`.
#[derive(Debug, Clone, Default)]
struct JointModel {
    name: String,
    /// A URDF `continuous` joint (else `revolute`).
    continuous: bool,
    /// Rotation of the joint frame (at zero angle) in the parent body frame (URDF frames).
    origin_rot: Matrix3<f64>,
    /// Position of the joint frame origin in the parent body frame (URDF frames).
    origin_pos: Vector3<f64>,
    /// Unit axis in the joint (child body) frame.
    axis: Vector3<f64>,
    /// `Q_k`: joint-aligned frame in the joint frame.
    align: Matrix3<f64>,
    /// `M_k = Q_{k−1}ᵀ R_origin,k Q_k` (`Q_{−1} = 𝟙`).
    m: Matrix3<f64>,
    /// `Q_{k−1}ᵀ p_origin,k`.
    t: Vector3<f64>,
}

/// A rotation `Q` with `Q e_z = a` (unit `a`), built from the coordinate axis least aligned
/// with `a`, so that it is an exact signed permutation when `a` is a coordinate axis.
fn aligning_rotation(a: &Vector3<f64>) -> Matrix3<f64> {
    let i = a.iamin();
    let e = Vector3::ith(i, 1.0);
    let u = (e - a * a[i]).normalize();
    let v = a.cross(&u);
    Matrix3::from_columns(&[u, v, *a])
}

impl RigidBody {
    /// The same body seen from a frame rotated by `q` (`x_old = q x_new`).
    fn rotated(&self, q: &Matrix3<f64>) -> Self {
        Self {
            mass: self.mass,
            com: q.transpose() * self.com,
            inertia: q.transpose() * self.inertia * q,
        }
    }
}

#[derive(Debug, Clone)]
struct LegModel {
    foot_link: String,
    joints: [JointModel; 3],
    /// Bodies in URDF joint frames (for the accessors).
    bodies: [RigidBody; 3],
    /// Bodies in joint-aligned frames (for evaluation).
    aligned_bodies: [RigidBody; 3],
    /// Foot frame origin in the KFE body frame.
    foot: Vector3<f64>,
    /// The same in the KFE joint-aligned frame.
    aligned_foot: Vector3<f64>,
}

impl LegModel {
    fn new(
        foot_link: String,
        mut joints: [JointModel; 3],
        bodies: [RigidBody; 3],
        foot: Vector3<f64>,
    ) -> Self {
        let mut prev = Matrix3::identity();
        for j in &mut joints {
            j.align = aligning_rotation(&j.axis);
            j.m = prev.transpose() * j.origin_rot * j.align;
            j.t = prev.transpose() * j.origin_pos;
            prev = j.align;
        }
        Self {
            foot_link,
            aligned_bodies: std::array::from_fn(|k| bodies[k].rotated(&joints[k].align)),
            aligned_foot: joints[2].align.transpose() * foot,
            joints,
            bodies,
            foot,
        }
    }
}

/// Joint frames of one leg at a configuration, base axes.
struct LegPose<S> {
    /// Orientation of each moving body's joint-aligned frame.
    rot: [Matrix3<S>; 3],
    /// Joint positions (= body frame origins).
    pos: [Vector3<S>; 3],
    /// Unit joint axes.
    axis: [Vector3<S>; 3],
}

/// Everything the centroidal model needs at one joint configuration, base frame, base still.
///
/// Filled in one pass by [`QuadrupedKinematics::terms_into`]; plain data on the stack.
#[derive(Debug, Clone, PartialEq)]
pub struct KinematicsTerms<S: Scalar> {
    /// Foot positions `p_f` \[m\], LF, RF, LH, RH.
    pub feet_pos: [Vector3<S>; 4],
    /// Foot Jacobians `∂p_f/∂(q_haa, q_hfe, q_kfe)` of each leg w.r.t. its own three joints
    /// (rows x, y, z; columns HAA, HFE, KFE) \[m/rad\].
    pub feet_jac: [Matrix3<S>; 4],
    /// Whole-body centre of mass `c` \[m\].
    pub com: Vector3<S>,
    /// Composite (locked-joint) rotational inertia `I_c` about `c` \[kg m²\].
    pub inertia: Matrix3<S>,
    /// Angular centroidal momentum matrix `A_ang`: angular momentum about `c` per unit joint
    /// velocity \[kg m²/rad\]; columns in joint-vector order.
    pub a_angular: SMatrix<S, 3, 12>,
    /// Linear centroidal momentum matrix `A_lin = M ∂c/∂q` \[kg m/rad\].
    pub a_linear: SMatrix<S, 3, 12>,
    /// CoM-rotation Jacobian `J^ω_com = I_c⁻¹ A_ang` \[1\].
    pub j_com_rot: SMatrix<S, 3, 12>,
}

impl<S: Scalar> KinematicsTerms<S> {
    /// All zeros, to preallocate a workspace for [`QuadrupedKinematics::terms_into`].
    pub fn zeros() -> Self {
        Self {
            feet_pos: [Vector3::zeros(); 4],
            feet_jac: [Matrix3::zeros(); 4],
            com: Vector3::zeros(),
            inertia: Matrix3::zeros(),
            a_angular: SMatrix::zeros(),
            a_linear: SMatrix::zeros(),
            j_com_rot: SMatrix::zeros(),
        }
    }
}

impl<S: Scalar> Default for KinematicsTerms<S> {
    fn default() -> Self {
        Self::zeros()
    }
}

/// Kinematics and mass properties of a quadruped with three rotational joints per leg.
///
/// Built once from a URDF (any quadruped whose base-to-foot chains hold exactly three revolute
/// or continuous joints, plus any number of fixed ones); immutable, `Send + Sync`. All
/// parameters are `f64`; the evaluation methods are generic over [`Scalar`] so the same code
/// runs in `f64` and in dual numbers. See the [module docs](self) for conventions and formulas.
#[derive(Debug, Clone)]
pub struct QuadrupedKinematics {
    robot_name: String,
    base_link: String,
    legs: [LegModel; 4],
    base: RigidBody,
    total_mass: f64,
    limits: [JointLimits; 12],
}

/// The body a link belongs to: the base, or the body after joint `k` of leg `l`.
#[derive(Debug, Clone, Copy, PartialEq)]
enum BodyId {
    Base,
    Leg(usize, usize),
}

/// A rigid placement `(R, p)`: `x_outer = R x_inner + p`.
type Frame = (Matrix3<f64>, Vector3<f64>);

/// Where a link sits in its body: `x_body = rot x_link + pos`.
#[derive(Debug, Clone, Copy)]
struct Placement {
    body: BodyId,
    rot: Matrix3<f64>,
    pos: Vector3<f64>,
}

impl QuadrupedKinematics {
    /// HyQ, from the embedded [`HYQ_URDF`] with the default [`LegFrames`].
    pub fn hyq() -> Self {
        // The embedded file is fixed and covered by tests, so this cannot fail at run time.
        Self::from_urdf_str(HYQ_URDF, &LegFrames::default()).expect("embedded HyQ URDF is valid")
    }

    /// Parses URDF text and builds the kinematics.
    pub fn from_urdf_str(xml: &str, frames: &LegFrames) -> Result<Self, KinematicsError> {
        Self::from_urdf(&UrdfRobot::parse(xml)?, frames)
    }

    /// Reads a URDF file and builds the kinematics.
    pub fn from_urdf_file(
        path: impl AsRef<Path>,
        frames: &LegFrames,
    ) -> Result<Self, KinematicsError> {
        Self::from_urdf(&UrdfRobot::from_file(path)?, frames)
    }

    /// Builds the kinematics from a parsed URDF: finds the four leg chains, folds fixed joints
    /// into joint placements, and folds every link's inertia into its moving body or the base.
    pub fn from_urdf(urdf: &UrdfRobot, frames: &LegFrames) -> Result<Self, KinematicsError> {
        let base = urdf
            .link_index(&frames.base)
            .ok_or_else(|| KinematicsError::UnknownLink {
                role: "base",
                link: frames.base.clone(),
            })?;
        let joints = urdf.joints();

        // The base body: every link rigidly attached to the base link, placed in its frame.
        let base_place = rigid_placements(urdf, base)?;

        // Leg chains: walk up from each foot to the base body.
        let mut leg_of_joint: Vec<Option<(usize, usize)>> = vec![None; joints.len()];
        let mut chains: Vec<(usize, Vec<usize>)> = Vec::with_capacity(4);
        let mut foot_links = [0; 4];
        for leg in Leg::ALL {
            let foot_name = &frames.feet[leg.index()];
            let foot = urdf
                .link_index(foot_name)
                .ok_or_else(|| KinematicsError::UnknownLink {
                    role: "foot",
                    link: foot_name.clone(),
                })?;
            foot_links[leg.index()] = foot;
            let mut path = Vec::new();
            let mut link = foot;
            while base_place[link].is_none() {
                let j =
                    urdf.parent_joint(link)
                        .ok_or_else(|| KinematicsError::FootNotBelowBase {
                            leg,
                            foot: foot_name.clone(),
                            base: frames.base.clone(),
                        })?;
                path.push(j);
                link = urdf.joint_parent_link(j);
            }
            path.reverse();
            let mut moving = Vec::with_capacity(3);
            for &j in &path {
                let jt = &joints[j];
                match jt.joint_type {
                    JointType::Fixed => {}
                    JointType::Revolute | JointType::Continuous => moving.push(j),
                    t => {
                        return Err(KinematicsError::UnsupportedJointOnLeg {
                            leg,
                            joint: jt.name.clone(),
                            joint_type: t,
                        })
                    }
                }
            }
            if moving.len() != 3 {
                return Err(KinematicsError::WrongJointCount {
                    leg,
                    joints: moving.iter().map(|&j| joints[j].name.clone()).collect(),
                });
            }
            for (k, &j) in moving.iter().enumerate() {
                if let Some((first, _)) = leg_of_joint[j] {
                    return Err(KinematicsError::SharedJoint {
                        joint: joints[j].name.clone(),
                        first: Leg::ALL[first],
                        second: leg,
                    });
                }
                leg_of_joint[j] = Some((leg.index(), k));
            }
            chains.push((link, path));
        }

        // Joint placements and foot offsets: compose fixed joints along each chain.
        let mut joint_models: [[JointModel; 3]; 4] = Default::default();
        let mut feet = [Vector3::zeros(); 4];
        let mut limits = [JointLimits {
            lower: f64::NEG_INFINITY,
            upper: f64::INFINITY,
            velocity: f64::INFINITY,
            effort: f64::INFINITY,
        }; 12];
        for (l, (start, path)) in chains.iter().enumerate() {
            let (mut r, mut p) = base_place[*start].unwrap_or_default();
            let mut k = 0;
            for &j in path {
                let jt = &joints[j];
                let (ro, po) = (jt.origin.rotation(), jt.origin.translation());
                if jt.joint_type == JointType::Fixed {
                    p += r * po;
                    r *= ro;
                    continue;
                }
                let axis = Vector3::from(jt.axis);
                let n = axis.norm();
                if !(n.is_finite() && n > 1e-12) {
                    return Err(KinematicsError::ZeroJointAxis {
                        joint: jt.name.clone(),
                    });
                }
                let lim = &mut limits[3 * l + k];
                if let Some(ul) = jt.limit {
                    if jt.joint_type == JointType::Revolute {
                        lim.lower = ul.lower;
                        lim.upper = ul.upper;
                    }
                    lim.velocity = ul.velocity;
                    lim.effort = ul.effort;
                }
                joint_models[l][k] = JointModel {
                    name: jt.name.clone(),
                    continuous: jt.joint_type == JointType::Continuous,
                    origin_rot: r * ro,
                    origin_pos: r * po + p,
                    axis: axis / n,
                    ..JointModel::default()
                };
                (r, p) = (Matrix3::identity(), Vector3::zeros());
                k += 1;
            }
            feet[l] = p;
        }

        // A foot is the end of its leg and away from the knee axis (else it is the shank).
        for leg in Leg::ALL {
            let l = leg.index();
            let below: Vec<String> = subtree(urdf, foot_links[l])
                .into_iter()
                .map(|i| urdf.links()[i].name.clone())
                .collect();
            let knee = &joint_models[l][LegJoint::Kfe.index()];
            let distance = (feet[l] - knee.axis * knee.axis.dot(&feet[l])).norm();
            if distance < MIN_FOOT_TO_KNEE_AXIS {
                return Err(KinematicsError::FootOnKneeAxis {
                    leg,
                    foot: frames.feet[l].clone(),
                    knee_joint: knee.name.clone(),
                    distance,
                    below,
                });
            }
            if !below.is_empty() {
                return Err(KinematicsError::FootNotLast {
                    leg,
                    foot: frames.feet[l].clone(),
                    below,
                });
            }
        }
        check_leg_order(
            &frames.feet,
            &std::array::from_fn(|l| joint_models[l][LegJoint::Haa.index()].origin_pos),
        )?;

        // Inertia folding: place every link reachable from the base in its body frame.
        let links = urdf.links();
        let mut place: Vec<Option<Placement>> = base_place
            .iter()
            .map(|bp| {
                bp.map(|(rot, pos)| Placement {
                    body: BodyId::Base,
                    rot,
                    pos,
                })
            })
            .collect();
        let mut stack: Vec<usize> = (0..links.len()).filter(|&l| place[l].is_some()).collect();
        let mut parts: Vec<(BodyId, f64, Vector3<f64>, Matrix3<f64>)> = Vec::new();
        while let Some(link) = stack.pop() {
            let Some(Placement {
                body,
                rot: r,
                pos: p,
            }) = place[link]
            else {
                continue;
            };
            if let Some(inr) = &links[link].inertial {
                let ri = r * inr.origin.rotation();
                parts.push((
                    body,
                    inr.mass,
                    r * inr.origin.translation() + p,
                    ri * inr.inertia.matrix() * ri.transpose(),
                ));
            }
            for &j in urdf.child_joints(link) {
                let child = urdf.joint_child_link(j);
                if place[child].is_some() {
                    continue;
                }
                let jt = &joints[j];
                place[child] = Some(match (jt.joint_type, leg_of_joint[j]) {
                    (JointType::Fixed, _) => Placement {
                        body,
                        rot: r * jt.origin.rotation(),
                        pos: r * jt.origin.translation() + p,
                    },
                    (_, Some((l, k))) => Placement {
                        body: BodyId::Leg(l, k),
                        rot: Matrix3::identity(),
                        pos: Vector3::zeros(),
                    },
                    (t, None) => {
                        return Err(KinematicsError::MovingJointOffLegs {
                            joint: jt.name.clone(),
                            joint_type: t,
                        })
                    }
                });
                stack.push(child);
            }
        }
        let body_of = |id: BodyId| {
            let selected: Vec<_> = parts
                .iter()
                .filter(|p| p.0 == id)
                .map(|p| (p.1, p.2, p.3))
                .collect();
            RigidBody::combine(&selected)
        };

        let mut joint_models = joint_models.into_iter();
        let legs = std::array::from_fn(|l| {
            LegModel::new(
                frames.feet[l].clone(),
                joint_models.next().unwrap_or_default(),
                std::array::from_fn(|k| body_of(BodyId::Leg(l, k))),
                feet[l],
            )
        });
        let base_body = body_of(BodyId::Base);
        let total_mass = parts.iter().map(|p| p.1).sum();
        let model = Self {
            robot_name: urdf.name.clone(),
            base_link: frames.base.clone(),
            legs,
            base: base_body,
            total_mass,
            limits,
        };
        let inertia = model.terms::<f64>(&SVector::zeros()).inertia;
        if inertia.cholesky().is_none() {
            return Err(KinematicsError::SingularInertia {
                inertia: inertia.transpose().into(),
            });
        }
        Ok(model)
    }

    /// The URDF `<robot name>`.
    pub fn robot_name(&self) -> &str {
        &self.robot_name
    }

    /// The base link name.
    pub fn base_link(&self) -> &str {
        &self.base_link
    }

    /// The foot link names, LF, RF, LH, RH.
    pub fn foot_links(&self) -> [&str; 4] {
        std::array::from_fn(|l| self.legs[l].foot_link.as_str())
    }

    /// Total mass `M` of all links reachable from the base \[kg\].
    pub fn total_mass(&self) -> f64 {
        self.total_mass
    }

    /// URDF names of the 12 joints, in joint-vector order.
    pub fn joint_names(&self) -> [&str; 12] {
        std::array::from_fn(|i| self.legs[i / 3].joints[i % 3].name.as_str())
    }

    /// Limits of the 12 joints, in joint-vector order.
    pub fn joint_limits(&self) -> &[JointLimits; 12] {
        &self.limits
    }

    /// Lower position limits \[rad\] (`−∞` for continuous joints).
    pub fn lower_limits(&self) -> [f64; 12] {
        self.limits.map(|l| l.lower)
    }

    /// Upper position limits \[rad\] (`+∞` for continuous joints).
    pub fn upper_limits(&self) -> [f64; 12] {
        self.limits.map(|l| l.upper)
    }

    /// Which URDF joint was taken as each leg joint (roles by chain order from the base), with
    /// its type, limits, and origin and axis in the base frame at `q = 0`; joint-vector order.
    pub fn joint_mapping(&self) -> [JointInfo; 12] {
        let poses: [LegPose<f64>; 4] =
            std::array::from_fn(|l| Self::leg_pose(&self.legs[l], [0.0; 3]));
        std::array::from_fn(|i| {
            let (leg, role) = (Leg::ALL[i / 3], LegJoint::ALL[i % 3]);
            let model = &self.legs[leg.index()].joints[role.index()];
            let pose = &poses[leg.index()];
            JointInfo {
                leg,
                role,
                index: i,
                name: model.name.clone(),
                continuous: model.continuous,
                limits: self.limits[i],
                position: pose.pos[role.index()],
                axis: pose.axis[role.index()],
            }
        })
    }

    /// Checks that every angle of `q` lies within its joint's URDF position limits (bounds
    /// included; continuous joints accept any finite angle); the first violation, in
    /// joint-vector order, is the error. A non-finite angle is always a violation.
    pub fn check_joint_limits(&self, q: &SVector<f64, 12>) -> Result<(), JointLimitError> {
        for (i, (lim, &value)) in self.limits.iter().zip(q.iter()).enumerate() {
            if !(value.is_finite() && lim.lower <= value && value <= lim.upper) {
                return Err(JointLimitError {
                    leg: Leg::ALL[i / 3],
                    role: LegJoint::ALL[i % 3],
                    index: i,
                    joint: self.legs[i / 3].joints[i % 3].name.clone(),
                    value,
                    lower: lim.lower,
                    upper: lim.upper,
                });
            }
        }
        Ok(())
    }

    /// The middle of each joint's position limits (0 for a continuous joint): a configuration
    /// that always passes [`QuadrupedKinematics::check_joint_limits`], though not a standing one.
    pub fn middle_of_limits(&self) -> SVector<f64, 12> {
        SVector::from_fn(|i, _| {
            let l = &self.limits[i];
            if l.lower.is_finite() && l.upper.is_finite() {
                0.5 * (l.lower + l.upper)
            } else {
                0.0
            }
        })
    }

    /// The base body (base link and everything fixed to it), base frame.
    pub fn base_body(&self) -> &RigidBody {
        &self.base
    }

    /// The moving body after joint `joint` of leg `leg`, in that joint's frame.
    pub fn leg_body(&self, leg: Leg, joint: LegJoint) -> &RigidBody {
        &self.legs[leg.index()].bodies[joint.index()]
    }

    /// Placement `(R, p)` of a joint frame at zero angle in the previous body's frame (the base
    /// frame for HAA): `x_prev = R x_joint + p`, fixed joints in between folded in.
    pub fn joint_origin(&self, leg: Leg, joint: LegJoint) -> (Matrix3<f64>, Vector3<f64>) {
        let j = &self.legs[leg.index()].joints[joint.index()];
        (j.origin_rot, j.origin_pos)
    }

    /// Unit rotation axis of a joint in its own frame.
    pub fn joint_axis(&self, leg: Leg, joint: LegJoint) -> Vector3<f64> {
        self.legs[leg.index()].joints[joint.index()].axis
    }

    /// Foot frame origin in the KFE body frame \[m\].
    pub fn foot_offset(&self, leg: Leg) -> Vector3<f64> {
        self.legs[leg.index()].foot
    }

    /// Joint-aligned frames of one leg: `R'_k = R'_{k−1} M_k Rz(q_k)`,
    /// `p_k = p_{k−1} + R'_{k−1} t_k`, axis `R'_k e_z` (see [`JointModel`]).
    #[inline(always)]
    fn leg_pose<S: Scalar>(leg: &LegModel, q: [S; 3]) -> LegPose<S> {
        let [j0, j1, j2] = &leg.joints;
        let r0 = const_times_rot_z(&j0.m, q[0]);
        let p0 = j0.t.map(S::from);
        let r1 = times_rot_z(&mat_mul_f(&r0, &j1.m), q[1]);
        let p1 = mat_vec_f(&r0, &j1.t) + p0;
        let r2 = times_rot_z(&mat_mul_f(&r1, &j2.m), q[2]);
        let p2 = mat_vec_f(&r1, &j2.t) + p1;
        let z = |r: &Matrix3<S>| Vector3::new(r[(0, 2)], r[(1, 2)], r[(2, 2)]);
        LegPose {
            axis: [z(&r0), z(&r1), z(&r2)],
            rot: [r0, r1, r2],
            pos: [p0, p1, p2],
        }
    }

    #[inline(always)]
    fn leg_q<S: Scalar>(q: &SVector<S, 12>, l: usize) -> [S; 3] {
        [q[3 * l], q[3 * l + 1], q[3 * l + 2]]
    }

    /// Foot position and its Jacobian column `a_k × (p_f − p_k)` for each joint.
    #[inline(always)]
    fn foot_of<S: Scalar>(leg: &LegModel, pose: &LegPose<S>) -> (Vector3<S>, Matrix3<S>) {
        let pf = mat_vec_f(&pose.rot[2], &leg.aligned_foot) + pose.pos[2];
        let jac = Matrix3::from_columns(&[
            cross(&pose.axis[0], &(pf - pose.pos[0])),
            cross(&pose.axis[1], &(pf - pose.pos[1])),
            cross(&pose.axis[2], &(pf - pose.pos[2])),
        ]);
        (pf, jac)
    }

    /// Foot position and 3×3 Jacobian of one leg from its own three joint angles
    /// `(q_haa, q_hfe, q_kfe)`, base frame.
    pub fn leg_foot_position_and_jacobian<S: Scalar>(
        &self,
        leg: Leg,
        q_leg: &Vector3<S>,
    ) -> (Vector3<S>, Matrix3<S>) {
        let model = &self.legs[leg.index()];
        Self::foot_of(
            model,
            &Self::leg_pose(model, [q_leg[0], q_leg[1], q_leg[2]]),
        )
    }

    /// Foot positions in the base frame, LF, RF, LH, RH.
    pub fn feet_positions<S: Scalar>(&self, q: &SVector<S, 12>) -> [Vector3<S>; 4] {
        std::array::from_fn(|l| {
            let leg = &self.legs[l];
            let pose = Self::leg_pose(leg, Self::leg_q(q, l));
            mat_vec_f(&pose.rot[2], &leg.aligned_foot) + pose.pos[2]
        })
    }

    /// Foot positions and per-leg 3×3 foot Jacobians (see [`KinematicsTerms::feet_jac`]).
    pub fn feet_positions_and_jacobians<S: Scalar>(
        &self,
        q: &SVector<S, 12>,
    ) -> ([Vector3<S>; 4], [Matrix3<S>; 4]) {
        let feet: [(Vector3<S>, Matrix3<S>); 4] = std::array::from_fn(|l| {
            let leg = &self.legs[l];
            Self::foot_of(leg, &Self::leg_pose(leg, Self::leg_q(q, l)))
        });
        (feet.map(|f| f.0), feet.map(|f| f.1))
    }

    /// Whole-body centre of mass in the base frame, `c = Σ_b m_b c_b / M`.
    pub fn com<S: Scalar>(&self, q: &SVector<S, 12>) -> Vector3<S> {
        let mut mc = (self.base.com * self.base.mass).map(S::from);
        for (l, leg) in self.legs.iter().enumerate() {
            let pose = Self::leg_pose(leg, Self::leg_q(q, l));
            for (k, body) in leg.aligned_bodies.iter().enumerate() {
                mc += mat_vec_f(&pose.rot[k], &(body.com * body.mass))
                    + scale(&pose.pos[k], body.mass);
            }
        }
        mc.map(|x| x / self.total_mass)
    }

    /// All kinematic and centroidal terms at `q` in one pass (see [`KinematicsTerms`]).
    pub fn terms<S: Scalar>(&self, q: &SVector<S, 12>) -> KinematicsTerms<S> {
        let mut out = KinematicsTerms::zeros();
        self.terms_into(q, &mut out);
        out
    }

    /// [`QuadrupedKinematics::terms`] into a caller-owned workspace (every field is overwritten).
    pub fn terms_into<S: Scalar>(&self, q: &SVector<S, 12>, out: &mut KinematicsTerms<S>) {
        // Pass 1, per leg: joint frames, feet, body CoMs c_b = R_b com_b + p_b, body inertias
        // R_b I_b R_bᵀ, and the mass-weighted CoM sum.
        let mut pos = [[Vector3::<S>::zeros(); 3]; 4];
        let mut axis = [[Vector3::<S>::zeros(); 3]; 4];
        let mut coms = [[Vector3::<S>::zeros(); 3]; 4];
        let mut inertias = [[Matrix3::<S>::zeros(); 3]; 4];
        let mut mc = (self.base.com * self.base.mass).map(S::from);
        for (l, leg) in self.legs.iter().enumerate() {
            let pose = Self::leg_pose(leg, Self::leg_q(q, l));
            (out.feet_pos[l], out.feet_jac[l]) = Self::foot_of(leg, &pose);
            for (k, body) in leg.aligned_bodies.iter().enumerate() {
                let c = mat_vec_f(&pose.rot[k], &body.com) + pose.pos[k];
                mc += scale(&c, body.mass);
                coms[l][k] = c;
                inertias[l][k] = rotate_inertia(&pose.rot[k], &body.inertia);
            }
            pos[l] = pose.pos;
            axis[l] = pose.axis;
        }
        let com = mc.map(|x| x / self.total_mass);
        out.com = com;

        // Pass 2: G_b = I_b + m_b (‖c_b − c‖² 𝟙 − (c_b − c)(c_b − c)ᵀ), I_c = Σ_b G_b, and the
        // momentum-matrix columns from the sums over the bodies downstream of each joint.
        let mut inertia = self.base.inertia.map(S::from)
            + point_mass_inertia(self.base.mass, &(self.base.com.map(S::from) - com));
        for (l, leg) in self.legs.iter().enumerate() {
            let mut g_sum = Matrix3::<S>::zeros();
            let mut m_sum = 0.0;
            let mut mc_sum = Vector3::<S>::zeros();
            // From the KFE body up to the HAA body.
            for k in (0..3).rev() {
                let body = &leg.aligned_bodies[k];
                let c = coms[l][k];
                g_sum += inertias[l][k] + point_mass_inertia(body.mass, &(c - com));
                m_sum += body.mass;
                mc_sum += scale(&c, body.mass);
                let (a, p) = (&axis[l][k], &pos[l][k]);
                let col = 3 * l + k;
                // A_lin[:, j] = a × Σ m_b (c_b − p_j)
                let lin = cross(a, &(mc_sum - scale(p, m_sum)));
                // A_ang[:, j] = G_{≥j} a + Σ m_b (c_b − c) × (a × (c − p_j))
                let mx = mc_sum - scale(&com, m_sum);
                let ang = mat_vec(&g_sum, a) + cross(&mx, &cross(a, &(com - p)));
                for r in 0..3 {
                    out.a_linear[(r, col)] = lin[r];
                    out.a_angular[(r, col)] = ang[r];
                }
            }
            inertia += g_sum;
        }
        out.inertia = inertia;

        // J^ω_com = I_c⁻¹ A_ang.
        let inv = sym_inverse(&inertia);
        for col in 0..12 {
            let a = Vector3::new(
                out.a_angular[(0, col)],
                out.a_angular[(1, col)],
                out.a_angular[(2, col)],
            );
            let j = mat_vec(&inv, &a);
            for r in 0..3 {
                out.j_com_rot[(r, col)] = j[r];
            }
        }
    }

    /// Composite rotational inertia `I_c` about the CoM (a full [`QuadrupedKinematics::terms`]
    /// evaluation; use that when more than one term is needed).
    pub fn composite_inertia<S: Scalar>(&self, q: &SVector<S, 12>) -> Matrix3<S> {
        self.terms(q).inertia
    }

    /// Centroidal momentum matrix `(A_ang, A_lin)` for the joint velocities (full evaluation).
    pub fn centroidal_momentum_matrix<S: Scalar>(
        &self,
        q: &SVector<S, 12>,
    ) -> (SMatrix<S, 3, 12>, SMatrix<S, 3, 12>) {
        let t = self.terms(q);
        (t.a_angular, t.a_linear)
    }

    /// CoM-rotation Jacobian `J^ω_com = I_c⁻¹ A_ang` (full evaluation).
    pub fn com_rotation_jacobian<S: Scalar>(&self, q: &SVector<S, 12>) -> SMatrix<S, 3, 12> {
        self.terms(q).j_com_rot
    }
}

/// The links below `link` (its subtree without itself), depth first.
fn subtree(urdf: &UrdfRobot, link: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let mut stack: Vec<usize> = urdf.child_joints(link).iter().rev().copied().collect();
    while let Some(j) = stack.pop() {
        let child = urdf.joint_child_link(j);
        out.push(child);
        stack.extend(urdf.child_joints(child).iter().rev());
    }
    out
}

/// The leg a hip at `hip` is, relative to the hips' mean `centre` (x forward, y left); `None`
/// within [`MIN_HIP_SEPARATION`] of either centre line.
fn leg_at(hip: &Vector3<f64>, centre: &Vector3<f64>) -> Option<Leg> {
    let (dx, dy) = (hip.x - centre.x, hip.y - centre.y);
    if dx.abs() <= MIN_HIP_SEPARATION || dy.abs() <= MIN_HIP_SEPARATION {
        return None;
    }
    Some(match (dx > 0.0, dy > 0.0) {
        (true, true) => Leg::Lf,
        (true, false) => Leg::Rf,
        (false, true) => Leg::Lh,
        (false, false) => Leg::Rh,
    })
}

/// Checks that the feet, given in the slots LF, RF, LH, RH, belong to legs whose hips
/// (HAA joint origins, base frame) are front-left, front-right, hind-left, hind-right of the
/// hips' mean.
fn check_leg_order(feet: &[String; 4], hips: &[Vector3<f64>; 4]) -> Result<(), KinematicsError> {
    let centre = hips.iter().sum::<Vector3<f64>>() / 4.0;
    let seen: Vec<Option<Leg>> = hips.iter().map(|h| leg_at(h, &centre)).collect();
    let geometry = || KinematicsError::LegGeometry {
        hips: hips.map(|h| h.into()),
    };
    let mut seen_as = [Leg::Lf; 4];
    let mut suggested: [Option<&String>; 4] = [None; 4];
    for (i, s) in seen.iter().enumerate() {
        let leg = s.ok_or_else(geometry)?;
        if suggested[leg.index()].replace(&feet[i]).is_some() {
            return Err(geometry());
        }
        seen_as[i] = leg;
    }
    if seen_as == Leg::ALL {
        return Ok(());
    }
    Err(KinematicsError::LegOrder {
        seen_as,
        suggested: suggested.map(|f| f.cloned().unwrap_or_default()),
    })
}

/// Links that could be feet: the leaves below `base` with exactly three revolute or continuous
/// joints (and only fixed joints besides) between the base body and them, in URDF file order.
/// A starting point for [`LegFrames::feet`] when bringing a new robot; their order still has to
/// be LF, RF, LH, RH (which [`QuadrupedKinematics::from_urdf`] checks).
pub fn foot_candidates(urdf: &UrdfRobot, base: &str) -> Result<Vec<String>, KinematicsError> {
    let base = urdf
        .link_index(base)
        .ok_or_else(|| KinematicsError::UnknownLink {
            role: "base",
            link: base.to_owned(),
        })?;
    let place = rigid_placements(urdf, base)?;
    let mut out = Vec::new();
    for (i, link) in urdf.links().iter().enumerate() {
        if !urdf.child_joints(i).is_empty() || place[i].is_some() {
            continue;
        }
        let (mut at, mut moving, mut ok) = (i, 0, true);
        while place[at].is_none() {
            let Some(j) = urdf.parent_joint(at) else {
                ok = false;
                break;
            };
            match urdf.joints()[j].joint_type {
                JointType::Fixed => {}
                JointType::Revolute | JointType::Continuous => moving += 1,
                _ => ok = false,
            }
            at = urdf.joint_parent_link(j);
        }
        if ok && moving == 3 {
            out.push(link.name.clone());
        }
    }
    Ok(out)
}

/// Placements `(R, p)` (`x_base = R x_link + p`) of the links rigidly attached to `base`
/// through fixed joints, in either direction; `None` for all other links. The tree ends above
/// the base at a floating joint; any other moving joint there is an error.
fn rigid_placements(urdf: &UrdfRobot, base: usize) -> Result<Vec<Option<Frame>>, KinematicsError> {
    let joints = urdf.joints();
    let mut place = vec![None; urdf.links().len()];
    place[base] = Some((Matrix3::identity(), Vector3::zeros()));
    let mut stack = vec![base];
    while let Some(link) = stack.pop() {
        let Some((r, p)) = place[link] else {
            continue;
        };
        for &j in urdf.child_joints(link) {
            let child = urdf.joint_child_link(j);
            let jt = &joints[j];
            if jt.joint_type == JointType::Fixed && place[child].is_none() {
                place[child] = Some((r * jt.origin.rotation(), r * jt.origin.translation() + p));
                stack.push(child);
            }
        }
        let Some(j) = urdf.parent_joint(link) else {
            continue;
        };
        let parent = urdf.joint_parent_link(j);
        let jt = &joints[j];
        match jt.joint_type {
            JointType::Fixed if place[parent].is_none() => {
                // x_parent = Ro x_link + po  ⇒  x_link = Roᵀ (x_parent − po).
                let rt = r * jt.origin.rotation().transpose();
                place[parent] = Some((rt, p - rt * jt.origin.translation()));
                stack.push(parent);
            }
            JointType::Fixed | JointType::Floating => {}
            t => {
                return Err(KinematicsError::MovingJointAboveBase {
                    joint: jt.name.clone(),
                    joint_type: t,
                })
            }
        }
    }
    Ok(place)
}

// Small fixed-size helpers, written out entry by entry: with dual numbers every scalar
// operation is a vector operation, and explicit code avoids nalgebra's generic loops and the
// temporaries they copy around.

/// `m (‖d‖² 𝟙 − d dᵀ)`: inertia of a point mass `m` at offset `d` (parallel-axis term).
#[inline(always)]
fn point_mass_inertia<S: Scalar>(m: f64, d: &Vector3<S>) -> Matrix3<S> {
    let (x, y, z) = (d[0], d[1], d[2]);
    let (xx, yy, zz) = (x * x, y * y, z * z);
    let (xy, xz, yz) = (-(x * y) * m, -(x * z) * m, -(y * z) * m);
    Matrix3::new(
        (yy + zz) * m,
        xy,
        xz,
        xy,
        (xx + zz) * m,
        yz,
        xz,
        yz,
        (xx + yy) * m,
    )
}

/// `a × b`.
#[inline(always)]
fn cross<S: Scalar>(a: &Vector3<S>, b: &Vector3<S>) -> Vector3<S> {
    Vector3::new(
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    )
}

/// `v · s` for a constant `s`.
#[inline(always)]
fn scale<S: Scalar>(v: &Vector3<S>, s: f64) -> Vector3<S> {
    Vector3::new(v[0] * s, v[1] * s, v[2] * s)
}

/// `A · B` for a scalar matrix `A` and a constant `B`.
#[inline(always)]
fn mat_mul_f<S: Scalar>(a: &Matrix3<S>, b: &Matrix3<f64>) -> Matrix3<S> {
    mat3!(|i, j| a[(i, 0)] * b[(0, j)] + a[(i, 1)] * b[(1, j)] + a[(i, 2)] * b[(2, j)])
}

/// `A · Rz(q)`: columns `(A₀ cos q + A₁ sin q, A₁ cos q − A₀ sin q, A₂)`.
#[inline(always)]
fn times_rot_z<S: Scalar>(a: &Matrix3<S>, q: S) -> Matrix3<S> {
    let (s, c) = q.sin_cos();
    let col0 = vec3!(|i| a[(i, 0)] * c + a[(i, 1)] * s);
    let col1 = vec3!(|i| a[(i, 1)] * c - a[(i, 0)] * s);
    Matrix3::new(
        col0[0],
        col1[0],
        a[(0, 2)],
        col0[1],
        col1[1],
        a[(1, 2)],
        col0[2],
        col1[2],
        a[(2, 2)],
    )
}

/// `A · Rz(q)` for a constant `A`.
#[inline(always)]
fn const_times_rot_z<S: Scalar>(a: &Matrix3<f64>, q: S) -> Matrix3<S> {
    let (s, c) = q.sin_cos();
    let col0 = vec3!(|i| c * a[(i, 0)] + s * a[(i, 1)]);
    let col1 = vec3!(|i| c * a[(i, 1)] - s * a[(i, 0)]);
    let col2 = a.column(2).map(S::from);
    Matrix3::from_columns(&[col0, col1, col2])
}

/// `A · v` for a constant `v`.
#[inline(always)]
fn mat_vec_f<S: Scalar>(a: &Matrix3<S>, v: &Vector3<f64>) -> Vector3<S> {
    vec3!(|i| a[(i, 0)] * v[0] + a[(i, 1)] * v[1] + a[(i, 2)] * v[2])
}

/// `A · v`.
#[inline(always)]
fn mat_vec<S: Scalar>(a: &Matrix3<S>, v: &Vector3<S>) -> Vector3<S> {
    vec3!(|i| a[(i, 0)] * v[0] + a[(i, 1)] * v[1] + a[(i, 2)] * v[2])
}

/// `R I Rᵀ` for a constant symmetric `I`, computing the six distinct entries only.
#[inline(always)]
fn rotate_inertia<S: Scalar>(r: &Matrix3<S>, i: &Matrix3<f64>) -> Matrix3<S> {
    let t = mat_mul_f(r, i);
    macro_rules! e {
        ($a:literal, $b:literal) => {
            t[($a, 0)] * r[($b, 0)] + t[($a, 1)] * r[($b, 1)] + t[($a, 2)] * r[($b, 2)]
        };
    }
    let (xx, yy, zz) = (e!(0, 0), e!(1, 1), e!(2, 2));
    let (xy, xz, yz) = (e!(0, 1), e!(0, 2), e!(1, 2));
    Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz)
}

/// Inverse of a symmetric 3×3 matrix by cofactors (`I_c` is positive definite, so `det > 0`).
#[inline(always)]
fn sym_inverse<S: Scalar>(m: &Matrix3<S>) -> Matrix3<S> {
    let (a, b, c) = (m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let (d, e, f) = (m[(1, 1)], m[(1, 2)], m[(2, 2)]);
    let c00 = d * f - e * e;
    let c01 = c * e - b * f;
    let c02 = b * e - c * d;
    let c11 = a * f - c * c;
    let c12 = b * c - a * e;
    let c22 = a * d - b * b;
    let inv_det = S::from(1.0) / (a * c00 + b * c01 + c * c02);
    let (c00, c01, c02) = (c00 * inv_det, c01 * inv_det, c02 * inv_det);
    let (c11, c12, c22) = (c11 * inv_det, c12 * inv_det, c22 * inv_det);
    Matrix3::new(c00, c01, c02, c01, c11, c12, c02, c12, c22)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hyq_structure() {
        let k = QuadrupedKinematics::hyq();
        assert_eq!(k.joint_names()[0], "lf_haa_joint");
        assert_eq!(k.joint_names()[11], "rh_kfe_joint");
        assert!((k.total_mass() - 86.774005).abs() < 1e-9);
        // Trunk, base_link and IMU folded into the base.
        assert!((k.base_body().mass - (60.96 + 1e-6 + 0.018)).abs() < 1e-12);
        // Foot (1e-6 kg) folded into the lower leg.
        assert!((k.leg_body(Leg::Lf, LegJoint::Kfe).mass - (0.881 + 1e-6)).abs() < 1e-12);
        assert_eq!(k.lower_limits()[2], -2.44346095279);
    }

    #[test]
    fn model_is_send_and_sync() {
        fn check<T: Send + Sync>() {}
        check::<QuadrupedKinematics>();
    }

    #[test]
    fn aligning_rotation_maps_z_to_the_axis() {
        for a in [
            Vector3::x(),
            Vector3::y(),
            Vector3::z(),
            -Vector3::y(),
            Vector3::new(0.3, -0.5, 0.8).normalize(),
        ] {
            let q = aligning_rotation(&a);
            assert!((q * Vector3::z() - a).norm() < 1e-15);
            assert!((q.transpose() * q - Matrix3::identity()).norm() < 1e-15);
            assert!((q.determinant() - 1.0).abs() < 1e-15);
        }
    }

    #[test]
    fn sym_inverse_is_inverse() {
        let m = Matrix3::new(4.0, 0.1, -0.3, 0.1, 11.0, -0.07, -0.3, -0.07, 12.0);
        assert!((sym_inverse(&m) * m - Matrix3::identity()).norm() < 1e-14);
    }
}
