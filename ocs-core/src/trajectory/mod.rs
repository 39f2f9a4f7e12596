//! Time grids, trajectories, feedback policies and value functions.
//!
//! Everything here lives on a time grid that may repeat a time: at a switching (or partition)
//! time the grid holds the point that ends one interval and the point that starts the next. A
//! query at exactly such a time takes the *right* side (the interval that starts there) unless
//! the left limit is asked for.

use crate::problem::{InequalityLq, Mode, ModelError, SwitchedSystem};
use nalgebra::{DVector, SMatrix, SVector};
use serde::{Deserialize, Serialize};
use thiserror::Error;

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

/// The interpolated affine law `lerp(u_a, u_b, w) + lerp(K_a, K_b, w) (x − lerp(x_a, x_b, w))`
/// without forming the interpolated gain: bit for bit the value of those [`lerp`]s and
/// nalgebra's matrix-vector product (each entry of `K` interpolated the same way, the product
/// summed column after column), one pass over both gains and no gain-sized temporaries (a
/// rollout evaluates it at every integrator stage).
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) fn lerp_affine<const NX: usize, const NU: usize>(
    u_a: &SVector<f64, NU>,
    u_b: &SVector<f64, NU>,
    k_a: &SMatrix<f64, NU, NX>,
    k_b: &SMatrix<f64, NU, NX>,
    x_a: &SVector<f64, NX>,
    x_b: &SVector<f64, NX>,
    w: f64,
    x: &SVector<f64, NX>,
) -> SVector<f64, NU> {
    let v = 1.0 - w;
    let mut y = [0.0; NU];
    if NX > 0 {
        let ka = k_a.as_slice();
        let kb = k_b.as_slice();
        for j in 0..NX {
            let d = x[j] - (x_a[j] * v + x_b[j] * w);
            let (ca, cb) = (&ka[j * NU..(j + 1) * NU], &kb[j * NU..(j + 1) * NU]);
            if j == 0 {
                for ((y, a), b) in y.iter_mut().zip(ca).zip(cb) {
                    *y = (a * v + b * w) * d;
                }
            } else {
                // (`y + p` is `p + y`: nalgebra's `p + 1·y`, exactly.)
                for ((y, a), b) in y.iter_mut().zip(ca).zip(cb) {
                    *y += (a * v + b * w) * d;
                }
            }
        }
    }
    SVector::from_fn(|i, _| (u_a[i] * v + u_b[i] * w) + y[i])
}

/// Whether every entry of `s` is finite, branch-free so that it vectorises (`0·v` is ±0 for a
/// finite `v` and NaN for ±∞ and NaN): for checking solver data every call (a per-entry
/// `is_finite` test cost ~3 µs of a HyQ LQ point).
pub fn all_finite(s: &[f64]) -> bool {
    let mut acc = [0.0f64; 8];
    let chunks = s.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += v * 0.0;
        }
    }
    for (a, v) in acc.iter_mut().zip(tail) {
        *a += v * 0.0;
    }
    acc.iter().all(|&a| a == 0.0)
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

    /// Copies `other` into `self`, reusing storage, with at least `other`'s capacity: a copy
    /// of a solver's buffer then grows only when the solver's own does (an MPC's pooled plans
    /// would otherwise each reallocate at the first horizon longer than they had seen).
    pub fn assign(&mut self, other: &Self) {
        self.clear();
        let n = other.len();
        copy_into(&mut self.times, &other.times, n);
        copy_into(&mut self.states, &other.states, n);
        copy_into(&mut self.inputs, &other.inputs, n);
        copy_into(&mut self.modes, &other.modes, n);
        copy_into(&mut self.mode_ends, &other.mode_ends, n);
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

/// How a policy's raw affine law is corrected before it is applied: the same correction the
/// solver's rollouts applied, so that the policy reproduces the solved trajectory.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum InputProjection {
    /// The affine law as it is (the relaxed-barrier method, or a policy built by hand).
    #[default]
    None,
    /// The paper's inequality projection (section II-C): every violated linearised
    /// inequality row `h_i + ∂h_i/∂u δu ≥ 0` is met by `u ← u − h_i/‖∂h_i/∂u‖² ∂h_i/∂uᵀ`,
    /// repeated up to `max_passes` times (see `InequalityMethod::Projection`).
    Inequalities {
        /// Projection passes.
        max_passes: usize,
    },
}

