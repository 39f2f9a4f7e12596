//! FastSLQ (section II-B): the backward pass split into partitions solved at the same time.
//!
//! Partition `p` covers `[τ_p, τ_{p+1}]`. In iteration `k` it integrates its Riccati-like
//! equations backward from a final value taken from the previous iteration's value function of
//! partition `p + 1`, re-evaluated at the current nominal state (the paper's boundary
//! equations): with `δx = x̄ᵏ(τ) − x̄ᵏ⁻¹(τ)` at `τ = τ_{p+1}`,
//!
//! ```text
//! Sᵏ(τ) = Sᵏ⁻¹(τ),   𝐬ᵏ(τ) = 𝐬ᵏ⁻¹(τ) + Sᵏ⁻¹(τ) δx,   𝐬ₑᵏ(τ) = 𝐬ₑᵏ⁻¹(τ),
//! s₀ᵏ(τ) = Vᵏ⁻¹(x̄ᵏ(τ), τ) + Vₑᵏ⁻¹(x̄ᵏ(τ), τ)
//!        = s₀ᵏ⁻¹ + δxᵀ(𝐬ᵏ⁻¹ + 𝐬ₑᵏ⁻¹) + ½ δxᵀ Sᵏ⁻¹ δx,
//! ```
//!
//! the second-order term reused and the first-order terms corrected. Partitions are contiguous
//! ranges of the time grid, so they run on disjoint slices of the value-function storage,
//! split recursively with `rayon::join` (no allocation, deterministic: each partition's work
//! is the same whichever thread runs it).
//!
//! What else runs in parallel is as in SLQ: the LQ approximation over the grid points, the
//! controller update, and the line-search candidates. Each rollout (the forward pass) stays
//! sequential: integrating the dynamics is inherently so, and the line search already runs
//! several rollouts at once.

use super::discrete::{self, DiscreteScratch};
use super::{backward_range, Charges};
use crate::integrate::OdeState;
use crate::integrate::{IntegrationStats, Integrator};
use crate::problem::{ModeSchedule, SwitchedSystem, TerminalQuadratic};
use crate::slq::riccati::{ProjectedLq, RiccatiState};
use crate::slq::BackwardForm;
use crate::slq::{PartitionSettings, SlqSettings, SolverError};
use crate::trajectory::{Trajectory, ValueFunction};
use nalgebra::SVector;
use std::time::Instant;

/// One partition's buffers and bookkeeping.
pub(crate) struct Partition<const NX: usize, const NU: usize> {
    /// Start time `τ_p`.
    pub start: f64,
    /// Index of the rollout segment the partition starts with.
    pub first_segment: usize,
    /// Grid index range `lo..=hi` in the current iteration.
    pub lo: usize,
    pub hi: usize,
    integ: Integrator<RiccatiState<NX>>,
    interp: ProjectedLq<NX, NU>,
    term: TerminalQuadratic<NX>,
    /// Final value for this iteration's integration.
    pub end: RiccatiState<NX>,
    pub stats: IntegrationStats,
    /// Wall time of the partition's last backward integration [ms].
    pub ms: f64,
    error: Option<SolverError>,
    /// The discrete pass's scratch (boxed: six `NX × NX` matrices).
    pub discrete: Box<DiscreteScratch<NX, NU>>,
}

impl<const NX: usize, const NU: usize> Partition<NX, NU> {
    pub fn new(settings: &SlqSettings) -> Self {
        Self {
            start: 0.0,
            first_segment: 0,
            lo: 0,
            hi: 0,
            integ: Integrator::new(settings.backward.clone(), &RiccatiState::default()),
            interp: ProjectedLq::default(),
            term: TerminalQuadratic::default(),
            end: RiccatiState::default(),
            stats: IntegrationStats::default(),
            ms: 0.0,
            error: None,
            discrete: Box::default(),
        }
    }
}

