//! Real-time-iteration MPC for switched systems (Algorithm 2 of the paper).
//!
//! Not built yet: the MPC loop, the policy buffer between solver and controller, and the
//! closed-loop simulator come after the SLQ and FastSLQ solvers (see the project issues).
#![warn(missing_docs)]
