//! The real-time-iteration MPC of Algorithm 2: a receding horizon of whole modes, a warm start
//! from the previous feedback policy, and a fixed number of SLQ iterations per call.
//!
//! # One call, `advance(t, x₀)`
//!
//! 1. **Horizon** (lines 6–12). With the mode `i` active at `t` (`t_i ≤ t < t_{i+1}`), the
//!    final time is `t_f = t_{i+n+1}`: exactly `n` complete modes after the current one
//!    ([`MpcSettings::modes_ahead`]); the horizon length varies between `nΔt` and `(n+1)Δt`.
//!    The modes come from the model's gait ([`GaitedSystem::horizon_end`],
//!    [`GaitedSystem::mode_schedule`]); a periodic gait never runs out, so appending modes
//!    from it is reading its schedule further.
//! 2. **Warm start with feedback correction** (lines 13–17). The previous policy
//!    `u = u_ff(t) + K(t) x` covers the old horizon; past its end each appended mode copies
//!    the policy of one gait period earlier, or holds the mode's operating input (gravity
//!    compensation for HyQ) without feedback where there is nothing to copy (see
//!    [`extend_policy`]). The solver rolls this policy out from the *measured* `(t, x₀)`
//!    ([`Start::Policy`]), which yields the nominal `(x̄, ū)`, and linearises there; the
//!    policy it returns has `u_ff = ū + α l − K x̄` on that nominal's grid, i.e. the
//!    feedforward is reset to `ū − K x̄` around the feedback-corrected rollout, plus the
//!    iteration's step. [`feedback_corrected`] is that reset on its own (for tests).
//! 3. **One iteration** (lines 18–23): `iterations_per_call` SLQ/FastSLQ iterations on
//!    `[t, t_f]`. The first call has no previous policy; it starts from the operating point
//!    ([`Start::Operating`]) with `initial_iterations`.
//!
//! **Terminal value** (lines 9–11). Whenever the final time moves (a mode is appended), the
//! model is linearised at the previous plan's final state `x_f` in the mode that follows
//! `t_f`, with that mode's operating input; its state-input equalities are projected out and
//! the (discounted) CARE of [`ocs_core::lqr`] gives `S`. The solver adds
//! `V_f(x) = ½ (x − x_d)ᵀ S (x − x_d)` at `t_f` to the model's own terminal cost
//! ([`MpcSettings::terminal`]). Where the CARE has no stabilising solution, the horizon ends
//! with the model's terminal cost alone (counted, [`Mpc::lqr_failures`]).
//!
//! **The LQR tail** (line 10). The same CARE's gain `L` (and that of each further mode of the
//! gait in [`TerminalSettings::tail_s`] after `t_f`, linearised at the same `x_f`) extends
//! the plan's policy past `t_f` with `u = u_op + L (x − x_f)` per mode ([`LqrLaw`],
//! [`Plan::policy_end`]): a controller whose plan runs out (failed or late calls) switches to
//! a stabilising law of the right mode instead of holding the last mode's input into the next
//! one. It is a bridge, not a gait: the law does not step (swing feet hold their place), and
//! in a diagonal trot stance it lets the base tip slowly (measured: a 1.3 s outage, 0.3 s on
//! the tail, peaks at 8° of pitch and recovers; holding the last input instead collapses
//! within 0.2 s, `tests/mpc_closed_loop.rs`).
//!
//! **The warm start past the old `t_f`** keeps the periodic copy ([`extend_policy`]), not the
//! LQR tail: measured on the 3.6 s trot in place (`hyq_trot --duration 3.6`), the first plan
//! after an appended mode costs 16.4 with the copy and 27.1 with the tail (mean over the
//! appends), three calls later both 16.0; the tail's fixed-foothold law is a poor guess for a
//! mode the plan will step in.
//!
//! **FastSLQ across calls.** The solver keeps the previous solve's value function for a warm
//! (`Start::Policy`) solve, so from the second call on the partitioned backward pass starts
//! its partitions from it ([`Plan::partitioned`], [`Plan::fallbacks`] report what ran). Two
//! things measured on the HyQ trot (`hyq_trot --solver fastslq --duration 2`, 120 calls):
//! - Each call's nominal (the previous policy rolled out from the new measurement) violates
//!   the contact equalities a little, and every step candidate applies the full constraint
//!   correction; with the solver's default merit weight that made every step a merit
//!   increase, so 37 calls redid the pass sequentially and 36 of them still took no step
//!   (logged as partitioned → sequential; the prediction check had passed). The MPC's merit
//!   weight ([`MpcSettings::constraint_merit_weight`]) values the restored feasibility: every
//!   call from the second on takes a partitioned step, except
//! - a call whose horizon grew by a mode (1 in 24 at 60 Hz): no previous value covers the
//!   new mode, and it runs sequentially (logged, `Fallbacks::no_previous_value`). Holding the
//!   previous value at the old `t_f` over the new mode instead was measured worse: the
//!   prediction check then rejects the large steps such a call needs (the warm start's new
//!   mode is far from optimal), so it either takes a small step (plan cost 66 instead of 16)
//!   or falls back after a wasted partitioned pass (365 instead of 92 ms).
//!
//! **No allocation once warm** (`tests/mpc_no_allocation.rs`). A call rebuilds the horizon's
//! and the tail's schedules, the warm start and the plan in storage kept from earlier calls
//! ([`GaitedSystem::mode_schedule_into`], [`Policy::assign`], [`Policy::try_push`]). Plans are
//! handed out as `Arc<Plan>` from a small pool: a plan is refilled only once no one else
//! holds it (`Arc::get_mut`), so the last valid plan and any plan a controller or log still
//! reads are never touched; a caller that keeps every plan gets a new one per call.
//!
//! [`TerminalSettings::tail_s`]: crate::TerminalSettings::tail_s

use crate::settings::{MpcSettings, MpcSettingsError};
use nalgebra::{SMatrix, SVector};
use ocs_core::{
    Mode, ModeSchedule, Policy, Problem, ProblemError, ScheduleError, Slq, SolverError, Start,
    Status, SwitchedSystem, Trajectory,
};
use std::sync::Arc;
use std::time::Instant;
use thiserror::Error;

