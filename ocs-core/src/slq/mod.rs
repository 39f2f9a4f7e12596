//! Continuous-time constrained SLQ for switched systems (section II-A and Algorithm 1).
//!
//! One iteration:
//! 1. **LQ approximation** of problem (1) at every point of the nominal trajectory's time grid,
//!    in parallel over the points ([`SwitchedSystem::lq_model`], then the constraint projection
//!    of [`riccati`]).
//! 2. **Backward pass**: the Riccati-like equations integrated backward with the adaptive
//!    integrator over every grid segment (the LQ data linear in time inside a segment), the
//!    terminal costs `Φ_i` added at the switching times; then the controller update at every
//!    point, in parallel.
//! 3. **Line search** over `α = α_max, α_max/2, … ≥ α_min`: candidates are rolled out in parallel
//!    batches; among those meeting the Armijo condition the lowest merit wins. The winning
//!    rollout is the next iteration's nominal trajectory, so each iteration integrates the
//!    system only in its line search (the first nominal comes from the initial policy).
//!
//! Inequalities are handled by the paper's projection in every rollout, or by a relaxed
//! log-barrier added to the cost (see [`InequalityMethod`]); state-only equalities by the
//! penalty `½ρ‖g₂‖²` with ρ growing each iteration.

pub(crate) mod backward;
mod error;
mod junction;
mod line_search;
mod multipliers;
pub mod riccati;
pub(crate) mod rollout;
mod settings;
mod solution;
mod workspace;

pub use error::SolverError;
pub use settings::{
    BackwardForm, BackwardPass, HessianApproximation, InequalityMethod, LineSearchSettings,
    PartitionSettings, SettingsError, SlqSettings, StateConstraintMethod,
};
pub use solution::{Fallbacks, IterationLog, Solution, Start, Status};

use crate::integrate::IntegrationStats;
use crate::problem::{CostQuadratic, InequalityLq, LqPoint, Mode, Problem, SwitchedSystem};
use crate::trajectory::{
    all_finite, FinalValue, InputProjection, Policy, Trajectory, ValueFunction,
};
use backward::backward_pass;
use backward::partitioned::{self as fastslq, Partition};
use line_search::{line_search, predicted_change, Search};
use multipliers::{phr, Multipliers};
use nalgebra::{DMatrix, SMatrix, SVector};
use rayon::prelude::*;
use riccati::{ControllerUpdate, ProjectedLq, ProjectionFailure, RiccatiState};
use rollout::{relaxed_barrier, rollout, rollout_observed, Control, Horizon, Lagrangian, Rollout};
use solution::{record_policy, record_value};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use workspace::Workspace;

/// The SLQ solver: settings, a thread pool and a workspace, reused across solves.
///
/// What survives between solves, for warm starts and the MPC: the workspace (no allocation on
/// a problem of the same size), the final value set by [`set_final_value`](Self::set_final_value),
/// and the last solution, whose value function starts FastSLQ's partitions and gives the
/// Hamiltonian curvature its costate on the first iteration of a solve warm-started with a
/// policy ([`Start::Policy`]), where it covers the new horizon.
pub struct Slq<const NX: usize, const NU: usize> {
    settings: SlqSettings,
    pool: Arc<rayon::ThreadPool>,
    ws: Option<Workspace<NX, NU>>,
    solution: Solution<NX, NU>,
    /// Whether `solution` is the result of the last solve (false before the first and after
    /// a failed one).
    solved: bool,
    final_value: Option<FinalValue<NX>>,
}

fn build_pool(threads: usize) -> Result<rayon::ThreadPool, SolverError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("ocs-slq-{i}"))
        .build()
        .map_err(|e| SolverError::ThreadPool {
            threads,
            reason: e.to_string(),
        })
}

impl<const NX: usize, const NU: usize> Slq<NX, NU> {
    /// A solver with validated settings and its own thread pool.
    pub fn new(settings: SlqSettings) -> Result<Self, SolverError> {
        settings.validate()?;
        let pool = build_pool(settings.threads)?;
        let mut solution = Solution::default();
        solution.iterations.reserve(settings.max_iterations);
        Ok(Self {
            settings,
            pool: Arc::new(pool),
            ws: None,
            solution,
            solved: false,
            final_value: None,
        })
    }

    /// The settings.
    pub fn settings(&self) -> &SlqSettings {
        &self.settings
    }

    /// Replaces the settings in place, validated first (the MPC changes the iteration count,
    /// penalties or time budget between calls). The thread pool is rebuilt only when
    /// `threads` changes, the workspace only when a setting that sizes it changes (the
    /// integrators, the line search, the inequality method); the last solution is kept, so
    /// warm starts and FastSLQ's boundary values carry over.
    pub fn update_settings(&mut self, settings: SlqSettings) -> Result<(), SolverError> {
        settings.validate()?;
        if settings.threads != self.settings.threads {
            self.pool = Arc::new(build_pool(settings.threads)?);
        }
        // The workspace is rebuilt only where its shape changes: the integrators' buffers and
        // the line search's candidates (not its acceptance rule: the MPC's cold and warm
        // settings differ there, and a rebuild costs a HyQ call ~15 ms of fresh allocation).
        let (a, b) = (&settings.line_search, &self.settings.line_search);
        if settings.forward != self.settings.forward
            || settings.backward != self.settings.backward
            || (a.batch, a.max_step, a.min_step) != (b.batch, b.max_step, b.min_step)
            || settings.inequality != self.settings.inequality
        {
            self.ws = None;
        }
        self.solution.iterations.reserve(
            settings
                .max_iterations
                .saturating_sub(self.solution.iterations.len()),
        );
        self.settings = settings;
        Ok(())
    }

    /// Sets the value `V_f(x)` charged at the final time besides the last mode's terminal
    /// cost, for the following solves (`None` removes it). The MPC's infinite-horizon LQR
    /// value (section II-D): the rollouts add `V_f(x(t_f))` to the cost and the backward pass
    /// starts from its expansion at the final nominal state. Refuses non-finite data.
    pub fn set_final_value(&mut self, value: Option<FinalValue<NX>>) -> Result<(), SolverError> {
        if let Some(v) = &value {
            if !v.is_finite() {
                return Err(SolverError::NonFiniteFinalValue);
            }
        }
        self.final_value = value;
        Ok(())
    }

    /// The final value set by [`set_final_value`](Self::set_final_value).
    pub fn final_value(&self) -> Option<&FinalValue<NX>> {
        self.final_value.as_ref()
    }

    /// Threads in the solver's pool.
    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    /// The last solve's solution; `None` before the first solve and after a solve that
    /// returned an error.
    pub fn solution(&self) -> Option<&Solution<NX, NU>> {
        self.solved.then_some(&self.solution)
    }

