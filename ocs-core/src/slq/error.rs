//! The solver's errors: bad input or numerical breakdown, each saying where.

use super::SettingsError;
use crate::integrate::IntegratorError;
use crate::problem::{Mode, ModelError};
use thiserror::Error;
// Named by the doc comments only.
#[cfg(doc)]
use {super::Slq, super::Status, crate::problem::InequalityLq};

/// Bad input or numerical breakdown. Not converging is not an error (see [`Status`]).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SolverError {
    /// Invalid settings.
    #[error(transparent)]
    Settings(#[from] SettingsError),
    /// The horizon `[t0, tf]` is empty or not finite.
    #[error("the horizon [{t0}, {tf}] is empty or not finite")]
    EmptyHorizon {
        /// Start.
        t0: f64,
        /// Final time.
        tf: f64,
    },
    /// The initial state has a NaN or infinite entry.
    #[error("the initial state is not finite: x0[{index}] = {value}")]
    NonFiniteInitialState {
        /// The first non-finite entry.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// The final value given to [`Slq::set_final_value`] has a NaN or infinite entry.
    #[error("the final value has a non-finite entry")]
    NonFiniteFinalValue,
    /// The solver's thread pool could not be created.
    #[error("the thread pool of {threads} threads could not be created: {reason}")]
    ThreadPool {
        /// Threads asked for (0 = all cores).
        threads: usize,
        /// The operating system's or rayon's reason.
        reason: String,
    },
    /// The initial policy's rollout failed (diverged, non-finite state, too many steps).
    #[error("forward pass: {0}")]
    Forward(#[from] IntegratorError),
    /// The backward pass failed to integrate.
    #[error("backward pass in mode {mode:?}: {source}")]
    Backward {
        /// The integrator's error (its time is where the pass stopped).
        source: IntegratorError,
        /// The mode at that time.
        mode: Mode,
    },
    /// A model function failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The model's derivatives are not finite.
    #[error("the LQ model is not finite at t = {t} (mode {mode:?})")]
    NonFiniteModel {
        /// Time.
        t: f64,
        /// Mode.
        mode: Mode,
    },
    /// `R = ∂²L/∂u²` is not positive definite.
    #[error("the input cost Hessian R is not positive definite at t = {t} (mode {mode:?})")]
    InputCostNotPositiveDefinite {
        /// Time.
        t: f64,
        /// Mode.
        mode: Mode,
    },
    /// `DR⁻¹Dᵀ` is singular: the state-input constraints are not of full row rank in `u`.
    #[error(
        "the state-input constraints are not of full row rank in u at t = {t} (mode {mode:?})"
    )]
    SingularConstraintJacobian {
        /// Time.
        t: f64,
        /// Mode.
        mode: Mode,
    },
    /// The value function became NaN or infinite.
    #[error(
        "the value function is not finite at t = {t:e} in mode {mode:?}; the largest entry of \
         the projected LQ model there is {largest_lq_entry:e} (a huge one means an \
         ill-conditioned model, e.g. an Euler-angle singularity)"
    )]
    NonFiniteValueFunction {
        /// Time.
        t: f64,
        /// The mode at `t`.
        mode: Mode,
        /// `max |entry|` of the projected LQ data (Ã, B, Q̃, …) at the grid point at `t`.
        largest_lq_entry: f64,
    },
    /// Two inequality rows that no state and input satisfy together (opposite gradients
    /// whose combination `h_i + c h_j` is a negative constant, e.g. a lower limit above the
    /// upper one), or one row that is a negative constant ([`InequalityLq::contradiction`]).
    #[error(
        "the inequalities are infeasible at t = {t:e} in mode {mode:?}: rows {first} and \
         {second} cannot both hold for any state and input (h_{first} + c h_{second} = {gap:e})"
    )]
    InfeasibleInequalities {
        /// The first grid time of the mode where it was found.
        t: f64,
        /// The mode.
        mode: Mode,
        /// One row.
        first: usize,
        /// The other (equal to `first` for a negative constant row).
        second: usize,
        /// `h_first + c h_second < 0`, the same at every `(x, u)`.
        gap: f64,
    },
}