/// A switched system whose modes follow a gait: what the MPC needs to move its horizon.
pub trait GaitedSystem<const NX: usize, const NU: usize>: SwitchedSystem<NX, NU> + Clone {
    /// The end of the `n`-th mode from `t` on (`n = 1`: the end of the mode active at `t`).
    fn horizon_end(&self, t: f64, n: usize) -> f64;
    /// The modes and switching times on `[t0, tf]`.
    fn mode_schedule(&self, t0: f64, tf: f64) -> Result<ModeSchedule, ScheduleError>;
    /// [`mode_schedule`](Self::mode_schedule) written into `out`; implement it to reuse
    /// `out`'s storage (the MPC calls it every call; the default allocates a new schedule).
    fn mode_schedule_into(
        &self,
        t0: f64,
        tf: f64,
        out: &mut ModeSchedule,
    ) -> Result<(), ScheduleError> {
        *out = self.mode_schedule(t0, tf)?;
        Ok(())
    }
    /// The input to hold in `mode` where no policy says otherwise (an operating point, e.g.
    /// gravity-compensating contact forces).
    fn operating_input(&self, t: f64, mode: Mode) -> SVector<f64, NU>;
    /// The period of the gait at `t`, if it is periodic there (a mode `T` earlier is the same
    /// mode).
    fn gait_period(&self, _t: f64) -> Option<f64> {
        None
    }
    /// How far the state moves over one gait period along directions a periodic warm start
    /// must carry over (e.g. the horizontal position of a walking robot): `later − earlier`
    /// in those coordinates, zero elsewhere. Default zero.
    fn periodic_offset(
        &self,
        _later: &SVector<f64, NX>,
        _earlier: &SVector<f64, NX>,
    ) -> SVector<f64, NX> {
        SVector::zeros()
    }
    /// The mode active right after `t`.
    fn mode_after(&self, t: f64) -> Mode;
    /// The state the terminal value regulates to (the cost's goal), if there is one.
    fn goal_state(&self) -> Option<SVector<f64, NX>> {
        None
    }
}

impl GaitedSystem<24, 24> for ocs_models::legged::Hyq {
    fn horizon_end(&self, t: f64, n: usize) -> f64 {
        self.gait_schedule().phase_end_after(t, n)
    }
    fn mode_schedule(&self, t0: f64, tf: f64) -> Result<ModeSchedule, ScheduleError> {
        self.gait_schedule().mode_schedule(t0, tf)
    }
    fn mode_schedule_into(
        &self,
        t0: f64,
        tf: f64,
        out: &mut ModeSchedule,
    ) -> Result<(), ScheduleError> {
        self.gait_schedule().mode_schedule_into(t0, tf, out)
    }
    fn operating_input(&self, _t: f64, mode: Mode) -> SVector<f64, 24> {
        self.gravity_compensating_input(mode)
    }
    fn gait_period(&self, t: f64) -> Option<f64> {
        let segs = self.gait_schedule().segments();
        let seg = segs.iter().rev().find(|s| s.start <= t).or(segs.first())?;
        Some(seg.gait.cycle_duration())
    }
    fn mode_after(&self, t: f64) -> Mode {
        self.gait_schedule().mode_at(t)
    }
    fn goal_state(&self) -> Option<SVector<f64, 24>> {
        Some(*self.goal())
    }
    fn periodic_offset(
        &self,
        later: &SVector<f64, 24>,
        earlier: &SVector<f64, 24>,
    ) -> SVector<f64, 24> {
        let mut d = SVector::zeros();
        d[3] = later[3] - earlier[3];
        d[4] = later[4] - earlier[4];
        d
    }
}

/// Why an MPC call produced no plan. The previous plan stays valid.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MpcError {
    /// Invalid settings.
    #[error(transparent)]
    Settings(#[from] MpcSettingsError),
    /// The measured time or state has a NaN or infinite entry (rejected before the solver).
    #[error("non-finite measurement at t = {t}")]
    NonFiniteMeasurement {
        /// Measurement time.
        t: f64,
    },
    /// The horizon's mode schedule could not be built.
    #[error("horizon at t = {t}: {source}")]
    Horizon {
        /// Measurement time.
        t: f64,
        /// Why.
        source: ScheduleError,
    },
    /// The problem was rejected (e.g. a non-finite final time).
    #[error(transparent)]
    Problem(#[from] ProblemError),
    /// The solver failed.
    #[error("solver at t = {t}: {source}")]
    Solver {
        /// Measurement time.
        t: f64,
        /// Why.
        source: SolverError,
    },
    /// The solver returned a policy or trajectory with non-finite entries.
    #[error("the plan from t = {t} is not finite")]
    NonFinitePlan {
        /// Measurement time.
        t: f64,
    },
    /// The call took longer than its wall-time budget; its plan was discarded.
    #[error("deadline missed at t = {t}: {elapsed_ms:.1} ms > {deadline_ms:.1} ms")]
    DeadlineMissed {
        /// Measurement time.
        t: f64,
        /// Wall time the call took.
        elapsed_ms: f64,
        /// Its budget.
        deadline_ms: f64,
    },
}

impl MpcError {
    /// A short name of the kind of failure (for logs and counters).
    pub fn kind(&self) -> &'static str {
        match self {
            MpcError::Settings(_) => "settings",
            MpcError::NonFiniteMeasurement { .. } => "non_finite_measurement",
            MpcError::Horizon { .. } => "horizon",
            MpcError::Problem(_) => "problem",
            MpcError::Solver { .. } => "solver",
            MpcError::NonFinitePlan { .. } => "non_finite_plan",
            MpcError::DeadlineMissed { .. } => "deadline_missed",
        }
    }
}

/// Why the LQR of a mode could not be computed.
#[derive(Debug)]
enum LqrFailure {
    Model,
    Projection,
    Settings,
    Care(ocs_core::LqrError),
}

impl std::fmt::Display for LqrFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LqrFailure::Model => write!(f, "the model could not be linearised"),
            LqrFailure::Projection => {
                write!(f, "the state-input equalities could not be projected")
            }
            LqrFailure::Settings => write!(f, "invalid CARE settings"),
            LqrFailure::Care(e) => write!(f, "{e}"),
        }
    }
}

