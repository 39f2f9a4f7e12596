//! The cartpole swing-up, defined as in OCS2's cartpole example.
//!
//! State `x = [θ, p, θ̇, ṗ]` (pole angle, θ = 0 upright; cart position; their rates), input the
//! cart force `u`. The pole is a uniform rod of length `L`: `l = L/2`, `J = mL²/12`,
//! `J_s = J + m l²`. The dynamics are
//!
//! ```text
//! ⎡ J_s       m l cosθ ⎤ ⎡θ̈⎤   ⎡ m l g sinθ          ⎤
//! ⎣ m l cosθ  M + m    ⎦ ⎣p̈⎦ = ⎣ u + m l θ̇² sinθ ⎦
//! ```
//!
//! and the cost `J = ∫ ½ R u² dt + ½ (x − x*)ᵀ Q_f (x − x*)` (running state weight `Q = 0`),
//! with the optional input limit `|u| ≤ u_max` as two inequalities `u_max ∓ u ≥ 0`.

use nalgebra::{SMatrix, SVector};
use ocs_core::{ConstraintVec, Mode, Scalar};
use ocs_derive::system;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A cartpole parameter out of its physical range ([`Cartpole::validate`]).
#[derive(Debug, Clone, PartialEq, Error)]
#[error("cartpole `{field}` = {value:e} {reason}")]
pub struct CartpoleError {
    /// The field, e.g. `input_limit` or `final_weight[2]`.
    pub field: String,
    /// Its value.
    pub value: f64,
    /// The range it must be in.
    pub reason: &'static str,
}

/// Number of states of the cartpole.
pub const CARTPOLE_NX: usize = 4;
/// Number of inputs of the cartpole.
pub const CARTPOLE_NU: usize = 1;

/// Cartpole parameters and task (defaults: OCS2's cartpole example).
///
/// Plain data; [`validate`](Self::validate) checks it (deserialisation does, so a file cannot
/// give a NaN or infeasible input limit). Build one by hand with `..Default::default()` and
/// call `validate` before solving: the solver cannot tell a NaN limit from no constraint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CartpoleFile")]
pub struct Cartpole {
    /// Cart mass `M` \[kg\]. Default 2.0.
    pub cart_mass: f64,
    /// Pole mass `m` \[kg\]. Default 0.2.
    pub pole_mass: f64,
    /// Pole length `L` \[m\] (uniform rod). Default 1.0.
    pub pole_length: f64,
    /// Gravity `g` \[m/s²\]. Default 9.81.
    pub gravity: f64,
    /// Input weight `R`. Default 0.1.
    pub input_weight: f64,
    /// Running state weight `Q` (diagonal). Default 0.
    pub state_weight: [f64; 4],
    /// Final state weight `Q_f` (diagonal). Default diag(5, 1, 1, 1).
    pub final_weight: [f64; 4],
    /// Target state `x*`. Default 0 (upright, at the origin, at rest).
    pub target: [f64; 4],
    /// Input limit `u_max` \[N\]; `None` for no limit. Default `Some(5.0)`.
    pub input_limit: Option<f64>,
}

impl Default for Cartpole {
    fn default() -> Self {
        Self {
            cart_mass: 2.0,
            pole_mass: 0.2,
            pole_length: 1.0,
            gravity: 9.81,
            input_weight: 0.1,
            state_weight: [0.0; 4],
            final_weight: [5.0, 1.0, 1.0, 1.0],
            target: [0.0; 4],
            input_limit: Some(5.0),
        }
    }
}

/// The file form of a [`Cartpole`], checked by [`Cartpole::validate`] on the way in.
#[derive(Deserialize)]
#[serde(default, deny_unknown_fields)]
struct CartpoleFile {
    cart_mass: f64,
    pole_mass: f64,
    pole_length: f64,
    gravity: f64,
    input_weight: f64,
    state_weight: [f64; 4],
    final_weight: [f64; 4],
    target: [f64; 4],
    input_limit: Option<f64>,
}

