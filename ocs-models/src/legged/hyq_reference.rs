//! The HyQ switched model written once in scalar-generic code for the `#[system]` macro: the
//! ground truth for the fast [`Hyq`](super::Hyq).
//!
//! Same equations, constraint order and cost as [`hyq`](super::hyq) (see there for the derivation),
//! written as directly as possible: the kinematic terms come from
//! [`QuadrupedKinematics::terms`] (checked against Pinocchio), the inertia rate `İ_c` from the
//! body velocities ([`composite_inertia_rate`]), and all derivatives from the macro's dual
//! numbers over all 48 variables. It is accurate and slow (tens of µs per LQ point).

use super::euler::{angular_velocity_to_euler_rates, rotation_zyx};
use super::gait::{ContactFlags, GaitSchedule};
use super::hyq::{desired_input, swing_horizontal_target, swing_target, HyqCore, StepPlan};
use super::kinematics::{Leg, LegJoint, QuadrupedKinematics};
use nalgebra::{Matrix3, SVector, Vector3};
use ocs_core::{ConstraintVec, Mode, Scalar};
use ocs_derive::system;
use std::sync::Arc;

/// The HyQ model of [`Hyq`](super::Hyq) with macro-generated derivatives (the reference).
///
/// Built by [`Hyq::reference`](super::Hyq::reference), sharing its settings, gait schedule,
/// goal and step plan.
#[derive(Clone, Debug)]
pub struct HyqReference {
    pub(crate) core: Arc<HyqCore>,
    pub(crate) gait: Arc<GaitSchedule>,
    pub(crate) goal: SVector<f64, 24>,
    pub(crate) steps: Arc<StepPlan>,
}

/// `[a]×` of a constant.
fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a[2], a[1], a[2], 0.0, -a[0], -a[1], a[0], 0.0)
}

/// Rotation by `angle` about the unit axis `a` (Rodrigues):
/// `𝟙 + sin(angle) [a]× + (1 − cos(angle)) [a]×²`.
fn axis_rotation<S: Scalar>(a: &Vector3<f64>, angle: S) -> Matrix3<S> {
    let k = skew(a);
    let k2 = k * k;
    let (s, c) = angle.sin_cos();
    let one_c = S::one() - c;
    Matrix3::from_fn(|i, j| {
        let id = if i == j { 1.0 } else { 0.0 };
        s * k[(i, j)] + one_c * k2[(i, j)] + id
    })
}

/// `DP(d)[e] = 2(d·e) 𝟙 − d eᵀ − e dᵀ`, the derivative of `P(d) = ‖d‖² 𝟙 − d dᵀ`.
fn dp<S: Scalar>(d: &Vector3<S>, e: &Vector3<S>) -> Matrix3<S> {
    Matrix3::from_diagonal_element(d.dot(e) * 2.0) - d * e.transpose() - e * d.transpose()
}

