//! Figures of merit of a HyQ closed-loop run, from its [`RunLog`].

use crate::runtime::RunLog;
use nalgebra::{Vector2, Vector3};
use ocs_models::legged::{ContactFlags, Hyq, Leg};
use serde::Serialize;

/// The figures of a run (`summary.json` of the examples).
///
/// Conventions: roll and pitch are the base's ZYX Euler angles; "base height" is the CoM
/// height `p_z`; the CoM speed is `‖v‖` (3-D); the MPC rate is `1 / mean period`, the period
/// being the wall time per call (simulated clock: the solve time, what the solver could
/// sustain; real time: the interval between successive calls), its spread
/// `std(period) / mean(period)²`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Summary {
    /// Simulated time covered \[s\].
    pub sim_time_s: f64,
    /// Wall time of the run \[s\].
    pub wall_s: f64,
    /// Planner calls.
    pub mpc_calls: usize,
    /// Mean MPC rate \[Hz\].
    pub mpc_hz_mean: f64,
    /// Standard deviation of the MPC rate \[Hz\].
    pub mpc_hz_std: f64,
    /// Median solve time \[ms\] (calls in the loop: the first call, before the clock starts,
    /// is left out of the times and rates).
    pub solve_ms_p50: f64,
    /// 99th percentile of the solve time \[ms\].
    pub solve_ms_p99: f64,
    /// Largest |roll| \[°\].
    pub max_abs_roll_deg: f64,
    /// Largest |pitch| \[°\].
    pub max_abs_pitch_deg: f64,
    /// Lowest CoM height \[m\].
    pub base_height_min: f64,
    /// Highest CoM height \[m\].
    pub base_height_max: f64,
    /// Largest horizontal distance of the CoM from its start \[m\] (trot in place: its drift).
    pub com_xy_drift_m: f64,
    /// Horizontal distance of the final CoM from the goal \[m\].
    pub goal_error_m: f64,
    /// Final CoM speed \[m/s\].
    pub com_speed_final_mps: f64,
    /// Largest distance of a stance foot from where it touched down \[m\].
    pub stance_slip_max_m: f64,
    /// Largest change the contact projection made to the input, `‖u − u_c‖∞` in input units
    /// (N for forces, rad/s for joint velocities), over the run after the first 0.05 s.
    pub projection_correction_max: f64,
    /// Of that, on the contact forces \[N\].
    pub projection_force_correction_max_n: f64,
    /// Of that, on the joint velocities \[rad/s\].
    pub projection_joint_velocity_correction_max_radps: f64,
    /// Largest horizontal foot speed in the step before a touch-down \[m/s\].
    pub touchdown_speed_max_mps: f64,
    /// Largest horizontal distance of a touch-down from its foothold \[m\]: the planner's
    /// last planned foothold for that swing when it plans footholds
    /// ([`Planner::footholds`](crate::Planner::footholds)), else the Raibert foothold
    /// `p_xy + R_z(ψ) r_i^stand + ½ T_stance v_xy` at touch-down (`r_i^stand` the foot's
    /// standing position relative to the CoM), measured only.
    pub foothold_error_max_m: f64,
    /// Touch-downs measured.
    pub touchdowns: usize,
    /// Successful calls whose problem had the LQR terminal value.
    pub lqr_terminal_calls: usize,
    /// Successful calls whose last iteration ran a partitioned (FastSLQ) backward pass.
    pub partitioned_calls: usize,
    /// Successful calls whose last iteration fell back from partitioned to sequential.
    pub fallback_partitioned_to_sequential_calls: usize,
    /// Failed calls (any kind).
    pub mpc_failures: usize,
    /// Calls discarded for missing their deadline.
    pub deadline_misses: usize,
    /// Measurements rejected before the planner.
    pub rejected_measurements: usize,
    /// The [`fallen`](crate::runtime::fallen) rule fired.
    pub fell: bool,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let k = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[k.min(sorted.len() - 1)]
}

