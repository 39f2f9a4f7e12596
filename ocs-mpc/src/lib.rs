//! Real-time-iteration MPC for switched systems (Algorithm 2 of the paper), and the logs and
//! plots of solver runs.
//!
//! The MPC loop, the policy buffer between solver and controller, and the closed-loop
//! simulator come with the MPC issue; today this crate holds the plotting used by the examples.
#![warn(missing_docs)]

pub mod plot;