/// The rate of the composite inertia about the CoM, `İ_c(q, q̇)`, base frame, base at rest,
/// from the motion of every body:
///
/// ```text
/// İ_c = Σ_b [ [ω_b]× I_b − I_b [ω_b]× + m_b DP(c_b − c)[ċ_b − ċ] ]
/// ```
///
/// with body `b`'s rotated inertia `I_b`, angular velocity `ω_b = Σ_{j ≤ b} a_j q̇_j`, CoM
/// velocity `ċ_b = Σ_{j ≤ b} a_j × (c_b − p_j) q̇_j` (sums over the joints up its chain), and
/// the whole-body CoM velocity `ċ = Σ_b m_b ċ_b / M` (the base body has `ω_0 = 0`,
/// `ċ_0 = 0`). Poses come from the URDF joint placements directly (Rodrigues' formula per
/// joint), independently of [`QuadrupedKinematics::terms`] and of the fast model's chains.
pub fn composite_inertia_rate<S: Scalar>(
    kin: &QuadrupedKinematics,
    q: &SVector<S, 12>,
    qd: &SVector<S, 12>,
) -> Matrix3<S> {
    let base = kin.base_body();
    let zero = Vector3::<S>::zeros();
    // Per body (leg-major, chain order): mass, CoM, CoM velocity, rotated inertia, ω_b.
    let mut mass = [0.0; 12];
    let mut com = [zero; 12];
    let mut com_rate = [zero; 12];
    let mut inertia = [Matrix3::<S>::zeros(); 12];
    let mut omega_body = [zero; 12];
    for leg in Leg::ALL {
        let mut rot = Matrix3::<S>::identity();
        let mut pos = zero;
        let mut axes = [zero; 3];
        let mut origins = [zero; 3];
        let mut omega = zero;
        for (k, j) in LegJoint::ALL.into_iter().enumerate() {
            let (ro, po) = kin.joint_origin(leg, j);
            pos += rot * po.map(S::from);
            rot *= ro.map(S::from);
            let a_local = kin.joint_axis(leg, j);
            let idx = 3 * leg.index() + k;
            axes[k] = rot * a_local.map(S::from);
            origins[k] = pos;
            rot *= axis_rotation(&a_local, q[idx]);
            omega += axes[k] * qd[idx];
            let body = kin.leg_body(leg, j);
            let c_b = pos + rot * body.com.map(S::from);
            let mut rate = zero;
            for jj in 0..=k {
                rate += axes[jj].cross(&(c_b - origins[jj])) * qd[3 * leg.index() + jj];
            }
            mass[idx] = body.mass;
            com[idx] = c_b;
            com_rate[idx] = rate;
            inertia[idx] = rot * body.inertia.map(S::from) * rot.transpose();
            omega_body[idx] = omega;
        }
    }
    let m_total = kin.total_mass();
    let mut mc = base.com.map(S::from) * S::from(base.mass);
    let mut l = zero;
    for b in 0..12 {
        mc += com[b] * S::from(mass[b]);
        l += com_rate[b] * S::from(mass[b]);
    }
    let c = mc * S::from(1.0 / m_total);
    let cdot = l * S::from(1.0 / m_total);
    let mut rate = dp(&(base.com.map(S::from) - c), &(-cdot)) * S::from(base.mass);
    for b in 0..12 {
        let o = &omega_body[b];
        let w = Matrix3::new(
            S::zero(),
            -o[2],
            o[1],
            o[2],
            S::zero(),
            -o[0],
            -o[1],
            o[0],
            S::zero(),
        );
        rate += w * inertia[b] - inertia[b] * w
            + dp(&(com[b] - c), &(com_rate[b] - cdot)) * S::from(mass[b]);
    }
    rate
}

/// `(θ, p, ω, v, q)` and `(λ_i, q̇)` of a state and input.
struct Split<S: Scalar> {
    theta: Vector3<S>,
    omega: Vector3<S>,
    v: Vector3<S>,
    q: SVector<S, 12>,
    qd: SVector<S, 12>,
    lambda: [Vector3<S>; 4],
}

fn split<S: Scalar>(x: &SVector<S, 24>, u: &SVector<S, 24>) -> Split<S> {
    Split {
        theta: x.fixed_rows::<3>(0).into_owned(),
        omega: x.fixed_rows::<3>(6).into_owned(),
        v: x.fixed_rows::<3>(9).into_owned(),
        q: x.fixed_rows::<12>(12).into_owned(),
        qd: u.fixed_rows::<12>(12).into_owned(),
        lambda: [0, 1, 2, 3].map(|i| u.fixed_rows::<3>(3 * i).into_owned()),
    }
}