/// One MPC call's result: the policy for the controller and what the solver planned.
/// A plain `Send + Sync` value, shared as `Arc<Plan>` (the MPC reuses one once every other
/// holder has dropped it).
#[derive(Clone, Debug, Default)]
pub struct Plan<const NX: usize, const NU: usize> {
    /// Call number (from 0).
    pub call: u64,
    /// Measurement time the plan starts from.
    pub t0: f64,
    /// Final time of its horizon.
    pub tf: f64,
    /// The feedback policy `u = u_ff(t) + K(t) x` on `[t0, tf]`.
    pub policy: Policy<NX, NU>,
    /// The planned trajectory: the rollout of the policy from the measurement, or, when the
    /// call took its step unrolled (`alpha > 0` with no line-search rollout, see
    /// `MpcSettings::line_search_skip_below`), the rollout of the warm start the step was
    /// computed around, one step behind the policy.
    pub trajectory: Trajectory<NX, NU>,
    /// How the solve ended.
    pub status: Status,
    /// Cost of the planned trajectory.
    pub cost: f64,
    /// State-input constraint ISE of the planned trajectory.
    pub ise_state_input: f64,
    /// Iterations run.
    pub iterations: usize,
    /// Step of the last iteration.
    pub alpha: f64,
    /// Grid points of the last iteration's nominal: the size of its LQ and backward passes.
    pub grid_points: usize,
    /// Line-search rollouts over the call's iterations.
    pub line_search_rollouts: usize,
    /// Whether the last iteration's backward pass was partitioned (FastSLQ).
    pub partitioned: bool,
    /// The downgrades the last iteration made (partitioned → sequential, Hamiltonian →
    /// Gauss-Newton, no previous value function), from the solver's iteration log.
    pub fallbacks: ocs_core::Fallbacks,
    /// Wall time of the call \[ms\].
    pub solve_ms: f64,
    /// Whether the LQR terminal value was in the problem (false: the model's terminal cost
    /// only, because it is off or the CARE had no stabilising solution for this horizon).
    pub lqr_terminal: bool,
    /// Where the solve spent its time, by phase (the paper's Fig. 8).
    pub phase_ms: PhaseMs,
    /// The end of [`policy`](Self::policy)'s grid: `tf` plus the LQR tail (Algorithm 2,
    /// line 10: past `t_f` the policy is each following mode's LQR law
    /// `u = u_op + L (x − x_f)`, [`LqrLaw`], for [`TerminalSettings::tail_s`]); `tf` without
    /// a tail. Past it the policy's last point is held.
    ///
    /// [`TerminalSettings::tail_s`]: crate::TerminalSettings::tail_s
    pub policy_end: f64,
}

/// Wall time of one call's solve by phase of Algorithm 1 \[ms\], summed over its iterations:
/// the paper's Fig. 8. The rest of `Plan::solve_ms` is the horizon, terminal value and warm
/// start set-up.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PhaseMs {
    /// The rollout of the first nominal (the warm start's feedback-corrected rollout). Later
    /// nominals are accepted line-search candidates, counted under `line_search`.
    pub forward: f64,
    /// LQ approximation and its projection.
    pub lq: f64,
    /// Backward pass (Riccati) and controller update.
    pub backward: f64,
    /// Line search (the candidate rollouts).
    pub line_search: f64,
}

impl PhaseMs {
    /// The phases of a solve's iteration log (each counted once: an iteration's `forward_ms`
    /// after the first is the previous line search's accepted candidate).
    pub fn of(iterations: &[ocs_core::IterationLog]) -> Self {
        let first = Self {
            forward: iterations.first().map_or(0.0, |it| it.forward_ms),
            ..Self::default()
        };
        iterations.iter().fold(first, |a, it| Self {
            forward: a.forward,
            lq: a.lq + it.lq_ms,
            backward: a.backward + it.backward_ms,
            line_search: a.line_search + it.line_search_ms,
        })
    }
}

impl<const NX: usize, const NU: usize> Plan<NX, NU> {
    /// True when the policy and trajectory are finite and non-empty.
    pub fn is_finite(&self) -> bool {
        // Branch-free scans (`all_finite`): a per-entry test cost ~1.5 % of a HyQ call.
        let fin = ocs_core::all_finite;
        !self.policy.is_empty()
            && fin(self.policy.times())
            && self.policy.feedforward().iter().all(|u| fin(u.as_slice()))
            && self.policy.gains().iter().all(|k| fin(k.as_slice()))
            && self.policy.reference().iter().all(|x| fin(x.as_slice()))
            && self.trajectory.states.iter().all(|x| fin(x.as_slice()))
    }
}

/// The MPC: a solver, the problem whose horizon it moves, and the last valid plan.
pub struct Mpc<Sys, const NX: usize, const NU: usize> {
    settings: MpcSettings,
    solver: Slq<NX, NU>,
    /// Whether the solver holds the warm (per-call) settings rather than the first call's.
    warm_settings: bool,
    problem: Problem<Sys>,
    last: Option<Arc<Plan<NX, NU>>>,
    /// Plans handed out, each refilled by a later call once nobody else holds it
    /// (`Arc::get_mut`): a warm call allocates no plan.
    pool: Vec<Arc<Plan<NX, NU>>>,
    /// The pool slot replaced next when every pooled plan is held elsewhere.
    evict: usize,
    /// The horizon's schedule and the LQR tail's, refilled in place every call.
    schedule: ModeSchedule,
    tail_schedule: ModeSchedule,
    /// The previous plan's solved part, and the warm start extended from it.
    solved: Policy<NX, NU>,
    warm: Policy<NX, NU>,
    calls: u64,
    care: Option<ocs_core::CareSolver<NX, NU>>,
    /// The final time the terminal value was computed for, and whether it was set.
    terminal_for: Option<(f64, bool)>,
    last_s: Option<SMatrix<f64, NX, NX>>,
    lq: ocs_core::LqPoint<NX, NU>,
    proj: Box<ocs_core::slq::riccati::ProjectedLq<NX, NU>>,
    lqr_failures: u64,
    /// The LQR laws of the modes past `t_f`, computed with the terminal value.
    laws: Vec<LqrLaw<NX, NU>>,
}

/// The infinite-horizon LQR law of one mode, `u = u_op + L (x − x_f)`: the gain of the
/// projected CARE (the mode's state-input equalities projected out, [`ocs_core::lqr`]).
#[derive(Clone, Debug, PartialEq)]
pub struct LqrLaw<const NX: usize, const NU: usize> {
    /// The mode.
    pub mode: Mode,
    /// `L`.
    pub gain: SMatrix<f64, NU, NX>,
    /// The feedforward `u_op − L x_f` (`u_op` the mode's operating input).
    pub feedforward: SVector<f64, NU>,
    /// `x_f`, the state the LQR was linearised at: the previous plan's final state (the
    /// measurement on the first call).
    pub state: SVector<f64, NX>,
}

