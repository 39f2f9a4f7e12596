//! ODE integrators: adaptive Dormand-Prince 5(4) and fixed-step RK4, by Butcher tableau.
//!
//! An [`Integrator`] is a value that owns its stage buffers (allocated once from a template
//! state) and integrates `ẏ = f(t, y)` from `t₀` to `t₁` in either direction, landing exactly
//! on `t₁`. Switching times are hit exactly by integrating mode interval by mode interval; the
//! state is continuous across them because the caller starts the next interval from where the
//! last one ended. Every accepted step is reported to a callback: those steps form the solver's
//! time grid.
//!
//! Error control (adaptive methods) uses the RMS norm of the embedded estimate scaled by
//! `atol + rtol · max(|y₀|, |y₁|)` entry-wise; a step is accepted when the norm is ≤ 1 and the
//! next step is `h · clamp(0.9 · err^(−1/5), 0.2, 5)`.

mod tableau;

pub use tableau::{dormand_prince_54, rk4, ButcherTableau};

use nalgebra::SVector;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why an integration stopped.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum IntegratorError {
    /// The adaptive step fell below the minimum step without meeting the tolerance.
    #[error("step size {h:e} fell below the minimum at t = {t:e}")]
    StepSizeTooSmall {
        /// Time reached.
        t: f64,
        /// The rejected step.
        h: f64,
    },
    /// More steps than the limit.
    #[error("more than {steps} steps needed (stopped at t = {t:e})")]
    TooManySteps {
        /// Time reached.
        t: f64,
        /// The step limit.
        steps: usize,
    },
    /// The state became NaN or infinite.
    #[error("the state became non-finite at t = {t:e}")]
    NonFiniteState {
        /// Time of the non-finite state.
        t: f64,
    },
    /// A quantity the caller bounds left its bound (a line-search candidate whose running
    /// merit already exceeds what any acceptable step may cost).
    #[error("diverged at t = {t:e}: {value:e} exceeds the bound {bound:e}")]
    Diverged {
        /// Time reached.
        t: f64,
        /// The bounded quantity.
        value: f64,
        /// Its bound.
        bound: f64,
    },
    /// The integrator's settings are invalid (e.g. a zero or negative fixed step).
    #[error("invalid integrator setting `{field}`: {reason}")]
    InvalidSettings {
        /// The field.
        field: &'static str,
        /// What it must be.
        reason: &'static str,
    },
}

/// Integration method.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Adaptive Dormand-Prince 5(4).
    DormandPrince54,
    /// Classical RK4 with a fixed step (the largest ≤ `fixed_step` that divides the interval).
    Rk4,
}

/// How the adaptive method chooses its step sizes.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepControl {
    /// `h · clamp(0.9 · err^(−1/5), 0.2, 5)` after every step; a call starts from the last
    /// call's final step size (after [`Integrator::reset`], from a tenth of the span).
    #[default]
    Standard,
    /// For step sizes bound by stability rather than accuracy, as in a closed loop whose
    /// feedback gains grow near the end of an interval: the step after a rejected one does
    /// not grow (Hairer, Nørsett & Wanner, *Solving ODEs I*, II.4), so that the step size
    /// does not alternate between accepted steps and rejected steps 2–5× larger, and every
    /// call starts from a tenth of its span (at most `max_step`) instead of the last call's
    /// final step, which such an interval ends small.
    Cautious,
}

/// Integrator settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IntegratorSettings {
    /// Method. Default Dormand-Prince 5(4).
    pub method: Method,
    /// Absolute tolerance (adaptive). Default 1e-7.
    pub abs_tol: f64,
    /// Relative tolerance (adaptive). Default 1e-5.
    pub rel_tol: f64,
    /// Largest step \[s\]. Bounds the grid spacing: the LQ model is interpolated linearly between
    /// grid points, so this sets how well the backward pass sees the problem (on the cartpole
    /// a 0.05 s grid stalls SLQ at a worse cost than 0.01 s). Default 0.01.
    pub max_step: f64,
    /// Smallest adaptive step before giving up \[s\]. Default 1e-10.
    pub min_step: f64,
    /// Step of the fixed-step method \[s\]. Default 0.01.
    pub fixed_step: f64,
    /// Most steps (accepted and rejected) per integration call. Default 100 000.
    pub max_steps: usize,
    /// Step-size control of the adaptive method. Default [`StepControl::Standard`].
    pub step_control: StepControl,
}

