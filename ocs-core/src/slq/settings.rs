//! Solver settings: a plain struct with documented defaults, loadable from TOML.

use crate::integrate::IntegratorSettings;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// How inequality constraints `h(x, u) ≥ 0` are handled.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "method")]
pub enum InequalityMethod {
    /// The paper's method (after Tassa et al.): whenever the input of a rollout violates a
    /// constraint, it is projected onto the plane of the linearised constraint,
    /// `u ← u − h_i / ‖∂h_i/∂u‖² · ∂h_i/∂uᵀ` for every violated row (repeated until feasible
    /// or `max_passes`). Feasible, not necessarily optimal.
    Projection {
        /// Projection passes per evaluation. Default 5.
        max_passes: usize,
    },
    /// A relaxed log-barrier `μ B(h)` added to the running cost, with
    /// `B(h) = −ln h` for `h > δ` and the quadratic `½[((h − 2δ)/δ)² − 1] − ln δ` below δ
    /// (smooth, defined for violated constraints). Optimal for the barrier problem, not for
    /// the constrained one: at the solution a constraint whose Lagrange multiplier (the
    /// cost's sensitivity to it) is `λ` sits where the barrier's slope `μ(2δ − h)/δ²` equals
    /// `λ`, so it is violated by at most `max(0, λδ²/μ − 2δ)`. A binding constraint with a
    /// large multiplier is thus violated by more than δ (the vertical quadrotor of
    /// `tests/solution_semantics.rs`: λ ≈ 4.9, μ = δ = 0.01 → 0.029 N); shrink `δ²/μ` to
    /// tighten it.
    RelaxedBarrier {
        /// Barrier weight μ (see [`InequalityMethod::relaxed_barrier`] for defaults).
        mu: f64,
        /// Relaxation threshold δ.
        delta: f64,
    },
    /// An augmented Lagrangian (Powell–Hestenes–Rockafellar) per inequality row: the running
    /// cost gets `ψ(h, λ) = (max(0, λ − ρh)² − λ²) / (2ρ)` with a multiplier `λ(t) ≥ 0` on
    /// the time grid, updated by `λ ← max(0, λ − ρh)` whenever an iteration finds the problem
    /// at the current multipliers solved but the inequalities violated.
    /// Reaches the constrained optimum (the multipliers converge to the true ones) with a
    /// moderate fixed `ρ`, instead of the barrier's `O(δ²/μ)` violation or the projection's
    /// path-dependent end point.
    AugmentedLagrangian {
        /// Penalty ρ. Default 100.
        penalty: f64,
    },
}

impl InequalityMethod {
    /// `(μ, δ)` of the relaxed barrier, `None` for the other methods.
    pub fn barrier(&self) -> Option<(f64, f64)> {
        match *self {
            InequalityMethod::RelaxedBarrier { mu, delta } => Some((mu, delta)),
            _ => None,
        }
    }

    /// ρ of the augmented Lagrangian, `None` for the other methods.
    pub fn augmented_lagrangian(&self) -> Option<f64> {
        match *self {
            InequalityMethod::AugmentedLagrangian { penalty } => Some(penalty),
            _ => None,
        }
    }

    /// The augmented Lagrangian with ρ = 100.
    pub fn augmented_lagrangian_default() -> Self {
        InequalityMethod::AugmentedLagrangian { penalty: 100.0 }
    }

    /// The relaxed barrier with μ = 0.01, δ = 0.01. A violation `v` costs the barrier slope
    /// `μ(v + 2δ)/δ²`, so a small `δ²/μ` keeps violations small (on the cartpole with a binding
    /// `|u| ≤ 5`: none), while a larger `δ` softens the barrier's curvature `μ/δ²` and speeds
    /// convergence.
    pub fn relaxed_barrier() -> Self {
        InequalityMethod::RelaxedBarrier {
            mu: 0.01,
            delta: 0.01,
        }
    }
}

impl Default for InequalityMethod {
    fn default() -> Self {
        InequalityMethod::Projection { max_passes: 5 }
    }
}

