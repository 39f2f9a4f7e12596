//! MPC settings: one plain struct, loadable from TOML together with the model and the gait.

use ocs_core::slq::BackwardForm;
use ocs_core::slq::SettingsError;
use ocs_core::{BackwardPass, SlqSettings, StepControl};
use ocs_models::legged::{Gait, HyqError, HyqSettings};
use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

/// Which backward pass the MPC's solver runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SolverKind {
    /// Sequential backward pass (SLQ).
    #[default]
    Slq,
    /// Partitioned backward pass (FastSLQ), one partition per mode.
    FastSlq,
}

/// The terminal value of the horizon (Algorithm 2, lines 9–11).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TerminalSettings {
    /// Add the infinite-horizon LQR value `½ (x − x_d)ᵀ S (x − x_d)` of the mode after `t_f`
    /// (the model linearised at the previous plan's final state, the mode's state-input
    /// equalities projected out, `ocs_core::lqr`) to the model's terminal cost. Default true.
    pub lqr: bool,
    /// Scale of the model's running state weight `Q` in the LQR's cost. Default 1.
    pub state_weight_scale: f64,
    /// Scale of the model's running input weight `R` in the LQR's cost. Default 1.
    pub input_weight_scale: f64,
    /// Discount rate `ε` \[1/s\] of the LQR, for the marginal modes a legged robot's stance
    /// leaves uncontrollable (`ocs_core::lqr` docs). Default 0.1.
    pub discount: f64,
    /// How long past `t_f` the plan's policy continues with the LQR laws of the following
    /// modes (Algorithm 2, line 10), so that the controller has a stabilising law when the
    /// plan runs out (failed or late MPC calls) \[s\]. Longer covers longer outages; the law
    /// is linearised at `t_f` and does not step. In `[0, 10]`. Default 2.
    pub tail_s: f64,
}

impl Default for TerminalSettings {
    fn default() -> Self {
        Self {
            lqr: true,
            state_weight_scale: 1.0,
            input_weight_scale: 1.0,
            discount: 0.1,
            tail_s: 2.0,
        }
    }
}

/// Largest [`MpcSettings::modes_ahead`].
pub const MAX_MODES_AHEAD: usize = 8;
/// Largest [`MpcSettings::delay_s`] \[s\].
pub const MAX_DELAY_S: f64 = 0.5;

