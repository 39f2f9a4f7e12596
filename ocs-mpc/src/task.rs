//! The HyQ tasks of section IV-A as planners: trotting in place and going to a goal.

use crate::mpc::{Mpc, MpcError, Plan};
use crate::settings::MpcSettings;
use nalgebra::{SVector, Vector2};
use ocs_models::legged::hyq::{PlannedStep, StepPlan};
use ocs_models::legged::{Gait, GaitSchedule, Hyq, Leg};
use std::sync::Arc;

/// Something that turns a measurement into a plan: the MPC, possibly with a task around it.
/// `Send`, so the real-time loop can run it on its own thread.
pub trait Planner<const NX: usize, const NU: usize>: Send {
    /// One call from the measurement `(t, x)`.
    fn plan(&mut self, t: f64, x: &SVector<f64, NX>) -> Result<Arc<Plan<NX, NU>>, MpcError>;

    /// The footholds planned so far, the last plan of each swing: `(leg, touch-down time,
    /// world (x, y))`. Empty for a planner that plans none.
    fn footholds(&self) -> Vec<(usize, f64, [f64; 2])> {
        Vec::new()
    }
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
    /// Move the CoM by `displacement` (world x, y) from `start` on. The number of strides is
    /// `⌈|d| / stride⌉` (the paper's average stride, 0.35 m; a stride is one gait cycle, every
    /// leg stepping once) and the goal moves to the target at constant speed over that many
    /// gait cycles; then the robot trots in place at the goal.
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
/// the task wants the CoM at the end of the horizon, and, when the model tracks swing feet
/// ([`HyqSettings::swing_foothold_tracking`](ocs_models::legged::HyqSettings)), plans the
/// footholds of every swing in the horizon (Raibert's heuristic):
///
/// ```text
/// p_fh = c_ref(t_td) + r_i^stand + ½ T_stance v_cmd + √(h/g) (v − v_cmd)
/// ```
///
/// with `c_ref` the task's CoM reference, `r_i^stand` the foot's standing offset from the CoM,
/// `v_cmd` the reference velocity and the capture term (measured CoM velocity `v`, CoM height
/// `h`) for the current and next swing only. Each step runs from the foot's lift-off point (its
/// measured position while in stance, else the previous planned foothold) to `p_fh`. A
/// foothold is replanned at every call until its swing lifts off and frozen from then on: the
/// model tracks the step as a velocity profile from the lift-off point, so a target that moved
/// mid-swing (the go-to's velocity term, a push's capture term) would be missed by the part of
/// the step already taken.
pub struct HyqMpc {
    /// The MPC.
    pub mpc: Mpc<Hyq, 24, 24>,
    /// The task.
    pub task: Task,
    home: SVector<f64, 24>,
    cycle: f64,
    stand: [Vector2<f64>; 4],
    lift_off: Option<[Vector2<f64>; 4]>,
    footholds: Vec<(usize, f64, [f64; 2])>,
    /// The step plan being built, swapped with the model's each call (no allocation).
    steps: StepPlan,
}

/// Footholds the log holds without growing: about 25 minutes of the trot (two swings per
/// 0.4 s phase), so a warm call does not allocate for it.
const FOOTHOLD_CAPACITY: usize = 8192;

impl HyqMpc {
    /// An MPC for `hyq` whose gait schedule the horizon follows, with the goal state at
    /// `home` (e.g. the standing state at the start position).
    pub fn new(
        hyq: Hyq,
        settings: MpcSettings,
        task: Task,
        home: SVector<f64, 24>,
    ) -> Result<Self, MpcError> {
        let cycle = hyq
            .gait_schedule()
            .segments()
            .last()
            .map_or(0.8, |s| s.gait.cycle_duration());
        let standing = hyq.standing_state();
        let sf = hyq.feet_positions(&standing);
        let stand =
            [0, 1, 2, 3].map(|i| Vector2::new(sf[i][0] - standing[3], sf[i][1] - standing[4]));
        let mut mpc = Mpc::new(hyq, settings)?;
        mpc.system_mut().set_goal(home);
        Ok(Self {
            mpc,
            task,
            home,
            cycle,
            stand,
            lift_off: None,
            footholds: Vec::with_capacity(FOOTHOLD_CAPACITY),
            steps: StepPlan::default(),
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
                let s = ((t - start) / (steps * self.cycle)).clamp(0.0, 1.0);
                home + d * s
            }
        }
    }