    /// Moves the last solution's policy into `into` without copying it: the two trade
    /// storage, so `into`'s old buffers serve the next solve, and the solution's policy is
    /// empty afterwards (the rest of the solution stays). How the MPC hands each new plan
    /// over: a HyQ policy is ~0.4 MB, and copying it was a visible share of a call.
    pub fn take_policy(&mut self, into: &mut Policy<NX, NU>) {
        std::mem::swap(&mut self.solution.policy, into);
        self.solution.policy.clear();
        // Each side keeps the larger room (a copy would have passed it on too): no buffer of
        // the cycle is left too small for what the next solve or hand-over writes.
        self.solution.policy.reserve_like(into);
        into.reserve_like(&self.solution.policy);
    }

    /// Solves `problem` from `(t0, x0)` to its final time, starting from `warm_start` (for
    /// instance a previous solution's policy) or from `u = 0`.
    ///
    /// On a warm workspace (same problem size as before) its iterations allocate nothing (the
    /// only allocation is rayon's: entering the pool queues one job, and its queue takes a new
    /// block every 63 jobs).
    pub fn solve<Sys>(
        &mut self,
        problem: &Problem<Sys>,
        t0: f64,
        x0: &SVector<f64, NX>,
        warm_start: Option<&Policy<NX, NU>>,
    ) -> Result<&Solution<NX, NU>, SolverError>
    where
        Sys: SwitchedSystem<NX, NU>,
    {
        let start = match warm_start {
            Some(p) if !p.is_empty() => Start::Policy(p),
            _ => Start::Zero,
        };
        self.solve_from(problem, t0, x0, start)
    }

    /// [`solve`](Self::solve) from any [`Start`].
    pub fn solve_from<Sys>(
        &mut self,
        problem: &Problem<Sys>,
        t0: f64,
        x0: &SVector<f64, NX>,
        warm_start: Start<'_, NX, NU>,
    ) -> Result<&Solution<NX, NU>, SolverError>
    where
        Sys: SwitchedSystem<NX, NU>,
    {
        // The whole solve runs on the pool, so its parallel loops start from a worker thread
        // (no job is injected from outside per loop).
        let pool = Arc::clone(&self.pool);
        let result = pool.install(|| self.solve_on_pool(problem, t0, x0, warm_start));
        self.solved = result.is_ok();
        result?;
        Ok(&self.solution)
    }

    fn solve_on_pool<Sys>(
        &mut self,
        problem: &Problem<Sys>,
        t0: f64,
        x0: &SVector<f64, NX>,
        warm_start: Start<'_, NX, NU>,
    ) -> Result<(), SolverError>
    where
        Sys: SwitchedSystem<NX, NU>,
    {
        let tf = problem.final_time();
        if !(t0.is_finite() && tf.is_finite() && tf > t0) {
            return Err(SolverError::EmptyHorizon { t0, tf });
        }
        if let Some(index) = x0.iter().position(|v| !v.is_finite()) {
            return Err(SolverError::NonFiniteInitialState {
                index,
                value: x0[index],
            });
        }
        let sys = &problem.system;
        let caps = sys.capacities();
        let (cap, state_cap) = (caps.inequality, caps.state);
        if self
            .ws
            .as_ref()
            .is_none_or(|w| w.inequality_capacity != cap || w.state_capacity != state_cap)
        {
            self.ws = Some(Workspace::new(&self.settings, cap, state_cap));
        }
        let ws = self.ws.as_mut().expect("workspace was just created");
        let settings = &self.settings;
        // A previous solve's value function carries over only into a solve warm-started with
        // a policy (the MPC's next problem); a cold start forgets it.
        let warm = matches!(warm_start, Start::Policy(p) if !p.is_empty()) && self.solved;
        let sol = &mut self.solution;
        if !warm {
            sol.value.clear();
            ws.multipliers.reset();
        }

        let partitioned = settings.backward_pass == BackwardPass::Partitioned;
        let mut breaks = std::mem::take(&mut ws.breaks);
        let mut starts = std::mem::take(&mut ws.partition_starts);
        fastslq::plan(
            &settings.partitions,
            partitioned,
            problem.schedule(),
            t0,
            tf,
            &mut breaks,
            &mut starts,
        );
        if ws.partitions.len() != starts.len() {
            ws.partitions.clear();
            ws.partitions
                .extend((0..starts.len()).map(|_| Partition::new(settings)));
        }
        fastslq::assign(&mut ws.partitions, &starts, &breaks);
        let horizon = Horizon {
            schedule: problem.schedule(),
            t0,
            tf,
            breaks: &breaks,
            final_value: self.final_value.as_ref(),
            lagrangian: None,
        };
        let mut multipliers = std::mem::take(&mut ws.multipliers);
        let result = iterate(
            sys,
            settings,
            &horizon,
            x0,
            warm_start,
            ws,
            &mut multipliers,
            sol,
            partitioned,
        );
        ws.multipliers = multipliers;
        ws.breaks = breaks;
        sol.partition_starts.clone_from(&starts);
        ws.partition_starts = starts;
        result
    }
}

/// The policy the solver applies in its rollouts' projection, as the policy records it.
fn input_projection(settings: &SlqSettings) -> InputProjection {
    match settings.inequality {
        InequalityMethod::Projection { max_passes } => InputProjection::Inequalities { max_passes },
        InequalityMethod::RelaxedBarrier { .. } | InequalityMethod::AugmentedLagrangian { .. } => {
            InputProjection::None
        }
    }
}

/// Refuses inequalities that no state and input can satisfy (e.g. a lower limit above the
/// upper one), checked at the first grid point of each mode of the initial nominal `traj`:
/// no iteration could repair them, and the projection would quietly return a violating plan.
fn check_feasibility<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    traj: &Trajectory<NX, NU>,
    lin: &mut InequalityLq,
) -> Result<(), SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    for k in 0..traj.len() {
        if k > 0 && traj.modes[k] == traj.modes[k - 1] {
            continue;
        }
        let (t, mode) = (traj.times[k], traj.modes[k]);
        sys.inequality_linear(mode, t, &traj.states[k], &traj.inputs[k], lin)?;
        if let Some((first, second, gap)) = lin.contradiction() {
            return Err(SolverError::InfeasibleInequalities {
                t,
                mode,
                first,
                second,
                gap,
            });
        }
    }
    Ok(())
}

/// The search direction of one iteration: LQ model, backward pass, controller update.
struct Direction {
    lq_ms: f64,
    backward_ms: f64,
    riccati_ms: f64,
    stats: IntegrationStats,
    mismatch: f64,
}