#[system(states = 24, inputs = 24)]
impl HyqReference {
    /// Equations (1)–(3) of the [`hyq`](super::hyq) module docs.
    #[flow]
    pub fn flow<S: Scalar>(
        &self,
        _mode: Mode,
        _t: f64,
        x: &SVector<S, 24>,
        u: &SVector<S, 24>,
    ) -> SVector<S, 24> {
        let s = split(x, u);
        let kin = &self.core.kinematics;
        let k = kin.terms(&s.q);
        let idot = composite_inertia_rate(kin, &s.q, &s.qd);
        let r = rotation_zyx(&s.theta);
        let omega_b = s.omega - k.j_com_rot * s.qd;
        let iw = k.inertia * s.omega;
        let mut tau = Vector3::zeros();
        let mut force = Vector3::zeros();
        for i in 0..4 {
            tau += (k.feet_pos[i] - k.com).cross(&(r.transpose() * s.lambda[i]));
            force += s.lambda[i];
        }
        let b = tau - idot * s.omega - omega_b.cross(&iw);
        let inv = k
            .inertia
            .try_inverse()
            .unwrap_or_else(|| Matrix3::from_element(S::from(f64::NAN)));
        let theta_dot = angular_velocity_to_euler_rates(&s.theta) * omega_b;
        let omega_dot = inv * b;
        let v_dot = self.core.gravity.map(S::from) + force * S::from(1.0 / self.core.mass);
        let mut f = SVector::<S, 24>::zeros();
        f.fixed_rows_mut::<3>(0).copy_from(&theta_dot);
        f.fixed_rows_mut::<3>(3).copy_from(&s.v);
        f.fixed_rows_mut::<3>(6).copy_from(&omega_dot);
        f.fixed_rows_mut::<3>(9).copy_from(&v_dot);
        f.fixed_rows_mut::<12>(12).copy_from(&s.qd);
        f
    }

    /// Stance feet: world foot velocity 0 (3 rows); swing feet: with swing-foot tracking the
    /// world `x`, `y` foot velocity `Δ σ̇(t)` (2 rows), then the normal foot velocity `c(t)`
    /// (1 row) and zero force (3 rows); legs in order.
    #[state_input_equality]
    pub fn contact_constraints<S: Scalar>(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<S, 24>,
        u: &SVector<S, 24>,
    ) -> ConstraintVec<S, 24> {
        let s = split(x, u);
        let k = self.core.kinematics.terms(&s.q);
        let r = rotation_zyx(&s.theta);
        let omega_b = s.omega - k.j_com_rot * s.qd;
        let com_rate = k.a_linear * s.qd * S::from(1.0 / self.core.mass);
        let n = self.core.normal.map(S::from);
        let flags = ContactFlags::from_mode(mode);
        let mut g = ConstraintVec::new();
        for leg in Leg::ALL {
            let i = leg.index();
            let qi = s.qd.fixed_rows::<3>(3 * i).into_owned();
            let w = omega_b.cross(&(k.feet_pos[i] - k.com)) + k.feet_jac[i] * qi - com_rate;
            let foot_velocity = s.v + r * w;
            if flags.in_contact(leg) {
                g.extend(&foot_velocity);
            } else {
                if self.core.settings.swing_foothold_tracking {
                    let v = swing_horizontal_target(&self.core, &self.gait, &self.steps, leg, t);
                    g.push(foot_velocity[0] - v[0]);
                    g.push(foot_velocity[1] - v[1]);
                }
                g.push(n.dot(&foot_velocity) - swing_target(&self.core, &self.gait, leg, t));
                g.extend(&s.lambda[i]);
            }
        }
        g
    }

