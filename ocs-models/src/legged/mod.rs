//! Legged robots: URDF reading and quadruped kinematics with centroidal mass properties.
//!
//! - [`urdf`]: a small URDF reader (links, inertials, joints, limits) with typed errors; the
//!   HyQ description ships as [`HYQ_URDF`].
//! - [`kinematics`]: [`QuadrupedKinematics`], built from any quadruped URDF with three rotational
//!   joints per leg, evaluating foot positions and Jacobians, the whole-body CoM, the composite
//!   inertia, the centroidal momentum matrix and the CoM-rotation Jacobian, generic over
//!   [`ocs_core::Scalar`].
//!
//! Conventions throughout: legs LF, RF, LH, RH; joints per leg HAA, HFE, KFE; the joint vector
//! `q ∈ ℝ¹²` is LF(haa, hfe, kfe), RF, LH, RH; everything is expressed in the base-link frame.

pub mod kinematics;
pub mod urdf;

pub use kinematics::{
    joint_index, JointLimits, KinematicsError, KinematicsTerms, Leg, LegFrames, LegJoint,
    QuadrupedKinematics, RigidBody, HYQ_STANDING_BASE_HEIGHT, HYQ_STANDING_Q,
};
pub use urdf::{UrdfError, UrdfRobot, HYQ_URDF};
