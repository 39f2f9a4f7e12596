//! Diagonal tracking-cost weights of the legged models, loadable from TOML.
//!
//! The cost of the paper (section IV-A) tracks a goal state `x_d` around the
//! gravity-compensating input `u_d(σ)` of the active mode `σ`:
//!
//! ```text
//! L(x, u) = ½ (x − x_d)ᵀ Q (x − x_d) + ½ (u − u_d(σ))ᵀ R (u − u_d(σ)),
//! Φ(x)    = ½ (x − x_d)ᵀ Q_f (x − x_d)    (at the end of every mode, as J_i of the paper)
//! ```
//!
//! with diagonal `Q`, `R`, `Q_f` built from [`StateWeights`] and [`InputWeights`]: each table
//! has a `scale` and per-block entries, `diag = scale · entries`, as in OCS2's task files.
//!
//! The defaults ([`HyqWeights::default`], `data/hyq/task.toml`) are the HyQ task of OCS2's
//! 2017 release. With the state ordering `x = [θ (yaw, pitch, roll), p, ω, v, q]` and the
//! input ordering `u = [λ_LF, λ_RF, λ_LH, λ_RH, q̇]`, the diagonals are exactly
//!
//! ```text
//! Q   = diag(1000, 1000, 1000,   0, 0, 1000,   100, 100, 100,   0, 0, 0,   100 × 12)
//! R   = diag(0.001 × 12,   (1.5, 1, 1) × 4)        (q̇ per leg: HAA, HFE, KFE)
//! Q_f = diag(1000 × 6,   100 × 6,   10 × 12)
//! ```
//!
//! i.e. `Q = 10 · {orientation 100, base height 100, angular velocity 10, joints 10}` (no weight
//! on the horizontal position or the linear velocity), `R = 10⁻³ · {forces 1, joint velocities
//! 1500 (HAA), 1000 (HFE, KFE)}`, `Q_f = {pose 1000, velocities 100, joints 10}`.

use nalgebra::SVector;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// An invalid weight.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum WeightsError {
    /// A weight is negative or not finite.
    #[error("weight `{table}.{field}` is {value}; weights must be finite and non-negative")]
    Invalid {
        /// Table: `state`, `input` or `final_state`.
        table: &'static str,
        /// Field in the table.
        field: &'static str,
        /// The offending value (the scale or an entry).
        value: f64,
    },
    /// An input weight is zero: `R` must be positive definite.
    #[error("input weight `input.{field}` is zero; R must be positive definite")]
    SingularInputWeight {
        /// Field in the `input` table.
        field: &'static str,
    },
}

fn check(table: &'static str, field: &'static str, values: &[f64]) -> Result<(), WeightsError> {
    match values.iter().find(|v| !(v.is_finite() && **v >= 0.0)) {
        Some(&value) => Err(WeightsError::Invalid {
            table,
            field,
            value,
        }),
        None => Ok(()),
    }
}

/// Diagonal state weights, `diag = scale · [orientation, position, angular_velocity,
/// linear_velocity, joints × 4 legs]`. A TOML table must give every field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateWeights {
    /// Factor on every entry.
    pub scale: f64,
    /// Euler angles `θ` (yaw, pitch, roll).
    pub orientation: [f64; 3],
    /// CoM position `p` (x, y, z; z is the base height).
    pub position: [f64; 3],
    /// CoM angular velocity `ω` (base frame).
    pub angular_velocity: [f64; 3],
    /// CoM linear velocity `v` (world frame).
    pub linear_velocity: [f64; 3],
    /// Joint angles (HAA, HFE, KFE), the same for every leg.
    pub joints: [f64; 3],
}

impl StateWeights {
    /// The 24 diagonal entries.
    pub fn diagonal(&self) -> SVector<f64, 24> {
        let mut d = SVector::zeros();
        for i in 0..3 {
            d[i] = self.orientation[i];
            d[3 + i] = self.position[i];
            d[6 + i] = self.angular_velocity[i];
            d[9 + i] = self.linear_velocity[i];
            for leg in 0..4 {
                d[12 + 3 * leg + i] = self.joints[i];
            }
        }
        d * self.scale
    }

    fn validate(&self, table: &'static str) -> Result<(), WeightsError> {
        check(table, "scale", &[self.scale])?;
        check(table, "orientation", &self.orientation)?;
        check(table, "position", &self.position)?;
        check(table, "angular_velocity", &self.angular_velocity)?;
        check(table, "linear_velocity", &self.linear_velocity)?;
        check(table, "joints", &self.joints)
    }
}

/// Diagonal input weights, `diag = scale · [contact_force × 4 legs, joint_velocity × 4 legs]`.
/// A TOML table must give every field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputWeights {
    /// Factor on every entry.
    pub scale: f64,
    /// Contact force components (x, y, z, world frame), the same for every leg.
    pub contact_force: [f64; 3],
    /// Joint velocities (HAA, HFE, KFE), the same for every leg.
    pub joint_velocity: [f64; 3],
}

impl InputWeights {
    /// The 24 diagonal entries.
    pub fn diagonal(&self) -> SVector<f64, 24> {
        let mut d = SVector::zeros();
        for leg in 0..4 {
            for i in 0..3 {
                d[3 * leg + i] = self.contact_force[i];
                d[12 + 3 * leg + i] = self.joint_velocity[i];
            }
        }
        d * self.scale
    }

    fn validate(&self) -> Result<(), WeightsError> {
        check("input", "scale", &[self.scale])?;
        check("input", "contact_force", &self.contact_force)?;
        check("input", "joint_velocity", &self.joint_velocity)?;
        for (field, v) in [
            ("scale", &[self.scale][..]),
            ("contact_force", &self.contact_force[..]),
            ("joint_velocity", &self.joint_velocity[..]),
        ] {
            if v.contains(&0.0) {
                return Err(WeightsError::SingularInputWeight { field });
            }
        }
        Ok(())
    }
}

/// The three weight tables: running state `Q`, input `R`, terminal `Q_f`.
///
/// In TOML each of `[state]`, `[input]`, `[final_state]` may be omitted (keeping its default);
/// a table that is given must be complete.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HyqWeights {
    /// `Q`. Default `10 · {orientation 100, position (0, 0, 100), angular velocity 10, linear
    /// velocity 0, joints 10}`.
    pub state: StateWeights,
    /// `R`. Default `10⁻³ · {forces 1, joint velocities (1500, 1000, 1000)}`.
    pub input: InputWeights,
    /// `Q_f`. Default `{orientation and position 1000, velocities 100, joints 10}`.
    pub final_state: StateWeights,
}

impl Default for HyqWeights {
    fn default() -> Self {
        Self {
            state: StateWeights {
                scale: 10.0,
                orientation: [100.0; 3],
                position: [0.0, 0.0, 100.0],
                angular_velocity: [10.0; 3],
                linear_velocity: [0.0; 3],
                joints: [10.0; 3],
            },
            input: InputWeights {
                scale: 1e-3,
                contact_force: [1.0; 3],
                joint_velocity: [1500.0, 1000.0, 1000.0],
            },
            final_state: StateWeights {
                scale: 1.0,
                orientation: [1000.0; 3],
                position: [1000.0; 3],
                angular_velocity: [100.0; 3],
                linear_velocity: [100.0; 3],
                joints: [10.0; 3],
            },
        }
    }
}

impl HyqWeights {
    /// Every weight finite and non-negative, every input weight positive.
    pub fn validate(&self) -> Result<(), WeightsError> {
        self.state.validate("state")?;
        self.final_state.validate("final_state")?;
        self.input.validate()
    }
}