/// Why a [`Policy`] was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PolicyError {
    /// A policy needs at least one grid point.
    #[error("a policy needs at least one grid point")]
    Empty,
    /// The per-point arrays differ in length.
    #[error("policy arrays differ in length: {times} times, {feedforward} feedforwards, {gains} gains, {modes} modes")]
    LengthMismatch {
        /// Times.
        times: usize,
        /// Feedforward vectors.
        feedforward: usize,
        /// Gain matrices.
        gains: usize,
        /// Modes.
        modes: usize,
    },
    /// The reference states are not one per grid time.
    #[error("policy has {times} times but {states} reference states")]
    ReferenceLength {
        /// Times.
        times: usize,
        /// Reference states.
        states: usize,
    },
    /// The grid times are not finite or decrease.
    #[error("policy time {index} ({time:e}) is not finite or precedes the one before it")]
    BadTime {
        /// Index of the offending time.
        index: usize,
        /// Its value.
        time: f64,
    },
    /// A feedforward or gain entry is NaN or infinite.
    #[error("policy data at grid point {index} is not finite")]
    NonFinite {
        /// Index of the offending grid point.
        index: usize,
    },
    /// `InputProjection::Inequalities` with no pass.
    #[error("an inequality projection needs at least one pass")]
    NoProjectionPass,
}

/// The serialised form of a [`Policy`]; deserialisation goes through [`Policy::new`]'s checks.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct PolicyData<const NX: usize, const NU: usize> {
    times: Vec<f64>,
    feedforward: Vec<SVector<f64, NU>>,
    gains: Vec<SMatrix<f64, NU, NX>>,
    modes: Vec<Mode>,
    /// Reference states (absent: the origin, the plain affine law).
    #[serde(default)]
    reference: Vec<SVector<f64, NX>>,
    #[serde(default)]
    projection: InputProjection,
}

impl<const NX: usize, const NU: usize> TryFrom<PolicyData<NX, NU>> for Policy<NX, NU> {
    type Error = PolicyError;
    fn try_from(d: PolicyData<NX, NU>) -> Result<Self, PolicyError> {
        let policy = if d.reference.is_empty() {
            Policy::new(d.times, d.feedforward, d.gains, d.modes)?
        } else {
            Policy::with_reference(d.times, d.feedforward, d.reference, d.gains, d.modes)?
        };
        policy.with_projection(d.projection)
    }
}

impl<const NX: usize, const NU: usize> From<Policy<NX, NU>> for PolicyData<NX, NU> {
    fn from(p: Policy<NX, NU>) -> Self {
        Self {
            times: p.times,
            feedforward: p.feedforward,
            gains: p.gains,
            modes: p.modes,
            reference: p.reference,
            projection: p.projection,
        }
    }
}

/// `dst = src[..n]` for an emptied `dst`, reserving `src`'s capacity (see
/// [`Trajectory::assign`]).
#[allow(clippy::ptr_arg)] // the capacity is the point
fn copy_into<T: Copy>(dst: &mut Vec<T>, src: &Vec<T>, n: usize) {
    dst.reserve(src.capacity());
    dst.extend_from_slice(&src[..n]);
}

/// An affine feedback policy around a reference, `u(x, t) = ū(t) + K(t) (x − x̄(t))`, with
/// `ū`, `x̄` and `K` each linear in time between grid points, the active mode at each grid
/// point and the [`InputProjection`] the solver applied. [`Policy::new`] takes the reference
/// at the origin (the plain affine law `u_ff(t) + K(t) x`); the solver's policies track its
/// trajectory ([`Policy::with_reference`]), so that between grid points the input moves
/// between the planned inputs instead of picking up `w(1 − w) ΔK Δx̄`, which a gain that
/// changes fast (where an inequality becomes active) makes large.
///
/// A plain `Send` value: the MPC hands one to the controller, which evaluates it at its own
/// rate. [`Policy::input`] is the raw affine law; [`Policy::evaluate`] applies the projection
/// too and is what reproduces a solver's trajectory (use it by default). A policy from
/// [`Slq`](crate::Slq) replayed from the solve's initial state with the solve's settings
/// ([`replay`](crate::slq::replay)) reproduces `Solution::trajectory` to the integrator's
/// tolerance: the rollouts inside the solver evaluate exactly this law.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(
    try_from = "PolicyData<NX, NU>",
    into = "PolicyData<NX, NU>",
    bound = ""
)]
pub struct Policy<const NX: usize, const NU: usize> {
    times: Vec<f64>,
    /// `ū` at the grid points: the input at the reference state.
    feedforward: Vec<SVector<f64, NU>>,
    gains: Vec<SMatrix<f64, NU, NX>>,
    modes: Vec<Mode>,
    /// `x̄` at the grid points.
    reference: Vec<SVector<f64, NX>>,
    projection: InputProjection,
}