/// The SLQ iterations of one solve, in three named phases per iteration:
/// [`compute_direction`] (LQ model, backward pass, controller update, with logged
/// fallbacks), [`try_step`] (line search; a partitioned direction that finds no step is
/// recomputed sequentially) and the convergence test of [`Status`].
#[allow(clippy::too_many_arguments)]
fn iterate<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    settings: &SlqSettings,
    horizon: &Horizon<'_, NX>,
    x0: &SVector<f64, NX>,
    warm_start: Start<'_, NX, NU>,
    ws: &mut Workspace<NX, NU>,
    multipliers: &mut Multipliers,
    sol: &mut Solution<NX, NU>,
    fast: bool,
) -> Result<(), SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let clock_solve = Instant::now();
    let projection = input_projection(settings);
    let mut operating = false;
    let mut rho = settings.state_penalty;
    // The state-only violation at the last multiplier update: with the augmented Lagrangian ρ
    // grows only when an update did not cut it to a quarter (the usual rule of multiplier
    // methods: a larger ρ only where the multipliers alone do not make progress).
    let mut last_violation = f64::INFINITY;
    let state_al = settings.state_constraints == StateConstraintMethod::AugmentedLagrangian;
    let ineq_al = settings.inequality.augmented_lagrangian();
    let uses_multipliers = state_al || ineq_al.is_some();
    // The horizon with the multipliers' terms, while they are not being updated.
    fn terms<'a, const NX: usize>(
        base: &Horizon<'a, NX>,
        m: &'a Multipliers,
        state_rho: Option<f64>,
        ineq_rho: Option<f64>,
    ) -> Horizon<'a, NX> {
        let mut h = *base;
        if state_rho.is_some() || ineq_rho.is_some() {
            h.lagrangian = Some(Lagrangian {
                multipliers: m,
                state_rho,
                ineq_rho,
            });
        }
        h
    }
    let base = horizon;
    let horizon_start = terms(base, multipliers, state_al.then_some(rho), ineq_al);
    let horizon = &horizon_start;
    // The initial nominal and the policy that produced it (the solution's policy until a
    // step is accepted); the leading points whose LQ model was built during its rollout.
    let mut lq_ready = 0;
    // A warm start's policy is the solution's until a step is accepted; it is copied into
    // `sol.policy` only when something reads it there (the end of a solve without a step, a
    // multiplier update's rollout): in the MPC almost every call takes a step, and the copy of
    // a HyQ policy (~0.4 MB) is a visible share of a call.
    let mut start_policy: Option<&Policy<NX, NU>> = None;
    match warm_start {
        Start::Policy(p) if !p.is_empty() => {
            // (No storage yet on a solver's first solve: nothing to overlap.)
            if settings.lq_during_rollout
                && settings.hessian == HessianApproximation::GaussNewton
                && rayon::current_num_threads() > 1
                && !ws.lq.is_empty()
            {
                lq_ready = rollout_with_lq(sys, settings, horizon, x0, p, rho, ws)?;
            } else {
                rollout(
                    sys,
                    horizon,
                    x0,
                    &Control::Policy(p),
                    settings,
                    &mut ws.nominal,
                )?;
            }
            // Copied into the solution only if no step replaces it (see `start_policy`).
            start_policy = Some(p);
        }
        Start::Zero | Start::Policy(_) => {
            rollout(sys, horizon, x0, &Control::Zero, settings, &mut ws.nominal)?;
            let t = &ws.nominal.traj;
            sol.policy.clear();
            for k in 0..t.len() {
                sol.policy
                    .push(t.times[k], SVector::zeros(), SMatrix::zeros(), t.modes[k]);
            }
        }
        Start::Operating(u) => {
            rollout::operating_nominal(sys, horizon, x0, u, settings, &mut ws.nominal)?;
            operating = true;
            let t = &ws.nominal.traj;
            sol.policy.clear();
            for k in 0..t.len() {
                sol.policy
                    .push(t.times[k], t.inputs[k], SMatrix::zeros(), t.modes[k]);
            }
        }
    }
    sol.policy.set_projection(projection);
    check_feasibility(sys, &ws.nominal.traj, &mut ws.feasibility)?;

    let w_merit = settings.constraint_merit_weight;
    sol.iterations.clear();
    sol.partition_backward_ms.clear();
    sol.partition_backward_ms
        .reserve(settings.max_iterations * ws.partitions.len());
    let mut status = Status::MaxIterations;
    let mut forward_ms = ws.nominal.summary.seconds * 1e3;
    let mut forward_steps = ws.nominal.summary.stats.accepted;
    for iteration in 0..settings.max_iterations {
        let horizon_now = terms(base, multipliers, state_al.then_some(rho), ineq_al);
        let horizon = &horizon_now;
        if iteration > 0 && out_of_time(settings, &clock_solve) {
            status = Status::MaxTime;
            break;
        }
        let n = ws.nominal.traj.len();
        while ws.lq_scratch.len() < rayon::current_num_threads().max(1) {
            ws.lq_scratch.push(Mutex::new(sys.create_lq_point()));
        }
        while ws.lq.len() < n {
            ws.lq.push(sys.create_lq_point());
            ws.proj.push(ProjectedLq::default());
            ws.proj_free.push(ProjectedLq::default());
            ws.pinned.push(0);
            ws.value.push(RiccatiState::default());
            ws.update.push(ControllerUpdate::default());
        }
        fastslq::locate(&mut ws.partitions, &ws.nominal.segment_starts, n);
        // A new nominal: the LQ model is to be computed.
        ws.lq_hamiltonian = None;
        // The warm start's rollout built the LQ model of some points (Gauss-Newton, this
        // iteration's ρ and multipliers): the LQ phase skips those.
        let ready = std::mem::take(&mut lq_ready);
        ws.lq_overlapped = ready > 0;
        let mut fallbacks = Fallbacks::default();
        // FastSLQ integrates its partitions at once from the previous value function (of the
        // previous iteration, or of the previous solve of a warm start); without one it sweeps
        // sequentially. The Hamiltonian curvature needs it as the costate.
        let have_value = !sol.value.times.is_empty();
        let mut partitioned =
            fast && have_value && fastslq::boundaries_covered(&ws.partitions, &sol.value);
        fallbacks.no_previous_value = fast && ws.partitions.len() > 1 && !partitioned;
        let wants_hamiltonian = settings.hessian == HessianApproximation::Hamiltonian;
        let mut hamiltonian = wants_hamiltonian
            && have_value
            && sol.value.covers(horizon.t0)
            && sol.value.covers(horizon.tf);
        fallbacks.no_costate = wants_hamiltonian && !hamiltonian;

        // --- Phase 1: the direction.
        let mut dir = compute_direction(
            sys,
            settings,
            horizon,
            ws,
            sol,
            n,
            rho,
            operating,
            &mut partitioned,
            &mut hamiltonian,
            &mut fallbacks,
        )?;

        // --- Phase 2: the step. An operating nominal is no rollout: any finite candidate
        // improves on it.
        let clock = Instant::now();
        let merit0 = if operating {
            f64::INFINITY
        } else {
            ws.nominal.summary.merit(rho, w_merit)
        };
        let mut predicted = ws.value[0].s0;
        // Without the line search (real-time iteration), or where the LQ model predicts too
        // small a change for the rollouts to resolve, the full step is taken unrolled; an
        // operating nominal is no rollout, so its step is always searched.
        let unchecked = !operating
            && (!settings.line_search.enabled
                || predicted_change(merit0, w_merit * ws.nominal.summary.ise1, predicted)
                    < settings.line_search.skip_below);
        let mut search = if unchecked {
            Search::unchecked(settings.line_search.max_step)
        } else {
            line_search(
                sys,
                settings,
                horizon,
                x0,
                ws,
                n,
                rho,
                merit0,
                predicted,
                partitioned,
                &clock_solve,
            )?
        };
        if search.chosen.is_none() && partitioned {
            // The partitioned pass's value may be too far from this iteration's: redo it
            // sequentially (on the same LQ model) before giving up.
            partitioned = false;
            fallbacks.partitioned_to_sequential = true;
            let more = compute_direction(
                sys,
                settings,
                horizon,
                ws,
                sol,
                n,
                rho,
                operating,
                &mut partitioned,
                &mut hamiltonian,
                &mut fallbacks,
            )?;
            dir.stats += more.stats;
            dir.mismatch = 0.0;
            dir.backward_ms += more.backward_ms;
            dir.lq_ms += more.lq_ms;
            predicted = ws.value[0].s0;
            let again = line_search(
                sys,
                settings,
                horizon,
                x0,
                ws,
                n,
                rho,
                merit0,
                predicted,
                false,
                &clock_solve,
            )?;
            search.rollouts += again.rollouts;
            search.chosen = again.chosen;
            search.best_merit = search.best_merit.min(again.best_merit);
            search.projected |= again.projected;
            search.timed_out = again.timed_out;
            search.capped |= again.capped;
        }
        let line_search_ms = clock.elapsed().as_secs_f64() * 1e3;
        for p in &ws.partitions {
            sol.partition_backward_ms
                .push(if partitioned { p.ms } else { 0.0 });
        }

        // --- The iterate: the policy of the accepted step and the rollout it produced; with
        // no step, the nominal and its policy stay. The value function is this iteration's.
        let alpha = search.chosen.map_or(0.0, |c| c.1);
        record_value(&mut sol.value, &ws.nominal.traj, &ws.value[..n]);
        let projection_active = search.projected || ws.nominal.projected.iter().any(|&p| p);
        if let Some((c, _)) = search.chosen {
            record_policy(
                &mut sol.policy,
                &ws.nominal.traj,
                &ws.update[..n],
                alpha,
                projection,
            );
            if let Some(c) = c {
                std::mem::swap(&mut ws.nominal, &mut ws.candidates[c]);
            }
            start_policy = None;
        }
        let s = ws.nominal.summary;
        let merit = s.merit(rho, w_merit);
        sol.iterations.push(IterationLog {
            iteration,
            cost: s.cost,
            merit,
            ise_state_input: s.ise1,
            ise_state: s.ise2,
            ise_inequality: s.ise3,
            alpha,
            penalty: rho,
            predicted_cost: predicted,
            grid_points: n,
            forward_steps,
            backward_steps: dir.stats.accepted,
            line_search_rollouts: search.rollouts,
            partitioned,
            hamiltonian,
            fallbacks,
            projection_active,
            boundary_mismatch: dir.mismatch,
            forward_ms,
            lq_ms: dir.lq_ms,
            backward_ms: dir.backward_ms,
            riccati_ms: dir.riccati_ms,
            line_search_ms,
            line_search_capped: search.capped,
            lq_during_rollout: ready,
        });
        forward_ms = s.seconds * 1e3;
        forward_steps = s.stats.accepted;
        operating = false;

        // --- Phase 3: convergence (the rule is documented on `Status`).
        let scale = merit.abs().max(1.0);
        let tol = settings.constraint_tolerance;
        let feasible = s.ise1 < tol
            && (!state_al || (s.ise2 < tol && s.junction < tol))
            && (ineq_al.is_none() || s.ise3 < tol);
        let predicted_gain = (merit0 - predicted).abs() / scale;
        // A small change from a short step is no sign of convergence: the line search may
        // just have cut the step.
        let small_change = search.chosen.is_some_and(|(c, _)| c.is_some())
            && (merit0 - merit).abs() / scale < settings.cost_tolerance
            && alpha >= settings.line_search.max_step;
        let nothing_predicted = predicted_gain < settings.cost_tolerance;
        let no_step_explained = search.chosen.is_none() && {
            let no_real_gain = merit0.is_finite()
                && (merit0 - search.best_merit) / scale < settings.cost_tolerance;
            // The LQ model over-predicts where it cannot see a kink: the projection, or the
            // inactive pieces of the augmented Lagrangian's inequality terms.
            let explained =
                predicted_gain < settings.stall_tolerance || projection_active || ineq_al.is_some();
            no_real_gain && explained
        };
        // The problem at the current multipliers (or penalty) is solved.
        let inner_done = small_change || nothing_predicted || no_step_explained;
        if search.chosen.is_none() && search.timed_out {
            status = Status::MaxTime;
            break;
        }
        if inner_done && feasible {
            status = Status::Converged;
            break;
        }
        if uses_multipliers && inner_done {
            // Method of multipliers: the inner problem is solved but the constraints are not
            // met: move the multipliers (and grow ρ, bounded), then roll the same policy out
            // again so that the next merit includes the new terms (the trajectory is the same:
            // the same law, integrated the same way).
            multipliers.update(
                sys,
                &ws.nominal.traj,
                state_al.then_some(rho),
                ineq_al,
                &mut ws.g2,
                &mut ws.h,
            )?;
            if state_al {
                junction::update(sys, &ws.nominal.traj, multipliers, rho, &mut ws.junction)?;
            }
            let violation = s.ise2 + s.junction;
            if !state_al || violation > 0.25 * last_violation {
                rho = (rho * settings.state_penalty_growth).min(settings.state_penalty_max);
            }
            last_violation = violation;
            let hz = terms(base, multipliers, state_al.then_some(rho), ineq_al);
            adopt_start_policy(&mut start_policy, &mut sol.policy, projection);
            rollout(
                sys,
                &hz,
                x0,
                &Control::Policy(&sol.policy),
                settings,
                &mut ws.nominal,
            )?;
            continue;
        }
        if search.chosen.is_none() {
            status = Status::Stalled;
            break;
        }
        if !state_al {
            rho = (rho * settings.state_penalty_growth).min(settings.state_penalty_max);
        }
        if unchecked && iteration + 1 < settings.max_iterations {
            // The unrolled step becomes the next iteration's nominal: its rollout, accepted
            // whatever its merit (there is nothing to compare it with but the LQ model).
            let hz = terms(base, multipliers, state_al.then_some(rho), ineq_al);
            rollout(
                sys,
                &hz,
                x0,
                &Control::Policy(&sol.policy),
                settings,
                &mut ws.nominal,
            )?;
        }
    }
    adopt_start_policy(&mut start_policy, &mut sol.policy, projection);
    let s = ws.nominal.summary;
    sol.status = status;
    sol.cost = s.cost;
    sol.merit = s.merit(rho, w_merit);
    sol.ise_state_input = s.ise1;
    sol.ise_state = s.ise2;
    sol.ise_inequality = s.ise3;
    sol.trajectory.assign(&ws.nominal.traj);
    Ok(())
}