/// Settings of the MPC (Algorithm 2) and of the closed loop around it.
///
/// Settings the MPC keeps fixed between calls, by design: the solver's state-only penalty ρ
/// (each call runs `iterations_per_call` iterations from `slq.state_penalty`, so with one
/// iteration ρ never grows; HyQ has no state-only constraints) and the inequality method and
/// its barrier parameters (`slq.inequality`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MpcSettings {
    /// Complete modes in the horizon after the current one, `n`: the final time is the
    /// `(n + 1)`-th switching time from now, so the horizon spans between `nΔt` and
    /// `(n + 1)Δt`. At most [`MAX_MODES_AHEAD`]. Default 2 (0.8–1.2 s for the 0.4 s trot).
    pub modes_ahead: usize,
    /// SLQ iterations per MPC call (real-time iteration: 1). Default 1.
    pub iterations_per_call: usize,
    /// Iterations of the first call, which starts from the operating point (each mode's
    /// gravity-compensating input) instead of a previous policy. Default 10.
    pub initial_iterations: usize,
    /// Solver: SLQ or FastSLQ. Default SLQ.
    pub solver: SolverKind,
    /// Solver threads (0 = all cores). Default 1.
    pub threads: usize,
    /// Simulated clock: MPC calls per second of simulated time, at most the plant rate
    /// `1 / sim_dt`. Default 60 (the paper's rate with four threads).
    pub mpc_rate_hz: f64,
    /// Simulated clock: the modelled computation delay, from the measurement to the moment the
    /// controller may use the policy computed from it \[s\], at most [`MAX_DELAY_S`]. Default
    /// 0.015 (one call at 60 Hz takes about this long).
    pub delay_s: f64,
    /// Controller rate: how often `u = u_ff(t) + K(t) x` is re-evaluated (the plant holds the
    /// input in between) \[Hz\]. Default 1000; the paper's tracking runs at 250.
    pub control_rate_hz: f64,
    /// Plant integration step \[s\], in `(0, 0.01]`. Default 0.001 (1 kHz).
    pub sim_dt: f64,
    /// Wall-time budget of one call \[s\]: the solver's `time_limit` (it ends the solve with
    /// `Status::MaxTime` when an iteration would not fit), and a call that still takes longer
    /// is discarded (a deadline miss; the last valid policy stays). `None`: no deadline.
    /// Default `None` (a simulated run must not depend on the machine's speed).
    pub deadline_s: Option<f64>,
    /// Largest forward-pass step of the MPC's solver \[s\]: with the forward tolerances
    /// below it sets the time grid, and every phase of an iteration costs about its number of
    /// points. Overrides `slq.forward.max_step`. Default 0.03, with the tolerances 1e-5 /
    /// 1e-3 (the offline solver's defaults: 0.01 and 1e-7 / 1e-5), for the line search's
    /// [`line_search_merit_slack`](Self::line_search_merit_slack) of 0.02 (without it a grid
    /// this coarse fails: the policy is linear between grid points and the contact
    /// constraints hold at the points only, so the merit's constraint term moves between
    /// rollouts by more than a call gains, and the line search found no step in 20–40 % of
    /// the calls). Measured on the HyQ trot in place (`bench_mpc --iterations 600 --threads
    /// 1,2 --modes 2,4`, against 0.02 s and no slack; BENCHMARKS.md): 69.6 → 54.6 grid points
    /// per call at 2 modes ahead (123 → 95 at 4), α = 1 in 591 of 600 calls (579), the same
    /// closed loop (trotting |roll| ≤ 0.13°, |pitch| ≤ 0.20°; a 150 N push |roll| ≤ 0.51°,
    /// drift 0.057 m; go-to 1 m: goal error 0.020 m, |roll| ≤ 0.75°, as before; the paper's
    /// model without foothold tracking: |roll| ≤ 0.15°, as before). Looser forward
    /// tolerances (1e-4 / 1e-2) save another ~12 % of the points but, with the paper's model,
    /// whose feedback gains before each touch-down are ~100× larger, let the rollouts
    /// integrate those gains too coarsely: at a 0.02 s grid it nearly fell (|roll| 30°).
    pub forward_max_step: f64,
    /// Absolute tolerance of the MPC's adaptive forward pass (the rollouts' step-size
    /// control). Overrides `slq.forward.abs_tol`. Default 1e-5 (see `forward_max_step`).
    pub forward_abs_tol: f64,
    /// Relative tolerance of the MPC's adaptive forward pass. Overrides
    /// `slq.forward.rel_tol`. Default 1e-3 (see `forward_max_step`).
    pub forward_rel_tol: f64,
    /// Step-size control of the MPC's adaptive forward pass. Overrides
    /// `slq.forward.step_control`. Default [`StepControl::Cautious`]: the rollouts' feedback
    /// gains grow steeply in the last ~20 ms before each switch (the force gains of a HyQ
    /// plan from ~5e3 to 1e5–2e5), where the step size is bound by stability and the
    /// standard control alternated accepted steps with rejected ones 2–5× larger (~20 % of
    /// the steps rejected), then started the next mode from the tiny step it ended with.
    /// Measured on HyQ trotting (`bench_mpc`, 2 modes, SLQ, 1 thread, against `Standard`):
    /// 18 → 10 rejected steps per rollout, 72.6 → 68.9 grid points, line-search rollouts
    /// 1.37 → 1.28 per call, forward 0.93 → 0.82 ms and line search 1.30 → 1.07 ms per call;
    /// the same closed loop (|roll| ≤ 0.13°, |pitch| 0.19 → 0.16°; the 150 N push: |roll| ≤
    /// 0.51°, |pitch| ≤ 0.53°, drift 0.057 m in both).
    pub forward_step_control: StepControl,
    /// Whether the warm calls' iteration rolls out and tests its step, as the paper's
    /// FastSLQ-MPC runs Algorithm 1's line search in each call (`slq.line_search.enabled`,
    /// which this overrides; the first call, from the operating point, always does). Default
    /// `true`. With `false` each call takes the full step unrolled, the real-time iteration of
    /// the paper's reference \[15\] (Diehl et al. 2005): the published policy is then checked
    /// only by the next call's forward pass, which rolls it out from the next measurement, and
    /// a call costs one rollout of the horizon less. Measured on the HyQ trot in place
    /// (`bench_mpc --iterations 600 --threads 1,2 --modes 2`, these defaults otherwise, one
    /// run): 232 → 282 Hz on one thread, 273 → 370 Hz with FastSLQ on two, the same trot, 150 N
    /// push recovery and paper's-model trot; but walking 1 m (`hyq_goto`) sways more,
    /// |roll| ≤ 0.75° → 1.46° and |pitch| ≤ 1.02° → 1.66° (goal error 0.020 m in both): the
    /// line search refuses some of the steps of the transients.
    pub line_search: bool,
    /// Relative merit slack of the warm calls' line search (`slq.line_search.merit_slack`,
    /// which this overrides; the first call keeps the solver's): a step is accepted if it
    /// raises the merit by at most this share. Default 0.02. Why: near its optimum one call
    /// gains ~0.1 % of the merit, less than the rollouts' own error in it (mostly the contact
    /// constraints' ISE left between grid points, where the policy is linear, weighted by
    /// `constraint_merit_weight`), so with no slack the line search rejects full steps at
    /// random, the more the coarser the grid (see `forward_max_step`).
    pub line_search_merit_slack: f64,
    /// Below this relative change of the merit predicted by the value function, a warm call
    /// takes its full step without the line search (`slq.line_search.skip_below`, which this
    /// overrides). Default 0.01. Measured on HyQ (`hyq_trot`, `hyq_goto`, 600 calls each,
    /// searched): every call predicting less than 1 % took α = 1 (349 and 353 calls), the
    /// refusals and shorter steps all predicted more.
    pub line_search_skip_below: f64,
    /// Line-search candidates rolled out at once (`slq.line_search.batch`, which this
    /// overrides); 0 = one per solver thread. Default 1: the solver tries α = 1 alone and
    /// halves it only when it fails, instead of always paying for the α = ½ candidate beside
    /// it (on one thread 2.07 → 1.05 rollouts per HyQ call). On two threads too, with
    /// [`fastslq_prediction_tolerance`](Self::fastslq_prediction_tolerance) (measured with
    /// `bench_mpc --iterations 1500 --threads 2`, FastSLQ, against one per thread and the
    /// paper's 0.05): 2.35 → 1.30 rollouts per call at 2 modes ahead, 2.22 → 1.03 at 4, where
    /// the line search's mean 2.05 → 1.63 ms and the p99 call 15.9 → 11.6 ms. The second
    /// candidate is not free in parallel: a batch of two took ~1.25× one rollout alone.
    pub line_search_batch: usize,
    /// FastSLQ's prediction check in the MPC's solver (`slq.partitions.prediction_tolerance`,
    /// which this overrides): a partitioned step is taken only if its merit is within this
    /// relative distance of the merit the partitions' value functions predict. Default 0.5
    /// (the paper's, and the offline solver's, is 0.05). Why looser here: each call's
    /// partitions start from the previous call's value functions, of another horizon and
    /// another state, so the prediction is off by more than 5 % in most calls at 4 modes ahead,
    /// and the check rejected full steps that decrease the merit (Armijo holds for every
    /// accepted step either way). Measured (`bench_mpc --iterations 1500 --threads 2`, batch 1):
    /// α = 1 in 295 → 1487 of 1500 calls at 4 modes ahead (1373 → 1426 at 2), rollouts per
    /// call 1.99 → 1.03; the closed loop the same (a 150 N push at 2 and 4 modes ahead:
    /// |roll| ≤ 0.52° / 0.47°, |pitch| ≤ 0.55° / 0.54°, drift 0.056–0.057 m; go-to 1 m: goal
    /// error 0.019 m, as with 0.05), |pitch| ≤ 0.13° → 0.17° trotting in place at 4 modes.
    pub fastslq_prediction_tolerance: f64,
    /// Line-search rollouts per iteration at most (`slq.line_search.max_rollouts`, which this
    /// overrides); 0 = no cap. Default 4 (α = 1, ½, ¼, ⅛ on one thread; two batches of two
    /// on two): a call then costs a bounded number of rollouts. Measured on the HyQ trot in
    /// place (`bench_mpc --iterations 600`): the calls that take no step ran ~10 rollouts
    /// each before giving up, and with the cap the rollouts per call drop 1.39 → 1.14 (SLQ, 2
    /// modes ahead) and 2.79 → 2.26 (FastSLQ, 2 threads), the p99 call 19 → 15 ms; the same
    /// calls take α = 1 and the same 21 take no step. With 4 modes ahead 8 calls of 600 that
    /// found a step after the fourth rollout take none instead (9 → 17); the closed loop is
    /// unchanged (|roll| ≤ 0.11°, |pitch| ≤ 0.17°, no fall).
    pub line_search_max_rollouts: usize,
    /// Weight `w` of the state-input constraint ISE in the line-search merit
    /// `cost + w · ISE(g₁)` of the MPC's solver. Overrides `slq.constraint_merit_weight`.
    /// Default 1e4 (the solver's own default is 100). Why larger here: each call's nominal is
    /// the previous policy rolled out from a new measurement, which violates the contact
    /// equalities slightly, and every line-search candidate applies the full constraint
    /// correction (`u_ff = ū + α l + l_e − L x̄`), whatever α. Measured on HyQ trotting: the
    /// correction cuts the ISE from 7.2e-5 to 4.5e-6 and costs 0.021; at w = 100 that is a
    /// merit increase for every α, so no step is taken and FastSLQ redoes the pass
    /// sequentially for nothing (37 of 120 calls); at w = 1e4 every call from the second on
    /// takes a step, and only the calls whose horizon grew run sequentially (no previous
    /// value on the new mode).
    pub constraint_merit_weight: f64,
    /// How the MPC's solver solves the Riccati equations. Overrides `slq.backward_form`.
    /// Default [`BackwardForm::Discrete`]: one stiff-stable step per grid segment, ~4× cheaper
    /// than the adaptive pass on HyQ. It moves a plan by O(h²) in the 0.01 s grid, which one
    /// iteration per call re-solved 60 times a second does not notice (the closed-loop tests
    /// pass unchanged); the offline solver keeps `Adaptive`, whose converged answers are the
    /// paper's continuous-time ones to the integrator's tolerance.
    pub backward_form: BackwardForm,
    /// The terminal value: LQR weights and discount.
    pub terminal: TerminalSettings,
    /// The remaining solver settings. `max_iterations`, `backward_pass`, `threads`,
    /// `forward.max_step`, `forward.abs_tol`, `forward.rel_tol`, `forward.step_control`,
    /// `line_search.enabled`, `line_search.batch`, `line_search.max_rollouts`, `partitions.prediction_tolerance`,
    /// `constraint_merit_weight` and `backward_form` are overridden by the fields above.
    pub slq: SlqSettings,
}