    /// The reference CoM velocity (x, y) at `t`.
    pub fn goal_velocity(&self, t: f64) -> Vector2<f64> {
        let h = 1e-3;
        (self.goal_xy(t + h) - self.goal_xy(t - h)) / (2.0 * h)
    }

    /// The planned steps of every swing of every leg on `[t, tf]` (see the type docs).
    pub fn plan_steps(&mut self, t: f64, x: &SVector<f64, 24>, tf: f64) -> StepPlan {
        let mut plan = StepPlan::default();
        self.plan_steps_into(t, x, tf, &mut plan);
        plan
    }

    /// [`plan_steps`](Self::plan_steps) written into `plan`, reusing its storage.
    pub fn plan_steps_into(&mut self, t: f64, x: &SVector<f64, 24>, tf: f64, plan: &mut StepPlan) {
        let hyq = self.mpc.system();
        let gait = hyq.gait_schedule();
        let g = hyq.settings().gravity.max(1e-9);
        let feet = hyq.feet_positions(x);
        let now = [0, 1, 2, 3].map(|i| Vector2::new(feet[i][0], feet[i][1]));
        let mut lift = self.lift_off.unwrap_or(now);
        let v = Vector2::new(x[9], x[10]);
        let capture = (x[5].max(0.0) / g).sqrt();
        let contacts = gait.contacts_at(t);
        let phase = gait.phase_at(t);
        let next_phase_end = gait.phase_at(phase.end).end;
        plan.legs.iter_mut().for_each(Vec::clear);
        for leg in Leg::ALL {
            let i = leg.index();
            if contacts.in_contact(leg) {
                lift[i] = now[i];
            }
            let mut from = lift[i];
            let mut tau = t;
            for _ in 0..32 {
                if tau > tf + 1e-9 {
                    break;
                }
                let ph = gait.phase_at(tau);
                if !ph.contacts.in_contact(leg) {
                    if let Some((lo, td)) = gait.swing_interval(leg, tau.max(ph.start)) {
                        if lo.is_finite() && td.is_finite() && td > tau {
                            let known = self
                                .footholds
                                .iter()
                                .position(|f| f.0 == i && (f.1 - td).abs() < 1e-6);
                            // Frozen at lift-off: the step is a velocity profile from the
                            // lift-off point, so a target that moved mid-swing would be
                            // missed by the part of the step already taken.
                            let target = match known {
                                Some(k) if lo < t - 1e-9 => Vector2::from(self.footholds[k].2),
                                _ => {
                                    let stance = gait.phase_at(td).end - td;
                                    let vc = self.goal_velocity(td);
                                    let mut target =
                                        self.goal_xy(td) + self.stand[i] + vc * (0.5 * stance);
                                    if lo <= next_phase_end {
                                        target += (v - self.goal_velocity(t)) * capture;
                                    }
                                    let p = [target[0], target[1]];
                                    match known {
                                        Some(k) => self.footholds[k].2 = p,
                                        None => self.footholds.push((i, td, p)),
                                    }
                                    target
                                }
                            };
                            let d = target - from;
                            plan.legs[i].push(PlannedStep {
                                lift_off: lo,
                                touch_down: td,
                                step: [d[0], d[1]],
                            });
                            from = target;
                            tau = td + 1e-6;
                            continue;
                        }
                    }
                }
                tau = ph.end.max(tau + 1e-6);
            }
        }
        self.lift_off = Some(lift);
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
        if self.mpc.system().settings().swing_foothold_tracking
            && t.is_finite()
            && x.iter().all(|v| v.is_finite())
        {
            let mut steps = std::mem::take(&mut self.steps);
            self.plan_steps_into(t, x, tf, &mut steps);
            std::mem::swap(self.mpc.system_mut().step_plan_mut(), &mut steps);
            self.steps = steps;
        }
        self.mpc.advance(t, x)
    }

    fn footholds(&self) -> Vec<(usize, f64, [f64; 2])> {
        self.footholds.clone()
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