/// Copies a warm start's policy into the solution where no step has replaced it yet.
fn adopt_start_policy<const NX: usize, const NU: usize>(
    start: &mut Option<&Policy<NX, NU>>,
    policy: &mut Policy<NX, NU>,
    projection: InputProjection,
) {
    if let Some(p) = start.take() {
        policy.assign(p);
        policy.set_projection(projection);
    }
}

fn out_of_time(settings: &SlqSettings, clock: &Instant) -> bool {
    settings
        .time_limit
        .is_some_and(|limit| clock.elapsed().as_secs_f64() >= limit)
}

/// The backward pass's value at the last grid point before the last mode's terminal cost:
/// the final value's expansion at the final nominal state, or zero.
fn final_riccati_state<const NX: usize, const NU: usize>(
    final_value: Option<&FinalValue<NX>>,
    traj: &Trajectory<NX, NU>,
) -> RiccatiState<NX> {
    let mut end = RiccatiState::default();
    if let (Some(v), Some(x)) = (final_value, traj.states.last()) {
        end.s_mat = (v.hessian + v.hessian.transpose()) * 0.5;
        end.s = v.gradient_at(x);
        end.s0 = v.value(x);
    }
    end
}

/// Phase 1 of an iteration: the LQ model and its projection (parallel over the points), the
/// backward pass (sequential or partitioned) and the controller update. The LQ model is
/// (re)computed when the Hamiltonian flag asks for other curvature than `ws.proj` holds.
/// Fallbacks, each logged in `fallbacks`: a partitioned pass that diverges is redone
/// sequentially; a Hamiltonian curvature that makes the pass diverge is replaced by
/// Gauss-Newton's.
#[allow(clippy::too_many_arguments)]
fn compute_direction<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    settings: &SlqSettings,
    horizon: &Horizon<'_, NX>,
    ws: &mut Workspace<NX, NU>,
    sol: &Solution<NX, NU>,
    n: usize,
    rho: f64,
    operating: bool,
    partitioned: &mut bool,
    hamiltonian: &mut bool,
    fallbacks: &mut Fallbacks,
) -> Result<Direction, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let mut lq_ms = 0.0;
    let mut backward_ms = 0.0;
    let mut riccati_ms = 0.0;
    let mut stats = IntegrationStats::default();
    let mut lq_for: Option<bool> = ws.lq_hamiltonian;
    match horizon
        .lagrangian
        .and_then(|al| al.state_rho.map(|r| (al, r)))
    {
        Some((al, r)) => {
            junction::terms(
                sys,
                &ws.nominal.traj,
                al.multipliers,
                r,
                &mut ws.junction,
                Some(&mut ws.junction_lq),
            )?;
        }
        None => ws.junction_lq.clear(),
    }
    loop {
        if lq_for != Some(*hamiltonian) {
            let clock = Instant::now();
            let costate = hamiltonian.then_some(&sol.value);
            lq_step(
                sys,
                settings,
                &ws.nominal.traj,
                &ws.nominal.projected,
                costate,
                operating,
                rho,
                horizon.lagrangian,
                if ws.lq_overlapped { &ws.lq_done } else { &[] },
                &mut ws.lq[..n],
                &ws.lq_scratch,
                &mut ws.proj[..n],
                &mut ws.proj_free[..n],
                &mut ws.pinned[..n],
            )?;
            lq_ms += clock.elapsed().as_secs_f64() * 1e3;
            ws.lq_overlapped = false;
            lq_for = Some(*hamiltonian);
            ws.lq_hamiltonian = lq_for;
        }
        let clock = Instant::now();
        let end = final_riccati_state(horizon.final_value, &ws.nominal.traj);
        match backward_pass(sys, settings, ws, &sol.value, &end, n, *partitioned, rho) {
            Ok((s, mismatch)) => {
                let ms = clock.elapsed().as_secs_f64() * 1e3;
                riccati_ms += ms;
                stats += s;
                let clock = Instant::now();
                controller_update(ws, n);
                backward_ms += ms + clock.elapsed().as_secs_f64() * 1e3;
                return Ok(Direction {
                    lq_ms,
                    backward_ms,
                    riccati_ms,
                    stats,
                    mismatch,
                });
            }
            Err(SolverError::NonFiniteValueFunction { .. } | SolverError::Backward { .. })
                if *partitioned || *hamiltonian =>
            {
                let ms = clock.elapsed().as_secs_f64() * 1e3;
                riccati_ms += ms;
                backward_ms += ms;
                if *partitioned {
                    *partitioned = false;
                    fallbacks.partitioned_to_sequential = true;
                } else {
                    *hamiltonian = false;
                    fallbacks.hamiltonian_to_gauss_newton = true;
                }
            }
            Err(e) => return Err(e),
        }
    }
}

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
    if !(t0.is_finite() && tf.is_finite() && tf > t0) {
        return Err(SolverError::EmptyHorizon { t0, tf });
    }
    if let Some(index) = x0.iter().position(|v| !v.is_finite()) {
        return Err(SolverError::NonFiniteInitialState {
            index,
            value: x0[index],
        });
    }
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

