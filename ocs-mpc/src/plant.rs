//! What the controller drives: the [`Plant`] trait, and [`HyqPlant`], the HyQ model integrated
//! at 1 kHz with the ground acting as the ground does.
//!
//! # The contact-consistent HyQ simulator
//!
//! Every step `[t, t + dt)` the mode `σ` is the gait's at `t` (touch-down at the planned times,
//! as the paper assumes) and the commanded input `u_c` is made physical before it is applied:
//!
//! 1. **Contact equalities.** Stance feet cannot move and swing feet carry no force: the input
//!    is projected, in the least-squares sense, onto
//!    `{u : u_{f,i}(x, u) = −k (p_{f,i}(x) − a_i)  (stance),  λ_i = 0  (swing)}`,
//!    `u = u_c − Dᵀ(DDᵀ)⁻¹ r(u_c)` with `D` the rows of the model's state-input equality
//!    Jacobian (affine in `u`, so exact). `a_i` is where foot `i` touched down and `k`
//!    ([`HyqPlantSettings::foot_hold_gain`]) removes the integration drift of a held foot. The
//!    swing feet's planned normal velocity is *not* imposed: it is a planning constraint, not
//!    physics.
//! 2. **Unilateral contact and friction.** A stance foot's force with a negative normal
//!    component is zeroed (the ground cannot pull); a tangential part outside the friction
//!    cone `‖λ_t‖ ≤ μ λ_n` is scaled back onto it.
//!
//! The difference `u − u_c` is reported, so a plan that only works because the projection
//! repairs it is visible. Then the flow is integrated by RK4 with `u` held, with:
//! - an external push: a world-frame force at the CoM over a time window;
//! - plant/model mismatch: the true mass and composite inertia are `mass_scale` and
//!   `inertia_scale` times the model's (uniform scaling: `v̇ = g + (Σλ + F)/(k_m M)` and the
//!   contact torques' share of `ω̇` divided by `k_I`);
//! - measurement noise: seeded Gaussian noise of standard deviation `noise_sigma` on every
//!   state component of [`Plant::measure`] (the true state stays noise-free).

use nalgebra::{SMatrix, SVector, Vector3};
use ocs_core::{Mode, StateInputEqualityLq, SwitchedSystem};
use ocs_models::legged::{ContactFlags, Hyq, Leg};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A plant step failed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PlantError {
    /// The contact Jacobian is singular (a leg at a kinematic singularity).
    #[error("singular contact Jacobian at t = {t} (mode {mode:?})")]
    SingularContactJacobian {
        /// Time.
        t: f64,
        /// Mode.
        mode: Mode,
    },
    /// The input or state is not finite.
    #[error("non-finite input or state at t = {t}")]
    NonFinite {
        /// Time.
        t: f64,
    },
    /// The model failed.
    #[error("model at t = {t}: {message}")]
    Model {
        /// Time.
        t: f64,
        /// Why.
        message: String,
    },
}

/// What one plant step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepReport<const NU: usize> {
    /// Mode during the step.
    pub mode: Mode,
    /// The input actually applied (after the plant's physics, e.g. contact projection).
    pub applied: SVector<f64, NU>,
}

/// A system the closed loop drives: the contact-consistent model simulator now, a rigid-body
/// physics simulator later.
pub trait Plant<const NX: usize, const NU: usize>: Send {
    /// Current time \[s\].
    fn time(&self) -> f64;
    /// True (noise-free) state.
    fn state(&self) -> &SVector<f64, NX>;
    /// A measurement of the state now (with the plant's sensor noise).
    fn measure(&mut self) -> SVector<f64, NX>;
    /// Applies `u` for `dt` seconds.
    fn step(&mut self, u: &SVector<f64, NU>, dt: f64) -> Result<StepReport<NU>, PlantError>;
}

/// An external force on the base.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Push {
    /// Direction in the world (normalised on use).
    pub direction: [f64; 3],
    /// Magnitude \[N\].
    pub magnitude: f64,
    /// Start \[s\].
    pub start: f64,
    /// Duration \[s\].
    pub duration: f64,
}