impl Default for CartpoleFile {
    fn default() -> Self {
        let c = Cartpole::default();
        Self {
            cart_mass: c.cart_mass,
            pole_mass: c.pole_mass,
            pole_length: c.pole_length,
            gravity: c.gravity,
            input_weight: c.input_weight,
            state_weight: c.state_weight,
            final_weight: c.final_weight,
            target: c.target,
            input_limit: c.input_limit,
        }
    }
}

impl TryFrom<CartpoleFile> for Cartpole {
    type Error = CartpoleError;
    fn try_from(f: CartpoleFile) -> Result<Self, CartpoleError> {
        let c = Cartpole {
            cart_mass: f.cart_mass,
            pole_mass: f.pole_mass,
            pole_length: f.pole_length,
            gravity: f.gravity,
            input_weight: f.input_weight,
            state_weight: f.state_weight,
            final_weight: f.final_weight,
            target: f.target,
            input_limit: f.input_limit,
        };
        c.validate()?;
        Ok(c)
    }
}

impl Cartpole {
    /// Checks every parameter: masses, length and input weight finite and > 0, gravity and
    /// target finite, weights finite and ≥ 0, and the input limit, if any, finite and > 0
    /// (a NaN limit would disable the constraint silently, a negative one makes it
    /// infeasible).
    pub fn validate(&self) -> Result<(), CartpoleError> {
        let err = |field: String, value: f64, reason| {
            Err(CartpoleError {
                field,
                value,
                reason,
            })
        };
        let positive = [
            ("cart_mass", self.cart_mass),
            ("pole_mass", self.pole_mass),
            ("pole_length", self.pole_length),
            ("input_weight", self.input_weight),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return err(field.into(), v, "must be finite and > 0");
            }
        }
        if !self.gravity.is_finite() {
            return err("gravity".into(), self.gravity, "must be finite");
        }
        for (name, w) in [
            ("state_weight", &self.state_weight),
            ("final_weight", &self.final_weight),
        ] {
            for (i, &v) in w.iter().enumerate() {
                if !(v.is_finite() && v >= 0.0) {
                    return err(format!("{name}[{i}]"), v, "must be finite and ≥ 0");
                }
            }
        }
        for (i, &v) in self.target.iter().enumerate() {
            if !v.is_finite() {
                return err(format!("target[{i}]"), v, "must be finite");
            }
        }
        if let Some(limit) = self.input_limit {
            if !(limit.is_finite() && limit > 0.0) {
                return err(
                    "input_limit".into(),
                    limit,
                    "must be finite and > 0 (None for no limit)",
                );
            }
        }
        Ok(())
    }

    /// The swing-up start of OCS2's example: hanging down (θ = 3.14), at rest.
    // 3.14, not π: OCS2's example starts there, and the reference optimum is for that state.
    #[allow(clippy::approx_constant)]
    pub fn initial_state() -> SVector<f64, 4> {
        SVector::from([3.14, 0.0, 0.0, 0.0])
    }

    fn weighted_error<S: Scalar>(x: &SVector<S, 4>, target: &[f64; 4], w: &[f64; 4]) -> S {
        let mut c = S::zero();
        for i in 0..4 {
            let e = x[i] - S::from(target[i]);
            c += e * e * w[i];
        }
        c * 0.5
    }

    /// The mass matrix of the dynamics at angle θ (f64), for tests.
    pub fn mass_matrix(&self, theta: f64) -> SMatrix<f64, 2, 2> {
        let (m, l) = (self.pole_mass, self.pole_length * 0.5);
        let js = m * self.pole_length * self.pole_length / 12.0 + m * l * l;
        let off = m * l * theta.cos();
        SMatrix::<f64, 2, 2>::new(js, off, off, self.cart_mass + m)
    }
}

