//! ZYX Euler angles of the base: rotation, angular-velocity maps and their derivatives.
//!
//! `θ = (ψ, ϑ, φ)` = (yaw, pitch, roll), in the order the rotations are applied from the world:
//!
//! ```text
//! R(θ) = Rz(ψ) Ry(ϑ) Rx(φ)            (x_world = R x_base)
//! ```
//!
//! The base-frame angular velocity is `ω_B = E(θ) θ̇`, where the columns of `E` are the three
//! rotation axes seen in the base frame, `E_ψ = Rᵀe_z = (−sϑ, cϑ sφ, cϑ cφ)`,
//! `E_ϑ = Rxᵀe_y = (0, cφ, −sφ)`, `E_φ = e_x`, and its inverse (singular at `ϑ = ±π/2`) is
//!
//! ```text
//!         ⎡ 0   sφ/cϑ   cφ/cϑ ⎤
//! T(θ) =  ⎢ 0   cφ      −sφ   ⎥ ,    θ̇ = T(θ) ω_B.
//!         ⎣ 1   sφ tϑ   cφ tϑ ⎦
//! ```
//!
//! The partial derivatives of `R` are `∂R/∂θ_k = R [E_k]×` (each angle turns the base about its
//! own axis), so `∂(R w)/∂θ_k = R (E_k × w)` and `∂(Rᵀ w)/∂θ_k = (Rᵀ w) × E_k`.

use nalgebra::{Matrix3, Vector3};
use ocs_core::Scalar;

/// `R(θ) = Rz(ψ) Ry(ϑ) Rx(φ)` for `θ = (ψ, ϑ, φ)`.
pub fn rotation_zyx<S: Scalar>(theta: &Vector3<S>) -> Matrix3<S> {
    let (sz, cz) = theta[0].sin_cos();
    let (sy, cy) = theta[1].sin_cos();
    let (sx, cx) = theta[2].sin_cos();
    Matrix3::new(
        cz * cy,
        cz * sy * sx - sz * cx,
        cz * sy * cx + sz * sx,
        sz * cy,
        sz * sy * sx + cz * cx,
        sz * sy * cx - cz * sx,
        -sy,
        cy * sx,
        cy * cx,
    )
}

/// `E(θ)`: base-frame angular velocity per Euler-angle rate, `ω_B = E θ̇`; column `k` is the
/// axis of angle `k` in the base frame.
pub fn euler_rates_to_angular_velocity<S: Scalar>(theta: &Vector3<S>) -> Matrix3<S> {
    let (sy, cy) = theta[1].sin_cos();
    let (sx, cx) = theta[2].sin_cos();
    let (o, l) = (S::zero(), S::one());
    Matrix3::new(-sy, o, l, cy * sx, cx, o, cy * cx, -sx, o)
}

/// `T(θ) = E(θ)⁻¹`: Euler-angle rates per base-frame angular velocity, `θ̇ = T ω_B`.
pub fn angular_velocity_to_euler_rates<S: Scalar>(theta: &Vector3<S>) -> Matrix3<S> {
    let (sy, cy) = theta[1].sin_cos();
    let (sx, cx) = theta[2].sin_cos();
    let o = S::zero();
    let ty = sy / cy;
    Matrix3::new(o, sx / cy, cx / cy, o, cx, -sx, S::one(), sx * ty, cx * ty)
}

/// `(R(θ), T(θ), E(θ))` from one evaluation of the sines and cosines.
pub(crate) fn euler_maps(theta: &Vector3<f64>) -> (Matrix3<f64>, Matrix3<f64>, Matrix3<f64>) {
    let r = rotation_zyx(theta);
    let (sy, cy) = theta[1].sin_cos();
    let (sx, cx) = theta[2].sin_cos();
    let ty = sy / cy;
    let t = Matrix3::new(0.0, sx / cy, cx / cy, 0.0, cx, -sx, 1.0, sx * ty, cx * ty);
    let e = Matrix3::new(-sy, 0.0, 1.0, cy * sx, cx, 0.0, cy * cx, -sx, 0.0);
    (r, t, e)
}

/// `∂(T(θ) w)/∂θ` for a fixed `w` (columns ψ, ϑ, φ). With `a = sφ w_y + cφ w_z` and
/// `b = cφ w_y − sφ w_z`: `T w = (a/cϑ, b, w_x + a tϑ)`, `∂a/∂φ = b`, `∂b/∂φ = −a`.
pub(crate) fn euler_rates_jacobian(theta: &Vector3<f64>, w: &Vector3<f64>) -> Matrix3<f64> {
    let (sy, cy) = theta[1].sin_cos();
    let (sx, cx) = theta[2].sin_cos();
    let a = sx * w[1] + cx * w[2];
    let b = cx * w[1] - sx * w[2];
    let inv_c = 1.0 / cy;
    let inv_c2 = inv_c * inv_c;
    Matrix3::new(
        0.0,
        a * sy * inv_c2,
        b * inv_c,
        0.0,
        0.0,
        -a,
        0.0,
        a * inv_c2,
        b * sy * inv_c,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn skew(w: &Vector3<f64>) -> Matrix3<f64> {
        Matrix3::new(0.0, -w[2], w[1], w[2], 0.0, -w[0], -w[1], w[0], 0.0)
    }

    #[test]
    fn rotation_matches_nalgebra_and_t_inverts_e() {
        let th = Vector3::new(0.7, -0.4, 0.25);
        let r = rotation_zyx(&th);
        let na = nalgebra::Rotation3::from_euler_angles(th[2], th[1], th[0]);
        assert!((r - na.matrix()).abs().max() < 1e-15);
        let e = euler_rates_to_angular_velocity(&th);
        let t = angular_velocity_to_euler_rates(&th);
        assert!((t * e - Matrix3::identity()).abs().max() < 1e-15);
    }

    #[test]
    fn euler_maps_are_the_generic_ones() {
        let th = Vector3::new(0.3, -0.2, 1.1);
        let (r, t, e) = euler_maps(&th);
        assert_eq!(r, rotation_zyx(&th));
        assert_eq!(t, angular_velocity_to_euler_rates(&th));
        assert_eq!(e, euler_rates_to_angular_velocity(&th));
    }

    #[test]
    fn rotation_derivative_is_r_times_axis_cross() {
        let th = Vector3::new(-1.1, 0.3, 0.8);
        let r = rotation_zyx(&th);
        let e = euler_rates_to_angular_velocity(&th);
        let h = 1e-6;
        for k in 0..3 {
            let mut p = th;
            let mut m = th;
            p[k] += h;
            m[k] -= h;
            let fd = (rotation_zyx(&p) - rotation_zyx(&m)) / (2.0 * h);
            let exact = r * skew(&e.column(k).into_owned());
            assert!((fd - exact).abs().max() < 1e-9, "angle {k}");
        }
    }

    #[test]
    fn euler_rate_jacobian_matches_finite_differences() {
        let th = Vector3::new(0.2, 0.5, -0.9);
        let w = Vector3::new(0.3, -1.2, 0.7);
        let jac = euler_rates_jacobian(&th, &w);
        let h = 1e-6;
        for k in 0..3 {
            let mut p = th;
            let mut m = th;
            p[k] += h;
            m[k] -= h;
            let fd = (angular_velocity_to_euler_rates(&p) * w
                - angular_velocity_to_euler_rates(&m) * w)
                / (2.0 * h);
            assert!((fd - jac.column(k)).abs().max() < 1e-9, "angle {k}");
        }
    }
}
