//! A switched linear-quadratic test system with three modes of different dynamics, a
//! state-input equality constraint in one mode and a state-only constraint in another.
//!
//! `ẋ = A_σ x + B_σ u` with `x ∈ ℝ³`, `u ∈ ℝ²`, cost `∫ ½(xᵀQx + uᵀRu) dt` and a terminal cost
//! `½ xᵀ Q_f x` at the end of every mode. Mode 0: free; mode 1: `u₀ + u₁ − 0.5 x₀ = 0`;
//! mode 2: `x₂ − 0.1 = 0` (state-only, handled by penalty). Being linear-quadratic, its optimum
//! can be computed independently (a Riccati sweep on a fine grid), which the solver tests use.

use nalgebra::{SMatrix, SVector};
use ocs_core::{ConstraintVec, Mode, Scalar};
use ocs_derive::system;

/// The switched linear test system (see module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct SwitchedLinear {
    /// `A_σ` per mode.
    pub a: [SMatrix<f64, 3, 3>; 3],
    /// `B_σ` per mode.
    pub b: [SMatrix<f64, 3, 2>; 3],
    /// Running state weight `Q`.
    pub q: SMatrix<f64, 3, 3>,
    /// Running input weight `R`.
    pub r: SMatrix<f64, 2, 2>,
    /// Terminal weight `Q_f`, charged at the end of every mode.
    pub qf: SMatrix<f64, 3, 3>,
    /// Enables the state-input equality of mode 1.
    pub input_constraint: bool,
    /// Enables the state-only equality of mode 2.
    pub state_constraint: bool,
}

impl Default for SwitchedLinear {
    fn default() -> Self {
        Self {
            a: [
                SMatrix::<f64, 3, 3>::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, -0.5, -0.2, -0.1),
                SMatrix::<f64, 3, 3>::new(-0.3, 0.5, 0.0, -0.5, -0.3, 0.2, 0.0, 0.0, 0.4),
                SMatrix::<f64, 3, 3>::new(0.1, 0.0, 1.0, 0.0, -1.0, 0.3, 0.2, 0.0, -0.2),
            ],
            b: [
                SMatrix::<f64, 3, 2>::new(0.0, 0.0, 1.0, 0.0, 0.0, 1.0),
                SMatrix::<f64, 3, 2>::new(1.0, 0.0, 0.0, 1.0, 0.5, 0.5),
                SMatrix::<f64, 3, 2>::new(0.0, 1.0, 1.0, 0.0, 0.3, -0.4),
            ],
            q: SMatrix::from_diagonal(&SVector::from([1.0, 0.5, 0.2])),
            r: SMatrix::<f64, 2, 2>::new(0.5, 0.1, 0.1, 0.8),
            qf: SMatrix::from_diagonal(&SVector::from([2.0, 1.0, 1.0])),
            input_constraint: true,
            state_constraint: true,
        }
    }
}

fn lift<S: Scalar, const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> SMatrix<S, R, C> {
    m.map(S::from)
}

impl SwitchedLinear {
    fn index(mode: Mode) -> usize {
        (mode.0 as usize).min(2)
    }
}

#[system(states = 3, inputs = 2)]
impl SwitchedLinear {
    /// `ẋ = A_σ x + B_σ u`.
    #[flow]
    pub fn flow<S: Scalar>(
        &self,
        mode: Mode,
        _t: f64,
        x: &SVector<S, 3>,
        u: &SVector<S, 2>,
    ) -> SVector<S, 3> {
        let i = Self::index(mode);
        lift::<S, 3, 3>(&self.a[i]) * x + lift::<S, 3, 2>(&self.b[i]) * u
    }

    /// `½(xᵀQx + uᵀRu)`.
    #[running_cost]
    pub fn cost<S: Scalar>(&self, _mode: Mode, _t: f64, x: &SVector<S, 3>, u: &SVector<S, 2>) -> S {
        let qx = lift::<S, 3, 3>(&self.q) * x;
        let ru = lift::<S, 2, 2>(&self.r) * u;
        (x.dot(&qx) + u.dot(&ru)) * 0.5
    }

    /// `½ xᵀ Q_f x`.
    #[terminal_cost]
    pub fn terminal<S: Scalar>(&self, _mode: Mode, _t: f64, x: &SVector<S, 3>) -> S {
        x.dot(&(lift::<S, 3, 3>(&self.qf) * x)) * 0.5
    }

    /// Mode 1: `u₀ + u₁ − 0.5 x₀ = 0`.
    #[state_input_equality]
    pub fn g1<S: Scalar>(
        &self,
        mode: Mode,
        _t: f64,
        x: &SVector<S, 3>,
        u: &SVector<S, 2>,
    ) -> ConstraintVec<S, 1> {
        let mut g = ConstraintVec::new();
        if self.input_constraint && Self::index(mode) == 1 {
            g.push(u[0] + u[1] - x[0] * 0.5);
        }
        g
    }

    /// Mode 2: `x₂ − 0.1 = 0`.
    #[state_equality]
    pub fn g2<S: Scalar>(&self, mode: Mode, _t: f64, x: &SVector<S, 3>) -> ConstraintVec<S, 1> {
        let mut g = ConstraintVec::new();
        if self.state_constraint && Self::index(mode) == 2 {
            g.push(x[2] - 0.1);
        }
        g
    }
}