impl<const NX: usize, const NU: usize> Policy<NX, NU> {
    /// A policy from its grid: non-decreasing finite times (a time may repeat once at a
    /// switch: the left point ends one interval, the right one starts the next), finite
    /// feedforwards and gains, and the active mode at each point, all of one length ≥ 1.
    pub fn new(
        times: Vec<f64>,
        feedforward: Vec<SVector<f64, NU>>,
        gains: Vec<SMatrix<f64, NU, NX>>,
        modes: Vec<Mode>,
    ) -> Result<Self, PolicyError> {
        let n = times.len();
        if n == 0 {
            return Err(PolicyError::Empty);
        }
        if feedforward.len() != n || gains.len() != n || modes.len() != n {
            return Err(PolicyError::LengthMismatch {
                times: n,
                feedforward: feedforward.len(),
                gains: gains.len(),
                modes: modes.len(),
            });
        }
        for (i, &t) in times.iter().enumerate() {
            if !t.is_finite() || (i > 0 && t < times[i - 1]) {
                return Err(PolicyError::BadTime { index: i, time: t });
            }
        }
        for i in 0..n {
            if !(feedforward[i].iter().all(|v| v.is_finite())
                && gains[i].iter().all(|v| v.is_finite()))
            {
                return Err(PolicyError::NonFinite { index: i });
            }
        }
        Ok(Self {
            reference: vec![SVector::zeros(); n],
            times,
            feedforward,
            gains,
            modes,
            projection: InputProjection::None,
        })
    }

    /// A policy `u = ū + K (x − x̄)` from its grid: [`new`](Self::new)'s checks, with the
    /// inputs `ū` and the (finite) reference states `x̄` at the grid points, e.g. a planned
    /// trajectory.
    pub fn with_reference(
        times: Vec<f64>,
        inputs: Vec<SVector<f64, NU>>,
        states: Vec<SVector<f64, NX>>,
        gains: Vec<SMatrix<f64, NU, NX>>,
        modes: Vec<Mode>,
    ) -> Result<Self, PolicyError> {
        let n = times.len();
        if states.len() != n {
            return Err(PolicyError::ReferenceLength {
                times: n,
                states: states.len(),
            });
        }
        if let Some(index) = states.iter().position(|x| !x.iter().all(|v| v.is_finite())) {
            return Err(PolicyError::NonFinite { index });
        }
        let mut p = Self::new(times, inputs, gains, modes)?;
        p.reference = states;
        Ok(p)
    }

    /// The same policy with `projection` applied by [`evaluate`](Self::evaluate).
    pub fn with_projection(mut self, projection: InputProjection) -> Result<Self, PolicyError> {
        if projection == (InputProjection::Inequalities { max_passes: 0 }) {
            return Err(PolicyError::NoProjectionPass);
        }
        self.projection = projection;
        Ok(self)
    }

    /// A constant input `u` on `[t0, tf]` without feedback, in `mode`.
    pub fn constant(t0: f64, tf: f64, u: SVector<f64, NU>) -> Self {
        Self::affine(t0, tf, u, SMatrix::zeros(), SVector::zeros())
    }

    /// A constant input around an operating point: `u = ū + K (x − x̄)`.
    pub fn affine(
        t0: f64,
        tf: f64,
        u: SVector<f64, NU>,
        k: SMatrix<f64, NU, NX>,
        x: SVector<f64, NX>,
    ) -> Self {
        Self {
            times: vec![t0, tf],
            feedforward: vec![u, u],
            gains: vec![k, k],
            modes: vec![Mode::default(); 2],
            reference: vec![x, x],
            projection: InputProjection::None,
        }
    }

    /// True when there is nothing to evaluate (only a `Default` policy).
    pub fn is_empty(&self) -> bool {
        self.times.is_empty()
    }

    /// Number of grid points.
    pub fn len(&self) -> usize {
        self.times.len()
    }

    /// Grid times.
    pub fn times(&self) -> &[f64] {
        &self.times
    }

