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

/// Number of states of the cartpole.
pub const CARTPOLE_NX: usize = 4;
/// Number of inputs of the cartpole.
pub const CARTPOLE_NU: usize = 1;

/// Cartpole parameters and task (defaults: OCS2's cartpole example).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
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

impl Cartpole {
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
