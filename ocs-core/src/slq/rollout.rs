//! The forward pass: integrating the system under a control law, interval by interval, with
//! the inequality projection of the paper and the cost and constraint quadratures.

use super::junction::{self, JunctionScratch};
use super::multipliers::{phr, Multipliers};
use super::{InequalityMethod, SlqSettings, SolverError};
use crate::integrate::{
    scaled_error_slice, IntegrationStats, Integrator, IntegratorError, OdeState,
};
use crate::problem::{Mode, ModeSchedule, ModelError, SwitchedSystem};
use crate::slq::riccati::ControllerUpdate;
use crate::trajectory::{
    lerp_affine, locate, project_onto_inequalities, FinalValue, Policy, ProjectionBuffers,
    Trajectory,
};
use nalgebra::SVector;
use std::cell::Cell;

/// State and running quadratures of a rollout.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Augmented<const NX: usize> {
    pub x: SVector<f64, NX>,
    /// `∫ L dt`.
    pub cost: f64,
    /// `∫ μ B(h) dt` with the relaxed barrier; `∫ νᵀg₂ + Σψ(h, λ) dt` with the augmented
    /// Lagrangian: the constraint terms of the merit besides the penalties.
    pub barrier: f64,
    /// `∫ ‖g₁‖² dt`.
    pub ise1: f64,
    /// `∫ ‖g₂‖² dt`.
    pub ise2: f64,
    /// `∫ Σ min(0, hᵢ)² dt` (augmented-Lagrangian inequalities only).
    pub ise3: f64,
}

impl<const NX: usize> Default for Augmented<NX> {
    fn default() -> Self {
        Self {
            x: SVector::zeros(),
            cost: 0.0,
            barrier: 0.0,
            ise1: 0.0,
            ise2: 0.0,
            ise3: 0.0,
        }
    }
}

impl<const NX: usize> OdeState for Augmented<NX> {
    fn set_zero(&mut self) {
        *self = Self::default();
    }
    fn copy_from(&mut self, o: &Self) {
        *self = o.clone();
    }
    fn axpy(&mut self, a: f64, o: &Self) {
        self.x.axpy(a, &o.x, 1.0);
        self.cost += a * o.cost;
        self.barrier += a * o.barrier;
        self.ise1 += a * o.ise1;
        self.ise2 += a * o.ise2;
        self.ise3 += a * o.ise3;
    }
    /// Only the state steers the step size: the quadratures follow the same steps at 5th
    /// order and must not shrink them (a cost can be large where the state is smooth).
    fn scaled_error(&self, y0: &Self, y1: &Self, atol: f64, rtol: f64) -> (f64, usize) {
        (
            scaled_error_slice(
                self.x.as_slice(),
                y0.x.as_slice(),
                y1.x.as_slice(),
                atol,
                rtol,
            ),
            NX,
        )
    }
    fn is_finite(&self) -> bool {
        self.x.iter().all(|v| v.is_finite()) && self.cost.is_finite() && self.barrier.is_finite()
    }
}

/// A control law a rollout follows.
pub(crate) enum Control<'a, const NX: usize, const NU: usize> {
    /// `u = 0`.
    Zero,
    /// A stored policy.
    Policy(&'a Policy<NX, NU>),
    /// The SLQ step `u = ū + lₑ + αl + L(x − x̄)` on the nominal grid, with `ū + lₑ + αl`,
    /// `x̄` and `L` each interpolated linearly in time: exactly the law of the [`Policy`] the
    /// solver records for the step, so that the policy replays the rollout.
    Step {
        times: &'a [f64],
        /// The nominal states `x̄` at the grid points.
        states: &'a [SVector<f64, NX>],
        update: &'a [ControllerUpdate<NX, NU>],
        alpha: f64,
    },
}

impl<const NX: usize, const NU: usize> Control<'_, NX, NU> {
    #[inline]
    pub fn input(&self, t: f64, x: &SVector<f64, NX>, left: bool) -> SVector<f64, NU> {
        match self {
            Control::Zero => SVector::zeros(),
            Control::Policy(p) => p.input(t, x, left),
            Control::Step {
                times,
                states,
                update,
                alpha,
            } => {
                let (i, w) = locate(times, t, left);
                let j = (i + 1).min(times.len() - 1);
                let (a, b) = (&update[i], &update[j]);
                // The same arithmetic as `Policy::input` on the recorded `ū + lₑ + αl`.
                lerp_affine(
                    &(a.ff + a.l * *alpha),
                    &(b.ff + b.l * *alpha),
                    &a.gain,
                    &b.gain,
                    &states[i],
                    &states[j],
                    w,
                    x,
                )
            }
        }
    }
}