    /// The inputs `ū` at the reference states, at the grid points (for a policy from
    /// [`new`](Self::new), whose reference is the origin, the feedforward `u_ff`).
    pub fn feedforward(&self) -> &[SVector<f64, NU>] {
        &self.feedforward
    }

    /// The reference states `x̄` at the grid points (zeros for a policy from
    /// [`new`](Self::new)).
    pub fn reference(&self) -> &[SVector<f64, NX>] {
        &self.reference
    }

    /// Feedback gains `K` at the grid points.
    pub fn gains(&self) -> &[SMatrix<f64, NU, NX>] {
        &self.gains
    }

    /// Active mode at the grid points.
    pub fn modes(&self) -> &[Mode] {
        &self.modes
    }

    /// The projection [`evaluate`](Self::evaluate) applies.
    pub fn projection(&self) -> InputProjection {
        self.projection
    }

    /// First and last grid time.
    pub fn span(&self) -> Option<(f64, f64)> {
        Some((*self.times.first()?, *self.times.last()?))
    }

    /// The mode active at `t` (right side at a switch, or the left limit with `left`);
    /// the nearest end outside the grid.
    pub fn mode_at(&self, t: f64, left: bool) -> Mode {
        if self.times.len() < 2 {
            return self.modes.first().copied().unwrap_or_default();
        }
        let (i, w) = locate(&self.times, t, left);
        // Inside a segment the mode is that of its start; at its end (w = 1) that of the end
        // point, which is the same except past the grid.
        if w >= 1.0 {
            self.modes[i + 1]
        } else {
            self.modes[i]
        }
    }

    /// Replaces the contents with `other`'s, reusing storage, with at least `other`'s
    /// capacity (as [`Trajectory::assign`]).
    pub fn assign(&mut self, other: &Self) {
        self.assign_prefix(other, other.len());
    }

    /// Grows the storage to at least `other`'s capacity (the contents stay): buffers that trade
    /// places keep the room the largest policy needed, as [`assign`](Self::assign) passes it on,
    /// so that a cycle of them stops allocating once every size has been seen.
    pub fn reserve_like(&mut self, other: &Self) {
        fn room<T>(dst: &mut Vec<T>, src: &Vec<T>) {
            dst.reserve(src.capacity().saturating_sub(dst.len()));
        }
        room(&mut self.times, &other.times);
        room(&mut self.feedforward, &other.feedforward);
        room(&mut self.gains, &other.gains);
        room(&mut self.modes, &other.modes);
        room(&mut self.reference, &other.reference);
    }

    /// Replaces the contents with the first `n` grid points of `other` (all of them if it
    /// has fewer) and its projection, reusing storage, with at least `other`'s capacity.
    pub fn assign_prefix(&mut self, other: &Self, n: usize) {
        let n = n.min(other.len());
        self.clear();
        copy_into(&mut self.times, &other.times, n);
        copy_into(&mut self.feedforward, &other.feedforward, n);
        copy_into(&mut self.gains, &other.gains, n);
        copy_into(&mut self.modes, &other.modes, n);
        copy_into(&mut self.reference, &other.reference, n);
        self.projection = other.projection;
    }

    /// Appends a grid point of the plain affine law `u_ff + K x` (reference at the origin),
    /// checked as [`new`](Self::new) checks its points: `t` finite and not before the last
    /// time, `feedforward` and `gain` finite. A refused point leaves the policy as it was.
    /// With [`assign`](Self::assign) or [`assign_prefix`](Self::assign_prefix) first, builds
    /// a policy in reused storage.
    pub fn try_push(
        &mut self,
        t: f64,
        feedforward: SVector<f64, NU>,
        gain: SMatrix<f64, NU, NX>,
        mode: Mode,
    ) -> Result<(), PolicyError> {
        self.try_push_around(t, feedforward, SVector::zeros(), gain, mode)
    }

    /// Appends a grid point `u = ū + K (x − x̄)`, checked as [`try_push`](Self::try_push).
    pub fn try_push_around(
        &mut self,
        t: f64,
        input: SVector<f64, NU>,
        state: SVector<f64, NX>,
        gain: SMatrix<f64, NU, NX>,
        mode: Mode,
    ) -> Result<(), PolicyError> {
        let index = self.times.len();
        if !t.is_finite() || self.times.last().is_some_and(|&last| t < last) {
            return Err(PolicyError::BadTime { index, time: t });
        }
        let finite = input.iter().all(|v| v.is_finite())
            && state.iter().all(|v| v.is_finite())
            && gain.iter().all(|v| v.is_finite());
        if !finite {
            return Err(PolicyError::NonFinite { index });
        }
        self.push_around(t, input, state, gain, mode);
        Ok(())
    }