/// How state-only equalities `g₂(x) = 0` are enforced.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateConstraintMethod {
    /// The paper's penalty `½ρ‖g₂‖²`, ρ growing each iteration up to `state_penalty_max`:
    /// the solution violates the constraint by `O(1/ρ)`.
    #[default]
    Penalty,
    /// An augmented Lagrangian `νᵀg₂ + ½ρ‖g₂‖²` with a multiplier `ν(t)` on the time grid,
    /// updated by `ν ← ν + ρ g₂(x̄)` whenever an iteration finds the problem at the current
    /// multipliers solved but the constraints violated; ρ then grows (by
    /// `state_penalty_growth`, up to `state_penalty_max`) only if the update did not cut the
    /// violation to a quarter. The junction conditions are charged too, as point terms with
    /// their own multipliers at every mode boundary inside the horizon and at `t_f`: `g₂ = 0`
    /// and, for rows whose `ġ₂` does not depend on the input (relative degree two, e.g. a
    /// position held by a force), `ġ₂ = 0`, of the mode that ends and of the mode that
    /// starts there. Without them the optimum's impulsive multipliers at the junctions are
    /// out of reach (a point mass would meet a rail with a velocity across it). The solve
    /// converges only once `∫‖g₂‖²` and the junctions' `Σ‖c‖²` meet `constraint_tolerance`.
    /// On a point mass held on a rail for one mode this reaches the exactly constrained
    /// optimum to 4e-7 in cost and 2e-7 m in violation on a 5 ms grid
    /// (`tests/augmented_lagrangian.rs`); a coarse grid limits what the line search can
    /// resolve (the policy is re-interpolated on every new nominal grid), so a tight
    /// tolerance wants a finer `forward.max_step`. Relative degree three and more is not
    /// detected: only `g₂` and `ġ₂` are charged at the junctions.
    AugmentedLagrangian,
}

/// Which curvature the LQ approximation uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HessianApproximation {
    /// The cost's own Hessian (SLQ as in the paper: Gauss-Newton in the dynamics).
    #[default]
    GaussNewton,
    /// The Hamiltonian's Hessian `∇²(L + λᵀf)` with the costate `λ = ∂V/∂x` of the previous
    /// iteration (DDP-like): faster convergence on strongly nonlinear problems at the price of
    /// second derivatives of the flow map. Points where it would make `R` indefinite, and
    /// iterations whose backward pass it would make diverge, fall back to Gauss-Newton.
    Hamiltonian,
}

/// How the Riccati-like equations are solved on the time grid (in either [`BackwardPass`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackwardForm {
    /// Integrated in continuous time by the `backward` integrator (adaptive Dormand–Prince by
    /// default), the LQ data linear in time inside each grid segment.
    #[default]
    Adaptive,
    /// One stiff-stable step per grid segment (a Strang splitting whose stiff, control part is
    /// solved exactly, the discrete Riccati map `S(I + hES)⁻¹`): second-order accurate in the
    /// grid spacing, so it converges to `Adaptive` as the grid is refined, at about a sixth of
    /// its cost on HyQ. The `backward` integrator settings are not used.
    Discrete,
}

/// How the backward pass runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackwardPass {
    /// One sweep from the final time to the start (SLQ).
    #[default]
    Sequential,
    /// FastSLQ (section II-B): the horizon split into partitions whose Riccati equations are
    /// integrated at the same time, each started from the previous iteration's value function
    /// of the partition after it, corrected at the current nominal state. The first iteration
    /// (no previous value function) sweeps sequentially.
    Partitioned,
}

