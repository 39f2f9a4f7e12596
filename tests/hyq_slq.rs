//! A one-shot SLQ solve of the HyQ model: from standing into a trot of four phases.

use ocs::models::legged::{Hyq, HYQ_NU, HYQ_NX};
use ocs::{replay, Mode, Slq, SlqSettings, Solution, Start};

fn solve_trot(settings: SlqSettings) -> (Hyq, Solution<HYQ_NX, HYQ_NU>) {
    let hyq = Hyq::default();
    let problem = hyq.trot_problem(4, 0.0).unwrap();
    let x0 = hyq.standing_state();
    // An open-loop rollout on two feet tips the robot over; start from standing still with
    // the gravity-compensating forces of each mode instead.
    let operating = |_t: f64, mode: Mode| hyq.gravity_compensating_input(mode);
    let mut solver = Slq::new(settings).unwrap();
    let sol = solver
        .solve_from(&problem, 0.0, &x0, Start::Operating(&operating))
        .unwrap()
        .clone();
    for it in &sol.iterations {
        println!(
            "{:3} cost {:.6} merit {:.6} ise {:.2e} alpha {:.4} points {} backward steps {} ms {:.1}/{:.1}/{:.1}",
            it.iteration,
            it.cost,
            it.merit,
            it.ise_state_input,
            it.alpha,
            it.grid_points,
            it.backward_steps,
            it.lq_ms,
            it.backward_ms,
            it.line_search_ms
        );
    }
    println!("{:?} after {} iterations", sol.status, sol.iterations.len());
    (hyq, sol)
}

#[test]
fn standing_to_trot_stays_upright_with_still_stance_feet() {
    let (hyq, sol) = solve_trot(SlqSettings {
        max_iterations: 20,
        ..SlqSettings::default()
    });
    let traj = &sol.trajectory;
    let (mut roll, mut pitch, mut foot) = (0.0f64, 0.0f64, 0.0f64);
    for k in 0..traj.len() {
        let x = &traj.states[k];
        // θ = (yaw, pitch, roll).
        pitch = pitch.max(x[1].abs());
        roll = roll.max(x[2].abs());
        let mode: Mode = traj.modes[k];
        let v = hyq.feet_velocities(x, &traj.inputs[k]);
        for (leg, vel) in v.iter().enumerate() {
            if mode.0 & (1 << leg) != 0 {
                foot = foot.max(vel.norm());
            }
        }
    }
    println!(
        "max |roll| {:.3}°, max |pitch| {:.3}°, max stance-foot speed {foot:.2e} m/s",
        roll.to_degrees(),
        pitch.to_degrees()
    );
    assert!(roll.to_degrees() < 5.0 && pitch.to_degrees() < 5.0);
    assert!(foot < 1e-3, "stance feet move at up to {foot} m/s");
    // The solve did take steps: the trajectory is a rollout in which the swing legs move.
    assert!(sol.iterations[0].alpha > 0.0);
    assert!(sol.cost < sol.iterations[0].cost);
    let q0 = traj.states[0].fixed_rows::<12>(12).into_owned();
    let moved = traj
        .states
        .iter()
        .map(|x| (x.fixed_rows::<12>(12) - q0).abs().max())
        .fold(0.0, f64::max);
    assert!(moved > 0.05, "joints moved by at most {moved} rad");
    // The state-input constraints hold along the whole rollout, not only at grid points.
    assert!(sol.ise_state_input < 1e-4, "ISE {}", sol.ise_state_input);
    // What a controller runs: the returned policy replays the returned trajectory.
    let problem = hyq.trot_problem(4, 0.0).unwrap();
    let settings = SlqSettings::default();
    let r = replay(&problem, &settings, None, 0.0, &traj.states[0], &sol.policy).unwrap();
    let rel_cost = (r.cost - sol.cost).abs() / sol.cost;
    let end = (r.trajectory.states.last().unwrap() - traj.states.last().unwrap())
        .abs()
        .max();
    println!("replay: cost rel. error {rel_cost:.2e}, final state error {end:.2e}");
    assert!(rel_cost < 1e-6 && end < 1e-5, "{rel_cost:e} {end:e}");
}