impl Default for MpcSettings {
    fn default() -> Self {
        Self {
            modes_ahead: 2,
            iterations_per_call: 1,
            initial_iterations: 10,
            solver: SolverKind::Slq,
            threads: 1,
            mpc_rate_hz: 60.0,
            delay_s: 0.015,
            control_rate_hz: 1000.0,
            sim_dt: 0.001,
            deadline_s: None,
            forward_max_step: 0.03,
            forward_abs_tol: 1e-5,
            forward_rel_tol: 1e-3,
            forward_step_control: StepControl::Cautious,
            line_search: true,
            line_search_merit_slack: 0.02,
            line_search_skip_below: 0.01,
            line_search_batch: 1,
            fastslq_prediction_tolerance: 0.5,
            line_search_max_rollouts: 4,
            constraint_merit_weight: 1e4,
            backward_form: BackwardForm::Discrete,
            terminal: TerminalSettings::default(),
            slq: SlqSettings::default(),
        }
    }
}

/// An invalid MPC setting or configuration file.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MpcSettingsError {
    /// A field is out of range.
    #[error("setting `{field}` {reason}")]
    Invalid {
        /// The field, dotted from the MPC settings (e.g. `mpc_rate_hz`).
        field: &'static str,
        /// What is wrong.
        reason: &'static str,
    },
    /// The solver settings derived from these are invalid.
    #[error("solver settings (`slq`): {0}")]
    Solver(#[from] SettingsError),
    /// The model settings are invalid.
    #[error("model settings (`model`): {0}")]
    Model(#[from] HyqError),
    /// The TOML text does not parse.
    #[error("MPC configuration TOML: {0}")]
    Toml(String),
    /// A file could not be read.
    #[error("cannot read {path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        message: String,
    },
}

