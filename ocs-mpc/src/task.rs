//! The HyQ tasks of section IV-A as planners: trotting in place and going to a goal.

use crate::mpc::{Mpc, MpcError, Plan};
use crate::settings::MpcSettings;
use nalgebra::{SVector, Vector2};
use ocs_models::legged::{Gait, GaitSchedule, Hyq};
use std::sync::Arc;

/// Something that turns a measurement into a plan: the MPC, possibly with a task around it.
/// `Send`, so the real-time loop can run it on its own thread.
pub trait Planner<const NX: usize, const NU: usize>: Send {
    /// One call from the measurement `(t, x)`.
    fn plan(&mut self, t: f64, x: &SVector<f64, NX>) -> Result<Arc<Plan<NX, NU>>, MpcError>;
}

impl<Sys, const NX: usize, const NU: usize> Planner<NX, NU> for Mpc<Sys, NX, NU>
where
    Sys: crate::mpc::GaitedSystem<NX, NU> + Send,
{
    fn plan(&mut self, t: f64, x: &SVector<f64, NX>) -> Result<Arc<Plan<NX, NU>>, MpcError> {
        self.advance(t, x)
    }
}

/// What the robot is asked to do.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Task {
    /// Hold the standing pose (at the start position) while trotting.
    TrotInPlace,
    /// Move the CoM by `displacement` (world x, y) from `start` on. The number of steps is
    /// `⌈|d| / stride⌉` (the paper's average stride, 0.35 m) and the goal moves to the target
    /// over that many gait phases; then the robot trots in place at the goal.
    GoTo {
        /// Displacement \[m\].
        displacement: [f64; 2],
        /// When the command arrives \[s\].
        start: f64,
        /// Average stride length \[m\].
        stride: f64,
    },
}

impl Task {
    /// The commanded go-to of `dx, dy` metres from `start` with the paper's 0.35 m stride.
    pub fn go_to(dx: f64, dy: f64, start: f64) -> Self {
        Task::GoTo {
            displacement: [dx, dy],
            start,
            stride: 0.35,
        }
    }
}

/// The HyQ MPC running a [`Task`]: before every call it sets the cost's goal state to where
/// the task wants the CoM at the end of the horizon.
pub struct HyqMpc {
    /// The MPC.
    pub mpc: Mpc<Hyq, 24, 24>,
    /// The task.
    pub task: Task,
    home: SVector<f64, 24>,
    phase: f64,
}

impl HyqMpc {
    /// An MPC for `hyq` whose gait schedule the horizon follows, with the goal state at
    /// `home` (e.g. the standing state at the start position).
    pub fn new(
        hyq: Hyq,
        settings: MpcSettings,
        task: Task,
        home: SVector<f64, 24>,
    ) -> Result<Self, MpcError> {
        let phase = hyq.gait_schedule().segments().last().map_or(0.4, |s| {
            s.gait.cycle_duration() / s.gait.phases().len() as f64
        });
        let mut mpc = Mpc::new(hyq, settings)?;
        mpc.system_mut().set_goal(home);
        Ok(Self {
            mpc,
            task,
            home,
            phase,
        })
    }

    /// The commanded CoM position (x, y) at `t`.
    pub fn goal_xy(&self, t: f64) -> Vector2<f64> {
        let home = Vector2::new(self.home[3], self.home[4]);
        match self.task {
            Task::TrotInPlace => home,
            Task::GoTo {
                displacement,
                start,
                stride,
            } => {
                let d = Vector2::from(displacement);
                let steps = (d.norm() / stride.max(1e-6)).ceil().max(1.0);
                let s = ((t - start) / (steps * self.phase)).clamp(0.0, 1.0);
                home + d * s
            }
        }
    }

    /// The final commanded CoM position (x, y).
    pub fn target_xy(&self) -> Vector2<f64> {
        self.goal_xy(f64::INFINITY)
    }
}

impl Planner<24, 24> for HyqMpc {
    fn plan(&mut self, t: f64, x: &SVector<f64, 24>) -> Result<Arc<Plan<24, 24>>, MpcError> {
        let tf = self.mpc.horizon_end(t);
        let g = self.goal_xy(tf);
        let mut goal = self.home;
        goal[3] = g[0];
        goal[4] = g[1];
        self.mpc.system_mut().set_goal(goal);
        self.mpc.advance(t, x)
    }
}

/// HyQ standing in four-leg stance for `stand` seconds from `t0`, then trotting with `gait`:
/// the schedule of a run that starts from standing.
pub fn stand_then(gait: Gait, t0: f64, stand: f64) -> GaitSchedule {
    let schedule = if stand > 0.0 {
        GaitSchedule::periodic(Gait::stance(), t0).and_then(|s| s.then(t0 + stand, gait.clone()))
    } else {
        GaitSchedule::periodic(gait.clone(), t0)
    };
    // Both are valid for finite times (the stance and the given gait are valid gaits).
    schedule.unwrap_or_else(|_| GaitSchedule::default())
}