    /// Empties the grid, keeping the storage (for the solver's in-place updates).
    pub(crate) fn clear(&mut self) {
        self.times.clear();
        self.feedforward.clear();
        self.gains.clear();
        self.modes.clear();
        self.reference.clear();
    }

    /// Appends a grid point of the plain affine law (solver-internal: the solver keeps the
    /// invariants).
    pub(crate) fn push(
        &mut self,
        t: f64,
        feedforward: SVector<f64, NU>,
        gain: SMatrix<f64, NU, NX>,
        mode: Mode,
    ) {
        self.push_around(t, feedforward, SVector::zeros(), gain, mode);
    }

    /// Appends a grid point `u = ū + K (x − x̄)` (solver-internal, unchecked).
    pub(crate) fn push_around(
        &mut self,
        t: f64,
        input: SVector<f64, NU>,
        state: SVector<f64, NX>,
        gain: SMatrix<f64, NU, NX>,
        mode: Mode,
    ) {
        self.times.push(t);
        self.feedforward.push(input);
        self.reference.push(state);
        self.gains.push(gain);
        self.modes.push(mode);
    }

    pub(crate) fn set_projection(&mut self, projection: InputProjection) {
        self.projection = projection;
    }

    /// The raw affine law `ū(t) + K(t) (x − x̄(t))`, without the projection; at a repeated
    /// grid time the right side, or the left limit with `left`. Outside the grid the nearest
    /// end is held.
    #[inline]
    pub fn input(&self, t: f64, x: &SVector<f64, NX>, left: bool) -> SVector<f64, NU> {
        if self.times.is_empty() {
            return SVector::zeros();
        }
        if self.times.len() < 2 {
            return self.feedforward[0] + self.gains[0] * (x - self.reference[0]);
        }
        let (i, w) = locate(&self.times, t, left);
        lerp_affine(
            &self.feedforward[i],
            &self.feedforward[i + 1],
            &self.gains[i],
            &self.gains[i + 1],
            &self.reference[i],
            &self.reference[i + 1],
            w,
            x,
        )
    }

    /// The gain `K(t)` (right side at a repeated time, or the left limit with `left`).
    pub fn gain_at(&self, t: f64, left: bool) -> SMatrix<f64, NU, NX> {
        match self.times.len() {
            0 => SMatrix::zeros(),
            1 => self.gains[0],
            _ => {
                let (i, w) = locate(&self.times, t, left);
                lerp(&self.gains[i], &self.gains[i + 1], w)
            }
        }
    }

    /// The reference `(ū(t), x̄(t))` the law is written around, `u = ū + K (x − x̄)` (right
    /// side at a repeated time, or the left limit with `left`).
    pub fn reference_at(&self, t: f64, left: bool) -> (SVector<f64, NU>, SVector<f64, NX>) {
        match self.times.len() {
            0 => (SVector::zeros(), SVector::zeros()),
            1 => (self.feedforward[0], self.reference[0]),
            _ => {
                let (i, w) = locate(&self.times, t, left);
                (
                    lerp(&self.feedforward[i], &self.feedforward[i + 1], w),
                    lerp(&self.reference[i], &self.reference[i + 1], w),
                )
            }
        }
    }

    /// The feedforward `u_ff(t) = ū(t) − K(t) x̄(t)` of the affine law `u = u_ff(t) + K(t) x`
    /// (right side at a repeated time, or the left limit with `left`).
    pub fn feedforward_at(&self, t: f64, left: bool) -> SVector<f64, NU> {
        self.input(t, &SVector::zeros(), left)
    }

    /// `u(x, t)` as the solver applied it: the affine law, then the policy's
    /// [`InputProjection`] with `sys`'s inequalities in the mode active at `t`. `buffers`
    /// holds the inequality evaluations (made once, see [`ProjectionBuffers::new`]), so the
    /// call allocates nothing.
    pub fn evaluate<Sys>(
        &self,
        sys: &Sys,
        t: f64,
        x: &SVector<f64, NX>,
        left: bool,
        buffers: &mut ProjectionBuffers,
    ) -> Result<SVector<f64, NU>, ModelError>
    where
        Sys: SwitchedSystem<NX, NU> + ?Sized,
    {
        let mut u = self.input(t, x, left);
        if let InputProjection::Inequalities { max_passes } = self.projection {
            let mode = self.mode_at(t, left);
            project_onto_inequalities(sys, mode, t, x, &mut u, max_passes, buffers)?;
        }
        Ok(u)
    }
}