/// What a rollout produced besides its trajectory.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RolloutSummary {
    /// Cost: running cost integral plus terminal costs.
    pub cost: f64,
    /// Barrier integral (relaxed barrier method).
    pub barrier: f64,
    /// ISE of the state-input equalities.
    pub ise1: f64,
    /// ISE of the state-only equalities.
    pub ise2: f64,
    /// ISE of the inequality violation (augmented-Lagrangian inequalities only).
    pub ise3: f64,
    /// `Σ‖c‖²` of the state-only equalities' junction conditions (augmented-Lagrangian
    /// state-only equalities only; see [`junction`]).
    pub junction: f64,
    /// Integration counts.
    pub stats: IntegrationStats,
    /// Wall time [s].
    pub seconds: f64,
}

impl<const NX: usize, const NU: usize> Rollout<NX, NU> {
    /// Nominal merit-to-go from grid point `k` without terminal costs:
    /// `∫_{t_k}^{t_f} (L + μB + ½ρ‖g₂‖²) dt`.
    pub fn running_to_go(&self, k: usize, rho: f64) -> f64 {
        let n = self.cum_running.len() - 1;
        (self.cum_running[n] - self.cum_running[k])
            + 0.5 * rho * (self.cum_ise2[n] - self.cum_ise2[k])
    }
}

impl RolloutSummary {
    /// `cost + barrier + ½ρ ISE(g₂) + w ISE(g₁)`.
    pub fn merit(&self, rho: f64, w: f64) -> f64 {
        self.cost + self.barrier + 0.5 * rho * self.ise2 + w * self.ise1
    }
}

/// Buffers of one rollout, allocated once.
pub(crate) struct Rollout<const NX: usize, const NU: usize> {
    pub traj: Trajectory<NX, NU>,
    /// Running cost and barrier integrated from `t0` to each grid point (no terminal costs).
    pub cum_running: Vec<f64>,
    /// `∫ ‖g₂‖²` from `t0` to each grid point.
    pub cum_ise2: Vec<f64>,
    /// Whether the input at each grid point was projected onto the inequalities.
    pub projected: Vec<bool>,
    /// Grid index of the first point of each segment (between consecutive breaks).
    pub segment_starts: Vec<usize>,
    pub summary: RolloutSummary,
    /// Projection passes instead of the settings' (a replayed policy brings its own).
    pub projection_passes: Option<usize>,
    /// The rollout stops with `IntegratorError::Diverged` once `∫ L + μB + ‖g₁‖² + ‖g₂‖²`
    /// exceeds this (∞ but in the line search).
    pub merit_bound: f64,
    integ: Integrator<Augmented<NX>>,
    buffers: ProjectionBuffers,
    /// Multiplier values at one time.
    scratch: Vec<f64>,
    /// Junction evaluations (boxed: a few state-sized matrices).
    junction: Box<JunctionScratch<NX, NU>>,
    /// Grid points of the current segment whose input is still to be evaluated.
    pending: Vec<usize>,
}

/// One evaluation of the control law inside the right side, with where it was made.
#[derive(Clone, Copy)]
struct StageInput<const NX: usize, const NU: usize> {
    t: f64,
    left: bool,
    x: SVector<f64, NX>,
    u: SVector<f64, NU>,
    projected: bool,
}

impl<const NX: usize, const NU: usize> Default for StageInput<NX, NU> {
    fn default() -> Self {
        Self {
            t: f64::NAN,
            left: false,
            x: SVector::zeros(),
            u: SVector::zeros(),
            projected: false,
        }
    }
}

impl<const NX: usize, const NU: usize> Rollout<NX, NU> {
    pub fn new(settings: &SlqSettings, inequality_capacity: usize) -> Self {
        Self {
            traj: Trajectory::default(),
            cum_running: Vec::new(),
            cum_ise2: Vec::new(),
            projected: Vec::new(),
            segment_starts: Vec::new(),
            summary: RolloutSummary::default(),
            integ: Integrator::new(settings.forward.clone(), &Augmented::default()),
            projection_passes: None,
            merit_bound: f64::INFINITY,
            buffers: ProjectionBuffers::with_capacity::<NX, NU>(inequality_capacity),
            scratch: vec![0.0; inequality_capacity.max(NX)],
            junction: Box::default(),
            pending: Vec::with_capacity(8),
        }
    }
}