impl Push {
    /// A lateral (+y) push.
    pub fn lateral(magnitude: f64, start: f64, duration: f64) -> Self {
        Self {
            direction: [0.0, 1.0, 0.0],
            magnitude,
            start,
            duration,
        }
    }

    /// The force at `t`.
    pub fn force(&self, t: f64) -> Vector3<f64> {
        if t >= self.start && t < self.start + self.duration {
            let d = Vector3::from(self.direction);
            let n = d.norm();
            if n > 0.0 {
                return d * (self.magnitude / n);
            }
        }
        Vector3::zeros()
    }
}

/// Settings of [`HyqPlant`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HyqPlantSettings {
    /// True mass over the model's. Default 1.
    pub mass_scale: f64,
    /// True composite inertia over the model's. Default 1.
    pub inertia_scale: f64,
    /// External push. Default none.
    pub push: Option<Push>,
    /// Standard deviation of the measurement noise on every state component (rad, m, rad/s,
    /// m/s). Default 0.
    pub noise_sigma: f64,
    /// Seed of the noise. Default 1.
    pub seed: u64,
    /// Gain `k` \[1/s\] pulling a stance foot back to where it touched down (integration drift
    /// only). Default 20.
    pub foot_hold_gain: f64,
}

impl Default for HyqPlantSettings {
    fn default() -> Self {
        Self {
            mass_scale: 1.0,
            inertia_scale: 1.0,
            push: None,
            noise_sigma: 0.0,
            seed: 1,
            foot_hold_gain: 20.0,
        }
    }
}

/// A small, seeded, reproducible Gaussian source (SplitMix64 and Box–Muller).
#[derive(Clone, Debug)]
pub struct Noise {
    state: u64,
    spare: Option<f64>,
}

impl Noise {
    /// A source from `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            state: seed ^ 0x9E37_79B9_7F4A_7C15,
            spare: None,
        }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `(0, 1)`.
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// A standard normal sample.
    pub fn gaussian(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let (a, b) = (self.uniform(), self.uniform());
        let r = (-2.0 * a.ln()).sqrt();
        let th = std::f64::consts::TAU * b;
        self.spare = Some(r * th.sin());
        r * th.cos()
    }
}

/// HyQ integrated under contact-consistent inputs (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct HyqPlant {
    model: Hyq,
    settings: HyqPlantSettings,
    steps: u64,
    t0: f64,
    dt_last: f64,
    t: f64,
    x: SVector<f64, 24>,
    noise: Noise,
    mode: Option<Mode>,
    anchors: [Vector3<f64>; 4],
    lin: Box<StateInputEqualityLq<24, 24>>,
}

impl HyqPlant {
    /// A plant of `model` (its gait schedule gives the contact timing) starting at `(t0, x0)`.
    pub fn new(model: Hyq, settings: HyqPlantSettings, t0: f64, x0: SVector<f64, 24>) -> Self {
        let noise = Noise::new(settings.seed);
        let anchors = model.feet_positions(&x0);
        Self {
            model,
            settings,
            steps: 0,
            t0,
            dt_last: 0.0,
            t: t0,
            x: x0,
            noise,
            mode: None,
            anchors,
            lin: Box::default(),
        }
    }

    /// The model the plant integrates.
    pub fn model(&self) -> &Hyq {
        &self.model
    }

    /// Where each foot last touched down (its anchor while in stance).
    pub fn anchors(&self) -> &[Vector3<f64>; 4] {
        &self.anchors
    }

    /// The mode of the step starting at `t`.
    pub fn mode_at(&self, t: f64) -> Mode {
        self.model.gait_schedule().mode_at(t)
    }

