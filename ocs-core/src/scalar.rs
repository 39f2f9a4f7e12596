//! The scalar type user models are written in.
//!
//! A model function is written once, generic over `S: Scalar`. The solver calls it with `f64`
//! to evaluate and with num-dual's forward-mode dual numbers to differentiate; the user never
//! builds or seeds a dual number.

use nalgebra::RealField;
use num_dual::{DualNum, DualStruct};
use std::ops::{Add, AddAssign, Div, DivAssign, Mul, MulAssign, Sub, SubAssign};

/// A real number or a forward-mode dual number over `f64`.
///
/// Everything nalgebra's [`RealField`] offers is available (`sin`, `sqrt`, `atan2`, matrix
/// products, rotations), plus mixed arithmetic with plain `f64` on the right (`x * 2.0`,
/// `x + 1.0`). Model parameters stay `f64`; lift a parameter into the scalar with
/// `S::from(p)` or multiply it in from the right. Write `x * 2.0`, not `2.0 * x`: the left
/// operand must be the scalar.
///
/// Branch on [`Scalar::value`], the real part, never on a dual number's derivative parts.
pub trait Scalar:
    RealField
    + Copy
    + From<f64>
    + Add<f64, Output = Self>
    + Sub<f64, Output = Self>
    + Mul<f64, Output = Self>
    + Div<f64, Output = Self>
    + AddAssign<f64>
    + SubAssign<f64>
    + MulAssign<f64>
    + DivAssign<f64>
    + Send
    + Sync
    + 'static
{
    /// The real part (the value without derivatives).
    fn value(&self) -> f64;

    /// A constant, shorthand for `S::from(c)`.
    #[inline]
    fn c(c: f64) -> Self {
        Self::from(c)
    }
}

impl<T> Scalar for T
where
    T: DualNum<Primitive = f64>
        + DualStruct<Real = f64>
        + RealField
        + Copy
        + From<f64>
        + Add<f64, Output = T>
        + Sub<f64, Output = T>
        + Mul<f64, Output = T>
        + Div<f64, Output = T>
        + AddAssign<f64>
        + SubAssign<f64>
        + MulAssign<f64>
        + DivAssign<f64>
        + Send
        + Sync
        + 'static,
{
    #[inline]
    fn value(&self) -> f64 {
        DualStruct::re(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use num_dual::DualSVec64;

    fn poly<S: Scalar>(x: S) -> S {
        x * x * 3.0 + x.sin() - S::c(1.0)
    }

    #[test]
    fn f64_and_dual_agree_on_value_and_derivative() {
        let x = 0.7;
        let d = poly(DualSVec64::<1>::from_re(x).derivative(0));
        assert_eq!(d.value(), poly(x));
        let eps = d.eps.0.unwrap()[0];
        assert!((eps - (6.0 * x + x.cos())).abs() < 1e-14);
    }
}
