//! The optimal control problem of a switched system, problem (1) of the paper:
//!
//! ```text
//! minimise   Σ_{i=0}^{I−1} [ Φ_i(x(t_{i+1})) + ∫_{t_i}^{t_{i+1}} L_i(x, u, t) dt ]
//! subject to ẋ = f_i(x, u, t),  x(t_0) = x_0,  x(t_i⁻) = x(t_i⁺),
//!            g_{1i}(x, u, t) = 0,  g_{2i}(x, t) = 0,  h_i(x, u, t) ≥ 0,
//! ```
//!
//! with a predefined [`ModeSchedule`] `σ_0 … σ_{I−1}`, switching times `t_1 … t_{I−1}`, and the
//! subsystem's functions selected by the active [`Mode`]. A model implements
//! [`SwitchedSystem`], normally through the `#[ocs::system]` macro from scalar-generic code.

mod constraint_vec;
mod lq;
mod schedule;

pub use constraint_vec::{ConstraintValues, ConstraintVec};
pub use lq::{
    CostQuadratic, FlowLinear, InequalityLq, LqPoint, StateEqualityLq, StateInputEqualityLq,
    TerminalQuadratic,
};
pub use schedule::{Mode, ModeSchedule, ScheduleError};

use nalgebra::{DVector, SVector};
use thiserror::Error;

/// A model function could not be evaluated.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ModelError {
    /// A constraint function produced more values than its declared capacity.
    #[error("{function} produced {count} constraints in mode {mode:?}, more than its capacity {capacity}")]
    CapacityExceeded {
        /// The model function.
        function: &'static str,
        /// The mode it was evaluated in.
        mode: Mode,
        /// Values produced.
        count: usize,
        /// Declared capacity.
        capacity: usize,
    },
    /// A model function returned NaN or an infinite value.
    #[error("{function} is not finite at t = {t:e} in mode {mode:?}")]
    NonFinite {
        /// The model function.
        function: &'static str,
        /// Time of the evaluation.
        t: f64,
        /// The mode it was evaluated in.
        mode: Mode,
    },
}

/// How many constraints of each kind a model can produce in any mode, at most.
///
/// Sizes the solver's storage once. `state_input ≤ NU` (more cannot have full row rank in `u`)
/// and `state ≤ NX`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ConstraintCapacities {
    /// State-input equalities `g₁`.
    pub state_input: usize,
    /// State-only equalities `g₂`.
    pub state: usize,
    /// Inequalities `h`.
    pub inequality: usize,
}

/// A switched system with `NX` states and `NU` inputs: per-mode flow map, costs and constraints,
/// in `f64` and with exact derivatives.
///
/// Implemented by `#[ocs::system]` from scalar-generic functions; a hand-written implementation
/// must keep every method allocation-free. Models are immutable (`&self`), `Send + Sync`, and
/// keep no caches, so one model serves every thread.
pub trait SwitchedSystem<const NX: usize, const NU: usize>: Send + Sync {
    /// Largest constraint counts of any mode.
    fn capacities(&self) -> ConstraintCapacities {
        ConstraintCapacities::default()
    }

    /// The flow map `ẋ = f_i(x, u, t)`.
    fn flow(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
    ) -> SVector<f64, NX>;

    /// The flow map and its Jacobians `A = ∂f/∂x`, `B = ∂f/∂u`.
    fn flow_linear(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
        out: &mut FlowLinear<NX, NU>,
    );

    /// The running cost `L_i(x, u, t)`.
    fn running_cost(&self, mode: Mode, t: f64, x: &SVector<f64, NX>, u: &SVector<f64, NU>) -> f64;

    /// The running cost with gradient and Hessian (or its Gauss-Newton approximation, see
    /// [`cost_hessian_is_exact`](Self::cost_hessian_is_exact)).
    fn running_cost_quadratic(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
        out: &mut CostQuadratic<NX, NU>,
    );

    /// The terminal cost `Φ_i(x)` charged at the end of mode `i`'s interval (at the horizon end
    /// it is the final cost). Zero unless the model defines one.
    fn terminal_cost(&self, _mode: Mode, _t: f64, _x: &SVector<f64, NX>) -> f64 {
        0.0
    }

