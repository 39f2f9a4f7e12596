//! **ocs** — optimal control of switched systems.
//!
//! A constrained, nonlinear, continuous-time SLQ solver for switched systems with a predefined
//! mode sequence and switching times, its parallel variant FastSLQ, and a real-time-iteration
//! MPC, after Farshidian et al., *Real-Time Motion Planning of Legged Robots: A Model Predictive
//! Control Approach* (Humanoids 2017).
//!
//! This facade re-exports the workspace crates:
//! - everything in [`ocs_core`] (problem, integrators, solvers) at the top level and as [`core`],
//! - the [`system`] macro that turns scalar-generic model functions into exact derivatives,
//! - [`models`] (cartpole, switched linear, HyQ), [`mpc`] (the closed loop) and [`plot`] (SVG
//!   plots for the examples).
//!
//! Define a system:
//! ```
//! use ocs::{Mode, Scalar, nalgebra::SVector};
//!
//! struct Integrator;
//!
//! #[ocs::system(states = 1, inputs = 1)]
//! impl Integrator {
//!     #[flow]
//!     fn flow<S: Scalar>(&self, _m: Mode, _t: f64, _x: &SVector<S, 1>, u: &SVector<S, 1>) -> SVector<S, 1> {
//!         *u
//!     }
//!     #[running_cost]
//!     fn cost<S: Scalar>(&self, _m: Mode, _t: f64, x: &SVector<S, 1>, u: &SVector<S, 1>) -> S {
//!         (x[0] * x[0] + u[0] * u[0]) * 0.5
//!     }
//! }
//!
//! use ocs::SwitchedSystem;
//! let mut lq = Integrator.create_lq_point();
//! Integrator.lq_model(Mode(0), 0.0, &SVector::from([2.0]), &SVector::from([3.0]), &mut lq).unwrap();
//! assert_eq!(lq.flow.b[(0, 0)], 1.0);
//! assert_eq!(lq.cost.dx[0], 2.0);
//! ```

pub use ocs_core as core;
pub use ocs_core::*;
pub use ocs_derive::system;
pub use ocs_models as models;
pub use ocs_mpc as mpc;
pub use ocs_plot as plot;
pub use ocs_viewer as viewer;

/// The linear algebra crate of every public type (re-exported so versions always match).
pub use ocs_core::__private::nalgebra;

/// `println!` for programs whose output may be piped: when the reader has gone (`| head`), the
/// rest of the output is dropped and the program carries on and exits normally, where
/// `println!` would panic. Another write error is reported once on stderr, then output is
/// dropped likewise. The examples print with it.
///
/// ```
/// ocs::outln!("cost {:.3}", 1.5);
/// ocs::outln!();
/// ```
#[macro_export]
macro_rules! outln {
    () => {
        $crate::__write_stdout_line(::std::format_args!(""))
    };
    ($($arg:tt)*) => {
        $crate::__write_stdout_line(::std::format_args!($($arg)*))
    };
}

/// The body of [`outln!`].
#[doc(hidden)]
pub fn __write_stdout_line(args: std::fmt::Arguments<'_>) {
    use std::io::Write;
    use std::sync::atomic::{AtomicBool, Ordering};
    static CLOSED: AtomicBool = AtomicBool::new(false);
    if CLOSED.load(Ordering::Relaxed) {
        return;
    }
    let mut out = std::io::stdout().lock();
    let written = out
        .write_fmt(args)
        .and_then(|()| out.write_all(b"\n"))
        .and_then(|()| out.flush());
    if let Err(e) = written {
        CLOSED.store(true, Ordering::Relaxed);
        if e.kind() != std::io::ErrorKind::BrokenPipe {
            eprintln!("cannot write to stdout ({e}); further output is dropped");
        }
    }
}
