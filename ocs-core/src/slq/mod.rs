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
mod lq_phase;
mod multipliers;
mod replay;
pub mod riccati;
pub(crate) mod rollout;
mod settings;
mod solution;
mod workspace;

pub use error::SolverError;
pub use replay::{replay, Replay};
pub use settings::{
    BackwardForm, BackwardPass, HessianApproximation, InequalityMethod, LineSearchSettings,
    PartitionSettings, SettingsError, SlqSettings, StateConstraintMethod,
};
pub use solution::{Fallbacks, IterationLog, Solution, Start, Status};

use crate::integrate::IntegrationStats;
use crate::problem::{InequalityLq, Problem, SwitchedSystem};
use crate::trajectory::{FinalValue, InputProjection, Policy, Trajectory, ValueFunction};
use backward::backward_pass;
use backward::partitioned::{self as fastslq, Partition};
use line_search::{line_search, predicted_change, Search};
use lq_phase::{free_step_is_feasible, lq_step, rollout_with_lq};
use multipliers::Multipliers;
use nalgebra::{SMatrix, SVector};
use rayon::prelude::*;
use riccati::RiccatiState;
use rollout::{rollout, Control, Horizon, Lagrangian, RolloutSummary};
use solution::{record_policy, record_value};
use std::sync::Arc;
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
        check_start(t0, tf, x0)?;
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

/// Refuses an empty or non-finite horizon `[t0, tf]` and a non-finite initial state.
fn check_start<const NX: usize>(
    t0: f64,
    tf: f64,
    x0: &SVector<f64, NX>,
) -> Result<(), SolverError> {
    if !(t0.is_finite() && tf.is_finite() && tf > t0) {
        return Err(SolverError::EmptyHorizon { t0, tf });
    }
    if let Some(index) = x0.iter().position(|v| !v.is_finite()) {
        return Err(SolverError::NonFiniteInitialState {
            index,
            value: x0[index],
        });
    }
    Ok(())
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

impl Direction {
    /// Adds the counts and times of the sequential direction that replaced this partitioned
    /// one; the Riccati time stays the partitioned attempt's ([`IterationLog::riccati_ms`]).
    fn add_sequential(&mut self, seq: Direction) {
        self.stats += seq.stats;
        self.mismatch = 0.0;
        self.backward_ms += seq.backward_ms;
        self.lq_ms += seq.lq_ms;
    }
}

/// What the phases of one iteration read: the problem around the current nominal.
struct Iteration<'a, Sys, const NX: usize> {
    sys: &'a Sys,
    settings: &'a SlqSettings,
    /// The horizon with this iteration's multiplier terms.
    horizon: &'a Horizon<'a, NX>,
    x0: &'a SVector<f64, NX>,
    /// Grid points of the nominal.
    n: usize,
    /// The state-only penalty ρ.
    rho: f64,
    /// The nominal is the operating point held still, no rollout.
    operating: bool,
    /// Started with the solve, for `time_limit`.
    clock: &'a Instant,
}

/// The backward pass and curvature of an iteration's direction, and the downgrades that led
/// there.
struct Passes {
    partitioned: bool,
    hamiltonian: bool,
    fallbacks: Fallbacks,
}

impl Passes {
    /// What the settings ask for, where the previous value function (of the previous
    /// iteration, or of the previous solve of a warm start) allows it: FastSLQ integrates its
    /// partitions at once from it, else it sweeps sequentially; the Hamiltonian curvature needs
    /// it as the costate.
    fn choose<const NX: usize, const NU: usize>(
        settings: &SlqSettings,
        horizon: &Horizon<'_, NX>,
        partitions: &[Partition<NX, NU>],
        value: &ValueFunction<NX>,
        fast: bool,
    ) -> Self {
        let mut fallbacks = Fallbacks::default();
        let have_value = !value.times.is_empty();
        let partitioned = fast && have_value && fastslq::boundaries_covered(partitions, value);
        fallbacks.no_previous_value = fast && partitions.len() > 1 && !partitioned;
        let wants_hamiltonian = settings.hessian == HessianApproximation::Hamiltonian;
        let hamiltonian =
            wants_hamiltonian && have_value && value.covers(horizon.t0) && value.covers(horizon.tf);
        fallbacks.no_costate = wants_hamiltonian && !hamiltonian;
        Self {
            partitioned,
            hamiltonian,
            fallbacks,
        }
    }
}

/// `base` with the multipliers' terms, while they are not being updated.
fn with_terms<'a, const NX: usize>(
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

