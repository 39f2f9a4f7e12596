//! Legged robots: URDF reading, quadruped kinematics with centroidal mass properties, and the
//! HyQ switched model of the paper (CoM dynamics plus full kinematics) with its gaits and task.
//!
//! - [`urdf`]: a small URDF reader (links, inertials, joints, limits) with typed errors; the
//!   HyQ description ships as [`HYQ_URDF`].
//! - [`kinematics`]: [`QuadrupedKinematics`], built from any quadruped URDF with three rotational
//!   joints per leg, evaluating foot positions and Jacobians, the whole-body CoM, the composite
//!   inertia, the centroidal momentum matrix and the CoM-rotation Jacobian, generic over
//!   [`ocs_core::Scalar`]. Building one checks the feet (each the end of a three-joint leg, away
//!   from the knee axis, in the order LF, RF, LH, RH by hip position) and reports which URDF
//!   joint became which leg joint ([`QuadrupedKinematics::joint_mapping`]); `docs/own_quadruped.md`
//!   walks through bringing another robot.
//! - [`hyq`]: the switched model — 24 states, 24 inputs, contact constraints per mode, tracking
//!   cost — as the fast hand-differentiated [`Hyq`] and the macro-differentiated
//!   [`HyqReference`] ([`hyq_reference`]) that tests hold it to.
//! - [`gait`]: contact flags and modes ([`ContactFlags`]: bit `i` of a [`ocs_core::Mode`] = leg
//!   `i` in contact), periodic [`Gait`]s (stance, trot, standing trot, pace, bound, static walk;
//!   TOML files in `data/hyq/gaits/`) and [`GaitSchedule`]s that expand into mode schedules.
//! - [`swing`]: the swing-foot velocity profile `c(t)`; [`cost`]: the weights `Q`, `R`, `Q_f`;
//!   [`euler`]: ZYX Euler angles; [`centroidal`]: the per-leg structure behind the fast
//!   derivatives.
//!
//! Conventions throughout: legs LF, RF, LH, RH; joints per leg HAA, HFE, KFE; the joint vector
//! `q ∈ ℝ¹²` is LF(haa, hfe, kfe), RF, LH, RH; kinematic terms are expressed in the base-link
//! frame.

pub mod centroidal;
pub mod cost;
pub mod euler;
pub mod gait;
pub mod hyq;
pub mod hyq_reference;
pub mod kinematics;
pub mod swing;
pub mod urdf;

pub use cost::{HyqWeights, InputWeights, StateWeights, WeightsError};
pub use gait::{ActivePhase, ContactFlags, Gait, GaitError, GaitPhase, GaitSchedule, GaitSegment};
pub use hyq::{
    Hyq, HyqError, HyqSettings, HYQ_INEQUALITY_CAPACITY, HYQ_NU, HYQ_NX, HYQ_STATE_INPUT_CAPACITY,
};
pub use hyq_reference::{composite_inertia_rate, HyqReference};
pub use kinematics::{
    foot_candidates, joint_index, JointInfo, JointLimitError, JointLimits, KinematicsError,
    KinematicsTerms, Leg, LegFrames, LegJoint, QuadrupedKinematics, RigidBody,
    HYQ_STANDING_BASE_HEIGHT, HYQ_STANDING_Q, MIN_FOOT_TO_KNEE_AXIS, MIN_HIP_SEPARATION,
};
pub use swing::SwingProfile;
pub use urdf::{UrdfError, UrdfRobot, HYQ_URDF};