/// Fills `breaks` with the switching times inside `(t0, tf)` (flagged `true`) and, when
/// `partitioned`, the partition start times (flagged `false` unless they are switches), and
/// `starts` with the partition start times (`t0` first; just `t0` when not partitioned).
pub(crate) fn plan(
    settings: &PartitionSettings,
    partitioned: bool,
    schedule: &ModeSchedule,
    t0: f64,
    tf: f64,
    breaks: &mut Vec<(f64, bool)>,
    starts: &mut Vec<f64>,
) {
    breaks.clear();
    breaks.extend(schedule.events_within(t0, tf).map(|t| (t, true)));
    starts.clear();
    starts.push(t0);
    if !partitioned {
        return;
    }
    let count = settings.count;
    if !settings.times.is_empty() {
        starts.extend(settings.times.iter().copied().filter(|&t| t > t0 && t < tf));
    } else if breaks.len() + 1 >= count {
        // At the switches, `k` consecutive modes per partition (the last takes the rest).
        let k = (breaks.len() + 1) / count;
        for i in 1..count {
            starts.push(breaks[i * k - 1].0);
        }
    } else {
        for i in 1..count {
            starts.push(t0 + (tf - t0) * i as f64 / count as f64);
        }
    }
    // Snap starts that (nearly) coincide with a switch onto it; add the others as breaks.
    let snap = 1e-9 * (tf - t0);
    for s in starts.iter_mut().skip(1) {
        match breaks.iter().find(|b| (b.0 - *s).abs() <= snap) {
            Some(b) => *s = b.0,
            None => {
                let at = breaks.partition_point(|b| b.0 < *s);
                breaks.insert(at, (*s, false));
            }
        }
    }
    // Two starts snapped onto one switch (or closer than `snap`) would leave an empty partition.
    starts.dedup_by(|later, earlier| *later - *earlier <= snap);
}

/// Sets each partition's start time and first segment from `starts` and `breaks`.
pub(crate) fn assign<const NX: usize, const NU: usize>(
    parts: &mut [Partition<NX, NU>],
    starts: &[f64],
    breaks: &[(f64, bool)],
) {
    for (p, &s) in parts.iter_mut().zip(starts) {
        p.start = s;
        p.first_segment = if s == starts[0] {
            0
        } else {
            breaks.iter().position(|b| b.0 == s).map_or(0, |j| j + 1)
        };
    }
}

/// Grid ranges of the partitions on the current nominal (from the rollout's segment starts).
pub(crate) fn locate<const NX: usize, const NU: usize>(
    parts: &mut [Partition<NX, NU>],
    segment_starts: &[usize],
    n: usize,
) {
    let count = parts.len();
    for p in 0..count {
        let lo = segment_starts[parts[p].first_segment];
        let hi = if p + 1 < count {
            segment_starts[parts[p + 1].first_segment] - 1
        } else {
            n - 1
        };
        parts[p].lo = lo;
        parts[p].hi = hi;
    }
}

/// Whether `previous` (the last recorded value function) covers every partition boundary,
/// so that a partitioned pass can start from it.
pub(crate) fn boundaries_covered<const NX: usize, const NU: usize>(
    parts: &[Partition<NX, NU>],
    previous: &ValueFunction<NX>,
) -> bool {
    parts.iter().skip(1).all(|p| previous.covers(p.start))
}

/// Final values of every partition: the last one's is `last` (the final value at `t_f`), the
/// others' the previous value function `previous` at the next partition's start, corrected to
/// the current nominal state (module docs). `cost_to_go(k)` is the current nominal's
/// cost-to-go at grid point `k`: the backward pass integrates `s₀` without it. `previous` may
/// come from the previous iteration or, in the MPC, from the previous solve on an earlier,
/// shorter or longer horizon: it is evaluated by time, not by grid index.
pub(crate) fn boundary_values<const NX: usize, const NU: usize>(
    parts: &mut [Partition<NX, NU>],
    traj: &Trajectory<NX, NU>,
    previous: &ValueFunction<NX>,
    last: &RiccatiState<NX>,
    correct: bool,
    cost_to_go: impl Fn(usize) -> f64,
) {
    let count = parts.len();
    for p in 0..count {
        if p + 1 == count {
            parts[p].end.copy_from(last);
            continue;
        }
        let (head, tail) = parts.split_at_mut(p + 1);
        let next = &tail[0];
        let (x_prev, s_mat, s, se, s0) = previous.expansion_at(next.start);
        let dx = if correct {
            traj.states[next.lo] - x_prev
        } else {
            SVector::zeros()
        };
        let end = &mut head[p].end;
        end.s_mat = s_mat;
        end.s = s + s_mat * dx;
        end.se = se;
        end.s0 = s0 + dx.dot(&(s + se)) + 0.5 * dx.dot(&(s_mat * dx)) - cost_to_go(next.lo);
    }
}

