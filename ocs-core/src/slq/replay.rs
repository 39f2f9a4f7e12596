//! Replaying a policy outside the solver, exactly as its rollouts run it.

use super::backward::partitioned as fastslq;
use super::rollout::{rollout, Control, Horizon, Rollout};
use super::{check_start, BackwardPass, SlqSettings, SolverError};
use crate::problem::{Problem, SwitchedSystem};
use crate::trajectory::{FinalValue, InputProjection, Policy, Trajectory};
use nalgebra::SVector;

/// A policy's rollout: what [`replay`] returns.
#[derive(Clone, Debug, Default)]
pub struct Replay<const NX: usize, const NU: usize> {
    /// The trajectory on the integrator's accepted steps (with the switching times).
    pub trajectory: Trajectory<NX, NU>,
    /// Cost: running cost integral, terminal costs and the solver's final value if given.
    pub cost: f64,
    /// Integral of the relaxed barrier (0 with the projection method).
    pub barrier: f64,
    /// ISE of the state-input equalities.
    pub ise_state_input: f64,
    /// ISE of the state-only equalities.
    pub ise_state: f64,
}

/// Rolls `policy` out on `problem` from `(t0, x0)` to the final time with the forward
/// integrator of `settings` (and its relaxed barrier's integral, if that is the method),
/// applying the policy's own projection
/// ([`Policy::evaluate`]), exactly as the solver's rollouts do; `final_value` as set on the
/// solver. Replaying a solution's policy with the solve's settings reproduces its trajectory
/// to the integrator's tolerance and its cost. Allocates its buffers (a convenience, not a
/// hot path).
pub fn replay<Sys, const NX: usize, const NU: usize>(
    problem: &Problem<Sys>,
    settings: &SlqSettings,
    final_value: Option<&FinalValue<NX>>,
    t0: f64,
    x0: &SVector<f64, NX>,
    policy: &Policy<NX, NU>,
) -> Result<Replay<NX, NU>, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    settings.validate()?;
    let tf = problem.final_time();
    check_start(t0, tf, x0)?;
    let sys = &problem.system;
    let mut breaks = Vec::new();
    let mut starts = Vec::new();
    // The solve's breaks, FastSLQ's partition boundaries included: its rollouts restart
    // there, so the replay takes the same integrator steps and is the solve's rollout, not
    // one within the integrator's tolerance of it.
    fastslq::plan(
        &settings.partitions,
        settings.backward_pass == BackwardPass::Partitioned,
        problem.schedule(),
        t0,
        tf,
        &mut breaks,
        &mut starts,
    );
    let horizon = Horizon {
        schedule: problem.schedule(),
        t0,
        tf,
        breaks: &breaks,
        final_value,
        lagrangian: None,
    };
    let mut ro = Rollout::new(settings, sys.capacities().inequality);
    // The policy's own projection, whatever the settings' method says.
    ro.projection_passes = Some(match policy.projection() {
        InputProjection::Inequalities { max_passes } => max_passes,
        InputProjection::None => 0,
    });
    let control = if policy.is_empty() {
        Control::Zero
    } else {
        Control::Policy(policy)
    };
    rollout(sys, &horizon, x0, &control, settings, &mut ro)?;
    Ok(Replay {
        trajectory: ro.traj,
        cost: ro.summary.cost,
        barrier: ro.summary.barrier,
        ise_state_input: ro.summary.ise1,
        ise_state: ro.summary.ise2,
    })
}