/// A model function's non-finite value at a finite state, as the solver's error.
fn non_finite(function: &'static str, t: f64, mode: Mode) -> SolverError {
    SolverError::Model(ModelError::NonFinite { function, t, mode })
}

/// The relaxed barrier `B(h)` and its first two derivatives (see [`InequalityMethod`]).
#[inline]
pub(crate) fn relaxed_barrier(h: f64, delta: f64) -> (f64, f64, f64) {
    if h > delta {
        (-h.ln(), -1.0 / h, 1.0 / (h * h))
    } else {
        let z = (h - 2.0 * delta) / delta;
        (
            0.5 * (z * z - 1.0) - delta.ln(),
            (h - 2.0 * delta) / (delta * delta),
            1.0 / (delta * delta),
        )
    }
}

/// Everything a rollout needs to know about the horizon.
#[derive(Clone, Copy)]
pub(crate) struct Horizon<'a, const NX: usize> {
    pub schedule: &'a ModeSchedule,
    pub t0: f64,
    pub tf: f64,
    /// Times inside `(t0, tf)` where the integration stops, and whether each is a switch.
    pub breaks: &'a [(f64, bool)],
    /// Value charged at `tf` besides the last mode's terminal cost (the MPC's terminal value).
    pub final_value: Option<&'a FinalValue<NX>>,
    /// The augmented-Lagrangian terms, when a constraint method uses them.
    pub lagrangian: Option<Lagrangian<'a>>,
}

/// The multipliers and penalties of the augmented-Lagrangian methods.
#[derive(Clone, Copy)]
pub(crate) struct Lagrangian<'a> {
    pub multipliers: &'a Multipliers,
    /// ρ of the state-only equalities, if they use the augmented Lagrangian.
    pub state_rho: Option<f64>,
    /// ρ of the inequalities, if they use the augmented Lagrangian.
    pub ineq_rho: Option<f64>,
}

impl Lagrangian<'_> {
    /// The junction terms of the state-only equalities along `traj` and their `Σ‖c‖²` (zero
    /// unless they use the augmented Lagrangian).
    pub fn junctions<Sys, const NX: usize, const NU: usize>(
        &self,
        sys: &Sys,
        traj: &Trajectory<NX, NU>,
        scratch: &mut JunctionScratch<NX, NU>,
    ) -> Result<(f64, f64), ModelError>
    where
        Sys: SwitchedSystem<NX, NU>,
    {
        match self.state_rho {
            Some(rho) => junction::terms(sys, traj, self.multipliers, rho, scratch, None),
            None => Ok((0.0, 0.0)),
        }
    }

    /// The running merit terms `νᵀg₂ + Σ ψ(hᵢ, λᵢ)` (the `½ρ‖g₂‖²` part is the merit's
    /// penalty on the ISE) and the squared inequality violation `Σ min(0, hᵢ)²` at one
    /// point; `g2` holds the `n2` state-equality values.
    #[allow(clippy::too_many_arguments)]
    pub fn running<Sys, const NX: usize, const NU: usize>(
        &self,
        sys: &Sys,
        mode: Mode,
        t: f64,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
        left: bool,
        g2: &SVector<f64, NX>,
        n2: usize,
        buffers: &mut ProjectionBuffers,
        scratch: &mut [f64],
    ) -> Result<(f64, f64), ModelError>
    where
        Sys: SwitchedSystem<NX, NU>,
    {
        let (mut extra, mut violation) = (0.0, 0.0);
        if self.state_rho.is_some() {
            self.multipliers.state_at(t, left, scratch);
            extra += scratch
                .iter()
                .zip(g2.iter())
                .take(n2)
                .map(|(nu, g)| nu * g)
                .sum::<f64>();
        }
        if let Some(rho) = self.ineq_rho {
            let n = sys.inequality(mode, t, x, u, &mut buffers.h)?;
            self.multipliers.ineq_at(t, left, scratch);
            for (&h, &lambda) in buffers.h.iter().zip(scratch.iter()).take(n) {
                if !h.is_finite() {
                    return Err(ModelError::NonFinite {
                        function: "inequality",
                        t,
                        mode,
                    });
                }
                extra += phr(h, lambda, rho).0;
                violation += h.min(0.0).powi(2);
            }
        }
        Ok((extra, violation))
    }
}