impl MpcSettings {
    /// Checks every field; the error names the first invalid one.
    pub fn validate(&self) -> Result<(), MpcSettingsError> {
        let bad = |field, reason| Err(MpcSettingsError::Invalid { field, reason });
        if self.modes_ahead == 0 {
            return bad("modes_ahead", "must be at least 1");
        }
        if self.modes_ahead > MAX_MODES_AHEAD {
            return bad(
                "modes_ahead",
                "must be at most 8 (each mode adds a gait phase to every solve)",
            );
        }
        if self.iterations_per_call == 0 {
            return bad("iterations_per_call", "must be at least 1");
        }
        if self.initial_iterations == 0 {
            return bad("initial_iterations", "must be at least 1");
        }
        if !(self.mpc_rate_hz.is_finite() && self.mpc_rate_hz > 0.0) {
            return bad("mpc_rate_hz", "must be finite and positive");
        }
        if !(self.delay_s.is_finite() && self.delay_s >= 0.0) {
            return bad("delay_s", "must be finite and non-negative");
        }
        if self.delay_s > MAX_DELAY_S {
            return bad(
                "delay_s",
                "must be at most 0.5 s (a plan that late is past most of its horizon)",
            );
        }
        if !(self.control_rate_hz.is_finite() && self.control_rate_hz > 0.0) {
            return bad("control_rate_hz", "must be finite and positive");
        }
        if !(self.sim_dt.is_finite() && self.sim_dt > 0.0 && self.sim_dt <= 0.01) {
            return bad("sim_dt", "must be in (0, 0.01] s");
        }
        if self.mpc_rate_hz * self.sim_dt > 1.0 + 1e-9 {
            return bad(
                "mpc_rate_hz",
                "must not exceed the plant rate 1 / sim_dt (one call per plant step at most)",
            );
        }
        if self.control_rate_hz * self.sim_dt > 1.0 + 1e-9 {
            return bad(
                "control_rate_hz",
                "must not exceed the plant rate 1 / sim_dt",
            );
        }
        if let Some(d) = self.deadline_s {
            if !(d.is_finite() && d > 0.0) {
                return bad("deadline_s", "must be finite and positive when given");
            }
        }
        if !(self.forward_max_step.is_finite() && self.forward_max_step > 0.0) {
            return bad("forward_max_step", "must be finite and positive");
        }
        if self.line_search_batch > 64 {
            return bad(
                "line_search_batch",
                "must be at most 64 (0 = one per thread)",
            );
        }
        let tol = self.fastslq_prediction_tolerance;
        if !(tol.is_finite() && tol > 0.0) {
            return bad(
                "fastslq_prediction_tolerance",
                "must be finite and positive",
            );
        }
        let slack = self.line_search_merit_slack;
        if !(slack.is_finite() && (0.0..1.0).contains(&slack)) {
            return bad("line_search_merit_slack", "must be in [0, 1)");
        }
        let skip = self.line_search_skip_below;
        if !(skip.is_finite() && skip >= 0.0) {
            return bad("line_search_skip_below", "must be finite and ≥ 0");
        }
        if !(self.constraint_merit_weight.is_finite() && self.constraint_merit_weight >= 0.0) {
            return bad("constraint_merit_weight", "must be finite and non-negative");
        }
        let t = &self.terminal;
        if !(t.state_weight_scale.is_finite() && t.state_weight_scale >= 0.0) {
            return bad(
                "terminal.state_weight_scale",
                "must be finite and non-negative",
            );
        }
        if !(t.input_weight_scale.is_finite() && t.input_weight_scale > 0.0) {
            return bad("terminal.input_weight_scale", "must be finite and positive");
        }
        if !(t.discount.is_finite() && t.discount >= 0.0) {
            return bad("terminal.discount", "must be finite and non-negative");
        }
        if !(t.tail_s.is_finite() && (0.0..=10.0).contains(&t.tail_s)) {
            return bad("terminal.tail_s", "must be in [0, 10] s");
        }
        self.solver_settings(false).validate()?;
        Ok(())
    }