impl<Sys, const NX: usize, const NU: usize> Mpc<Sys, NX, NU>
where
    Sys: GaitedSystem<NX, NU>,
{
    /// An MPC for `system` with validated settings (the solver's pools are created here).
    pub fn new(system: Sys, settings: MpcSettings) -> Result<Self, MpcError> {
        settings.validate()?;
        let solver_error = |source| MpcError::Solver { t: 0.0, source };
        let solver = Slq::new(settings.solver_settings(true)).map_err(solver_error)?;
        let tf = system.horizon_end(0.0, settings.modes_ahead + 1);
        let schedule = system
            .mode_schedule(0.0, tf)
            .map_err(|source| MpcError::Horizon { t: 0.0, source })?;
        let lq = system.create_lq_point();
        let problem = Problem::new(system, schedule, tf)?;
        Ok(Self {
            settings,
            solver,
            warm_settings: false,
            problem,
            last: None,
            pool: Vec::with_capacity(PLAN_POOL),
            evict: 0,
            schedule: ModeSchedule::single(),
            tail_schedule: ModeSchedule::single(),
            solved: Policy::default(),
            warm: Policy::default(),
            care: None,
            terminal_for: None,
            last_s: None,
            lq,
            proj: Box::default(),
            lqr_failures: 0,
            laws: Vec::new(),
            calls: 0,
        })
    }

    /// The settings.
    pub fn settings(&self) -> &MpcSettings {
        &self.settings
    }

    /// Replaces the settings between calls, validated first, without rebuilding the solver
    /// (its pool is rebuilt only if `threads` changes) or losing the last plan. A change of
    /// `modes_ahead` takes effect at the next call; one of `terminal` at the next appended mode.
    pub fn update_settings(&mut self, settings: MpcSettings) -> Result<(), MpcError> {
        settings.validate()?;
        self.solver
            .update_settings(settings.solver_settings(!self.warm_settings))
            .map_err(|source| MpcError::Solver {
                t: f64::NAN,
                source,
            })?;
        self.settings = settings;
        Ok(())
    }

    /// The model (e.g. to read its goal).
    pub fn system(&self) -> &Sys {
        &self.problem.system
    }

    /// The model, to change between calls (goal, gait schedule).
    pub fn system_mut(&mut self) -> &mut Sys {
        &mut self.problem.system
    }

    /// The last valid plan.
    pub fn last_plan(&self) -> Option<&Arc<Plan<NX, NU>>> {
        self.last.as_ref()
    }

    /// Horizons whose LQR terminal value could not be computed (the model's terminal cost
    /// was used alone).
    pub fn lqr_failures(&self) -> u64 {
        self.lqr_failures
    }

    /// The LQR terminal value for the horizon ending at `tf`: the mode after `tf`, linearised
    /// at `x_f` with its operating input (Algorithm 2, lines 9–11). `None` when the CARE has
    /// no stabilising solution (counted, logged).
    fn lqr_terminal(
        &mut self,
        tf: f64,
        x_f: &SVector<f64, NX>,
    ) -> Option<ocs_core::FinalValue<NX>> {
        let mode = self.problem.system.mode_after(tf);
        let nominal = self.problem.system.goal_state().unwrap_or(*x_f);
        let warm = self.last_s;
        self.laws.clear();
        let value = match self.care_at(mode, tf, x_f, warm.as_ref()) {
            Ok(sol) => {
                self.last_s = Some(sol.s);
                self.push_law(mode, tf, sol.gain, x_f);
                Some(ocs_core::FinalValue::quadratic(nominal, sol.s))
            }
            Err(e) => {
                self.lqr_failures += 1;
                eprintln!(
                    "LQR terminal value at t_f = {tf:.3} (mode {mode:?}): {e}; the model's terminal cost alone"
                );
                return None;
            }
        };
        // The laws of the further modes of the tail (the trot's other diagonal), each
        // linearised at the same x_f with its own operating input. A mode without one ends
        // the tail there.
        let end = tf + self.settings.terminal.tail_s;
        self.problem
            .system
            .mode_schedule_into(tf, end, &mut self.tail_schedule)
            .ok()?;
        // By index: `care_at` borrows the MPC mutably (a handful of modes).
        for k in 0.. {
            let Some((_, m, a, _)) = self.tail_schedule.intervals(tf, end).nth(k) else {
                break;
            };
            if self.laws.iter().any(|l| l.mode == m) {
                continue;
            }
            match self.care_at(m, a, x_f, None) {
                Ok(sol) => self.push_law(m, a, sol.gain, x_f),
                Err(_) => break,
            }
        }
        value
    }

    fn push_law(
        &mut self,
        mode: Mode,
        t: f64,
        gain: SMatrix<f64, NU, NX>,
        x_ref: &SVector<f64, NX>,
    ) {
        let u_op = self.problem.system.operating_input(t, mode);
        self.laws.push(LqrLaw {
            mode,
            gain,
            feedforward: u_op - gain * x_ref,
            state: *x_ref,
        });
    }

    /// The projected CARE of `mode` linearised at `x_f` with its operating input.
    fn care_at(
        &mut self,
        mode: Mode,
        t: f64,
        x_f: &SVector<f64, NX>,
        warm: Option<&SMatrix<f64, NX, NX>>,
    ) -> Result<ocs_core::CareSolution<NX, NU>, LqrFailure> {
        let ts = &self.settings.terminal;
        let sys = &self.problem.system;
        let u = sys.operating_input(t, mode);
        sys.lq_model(mode, t, x_f, &u, &mut self.lq)
            .map_err(|_| LqrFailure::Model)?;
        self.lq.cost.dxx *= ts.state_weight_scale;
        self.lq.cost.duu *= ts.input_weight_scale;
        self.lq.cost.dxu *= (ts.state_weight_scale * ts.input_weight_scale).sqrt();
        self.proj
            .project(&self.lq, 0.0)
            .map_err(|_| LqrFailure::Projection)?;
        if self.care.is_none() {
            let cs = ocs_core::CareSettings {
                discount: ts.discount,
                ..ocs_core::CareSettings::default()
            };
            self.care = ocs_core::CareSolver::new(cs).ok();
        }
        let care = self.care.as_mut().ok_or(LqrFailure::Settings)?;
        care.solve_projected(&self.proj, warm)
            .map_err(LqrFailure::Care)
    }

    /// The LQR laws past the current horizon's end, in the order of the modes after it.
    pub fn lqr_laws(&self) -> &[LqrLaw<NX, NU>] {
        &self.laws
    }

    /// Calls so far (failed ones included).
    pub fn calls(&self) -> u64 {
        self.calls
    }

    /// The final time of the horizon for a measurement at `t`.
    pub fn horizon_end(&self, t: f64) -> f64 {
        self.problem
            .system
            .horizon_end(t, self.settings.modes_ahead + 1)
    }

    /// One MPC call from the measurement `(t, x₀)` (see the [module docs](self)). On error
    /// the last valid plan is kept and returned by [`last_plan`](Self::last_plan).
    pub fn advance(
        &mut self,
        t: f64,
        x0: &SVector<f64, NX>,
    ) -> Result<Arc<Plan<NX, NU>>, MpcError> {
        let call = self.calls;
        self.calls += 1;
        if !(t.is_finite() && x0.iter().all(|v| v.is_finite())) {
            return Err(MpcError::NonFiniteMeasurement { t });
        }
        let clock = Instant::now();
        let tf = self.horizon_end(t);
        self.problem
            .system
            .mode_schedule_into(t, tf, &mut self.schedule)
            .map_err(|source| MpcError::Horizon { t, source })?;
        self.problem.set_horizon_from(&self.schedule, tf)?;
        // The first call (or the first after `reset`) iterates more, from the operating point;
        // the settings change in place, without rebuilding the solver or its pool.
        let warm = self.last.is_some();
        if warm != self.warm_settings {
            self.solver
                .update_settings(self.settings.solver_settings(!warm))
                .map_err(|source| MpcError::Solver { t, source })?;
            self.warm_settings = warm;
        }
        // The terminal value, once per horizon end (when a mode is appended).
        let due = self
            .terminal_for
            .is_none_or(|(done, _)| (done - tf).abs() > 1e-9);
        if self.settings.terminal.lqr && due {
            let x_f = self
                .last
                .as_ref()
                .and_then(|p| p.trajectory.states.last().copied())
                .unwrap_or(*x0);
            let v = self.lqr_terminal(tf, &x_f);
            let set = v.is_some();
            self.solver
                .set_final_value(v)
                .map_err(|source| MpcError::Solver { t, source })?;
            self.terminal_for = Some((tf, set));
        }
        let lqr_terminal =
            self.settings.terminal.lqr && self.terminal_for.is_some_and(|(_, set)| set);
        let sys = &self.problem.system;
        let result = match &self.last {
            Some(prev) => {
                if !warm_start_policy(prev, &self.problem, &mut self.solved, &mut self.warm) {
                    return Err(MpcError::NonFinitePlan { t });
                }
                self.solver
                    .solve_from(&self.problem, t, x0, Start::Policy(&self.warm))
            }
            None => {
                let op = |t: f64, mode: Mode| sys.operating_input(t, mode);
                self.solver
                    .solve_from(&self.problem, t, x0, Start::Operating(&op))
            }
        };
        let sol = result.map_err(|source| MpcError::Solver { t, source })?;
        let last_it = sol.iterations.last().copied().unwrap_or_default();
        // The plan is written into a pooled one nobody else holds; `last` is never that one
        // (the pool and `last` both hold it), so a failure below leaves the last plan intact.
        let slot = free_plan(&mut self.pool, &mut self.evict);
        let plan = Arc::get_mut(&mut self.pool[slot])
            .unwrap_or_else(|| unreachable!("free_plan returns a plan held only by the pool"));
        plan.trajectory.assign(&sol.trajectory);
        plan.call = call;
        plan.t0 = t;
        plan.tf = tf;
        plan.status = sol.status;
        plan.cost = sol.cost;
        plan.ise_state_input = sol.ise_state_input;
        plan.iterations = sol.iterations.len();
        plan.alpha = last_it.alpha;
        plan.grid_points = last_it.grid_points;
        plan.line_search_rollouts = sol.iterations.iter().map(|i| i.line_search_rollouts).sum();
        plan.partitioned = last_it.partitioned;
        plan.fallbacks = last_it.fallbacks;
        plan.lqr_terminal = lqr_terminal;
        plan.phase_ms = PhaseMs::of(&sol.iterations);
        // The policy last: handed over without a copy, it ends the borrow of the solution.
        self.solver.take_policy(&mut plan.policy);
        plan.policy_end = if lqr_terminal {
            let end = tf + self.settings.terminal.tail_s;
            append_lqr_tail(
                &mut plan.policy,
                &self.laws,
                &self.problem.system,
                tf,
                end,
                &mut self.tail_schedule,
            )
            .ok_or(MpcError::NonFinitePlan { t })?
        } else {
            tf
        };
        plan.solve_ms = clock.elapsed().as_secs_f64() * 1e3;
        if !plan.is_finite() {
            return Err(MpcError::NonFinitePlan { t });
        }
        if let Some(d) = self.settings.deadline_s {
            if plan.solve_ms > d * 1e3 {
                return Err(MpcError::DeadlineMissed {
                    t,
                    elapsed_ms: plan.solve_ms,
                    deadline_ms: d * 1e3,
                });
            }
        }
        let plan = Arc::clone(&self.pool[slot]);
        self.last = Some(Arc::clone(&plan));
        Ok(plan)
    }
}

