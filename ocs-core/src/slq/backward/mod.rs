//! The backward pass (Algorithm 1, lines 23–26): the Riccati-like equations of
//! [`riccati`](super::riccati) solved backward over the nominal's time grid, in its forms side
//! by side:
//!
//! - [`sequential`]: one sweep from the final time to the start with the adaptive integrator
//!   (SLQ);
//! - [`partitioned`]: FastSLQ's partitions integrated at the same time, each from the previous
//!   value function at its end (section II-B);
//! - [`discrete`]: instead of the adaptive integrator, one stiff-stable step per grid segment
//!   (`SlqSettings::backward_form`), in either of the two above.
//!
//! [`backward_pass`] picks the form and completes `s₀` with the nominal cost-to-go; the
//! controller update (lines 31–32) follows in the solver.

pub(crate) mod discrete;
pub(crate) mod partitioned;
pub(crate) mod sequential;

use super::{BackwardForm, SlqSettings, SolverError, Workspace};
use crate::integrate::IntegrationStats;
use crate::problem::{SwitchedSystem, TerminalQuadratic};
use crate::slq::riccati::{ProjectedLq, RiccatiState};
use crate::trajectory::{Trajectory, ValueFunction};
use partitioned as fastslq;
pub(crate) use sequential::backward_range;

/// What the backward pass charges where a mode ends: the mode's terminal cost `Φᵢ` and, with
/// augmented-Lagrangian state-only equalities, the expansion of the junction terms there
/// ([`junction`](super::junction)), by junction time.
pub(crate) struct Charges<'a, Sys, const NX: usize> {
    pub sys: &'a Sys,
    pub junctions: &'a [(f64, TerminalQuadratic<NX>)],
}

impl<Sys, const NX: usize> Charges<'_, Sys, NX> {
    /// Adds the charges at grid point `k` (where a mode ends) to the value `v`; `term` is
    /// scratch.
    pub fn add<const NU: usize>(
        &self,
        traj: &Trajectory<NX, NU>,
        k: usize,
        term: &mut TerminalQuadratic<NX>,
        v: &mut RiccatiState<NX>,
    ) where
        Sys: SwitchedSystem<NX, NU>,
    {
        let t = traj.times[k];
        self.sys
            .terminal_cost_quadratic(traj.modes[k], t, &traj.states[k], term);
        let junction = self.junctions.iter().find(|(s, _)| *s == t).map(|(_, q)| q);
        for q in std::iter::once(&*term).chain(junction) {
            v.s_mat += (q.dxx + q.dxx.transpose()) * 0.5;
            v.s += q.dx;
            v.s0 += q.value;
        }
    }
}

/// [`SolverError::NonFiniteValueFunction`] at time `t` of the nominal `traj`, naming the mode
/// and the size of the projected LQ data `proj` (indexed like `traj`) at the grid point there.
pub(crate) fn non_finite_value<const NX: usize, const NU: usize>(
    traj: &Trajectory<NX, NU>,
    proj: &[ProjectedLq<NX, NU>],
    t: f64,
) -> SolverError {
    let n = traj.times.len().min(proj.len());
    let k = traj.times[..n]
        .partition_point(|&s| s < t)
        .min(n.saturating_sub(1));
    SolverError::NonFiniteValueFunction {
        t,
        mode: traj.modes.get(k).copied().unwrap_or_default(),
        largest_lq_entry: proj.get(k).map_or(f64::NAN, ProjectedLq::largest_entry),
    }
}

/// The backward pass over the whole grid, sequential or partitioned (from `previous`, the
/// last recorded value function), starting from `end` at the final time; completes `s₀`
/// with the nominal cost-to-go.
#[allow(clippy::too_many_arguments)]
pub(super) fn backward_pass<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    settings: &SlqSettings,
    ws: &mut Workspace<NX, NU>,
    previous: &ValueFunction<NX>,
    end: &RiccatiState<NX>,
    n: usize,
    partitioned: bool,
    rho: f64,
) -> Result<(IntegrationStats, f64), SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let traj = &ws.nominal.traj;
    let charges = Charges {
        sys,
        junctions: &ws.junction_lq,
    };
    let stats = if partitioned {
        let nominal = &ws.nominal;
        fastslq::boundary_values(
            &mut ws.partitions,
            traj,
            previous,
            end,
            settings.partitions.correct_boundaries,
            |k| nominal.running_to_go(k, rho),
        );
        fastslq::run(
            &charges,
            traj,
            &ws.proj[..n],
            &mut ws.partitions,
            &mut ws.value[..n],
            0,
            settings.backward_form,
        )?
    } else {
        match settings.backward_form {
            BackwardForm::Adaptive => backward_range(
                &charges,
                traj,
                &ws.proj[..n],
                &mut ws.value[..n],
                &mut ws.backward,
                &mut ws.interp,
                &mut ws.terminal,
                0,
                n - 1,
                end,
            )?,
            // The sequential pass borrows the first partition's scratch (there is always one).
            BackwardForm::Discrete => discrete::backward_range(
                &charges,
                traj,
                &ws.proj[..n],
                &mut ws.value[..n],
                &mut ws.partitions[0].discrete,
                &mut ws.terminal,
                0,
                n - 1,
                end,
            )?,
        }
    };
    let mismatch = if partitioned {
        fastslq::boundary_mismatch(&ws.partitions, &ws.value[..n])
    } else {
        0.0
    };
    // The nominal cost-to-go completes s₀ (see `riccati`).
    for (k, v) in ws.value[..n].iter_mut().enumerate() {
        v.s0 += ws.nominal.running_to_go(k, rho);
    }
    Ok((stats, mismatch))
}
