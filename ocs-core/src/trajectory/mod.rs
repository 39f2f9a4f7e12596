//! Time grids, trajectories, feedback policies and value functions.
//!
//! Everything here lives on a time grid that may repeat a time: at a switching (or partition)
//! time the grid holds the point that ends one interval and the point that starts the next. A
//! query at exactly such a time takes the *right* side (the interval that starts there) unless
//! the left limit is asked for.

use crate::problem::Mode;
use nalgebra::{SMatrix, SVector};
use serde::{Deserialize, Serialize};

/// Segment `[i, i+1]` of `times` containing `t` and the weight `w ∈ [0, 1]` of point `i + 1`;
/// clamped to the ends. `left` selects the left limit at a repeated time.
#[inline]
pub fn locate(times: &[f64], t: f64, left: bool) -> (usize, f64) {
    let n = times.len();
    if n < 2 {
        return (0, 0.0);
    }
    let j = if left {
        times.partition_point(|&s| s < t)
    } else {
        times.partition_point(|&s| s <= t)
    };
    // Segment (j−1, j), clamped to the first / last real segment.
    let i = j.clamp(1, n - 1) - 1;
    let (a, b) = (times[i], times[i + 1]);
    let w = if b > a {
        ((t - a) / (b - a)).clamp(0.0, 1.0)
    } else {
        1.0
    };
    (i, w)
}

/// `(1 − w) a + w b` for any nalgebra matrix.
#[inline]
pub fn lerp<const R: usize, const C: usize>(
    a: &SMatrix<f64, R, C>,
    b: &SMatrix<f64, R, C>,
    w: f64,
) -> SMatrix<f64, R, C> {
    a * (1.0 - w) + b * w
}

/// A state-input trajectory on a time grid, with the active mode and interval ends marked.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Trajectory<const NX: usize, const NU: usize> {
    /// Grid times (non-decreasing; repeated at interval boundaries).
    pub times: Vec<f64>,
    /// States.
    pub states: Vec<SVector<f64, NX>>,
    /// Inputs.
    pub inputs: Vec<SVector<f64, NU>>,
    /// Active mode at each point.
    pub modes: Vec<Mode>,
    /// True at the last point of a mode interval, where that mode's terminal cost is charged.
    pub mode_ends: Vec<bool>,
}

impl<const NX: usize, const NU: usize> Trajectory<NX, NU> {
    /// Number of grid points.
    pub fn len(&self) -> usize {
        self.times.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.times.is_empty()
    }

    /// Removes all points, keeping the storage.
    pub fn clear(&mut self) {
        self.times.clear();
        self.states.clear();
        self.inputs.clear();
        self.modes.clear();
        self.mode_ends.clear();
    }

    /// Appends a point.
    pub fn push(
        &mut self,
        t: f64,
        x: SVector<f64, NX>,
        u: SVector<f64, NU>,
        mode: Mode,
        mode_end: bool,
    ) {
        self.times.push(t);
        self.states.push(x);
        self.inputs.push(u);
        self.modes.push(mode);
        self.mode_ends.push(mode_end);
    }

    /// Copies `other` into `self`, reusing storage.
    pub fn assign(&mut self, other: &Self) {
        self.times.clone_from(&other.times);
        self.states.clone_from(&other.states);
        self.inputs.clone_from(&other.inputs);
        self.modes.clone_from(&other.modes);
        self.mode_ends.clone_from(&other.mode_ends);
    }

    /// Linearly interpolated state at `t`.
    pub fn state_at(&self, t: f64) -> SVector<f64, NX> {
        let (i, w) = locate(&self.times, t, false);
        if self.times.len() < 2 {
            return self.states[0];
        }
        lerp(&self.states[i], &self.states[i + 1], w)
    }

    /// Linearly interpolated input at `t`.
    pub fn input_at(&self, t: f64) -> SVector<f64, NU> {
        let (i, w) = locate(&self.times, t, false);
        if self.times.len() < 2 {
            return self.inputs[0];
        }
        lerp(&self.inputs[i], &self.inputs[i + 1], w)
    }
}

/// An affine feedback policy `u(x, t) = u_ff(t) + K(t) x`, linear in time between grid points.
///
/// A plain `Send` value: the MPC hands one to the controller, which evaluates it at its own
/// rate.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Policy<const NX: usize, const NU: usize> {
    /// Grid times.
    pub times: Vec<f64>,
    /// Feedforward `u_ff`.
    pub feedforward: Vec<SVector<f64, NU>>,
    /// Feedback gains `K`.
    pub gains: Vec<SMatrix<f64, NU, NX>>,
}

impl<const NX: usize, const NU: usize> Policy<NX, NU> {
    /// A constant input `u` on `[t0, tf]` without feedback.
    pub fn constant(t0: f64, tf: f64, u: SVector<f64, NU>) -> Self {
        Self {
            times: vec![t0, tf],
            feedforward: vec![u, u],
            gains: vec![SMatrix::zeros(); 2],
        }
    }

