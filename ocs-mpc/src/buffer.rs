//! The hand-over between the MPC and the controller: the newest valid plan, time-stamped.
//!
//! Publishing swaps an `Arc` into the slot; reading clones the `Arc` out. The lock is held
//! only for that swap or clone (never during a solve, never while a plan is dropped), so the
//! controller never waits for the solver. A version counter lets the controller skip the lock
//! entirely while nothing new has arrived. Neither side allocates: the MPC refills a plan once
//! the buffer and the controller have let go of it ([`crate::mpc`]).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

/// A value and the time it was published at (simulated or wall time of the loop).
#[derive(Debug)]
pub struct Stamped<T> {
    /// Publication time \[s\].
    pub stamp: f64,
    /// The value.
    pub value: Arc<T>,
}

impl<T> Clone for Stamped<T> {
    fn clone(&self) -> Self {
        Self {
            stamp: self.stamp,
            value: Arc::clone(&self.value),
        }
    }
}

/// The newest published value (a plan), shared between threads.
#[derive(Debug)]
pub struct PolicyBuffer<T> {
    slot: Mutex<Option<Stamped<T>>>,
    version: AtomicU64,
}

impl<T> Default for PolicyBuffer<T> {
    fn default() -> Self {
        Self {
            slot: Mutex::new(None),
            version: AtomicU64::new(0),
        }
    }
}

impl<T> PolicyBuffer<T> {
    /// An empty buffer.
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, Option<Stamped<T>>> {
        // A panic elsewhere while holding the lock cannot leave a half-written `Option<Arc>`:
        // the value is still whole, so poisoning is ignored.
        self.slot.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Makes `value` the newest, stamped `stamp`. The previous value is dropped after the
    /// lock is released.
    pub fn publish(&self, stamp: f64, value: Arc<T>) {
        let old = {
            let mut slot = self.lock();
            let old = slot.replace(Stamped { stamp, value });
            self.version.fetch_add(1, Ordering::Release);
            old
        };
        drop(old);
    }

    /// The newest value, if any.
    pub fn latest(&self) -> Option<Stamped<T>> {
        self.lock().clone()
    }

    /// Number of publications so far (changes whenever a new value is in).
    pub fn version(&self) -> u64 {
        self.version.load(Ordering::Acquire)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::thread;

    #[test]
    fn readers_see_the_newest_and_never_a_torn_value() {
        let buf = Arc::new(PolicyBuffer::<Vec<u64>>::new());
        assert!(buf.latest().is_none());
        let writer = {
            let buf = Arc::clone(&buf);
            thread::spawn(move || {
                for k in 0..2000u64 {
                    buf.publish(k as f64, Arc::new(vec![k; 64]));
                }
            })
        };
        let mut last = 0.0;
        for _ in 0..20000 {
            if let Some(s) = buf.latest() {
                assert!(s.stamp >= last, "stamps go forward");
                last = s.stamp;
                assert!(s.value.iter().all(|&v| v as f64 == s.stamp));
            }
        }
        writer.join().unwrap();
        assert_eq!(buf.version(), 2000);
        assert_eq!(buf.latest().unwrap().stamp, 1999.0);
    }

    #[test]
    fn plans_are_send_and_sync() {
        fn check<T: Send + Sync>() {}
        check::<PolicyBuffer<crate::Plan<24, 24>>>();
    }
}