/// Lines 31–32 of Algorithm 1 at every point, in parallel.
fn controller_update<const NX: usize, const NU: usize>(ws: &mut Workspace<NX, NU>, n: usize) {
    let (proj, proj_free, value) = (&ws.proj[..n], &ws.proj_free[..n], &ws.value[..n]);
    let (lq, pinned) = (&ws.lq[..n], &ws.pinned[..n]);
    let traj = &ws.nominal.traj;
    ws.update[..n]
        .par_iter_mut()
        .enumerate()
        .for_each(|(k, up)| {
            // Release the pinned inequalities when the step without them keeps them
            // satisfied (their multipliers would have the wrong sign).
            let released = pinned[k] > 0 && {
                up.compute(&proj_free[k], &value[k]);
                free_step_is_feasible(&lq[k], pinned[k], up)
            };
            if !released {
                up.compute(&proj[k], &value[k]);
            }
            up.set_feedforward(&traj.inputs[k]);
        });
}

/// Tolerance on `h` below which a projected inequality counts as active.
const ACTIVE_TOLERANCE: f64 = 1e-6;

/// Appends the active linearised inequalities of a projected point to its state-input
/// equalities (so the backward pass models the projection); returns how many.
fn pin_active_inequalities<const NX: usize, const NU: usize>(lq: &mut LqPoint<NX, NU>) -> usize {
    let LqPoint {
        state_input_eq: eq,
        ineq,
        ..
    } = lq;
    let mut added = 0;
    for i in 0..ineq.count {
        if eq.count >= NU {
            break;
        }
        if ineq.value[i] <= ACTIVE_TOLERANCE {
            let row = eq.count;
            for j in 0..NX {
                eq.c[(row, j)] = ineq.dx[(i, j)];
            }
            for j in 0..NU {
                eq.d[(row, j)] = ineq.du[(i, j)];
            }
            eq.e[row] = ineq.value[i];
            eq.count += 1;
            added += 1;
        }
    }
    added
}