/// The initial nominal, and where it leaves the solution's policy.
struct Initial<'p, const NX: usize, const NU: usize> {
    /// The leading grid points whose LQ model was built during the rollout.
    lq_ready: usize,
    /// A warm start's policy, the solution's until a step is accepted. It is copied into
    /// `sol.policy` only when something reads it there (the end of a solve without a step, a
    /// multiplier update's rollout): in the MPC almost every call takes a step, and the copy of
    /// a HyQ policy (~0.4 MB) is a visible share of a call.
    policy: Option<&'p Policy<NX, NU>>,
    /// The nominal is the operating point held still, no rollout.
    operating: bool,
}

/// The initial nominal into `ws.nominal`: the rollout of the warm start's policy (with the LQ
/// model built meanwhile where it can be), of `u = 0`, or the operating point held still; the
/// policy that produced it into `policy`, except a warm start's ([`Initial::policy`]).
#[allow(clippy::too_many_arguments)]
fn start_nominal<'p, Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    settings: &SlqSettings,
    horizon: &Horizon<'_, NX>,
    x0: &SVector<f64, NX>,
    warm_start: Start<'p, NX, NU>,
    rho: f64,
    ws: &mut Workspace<NX, NU>,
    policy: &mut Policy<NX, NU>,
) -> Result<Initial<'p, NX, NU>, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let mut initial = Initial {
        lq_ready: 0,
        policy: None,
        operating: false,
    };
    match warm_start {
        Start::Policy(p) if !p.is_empty() => {
            // (No storage yet on a solver's first solve: nothing to overlap.)
            if settings.lq_during_rollout
                && settings.hessian == HessianApproximation::GaussNewton
                && rayon::current_num_threads() > 1
                && !ws.lq.is_empty()
            {
                initial.lq_ready = rollout_with_lq(sys, settings, horizon, x0, p, rho, ws)?;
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
            initial.policy = Some(p);
        }
        Start::Zero | Start::Policy(_) => {
            rollout(sys, horizon, x0, &Control::Zero, settings, &mut ws.nominal)?;
            let t = &ws.nominal.traj;
            policy.clear();
            for k in 0..t.len() {
                policy.push(t.times[k], SVector::zeros(), SMatrix::zeros(), t.modes[k]);
            }
        }
        Start::Operating(u) => {
            rollout::operating_nominal(sys, horizon, x0, u, settings, &mut ws.nominal)?;
            initial.operating = true;
            let t = &ws.nominal.traj;
            policy.clear();
            for k in 0..t.len() {
                policy.push(t.times[k], t.inputs[k], SMatrix::zeros(), t.modes[k]);
            }
        }
    }
    Ok(initial)
}