    /// The contact-consistent input for `u_c` at the current state in `mode` (step 1 and 2 of
    /// the module docs).
    #[allow(clippy::needless_range_loop)] // rows, foot axes and anchors share the index
    pub fn project(
        &mut self,
        mode: Mode,
        u_c: &SVector<f64, 24>,
    ) -> Result<SVector<f64, 24>, PlantError> {
        let (t, x) = (self.t, self.x);
        self.model
            .state_input_equality_linear(mode, t, &x, u_c, &mut self.lin)
            .map_err(|e| PlantError::Model {
                t,
                message: e.to_string(),
            })?;
        let flags = ContactFlags::from_mode(mode);
        let feet = self.model.feet_positions(&x);
        let k = self.settings.foot_hold_gain;
        // A swing leg's rows: its velocity rows (normal; x, y first with tracking), then λ = 0.
        let nvel = if self.model.settings().swing_foothold_tracking {
            3
        } else {
            1
        };
        let mut d = SMatrix::<f64, 12, 24>::zeros();
        let mut r = SVector::<f64, 12>::zeros();
        let (mut row, mut out) = (0, 0);
        for leg in Leg::ALL {
            let i = leg.index();
            let (first, rows) = if flags.in_contact(leg) {
                (0, 3)
            } else {
                (nvel, 3)
            };
            for j in 0..rows {
                let src = row + first + j;
                d.set_row(out, &self.lin.d.row(src));
                r[out] = self.lin.e[src];
                if flags.in_contact(leg) {
                    r[out] += k * (feet[i][j] - self.anchors[i][j]);
                }
                out += 1;
            }
            row += if flags.in_contact(leg) { 3 } else { nvel + 3 };
        }
        let gram = d * d.transpose();
        let chol = gram
            .cholesky()
            .ok_or(PlantError::SingularContactJacobian { t, mode })?;
        let mut u = u_c - d.transpose() * chol.solve(&r);
        let n = Vector3::from(self.model.settings().contact_normal).normalize();
        let mu = self.model.settings().friction_coefficient;
        for leg in flags.stance_legs() {
            let i = 3 * leg.index();
            let l = u.fixed_rows::<3>(i).into_owned();
            let ln = n.dot(&l);
            let clipped = if ln <= 0.0 {
                Vector3::zeros()
            } else {
                let lt = l - n * ln;
                let nt = lt.norm();
                if nt > mu * ln {
                    n * ln + lt * (mu * ln / nt)
                } else {
                    l
                }
            };
            u.fixed_rows_mut::<3>(i).copy_from(&clipped);
        }
        Ok(u)
    }

    fn flow(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
    ) -> SVector<f64, 24> {
        let mut f = self.model.flow(mode, t, x, u);
        let s = &self.settings;
        let push = s.push.map_or(Vector3::zeros(), |p| p.force(t));
        if s.mass_scale != 1.0 || push != Vector3::zeros() {
            let g = Vector3::new(0.0, 0.0, -self.model.settings().gravity);
            let vdot = f.fixed_rows::<3>(9).into_owned();
            let new = g + (vdot - g) / s.mass_scale + push / (s.mass_scale * self.model.mass());
            f.fixed_rows_mut::<3>(9).copy_from(&new);
        }
        if s.inertia_scale != 1.0 {
            let mut u0 = *u;
            u0.fixed_rows_mut::<12>(0).fill(0.0);
            let f0 = self.model.flow(mode, t, x, &u0);
            let w0 = f0.fixed_rows::<3>(6).into_owned();
            let w = f.fixed_rows::<3>(6).into_owned();
            f.fixed_rows_mut::<3>(6)
                .copy_from(&(w0 + (w - w0) / s.inertia_scale));
        }
        f
    }
}

impl Plant<24, 24> for HyqPlant {
    fn time(&self) -> f64 {
        self.t
    }

    fn state(&self) -> &SVector<f64, 24> {
        &self.x
    }

    fn measure(&mut self) -> SVector<f64, 24> {
        let s = self.settings.noise_sigma;
        if s == 0.0 {
            return self.x;
        }
        let mut y = self.x;
        for v in y.iter_mut() {
            *v += s * self.noise.gaussian();
        }
        y
    }