    /// The terminal cost with gradient and Hessian.
    fn terminal_cost_quadratic(
        &self,
        _mode: Mode,
        _t: f64,
        _x: &SVector<f64, NX>,
        out: &mut TerminalQuadratic<NX>,
    ) {
        *out = TerminalQuadratic::default();
    }

    /// State-input equalities `g₁(x, u, t)` into the first rows of `out`; returns their count.
    fn state_input_equality(
        &self,
        _mode: Mode,
        _t: f64,
        _x: &SVector<f64, NX>,
        _u: &SVector<f64, NU>,
        _out: &mut SVector<f64, NU>,
    ) -> Result<usize, ModelError> {
        Ok(0)
    }

    /// What a rollout integrates at one point, in one call: the flow `f(x, u, t)`, the
    /// running cost `L(x, u, t)` and the state-input equalities `g₁(x, u, t)` (into the first
    /// rows of `g1`; their count is returned). The default makes the three calls; a model
    /// whose three share work (HyQ: the kinematics) overrides it to do that work once. It must
    /// agree with the three functions.
    fn rollout_terms(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
        g1: &mut SVector<f64, NU>,
    ) -> Result<(SVector<f64, NX>, f64, usize), ModelError> {
        let f = self.flow(mode, t, x, u);
        let l = self.running_cost(mode, t, x, u);
        let n = self.state_input_equality(mode, t, x, u, g1)?;
        Ok((f, l, n))
    }

    /// Linearised state-input equalities `C δx + D δu + e = 0`.
    fn state_input_equality_linear(
        &self,
        _mode: Mode,
        _t: f64,
        _x: &SVector<f64, NX>,
        _u: &SVector<f64, NU>,
        out: &mut StateInputEqualityLq<NX, NU>,
    ) -> Result<(), ModelError> {
        out.count = 0;
        Ok(())
    }

    /// State-only equalities `g₂(x, t)` into the first rows of `out`; returns their count.
    fn state_equality(
        &self,
        _mode: Mode,
        _t: f64,
        _x: &SVector<f64, NX>,
        _out: &mut SVector<f64, NX>,
    ) -> Result<usize, ModelError> {
        Ok(0)
    }

    /// Linearised state-only equalities `F δx + h = 0`.
    fn state_equality_linear(
        &self,
        _mode: Mode,
        _t: f64,
        _x: &SVector<f64, NX>,
        out: &mut StateEqualityLq<NX>,
    ) -> Result<(), ModelError> {
        out.count = 0;
        Ok(())
    }

    /// Inequalities `h(x, u, t) ≥ 0` into the first rows of `out` (length ≥ capacity); returns
    /// their count.
    fn inequality(
        &self,
        _mode: Mode,
        _t: f64,
        _x: &SVector<f64, NX>,
        _u: &SVector<f64, NU>,
        _out: &mut DVector<f64>,
    ) -> Result<usize, ModelError> {
        Ok(0)
    }

    /// Linearised inequalities `h + H_x δx + H_u δu ≥ 0`.
    fn inequality_linear(
        &self,
        _mode: Mode,
        _t: f64,
        _x: &SVector<f64, NX>,
        _u: &SVector<f64, NU>,
        out: &mut InequalityLq,
    ) -> Result<(), ModelError> {
        out.count = 0;
        Ok(())
    }

    /// The second-order expansion of the costate-weighted flow `λᵀf(x, u)`: value, gradient
    /// `[A B]ᵀλ` and Hessian `Σ_i λ_i ∇²f_i` into `out`. Solvers add its Hessian to the cost's
    /// to use the Hamiltonian's curvature (DDP-like) instead of Gauss-Newton's. Returns false
    /// when the model does not provide it (the default).
    fn flow_costate_quadratic(
        &self,
        _mode: Mode,
        _t: f64,
        _x: &SVector<f64, NX>,
        _u: &SVector<f64, NU>,
        _costate: &SVector<f64, NX>,
        _out: &mut CostQuadratic<NX, NU>,
    ) -> bool {
        false
    }

    /// False when a cost's Hessian is a Gauss-Newton approximation `JᵀJ` of a least-squares
    /// cost, so a derivative check must not compare it with finite differences.
    fn cost_hessian_is_exact(&self) -> bool {
        true
    }