/// The SLQ iterations of one solve, in three named phases per iteration:
/// [`compute_direction`] (LQ model, backward pass, controller update, with logged
/// fallbacks), [`try_step`] (line search; a partitioned direction that finds no step is
/// recomputed sequentially) and [`convergence`] (the test of [`Status`]).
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
    let mut rho = settings.state_penalty;
    // The state-only violation at the last multiplier update: with the augmented Lagrangian ρ
    // grows only when an update did not cut it to a quarter (the usual rule of multiplier
    // methods: a larger ρ only where the multipliers alone do not make progress).
    let mut last_violation = f64::INFINITY;
    let state_al = settings.state_constraints == StateConstraintMethod::AugmentedLagrangian;
    let ineq_al = settings.inequality.augmented_lagrangian();
    let base = horizon;
    let horizon_start = with_terms(base, multipliers, state_al.then_some(rho), ineq_al);
    let Initial {
        mut lq_ready,
        policy: mut start_policy,
        mut operating,
    } = start_nominal(
        sys,
        settings,
        &horizon_start,
        x0,
        warm_start,
        rho,
        ws,
        &mut sol.policy,
    )?;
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
        let horizon_now = with_terms(base, multipliers, state_al.then_some(rho), ineq_al);
        let horizon = &horizon_now;
        if iteration > 0 && out_of_time(settings, &clock_solve) {
            status = Status::MaxTime;
            break;
        }
        let n = ws.nominal.traj.len();
        ws.grow(sys, n);
        fastslq::locate(&mut ws.partitions, &ws.nominal.segment_starts, n);
        // A new nominal: the LQ model is to be computed.
        ws.lq_hamiltonian = None;
        // The warm start's rollout built the LQ model of some points (Gauss-Newton, this
        // iteration's ρ and multipliers): the LQ phase skips those.
        let ready = std::mem::take(&mut lq_ready);
        ws.lq_overlapped = ready > 0;
        let mut passes = Passes::choose(settings, horizon, &ws.partitions, &sol.value, fast);
        let it = Iteration {
            sys,
            settings,
            horizon,
            x0,
            n,
            rho,
            operating,
            clock: &clock_solve,
        };

        // --- Phase 1: the direction.
        let mut dir = compute_direction(&it, ws, sol, &mut passes)?;

        // --- Phase 2: the step.
        let step = try_step(&it, ws, sol, &mut dir, &mut passes)?;
        for p in &ws.partitions {
            sol.partition_backward_ms
                .push(if passes.partitioned { p.ms } else { 0.0 });
        }

        // --- The iterate: the policy of the accepted step and the rollout it produced; with
        // no step, the nominal and its policy stay. The value function is this iteration's.
        let search = &step.search;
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
            predicted_cost: step.predicted,
            grid_points: n,
            forward_steps,
            backward_steps: dir.stats.accepted,
            line_search_rollouts: search.rollouts,
            partitioned: passes.partitioned,
            hamiltonian: passes.hamiltonian,
            fallbacks: passes.fallbacks,
            projection_active,
            boundary_mismatch: dir.mismatch,
            forward_ms,
            lq_ms: dir.lq_ms,
            backward_ms: dir.backward_ms,
            riccati_ms: dir.riccati_ms,
            line_search_ms: step.ms,
            line_search_capped: search.capped,
            lq_during_rollout: ready,
        });
        forward_ms = s.seconds * 1e3;
        forward_steps = s.stats.accepted;
        operating = false;

        // --- Phase 3: convergence, and the next nominal where it is not the step's rollout.
        let roll_again = match convergence(settings, &step, &s, merit, projection_active) {
            Verdict::Stop(end) => {
                status = end;
                break;
            }
            Verdict::UpdateMultipliers => {
                // Method of multipliers: the inner problem is solved but the constraints are
                // not met: move the multipliers (and grow ρ, bounded), then roll the same
                // policy out again so that the next merit includes the new terms (the
                // trajectory is the same: the same law, integrated the same way).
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
                adopt_start_policy(&mut start_policy, &mut sol.policy, projection);
                true
            }
            Verdict::Continue => {
                if !state_al {
                    rho = (rho * settings.state_penalty_growth).min(settings.state_penalty_max);
                }
                // The unrolled step becomes the next iteration's nominal: its rollout,
                // accepted whatever its merit (there is nothing to compare it with but the LQ
                // model).
                step.unchecked && iteration + 1 < settings.max_iterations
            }
        };
        if roll_again {
            let hz = with_terms(base, multipliers, state_al.then_some(rho), ineq_al);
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

/// What phase 2 found: the step, and what the convergence test compares it with.
struct Step {
    search: Search,
    /// The nominal's merit m₀ (∞ for an operating nominal).
    merit0: f64,
    /// The cost the value function predicts for the full step.
    predicted: f64,
    /// The full step was taken unrolled ([`Search::unchecked`]).
    unchecked: bool,
    /// Wall time of the phase \[ms\].
    ms: f64,
}

/// Phase 2 of an iteration: the step along `dir`, found by the line search. A partitioned
/// direction that finds no step is recomputed sequentially into `dir` and searched again; the
/// two searches count as one.
fn try_step<Sys, const NX: usize, const NU: usize>(
    it: &Iteration<'_, Sys, NX>,
    ws: &mut Workspace<NX, NU>,
    sol: &Solution<NX, NU>,
    dir: &mut Direction,
    passes: &mut Passes,
) -> Result<Step, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let settings = it.settings;
    let w_merit = settings.constraint_merit_weight;
    let clock = Instant::now();
    // An operating nominal is no rollout: any finite candidate improves on it.
    let merit0 = if it.operating {
        f64::INFINITY
    } else {
        ws.nominal.summary.merit(it.rho, w_merit)
    };
    let mut predicted = ws.value[0].s0;
    // Without the line search (real-time iteration), or where the LQ model predicts too
    // small a change for the rollouts to resolve, the full step is taken unrolled; an
    // operating nominal is no rollout, so its step is always searched.
    let unchecked = !it.operating
        && (!settings.line_search.enabled
            || predicted_change(merit0, w_merit * ws.nominal.summary.ise1, predicted)
                < settings.line_search.skip_below);
    let search = if unchecked {
        Search::unchecked(settings.line_search.max_step)
    } else {
        let mut search = Search::empty();
        loop {
            search.merge(line_search(
                it.sys,
                settings,
                it.horizon,
                it.x0,
                ws,
                it.n,
                it.rho,
                merit0,
                predicted,
                passes.partitioned,
                it.clock,
            )?);
            if search.chosen.is_some() || !passes.partitioned {
                break search;
            }
            // The partitioned pass's value may be too far from this iteration's: redo it
            // sequentially (on the same LQ model) before giving up.
            passes.partitioned = false;
            passes.fallbacks.partitioned_to_sequential = true;
            dir.add_sequential(compute_direction(it, ws, sol, passes)?);
            predicted = ws.value[0].s0;
        }
    };
    Ok(Step {
        search,
        merit0,
        predicted,
        unchecked,
        ms: clock.elapsed().as_secs_f64() * 1e3,
    })
}

