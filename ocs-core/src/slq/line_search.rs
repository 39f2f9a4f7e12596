//! The line search over the step length α (step 3 of an iteration): rollouts of candidate
//! steps in parallel batches, and the acceptance test.

use super::rollout::{rollout, Control, Horizon};
use super::workspace::{alpha_count, Workspace};
use super::{out_of_time, LineSearchSettings, SlqSettings, SolverError};
use crate::problem::SwitchedSystem;
use nalgebra::SVector;
use rayon::prelude::*;
use std::time::Instant;

/// What a line search found.
pub(super) struct Search {
    /// The chosen candidate buffer (`None`: the step taken unrolled) and its step α.
    pub(super) chosen: Option<(Option<usize>, f64)>,
    /// Rollouts made.
    pub(super) rollouts: usize,
    /// The lowest finite merit among the candidates (∞ if none).
    pub(super) best_merit: f64,
    /// Whether any candidate's inputs were projected onto the inequalities.
    pub(super) projected: bool,
    /// Whether the time limit cut the search short.
    pub(super) timed_out: bool,
    /// Whether `line_search.max_rollouts` cut it short.
    pub(super) capped: bool,
}

impl Search {
    /// No step, nothing rolled out.
    pub(super) fn empty() -> Self {
        Self {
            chosen: None,
            rollouts: 0,
            best_merit: f64::INFINITY,
            projected: false,
            timed_out: false,
            capped: false,
        }
    }

    /// The step α taken without a line search (`line_search.enabled = false`, or a predicted
    /// change below `line_search.skip_below`).
    pub(super) fn unchecked(alpha: f64) -> Self {
        Self {
            chosen: Some((None, alpha)),
            ..Self::empty()
        }
    }

    /// Adds a later search of the same iteration (after its direction was recomputed): the
    /// later's step, the counts and findings of both.
    pub(super) fn merge(&mut self, later: Search) {
        self.rollouts += later.rollouts;
        self.chosen = later.chosen;
        self.best_merit = self.best_merit.min(later.best_merit);
        self.projected |= later.projected;
        self.timed_out = later.timed_out;
        self.capped |= later.capped;
    }
}

/// Rolls out step candidates α = α_max, α_max/2, … in parallel batches and picks the one of
/// the first batch with an acceptable candidate that has the lowest merit. Acceptable: the
/// Armijo condition on the merit and, with `check_prediction` (FastSLQ), a merit within the
/// relative tolerance of the one the value function predicts for the step,
/// `V̂(α) = m₀ − (m₀ − V̂)(2α − α²)` (the LQ model's cost along the step).
#[allow(clippy::too_many_arguments)]
pub(super) fn line_search<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    settings: &SlqSettings,
    horizon: &Horizon<'_, NX>,
    x0: &SVector<f64, NX>,
    ws: &mut Workspace<NX, NU>,
    n: usize,
    rho: f64,
    merit0: f64,
    predicted: f64,
    check_prediction: bool,
    clock_solve: &Instant,
) -> Result<Search, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let w_merit = settings.constraint_merit_weight;
    let descent = (merit0 - predicted).max(0.0);
    let ls = &settings.line_search;
    let n_alpha = alpha_count(ls);
    let batch = ws.candidates.len();
    let mut out = Search::empty();
    let mut first = 0;
    while first < n_alpha && out.chosen.is_none() {
        if first > 0 && out_of_time(settings, clock_solve) {
            out.timed_out = true;
            break;
        }
        let left = ls
            .max_rollouts
            .map_or(usize::MAX, |m| m.saturating_sub(out.rollouts));
        if left == 0 {
            out.capped = true;
            break;
        }
        let count = batch.min(n_alpha - first).min(left);
        // The nominal's merit (also after an operating-point start, whose m₀ is ∞) sets the
        // scale of the divergence bound.
        let reference = ws.nominal.summary.merit(rho, w_merit);
        let update = &ws.update[..n];
        let times = &ws.nominal.traj.times[..n];
        let states = &ws.nominal.traj.states[..n];
        ws.candidates[..count]
            .par_iter_mut()
            .zip(ws.candidate_failed[..count].par_iter_mut())
            .enumerate()
            .try_for_each(|(c, (ro, failed))| {
                let alpha = ls.max_step * 0.5f64.powi((first + c) as i32);
                let control = Control::Step {
                    times,
                    states,
                    update,
                    alpha,
                };
                // Far above the nominal's merit (the running merit is a lower bound of the
                // final one when the cost is ≥ 0): a diverging candidate stops early instead
                // of running to the step limit.
                ro.merit_bound = if reference.is_finite() {
                    reference + DIVERGENCE_FACTOR * (reference.abs() + 1.0)
                } else {
                    f64::INFINITY
                };
                let result = rollout(sys, horizon, x0, &control, settings, ro);
                ro.merit_bound = f64::INFINITY;
                match result {
                    Ok(()) => {
                        *failed = false;
                        Ok(())
                    }
                    // A diverging candidate is a rejected step, not an error.
                    Err(SolverError::Forward(_)) => {
                        *failed = true;
                        Ok(())
                    }
                    Err(e) => Err(e),
                }
            })?;
        out.rollouts += count;
        let mut best = f64::INFINITY;
        for c in 0..count {
            if ws.candidate_failed[c] {
                continue;
            }
            let alpha = ls.max_step * 0.5f64.powi((first + c) as i32);
            let m = ws.candidates[c].summary.merit(rho, w_merit);
            if !m.is_finite() {
                continue;
            }
            out.best_merit = out.best_merit.min(m);
            out.projected |= ws.candidates[c].projected.iter().any(|&p| p);
            let armijo = accepts(ls, merit0, m, alpha, descent);
            // FastSLQ's check compares what the value function models: the merit without its
            // `w ISE(g₁)` term (`s₀` predicts the cost of a step that meets the linearised
            // constraints; the ISE left by the rollout's interpolation is not in it).
            let modeled0 = merit0 - w_merit * ws.nominal.summary.ise1;
            let modeled = m - w_merit * ws.candidates[c].summary.ise1;
            let expected = modeled0 - (modeled0 - predicted) * (2.0 * alpha - alpha * alpha);
            let close = !check_prediction
                || (modeled - expected).abs()
                    <= settings.partitions.prediction_tolerance * expected.abs().max(1e-12);
            if armijo && close && m < best {
                best = m;
                out.chosen = Some((Some(c), alpha));
            }
        }
        first += count;
    }
    Ok(out)
}