impl Default for IntegratorSettings {
    fn default() -> Self {
        Self {
            method: Method::DormandPrince54,
            abs_tol: 1e-7,
            rel_tol: 1e-5,
            max_step: 0.01,
            min_step: 1e-10,
            fixed_step: 0.01,
            max_steps: 100_000,
            step_control: StepControl::Standard,
        }
    }
}

impl IntegratorSettings {
    /// The first invalid field, by name, with the reason.
    pub fn invalid_field(&self) -> Option<(&'static str, &'static str)> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.abs_tol) {
            return Some(("abs_tol", "must be finite and > 0"));
        }
        if !pos(self.rel_tol) {
            return Some(("rel_tol", "must be finite and > 0"));
        }
        if !pos(self.max_step) {
            return Some(("max_step", "must be finite and > 0"));
        }
        if !pos(self.min_step) || self.min_step > self.max_step {
            return Some(("min_step", "must be > 0 and ≤ max_step"));
        }
        if !pos(self.fixed_step) {
            return Some(("fixed_step", "must be finite and > 0"));
        }
        if self.max_steps == 0 {
            return Some(("max_steps", "must be ≥ 1"));
        }
        None
    }
}

/// A state an integrator can propagate: a vector space with an error norm.
pub trait OdeState: Clone + Send + Sync {
    /// Sets every entry to zero.
    fn set_zero(&mut self);
    /// `self ← other`.
    fn copy_from(&mut self, other: &Self);
    /// `self ← self + a · x`.
    fn axpy(&mut self, a: f64, x: &Self);
    /// `(Σ (e_i / (atol + rtol · max(|y0_i|, |y1_i|)))², number of entries)` with `self = e`.
    fn scaled_error(&self, y0: &Self, y1: &Self, atol: f64, rtol: f64) -> (f64, usize);
    /// True when every entry is finite.
    fn is_finite(&self) -> bool;
}

impl<const N: usize> OdeState for SVector<f64, N> {
    #[inline]
    fn set_zero(&mut self) {
        self.fill(0.0);
    }
    #[inline]
    fn copy_from(&mut self, other: &Self) {
        *self = *other;
    }
    #[inline]
    fn axpy(&mut self, a: f64, x: &Self) {
        nalgebra::Matrix::axpy(self, a, x, 1.0);
    }
    #[inline]
    fn scaled_error(&self, y0: &Self, y1: &Self, atol: f64, rtol: f64) -> (f64, usize) {
        (
            scaled_error_slice(self.as_slice(), y0.as_slice(), y1.as_slice(), atol, rtol),
            N,
        )
    }
    #[inline]
    fn is_finite(&self) -> bool {
        self.iter().all(|v| v.is_finite())
    }
}

/// `Σ (e_i / (atol + rtol · max(|a_i|, |b_i|)))²` over slices, for [`OdeState`] impls.
#[inline]
pub fn scaled_error_slice(e: &[f64], a: &[f64], b: &[f64], atol: f64, rtol: f64) -> f64 {
    e.iter()
        .zip(a.iter().zip(b))
        .map(|(e, (a, b))| {
            let s = e / (atol + rtol * a.abs().max(b.abs()));
            s * s
        })
        .sum()
}

/// One accepted step, from `(t0, y0)` with derivative `f0` to `(t1, y1)` with `f1`.
pub struct Step<'a, Y> {
    /// Start time.
    pub t0: f64,
    /// Start state.
    pub y0: &'a Y,
    /// Derivative at the start.
    pub f0: &'a Y,
    /// End time.
    pub t1: f64,
    /// End state.
    pub y1: &'a Y,
    /// Derivative at the end.
    pub f1: &'a Y,
}

/// Cubic Hermite interpolation inside a [`Step`] at time `t`, into `out`: third-order accurate,
/// matching the states and derivatives at both ends.
pub fn hermite<Y: OdeState>(step: &Step<'_, Y>, t: f64, out: &mut Y) {
    let h = step.t1 - step.t0;
    let s = (t - step.t0) / h;
    let (s2, s3) = (s * s, s * s * s);
    out.set_zero();
    out.axpy(2.0 * s3 - 3.0 * s2 + 1.0, step.y0);
    out.axpy(h * (s3 - 2.0 * s2 + s), step.f0);
    out.axpy(-2.0 * s3 + 3.0 * s2, step.y1);
    out.axpy(h * (s3 - s2), step.f1);
}