    /// The solver settings of a call: the first (from the operating point) or a warm one.
    pub fn solver_settings(&self, first: bool) -> SlqSettings {
        let mut s = self.slq.clone();
        s.max_iterations = if first {
            self.initial_iterations
        } else {
            self.iterations_per_call
        };
        s.backward_pass = match self.solver {
            SolverKind::Slq => BackwardPass::Sequential,
            SolverKind::FastSlq => BackwardPass::Partitioned,
        };
        s.threads = self.threads;
        s.forward.max_step = self.forward_max_step;
        s.forward.abs_tol = self.forward_abs_tol;
        s.forward.rel_tol = self.forward_rel_tol;
        s.forward.step_control = self.forward_step_control;
        s.line_search.batch = match self.line_search_batch {
            0 => match self.threads {
                0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
                t => t,
            }
            .min(64),
            b => b,
        };
        s.line_search.max_rollouts =
            (self.line_search_max_rollouts > 0).then_some(self.line_search_max_rollouts);
        s.line_search.enabled = first || self.line_search;
        if !first {
            s.line_search.merit_slack = self.line_search_merit_slack;
            s.line_search.skip_below = self.line_search_skip_below;
        }
        s.partitions.prediction_tolerance = self.fastslq_prediction_tolerance;
        s.constraint_merit_weight = self.constraint_merit_weight;
        s.backward_form = self.backward_form;
        if self.deadline_s.is_some() {
            s.time_limit = self.deadline_s;
        }
        s
    }
}