/// Scratch space of the inequality projection: the values and Jacobians of a model's
/// inequalities, sized by its capacity.
#[derive(Clone, Debug)]
pub struct ProjectionBuffers {
    pub(crate) h: DVector<f64>,
    pub(crate) lin: InequalityLq,
}

impl ProjectionBuffers {
    /// Buffers for `sys`'s inequalities.
    pub fn new<Sys, const NX: usize, const NU: usize>(sys: &Sys) -> Self
    where
        Sys: SwitchedSystem<NX, NU> + ?Sized,
    {
        Self::with_capacity::<NX, NU>(sys.capacities().inequality)
    }

    pub(crate) fn with_capacity<const NX: usize, const NU: usize>(capacity: usize) -> Self {
        Self {
            h: DVector::zeros(capacity),
            lin: InequalityLq::new(capacity, NX, NU),
        }
    }

    /// The inequality capacity the buffers were made for.
    pub fn capacity(&self) -> usize {
        self.h.len()
    }
}

/// Projects `u` onto `sys`'s linearised violated inequalities in `mode` (the paper's method
/// of section II-C): each violated row `i` is met to first order by
/// `u ← u − h_i/‖∂h_i/∂u‖² ∂h_i/∂uᵀ`, for up to `passes` passes, stopping once all rows hold.
/// Rows with no input dependence (`‖∂h_i/∂u‖² ≤ 1e-14`) are left alone. Returns whether
/// `u` changed. A NaN inequality value is an error naming the function, time and mode.
pub fn project_onto_inequalities<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    mode: Mode,
    t: f64,
    x: &SVector<f64, NX>,
    u: &mut SVector<f64, NU>,
    passes: usize,
    buffers: &mut ProjectionBuffers,
) -> Result<bool, ModelError>
where
    Sys: SwitchedSystem<NX, NU> + ?Sized,
{
    let ProjectionBuffers { h, lin } = buffers;
    let mut changed = false;
    for _ in 0..passes {
        let n = sys.inequality(mode, t, x, u, h)?;
        // On the slice: nalgebra's element iterator does not vectorise, and these two scans
        // run at every rollout stage.
        let values = &h.as_slice()[..n.min(h.len())];
        if values.iter().any(|v| v.is_nan()) {
            return Err(ModelError::NonFinite {
                function: "inequality",
                t,
                mode,
            });
        }
        if values.iter().all(|&v| v >= 0.0) {
            break;
        }
        sys.inequality_linear(mode, t, x, u, lin)?;
        for i in 0..lin.count {
            let hi = lin.value[i];
            if hi < 0.0 {
                let mut n2 = 0.0;
                for j in 0..NU {
                    n2 += lin.du[(i, j)] * lin.du[(i, j)];
                }
                if n2 > 1e-14 {
                    for j in 0..NU {
                        u[j] -= hi / n2 * lin.du[(i, j)];
                    }
                    changed = true;
                }
            }
        }
    }
    Ok(changed)
}

/// A quadratic value charged at the final time `t_f` of a horizon,
/// `V_f(x) = c + 𝐠ᵀ(x − x̄) + ½ (x − x̄)ᵀ H (x − x̄)`: the MPC's terminal value (the value
/// function of an infinite-horizon LQR around the final nominal state, section II-D).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FinalValue<const NX: usize> {
    /// `x̄`, the state the expansion is around.
    pub nominal: SVector<f64, NX>,
    /// `H` (symmetric positive semi-definite for a well-posed problem).
    pub hessian: SMatrix<f64, NX, NX>,
    /// `𝐠`.
    pub gradient: SVector<f64, NX>,
    /// `c`.
    pub constant: f64,
}

impl<const NX: usize> FinalValue<NX> {
    /// `½ (x − x̄)ᵀ H (x − x̄)` around `x̄`.
    pub fn quadratic(nominal: SVector<f64, NX>, hessian: SMatrix<f64, NX, NX>) -> Self {
        Self {
            nominal,
            hessian,
            gradient: SVector::zeros(),
            constant: 0.0,
        }
    }