/// Counts of one integration call.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IntegrationStats {
    /// Accepted steps.
    pub accepted: usize,
    /// Rejected steps.
    pub rejected: usize,
    /// Right-hand-side evaluations.
    pub evaluations: usize,
}

impl std::ops::AddAssign for IntegrationStats {
    fn add_assign(&mut self, o: Self) {
        self.accepted += o.accepted;
        self.rejected += o.rejected;
        self.evaluations += o.evaluations;
    }
}

/// An explicit Runge-Kutta integrator owning its stage buffers.
#[derive(Clone, Debug)]
pub struct Integrator<Y: OdeState> {
    settings: IntegratorSettings,
    dp: ButcherTableau<7>,
    rk: ButcherTableau<4>,
    k: [Y; 7],
    stage: Y,
    y_new: Y,
    err: Y,
    /// Last accepted adaptive step size, reused as the next call's first guess.
    h_hint: f64,
}

impl<Y: OdeState> Integrator<Y> {
    /// An integrator for states shaped like `template`, refusing invalid settings (a zero,
    /// negative or non-finite step or tolerance, no steps allowed).
    pub fn try_new(settings: IntegratorSettings, template: &Y) -> Result<Self, IntegratorError> {
        match settings.invalid_field() {
            Some((field, reason)) => Err(IntegratorError::InvalidSettings { field, reason }),
            None => Ok(Self::new(settings, template)),
        }
    }

    /// An integrator for states shaped like `template`. Settings are not checked here (the
    /// solver validates its settings first; see [`try_new`](Self::try_new)): with invalid
    /// ones every integration returns [`IntegratorError::InvalidSettings`].
    pub fn new(settings: IntegratorSettings, template: &Y) -> Self {
        Self {
            settings,
            dp: dormand_prince_54(),
            rk: rk4(),
            k: std::array::from_fn(|_| template.clone()),
            stage: template.clone(),
            y_new: template.clone(),
            err: template.clone(),
            h_hint: 0.0,
        }
    }

    /// Forgets the step size carried over from the last call, so that the next integration
    /// does not depend on what this integrator did before (results stay reproducible whichever
    /// buffer or thread runs them).
    pub fn reset(&mut self) {
        self.h_hint = 0.0;
    }

    /// The settings.
    pub fn settings(&self) -> &IntegratorSettings {
        &self.settings
    }

    /// Integrates `ẏ = rhs(t, y)` from `t0` to `t1` (either direction) in place, calling
    /// `on_step(t, y)` after every accepted step (the last one at exactly `t1`).
    ///
    /// `rhs(t, y, ẏ)` writes the derivative; its errors and the callback's pass through.
    pub fn integrate<E, F, C>(
        &mut self,
        rhs: &mut F,
        t0: f64,
        y: &mut Y,
        t1: f64,
        mut on_step: C,
    ) -> Result<IntegrationStats, E>
    where
        E: From<IntegratorError>,
        F: FnMut(f64, &Y, &mut Y) -> Result<(), E>,
        C: FnMut(f64, &Y) -> Result<(), E>,
    {
        let mut stats = IntegrationStats::default();
        self.check_settings()?;
        let span = t1 - t0;
        if span == 0.0 {
            return Ok(stats);
        }
        if !y.is_finite() {
            return Err(IntegratorError::NonFiniteState { t: t0 }.into());
        }
        match self.settings.method {
            Method::Rk4 => self.fixed(rhs, t0, y, t1, &mut on_step, &mut stats)?,
            Method::DormandPrince54 => self.adaptive(
                rhs,
                t0,
                y,
                t1,
                &mut |s: Step<'_, Y>| on_step(s.t1, s.y1),
                &mut stats,
            )?,
        }
        Ok(stats)
    }