impl<const NX: usize> Horizon<'_, NX> {
    /// Number of segments (between consecutive breaks).
    pub fn segments(&self) -> usize {
        self.breaks.len() + 1
    }

    /// Segment `seg`: start, end, whether a mode ends at its end (a switch or `tf`), and its
    /// mode.
    pub fn segment(&self, seg: usize) -> (f64, f64, bool, Mode) {
        let a = if seg == 0 {
            self.t0
        } else {
            self.breaks[seg - 1].0
        };
        let (b, mode_ends) = if seg + 1 == self.segments() {
            (self.tf, true)
        } else {
            self.breaks[seg]
        };
        (a, b, mode_ends, self.schedule.mode_at(a))
    }
}

/// Integrates the system from `(t0, x0)` to `tf` under `control` into `ro`.
pub(crate) fn rollout<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    horizon: &Horizon<'_, NX>,
    x0: &SVector<f64, NX>,
    control: &Control<'_, NX, NU>,
    settings: &SlqSettings,
    ro: &mut Rollout<NX, NU>,
) -> Result<(), SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    rollout_observed(sys, horizon, x0, control, settings, ro, |_, _, _| {})
}

/// [`rollout`], calling `finished(traj, projected, k)` once for every grid point `k`, as soon
/// as it is final (state, input, projection flag, `mode_ends`): the solver starts its LQ model
/// while the rollout goes on. An interior point whose input the integrator's last stage gave
/// is final when recorded; the others (a segment's first point, its last, and any input
/// computed again) when their segment ends.
pub(crate) fn rollout_observed<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    horizon: &Horizon<'_, NX>,
    x0: &SVector<f64, NX>,
    control: &Control<'_, NX, NU>,
    settings: &SlqSettings,
    ro: &mut Rollout<NX, NU>,
    mut finished: impl FnMut(&Trajectory<NX, NU>, &[bool], usize),
) -> Result<(), SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let start = std::time::Instant::now();
    let Rollout {
        traj,
        cum_running,
        cum_ise2,
        projected,
        segment_starts,
        summary,
        integ,
        buffers,
        projection_passes,
        scratch,
        merit_bound,
        junction,
        pending,
    } = ro;
    projected.clear();
    segment_starts.clear();
    integ.reset();
    traj.clear();
    cum_running.clear();
    cum_ise2.clear();
    *summary = RolloutSummary::default();
    let passes = projection_passes.unwrap_or(match settings.inequality {
        InequalityMethod::Projection { max_passes } => max_passes,
        InequalityMethod::RelaxedBarrier { .. } | InequalityMethod::AugmentedLagrangian { .. } => 0,
    });
    let barrier = settings.inequality.barrier();
    let mut y = Augmented {
        x: *x0,
        ..Default::default()
    };
    let mut g1 = SVector::<f64, NU>::zeros();
    let mut g2 = SVector::<f64, NX>::zeros();
    let mut terminal = 0.0;
    // The right side's last input, for the recorded points: the adaptive integrator's last
    // stage of an accepted step (FSAL) is the step's end point, so its input is the one the
    // grid records there (reused only when time, state and side match bit for bit).
    let last_input = Cell::new(StageInput::<NX, NU>::default());
    for seg in 0..horizon.segments() {
        let (a, b, switch_at_end, mode) = horizon.segment(seg);
        let first = traj.len();
        segment_starts.push(first);
        traj.push(a, y.x, SVector::zeros(), mode, false);
        projected.push(false);
        pending.clear();
        pending.push(first);
        cum_running.push(y.cost + y.barrier);
        cum_ise2.push(y.ise2);
        let mut rhs =
            |t: f64, y: &Augmented<NX>, dy: &mut Augmented<NX>| -> Result<(), SolverError> {
                let left = t >= b;
                let mut u = control.input(t, &y.x, left);
                let projected = passes > 0
                    && project_onto_inequalities(sys, mode, t, &y.x, &mut u, passes, buffers)?;
                last_input.set(StageInput {
                    t,
                    left,
                    x: y.x,
                    u,
                    projected,
                });
                let (f, l, n1) = sys.rollout_terms(mode, t, &y.x, &u, &mut g1)?;
                dy.x = f;
                dy.cost = l;
                // At a finite state, name the function that broke (the integrator alone would
                // only see a non-finite state at the trial step's end).
                if y.x.iter().all(|v| v.is_finite()) {
                    if !dy.x.iter().all(|v| v.is_finite()) {
                        return Err(non_finite("flow", t, mode));
                    }
                    if !dy.cost.is_finite() {
                        return Err(non_finite("running_cost", t, mode));
                    }
                }
                dy.ise1 = g1.rows(0, n1).norm_squared();
                let n2 = sys.state_equality(mode, t, &y.x, &mut g2)?;
                dy.ise2 = g2.rows(0, n2).norm_squared();
                dy.barrier = 0.0;
                dy.ise3 = 0.0;
                if let Some((mu, delta)) = barrier {
                    let n = sys.inequality(mode, t, &y.x, &u, &mut buffers.h)?;
                    for i in 0..n {
                        dy.barrier += mu * relaxed_barrier(buffers.h[i], delta).0;
                    }
                }
                if let Some(al) = &horizon.lagrangian {
                    let (extra, violation) =
                        al.running(sys, mode, t, &y.x, &u, t >= b, &g2, n2, buffers, scratch)?;
                    dy.barrier += extra;
                    dy.ise3 = violation;
                }
                Ok(())
            };
        let bound = *merit_bound;
        let stats = integ.integrate(&mut rhs, a, &mut y, b, |t, y| {
            let last = last_input.get();
            let same = last.t.to_bits() == t.to_bits()
                && last.left == (t >= b)
                && last
                    .x
                    .iter()
                    .zip(y.x.iter())
                    .all(|(p, q)| p.to_bits() == q.to_bits());
            if same {
                traj.push(t, y.x, last.u, mode, false);
                projected.push(last.projected);
                if t < b {
                    // Final: neither the segment's end nor an input to compute again.
                    finished(traj, projected, traj.len() - 1);
                }
            } else {
                traj.push(t, y.x, SVector::zeros(), mode, false);
                projected.push(false);
                pending.push(traj.len() - 1);
            }
            cum_running.push(y.cost + y.barrier);
            cum_ise2.push(y.ise2);
            // A candidate whose running merit already exceeds the bound cannot be accepted:
            // stop it here rather than integrate a diverging state to the step limit.
            let running = y.cost + y.barrier + y.ise1 + y.ise2;
            if running > bound {
                return Err(SolverError::Forward(IntegratorError::Diverged {
                    t,
                    value: running,
                    bound,
                }));
            }
            Ok(())
        })?;
        summary.stats += stats;
        let last = traj.len() - 1;
        traj.mode_ends[last] = switch_at_end;
        // Inputs at the recorded points, the right side at the start, the left limit at the end:
        // those the right side did not leave, and any whose side the step end got wrong (the
        // right side takes the left limit from `t ≥ b`, the grid at its last point).
        for k in first + 1..=last {
            if (traj.times[k] >= b) != (k == last) && !pending.contains(&k) {
                pending.push(k);
            }
        }
        for &k in pending.iter() {
            let t = traj.times[k];
            let x = traj.states[k];
            let mut u = control.input(t, &x, k == last);
            let changed =
                passes > 0 && project_onto_inequalities(sys, mode, t, &x, &mut u, passes, buffers)?;
            traj.inputs[k] = u;
            projected[k] = changed;
        }
        if switch_at_end {
            terminal += sys.terminal_cost(mode, b, &y.x);
        }
        for k in first..=last {
            // The points not announced while recording (see there).
            if traj.times[k] >= b || pending.contains(&k) {
                finished(traj, projected, k);
            }
        }
    }
    if let Some(v) = horizon.final_value {
        terminal += v.value(&y.x);
    }
    let (junction_terms, junction_violation) = match &horizon.lagrangian {
        Some(al) => al.junctions(sys, traj, junction)?,
        None => (0.0, 0.0),
    };
    *summary = RolloutSummary {
        cost: y.cost + terminal,
        barrier: y.barrier + junction_terms,
        ise1: y.ise1,
        ise2: y.ise2,
        ise3: y.ise3,
        junction: junction_violation,
        stats: summary.stats,
        seconds: start.elapsed().as_secs_f64(),
    };
    Ok(())
}

