//! Real-time-iteration MPC for switched systems (section II-D and Algorithm 2 of Farshidian et
//! al., 2017) and the closed loop around it.
//!
//! ```text
//! MPC thread   (t, x) ─► Mpc::advance (horizon by whole modes, feedback-corrected warm start,
//!                        one iteration) ─► Plan (a plain Send value) ─► PolicyBuffer
//! PolicyBuffer the newest valid plan, time-stamped; publishing swaps it in, reading never waits
//! Controller   every tick: read the buffer ─► u = u_ff(t) + K(t)·x ─► Plant::step(u, dt)
//! Plant        a trait: the contact-consistent HyQ simulator now, a physics simulator later
//! Clock        simulated (fixed MPC rate, modelled delay, bit-reproducible) or wall clock
//! ```
//!
//! - [`settings`]: [`MpcSettings`] and [`MpcConfig`] (MPC + model + gait, one TOML file).
//! - [`mpc`]: [`Mpc`] (Algorithm 2) over any [`GaitedSystem`], and the [`Plan`] it returns.
//! - [`buffer`]: [`PolicyBuffer`]; [`controller`]: [`Controller`].
//! - [`plant`]: [`Plant`] and [`HyqPlant`], the HyQ simulator with pushes, mismatch and noise.
//! - [`task`]: the [`Planner`] trait and the HyQ tasks (trot in place, go-to).
//! - [`runtime`]: the closed loop on either [`Clock`], with its [`RunLog`];
//!   [`summary`]: the figures of a run ([`Summary`], including the rule for "fell");
//!   [`report`]: its CSV logs, SVG plots and `summary.json`.
#![warn(missing_docs)]

pub mod buffer;
pub mod controller;
pub mod mpc;
pub mod plant;
pub mod report;
pub mod runtime;
pub mod settings;
pub mod summary;
pub mod task;

pub use buffer::{PolicyBuffer, Stamped};
pub use controller::Controller;
pub use mpc::{
    extend_policy, feedback_corrected, with_lqr_tail, GaitedSystem, LqrLaw, Mpc, MpcError, PhaseMs,
    Plan,
};
pub use plant::{HyqPlant, HyqPlantSettings, Noise, Plant, PlantError, Push, StepReport};
pub use report::{write_report, ReportError};
pub use runtime::{fallen, run, CallLog, Clock, RunLog, RunOptions, StepLog};
pub use settings::{
    MpcConfig, MpcSettings, MpcSettingsError, SolverKind, TerminalSettings, MAX_DELAY_S,
    MAX_MODES_AHEAD,
};
pub use summary::{summarize, Summary};
pub use task::{stand_then, HyqMpc, Planner, Task};