    /// Like [`integrate`](Self::integrate) with the adaptive method, but reports each
    /// accepted step with its start and end states and derivatives, for dense output
    /// ([`hermite`]) between the steps. With the fixed-step method it falls back to
    /// [`integrate`](Self::integrate)'s steps and evaluates the end derivative once more.
    pub fn integrate_dense<E, F, C>(
        &mut self,
        rhs: &mut F,
        t0: f64,
        y: &mut Y,
        t1: f64,
        mut on_step: C,
    ) -> Result<IntegrationStats, E>
    where
        E: From<IntegratorError>,
        F: FnMut(f64, &Y, &mut Y) -> Result<(), E>,
        C: FnMut(Step<'_, Y>) -> Result<(), E>,
    {
        let mut stats = IntegrationStats::default();
        self.check_settings()?;
        if t1 == t0 {
            return Ok(stats);
        }
        if !y.is_finite() {
            return Err(IntegratorError::NonFiniteState { t: t0 }.into());
        }
        match self.settings.method {
            Method::DormandPrince54 => self.adaptive(rhs, t0, y, t1, &mut on_step, &mut stats)?,
            Method::Rk4 => {
                // Fixed steps, one call each, with the end derivative evaluated once more.
                let mut prev_t = t0;
                let mut prev_y = y.clone();
                let mut prev_f = y.clone();
                let mut f = y.clone();
                rhs(t0, y, &mut prev_f)?;
                stats.evaluations += 1;
                let span = t1 - t0;
                let n = (span.abs() / self.settings.fixed_step).ceil().max(1.0);
                if n > self.settings.max_steps as f64 {
                    return Err(IntegratorError::TooManySteps {
                        t: t0,
                        steps: self.settings.max_steps,
                    }
                    .into());
                }
                let n = n as usize;
                for i in 0..n {
                    let ta = t0 + span * i as f64 / n as f64;
                    let tb = if i + 1 == n {
                        t1
                    } else {
                        t0 + span * (i + 1) as f64 / n as f64
                    };
                    self.fixed(rhs, ta, y, tb, &mut |_, _| Ok(()), &mut stats)?;
                    rhs(tb, y, &mut f)?;
                    stats.evaluations += 1;
                    on_step(Step {
                        t0: prev_t,
                        y0: &prev_y,
                        f0: &prev_f,
                        t1: tb,
                        y1: y,
                        f1: &f,
                    })?;
                    prev_t = tb;
                    prev_y.copy_from(y);
                    prev_f.copy_from(&f);
                }
            }
        }
        Ok(stats)
    }

    fn check_settings(&self) -> Result<(), IntegratorError> {
        match self.settings.invalid_field() {
            Some((field, reason)) => Err(IntegratorError::InvalidSettings { field, reason }),
            None => Ok(()),
        }
    }

    fn fixed<E, F, C>(
        &mut self,
        rhs: &mut F,
        t0: f64,
        y: &mut Y,
        t1: f64,
        on_step: &mut C,
        stats: &mut IntegrationStats,
    ) -> Result<(), E>
    where
        E: From<IntegratorError>,
        F: FnMut(f64, &Y, &mut Y) -> Result<(), E>,
        C: FnMut(f64, &Y) -> Result<(), E>,
    {
        let span = t1 - t0;
        let n = (span.abs() / self.settings.fixed_step).ceil().max(1.0);
        if n > self.settings.max_steps as f64 {
            return Err(IntegratorError::TooManySteps {
                t: t0,
                steps: self.settings.max_steps,
            }
            .into());
        }
        let n = n as usize;
        let h = span / n as f64;
        for i in 0..n {
            let t = t0 + h * i as f64;
            for s in 0..4 {
                self.stage.copy_from(y);
                for j in 0..s {
                    let a = self.rk.a[s][j];
                    if a != 0.0 {
                        self.stage.axpy(h * a, &self.k[j]);
                    }
                }
                let (done, rest) = self.k.split_at_mut(s);
                let _ = done;
                rhs(t + self.rk.c[s] * h, &self.stage, &mut rest[0])?;
            }
            for s in 0..4 {
                y.axpy(h * self.rk.b[s], &self.k[s]);
            }
            stats.evaluations += 4;
            stats.accepted += 1;
            let t_new = if i + 1 == n {
                t1
            } else {
                t0 + h * (i + 1) as f64
            };
            if !y.is_finite() {
                return Err(IntegratorError::NonFiniteState { t: t_new }.into());
            }
            on_step(t_new, y)?;
        }
        Ok(())
    }

    fn adaptive<E, F, C>(
        &mut self,
        rhs: &mut F,
        t0: f64,
        y: &mut Y,
        t1: f64,
        on_step: &mut C,
        stats: &mut IntegrationStats,
    ) -> Result<(), E>
    where
        E: From<IntegratorError>,
        F: FnMut(f64, &Y, &mut Y) -> Result<(), E>,
        C: FnMut(Step<'_, Y>) -> Result<(), E>,
    {
        let s = &self.settings;
        let (atol, rtol, max_step, min_step) = (s.abs_tol, s.rel_tol, s.max_step, s.min_step);
        let dir = (t1 - t0).signum();
        let span = (t1 - t0).abs();
        let cautious = s.step_control == StepControl::Cautious;
        let mut after_rejection = false;
        let mut h = if self.h_hint > 0.0 && !cautious {
            self.h_hint
        } else {
            (span * 0.1).min(max_step)
        };
        h = h.min(max_step).min(span);
        let mut t = t0;
        rhs(t, y, &mut self.k[0])?;
        stats.evaluations += 1;
        let mut steps = 0usize;
        loop {
            let remaining = (t1 - t).abs();
            // Land exactly on t1; stretch a step by up to 1 % rather than leave a sliver.
            let last = h >= remaining * 0.99;
            let h_step = if last { remaining } else { h };
            let hs = dir * h_step;
            for st in 1..7 {
                self.stage.copy_from(y);
                for j in 0..st {
                    let a = self.dp.a[st][j];
                    if a != 0.0 {
                        self.stage.axpy(hs * a, &self.k[j]);
                    }
                }
                let t_stage = if st >= 5 && last {
                    t1
                } else {
                    t + self.dp.c[st] * hs
                };
                let (_, rest) = self.k.split_at_mut(st);
                rhs(t_stage, &self.stage, &mut rest[0])?;
            }
            stats.evaluations += 6;
            // FSAL: stage 7 was evaluated at y + h Σ b_j k_j, the new solution.
            self.y_new.copy_from(&self.stage);
            self.err.set_zero();
            for j in 0..7 {
                let e = self.dp.e[j];
                if e != 0.0 {
                    self.err.axpy(hs * e, &self.k[j]);
                }
            }
            let (sum, n) = self.err.scaled_error(y, &self.y_new, atol, rtol);
            let err = (sum / n.max(1) as f64).sqrt();
            steps += 1;
            if steps > self.settings.max_steps {
                return Err(IntegratorError::TooManySteps {
                    t,
                    steps: self.settings.max_steps,
                }
                .into());
            }
            if !err.is_finite() || !self.y_new.is_finite() {
                // Non-finite trial: shrink hard; a finite state never recovered is an error.
                stats.rejected += 1;
                after_rejection = true;
                h = h_step * 0.1;
                if h < min_step {
                    return Err(IntegratorError::NonFiniteState { t: t + hs }.into());
                }
                continue;
            }
            let factor = if err == 0.0 {
                5.0
            } else {
                (0.9 * err.powf(-0.2)).clamp(0.2, 5.0)
            };
            if err <= 1.0 {
                let t_new = if last { t1 } else { t + hs };
                on_step(Step {
                    t0: t,
                    y0: y,
                    f0: &self.k[0],
                    t1: t_new,
                    y1: &self.y_new,
                    f1: &self.k[6],
                })?;
                t = t_new;
                y.copy_from(&self.y_new);
                self.k.swap(0, 6);
                stats.accepted += 1;
                if last {
                    self.h_hint = h_step.max(h.min(max_step));
                    return Ok(());
                }
                let grow = if cautious && after_rejection {
                    factor.min(1.0)
                } else {
                    factor
                };
                after_rejection = false;
                h = (h_step * grow).min(max_step);
            } else {
                stats.rejected += 1;
                after_rejection = true;
                h = h_step * factor.min(1.0);
                if h < min_step {
                    return Err(IntegratorError::StepSizeTooSmall { t, h }.into());
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::vector;

    fn harmonic(
        settings: IntegratorSettings,
        t1: f64,
    ) -> (SVector<f64, 2>, IntegrationStats, Vec<f64>) {
        // ẍ = −x: x = cos t, ẋ = −sin t from (1, 0).
        let mut y = vector![1.0, 0.0];
        let mut integ = Integrator::new(settings, &y);
        let mut grid = vec![];
        let stats = integ
            .integrate::<IntegratorError, _, _>(
                &mut |_, y: &SVector<f64, 2>, dy: &mut SVector<f64, 2>| {
                    *dy = vector![y[1], -y[0]];
                    Ok(())
                },
                0.0,
                &mut y,
                t1,
                |t, _| {
                    grid.push(t);
                    Ok(())
                },
            )
            .unwrap();
        (y, stats, grid)
    }

    #[test]
    fn dormand_prince_meets_its_tolerance_on_the_harmonic_oscillator() {
        for (tol, bound) in [(1e-6, 1e-5), (1e-9, 1e-8), (1e-12, 1e-11)] {
            let s = IntegratorSettings {
                abs_tol: tol,
                rel_tol: tol,
                max_step: 10.0,
                ..Default::default()
            };
            let (y, stats, grid) = harmonic(s, 10.0);
            let err = (y - vector![10f64.cos(), -10f64.sin()]).abs().max();
            assert!(err < bound, "tol {tol}: error {err}");
            assert_eq!(*grid.last().unwrap(), 10.0, "lands exactly on t1");
            assert!(grid.windows(2).all(|w| w[1] > w[0]));
            assert_eq!(stats.accepted, grid.len());
        }
    }

    #[test]
    fn cautious_control_rejects_fewer_steps_where_stability_bounds_the_step() {
        // Two stiff components relaxing towards a ramp with a gain growing towards t = 2, as
        // the rollouts' feedback gains grow towards a switch: there the step is bound by
        // stability, and the standard control follows accepted steps with rejected larger ones.
        let run = |step_control| {
            let s = IntegratorSettings {
                abs_tol: 1e-5,
                rel_tol: 1e-3,
                max_step: 0.02,
                step_control,
                ..Default::default()
            };
            let mut y = vector![0.0, 0.0, 0.0];
            let mut integ = Integrator::new(s, &y);
            let mut first_steps = vec![];
            let mut stats = vec![];
            for (t0, t1) in [(0.0, 2.0), (2.0, 2.5)] {
                let mut first = None;
                let s = integ
                    .integrate::<IntegratorError, _, _>(
                        &mut |t, y: &SVector<f64, 3>, dy: &mut SVector<f64, 3>| {
                            let l = if t < 2.0 { 200.0 / (2.1 - t) } else { 1.0 };
                            let (a, b) = (y[0] - y[2], y[1] - 2.0 * y[2]);
                            *dy = vector![
                                -l * a + 0.3 * l * (y[1] - y[2]),
                                -l * b - 0.3 * l * a,
                                1.0
                            ];
                            Ok(())
                        },
                        t0,
                        &mut y,
                        t1,
                        |t, _| {
                            first.get_or_insert(t - t0);
                            Ok(())
                        },
                    )
                    .unwrap();
                stats.push(s);
                first_steps.push(first.unwrap());
            }
            (y, stats, first_steps)
        };
        let (ys, standard, hs) = run(StepControl::Standard);
        let (yc, cautious, hc) = run(StepControl::Cautious);
        // Both within the tolerance (rel_tol 1e-3 of values ~4) of each other.
        assert!((ys - yc).amax() < 1e-2, "{ys} {yc}");
        let (standard, cautious) = (standard[0], cautious[0]);
        assert!(
            cautious.rejected * 5 < standard.rejected * 4
                && cautious.evaluations < standard.evaluations,
            "{standard:?} {cautious:?}"
        );
        // The second call: the standard control starts from the first call's last (stiff,
        // small) step, the cautious one from a tenth of the span.
        assert!(hs[1] < 0.01, "{hs:?}");
        assert!((hc[1] - 0.02).abs() < 1e-12, "{hc:?}");
    }

    #[test]
    fn rk4_converges_at_fourth_order() {
        let err = |h: f64| {
            let s = IntegratorSettings {
                method: Method::Rk4,
                fixed_step: h,
                ..Default::default()
            };
            let (y, _, _) = harmonic(s, 2.0);
            (y - vector![2f64.cos(), -2f64.sin()]).abs().max()
        };
        let ratio = err(0.1) / err(0.05);
        assert!((ratio - 16.0).abs() < 1.5, "error ratio {ratio}");
    }

    #[test]
    fn integrates_backward_in_time() {
        // ẏ = y backward from y(1) = e to t = 0 gives 1.
        let mut y = vector![std::f64::consts::E];
        let s = IntegratorSettings {
            abs_tol: 1e-12,
            rel_tol: 1e-12,
            ..Default::default()
        };
        let mut integ = Integrator::new(s, &y);
        integ
            .integrate::<IntegratorError, _, _>(
                &mut |_, y: &SVector<f64, 1>, dy: &mut SVector<f64, 1>| {
                    *dy = *y;
                    Ok(())
                },
                1.0,
                &mut y,
                0.0,
                |_, _| Ok(()),
            )
            .unwrap();
        assert!((y[0] - 1.0).abs() < 1e-10);
    }

    #[test]
    fn reports_typed_errors() {
        let blow_up = |s: IntegratorSettings| {
            // ẏ = y², y(0) = 1 blows up at t = 1.
            let mut y = vector![1.0];
            let mut integ = Integrator::new(s, &y);
            integ.integrate::<IntegratorError, _, _>(
                &mut |_, y: &SVector<f64, 1>, dy: &mut SVector<f64, 1>| {
                    *dy = vector![y[0] * y[0]];
                    Ok(())
                },
                0.0,
                &mut y,
                2.0,
                |_, _| Ok(()),
            )
        };
        let e = blow_up(IntegratorSettings {
            min_step: 1e-6,
            ..Default::default()
        })
        .unwrap_err();
        assert!(
            matches!(e, IntegratorError::StepSizeTooSmall { t, .. } | IntegratorError::NonFiniteState { t } if (t - 1.0).abs() < 1e-2),
            "{e:?}"
        );
        let e = blow_up(IntegratorSettings {
            max_steps: 5,
            ..Default::default()
        })
        .unwrap_err();
        assert!(
            matches!(e, IntegratorError::TooManySteps { steps: 5, .. }),
            "{e:?}"
        );
        let e = blow_up(IntegratorSettings {
            method: Method::Rk4,
            fixed_step: 0.3,
            ..Default::default()
        })
        .unwrap_err();
        assert!(matches!(e, IntegratorError::NonFiniteState { .. }), "{e:?}");
    }

    #[test]
    fn refuses_a_zero_or_negative_fixed_step_and_bounds_the_dense_rk4_branch() {
        let y = vector![1.0];
        for step in [0.0, -0.01, f64::NAN] {
            let s = IntegratorSettings {
                method: Method::Rk4,
                fixed_step: step,
                ..Default::default()
            };
            let e = Integrator::try_new(s.clone(), &y).unwrap_err();
            assert!(
                matches!(
                    e,
                    IntegratorError::InvalidSettings {
                        field: "fixed_step",
                        ..
                    }
                ),
                "{e:?}"
            );
            // Built unchecked, it refuses to integrate (dense or not) instead of misbehaving.
            let mut integ = Integrator::new(s, &y);
            let mut yy = y;
            let mut rhs = |_: f64, _: &SVector<f64, 1>, dy: &mut SVector<f64, 1>| {
                *dy = vector![1.0];
                Ok::<(), IntegratorError>(())
            };
            let e = integ
                .integrate_dense(&mut rhs, 0.0, &mut yy, 1.0, |_| Ok(()))
                .unwrap_err();
            assert!(
                matches!(e, IntegratorError::InvalidSettings { .. }),
                "{e:?}"
            );
            let e = integ
                .integrate(&mut rhs, 0.0, &mut yy, 1.0, |_, _| Ok(()))
                .unwrap_err();
            assert!(
                matches!(e, IntegratorError::InvalidSettings { .. }),
                "{e:?}"
            );
        }
        // A tiny fixed step in the dense branch stops at max_steps instead of running 10¹².
        let s = IntegratorSettings {
            method: Method::Rk4,
            fixed_step: 1e-12,
            max_steps: 1000,
            ..Default::default()
        };
        let mut integ = Integrator::try_new(s, &y).unwrap();
        let mut yy = y;
        let mut rhs = |_: f64, _: &SVector<f64, 1>, dy: &mut SVector<f64, 1>| {
            *dy = vector![1.0];
            Ok::<(), IntegratorError>(())
        };
        let e = integ
            .integrate_dense(&mut rhs, 0.0, &mut yy, 1.0, |_| Ok(()))
            .unwrap_err();
        assert!(
            matches!(e, IntegratorError::TooManySteps { steps: 1000, .. }),
            "{e:?}"
        );
        let e = integ
            .integrate(&mut rhs, 0.0, &mut yy, 1.0, |_, _| Ok(()))
            .unwrap_err();
        assert!(
            matches!(e, IntegratorError::TooManySteps { steps: 1000, .. }),
            "{e:?}"
        );
    }
}
