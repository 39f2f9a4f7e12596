//! What a solve starts from and returns: the start, the status, the iteration log and the
//! solution with its policy and value function.

use super::riccati::{ControllerUpdate, RiccatiState};
use crate::problem::Mode;
use crate::trajectory::{InputProjection, Policy, Trajectory, ValueFunction};
use nalgebra::SVector;
use serde::{Deserialize, Serialize};
// Named by the doc comments only.
#[cfg(doc)]
use super::{replay::replay, Slq, SlqSettings};

/// Where a solve starts.
pub enum Start<'a, const NX: usize, const NU: usize> {
    /// Roll out `u = 0`.
    Zero,
    /// Roll out a policy, e.g. a previous solution's (warm start).
    Policy(&'a Policy<NX, NU>),
    /// Linearise first around the initial state held still with the inputs `u(t, mode)` (an
    /// operating point, e.g. a legged robot's gravity-compensating contact forces), rather
    /// than around a rollout. For systems that an open-loop rollout would throw far away
    /// (a quadruped tips over on two feet): the first line search already rolls out with the
    /// feedback of the first backward pass. The first LQ model carries the dynamics bias.
    Operating(&'a (dyn Fn(f64, Mode) -> SVector<f64, NU> + Sync)),
}

/// How a solve ended.
///
/// The rule, applied after every iteration:
/// - **Converged** when the constraints meet `constraint_tolerance` (ISE of the state-input
///   equalities) and either a full step changed the merit by less than `cost_tolerance`
///   (relative), or the LQ model predicts less than that to gain; or when no step length
///   improves the merit by more than `cost_tolerance` and the LQ model's larger prediction
///   is explained by what the model does not see: the projection method had to project the
///   inputs onto active inequalities (a constrained optimum), or the predicted gain is below
///   `stall_tolerance` (the time grid's discretisation error).
/// - **Stalled** when no step improves the merit although the LQ model saw the whole problem
///   (no projection active) and predicts a gain above `stall_tolerance`: a real failure to
///   make progress (e.g. wrong derivatives, or a nominal far outside the model's validity).
/// - **MaxIterations** / **MaxTime** when the iteration limit or `time_limit` came first.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Status {
    /// At a (constrained) optimum to the tolerances, see the rule above.
    Converged,
    /// The iteration limit was reached first. (Also the status of a solver's placeholder
    /// solution before its first solve, which [`Slq::solution`] never returns.)
    #[default]
    MaxIterations,
    /// The wall-time budget `time_limit` ended the solve; the solution is the last accepted
    /// iterate.
    MaxTime,
    /// No step length decreased the merit although the LQ model, which saw the whole problem,
    /// predicts a gain above `stall_tolerance`.
    Stalled,
}

/// Downgrades an iteration made, so that none is silent.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fallbacks {
    /// The partitioned (FastSLQ) backward pass diverged or found no step and the iteration
    /// redid it sequentially.
    pub partitioned_to_sequential: bool,
    /// The Hamiltonian curvature made the backward pass diverge and the iteration redid the
    /// LQ model with Gauss-Newton's.
    pub hamiltonian_to_gauss_newton: bool,
    /// FastSLQ was asked for, but no previous value function covered the partition
    /// boundaries (the first iteration of a cold solve): the pass ran sequentially.
    pub no_previous_value: bool,
    /// The Hamiltonian curvature was asked for, but no previous value function covered the
    /// horizon to give the costate (the first iteration of a cold solve): Gauss-Newton's.
    pub no_costate: bool,
}

/// One line of the iteration log.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct IterationLog {
    /// Iteration number, from 0.
    pub iteration: usize,
    /// Cost of the trajectory after the iteration's step; of the nominal it was computed
    /// around when the step was taken unrolled (`line_search_rollouts == 0` with
    /// `alpha > 0`: `line_search.enabled = false` or `line_search.skip_below`), and likewise
    /// for the merit and the ISE below.
    pub cost: f64,
    /// Merit of it (cost + penalties).
    pub merit: f64,
    /// ISE of the state-input equalities after the step.
    pub ise_state_input: f64,
    /// ISE of the state-only equalities after the step.
    pub ise_state: f64,
    /// ISE of the inequality violation after the step (augmented-Lagrangian inequalities
    /// only; 0 otherwise).
    pub ise_inequality: f64,
    /// Step taken (0 if none).
    pub alpha: f64,
    /// State-only penalty ρ used.
    pub penalty: f64,
    /// Cost the LQ value function predicted for the full step.
    pub predicted_cost: f64,
    /// Grid points of the nominal trajectory the iteration linearised around.
    pub grid_points: usize,
    /// Accepted steps of the forward pass that produced that nominal.
    pub forward_steps: usize,
    /// Accepted steps of the backward pass.
    pub backward_steps: usize,
    /// Rollouts in the line search.
    pub line_search_rollouts: usize,
    /// Whether the backward pass that produced the step was partitioned (FastSLQ).
    pub partitioned: bool,
    /// Whether the LQ model used the Hamiltonian's curvature.
    pub hamiltonian: bool,
    /// What the iteration downgraded, and why.
    pub fallbacks: Fallbacks,
    /// Whether the projection method projected inputs of the nominal or of any line-search
    /// candidate onto the inequalities in this iteration (the LQ model does not see it).
    pub projection_active: bool,
    /// FastSLQ's boundary consistency: the largest relative difference, over the partition
    /// boundaries, between the value-function gradient a partition started from (the corrected
    /// previous iteration's) and the one the next partition computed there in this iteration.
    /// 0 for a sequential pass.
    pub boundary_mismatch: f64,
    /// Forward pass (the rollout that produced the nominal) \[ms\].
    pub forward_ms: f64,
    /// LQ approximation \[ms\].
    pub lq_ms: f64,
    /// Backward pass and controller update \[ms\].
    pub backward_ms: f64,
    /// Of that, the integration of the Riccati-like equations \[ms\] (the part FastSLQ runs in
    /// parallel; with a sequential fallback, the partitioned attempt's time).
    pub riccati_ms: f64,
    /// Line search \[ms\].
    pub line_search_ms: f64,
    /// Whether the line search stopped at `line_search.max_rollouts` with step lengths left
    /// untried (a bounded iteration cost for the MPC).
    pub line_search_capped: bool,
    /// Grid points whose LQ model was built while the warm start's rollout integrated
    /// ([`SlqSettings::lq_during_rollout`]; 0 on one thread and after the first iteration).
    pub lq_during_rollout: usize,
}