/// Where FastSLQ splits the horizon. The partitioning never depends on the thread count, so a
/// result does not either.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PartitionSettings {
    /// Partition start times given by the user (inside the horizon); empty = automatic.
    /// Default empty.
    pub times: Vec<f64>,
    /// Automatic partitioning: at the switching times when the horizon has at least `count`
    /// modes (grouping consecutive modes so that there are `count` partitions), else `count`
    /// partitions of equal duration. Default 4.
    pub count: usize,
    /// The paper's extra line-search criterion: a step is taken only if its merit is within
    /// this relative distance of the merit the (approximate) value function predicts for it.
    /// Default 0.05.
    pub prediction_tolerance: f64,
    /// Correct each partition's final value to the current nominal state (the paper's
    /// boundary equations). Off only to show what the correction does. Default true.
    pub correct_boundaries: bool,
}

impl Default for PartitionSettings {
    fn default() -> Self {
        Self {
            times: Vec::new(),
            count: 4,
            prediction_tolerance: 0.05,
            correct_boundaries: true,
        }
    }
}

/// Line-search settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LineSearchSettings {
    /// Largest step α tried. Default 1.
    pub max_step: f64,
    /// Smallest step α tried; steps halve down to it. Default 1/1024.
    pub min_step: f64,
    /// Armijo constant `c`: a step α is accepted when
    /// `merit(α) ≤ merit(0) − c · α · max(0, merit(0) − V̂)` with `V̂` the cost the value
    /// function predicts. Default 1e-4.
    pub armijo: f64,
    /// Candidates rolled out at once (in parallel); the lowest merit of a batch wins. Larger
    /// batches waste work when the first step is taken, smaller ones wait when it is not. It is
    /// a setting and not the thread count so that results never depend on the threads.
    /// Default 2.
    pub batch: usize,
    /// Most candidates rolled out per line search (the sequential retry after a partitioned
    /// pass has its own): a bounded cost per iteration for the MPC. A search that stops here
    /// with step lengths left untried is logged (`IterationLog::line_search_capped`) and
    /// counts as one that found no step. Default none (every step length down to `min_step`).
    pub max_rollouts: Option<usize>,
    /// Whether candidates are rolled out and tested at all. With `false` every iteration
    /// takes the step `α = max_step` unrolled, as the real-time iteration of Diehl, Bock and
    /// Schlöder (2005) takes its full Newton step: the policy `u = ū + α l + lₑ + L(x − x̄)`
    /// is recorded on the nominal's grid, the next iteration (if any) starts from its rollout
    /// whatever its merit, and the last iteration returns that policy with the nominal it was
    /// computed around (its cost, merit and trajectory are the nominal's, not the step's).
    /// Convergence is then only "nothing predicted to gain" (the merit of a step is never
    /// measured), and FastSLQ's prediction check and sequential retry do not run. For the MPC,
    /// whose next call rolls the policy out from the next measurement anyway; an operating-point
    /// start is always searched. Default `true`.
    pub enabled: bool,
    /// Relative slack `ε` of the acceptance test: a step is accepted when
    /// `merit(α) ≤ merit(0) − c · α · max(0, merit(0) − V̂) + ε |merit(0)|`. With `ε > 0` a step
    /// may raise the merit by up to `ε` of it: for merits compared across rollouts whose own
    /// integration error is larger than what one iteration gains (the MPC, near its optimum,
    /// on a coarse grid), where `ε = 0` rejects steps at random. Default 0 (monotone).
    pub merit_slack: f64,
    /// The line search is skipped, and the full step taken unrolled as with
    /// `enabled = false`, in an iteration whose value function predicts a relative change of
    /// the merit below this: `|m̂₀ − V̂| / max(|m̂₀|, 1) < skip_below`, with `m̂₀` the nominal's
    /// merit without its constraint-ISE term (which `V̂` does not model). For the MPC near its
    /// optimum, where such steps are the full steps the search would accept anyway and a
    /// rollout to confirm each costs a quarter of a call. The iteration log shows such a step as
    /// `alpha > 0` with no line-search rollout. Default 0 (every step is searched).
    pub skip_below: f64,
}

impl Default for LineSearchSettings {
    fn default() -> Self {
        Self {
            max_step: 1.0,
            min_step: 1.0 / 1024.0,
            armijo: 1e-4,
            batch: 2,
            max_rollouts: None,
            enabled: true,
            merit_slack: 0.0,
            skip_below: 0.0,
        }
    }
}