/// Whether the full feedforward step `l + lₑ` of `up` satisfies the last `pinned` rows of the
/// linearised equalities as inequalities, `e + D δu ≥ 0`.
fn free_step_is_feasible<const NX: usize, const NU: usize>(
    lq: &LqPoint<NX, NU>,
    pinned: usize,
    up: &ControllerUpdate<NX, NU>,
) -> bool {
    let eq = &lq.state_input_eq;
    let du = up.l + up.le;
    (eq.count - pinned..eq.count).all(|i| eq.e[i] + (eq.d.row(i) * du)[0] >= -ACTIVE_TOLERANCE)
}

/// The LQ model and its projection at every grid point, in parallel.
#[allow(clippy::too_many_arguments)]
fn lq_step<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    settings: &SlqSettings,
    traj: &Trajectory<NX, NU>,
    projected: &[bool],
    costate: Option<&ValueFunction<NX>>,
    operating: bool,
    rho: f64,
    lagrangian: Option<Lagrangian<'_>>,
    skip: &[bool],
    lq: &mut [LqPoint<NX, NU>],
    lq_scratch: &[Mutex<LqPoint<NX, NU>>],
    proj: &mut [ProjectedLq<NX, NU>],
    proj_free: &mut [ProjectedLq<NX, NU>],
    pinned: &mut [usize],
) -> Result<(), SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let how = LqHow::new(settings, costate, operating, rho, lagrangian);
    lq.par_iter_mut()
        .zip(proj.par_iter_mut())
        .zip(proj_free.par_iter_mut().zip(pinned.par_iter_mut()))
        .enumerate()
        .try_for_each(|(k, ((lq_k, pj), (pj_free, pinned)))| {
            if skip.get(k).copied().unwrap_or(false) {
                // Built during the warm start's rollout.
                return Ok(());
            }
            let at = LqAt {
                t: traj.times[k],
                mode: traj.modes[k],
                x: traj.states[k],
                u: traj.inputs[k],
                projected: k < projected.len() && projected[k],
                mode_end: traj.mode_ends[k],
            };
            lq_point(sys, &how, &at, lq_k, lq_scratch, pj, pj_free, pinned)
        })
}

/// What every point of one LQ phase shares.
struct LqHow<'a, const NX: usize> {
    barrier: Option<(f64, f64)>,
    lagrangian: Option<Lagrangian<'a>>,
    costate: Option<&'a ValueFunction<NX>>,
    operating: bool,
    rho: f64,
    /// The discrete backward pass and its controller update work with `W = ZZᵀ`.
    low_rank: bool,
}

impl<'a, const NX: usize> LqHow<'a, NX> {
    fn new(
        settings: &SlqSettings,
        costate: Option<&'a ValueFunction<NX>>,
        operating: bool,
        rho: f64,
        lagrangian: Option<Lagrangian<'a>>,
    ) -> Self {
        LqHow {
            barrier: settings.inequality.barrier(),
            lagrangian,
            costate,
            operating,
            rho,
            low_rank: settings.backward_form == BackwardForm::Discrete,
        }
    }
}

/// A grid point of the nominal, by value (the pipelined LQ phase reads it while the rollout
/// goes on writing the trajectory).
#[derive(Clone, Copy, Debug)]
struct LqAt<const NX: usize, const NU: usize> {
    t: f64,
    mode: Mode,
    x: SVector<f64, NX>,
    u: SVector<f64, NU>,
    /// The rollout projected this point's input onto the inequalities.
    projected: bool,
    /// A mode ends at this point.
    mode_end: bool,
}

/// The LQ model of one grid point and its projection (the body of [`lq_step`]).
#[allow(clippy::too_many_arguments)]
fn lq_point<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    how: &LqHow<'_, NX>,
    at: &LqAt<NX, NU>,
    lq_k: &mut LqPoint<NX, NU>,
    lq_scratch: &[Mutex<LqPoint<NX, NU>>],
    pj: &mut ProjectedLq<NX, NU>,
    pj_free: &mut ProjectedLq<NX, NU>,
    pinned: &mut usize,
) -> Result<(), SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let LqAt {
        t,
        mode,
        ref x,
        ref u,
        projected: projected_here,
        mode_end,
    } = *at;
    let rho = how.rho;
    // The LQ data of a point is read once, by the projection below, except where
    // inequalities may be pinned (the controller update reads them again): build it in this
    // thread's scratch point, which stays in cache, instead of the point's own ~50 kB (HyQ)
    // that the model would first zero in memory. A scratch point already taken (a model
    // that runs rayon inside `lq_model`) falls back to the point's own storage; the results
    // are the same.
    let slot = rayon::current_thread_index().unwrap_or(0) % lq_scratch.len();
    let mut scratch = (!projected_here)
        .then(|| lq_scratch[slot].try_lock().ok())
        .flatten();
    let lq = match scratch.as_deref_mut() {
        Some(s) => s,
        None => lq_k,
    };
    sys.lq_model(mode, t, x, u, lq)?;
    if let Some((mu, delta)) = how.barrier {
        add_barrier(lq, mu, delta);
    }
    if let Some(al) = &how.lagrangian {
        add_lagrangian_terms(lq, al, mode_end);
    }
    if let Some(v) = how.costate {
        add_costate_curvature(sys, lq, &v.gradient_at(t, x), x, u);
    }
    if !lq_is_finite(lq) {
        return Err(SolverError::NonFiniteModel { t, mode });
    }
    let failure = |f| match f {
        ProjectionFailure::InputCost => SolverError::InputCostNotPositiveDefinite { t, mode },
        ProjectionFailure::Constraints => SolverError::SingularConstraintJacobian { t, mode },
    };
    *pinned = 0;
    if projected_here {
        pj_free.project(lq, rho).map_err(failure)?;
        *pinned = pin_active_inequalities(lq);
        if *pinned == 0 || pj.project(lq, rho).is_err() {
            // Dependent on the equalities already there: do not pin.
            lq.state_input_eq.count -= *pinned;
            *pinned = 0;
            pj.clone_from(pj_free);
        }
    } else {
        pj.project(lq, rho).map_err(failure)?;
    }
    if how.low_rank {
        pj.factor_w();
        if *pinned > 0 {
            pj_free.factor_w();
        }
    }
    if how.operating {
        // The operating nominal stands still: dx̄/dt = 0, so the bias is f itself.
        pj.bias = lq.flow.value;
        pj_free.bias = lq.flow.value;
    }
    Ok(())
}