/// The result of a solve.
#[derive(Clone, Debug, Default)]
pub struct Solution<const NX: usize, const NU: usize> {
    /// How it ended.
    pub status: Status,
    /// Cost of `trajectory`.
    pub cost: f64,
    /// Merit of `trajectory`.
    pub merit: f64,
    /// ISE of the state-input equalities along `trajectory`.
    pub ise_state_input: f64,
    /// ISE of the state-only equalities along `trajectory`.
    pub ise_state: f64,
    /// ISE of the inequality violation `∫ Σ min(0, hᵢ)²` along `trajectory`
    /// (augmented-Lagrangian inequalities only; 0 otherwise).
    pub ise_inequality: f64,
    /// The optimised trajectory: the rollout of `policy` from the solve's initial state.
    /// (After an operating-point start whose first line search found no step, the operating
    /// nominal itself, which is no rollout. When the last step was taken unrolled,
    /// `line_search.enabled = false` or `line_search.skip_below`, the nominal it was computed
    /// around: the rollout of the previous policy, one step behind `policy`.)
    pub trajectory: Trajectory<NX, NU>,
    /// The feedback policy `u = ū(t) + K(t) (x − x̄(t))` around the last nominal that
    /// produced `trajectory`, with the inequality projection the rollouts applied ([`Policy::evaluate`] applies it; see
    /// [`replay`]). Empty once handed over by [`Slq::take_policy`].
    pub policy: Policy<NX, NU>,
    /// The value function of the last LQ approximation.
    pub value: ValueFunction<NX>,
    /// One line per iteration.
    pub iterations: Vec<IterationLog>,
    /// Start times of the backward-pass partitions (just `t0` for SLQ).
    pub partition_starts: Vec<f64>,
    /// Backward-pass wall time of each partition in each iteration \[ms\], row by row
    /// (`partition_starts.len()` entries per iteration; 0 where the pass was sequential), to
    /// see FastSLQ's load balance.
    pub partition_backward_ms: Vec<f64>,
}

impl<const NX: usize, const NU: usize> Solution<NX, NU> {
    /// True when the solve converged.
    pub fn converged(&self) -> bool {
        self.status == Status::Converged
    }
}

/// The step's policy on the nominal grid: `u = ū + αl + lₑ + L (x − x̄)` (exactly the law
/// the step's rollout followed, see `Control::Step`).
pub(super) fn record_policy<const NX: usize, const NU: usize>(
    policy: &mut Policy<NX, NU>,
    traj: &Trajectory<NX, NU>,
    update: &[ControllerUpdate<NX, NU>],
    alpha: f64,
    projection: InputProjection,
) {
    policy.clear();
    for (k, up) in update.iter().enumerate() {
        policy.push_around(
            traj.times[k],
            up.ff + up.l * alpha,
            traj.states[k],
            up.gain,
            traj.modes[k],
        );
    }
    policy.set_projection(projection);
}

pub(super) fn record_value<const NX: usize, const NU: usize>(
    v: &mut ValueFunction<NX>,
    traj: &Trajectory<NX, NU>,
    value: &[RiccatiState<NX>],
) {
    v.times.clone_from(&traj.times);
    v.nominal.clone_from(&traj.states);
    v.hessian.clear();
    v.gradient.clear();
    v.constraint_gradient.clear();
    v.constant.clear();
    for r in value {
        v.hessian.push(r.s_mat);
        v.gradient.push(r.s);
        v.constraint_gradient.push(r.se);
        v.constant.push(r.s0);
    }
}