/// Settings of the SLQ solver.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlqSettings {
    /// Most iterations. Default 50.
    pub max_iterations: usize,
    /// Converged when a full step changes the merit by less than this relative amount
    /// (`|Δm| / max(|m|, 1)`), or the LQ model predicts less than that to gain, and the
    /// constraints meet `constraint_tolerance`. Default 1e-6.
    pub cost_tolerance: f64,
    /// When no step length decreases the merit, the solve counts as converged if the LQ model
    /// predicts a relative gain below this (what is left is the time grid's discretisation
    /// error: the LQ model is interpolated between grid points), else it ends `Stalled`.
    /// Default 1e-4.
    pub stall_tolerance: f64,
    /// Converged only when the integrated squared violation (ISE) of the state-input equalities
    /// is below this. Default 1e-6.
    pub constraint_tolerance: f64,
    /// Weight of the state-input constraint ISE in the line-search merit
    /// `merit = cost + penalties + w · ISE(g₁)`. Default 100.
    pub constraint_merit_weight: f64,
    /// Initial penalty ρ of the state-only constraints (cost `½ρ‖g₂‖²`). Default 10.
    pub state_penalty: f64,
    /// Factor ρ grows by after each iteration. Default 2 (1 = constant).
    pub state_penalty_growth: f64,
    /// Upper bound of ρ. Default 1e6.
    pub state_penalty_max: f64,
    /// Penalty or augmented Lagrangian for the state-only equalities. Default the paper's
    /// penalty.
    pub state_constraints: StateConstraintMethod,
    /// Inequality handling. Default the paper's projection.
    pub inequality: InequalityMethod,
    /// Curvature of the LQ model. Default Gauss-Newton (the paper's SLQ).
    pub hessian: HessianApproximation,
    /// Sequential (SLQ) or partitioned (FastSLQ) backward pass. Default sequential.
    pub backward_pass: BackwardPass,
    /// FastSLQ's partitions.
    pub partitions: PartitionSettings,
    /// Forward pass integrator: its accepted steps form the time grid. Default Dormand-Prince
    /// 5(4), atol 1e-7, rtol 1e-5, step ≤ 0.01 s.
    pub forward: IntegratorSettings,
    /// Backward pass (Riccati) integrator. Default Dormand-Prince 5(4), atol 1e-7, rtol 1e-5.
    pub backward: IntegratorSettings,
    /// Line search.
    pub line_search: LineSearchSettings,
    /// Threads of the solver's pool (LQ approximation, line search); 0 = all cores. Default 0.
    pub threads: usize,
    /// Wall-time budget of one solve \[s\]: checked before each iteration after the first and
    /// between line-search batches; when it runs out the solve ends with `Status::MaxTime`
    /// and the last accepted iterate. Default none.
    pub time_limit: Option<f64>,
    /// Continuous (adaptive) or discrete solution of the Riccati-like equations. Default
    /// adaptive.
    pub backward_form: BackwardForm,
    /// With more than one thread and Gauss-Newton curvature: build the LQ model of the warm
    /// start's grid points on another thread while its rollout integrates the following
    /// modes. The same results; the iteration log's `lq_ms` is then the LQ time left after
    /// the rollout. Default true.
    pub lq_during_rollout: bool,
}

impl Default for SlqSettings {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            cost_tolerance: 1e-6,
            stall_tolerance: 1e-4,
            constraint_tolerance: 1e-6,
            constraint_merit_weight: 100.0,
            state_penalty: 10.0,
            state_penalty_growth: 2.0,
            state_penalty_max: 1e6,
            state_constraints: StateConstraintMethod::default(),
            inequality: InequalityMethod::default(),
            hessian: HessianApproximation::default(),
            backward_pass: BackwardPass::default(),
            partitions: PartitionSettings::default(),
            forward: IntegratorSettings::default(),
            backward: IntegratorSettings {
                max_step: 1.0,
                ..IntegratorSettings::default()
            },
            line_search: LineSearchSettings::default(),
            threads: 0,
            time_limit: None,
            backward_form: BackwardForm::Adaptive,
            lq_during_rollout: true,
        }
    }
}

