//! The swing-foot profile `c(t)`: the foot's velocity along the contact normal during a swing.
//!
//! With lift-off at `t_lo`, touch-down at `t_td`, `T = t_td − t_lo` and the phase variable
//! `s = (t − t_lo)/T ∈ [0, 1]`, the foot height above its lift-off point is the quartic
//!
//! ```text
//! z(s) = 16 h s² (1 − s)²,        ż(t) = c(t) = 32 h s (1 − s)(1 − 2s) / T,
//! ```
//!
//! the only symmetric quartic with `z(0) = z(1) = 0`, `ż(0) = ż(1) = 0` (no impact at
//! touch-down, the switched-model assumption of the paper, section III-B) and apex
//! `z(½) = h`. The model constrains the normal foot velocity to `c(t)`; integrated from a
//! foot at rest on the ground it traces `z(s)`. Outside `[t_lo, t_td]`, and for an unbounded
//! interval, `c = 0`.
//!
//! With swing-foot tracking ([`HyqSettings::swing_foothold_tracking`](super::HyqSettings)) the
//! foot also moves tangentially by a planned step `Δ` (lift-off point to foothold) along the
//! quintic `σ(s) = 10s³ − 15s⁴ + 6s⁵`: tangential velocity `Δ σ'(s) / T`, zero with zero
//! acceleration at both ends, so the foot lands without horizontal speed.

use serde::{Deserialize, Serialize};

/// A swing profile with a settable apex height (see the [module docs](self)).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SwingProfile {
    /// Apex height `h` above the lift-off point \[m\].
    pub apex_height: f64,
}

impl SwingProfile {
    /// A profile with apex height `h`.
    pub const fn new(apex_height: f64) -> Self {
        Self { apex_height }
    }

    /// `s = (t − t_lo)/(t_td − t_lo)` clamped to `[0, 1]`, or `None` for an empty or
    /// unbounded interval.
    fn phase(lift_off: f64, touch_down: f64, t: f64) -> Option<(f64, f64)> {
        let period = touch_down - lift_off;
        (period.is_finite() && period > 0.0)
            .then(|| (((t - lift_off) / period).clamp(0.0, 1.0), period))
    }

    /// Foot height `z = 16 h s² (1 − s)²` above the lift-off point \[m\].
    pub fn height(&self, lift_off: f64, touch_down: f64, t: f64) -> f64 {
        Self::phase(lift_off, touch_down, t).map_or(0.0, |(s, _)| {
            let w = s * (1.0 - s);
            16.0 * self.apex_height * w * w
        })
    }

    /// Normal foot velocity `c(t) = 32 h s (1 − s)(1 − 2s) / T` \[m/s\].
    pub fn velocity(&self, lift_off: f64, touch_down: f64, t: f64) -> f64 {
        Self::phase(lift_off, touch_down, t).map_or(0.0, |(s, period)| {
            32.0 * self.apex_height * s * (1.0 - s) * (1.0 - 2.0 * s) / period
        })
    }
}

impl SwingProfile {
    /// `σ'(s) / T`, the rate of the tangential step fraction `σ(s) = 10s³ − 15s⁴ + 6s⁵`
    /// \[1/s\]; 0 outside the swing. The tangential foot velocity is `Δ` times this.
    pub fn step_rate(&self, lift_off: f64, touch_down: f64, t: f64) -> f64 {
        Self::phase(lift_off, touch_down, t).map_or(0.0, |(s, period)| {
            let w = s * (1.0 - s);
            30.0 * w * w / period
        })
    }
}

impl Default for SwingProfile {
    /// Apex height 0.1 m.
    fn default() -> Self {
        Self::new(0.1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_step_rate_integrates_to_one_and_vanishes_at_the_ends() {
        let p = SwingProfile::default();
        let (lo, td) = (0.2, 0.6);
        let n = 4000;
        let h = (td - lo) / n as f64;
        let total: f64 = (0..n)
            .map(|k| p.step_rate(lo, td, lo + (k as f64 + 0.5) * h) * h)
            .sum();
        assert!((total - 1.0).abs() < 1e-6, "{total}");
        assert_eq!(p.step_rate(lo, td, lo), 0.0);
        assert_eq!(p.step_rate(lo, td, td), 0.0);
        assert_eq!(p.step_rate(lo, f64::INFINITY, 0.3), 0.0);
    }
}