    fn step(&mut self, u_c: &SVector<f64, 24>, dt: f64) -> Result<StepReport<24>, PlantError> {
        let t = self.t;
        if !(u_c.iter().all(|v| v.is_finite()) && dt.is_finite() && dt > 0.0) {
            return Err(PlantError::NonFinite { t });
        }
        let mode = self.mode_at(t + 0.5 * dt);
        if self.mode != Some(mode) {
            // Feet that touch down now are held where they are.
            let feet = self.model.feet_positions(&self.x);
            let new = ContactFlags::from_mode(mode);
            let old = self.mode.map(ContactFlags::from_mode);
            for leg in new.stance_legs() {
                if old.is_none_or(|o| !o.in_contact(leg)) {
                    self.anchors[leg.index()] = feet[leg.index()];
                }
            }
            self.mode = Some(mode);
        }
        let u = self.project(mode, u_c)?;
        let x = self.x;
        let k1 = self.flow(mode, t, &x, &u);
        let k2 = self.flow(mode, t + 0.5 * dt, &(x + k1 * (0.5 * dt)), &u);
        let k3 = self.flow(mode, t + 0.5 * dt, &(x + k2 * (0.5 * dt)), &u);
        let k4 = self.flow(mode, t + dt, &(x + k3 * dt), &u);
        let next = x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (dt / 6.0);
        if !next.iter().all(|v| v.is_finite()) {
            return Err(PlantError::NonFinite { t });
        }
        self.x = next;
        // Time from a step count (no drift from summing dt) while dt stays the same.
        if dt == self.dt_last {
            self.steps += 1;
        } else {
            self.t0 = t;
            self.steps = 1;
            self.dt_last = dt;
        }
        self.t = self.t0 + self.steps as f64 * dt;
        Ok(StepReport { mode, applied: u })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_reproducible_and_standard() {
        let mut a = Noise::new(7);
        let mut b = Noise::new(7);
        let xs: Vec<f64> = (0..20000).map(|_| a.gaussian()).collect();
        assert!(xs
            .iter()
            .zip((0..20000).map(|_| b.gaussian()))
            .all(|(x, y)| *x == y));
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }

    #[test]
    fn projection_holds_stance_feet_and_unloads_swing_feet() {
        let hyq = Hyq::default();
        let x0 = hyq.standing_state();
        let mut plant = HyqPlant::new(hyq.clone(), HyqPlantSettings::default(), 0.0, x0);
        // Mode 9: LF and RH in stance. A command that moves every joint and pushes with every
        // foot, one force pulling on the ground.
        let mode = Mode(9);
        let mut u = SVector::<f64, 24>::from_fn(|i, _| 0.3 * ((i as f64) * 1.7).sin());
        for leg in 0..4 {
            u[3 * leg + 2] = 200.0;
        }
        u[3 * 3 + 2] = -50.0; // RH pulls
        let p = plant.project(mode, &u).unwrap();
        let v = hyq.feet_velocities(&x0, &p);
        assert!(
            v[0].norm() < 1e-9 && v[3].norm() < 1e-9,
            "stance feet move: {v:?}"
        );
        for leg in [1, 2] {
            assert_eq!(
                p.fixed_rows::<3>(3 * leg).norm(),
                0.0,
                "swing foot carries force"
            );
        }
        assert_eq!(
            p.fixed_rows::<3>(9).norm(),
            0.0,
            "a pulling foot carries nothing"
        );
        assert!(p[2] > 0.0);
        // A stance force outside the friction cone is scaled back onto it.
        let mut u = hyq.gravity_compensating_input(mode);
        u[0] = 1000.0;
        let p = plant.project(mode, &u).unwrap();
        let lt = (p[0] * p[0] + p[1] * p[1]).sqrt();
        assert!((lt - 0.7 * p[2]).abs() < 1e-9, "{lt} vs {}", 0.7 * p[2]);
    }

    #[test]
    fn stance_feet_stay_where_they_touched_down() {
        let hyq = Hyq::default().with_gait_schedule(ocs_models::legged::GaitSchedule::default());
        let x0 = hyq.standing_state();
        let feet0 = hyq.feet_positions(&x0);
        // Equal forces do not balance the moment about the CoM: the body turns, the joints
        // follow, the feet stay.
        let u = hyq.gravity_compensating_input(Mode(15));
        let mut plant = HyqPlant::new(hyq.clone(), HyqPlantSettings::default(), 0.0, x0);
        for _ in 0..300 {
            plant.step(&u, 1e-3).unwrap();
        }
        assert!((plant.time() - 0.3).abs() < 1e-12);
        let moved = (plant.state() - x0).abs().max();
        assert!(moved > 1e-3, "the body moves ({moved})");
        let slip = hyq
            .feet_positions(plant.state())
            .iter()
            .zip(&feet0)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(slip < 1e-3, "feet slipped {slip} m");
    }
}