/// A whole closed-loop configuration: MPC settings, the model's settings (weights) and the
/// gait, in one TOML file with the tables `[mpc]`, `[model]` and `[gait]` (each optional).
///
/// ```
/// let cfg = ocs_mpc::MpcConfig::from_toml_str(r#"
/// [mpc]
/// modes_ahead = 3
/// [model.weights.state]
/// scale = 10.0
/// orientation = [100.0, 100.0, 100.0]
/// position = [0.0, 0.0, 100.0]
/// angular_velocity = [10.0, 10.0, 10.0]
/// linear_velocity = [0.0, 0.0, 0.0]
/// joints = [10.0, 10.0, 10.0]
/// [[gait.phases]]
/// contacts = ["lf", "rh"]
/// duration = 0.3
/// [[gait.phases]]
/// contacts = ["rf", "lh"]
/// duration = 0.3
/// "#)?;
/// assert_eq!(cfg.mpc.modes_ahead, 3);
/// assert!((cfg.gait.cycle_duration() - 0.6).abs() < 1e-12);
/// # Ok::<(), ocs_mpc::MpcSettingsError>(())
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MpcConfig {
    /// MPC and loop settings.
    pub mpc: MpcSettings,
    /// HyQ model and cost settings. Default [`HyqSettings::walking`] (swing feet track
    /// footholds, the stance load ramps); the fields a `[model]` table omits keep those
    /// values, not [`HyqSettings::default`]'s.
    #[serde(deserialize_with = "walking_with")]
    pub model: HyqSettings,
    /// The gait the horizon appends modes from. Default the 0.4 s trot.
    pub gait: Gait,
}

/// The `[model]` table over [`HyqSettings::walking`]: its top-level keys replace the preset's
/// (a nested table such as `weights.state`, complete by the model's rule, replaces it whole).
fn walking_with<'de, D: serde::Deserializer<'de>>(d: D) -> Result<HyqSettings, D::Error> {
    use serde::de::Error;
    let given = toml::Table::deserialize(d)?;
    let mut merged: toml::Table =
        toml::Table::try_from(HyqSettings::walking()).map_err(D::Error::custom)?;
    merged.extend(given);
    HyqSettings::deserialize(toml::Value::Table(merged)).map_err(D::Error::custom)
}