/// The largest relative difference between the gradient `𝐬 + 𝐬ₑ` each partition's
/// integration started from and the one the next partition computed at the same grid point.
pub(crate) fn boundary_mismatch<const NX: usize, const NU: usize>(
    parts: &[Partition<NX, NU>],
    value: &[RiccatiState<NX>],
) -> f64 {
    let mut worst: f64 = 0.0;
    for w in parts.windows(2) {
        let assumed = w[0].end.s + w[0].end.se;
        let actual = &value[w[1].lo];
        let actual = actual.s + actual.se;
        worst = worst.max((assumed - actual).abs().max() / actual.abs().max().max(1.0));
    }
    worst
}

/// Integrates every partition backward from its final value, in parallel. `value` holds the
/// grid points `offset..` and exactly covers `parts`.
pub(crate) fn run<Sys, const NX: usize, const NU: usize>(
    charges: &Charges<'_, Sys, NX>,
    traj: &Trajectory<NX, NU>,
    proj: &[ProjectedLq<NX, NU>],
    parts: &mut [Partition<NX, NU>],
    value: &mut [RiccatiState<NX>],
    offset: usize,
    form: BackwardForm,
) -> Result<IntegrationStats, SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    run_recursive(charges, traj, proj, parts, value, offset, form);
    let mut stats = IntegrationStats::default();
    for p in parts.iter_mut() {
        if let Some(e) = p.error.take() {
            return Err(e);
        }
        stats += p.stats;
    }
    Ok(stats)
}

fn run_recursive<Sys, const NX: usize, const NU: usize>(
    charges: &Charges<'_, Sys, NX>,
    traj: &Trajectory<NX, NU>,
    proj: &[ProjectedLq<NX, NU>],
    parts: &mut [Partition<NX, NU>],
    value: &mut [RiccatiState<NX>],
    offset: usize,
    form: BackwardForm,
) where
    Sys: SwitchedSystem<NX, NU>,
{
    if let [p] = parts {
        let clock = Instant::now();
        let Partition {
            lo,
            hi,
            integ,
            interp,
            term,
            end,
            discrete,
            ..
        } = p;
        let result = match form {
            BackwardForm::Adaptive => backward_range(
                charges, traj, proj, value, integ, interp, term, *lo, *hi, end,
            ),
            BackwardForm::Discrete => {
                discrete::backward_range(charges, traj, proj, value, discrete, term, *lo, *hi, end)
            }
        };
        match result {
            Ok(stats) => {
                p.stats = stats;
                p.error = None;
            }
            Err(e) => p.error = Some(e),
        }
        p.ms = clock.elapsed().as_secs_f64() * 1e3;
        return;
    }
    let mid = parts.len() / 2;
    let split = parts[mid].lo - offset;
    let (vl, vr) = value.split_at_mut(split);
    let (pl, pr) = parts.split_at_mut(mid);
    rayon::join(
        || run_recursive(charges, traj, proj, pl, vl, offset, form),
        || run_recursive(charges, traj, proj, pr, vr, offset + split, form),
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::Mode;

    #[test]
    fn plans_partitions_at_switches_or_in_equal_parts() {
        let (mut breaks, mut starts) = (Vec::new(), Vec::new());
        let s = PartitionSettings::default();
        // No switches: four equal parts.
        plan(
            &s,
            true,
            &ModeSchedule::single(),
            0.0,
            8.0,
            &mut breaks,
            &mut starts,
        );
        assert_eq!(starts, vec![0.0, 2.0, 4.0, 6.0]);
        assert_eq!(breaks, vec![(2.0, false), (4.0, false), (6.0, false)]);
        // Eight modes: two per partition, at the switches.
        let modes = (0..8).map(Mode).collect();
        let sched = ModeSchedule::new(modes, (1..8).map(|i| i as f64).collect()).unwrap();
        plan(&s, true, &sched, 0.0, 8.0, &mut breaks, &mut starts);
        assert_eq!(starts, vec![0.0, 2.0, 4.0, 6.0]);
        assert!(breaks.iter().all(|b| b.1) && breaks.len() == 7);
        // User times; not partitioned.
        let user = PartitionSettings {
            times: vec![1.5, 3.0, 9.0],
            ..s.clone()
        };
        plan(&user, true, &sched, 0.0, 8.0, &mut breaks, &mut starts);
        assert_eq!(starts, vec![0.0, 1.5, 3.0]);
        assert!(breaks.contains(&(1.5, false)) && breaks.contains(&(3.0, true)));
        plan(&s, false, &sched, 0.0, 8.0, &mut breaks, &mut starts);
        assert_eq!(starts, vec![0.0]);
        assert_eq!(breaks.len(), 7);
    }
}
