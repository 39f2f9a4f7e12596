//! The MPC's warm start (Algorithm 2, lines 13–17): after the feedback correction
//! `u_ff = ū − K x̄` around a rollout, the policy reproduces that rollout, and the rollout from
//! a perturbed initial state matches the policy's own linear prediction to first order.

use ocs::models::legged::Hyq;
use ocs::mpc::{feedback_corrected, Mpc, MpcSettings};
use ocs::nalgebra::{SMatrix, SVector};
use ocs::{FlowLinear, Policy, SwitchedSystem, Trajectory};

type X = SVector<f64, 24>;

/// RK4 rollout of the raw affine law `u = u_ff(t) + K(t) x` from `(t0, x0)` for `n` steps of
/// `dt`, with the variational equation `δẋ = (A + B K) δx` integrated by the same RK4 stages
/// (so `δx` is the exact derivative of the discrete flow). Returns the trajectory and `δx(T)`.
fn rollout(
    hyq: &Hyq,
    policy: &Policy<24, 24>,
    t0: f64,
    x0: X,
    dx0: X,
    n: usize,
    dt: f64,
) -> (Trajectory<24, 24>, X) {
    let f = |t: f64, x: &X, d: &X| -> (X, X) {
        let u = policy.input(t, x, false);
        let mode = policy.mode_at(t, false);
        let mut lin = FlowLinear::default();
        hyq.flow_linear(mode, t, x, &u, &mut lin);
        let k: SMatrix<f64, 24, 24> = policy.gain_at(t, false);
        (lin.value, (lin.a + lin.b * k) * d)
    };
    let mut traj = Trajectory::default();
    let (mut x, mut d) = (x0, dx0);
    for i in 0..=n {
        let t = t0 + i as f64 * dt;
        traj.times.push(t);
        traj.states.push(x);
        traj.inputs.push(policy.input(t, &x, false));
        traj.modes.push(policy.mode_at(t, false));
        traj.mode_ends.push(false);
        if i == n {
            break;
        }
        let (k1, l1) = f(t, &x, &d);
        let (k2, l2) = f(t + 0.5 * dt, &(x + k1 * (0.5 * dt)), &(d + l1 * (0.5 * dt)));
        let (k3, l3) = f(t + 0.5 * dt, &(x + k2 * (0.5 * dt)), &(d + l2 * (0.5 * dt)));
        let (k4, l4) = f(t + dt, &(x + k3 * dt), &(d + l3 * dt));
        x += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (dt / 6.0);
        d += (l1 + l2 * 2.0 + l3 * 2.0 + l4) * (dt / 6.0);
    }
    (traj, d)
}

#[test]
fn corrected_warm_start_is_first_order_exact() {
    let hyq = Hyq::default();
    let x0 = hyq.standing_state();
    let settings = MpcSettings {
        threads: 1,
        ..MpcSettings::default()
    };
    let mut mpc = Mpc::new(hyq.clone(), settings).unwrap();
    // A first solve and two warm calls from the plan's own prediction.
    let mut plan = mpc.advance(0.0, &x0).unwrap();
    for k in 1..3 {
        let t = k as f64 / 60.0;
        let x = plan.trajectory.state_at(t);
        plan = mpc.advance(t, &x).unwrap();
    }
    let (t0, dt, n) = (plan.t0, 1e-3, 300);
    let xs = plan.trajectory.states[0];

    // The previous policy rolled out from a *new* initial state (a disturbance of the base
    // velocity and a joint), then the feedforward reset around that rollout.
    let mut disturbance = X::zeros();
    disturbance[10] = 0.05;
    disturbance[13] = 0.02;
    let x_new = xs + disturbance;
    let (nominal, _) = rollout(&hyq, &plan.policy, t0, x_new, X::zeros(), n, dt);
    let corrected = feedback_corrected(&plan.policy, &nominal).unwrap();

    // (a) Along the rollout the corrected policy gives the rollout's inputs, so it reproduces
    // the rollout, also at RK4's half steps between the rollout's knots: with the discrete
    // backward form the plan's grid sits 0.1 ms off this 1 ms one (29 of its 30 knots here), and
    // a policy re-sampled on the rollout's knots alone was 7.7e-3 off at the half steps
    // (reproduction 3.6e-7 / 3.4e-4, hence the old knots kept in `feedback_corrected`).
    let mut d = X::from_fn(|i, _| ((i as f64 + 1.0) * 0.37).sin());
    d /= d.norm();
    let (again, dx) = rollout(&hyq, &corrected, t0, x_new, d, n, dt);
    let end = nominal.states[n];
    let repro = (again.states[n] - end).norm() / end.norm();
    let du = (0..=n)
        .map(|k| (again.inputs[k] - nominal.inputs[k]).amax())
        .fold(0.0, f64::max);
    println!("reproduction: state {repro:.2e} (relative), inputs ≤ {du:.2e}");
    assert!(repro < 1e-9 && du < 1e-6, "{repro} {du}");

    // (b) From x_new + ε d the rollout is x̄ + ε δx + O(ε²), δx from the linearised closed
    // loop A + BK along the rollout (the policy's own prediction).
    let mut errs = Vec::new();
    for eps in [1e-3, 1e-4] {
        let (pert, _) = rollout(&hyq, &corrected, t0, x_new + d * eps, X::zeros(), n, dt);
        let err = (pert.states[n] - end - dx * eps).norm();
        let rel = err / (dx.norm() * eps);
        println!("ε = {eps:.0e}: ‖x_ε − x̄ − ε δx‖ = {err:.3e}, relative to ε‖δx‖ {rel:.3e}");
        errs.push((err, rel));
    }
    assert!(
        dx.norm() > 0.1,
        "the perturbation propagates ({})",
        dx.norm()
    );
    assert!(
        errs[0].1 < 0.05,
        "first-order prediction off by {}",
        errs[0].1
    );
    let order = errs[1].0 / errs[0].0;
    assert!(
        order < 0.03,
        "the error shrinks like ε² (ratio {order}, want ≈ 0.01)"
    );

    // The solver's own plan is the rollout of its policy from the measurement: replayed here
    // with RK4 at 1 ms it agrees to the integrators' tolerance.
    let (own, _) = rollout(&hyq, &plan.policy, t0, xs, X::zeros(), n, dt);
    let t_end = t0 + n as f64 * dt;
    let planned = plan.trajectory.state_at(t_end);
    let gap = (own.states[n] - planned).fixed_rows::<12>(0).amax();
    println!("plan vs replay at t0 + {:.1} s: {gap:.2e}", n as f64 * dt);
    assert!(gap < 1e-3, "{gap}");
}