    /// `V_f(x)`.
    pub fn value(&self, x: &SVector<f64, NX>) -> f64 {
        let dx = x - self.nominal;
        self.constant + self.gradient.dot(&dx) + 0.5 * dx.dot(&(self.hessian * dx))
    }

    /// `∂V_f/∂x = 𝐠 + H (x − x̄)`.
    pub fn gradient_at(&self, x: &SVector<f64, NX>) -> SVector<f64, NX> {
        self.gradient + self.hessian * (x - self.nominal)
    }

    /// True when every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.constant.is_finite()
            && self.nominal.iter().all(|v| v.is_finite())
            && self.gradient.iter().all(|v| v.is_finite())
            && self.hessian.iter().all(|v| v.is_finite())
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
    /// Removes all points, keeping the storage.
    pub fn clear(&mut self) {
        self.times.clear();
        self.nominal.clear();
        self.hessian.clear();
        self.gradient.clear();
        self.constraint_gradient.clear();
        self.constant.clear();
    }

    /// True when `t` lies within the grid (and the grid is not empty).
    pub fn covers(&self, t: f64) -> bool {
        matches!((self.times.first(), self.times.last()), (Some(&a), Some(&b)) if a <= t && t <= b)
    }

    /// `(x̄, S, 𝐬, 𝐬ₑ, s₀)` interpolated at `t` (right side at repeated times).
    pub fn expansion_at(
        &self,
        t: f64,
    ) -> (
        SVector<f64, NX>,
        SMatrix<f64, NX, NX>,
        SVector<f64, NX>,
        SVector<f64, NX>,
        f64,
    ) {
        let (i, w) = locate(&self.times, t, false);
        let j = (i + 1).min(self.times.len() - 1);
        (
            lerp(&self.nominal[i], &self.nominal[j], w),
            lerp(&self.hessian[i], &self.hessian[j], w),
            lerp(&self.gradient[i], &self.gradient[j], w),
            lerp(
                &self.constraint_gradient[i],
                &self.constraint_gradient[j],
                w,
            ),
            self.constant[i] * (1.0 - w) + self.constant[j] * w,
        )
    }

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
    fn the_fused_affine_law_is_the_lerps_bit_for_bit() {
        // Entries spread over many magnitudes, so that any other rounding order shows.
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            let m = (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            m * 10f64.powi((seed % 9) as i32 - 4)
        };
        for w in [0.0, 0.3, 0.999, 1.0] {
            let ua = SVector::<f64, 5>::from_fn(|_, _| next());
            let ub = SVector::<f64, 5>::from_fn(|_, _| next());
            let ka = SMatrix::<f64, 5, 7>::from_fn(|_, _| next());
            let kb = SMatrix::<f64, 5, 7>::from_fn(|_, _| next());
            let xa = SVector::<f64, 7>::from_fn(|_, _| next());
            let xb = SVector::<f64, 7>::from_fn(|_, _| next());
            let x = SVector::<f64, 7>::from_fn(|_, _| next());
            let want = lerp(&ua, &ub, w) + lerp(&ka, &kb, w) * (x - lerp(&xa, &xb, w));
            let got = lerp_affine(&ua, &ub, &ka, &kb, &xa, &xb, w, &x);
            for (g, e) in got.iter().zip(want.iter()) {
                assert_eq!(g.to_bits(), e.to_bits(), "w = {w}");
            }
        }
    }

    #[test]
    fn a_policy_built_in_place_is_checked_as_new_checks_it() {
        let k = SMatrix::<f64, 1, 2>::new(1.0, 2.0);
        let u = SVector::<f64, 1>::new(3.0);
        let full = Policy::new(
            vec![0.0, 1.0, 1.0, 2.0],
            vec![u; 4],
            vec![k; 4],
            vec![Mode(0), Mode(0), Mode(1), Mode(1)],
        )
        .unwrap()
        .with_projection(InputProjection::Inequalities { max_passes: 2 })
        .unwrap();
        let mut p = Policy::default();
        p.assign_prefix(&full, 3);
        assert_eq!(p.times(), &[0.0, 1.0, 1.0]);
        assert_eq!(p.projection(), full.projection());
        p.try_push(2.0, u, k, Mode(1)).unwrap();
        assert_eq!(p, full);
        // Refused: a time going back, a non-finite time or entry; the policy is unchanged.
        assert_eq!(
            p.try_push(1.5, u, k, Mode(1)),
            Err(PolicyError::BadTime {
                index: 4,
                time: 1.5
            })
        );
        assert!(p.try_push(f64::NAN, u, k, Mode(1)).is_err());
        assert_eq!(
            p.try_push(3.0, SVector::<f64, 1>::new(f64::INFINITY), k, Mode(1)),
            Err(PolicyError::NonFinite { index: 4 })
        );
        assert_eq!(p, full);
        p.assign_prefix(&full, 10);
        assert_eq!(p, full);
    }