#[system(states = 4, inputs = 1)]
impl Cartpole {
    /// Cartpole dynamics (module docs), solved for `[θ̈, p̈]` by Cramer's rule.
    #[flow]
    pub fn flow<S: Scalar>(
        &self,
        _mode: Mode,
        _t: f64,
        x: &SVector<S, 4>,
        u: &SVector<S, 1>,
    ) -> SVector<S, 4> {
        let (m, big_m, g) = (self.pole_mass, self.cart_mass, self.gravity);
        let l = self.pole_length * 0.5;
        let js = m * self.pole_length * self.pole_length / 12.0 + m * l * l;
        let (s, c) = (x[0].sin(), x[0].cos());
        let off = c * (m * l);
        let rhs0 = s * (m * l * g);
        let rhs1 = u[0] + x[2] * x[2] * s * (m * l);
        let det = S::from(js * (big_m + m)) - off * off;
        let theta_dd = (rhs0 * (big_m + m) - off * rhs1) / det;
        let p_dd = (rhs1 * js - off * rhs0) / det;
        SVector::from([x[2], x[3], theta_dd, p_dd])
    }

    /// `½ R u² + ½ (x − x*)ᵀ Q (x − x*)`.
    #[running_cost]
    pub fn running_cost<S: Scalar>(
        &self,
        _mode: Mode,
        _t: f64,
        x: &SVector<S, 4>,
        u: &SVector<S, 1>,
    ) -> S {
        u[0] * u[0] * (0.5 * self.input_weight)
            + Self::weighted_error(x, &self.target, &self.state_weight)
    }

    /// `½ (x − x*)ᵀ Q_f (x − x*)`.
    #[terminal_cost]
    pub fn final_cost<S: Scalar>(&self, _mode: Mode, _t: f64, x: &SVector<S, 4>) -> S {
        Self::weighted_error(x, &self.target, &self.final_weight)
    }

    /// `u_max − u ≥ 0`, `u_max + u ≥ 0` when a limit is set.
    #[inequality]
    pub fn input_limits<S: Scalar>(
        &self,
        _mode: Mode,
        _t: f64,
        _x: &SVector<S, 4>,
        u: &SVector<S, 1>,
    ) -> ConstraintVec<S, 2> {
        let mut h = ConstraintVec::new();
        if let Some(limit) = self.input_limit {
            h.push(S::from(limit) - u[0]);
            h.push(u[0] + limit);
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_parameters_are_refused_naming_the_field() {
        Cartpole::default().validate().unwrap();
        for (limit, shown) in [(f64::NAN, "NaN"), (-5.0, "-5e0"), (0.0, "0e0")] {
            let c = Cartpole {
                input_limit: Some(limit),
                ..Default::default()
            };
            assert_eq!(
                c.validate().unwrap_err().to_string(),
                format!(
                    "cartpole `input_limit` = {shown} must be finite and > 0 (None for no limit)"
                )
            );
        }
        let c = Cartpole {
            final_weight: [1.0, 1.0, -1.0, 1.0],
            ..Default::default()
        };
        assert_eq!(c.validate().unwrap_err().field, "final_weight[2]");
        let c = Cartpole {
            pole_mass: f64::INFINITY,
            ..Default::default()
        };
        assert_eq!(c.validate().unwrap_err().field, "pole_mass");
    }

    #[test]
    fn deserialisation_validates() {
        let c: Cartpole = toml::from_str("input_limit = 7.0").unwrap();
        assert_eq!(c.input_limit, Some(7.0));
        assert_eq!(c.cart_mass, Cartpole::default().cart_mass);
        let back: Cartpole = toml::from_str(&toml::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        let e = toml::from_str::<Cartpole>("input_limit = nan")
            .unwrap_err()
            .to_string();
        assert!(e.contains("input_limit"), "{e}");
        let e = toml::from_str::<Cartpole>("input_limit = -5.0")
            .unwrap_err()
            .to_string();
        assert!(e.contains("must be finite and > 0"), "{e}");
        assert!(toml::from_str::<Cartpole>("cart_mas = 1.0").is_err());
    }
}