    /// Unilateral contact and smoothed friction cone per stance foot, then joint position and
    /// velocity limits.
    #[inequality]
    pub fn contact_and_joint_limits<S: Scalar>(
        &self,
        mode: Mode,
        _t: f64,
        x: &SVector<S, 24>,
        u: &SVector<S, 24>,
    ) -> ConstraintVec<S, 56> {
        let set = &self.core.settings;
        let (mu, eps) = (set.friction_coefficient, set.friction_regularization);
        let n = self.core.normal.map(S::from);
        let mut h = ConstraintVec::new();
        for leg in ContactFlags::from_mode(mode).stance_legs() {
            let l = u.fixed_rows::<3>(3 * leg.index()).into_owned();
            let ln = n.dot(&l);
            let lt = l - n * ln;
            h.push(ln);
            h.push(ln * mu - (lt.dot(&lt) + eps * eps).sqrt() + eps);
        }
        let core = &self.core;
        if set.joint_position_limits {
            for j in 0..12 {
                if core.lower[j].is_finite() {
                    h.push(x[12 + j] - core.lower[j]);
                }
                if core.upper[j].is_finite() {
                    h.push(S::from(core.upper[j]) - x[12 + j]);
                }
            }
        }
        if set.joint_velocity_limits {
            for j in 0..12 {
                if core.velocity[j].is_finite() {
                    h.push(S::from(core.velocity[j]) - u[12 + j]);
                    h.push(u[12 + j] + core.velocity[j]);
                }
            }
        }
        h
    }

    /// Residual of `L = ½‖x − x_d‖²_Q + ½‖u − u_d(σ)‖²_R`: `[√Q (x − x_d); √R (u − u_d)]`.
    #[running_cost(least_squares)]
    pub fn tracking_cost<S: Scalar>(
        &self,
        mode: Mode,
        t: f64,
        x: &SVector<S, 24>,
        u: &SVector<S, 24>,
    ) -> SVector<S, 48> {
        let ud = desired_input(&self.core, &self.gait, mode, t);
        SVector::from_fn(|i, _| {
            if i < 24 {
                (x[i] - self.goal[i]) * self.core.q_diag[i].sqrt()
            } else {
                (u[i - 24] - ud[i - 24]) * self.core.r_diag[i - 24].sqrt()
            }
        })
    }

    /// Residual of `Φ = ½‖x − x_d‖²_{Q_f}`: `√Q_f (x − x_d)`.
    #[terminal_cost(least_squares)]
    pub fn final_cost<S: Scalar>(
        &self,
        _mode: Mode,
        _t: f64,
        x: &SVector<S, 24>,
    ) -> SVector<S, 24> {
        SVector::from_fn(|i, _| (x[i] - self.goal[i]) * self.core.qf_diag[i].sqrt())
    }
}

/// The reference's model functions in one mode at one time, wrapped as `XuFunction`s, for
/// differentiating them outside the macro's impl (the tape-against-dual-numbers test and
/// `examples/tape_stats.rs`). Not a stable API.
#[doc(hidden)]
pub mod functions {
    use super::HyqReference;
    use nalgebra::SVector;
    use ocs_core::ad::XuFunction;
    use ocs_core::{ConstraintVec, Mode, Scalar};

    /// [`HyqReference::flow`].
    pub struct Flow<'a>(pub &'a HyqReference, pub Mode, pub f64);
    impl XuFunction<24, 24> for Flow<'_> {
        type Output<S: Scalar> = SVector<S, 24>;
        fn eval<S: Scalar>(&self, x: &SVector<S, 24>, u: &SVector<S, 24>) -> SVector<S, 24> {
            self.0.flow(self.1, self.2, x, u)
        }
    }

    /// [`HyqReference::contact_constraints`].
    pub struct Contact<'a>(pub &'a HyqReference, pub Mode, pub f64);
    impl XuFunction<24, 24> for Contact<'_> {
        type Output<S: Scalar> = ConstraintVec<S, 24>;
        fn eval<S: Scalar>(&self, x: &SVector<S, 24>, u: &SVector<S, 24>) -> ConstraintVec<S, 24> {
            self.0.contact_constraints(self.1, self.2, x, u)
        }
    }

    /// [`HyqReference::contact_and_joint_limits`].
    pub struct Limits<'a>(pub &'a HyqReference, pub Mode, pub f64);
    impl XuFunction<24, 24> for Limits<'_> {
        type Output<S: Scalar> = ConstraintVec<S, 56>;
        fn eval<S: Scalar>(&self, x: &SVector<S, 24>, u: &SVector<S, 24>) -> ConstraintVec<S, 56> {
            self.0.contact_and_joint_limits(self.1, self.2, x, u)
        }
    }
}