/// What the convergence test tells the outer loop to do.
enum Verdict {
    /// End the solve with this status.
    Stop(Status),
    /// The problem at the current multipliers is solved but its constraints are not met:
    /// move the multipliers.
    UpdateMultipliers,
    /// Iterate on.
    Continue,
}

/// Phase 3 of an iteration: the convergence test (the rule is documented on [`Status`]) after
/// `step`, whose nominal now has the summary `s` and the merit `merit`.
fn convergence(
    settings: &SlqSettings,
    step: &Step,
    s: &RolloutSummary,
    merit: f64,
    projection_active: bool,
) -> Verdict {
    let Step {
        ref search,
        merit0,
        predicted,
        ..
    } = *step;
    let state_al = settings.state_constraints == StateConstraintMethod::AugmentedLagrangian;
    let ineq_al = settings.inequality.augmented_lagrangian().is_some();
    let alpha = search.chosen.map_or(0.0, |c| c.1);
    let scale = merit.abs().max(1.0);
    let tol = settings.constraint_tolerance;
    let feasible = s.ise1 < tol
        && (!state_al || (s.ise2 < tol && s.junction < tol))
        && (!ineq_al || s.ise3 < tol);
    let predicted_gain = (merit0 - predicted).abs() / scale;
    // A small change from a short step is no sign of convergence: the line search may
    // just have cut the step.
    let small_change = search.chosen.is_some_and(|(c, _)| c.is_some())
        && (merit0 - merit).abs() / scale < settings.cost_tolerance
        && alpha >= settings.line_search.max_step;
    let nothing_predicted = predicted_gain < settings.cost_tolerance;
    let no_step_explained = search.chosen.is_none() && {
        let no_real_gain =
            merit0.is_finite() && (merit0 - search.best_merit) / scale < settings.cost_tolerance;
        // The LQ model over-predicts where it cannot see a kink: the projection, or the
        // inactive pieces of the augmented Lagrangian's inequality terms.
        let explained = predicted_gain < settings.stall_tolerance || projection_active || ineq_al;
        no_real_gain && explained
    };
    // The problem at the current multipliers (or penalty) is solved.
    let inner_done = small_change || nothing_predicted || no_step_explained;
    if search.chosen.is_none() && search.timed_out {
        Verdict::Stop(Status::MaxTime)
    } else if inner_done && feasible {
        Verdict::Stop(Status::Converged)
    } else if (state_al || ineq_al) && inner_done {
        Verdict::UpdateMultipliers
    } else if search.chosen.is_none() {
        Verdict::Stop(Status::Stalled)
    } else {
        Verdict::Continue
    }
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
/// Fallbacks, each logged in `passes.fallbacks`: a partitioned pass that diverges is redone
/// sequentially; a Hamiltonian curvature that makes the pass diverge is replaced by
/// Gauss-Newton's.
fn compute_direction<Sys, const NX: usize, const NU: usize>(
    it: &Iteration<'_, Sys, NX>,
    ws: &mut Workspace<NX, NU>,
    sol: &Solution<NX, NU>,
    passes: &mut Passes,
) -> Result<Direction, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let Iteration {
        sys,
        settings,
        horizon,
        n,
        rho,
        operating,
        ..
    } = *it;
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
        if lq_for != Some(passes.hamiltonian) {
            let clock = Instant::now();
            let costate = passes.hamiltonian.then_some(&sol.value);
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
            lq_for = Some(passes.hamiltonian);
            ws.lq_hamiltonian = lq_for;
        }
        let clock = Instant::now();
        let end = final_riccati_state(horizon.final_value, &ws.nominal.traj);
        match backward_pass(
            sys,
            settings,
            ws,
            &sol.value,
            &end,
            n,
            passes.partitioned,
            rho,
        ) {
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
                if passes.partitioned || passes.hamiltonian =>
            {
                let ms = clock.elapsed().as_secs_f64() * 1e3;
                riccati_ms += ms;
                backward_ms += ms;
                if passes.partitioned {
                    passes.partitioned = false;
                    passes.fallbacks.partitioned_to_sequential = true;
                } else {
                    passes.hamiltonian = false;
                    passes.fallbacks.hamiltonian_to_gauss_newton = true;
                }
            }
            Err(e) => return Err(e),
        }
    }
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