    /// A constant input around an operating point: `u = ū + K (x − x̄)`.
    pub fn affine(
        t0: f64,
        tf: f64,
        u: SVector<f64, NU>,
        k: SMatrix<f64, NU, NX>,
        x: SVector<f64, NX>,
    ) -> Self {
        let uff = u - k * x;
        Self {
            times: vec![t0, tf],
            feedforward: vec![uff, uff],
            gains: vec![k, k],
        }
    }

    /// True when there is nothing to evaluate.
    pub fn is_empty(&self) -> bool {
        self.times.is_empty()
    }

    /// `u(x, t)`; at a repeated grid time the right side, or the left limit with `left`.
    /// Outside the grid the nearest end is held.
    #[inline]
    pub fn input(&self, t: f64, x: &SVector<f64, NX>, left: bool) -> SVector<f64, NU> {
        if self.times.len() < 2 {
            return self.feedforward[0] + self.gains[0] * x;
        }
        let (i, w) = locate(&self.times, t, left);
        let uff = lerp(&self.feedforward[i], &self.feedforward[i + 1], w);
        let k = lerp(&self.gains[i], &self.gains[i + 1], w);
        uff + k * x
    }
}

/// Quadratic value function `V(x, t) = s₀ + (x − x̄)ᵀ(𝐬 + 𝐬_e) + ½ (x − x̄)ᵀ S (x − x̄)` on a grid
/// (Algorithm 1, line 28): `𝐬` from the costs, `𝐬_e` from the constraint residuals.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ValueFunction<const NX: usize> {
    /// Grid times.
    pub times: Vec<f64>,
    /// Nominal states `x̄` the expansion is around.
    pub nominal: Vec<SVector<f64, NX>>,
    /// `S`.
    pub hessian: Vec<SMatrix<f64, NX, NX>>,
    /// `𝐬`.
    pub gradient: Vec<SVector<f64, NX>>,
    /// `𝐬_e`.
    pub constraint_gradient: Vec<SVector<f64, NX>>,
    /// `s₀`.
    pub constant: Vec<f64>,
}

impl<const NX: usize> ValueFunction<NX> {
    /// `∂V/∂x (x, t) = 𝐬 + 𝐬_e + S (x − x̄)` (right side at repeated times).
    pub fn gradient_at(&self, t: f64, x: &SVector<f64, NX>) -> SVector<f64, NX> {
        let (i, w) = locate(&self.times, t, false);
        let j = (i + 1).min(self.times.len() - 1);
        let dx = x - lerp(&self.nominal[i], &self.nominal[j], w);
        lerp(&self.gradient[i], &self.gradient[j], w)
            + lerp(
                &self.constraint_gradient[i],
                &self.constraint_gradient[j],
                w,
            )
            + lerp(&self.hessian[i], &self.hessian[j], w) * dx
    }

    /// `V(x, t)` (right side at repeated times).
    pub fn value(&self, t: f64, x: &SVector<f64, NX>) -> f64 {
        let (i, w) = locate(&self.times, t, false);
        let j = (i + 1).min(self.times.len() - 1);
        let dx = x - lerp(&self.nominal[i], &self.nominal[j], w);
        let s = lerp(&self.gradient[i], &self.gradient[j], w)
            + lerp(
                &self.constraint_gradient[i],
                &self.constraint_gradient[j],
                w,
            );
        let h = lerp(&self.hessian[i], &self.hessian[j], w);
        let c = self.constant[i] * (1.0 - w) + self.constant[j] * w;
        c + dx.dot(&s) + 0.5 * dx.dot(&(h * dx))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locate_handles_repeated_times_and_clamping() {
        let t = [0.0, 1.0, 2.0, 2.0, 3.0];
        assert_eq!(locate(&t, 0.5, false), (0, 0.5));
        assert_eq!(locate(&t, 2.0, false), (3, 0.0)); // right side: segment (2⁺, 3)
        assert_eq!(locate(&t, 2.0, true), (1, 1.0)); // left limit: segment (1, 2⁻)
        assert_eq!(locate(&t, 2.5, false), (3, 0.5));
        assert_eq!(locate(&t, -1.0, false), (0, 0.0));
        assert_eq!(locate(&t, 9.0, false), (3, 1.0));
    }

    #[test]
    fn policy_is_piecewise_linear_and_right_continuous() {
        let p = Policy::<1, 1> {
            times: vec![0.0, 1.0, 1.0, 2.0],
            feedforward: vec![
                SVector::from([0.0]),
                SVector::from([1.0]),
                SVector::from([5.0]),
                SVector::from([7.0]),
            ],
            gains: vec![SMatrix::from([[2.0]]); 4],
        };
        let x = SVector::from([1.0]);
        assert_eq!(p.input(0.5, &x, false)[0], 2.5);
        assert_eq!(p.input(1.0, &x, false)[0], 7.0);
        assert_eq!(p.input(1.0, &x, true)[0], 3.0);
        assert_eq!(p.input(1.5, &x, false)[0], 8.0);
    }
}