/// An invalid setting, by field.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SettingsError {
    /// The field's value is out of range.
    #[error("setting `{field}` {reason}")]
    Invalid {
        /// Dotted field name, e.g. `forward.abs_tol`.
        field: String,
        /// What is wrong.
        reason: &'static str,
    },
    /// The TOML text does not parse into settings.
    #[error("settings file: {0}")]
    Toml(String),
}

fn invalid(field: &str, reason: &'static str) -> SettingsError {
    SettingsError::Invalid {
        field: field.to_string(),
        reason,
    }
}

impl SlqSettings {
    /// FastSLQ: the default settings with the partitioned backward pass.
    pub fn fast() -> Self {
        Self {
            backward_pass: BackwardPass::Partitioned,
            ..Self::default()
        }
    }

    /// Parses settings from TOML; absent fields keep their defaults. Validates the result.
    pub fn from_toml(text: &str) -> Result<Self, SettingsError> {
        let s: Self = toml::from_str(text).map_err(|e| SettingsError::Toml(e.to_string()))?;
        s.validate()?;
        Ok(s)
    }

    /// Checks every field; the error names the first invalid one.
    ///
    /// Counts and sizes have upper bounds, so that no setting can make a solve allocate
    /// without limit or run unboundedly: `max_iterations ≤ 10 000`, `threads ≤ 1024`,
    /// `partitions.count ≤ 1024` (and as many `partitions.times`), `line_search.batch ≤ 64`,
    /// `inequality.max_passes ≤ 1000`, `forward`/`backward` `max_steps ≤ 10⁶` and their
    /// `max_step`/`fixed_step`/`min_step ≥ 1e-12 s`. Bounds relative to the problem (grid
    /// points per horizon) are checked when solving.
    pub fn validate(&self) -> Result<(), SettingsError> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(1..=10_000).contains(&self.max_iterations) {
            return Err(invalid("max_iterations", "must be in 1..=10000"));
        }
        if self.threads > 1024 {
            return Err(invalid("threads", "must be ≤ 1024 (0 = all cores)"));
        }
        if !pos(self.cost_tolerance) {
            return Err(invalid("cost_tolerance", "must be finite and > 0"));
        }
        if !pos(self.stall_tolerance) {
            return Err(invalid("stall_tolerance", "must be finite and > 0"));
        }
        if !pos(self.constraint_tolerance) {
            return Err(invalid("constraint_tolerance", "must be finite and > 0"));
        }
        if !(self.constraint_merit_weight.is_finite() && self.constraint_merit_weight >= 0.0) {
            return Err(invalid("constraint_merit_weight", "must be finite and ≥ 0"));
        }
        if !pos(self.state_penalty) {
            return Err(invalid("state_penalty", "must be finite and > 0"));
        }
        if !(self.state_penalty_growth.is_finite() && self.state_penalty_growth >= 1.0) {
            return Err(invalid("state_penalty_growth", "must be finite and ≥ 1"));
        }
        if !(self.state_penalty_max.is_finite() && self.state_penalty_max >= self.state_penalty) {
            return Err(invalid(
                "state_penalty_max",
                "must be finite and ≥ state_penalty",
            ));
        }
        match self.inequality {
            InequalityMethod::Projection { max_passes } if !(1..=1000).contains(&max_passes) => {
                return Err(invalid("inequality.max_passes", "must be in 1..=1000"))
            }
            InequalityMethod::RelaxedBarrier { mu, .. } if !pos(mu) => {
                return Err(invalid("inequality.mu", "must be finite and > 0"))
            }
            InequalityMethod::RelaxedBarrier { delta, .. } if !pos(delta) => {
                return Err(invalid("inequality.delta", "must be finite and > 0"))
            }
            InequalityMethod::AugmentedLagrangian { penalty } if !pos(penalty) => {
                return Err(invalid("inequality.penalty", "must be finite and > 0"))
            }
            _ => {}
        }
        for (name, s) in [("forward", &self.forward), ("backward", &self.backward)] {
            if let Some((field, reason)) = s.invalid_field() {
                return Err(invalid(&format!("{name}.{field}"), reason));
            }
            let bounded = [
                ("max_step", s.max_step),
                ("min_step", s.min_step),
                ("fixed_step", s.fixed_step),
            ];
            if let Some((field, _)) = bounded.iter().find(|(_, h)| *h < 1e-12) {
                return Err(invalid(&format!("{name}.{field}"), "must be ≥ 1e-12 s"));
            }
            if s.max_steps > 1_000_000 {
                return Err(invalid(
                    &format!("{name}.max_steps"),
                    "must be in 1..=1000000",
                ));
            }
        }
        let p = &self.partitions;
        if !(1..=1024).contains(&p.count) {
            return Err(invalid("partitions.count", "must be in 1..=1024"));
        }
        if p.times.len() > 1024 {
            return Err(invalid("partitions.times", "must hold at most 1024 times"));
        }
        if !(p.prediction_tolerance.is_finite() && p.prediction_tolerance > 0.0) {
            return Err(invalid(
                "partitions.prediction_tolerance",
                "must be finite and > 0",
            ));
        }
        if p.times.iter().any(|t| !t.is_finite()) || p.times.windows(2).any(|w| w[1] <= w[0]) {
            return Err(invalid(
                "partitions.times",
                "must be finite and strictly increasing",
            ));
        }
        if let Some(limit) = self.time_limit {
            if !pos(limit) {
                return Err(invalid("time_limit", "must be finite and > 0"));
            }
        }
        let ls = &self.line_search;
        if !(pos(ls.max_step) && ls.max_step <= 1.0) {
            return Err(invalid("line_search.max_step", "must be in (0, 1]"));
        }
        if !(pos(ls.min_step) && ls.min_step <= ls.max_step) {
            return Err(invalid("line_search.min_step", "must be in (0, max_step]"));
        }
        if !(1..=64).contains(&ls.batch) {
            return Err(invalid("line_search.batch", "must be in 1..=64"));
        }
        if ls.max_rollouts == Some(0) {
            return Err(invalid("line_search.max_rollouts", "must be ≥ 1 (or none)"));
        }
        if !(ls.armijo.is_finite() && (0.0..1.0).contains(&ls.armijo)) {
            return Err(invalid("line_search.armijo", "must be in [0, 1)"));
        }
        if !(ls.merit_slack.is_finite() && (0.0..1.0).contains(&ls.merit_slack)) {
            return Err(invalid("line_search.merit_slack", "must be in [0, 1)"));
        }
        if !(ls.skip_below.is_finite() && ls.skip_below >= 0.0) {
            return Err(invalid("line_search.skip_below", "must be finite and ≥ 0"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip_through_toml() {
        let s = SlqSettings::default();
        s.validate().unwrap();
        let text = toml::to_string(&s).unwrap();
        assert_eq!(SlqSettings::from_toml(&text).unwrap(), s);
    }

    #[test]
    fn toml_names_only_what_it_changes() {
        let s = SlqSettings::from_toml(
            "max_iterations = 7\n[forward]\nabs_tol = 1e-9\n[inequality]\nmethod = \"relaxed_barrier\"\nmu = 0.1\ndelta = 0.01\n",
        )
        .unwrap();
        assert_eq!(s.max_iterations, 7);
        assert_eq!(s.forward.abs_tol, 1e-9);
        assert_eq!(s.forward.rel_tol, IntegratorSettings::default().rel_tol);
        assert_eq!(
            s.inequality,
            InequalityMethod::RelaxedBarrier {
                mu: 0.1,
                delta: 0.01
            }
        );
    }

    #[test]
    fn counts_and_sizes_have_upper_bounds() {
        let field = |text: &str| match SlqSettings::from_toml(text) {
            Err(SettingsError::Invalid { field, reason }) => format!("{field}: {reason}"),
            other => panic!("{text}: expected an invalid field, got {other:?}"),
        };
        for (text, expected) in [
            (
                "max_iterations = 9223372036854775807",
                "max_iterations: must be in 1..=10000",
            ),
            (
                "max_iterations = 1099511627776",
                "max_iterations: must be in 1..=10000",
            ),
            (
                "threads = 100000",
                "threads: must be ≤ 1024 (0 = all cores)",
            ),
            (
                "[partitions]\ncount = 1048576",
                "partitions.count: must be in 1..=1024",
            ),
            (
                "[line_search]\nbatch = 100000",
                "line_search.batch: must be in 1..=64",
            ),
            (
                "[inequality]\nmethod = \"projection\"\nmax_passes = 9223372036854775807",
                "inequality.max_passes: must be in 1..=1000",
            ),
            (
                "[forward]\nmax_steps = 1000000000",
                "forward.max_steps: must be in 1..=1000000",
            ),
            (
                "[backward]\nmax_steps = 1000001",
                "backward.max_steps: must be in 1..=1000000",
            ),
            (
                "[forward]\nmax_step = 1e-300\nmin_step = 1e-300",
                "forward.max_step: must be ≥ 1e-12 s",
            ),
            (
                "[backward]\nfixed_step = 1e-13",
                "backward.fixed_step: must be ≥ 1e-12 s",
            ),
            (
                "[backward]\nmin_step = 1e-20",
                "backward.min_step: must be ≥ 1e-12 s",
            ),
        ] {
            assert_eq!(field(text), expected, "{text}");
        }
        let many = (1..=1025)
            .map(|i| format!("{i}.0"))
            .collect::<Vec<_>>()
            .join(", ");
        assert_eq!(
            field(&format!("[partitions]\ntimes = [{many}]")),
            "partitions.times: must hold at most 1024 times"
        );
        // The bounds themselves are accepted.
        SlqSettings::from_toml(
            "max_iterations = 10000\nthreads = 1024\n[partitions]\ncount = 1024\n\
             [line_search]\nbatch = 64\n[forward]\nmax_steps = 1000000\n",
        )
        .unwrap();
    }

    #[test]
    fn invalid_values_name_their_field() {
        let field = |s: SlqSettings| match s.validate() {
            Err(SettingsError::Invalid { field, .. }) => field,
            other => panic!("expected an invalid field, got {other:?}"),
        };
        assert_eq!(
            field(SlqSettings {
                max_iterations: 0,
                ..Default::default()
            }),
            "max_iterations"
        );
        let mut s = SlqSettings::default();
        s.forward.abs_tol = -1.0;
        assert_eq!(field(s), "forward.abs_tol");
        let mut s = SlqSettings::default();
        s.backward.min_step = 10.0;
        assert_eq!(field(s), "backward.min_step");
        let mut s = SlqSettings::default();
        s.line_search.min_step = 2.0;
        assert_eq!(field(s), "line_search.min_step");
        for slack in [-0.1, 1.0, f64::NAN] {
            let mut s = SlqSettings::default();
            s.line_search.merit_slack = slack;
            assert_eq!(field(s), "line_search.merit_slack");
        }
        for skip in [-0.1, f64::INFINITY, f64::NAN] {
            let mut s = SlqSettings::default();
            s.line_search.skip_below = skip;
            assert_eq!(field(s), "line_search.skip_below");
        }
        let s = SlqSettings {
            inequality: InequalityMethod::RelaxedBarrier {
                mu: 0.0,
                delta: 1.0,
            },
            ..Default::default()
        };
        assert_eq!(field(s), "inequality.mu");
        assert!(matches!(
            SlqSettings::from_toml("max_iterations = \"x\""),
            Err(SettingsError::Toml(_))
        ));
        assert!(matches!(
            SlqSettings::from_toml("no_such_field = 1"),
            Err(SettingsError::Toml(_))
        ));
    }
}