/// The warm start's rollout, with the LQ model of its grid points built meanwhile on another
/// thread of the pool (the rollout itself is sequential and leaves the other threads idle).
/// Marks in `ws.lq_done` the points whose LQ model, projection and pinned rows are built,
/// exactly as [`lq_step`] builds them (the same function per point, so the same numbers),
/// and returns how many; the LQ phase does the others. Points beyond the workspace's storage
/// (a grid longer than any before) and every point after a failed one are left to the LQ
/// phase, which then reports the failure itself.
///
/// `rayon::join` of the rollout and one consumer, which takes the points in the order they
/// become final ([`rollout_observed`]) from a queue with its storage in the workspace: no
/// allocation. The consumer stops as soon as the rollout ends, so that the remaining points
/// are shared by all threads.
#[allow(clippy::too_many_arguments)]
fn rollout_with_lq<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    settings: &SlqSettings,
    horizon: &Horizon<'_, NX>,
    x0: &SVector<f64, NX>,
    policy: &Policy<NX, NU>,
    rho: f64,
    ws: &mut Workspace<NX, NU>,
) -> Result<usize, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let how = LqHow::new(settings, None, false, rho, horizon.lagrangian);
    let Workspace {
        nominal,
        lq,
        lq_scratch,
        lq_queue,
        lq_done,
        proj,
        proj_free,
        pinned,
        ..
    } = ws;
    while lq_scratch.len() < rayon::current_num_threads() {
        lq_scratch.push(Mutex::new(sys.create_lq_point()));
    }
    let cap = lq.len();
    lq_done.clear();
    lq_done.resize(cap, false);
    let storage = lq_queue.get_mut().unwrap_or_else(|e| e.into_inner());
    storage.clear();
    storage.reserve(cap);
    let (lq_scratch, lq_queue) = (&lq_scratch[..], &*lq_queue);
    let queue = || lq_queue.lock().unwrap_or_else(|e| e.into_inner());
    let finished = AtomicBool::new(false);
    /// Marks the rollout finished however it ends (a panic included: the consumer would
    /// otherwise wait for ever).
    struct Finish<'a>(&'a AtomicBool);
    impl Drop for Finish<'_> {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Release);
        }
    }
    let (rolled, done) = rayon::join(
        || {
            let _finish = Finish(&finished);
            rollout_observed(
                sys,
                horizon,
                x0,
                &Control::Policy(policy),
                settings,
                nominal,
                |traj, projected, k| {
                    if k < cap {
                        let at = LqAt {
                            t: traj.times[k],
                            mode: traj.modes[k],
                            x: traj.states[k],
                            u: traj.inputs[k],
                            projected: projected[k],
                            mode_end: traj.mode_ends[k],
                        };
                        // Within the capacity reserved above: no allocation.
                        queue().push((k, at));
                    }
                },
            )
        },
        || {
            let mut taken = 0;
            while !finished.load(Ordering::Acquire) {
                let Some((k, at)) = queue().get(taken).copied() else {
                    std::thread::yield_now();
                    continue;
                };
                taken += 1;
                let ok = lq_point(
                    sys,
                    &how,
                    &at,
                    &mut lq[k],
                    lq_scratch,
                    &mut proj[k],
                    &mut proj_free[k],
                    &mut pinned[k],
                );
                if ok.is_err() {
                    break;
                }
                lq_done[k] = true;
            }
            lq_done.iter().filter(|&&d| d).count()
        },
    );
    rolled?;
    Ok(done)
}

/// Adds `∇²(λᵀf)` to the cost's Hessian where the model provides it and `R` stays positive
/// definite (else the point keeps Gauss-Newton's curvature).
fn add_costate_curvature<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    lq: &mut LqPoint<NX, NU>,
    costate: &SVector<f64, NX>,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
) where
    Sys: SwitchedSystem<NX, NU>,
{
    let mut h = CostQuadratic::<NX, NU>::default();
    if !sys.flow_costate_quadratic(lq.mode, lq.t, x, u, costate, &mut h) {
        return;
    }
    let r = lq.cost.duu + h.duu;
    if r.cholesky().is_some() {
        lq.cost.dxx += h.dxx;
        lq.cost.duu = r;
        lq.cost.dxu += h.dxu;
    }
}

fn lq_is_finite<const NX: usize, const NU: usize>(lq: &LqPoint<NX, NU>) -> bool {
    let fin = all_finite;
    let ineq = &lq.ineq;
    let n = ineq.count;
    // The first `n` rows of each column-major Jacobian column.
    let rows_finite = |m: &DMatrix<f64>| {
        let s = m.as_slice();
        (0..m.ncols()).all(|j| fin(&s[j * m.nrows()..j * m.nrows() + n]))
    };
    let ineq_finite =
        fin(&ineq.value.as_slice()[..n]) && rows_finite(&ineq.dx) && rows_finite(&ineq.du);
    lq.cost.value.is_finite()
        && fin(lq.flow.a.as_slice())
        && fin(lq.flow.b.as_slice())
        && fin(lq.cost.dx.as_slice())
        && fin(lq.cost.du.as_slice())
        && fin(lq.cost.dxx.as_slice())
        && fin(lq.cost.duu.as_slice())
        && fin(lq.cost.dxu.as_slice())
        && fin(lq.state_input_eq.c.as_slice())
        && fin(lq.state_input_eq.d.as_slice())
        && fin(lq.state_input_eq.e.as_slice())
        && fin(lq.state_eq.f.as_slice())
        && fin(lq.state_eq.h.as_slice())
        && ineq_finite
}

/// Adds the augmented-Lagrangian terms at one point: for the state-only equalities the
/// multiplier shifts the penalty's target, `ρFᵀ(h + ν/ρ) = ρFᵀh + Fᵀν` (so the projection's
/// `ρ` terms carry it); for each inequality row the Gauss-Newton expansion of
/// `ψ(h, λ)`: gradient `−max(0, λ − ρh) ∇h`, curvature `ρ ∇h ∇hᵀ` where `λ − ρh > 0`.
fn add_lagrangian_terms<const NX: usize, const NU: usize>(
    lq: &mut LqPoint<NX, NU>,
    al: &Lagrangian<'_>,
    left: bool,
) {
    let t = lq.t;
    if let Some(rho) = al.state_rho {
        let eq = &mut lq.state_eq;
        for r in 0..eq.count {
            eq.h[r] += al.multipliers.state_row_at(t, left, r) / rho;
        }
    }
    if let Some(rho) = al.ineq_rho {
        let LqPoint { cost, ineq, .. } = lq;
        for i in 0..ineq.count {
            let lambda = al.multipliers.ineq_row_at(t, left, i);
            let (psi, dpsi) = phr(ineq.value[i], lambda, rho);
            cost.value += psi;
            if dpsi == 0.0 {
                continue;
            }
            let hx = SVector::<f64, NX>::from_fn(|j, _| ineq.dx[(i, j)]);
            let hu = SVector::<f64, NU>::from_fn(|j, _| ineq.du[(i, j)]);
            cost.dx += hx * dpsi;
            cost.du += hu * dpsi;
            cost.dxx += hx * hx.transpose() * rho;
            cost.duu += hu * hu.transpose() * rho;
            cost.dxu += hx * hu.transpose() * rho;
        }
    }
}

