//! A fixed-capacity vector for constraint values whose count varies with the mode.

use crate::Scalar;

/// Constraint values `g_1 … g_n`, `n ≤ CAP`, on the stack.
///
/// Model functions return one of these when the number of active constraints depends on the
/// mode (a legged robot has more constraints when more feet swing). `CAP` is the most any mode
/// has; [`push`](Self::push) beyond it is recorded and reported by the solver as
/// [`ModelError::CapacityExceeded`](crate::ModelError::CapacityExceeded), never silently dropped.
#[derive(Clone, Copy, Debug)]
pub struct ConstraintVec<S, const CAP: usize> {
    data: [S; CAP],
    len: usize,
    overflow: usize,
}

impl<S: Scalar, const CAP: usize> ConstraintVec<S, CAP> {
    /// An empty list.
    #[inline]
    pub fn new() -> Self {
        Self {
            data: [S::zero(); CAP],
            len: 0,
            overflow: 0,
        }
    }

    /// Appends one constraint value.
    #[inline]
    pub fn push(&mut self, value: S) {
        if self.len < CAP {
            self.data[self.len] = value;
            self.len += 1;
        } else {
            self.overflow += 1;
        }
    }

    /// Appends every entry of a vector.
    #[inline]
    pub fn extend<const N: usize>(&mut self, values: &nalgebra::SVector<S, N>) {
        for v in values.iter() {
            self.push(*v);
        }
    }

    /// Number of values pushed within capacity.
    #[inline]
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when nothing was pushed.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Number of pushes that did not fit (0 for a correct model).
    #[inline]
    pub fn overflow(&self) -> usize {
        self.overflow
    }

    /// The values pushed.
    #[inline]
    pub fn as_slice(&self) -> &[S] {
        &self.data[..self.len]
    }
}

impl<S: Scalar, const CAP: usize> Default for ConstraintVec<S, CAP> {
    fn default() -> Self {
        Self::new()
    }
}

/// What a model's constraint function may return: a fixed vector (every entry always active)
/// or a [`ConstraintVec`] (a mode-dependent count).
pub trait ConstraintValues<S> {
    /// Largest number of values this type can hold.
    const CAPACITY: usize;
    /// Number of active values.
    fn count(&self) -> usize;
    /// Value `i < count()`.
    fn get(&self, i: usize) -> S;
    /// Values that did not fit.
    fn overflow(&self) -> usize {
        0
    }
}

impl<S: Scalar, const N: usize> ConstraintValues<S> for nalgebra::SVector<S, N> {
    const CAPACITY: usize = N;
    #[inline]
    fn count(&self) -> usize {
        N
    }
    #[inline]
    fn get(&self, i: usize) -> S {
        self[i]
    }
}

impl<S: Scalar, const CAP: usize> ConstraintValues<S> for ConstraintVec<S, CAP> {
    const CAPACITY: usize = CAP;
    #[inline]
    fn count(&self) -> usize {
        self.len
    }
    #[inline]
    fn get(&self, i: usize) -> S {
        self.data[i]
    }
    #[inline]
    fn overflow(&self) -> usize {
        self.overflow
    }
}

impl<S: Scalar> ConstraintValues<S> for S {
    const CAPACITY: usize = 1;
    #[inline]
    fn count(&self) -> usize {
        1
    }
    #[inline]
    fn get(&self, _i: usize) -> S {
        *self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn push_beyond_capacity_is_counted_not_stored() {
        let mut c = ConstraintVec::<f64, 2>::new();
        assert!(c.is_empty());
        c.push(1.0);
        c.push(2.0);
        c.push(3.0);
        assert_eq!(c.as_slice(), &[1.0, 2.0]);
        assert_eq!(c.overflow(), 1);
        assert_eq!(ConstraintValues::count(&c), 2);
    }
}