impl Default for MpcConfig {
    fn default() -> Self {
        Self {
            mpc: MpcSettings::default(),
            model: HyqSettings::walking(),
            gait: Gait::trot(),
        }
    }
}

impl MpcConfig {
    /// Validates the MPC and model settings (a [`Gait`] is valid by construction, also when
    /// deserialised).
    pub fn validate(&self) -> Result<(), MpcSettingsError> {
        self.mpc.validate()?;
        self.model.validate()?;
        Ok(())
    }

    /// Parses a configuration (omitted fields keep their defaults) and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self, MpcSettingsError> {
        let c: Self = toml::from_str(text).map_err(|e| MpcSettingsError::Toml(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// Reads a configuration file.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self, MpcSettingsError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| MpcSettingsError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip_through_toml() {
        let c = MpcConfig::default();
        c.validate().unwrap();
        let text = toml::to_string(&c).unwrap();
        assert_eq!(MpcConfig::from_toml_str(&text).unwrap(), c);
        assert_eq!(MpcConfig::from_toml_str("").unwrap(), c);
    }

    #[test]
    fn the_model_table_overrides_the_walking_preset_field_by_field() {
        let c = MpcConfig::from_toml_str("[model]\ngravity = 9.0").unwrap();
        assert_eq!(
            c.model,
            HyqSettings {
                gravity: 9.0,
                ..HyqSettings::walking()
            }
        );
        let c = MpcConfig::from_toml_str("[model]\nswing_foothold_tracking = false").unwrap();
        assert!(!c.model.swing_foothold_tracking);
        assert_eq!(c.model.stance_load_ramp, 0.3);
        assert!(MpcConfig::from_toml_str("[model]\nunknown = 1").is_err());
        let e = MpcConfig::from_toml_str("[model]\nstance_load_ramp = -1.0").unwrap_err();
        assert!(e.to_string().contains("stance_load_ramp"), "{e}");
    }

    #[test]
    fn the_shipped_configuration_is_the_default() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/data/hyq_mpc.toml");
        assert_eq!(
            MpcConfig::from_toml_file(path).unwrap(),
            MpcConfig::default()
        );
        assert!(matches!(
            MpcConfig::from_toml_file("/nonexistent.toml"),
            Err(MpcSettingsError::Io { .. })
        ));
    }

    #[test]
    fn errors_name_the_field() {
        for (toml, field) in [
            ("[mpc]\nmodes_ahead = 0", "modes_ahead"),
            (
                "[mpc]\nfastslq_prediction_tolerance = 0.0",
                "fastslq_prediction_tolerance",
            ),
            ("[mpc]\nmodes_ahead = 9", "modes_ahead"),
            (
                "[mpc]\nline_search_merit_slack = 1.0",
                "line_search_merit_slack",
            ),
            (
                "[mpc]\nline_search_skip_below = -1.0",
                "line_search_skip_below",
            ),
            ("[mpc]\nsim_dt = 0.02", "sim_dt"),
            ("[mpc]\nsim_dt = 0.0", "sim_dt"),
            ("[mpc]\nmpc_rate_hz = 1500.0", "mpc_rate_hz"),
            ("[mpc]\nsim_dt = 0.005\nmpc_rate_hz = 250.0", "mpc_rate_hz"),
            ("[mpc]\ndelay_s = 0.6", "delay_s"),
            (
                "[mpc]\nconstraint_merit_weight = -1.0",
                "constraint_merit_weight",
            ),
            ("[mpc]\nmpc_rate_hz = -1.0", "mpc_rate_hz"),
            ("[mpc]\ndelay_s = nan", "delay_s"),
            ("[mpc]\ncontrol_rate_hz = 5000.0", "control_rate_hz"),
            ("[mpc]\ndeadline_s = 0.0", "deadline_s"),
            ("[mpc]\niterations_per_call = 0", "iterations_per_call"),
            ("[mpc.terminal]\ndiscount = -1.0", "terminal.discount"),
            ("[mpc.terminal]\ntail_s = 11.0", "terminal.tail_s"),
        ] {
            let e = MpcConfig::from_toml_str(toml).unwrap_err();
            assert!(
                matches!(e, MpcSettingsError::Invalid { field: f, .. } if f == field),
                "{toml}: {e}"
            );
        }
        // The bounds themselves are valid.
        for ok in [
            "[mpc]\nmodes_ahead = 8",
            "[mpc]\ndelay_s = 0.5",
            "[mpc]\nsim_dt = 0.01\nmpc_rate_hz = 100.0\ncontrol_rate_hz = 100.0",
        ] {
            MpcConfig::from_toml_str(ok).unwrap();
        }
        let e = MpcConfig::from_toml_str("[mpc.slq]\ncost_tolerance = -1.0").unwrap_err();
        assert!(matches!(e, MpcSettingsError::Solver(_)), "{e}");
        assert!(e.to_string().contains("cost_tolerance"), "{e}");
        let e = MpcConfig::from_toml_str("[model]\ngravity = -1.0").unwrap_err();
        assert!(e.to_string().contains("gravity"), "{e}");
        assert!(matches!(
            MpcConfig::from_toml_str("[mpc]\nunknown = 1"),
            Err(MpcSettingsError::Toml(_))
        ));
    }