/// Adds the relaxed barrier's second-order expansion (Gauss-Newton in `h`) to the cost.
fn add_barrier<const NX: usize, const NU: usize>(lq: &mut LqPoint<NX, NU>, mu: f64, delta: f64) {
    let LqPoint { cost, ineq, .. } = lq;
    for i in 0..ineq.count {
        let (b, db, ddb) = relaxed_barrier(ineq.value[i], delta);
        let hx = SVector::<f64, NX>::from_fn(|j, _| ineq.dx[(i, j)]);
        let hu = SVector::<f64, NU>::from_fn(|j, _| ineq.du[(i, j)]);
        cost.value += mu * b;
        cost.dx += hx * (mu * db);
        cost.du += hu * (mu * db);
        cost.dxx += hx * hx.transpose() * (mu * ddb);
        cost.duu += hu * hu.transpose() * (mu * ddb);
        cost.dxu += hx * hu.transpose() * (mu * ddb);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_finite_finds_every_non_finite_entry() {
        for len in [0, 1, 7, 8, 9, 24, 576] {
            let mut v = vec![1.5e300; len];
            assert!(all_finite(&v));
            for i in 0..len {
                for bad in [f64::INFINITY, f64::NEG_INFINITY, f64::NAN] {
                    v[i] = bad;
                    assert!(!all_finite(&v), "len {len}, entry {i}: {bad}");
                }
                v[i] = -0.0;
            }
            assert!(all_finite(&v));
        }
    }

    /// `ẋ = Ax + Bu` with a state-dependent `A` (so points differ) and a quadratic cost.
    struct Drift;
    impl SwitchedSystem<2, 1> for Drift {
        fn flow(
            &self,
            _: Mode,
            _: f64,
            x: &SVector<f64, 2>,
            u: &SVector<f64, 1>,
        ) -> SVector<f64, 2> {
            SVector::from([x[1], -x[0].sin() + u[0]])
        }
        fn flow_linear(
            &self,
            mode: Mode,
            t: f64,
            x: &SVector<f64, 2>,
            u: &SVector<f64, 1>,
            out: &mut crate::FlowLinear<2, 1>,
        ) {
            out.value = self.flow(mode, t, x, u);
            out.a = SMatrix::from([[0.0, -x[0].cos()], [1.0, 0.0]]);
            out.b = SMatrix::from([[0.0, 1.0]]);
        }
        fn running_cost(&self, _: Mode, _: f64, x: &SVector<f64, 2>, u: &SVector<f64, 1>) -> f64 {
            0.5 * (x.norm_squared() + 0.1 * u[0] * u[0])
        }
        fn running_cost_quadratic(
            &self,
            mode: Mode,
            t: f64,
            x: &SVector<f64, 2>,
            u: &SVector<f64, 1>,
            out: &mut CostQuadratic<2, 1>,
        ) {
            out.value = self.running_cost(mode, t, x, u);
            out.dx = *x;
            out.du = u * 0.1;
            out.dxx = SMatrix::identity();
            out.duu = SMatrix::from([[0.1]]);
            out.dxu = SMatrix::zeros();
        }
    }

    #[test]
    fn the_lq_phase_gives_the_same_points_with_its_scratch_taken() {
        let sys = Drift;
        let settings = SlqSettings {
            backward_form: BackwardForm::Discrete,
            ..SlqSettings::default()
        };
        let mut traj = Trajectory::<2, 1>::default();
        for k in 0..9 {
            let t = 0.1 * k as f64;
            traj.push(
                t,
                SVector::from([t.sin(), t.cos()]),
                SVector::from([t]),
                Mode(0),
                false,
            );
        }
        let n = traj.len();
        // On one thread, as the solver with `threads = 1`: one scratch point, never contended.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let run = |scratch: &[Mutex<LqPoint<2, 1>>]| {
            let mut lq = vec![sys.create_lq_point(); n];
            let mut proj = vec![ProjectedLq::default(); n];
            let mut proj_free = vec![ProjectedLq::default(); n];
            let mut pinned = vec![0; n];
            pool.install(|| {
                lq_step(
                    &sys,
                    &settings,
                    &traj,
                    &[],
                    None,
                    false,
                    0.0,
                    None,
                    &[],
                    &mut lq,
                    scratch,
                    &mut proj,
                    &mut proj_free,
                    &mut pinned,
                )
            })
            .unwrap();
            (lq, proj)
        };
        let scratch = [Mutex::new(sys.create_lq_point())];
        let (lq_free, proj_free) = run(&scratch);
        // Built in the scratch point: the points' own storage stays untouched.
        let zero = SMatrix::<f64, 2, 2>::zeros();
        assert!(lq_free.iter().all(|p| p.flow.a == zero));
        // A scratch point already taken (a nested task): the points' own storage, same data.
        let guard = scratch[0].lock().unwrap();
        let (lq_taken, proj_taken) = run(&scratch);
        drop(guard);
        assert_eq!(proj_taken, proj_free);
        assert!(lq_taken.iter().all(|p| p.flow.a != zero));
        assert!(proj_free.iter().all(|p| p.w_rank == Some(1)));
    }

    #[test]
    fn lq_is_finite_reads_only_the_active_inequality_rows() {
        let mut lq = LqPoint::<3, 2>::new(4);
        lq.ineq.count = 2;
        assert!(lq_is_finite(&lq));
        lq.ineq.dx[(3, 1)] = f64::NAN;
        lq.ineq.du[(2, 0)] = f64::INFINITY;
        lq.ineq.value[2] = f64::NAN;
        assert!(lq_is_finite(&lq));
        lq.ineq.du[(1, 1)] = f64::NAN;
        assert!(!lq_is_finite(&lq));
        lq.ineq.du[(1, 1)] = 0.0;
        lq.ineq.value[1] = f64::INFINITY;
        assert!(!lq_is_finite(&lq));
        lq.ineq.value[1] = 0.0;
        lq.flow.b[(2, 1)] = f64::NEG_INFINITY;
        assert!(!lq_is_finite(&lq));
    }
}
