//! Ready switched systems for ocs: [`cartpole`] (OCS2's swing-up) and [`switched_linear`] (a
//! solver test system), defined with the `#[system]` macro, and [`legged`] (quadrupeds from
//! their URDF, HyQ first), whose fast model is hand-written and checked against a macro-defined
//! reference.
#![warn(missing_docs)]

pub mod cartpole;
pub mod legged;
pub mod switched_linear;

pub use cartpole::Cartpole;
pub use switched_linear::SwitchedLinear;