/// The figures of `log`, a run of `hyq` that started standing at `start_xy` with the goal
/// `goal_xy`.
pub fn summarize(log: &RunLog, hyq: &Hyq, goal_xy: Vector2<f64>) -> Summary {
    let mut s = Summary {
        wall_s: log.wall_s,
        mpc_calls: log.calls.len(),
        mpc_failures: log.failures(),
        deadline_misses: log.failures_of("deadline_missed"),
        rejected_measurements: log.rejected_measurements,
        fell: log.fell,
        base_height_min: f64::INFINITY,
        base_height_max: f64::NEG_INFINITY,
        ..Summary::default()
    };
    let ok: Vec<_> = log.calls.iter().filter(|c| c.error.is_none()).collect();
    s.lqr_terminal_calls = ok.iter().filter(|c| c.lqr_terminal).count();
    s.partitioned_calls = ok.iter().filter(|c| c.partitioned).count();
    s.fallback_partitioned_to_sequential_calls = ok
        .iter()
        .filter(|c| c.fallbacks.partitioned_to_sequential)
        .count();
    // The first call (more iterations, before the clock starts) is not a loop call.
    let mut ms: Vec<f64> = ok
        .iter()
        .filter(|c| c.call > 0)
        .map(|c| c.solve_ms)
        .collect();
    ms.sort_by(f64::total_cmp);
    s.solve_ms_p50 = percentile(&ms, 0.5);
    s.solve_ms_p99 = percentile(&ms, 0.99);
    // Rates from periods: the intervals between successive call starts when the calls run
    // back to back (real time, recognisable by intervals close to the solve times; the first
    // call, before the clock started, is left out), else the solve times (what the solver
    // could sustain). Mean rate 1 / mean period, its spread std(period) / mean(period)².
    let intervals: Vec<f64> = log
        .calls
        .iter()
        .skip(1)
        .collect::<Vec<_>>()
        .windows(2)
        .map(|w| w[1].wall_start_s - w[0].wall_start_s)
        .filter(|d| *d > 0.0)
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let back_to_back =
        !intervals.is_empty() && mean(&intervals) * 1e3 < 1.5 * s.solve_ms_p50.max(1e-9);
    let periods: Vec<f64> = if back_to_back {
        intervals
    } else {
        ms.iter().filter(|m| **m > 0.0).map(|m| m * 1e-3).collect()
    };
    if !periods.is_empty() {
        let m = mean(&periods);
        let var = periods.iter().map(|p| (p - m).powi(2)).sum::<f64>() / periods.len() as f64;
        s.mpc_hz_mean = 1.0 / m;
        s.mpc_hz_std = var.sqrt() / (m * m);
    }
    let Some(first) = log.steps.first() else {
        return s;
    };
    let start = Vector2::new(first.x[3], first.x[4]);
    let standing = hyq.standing_state();
    let stand_feet = hyq.feet_positions(&standing);
    let com0 = standing.fixed_rows::<3>(3).into_owned();
    let gait = hyq.gait_schedule();
    let mut anchors: [Vector3<f64>; 4] = hyq.feet_positions(&first.x);
    let mut prev: Option<(&crate::runtime::StepLog, [Vector3<f64>; 4])> = None;
    for st in &log.steps {
        let x = &st.x;
        s.max_abs_pitch_deg = s.max_abs_pitch_deg.max(x[1].abs().to_degrees());
        s.max_abs_roll_deg = s.max_abs_roll_deg.max(x[2].abs().to_degrees());
        s.base_height_min = s.base_height_min.min(x[5]);
        s.base_height_max = s.base_height_max.max(x[5]);
        let xy = Vector2::new(x[3], x[4]);
        s.com_xy_drift_m = s.com_xy_drift_m.max((xy - start).norm());
        if st.t - first.t > 0.05 {
            let d = st.applied - st.commanded;
            let f = d.fixed_rows::<12>(0).amax();
            let q = d.fixed_rows::<12>(12).amax();
            s.projection_force_correction_max_n = s.projection_force_correction_max_n.max(f);
            s.projection_joint_velocity_correction_max_radps =
                s.projection_joint_velocity_correction_max_radps.max(q);
        }
        let feet = hyq.feet_positions(x);
        let now = ContactFlags::from_mode(st.mode);
        if let Some((p, pfeet)) = &prev {
            let before = ContactFlags::from_mode(p.mode);
            let vel = hyq.feet_velocities(&p.x, &p.applied);
            for leg in Leg::ALL {
                let i = leg.index();
                if now.in_contact(leg) && !before.in_contact(leg) {
                    anchors[i] = feet[i];
                    s.touchdown_speed_max_mps = s
                        .touchdown_speed_max_mps
                        .max(Vector2::new(vel[i][0], vel[i][1]).norm());
                    let phase = gait.phase_at(st.t);
                    let stance = phase.end - phase.start;
                    let yaw = x[0];
                    let r = stand_feet[i] - com0;
                    let (c, sn) = (yaw.cos(), yaw.sin());
                    let planned = log
                        .footholds
                        .iter()
                        .find(|f| f.0 == i && (f.1 - st.t).abs() < 2e-3)
                        .map(|f| Vector2::new(f.2[0], f.2[1]));
                    let target = planned.unwrap_or_else(|| {
                        Vector2::new(
                            x[3] + c * r[0] - sn * r[1] + 0.5 * stance * x[9],
                            x[4] + sn * r[0] + c * r[1] + 0.5 * stance * x[10],
                        )
                    });
                    s.touchdowns += 1;
                    let err = (Vector2::new(feet[i][0], feet[i][1]) - target).norm();
                    s.foothold_error_max_m = s.foothold_error_max_m.max(err);
                    let _ = pfeet;
                }
            }
        }
        for leg in now.stance_legs() {
            let i = leg.index();
            s.stance_slip_max_m = s.stance_slip_max_m.max((feet[i] - anchors[i]).norm());
        }
        prev = Some((st, feet));
    }
    s.projection_correction_max = s
        .projection_force_correction_max_n
        .max(s.projection_joint_velocity_correction_max_radps);
    if let Some(last) = log.steps.last() {
        s.sim_time_s = last.t - first.t + 1e-3;
        s.goal_error_m = (Vector2::new(last.x[3], last.x[4]) - goal_xy).norm();
        s.com_speed_final_mps = last.x.fixed_rows::<3>(9).norm();
    }
    s
}