    #[test]
    fn solver_settings_follow_the_mpc_fields() {
        let s = MpcSettings {
            solver: SolverKind::FastSlq,
            threads: 3,
            forward_max_step: 0.03,
            forward_abs_tol: 1e-6,
            forward_rel_tol: 1e-4,
            ..MpcSettings::default()
        };
        let first = s.solver_settings(true);
        let warm = s.solver_settings(false);
        assert_eq!(first.max_iterations, 10);
        assert_eq!(warm.max_iterations, 1);
        assert_eq!(warm.backward_pass, BackwardPass::Partitioned);
        assert_eq!(warm.threads, 3);
        assert_eq!(warm.forward.max_step, 0.03);
        assert_eq!(warm.forward.abs_tol, 1e-6);
        assert_eq!(warm.forward.rel_tol, 1e-4);
        // The warm calls search with the MPC's slack, the first call as the solver would.
        assert!(first.line_search.enabled && warm.line_search.enabled);
        assert_eq!(first.line_search.merit_slack, 0.0);
        assert_eq!(warm.line_search.merit_slack, 0.02);
        assert_eq!(first.line_search.skip_below, 0.0);
        assert_eq!(warm.line_search.skip_below, 0.01);
        let rti = MpcSettings {
            line_search: false,
            line_search_merit_slack: 0.1,
            ..s.clone()
        };
        assert!(rti.solver_settings(true).line_search.enabled);
        assert!(!rti.solver_settings(false).line_search.enabled);
        assert_eq!(rti.solver_settings(false).line_search.merit_slack, 0.1);
        // One line-search candidate unless set; 0 = one per solver thread.
        assert_eq!(warm.line_search.batch, 1);
        let batch = MpcSettings {
            line_search_batch: 5,
            ..s.clone()
        };
        assert_eq!(batch.solver_settings(false).line_search.batch, 5);
        let per_thread = MpcSettings {
            line_search_batch: 0,
            ..s.clone()
        };
        assert_eq!(per_thread.solver_settings(false).line_search.batch, 3);
        assert_eq!(warm.partitions.prediction_tolerance, 0.5);
        let paper = MpcSettings {
            fastslq_prediction_tolerance: 0.05,
            ..s.clone()
        };
        assert_eq!(
            paper.solver_settings(false).partitions.prediction_tolerance,
            0.05
        );
        // Four rollouts per iteration at most unless set; 0 = no cap.
        assert_eq!(warm.line_search.max_rollouts, Some(4));
        let uncapped = MpcSettings {
            line_search_max_rollouts: 0,
            ..s.clone()
        };
        assert_eq!(
            uncapped.solver_settings(false).line_search.max_rollouts,
            None
        );
        assert!(MpcSettings {
            line_search_batch: 65,
            ..s.clone()
        }
        .validate()
        .is_err());
        assert_eq!(warm.constraint_merit_weight, 1e4);
        assert_eq!(warm.backward_form, BackwardForm::Discrete);
        let adaptive = MpcSettings {
            backward_form: BackwardForm::Adaptive,
            ..s
        };
        assert_eq!(
            adaptive.solver_settings(false).backward_form,
            BackwardForm::Adaptive
        );
    }
}