/// The relative change `|m̂₀ − V̂| / max(|m̂₀|, 1)` the value function predicts for the full
/// step, of the modelled merit `m̂₀ = m₀ − w ISE(g₁)` (`s₀` has no ISE term; `ise_term` is
/// `w ISE(g₁)` of the nominal).
pub(super) fn predicted_change(merit0: f64, ise_term: f64, predicted: f64) -> f64 {
    let modeled0 = merit0 - ise_term;
    (modeled0 - predicted).abs() / modeled0.abs().max(1.0)
}

/// The line search's acceptance test of a step `alpha` whose rollout has the merit `m`:
/// `m ≤ m₀ − c α d + ε |m₀|` with the predicted descent `d = max(0, m₀ − V̂)`, Armijo's
/// constant `c` and the relative slack `ε` ([`LineSearchSettings`]). An infinite `m₀` (an
/// operating-point start, no rollout) accepts any finite `m`.
fn accepts(ls: &LineSearchSettings, merit0: f64, m: f64, alpha: f64, descent: f64) -> bool {
    merit0 == f64::INFINITY
        || m <= merit0 - ls.armijo * alpha * descent + ls.merit_slack * merit0.abs()
}

/// How far above `|m₀| + 1` a line-search candidate's running merit may rise before the
/// candidate counts as diverged.
const DIVERGENCE_FACTOR: f64 = 1e3;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_merit_slack_admits_a_small_rise_and_nothing_more() {
        let mut ls = LineSearchSettings::default();
        let (m0, d) = (10.0, 2.0);
        // Armijo alone: a decrease of at least c α d.
        assert!(accepts(&ls, m0, m0 - 1e-4 * d, 1.0, d));
        assert!(!accepts(&ls, m0, m0 - 0.5e-4 * d, 1.0, d));
        assert!(!accepts(&ls, m0, m0 + 1e-9, 1.0, d));
        ls.merit_slack = 0.02;
        assert!(accepts(&ls, m0, m0 + 0.19, 1.0, d));
        assert!(accepts(&ls, m0, m0 + 0.2 - 1e-4 * d, 1.0, d));
        assert!(!accepts(&ls, m0, m0 + 0.21, 1.0, d));
        // Relative to |m₀| for a negative merit too.
        assert!(accepts(&ls, -m0, -m0 + 0.19, 1.0, d));
        assert!(!accepts(&ls, -m0, -m0 + 0.21, 1.0, d));
        // An operating start accepts any finite merit, a NaN never.
        assert!(accepts(&ls, f64::INFINITY, 1e300, 1.0, 0.0));
        assert!(!accepts(&ls, m0, f64::NAN, 1.0, d));
    }
}