    /// Storage for one LQ point of this model.
    fn create_lq_point(&self) -> LqPoint<NX, NU> {
        LqPoint::new(self.capacities().inequality)
    }

    /// The whole LQ model (2)–(3) at `(t, x̄, ū)` in one call, into preallocated storage.
    fn lq_model(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
        out: &mut LqPoint<NX, NU>,
    ) -> Result<(), ModelError> {
        out.t = t;
        out.mode = mode;
        self.flow_linear(mode, t, x, u, &mut out.flow);
        self.running_cost_quadratic(mode, t, x, u, &mut out.cost);
        self.state_input_equality_linear(mode, t, x, u, &mut out.state_input_eq)?;
        self.state_equality_linear(mode, t, x, &mut out.state_eq)?;
        self.inequality_linear(mode, t, x, u, &mut out.ineq)
    }
}

/// Why a [`Problem`] was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ProblemError {
    /// The final time is NaN or infinite.
    #[error("the final time must be finite, got {0}")]
    NonFiniteFinalTime(f64),
    /// A model declared more state-input equalities than inputs.
    #[error("a model can have at most NU = {nu} state-input equalities, it declares {declared}")]
    TooManyStateInputConstraints {
        /// Declared capacity.
        declared: usize,
        /// Number of inputs.
        nu: usize,
    },
    /// A model declared more state-only equalities than states.
    #[error("a model can have at most NX = {nx} state-only equalities, it declares {declared}")]
    TooManyStateConstraints {
        /// Declared capacity.
        declared: usize,
        /// Number of states.
        nx: usize,
    },
}

/// A switched system, its mode schedule, and the final time `t_f` of the horizon.
///
/// The start `t_0` and initial state come with each solve, so the MPC can reuse one problem and
/// only move its schedule and final time.
#[derive(Clone, Debug)]
pub struct Problem<Sys> {
    /// The model.
    pub system: Sys,
    schedule: ModeSchedule,
    final_time: f64,
}

impl<Sys> Problem<Sys> {
    /// Builds a problem; `final_time` must be finite, and the model's declared constraint
    /// capacities must fit its dimensions.
    pub fn new<const NX: usize, const NU: usize>(
        system: Sys,
        schedule: ModeSchedule,
        final_time: f64,
    ) -> Result<Self, ProblemError>
    where
        Sys: SwitchedSystem<NX, NU>,
    {
        if !final_time.is_finite() {
            return Err(ProblemError::NonFiniteFinalTime(final_time));
        }
        let caps = system.capacities();
        if caps.state_input > NU {
            return Err(ProblemError::TooManyStateInputConstraints {
                declared: caps.state_input,
                nu: NU,
            });
        }
        if caps.state > NX {
            return Err(ProblemError::TooManyStateConstraints {
                declared: caps.state,
                nx: NX,
            });
        }
        Ok(Self {
            system,
            schedule,
            final_time,
        })
    }

    /// The mode schedule.
    pub fn schedule(&self) -> &ModeSchedule {
        &self.schedule
    }

    /// The final time `t_f`.
    pub fn final_time(&self) -> f64 {
        self.final_time
    }

    /// Replaces the schedule and final time (the MPC moves both every cycle).
    pub fn set_horizon(
        &mut self,
        schedule: ModeSchedule,
        final_time: f64,
    ) -> Result<(), ProblemError> {
        if !final_time.is_finite() {
            return Err(ProblemError::NonFiniteFinalTime(final_time));
        }
        self.schedule = schedule;
        self.final_time = final_time;
        Ok(())
    }

    /// [`set_horizon`](Self::set_horizon) from a borrowed schedule, copied into the problem's
    /// own storage (no allocation once it has held a schedule as long).
    pub fn set_horizon_from(
        &mut self,
        schedule: &ModeSchedule,
        final_time: f64,
    ) -> Result<(), ProblemError> {
        if !final_time.is_finite() {
            return Err(ProblemError::NonFiniteFinalTime(final_time));
        }
        self.schedule.clone_from(schedule);
        self.final_time = final_time;
        Ok(())
    }
}