    #[test]
    fn a_policy_around_its_reference_moves_between_the_planned_inputs() {
        // A gain that jumps between two grid points (an inequality switching on) along a
        // moving reference: halfway, on the reference, the input is halfway between the
        // planned ones; the same knots as a plain affine law `u_ff + K x` would be off by
        // w(1 − w) ΔK Δx̄.
        let (u0, u1) = (SVector::<f64, 1>::new(1.0), SVector::<f64, 1>::new(2.0));
        let (x0, x1) = (
            SVector::<f64, 2>::new(0.0, 1.0),
            SVector::<f64, 2>::new(0.1, 1.0),
        );
        let (k0, k1) = (
            SMatrix::<f64, 1, 2>::zeros(),
            SMatrix::<f64, 1, 2>::new(-400.0, 0.0),
        );
        let modes = vec![Mode(0); 2];
        let p = Policy::with_reference(
            vec![0.0, 0.01],
            vec![u0, u1],
            vec![x0, x1],
            vec![k0, k1],
            modes.clone(),
        )
        .unwrap();
        let mid = (x0 + x1) * 0.5;
        assert!((p.input(0.005, &mid, false)[0] - 1.5).abs() < 1e-12);
        assert!((p.input(0.01, &x1, false) - u1).norm() < 1e-12);
        // The affine law's pieces give the same input at every state.
        let x = SVector::<f64, 2>::new(0.3, -0.2);
        let affine = p.feedforward_at(0.004, false) + p.gain_at(0.004, false) * x;
        assert!((affine - p.input(0.004, &x, false)).norm() < 1e-12);
        let plain = Policy::new(
            vec![0.0, 0.01],
            vec![u0 - k0 * x0, u1 - k1 * x1],
            vec![k0, k1],
            modes.clone(),
        )
        .unwrap();
        let cross = 0.25 * ((k1 - k0) * (x1 - x0))[0];
        assert!((plain.input(0.005, &mid, false)[0] - (1.5 - cross)).abs() < 1e-9);
        // Checked like the rest of the grid.
        assert_eq!(
            Policy::with_reference(
                vec![0.0, 1.0],
                vec![u0; 2],
                vec![x0],
                vec![k0; 2],
                modes.clone()
            ),
            Err(PolicyError::ReferenceLength {
                times: 2,
                states: 1
            })
        );
        let bad = SVector::<f64, 2>::new(f64::NAN, 0.0);
        assert_eq!(
            Policy::with_reference(
                vec![0.0, 1.0],
                vec![u0; 2],
                vec![x0, bad],
                vec![k0; 2],
                modes
            ),
            Err(PolicyError::NonFinite { index: 1 })
        );
        // And round-trips through serde with its reference.
        let text = toml::to_string(&p).unwrap();
        let back: Policy<2, 1> = toml::from_str(&text).unwrap();
        assert_eq!(back, p);
    }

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
        let p = Policy::<1, 1>::new(
            vec![0.0, 1.0, 1.0, 2.0],
            vec![
                SVector::from([0.0]),
                SVector::from([1.0]),
                SVector::from([5.0]),
                SVector::from([7.0]),
            ],
            vec![SMatrix::from([[2.0]]); 4],
            vec![Mode(0), Mode(0), Mode(1), Mode(1)],
        )
        .unwrap();
        assert_eq!(p.mode_at(1.0, false), Mode(1));
        assert_eq!(p.mode_at(1.0, true), Mode(0));
        assert_eq!(p.mode_at(0.5, false), Mode(0));
        let x = SVector::from([1.0]);
        assert_eq!(p.input(0.5, &x, false)[0], 2.5);
        assert_eq!(p.input(1.0, &x, false)[0], 7.0);
        assert_eq!(p.input(1.0, &x, true)[0], 3.0);
        assert_eq!(p.input(1.5, &x, false)[0], 8.0);
    }
}
