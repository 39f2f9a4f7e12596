//! Ready switched systems for ocs, all defined with the `#[system]` macro:
//! [`cartpole`] (OCS2's swing-up), [`switched_linear`] (a solver test system) and
//! [`legged`] (quadrupeds, HyQ first).
#![warn(missing_docs)]

pub mod cartpole;
pub mod legged;
pub mod switched_linear;

pub use cartpole::Cartpole;
pub use switched_linear::SwitchedLinear;