/// Plans the MPC pools: enough for the closed loop's holders (the MPC's last plan, the
/// buffer, the controller, a plan in flight) with room to spare.
const PLAN_POOL: usize = 8;

/// A pool slot whose plan nobody else holds, adding a plan while the pool is short. When every
/// pooled plan is held elsewhere (a caller keeping every plan, e.g. a run's log), a slot is
/// given a new plan and its old one is left to its holders.
fn free_plan<const NX: usize, const NU: usize>(
    pool: &mut Vec<Arc<Plan<NX, NU>>>,
    evict: &mut usize,
) -> usize {
    if let Some(i) = pool.iter_mut().position(|p| Arc::get_mut(p).is_some()) {
        return i;
    }
    let fresh = Arc::new(Plan::default());
    if pool.len() < PLAN_POOL {
        pool.push(fresh);
        return pool.len() - 1;
    }
    let i = *evict % pool.len();
    *evict = i + 1;
    pool[i] = fresh;
    i
}

/// `policy` followed by the LQR laws of the modes of `sys`'s schedule on
/// `[tf, end]` (each mode interval a constant law, a repeated grid time at every switch), up
/// to the first mode without a law; and where its grid ends. `None` if a law is not finite.
pub fn with_lqr_tail<Sys, const NX: usize, const NU: usize>(
    policy: &Policy<NX, NU>,
    laws: &[LqrLaw<NX, NU>],
    sys: &Sys,
    tf: f64,
    end: f64,
) -> Option<(Policy<NX, NU>, f64)>
where
    Sys: GaitedSystem<NX, NU>,
{
    let mut p = policy.clone();
    let reached = append_lqr_tail(&mut p, laws, sys, tf, end, &mut ModeSchedule::single())?;
    Some((p, reached))
}

/// [`with_lqr_tail`] in place: appends the tail to `policy` (the tail's schedule built in
/// `schedule`'s storage) and returns where the grid ends. On `None` `policy` holds part of
/// the tail.
fn append_lqr_tail<Sys, const NX: usize, const NU: usize>(
    policy: &mut Policy<NX, NU>,
    laws: &[LqrLaw<NX, NU>],
    sys: &Sys,
    tf: f64,
    end: f64,
    schedule: &mut ModeSchedule,
) -> Option<f64>
where
    Sys: GaitedSystem<NX, NU>,
{
    let last = policy.times().last().copied()?;
    if end <= last || laws.is_empty() {
        return Some(last);
    }
    sys.mode_schedule_into(tf, end, schedule).ok()?;
    let mut reached = last;
    for (_, mode, a, b) in schedule.intervals(last, end) {
        let Some(law) = laws.iter().find(|l| l.mode == mode) else {
            break;
        };
        for t in [a, b] {
            policy.try_push(t, law.feedforward, law.gain, mode).ok()?;
        }
        reached = b;
    }
    Some(reached)
}

