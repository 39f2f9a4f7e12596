//! A synthetic trotting run for the replay tests: no solver, just smooth states that exercise
//! every part of the file (orientation, joint motion, two stance pairs, a push, plans).

use nalgebra::{SVector, Vector3};
use ocs_core::Mode;
use ocs_models::legged::Hyq;
use ocs_viewer::Replay;

/// One recorded frame.
#[allow(dead_code)]
pub struct Frame {
    pub t: f64,
    pub x: SVector<f64, 24>,
    pub u: SVector<f64, 24>,
    pub mode: Mode,
    pub push: Option<Vector3<f64>>,
}

/// The push acts on `[PUSH_START, PUSH_END)`.
#[allow(dead_code)]
pub const PUSH_START: f64 = 1.0;
#[allow(dead_code)]
pub const PUSH_END: f64 = 1.3;

/// State of the synthetic run at `t`: walking forward at 0.3 m/s while turning, legs swinging.
pub fn state(hyq: &Hyq, t: f64) -> SVector<f64, 24> {
    let mut x = hyq.standing_state();
    let w = 2.0 * std::f64::consts::PI / 0.8;
    x[0] = 0.2 * t;
    x[1] = 0.05 * (w * t).sin();
    x[2] = 0.04 * (w * t).cos();
    x[3] += 0.3 * t;
    x[4] += 0.05 * (0.5 * w * t).sin();
    x[5] += 0.01 * (w * t).sin();
    for leg in 0..4 {
        let phase = if leg == 0 || leg == 3 {
            0.0
        } else {
            std::f64::consts::PI
        };
        x[12 + 3 * leg] += 0.1 * (w * t + phase).cos();
        x[13 + 3 * leg] += 0.25 * (w * t + phase).sin();
        x[14 + 3 * leg] += 0.3 * (w * t + phase).sin().max(0.0) * if leg < 2 { -1.0 } else { 1.0 };
    }
    x
}

/// Frames every `dt` over `[0, duration]` and the replay holding them, with a plan every
/// `plan_every` frames of `plan_points` CoM points over the next 0.5 s.
pub fn synthetic_run(
    duration: f64,
    dt: f64,
    plan_every: usize,
    plan_points: usize,
) -> (Hyq, Vec<Frame>, Replay) {
    let hyq = Hyq::default();
    let mut replay = Replay::new(hyq.kinematics());
    replay
        .set_title("synthetic trot")
        .set_mpc_rate(Some(1.0 / (dt * plan_every as f64)));
    let mut frames = Vec::new();
    let n = (duration / dt).round() as usize;
    for k in 0..=n {
        let t = k as f64 * dt;
        let x = state(&hyq, t);
        // Diagonal pairs: LF+RH (bits 0, 3), then RF+LH (bits 1, 2), 0.4 s each.
        let mode = if ((t / 0.4).floor() as i64) % 2 == 0 {
            Mode(0b1001)
        } else {
            Mode(0b0110)
        };
        let mut u = hyq.gravity_compensating_input(mode);
        for leg in 0..4 {
            if mode.0 & (1 << leg) != 0 {
                u[3 * leg] += 20.0 * (3.0 * t).sin();
                u[3 * leg + 1] += 10.0;
            }
        }
        let push = (PUSH_START..PUSH_END)
            .contains(&t)
            .then(|| Vector3::new(0.0, 120.0, 0.0));
        replay.push_frame(t, &x, &u, mode, push).unwrap();
        if k % plan_every == 0 {
            let plan: Vec<SVector<f64, 24>> = (0..plan_points)
                .map(|i| state(&hyq, t + 0.5 * i as f64 / plan_points as f64))
                .collect();
            replay.add_plan_states(t, &plan).unwrap();
        }
        frames.push(Frame {
            t,
            x,
            u,
            mode,
            push,
        });
    }
    (hyq, frames, replay)
}
