//! The controller: reads the newest plan without waiting and evaluates its policy
//! `u(x, t) = u_ff(t) + K(t) x` at its own rate, holding the input in between.
//!
//! The policy is evaluated as the solver applied it ([`Policy::evaluate`]: the affine law,
//! then the solve's inequality projection in the mode the policy has at `t`), so the
//! controller reproduces the plan's inputs along the plan.
//!
//! [`Policy::evaluate`]: ocs_core::Policy::evaluate

use crate::buffer::PolicyBuffer;
use crate::mpc::Plan;
use nalgebra::SVector;
use ocs_core::{ProjectionBuffers, SwitchedSystem};
use std::sync::Arc;

/// Evaluates the newest plan's policy at a fixed rate.
#[derive(Debug)]
pub struct Controller<Sys, const NX: usize, const NU: usize> {
    sys: Sys,
    buffers: ProjectionBuffers,
    projection_failures: u64,
    plan: Option<Arc<Plan<NX, NU>>>,
    version: u64,
    period: f64,
    next: f64,
    held: SVector<f64, NU>,
    switches: u64,
}

impl<Sys, const NX: usize, const NU: usize> Controller<Sys, NX, NU>
where
    Sys: SwitchedSystem<NX, NU>,
{
    /// A controller evaluating at `rate_hz`, projecting with `sys`'s inequalities.
    pub fn new(sys: Sys, rate_hz: f64) -> Self {
        Self {
            buffers: ProjectionBuffers::new(&sys),
            sys,
            projection_failures: 0,
            plan: None,
            version: 0,
            period: 1.0 / rate_hz,
            next: f64::NEG_INFINITY,
            held: SVector::zeros(),
            switches: 0,
        }
    }

    /// Takes the buffer's newest plan if one arrived since the last look (one atomic load
    /// when nothing did).
    pub fn refresh(&mut self, buffer: &PolicyBuffer<Plan<NX, NU>>) {
        let v = buffer.version();
        if v != self.version {
            if let Some(s) = buffer.latest() {
                self.plan = Some(s.value);
                self.switches += 1;
            }
            self.version = v;
        }
    }

    /// The plan in use.
    pub fn plan(&self) -> Option<&Arc<Plan<NX, NU>>> {
        self.plan.as_ref()
    }

    /// Evaluations where the inequality projection failed and the raw law was used.
    pub fn projection_failures(&self) -> u64 {
        self.projection_failures
    }

    /// How many plans the controller has switched to.
    pub fn plans_used(&self) -> u64 {
        self.switches
    }

    /// The input at `(t, x)`: the policy evaluated when a control period has passed, else the
    /// held value. `None` before the first plan.
    pub fn input(&mut self, t: f64, x: &SVector<f64, NX>) -> Option<SVector<f64, NU>> {
        let plan = self.plan.as_ref()?;
        if t + 1e-9 >= self.next {
            self.held = match plan
                .policy
                .evaluate(&self.sys, t, x, false, &mut self.buffers)
            {
                Ok(u) => u,
                Err(_) => {
                    // The model could not evaluate the inequalities: the raw law.
                    self.projection_failures += 1;
                    plan.policy.input(t, x, false)
                }
            };
            self.next = if self.next.is_finite() {
                // Fixed ticks, no drift; skip ticks missed by a late caller.
                let mut n = self.next + self.period;
                while n <= t + 1e-9 {
                    n += self.period;
                }
                n
            } else {
                t + self.period
            };
        }
        Some(self.held)
    }
}