/// A nominal that holds `x0` with the inputs `input(t, mode)`, on a uniform grid of at most
/// `forward.max_step` per segment, without integrating the dynamics (an operating-point
/// start: the first LQ model then carries the dynamics bias `f(x0, ū)`).
pub(crate) fn operating_nominal<Sys, const NX: usize, const NU: usize>(
    sys: &Sys,
    horizon: &Horizon<'_, NX>,
    x0: &SVector<f64, NX>,
    input: &(dyn Fn(f64, Mode) -> SVector<f64, NU> + Sync),
    settings: &SlqSettings,
    ro: &mut Rollout<NX, NU>,
) -> Result<(), SolverError>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let Rollout {
        traj,
        cum_running,
        cum_ise2,
        projected,
        segment_starts,
        summary,
        buffers,
        scratch,
        junction,
        ..
    } = ro;
    traj.clear();
    cum_running.clear();
    cum_ise2.clear();
    projected.clear();
    segment_starts.clear();
    let mut g1 = SVector::<f64, NU>::zeros();
    let mut g2 = SVector::<f64, NX>::zeros();
    let barrier = settings.inequality.barrier();
    let (mut running, mut ise1, mut ise2, mut terminal) = (0.0, 0.0, 0.0, 0.0);
    let mut previous: Option<(f64, f64, f64, f64)> = None;
    for seg in 0..horizon.segments() {
        let (a, b, switch_at_end, mode) = horizon.segment(seg);
        segment_starts.push(traj.len());
        // The held state is evaluated on a grid of `forward.max_step`, bounded like any
        // integration by `forward.max_steps` (a tiny step would build a huge grid).
        let steps = ((b - a) / settings.forward.max_step).ceil().max(1.0);
        if steps > settings.forward.max_steps as f64 {
            return Err(SolverError::Forward(IntegratorError::TooManySteps {
                t: a,
                steps: settings.forward.max_steps,
            }));
        }
        let steps = steps as usize;
        for i in 0..=steps {
            let t = if i == steps {
                b
            } else {
                a + (b - a) * i as f64 / steps as f64
            };
            let u = input(t, mode);
            let l = sys.running_cost(mode, t, x0, &u);
            if !l.is_finite() {
                return Err(non_finite("running_cost", t, mode));
            }
            let n1 = sys.state_input_equality(mode, t, x0, &u, &mut g1)?;
            let n2 = sys.state_equality(mode, t, x0, &mut g2)?;
            let mut bar = 0.0;
            if let Some((mu, delta)) = barrier {
                let n = sys.inequality(mode, t, x0, &u, &mut buffers.h)?;
                for j in 0..n {
                    bar += mu * relaxed_barrier(buffers.h[j], delta).0;
                }
            }
            if let Some(al) = &horizon.lagrangian {
                let left = i == steps;
                bar += al
                    .running(sys, mode, t, x0, &u, left, &g2, n2, buffers, scratch)?
                    .0;
            }
            let (e1, e2) = (g1.rows(0, n1).norm_squared(), g2.rows(0, n2).norm_squared());
            if let Some((tp, lp, e1p, e2p)) = previous.filter(|_| i > 0) {
                let dt = t - tp;
                running += 0.5 * dt * (lp + l + bar);
                ise1 += 0.5 * dt * (e1p + e1);
                ise2 += 0.5 * dt * (e2p + e2);
            }
            previous = Some((t, l + bar, e1, e2));
            traj.push(t, *x0, u, mode, i == steps && switch_at_end);
            cum_running.push(running);
            cum_ise2.push(ise2);
            projected.push(false);
        }
        if switch_at_end {
            terminal += sys.terminal_cost(mode, b, x0);
        }
    }
    if let Some(v) = horizon.final_value {
        terminal += v.value(x0);
    }
    let (junction_terms, junction_violation) = match &horizon.lagrangian {
        Some(al) => al.junctions(sys, traj, junction)?,
        None => (0.0, 0.0),
    };
    *summary = RolloutSummary {
        cost: running + terminal,
        barrier: junction_terms,
        ise1,
        ise2,
        junction: junction_violation,
        ..Default::default()
    };
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::relaxed_barrier;

    #[test]
    fn relaxed_barrier_is_c2_at_the_threshold() {
        let d = 0.01;
        let (a, da, dda) = relaxed_barrier(d * (1.0 + 1e-12), d);
        let (b, db, ddb) = relaxed_barrier(d, d);
        assert!((a - b).abs() < 1e-9 && (da - db).abs() < 1e-6 && (dda - ddb).abs() / dda < 1e-9);
        // Derivatives against finite differences on both branches.
        for h in [-0.05, 0.003, 0.5] {
            let e = 1e-7;
            let (_, d1, d2) = relaxed_barrier(h, d);
            let fd1 = (relaxed_barrier(h + e, d).0 - relaxed_barrier(h - e, d).0) / (2.0 * e);
            let fd2 = (relaxed_barrier(h + e, d).1 - relaxed_barrier(h - e, d).1) / (2.0 * e);
            assert!((d1 - fd1).abs() < 1e-5 * d1.abs().max(1.0), "h={h}");
            assert!((d2 - fd2).abs() < 1e-4 * d2.abs().max(1.0), "h={h}");
        }
    }
}