/// How many of `policy`'s first grid points lie on `[.., tf]` (at a repeated time `tf`, its
/// left point only), at least one.
fn points_until<const NX: usize, const NU: usize>(policy: &Policy<NX, NU>, tf: f64) -> usize {
    let times = policy.times();
    let mut n = times.partition_point(|&t| t < tf);
    if n < times.len() && times[n] == tf {
        n += 1;
    }
    n.max(1)
}

/// The part of `policy` on `[.., tf]` (at a repeated time `tf`, its left point only).
#[cfg(test)]
fn policy_until<const NX: usize, const NU: usize>(
    policy: &Policy<NX, NU>,
    tf: f64,
) -> Option<Policy<NX, NU>> {
    let mut p = Policy::default();
    p.assign_prefix(policy, points_until(policy, tf));
    (!p.is_empty()).then_some(p)
}

/// The warm start from the previous plan into `warm`: its solved part (the LQR tail cut off
/// at its `t_f`, in `solved`) extended by [`extend_policy`]'s periodic copy (the module docs
/// say why not the tail). Both reuse their storage. False only for an empty previous policy.
fn warm_start_policy<Sys, const NX: usize, const NU: usize>(
    prev: &Plan<NX, NU>,
    problem: &Problem<Sys>,
    solved: &mut Policy<NX, NU>,
    warm: &mut Policy<NX, NU>,
) -> bool
where
    Sys: GaitedSystem<NX, NU>,
{
    if prev.policy.is_empty() {
        return false;
    }
    let n = points_until(&prev.policy, prev.tf);
    // Between the calls that append a mode the solved part covers the new horizon: copied
    // once, straight into `warm`.
    if prev.policy.times()[n.min(prev.policy.len()) - 1] >= problem.final_time() - 1e-12 {
        warm.assign_prefix(&prev.policy, n);
        return true;
    }
    solved.assign_prefix(&prev.policy, n);
    extend_policy_into(solved, &prev.trajectory, problem, warm)
}

/// The warm-start policy for `problem`'s horizon: `prev` where it is defined, and past its end
/// each further mode of the schedule
/// - copied from one gait period `T` earlier when `prev` covers that interval in the same mode
///   (a periodic warm start: the trot's next LF-RH phase starts from the last one's policy),
///   with its reference moved to the state the plan `traj` had moved to
///   ([`GaitedSystem::periodic_offset`]: `u = ū + K (x − x̄ − Δ)`);
/// - otherwise the mode's operating input, held, without feedback.
///
/// A repeated grid time at the old end makes the switch exact (the policy's right side holds
/// there). `None` only if `prev` is invalid (it cannot be, coming from the solver).
pub fn extend_policy<Sys, const NX: usize, const NU: usize>(
    prev: &Policy<NX, NU>,
    traj: &Trajectory<NX, NU>,
    problem: &Problem<Sys>,
) -> Option<Policy<NX, NU>>
where
    Sys: GaitedSystem<NX, NU>,
{
    let mut out = Policy::default();
    extend_policy_into(prev, traj, problem, &mut out).then_some(out)
}

/// [`extend_policy`] written into `out`, reusing its storage; false where that gives `None`.
fn extend_policy_into<Sys, const NX: usize, const NU: usize>(
    prev: &Policy<NX, NU>,
    traj: &Trajectory<NX, NU>,
    problem: &Problem<Sys>,
    out: &mut Policy<NX, NU>,
) -> bool
where
    Sys: GaitedSystem<NX, NU>,
{
    let tf = problem.final_time();
    let (Some(&begin), Some(&end)) = (prev.times().first(), prev.times().last()) else {
        return false;
    };
    out.assign(prev);
    if end >= tf - 1e-12 {
        return true;
    }
    let sys = &problem.system;
    for (_, mode, a, b) in problem.schedule().intervals(end, tf) {
        let eps = 1e-9 * (1.0 + a.abs());
        let periodic = sys.gait_period(a).filter(|&p| {
            a - p >= begin - eps
                && b - p <= end + eps
                && prev.mode_at(a - p + eps, false) == mode
                && prev.mode_at(b - p - eps, true) == mode
        });
        let ok = match periodic {
            Some(p) => {
                let shift = if traj.is_empty() {
                    SVector::zeros()
                } else {
                    sys.periodic_offset(&traj.state_at(end), &traj.state_at(end - p))
                };
                // `u(t, x) = u_prev(t − p, x − Δ)`: the same reference, moved by Δ.
                let mut push = |t: f64, left: bool| {
                    let k = prev.gain_at(t - p, left);
                    let (u, x) = prev.reference_at(t - p, left);
                    out.try_push_around(t, u, x + shift, k, mode).is_ok()
                };
                let mut ok = push(a, false);
                for &t in prev.times() {
                    if ok && t > a - p + eps && t < b - p - eps {
                        ok = push(t + p, false);
                    }
                }
                ok && push(b, true)
            }
            None => {
                let u = sys.operating_input(a, mode);
                [a, b]
                    .into_iter()
                    .all(|t| out.try_push(t, u, SMatrix::zeros(), mode).is_ok())
            }
        };
        if !ok {
            return false;
        }
    }
    true
}

/// Lines 16–17 of Algorithm 2 on their own: the policy with the gains of `policy` reset
/// around the rollout `traj` of it from a new initial state. Along `traj` it reproduces the
/// rollout's inputs; off it, `u = ū + K (x − x̄)` around the rollout.
///
/// The old policy's knots inside a rollout segment are kept too, and every point keeps the
/// old law's reference and gain plus the residual `r = ū − u_old(x̄)` interpolated along the
/// segment (zero when `traj` is a rollout of `policy`): on the union of both grids the old
/// `ū`, `x̄` and `K` are linear between points, so the law stays exact between the rollout's
/// knots. Re-sampling on the rollout's grid alone interpolated across the kinks at the old
/// knots: measured on the HyQ MPC's plan with a grid 0.1 ms off the rollout's 1 ms one,
/// 7.7e-3 off the rollout's input at the half steps (`tests/mpc_warm_start.rs`).
pub fn feedback_corrected<const NX: usize, const NU: usize>(
    policy: &Policy<NX, NU>,
    traj: &Trajectory<NX, NU>,
) -> Result<Policy<NX, NU>, ocs_core::PolicyError> {
    let n = traj.len();
    let (mut times, mut inputs, mut states, mut gains, mut modes) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    // At a repeated time (a switch) the first point is the left limit.
    let left = |k: usize| k + 1 < n && traj.times[k + 1] == traj.times[k];
    let residual =
        |k: usize| traj.inputs[k] - policy.input(traj.times[k], &traj.states[k], left(k));
    // Each point keeps the old law's reference and gain and adds the residual: on the union
    // of both grids the old `ū`, `x̄` and `K` are linear between points, so the new law is
    // the old one plus the residual interpolated along the rollout.
    let mut push = |t: f64, lim: bool, r: SVector<f64, NU>, mode: Mode| {
        let (u, x) = policy.reference_at(t, lim);
        times.push(t);
        inputs.push(u + r);
        states.push(x);
        gains.push(policy.gain_at(t, lim));
        modes.push(mode);
    };
    let knots = policy.times();
    for k in 0..n {
        let t = traj.times[k];
        push(t, left(k), residual(k), traj.modes[k]);
        if k + 1 == n || traj.times[k + 1] <= t {
            continue;
        }
        let (t1, r0, r1) = (traj.times[k + 1], residual(k), residual(k + 1));
        let first = knots.partition_point(|&s| s <= t);
        for j in first..knots.len() {
            let tp = knots[j];
            if tp >= t1 {
                break;
            }
            // A switch of the old policy inside the segment: its left limit, then its right.
            let lim = j + 1 < knots.len() && knots[j + 1] == tp;
            push(
                tp,
                lim,
                r0 + (r1 - r0) * ((tp - t) / (t1 - t)),
                traj.modes[k],
            );
        }
    }
    Policy::with_reference(times, inputs, states, gains, modes)?
        .with_projection(policy.projection())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ocs_models::legged::Hyq;

    #[test]
    fn a_plan_is_finite_only_with_a_policy_and_finite_data() {
        let mut plan = Plan::<2, 1>::default();
        assert!(!plan.is_finite(), "no policy");
        for t in [0.0, 0.5] {
            plan.policy
                .try_push_around(
                    t,
                    SVector::from([1.0]),
                    SVector::from([0.1, t]),
                    nalgebra::SMatrix::from([[-2.0], [-0.5]]),
                    ocs_core::Mode(0),
                )
                .unwrap();
            plan.trajectory.states.push(SVector::from([0.1, t]));
        }
        assert!(plan.is_finite());
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            plan.trajectory.states[1][1] = bad;
            assert!(!plan.is_finite(), "{bad}");
        }
    }

    /// The default HyQ under a one-thread MPC whose first call runs `initial_iterations`, and
    /// its standing state.
    fn hyq_mpc(initial_iterations: usize) -> (Mpc<Hyq, 24, 24>, SVector<f64, 24>) {
        let hyq = Hyq::default();
        let x0 = hyq.standing_state();
        let settings = MpcSettings {
            threads: 1,
            initial_iterations,
            ..MpcSettings::default()
        };
        (Mpc::new(hyq, settings).unwrap(), x0)
    }

    #[test]
    fn the_horizon_ends_n_whole_modes_after_the_current_one() {
        // Trot from t = 0, 0.4 s phases, n = 2: t_f = t_{i+3}.
        let mpc = Mpc::new(Hyq::default(), MpcSettings::default()).unwrap();
        for (t, tf) in [
            (0.0, 1.2),
            (0.1, 1.2),
            (0.399, 1.2),
            (0.4, 1.6),
            (0.41, 1.6),
            (1.0, 2.0),
        ] {
            assert!(
                (mpc.horizon_end(t) - tf).abs() < 1e-9,
                "t {t}: {}",
                mpc.horizon_end(t)
            );
            let s = mpc.system().mode_schedule(t, tf).unwrap();
            assert_eq!(
                s.modes().len(),
                3,
                "t {t}: the current mode and two complete ones"
            );
        }
        let three = Mpc::new(
            Hyq::default(),
            MpcSettings {
                modes_ahead: 3,
                ..MpcSettings::default()
            },
        )
        .unwrap();
        assert!((three.horizon_end(0.5) - 2.0).abs() < 1e-9);
    }

    #[test]
    fn the_corrected_policy_keeps_the_old_knots_between_the_rollouts() {
        // A scalar law with kinks at 0.35 (and a switch at 0.6) between the rollout's knots
        // 0, 0.5, 1: re-sampled on those alone, it would miss both.
        let m = Mode::default();
        let k = |v: f64| SMatrix::<f64, 1, 1>::new(v);
        let u = |v: f64| SVector::<f64, 1>::new(v);
        let times = vec![0.0, 0.35, 0.6, 0.6, 1.0];
        let ff = vec![u(0.0), u(1.0), u(0.5), u(-0.5), u(0.0)];
        let gains = vec![k(0.0), k(-2.0), k(-1.0), k(-3.0), k(0.0)];
        let old = Policy::new(times, ff, gains, vec![m; 5]).unwrap();
        let x = |t: f64| SVector::<f64, 1>::new(1.0 + t * t);
        let mut traj = Trajectory::<1, 1>::default();
        for t in [0.0, 0.5, 1.0] {
            traj.times.push(t);
            traj.states.push(x(t));
            traj.inputs.push(old.input(t, &x(t), false));
            traj.modes.push(m);
            traj.mode_ends.push(false);
        }
        let new = feedback_corrected(&old, &traj).unwrap();
        for t in [0.1, 0.35, 0.5, 0.55, 0.6, 0.8] {
            for left in [false, true] {
                let (a, b) = (new.input(t, &x(t), left), old.input(t, &x(t), left));
                assert!((a - b).amax() < 1e-14, "t {t} left {left}: {a} vs {b}");
            }
        }
        // Inputs off the law (a projection, say): the rollout's knots still get ū − K x̄,
        // and the residual is interpolated between them.
        traj.inputs[1] += u(0.2);
        let new = feedback_corrected(&old, &traj).unwrap();
        for j in 0..3 {
            let t = traj.times[j];
            let want = traj.inputs[j] - old.gain_at(t, false) * traj.states[j];
            assert!((new.feedforward_at(t, false) - want).amax() < 1e-14);
        }
        let r = 0.2 * (0.35 / 0.5);
        let dff = new.feedforward_at(0.35, false) - old.feedforward_at(0.35, false);
        assert!((dff[0] - r).abs() < 1e-14, "{} vs {r}", dff[0]);
    }

    #[test]
    fn past_t_f_the_plan_is_each_modes_lqr_law() {
        let (mut mpc, x0) = hyq_mpc(2);
        let hyq = mpc.system().clone();
        let plan = mpc.advance(0.0, &x0).unwrap();
        assert!(plan.lqr_terminal);
        assert!((plan.tf - 1.2).abs() < 1e-9);
        // Two laws (the trot's two diagonals) for the default 2 s tail.
        let laws = mpc.lqr_laws().to_vec();
        assert_eq!(laws.len(), 2);
        assert!((plan.policy_end - 3.2).abs() < 1e-9, "{}", plan.policy_end);
        let mut x = x0;
        x[2] += 0.02;
        x[5] -= 0.01;
        x[13] += 0.05;
        for t in [1.25, 1.7, 2.1, 3.0] {
            let mode = hyq.gait_schedule().mode_at(t);
            let law = laws.iter().find(|l| l.mode == mode).unwrap();
            assert_eq!(plan.policy.mode_at(t, false), mode, "t {t}");
            let u = plan.policy.input(t, &x, false);
            let expected = law.feedforward + law.gain * x;
            assert!((u - expected).amax() < 1e-9, "t {t}");
            // At x_f (here the measurement) the law is the mode's operating input, and it
            // feeds back: a roll error changes the input.
            assert_eq!(law.state, x0);
            let at_ref = law.feedforward + law.gain * law.state;
            assert!((at_ref - hyq.gravity_compensating_input(mode)).amax() < 1e-9);
            assert!((law.gain * (x - law.state)).amax() > 1e-3);
        }
        // Up to t_f the solver's policy is unchanged by the tail.
        let solved = policy_until(&plan.policy, plan.tf).unwrap();
        assert_eq!(solved.times().last().copied(), Some(plan.tf));
        for t in [0.1, 0.5, 1.19] {
            assert_eq!(solved.input(t, &x, false), plan.policy.input(t, &x, false));
        }
        // Without the LQR terminal value there is no tail.
        let mut off = MpcSettings {
            threads: 1,
            initial_iterations: 1,
            ..MpcSettings::default()
        };
        off.terminal.lqr = false;
        let plan = Mpc::new(hyq, off).unwrap().advance(0.0, &x0).unwrap();
        assert_eq!(plan.policy_end, plan.tf);
    }

    #[test]
    fn a_missed_deadline_and_a_bad_measurement_leave_the_last_plan() {
        let (mut mpc, x0) = hyq_mpc(2);
        let plan = mpc.advance(0.0, &x0).unwrap();
        let mut bad = x0;
        bad[4] = f64::NAN;
        assert!(matches!(
            mpc.advance(0.01, &bad),
            Err(MpcError::NonFiniteMeasurement { .. })
        ));
        assert!(matches!(
            mpc.advance(f64::INFINITY, &x0),
            Err(MpcError::NonFiniteMeasurement { .. })
        ));
        // A budget no solve can meet: the solver stops at its time limit and the call is
        // discarded as late.
        let mut late = mpc.settings().clone();
        late.deadline_s = Some(1e-9);
        mpc.update_settings(late).unwrap();
        assert!(mpc
            .update_settings(MpcSettings {
                modes_ahead: 0,
                ..MpcSettings::default()
            })
            .is_err());
        let e = mpc.advance(0.02, &x0).unwrap_err();
        assert_eq!(e.kind(), "deadline_missed", "{e}");
        assert!(Arc::ptr_eq(mpc.last_plan().unwrap(), &plan));
        assert_eq!(mpc.calls(), 4);
    }

    #[test]
    fn a_plan_is_refilled_only_once_nobody_else_holds_it() {
        let (mut mpc, x0) = hyq_mpc(1);
        let first = mpc.advance(0.0, &x0).unwrap();
        let first_ptr = Arc::as_ptr(&first);
        drop(first);
        // The first plan is the MPC's last (the warm start reads it): not refilled.
        let second = mpc.advance(0.02, &x0).unwrap();
        assert_ne!(Arc::as_ptr(&second), first_ptr);
        // Released by everyone now: refilled. The second, held here, is left alone.
        let third = mpc.advance(0.04, &x0).unwrap();
        assert_eq!(Arc::as_ptr(&third), first_ptr);
        assert_eq!((second.call, third.call), (1, 2));
        assert!(second.t0 == 0.02 && third.t0 == 0.04);
        // A caller keeping every plan gets a new one each call, the pool bounded.
        let mut kept = vec![second, third];
        for k in 3..(3 + PLAN_POOL as u64 + 2) {
            let p = mpc.advance(0.02 * k as f64, &x0).unwrap();
            assert!(kept.iter().all(|q| !Arc::ptr_eq(q, &p)));
            kept.push(p);
        }
        assert!(kept.iter().enumerate().all(|(i, p)| p.call == i as u64 + 1));
        assert_eq!(mpc.pool.len(), PLAN_POOL);
    }

    #[test]
    fn the_warm_start_copies_the_policy_one_gait_period_back() {
        let hyq = Hyq::default();
        let mut problem = hyq.problem(0.0, 1.2).unwrap();
        // A policy on [0, 1.2] (modes 9, 6, 9) whose feedforward is its own time stamp.
        let schedule = problem.schedule().clone();
        let times: Vec<f64> = (0..=12).map(|k| k as f64 * 0.1).collect();
        let ff: Vec<SVector<f64, 24>> = times.iter().map(|&t| SVector::from_element(t)).collect();
        let gains = vec![SMatrix::<f64, 24, 24>::identity(); times.len()];
        let modes: Vec<Mode> = times.iter().map(|&t| schedule.mode_at(t)).collect();
        let prev = Policy::new(times, ff, gains, modes).unwrap();
        let schedule = hyq.mode_schedule(0.5, 1.6).unwrap();
        problem.set_horizon(schedule, 1.6).unwrap();
        let ext = extend_policy(&prev, &Trajectory::default(), &problem).unwrap();
        assert_eq!(ext.times().last().copied(), Some(1.6));
        // Past the old end, the policy of 0.8 s earlier (same mode).
        for t in [1.25, 1.4, 1.55] {
            let u = ext.feedforward_at(t, false);
            assert!((u[0] - (t - 0.8)).abs() < 1e-9, "t {t}: {}", u[0]);
            assert_eq!(ext.mode_at(t, false), prev.mode_at(t - 0.8, false));
            assert_eq!(ext.gain_at(t, false), SMatrix::<f64, 24, 24>::identity());
        }
        // Before it, unchanged.
        assert_eq!(
            ext.feedforward_at(0.75, false),
            prev.feedforward_at(0.75, false)
        );
        // Without a period to copy from (policy too short), the operating input, no feedback.
        let short = Policy::constant(1.0, 1.2, SVector::zeros());
        let ext = extend_policy(&short, &Trajectory::default(), &problem).unwrap();
        let u = ext.feedforward_at(1.4, false);
        assert_eq!(
            u,
            hyq.gravity_compensating_input(hyq.gait_schedule().mode_at(1.4))
        );
        assert_eq!(ext.gain_at(1.4, false), SMatrix::<f64, 24, 24>::zeros());
    }
}
