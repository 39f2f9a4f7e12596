//! What a solve returns is what a controller can run: the policy replays the trajectory, it
//! respects the inequalities it was solved with, the status says what happened, and the
//! relaxed barrier violates no more than documented. The reference for the bounded problem is
//! an independent dense box-constrained QP on a fine grid (primal-dual active set), not SLQ.

use ocs::models::{Cartpole, SwitchedLinear};
use ocs::nalgebra::{DMatrix, DVector, SVector};
use ocs::{
    replay, ConstraintVec, HessianApproximation, InequalityMethod, InputProjection, Mode,
    ModeSchedule, Policy, Problem, ProjectionBuffers, Scalar, Slq, SlqSettings, Solution, Status,
    SwitchedSystem,
};

/// Replays `sol.policy` and checks trajectory and cost against the solution.
fn assert_replays<Sys: SwitchedSystem<NX, NU>, const NX: usize, const NU: usize>(
    problem: &Problem<Sys>,
    settings: &SlqSettings,
    x0: &SVector<f64, NX>,
    sol: &Solution<NX, NU>,
) {
    let r = replay(problem, settings, None, 0.0, x0, &sol.policy).unwrap();
    let rel_cost = (r.cost - sol.cost).abs() / sol.cost.abs().max(1e-12);
    let traj = &sol.trajectory;
    let scale = traj
        .states
        .iter()
        .map(|x| x.abs().max())
        .fold(1.0, f64::max);
    let mut worst: f64 = 0.0;
    for (k, &t) in traj.times.iter().enumerate() {
        // Compare at the solution's own grid points (the replay's grid is the same up to
        // rounding; `state_at` interpolates between its points).
        worst = worst.max((r.trajectory.state_at(t) - traj.states[k]).abs().max());
    }
    let end = (r.trajectory.states.last().unwrap() - traj.states.last().unwrap())
        .abs()
        .max();
    println!(
        "replay: cost rel. error {rel_cost:.2e}, worst state error {worst:.2e}, final {end:.2e}"
    );
    assert!(rel_cost < 1e-6, "replayed cost {} vs {}", r.cost, sol.cost);
    // The integrator's tolerance: atol 1e-7, rtol 1e-5 of the state's scale.
    let tol = 1e-7 + 1e-5 * scale;
    assert!(worst < tol && end < tol, "state error {worst:e} / {end:e}");
}

#[test]
fn the_cartpole_policy_replays_its_trajectory() {
    let problem = Problem::new(Cartpole::default(), ModeSchedule::single(), 5.0).unwrap();
    let x0 = Cartpole::initial_state();
    for settings in [
        SlqSettings::default(),
        SlqSettings {
            inequality: InequalityMethod::relaxed_barrier(),
            ..SlqSettings::default()
        },
        // FastSLQ's rollouts restart at the partition boundaries (4 equal partitions here,
        // not at the switches): the replay restarts there too.
        SlqSettings {
            hessian: HessianApproximation::GaussNewton,
            ..SlqSettings::fast()
        },
    ] {
        let mut solver = Slq::new(settings.clone()).unwrap();
        let sol = solver.solve(&problem, 0.0, &x0, None).unwrap().clone();
        assert_replays(&problem, &settings, &x0, &sol);
    }
}

#[test]
fn the_switched_linear_policy_replays_its_trajectory_across_switches() {
    let schedule = ModeSchedule::new(
        vec![Mode(0), Mode(1), Mode(2), Mode(0), Mode(1)],
        vec![0.8, 1.5, 2.4, 3.1],
    )
    .unwrap();
    let problem = Problem::new(SwitchedLinear::default(), schedule, 4.0).unwrap();
    let x0 = SVector::from([0.5, 1.0, -1.0]);
    let settings = SlqSettings {
        max_iterations: 3,
        ..SlqSettings::default()
    };
    let mut solver = Slq::new(settings.clone()).unwrap();
    let sol = solver.solve(&problem, 0.0, &x0, None).unwrap().clone();
    assert_replays(&problem, &settings, &x0, &sol);
    // The policy knows the mode on each side of a switch.
    assert_eq!(sol.policy.mode_at(0.8, true), Mode(0));
    assert_eq!(sol.policy.mode_at(0.8, false), Mode(1));
}

/// A vertical quadrotor: height z, speed ż, thrust T with 0 ≤ T ≤ 2mg, asked to climb 1 m.
#[derive(Clone)]
struct Quadrotor {
    mass: f64,
    gravity: f64,
    /// Position and speed weights of the running and final cost.
    q: f64,
    qf: f64,
    r: f64,
}

const QUAD: Quadrotor = Quadrotor {
    mass: 1.0,
    gravity: 9.81,
    q: 100.0,
    qf: 100.0,
    r: 0.02,
};

#[ocs::system(states = 2, inputs = 1)]
impl Quadrotor {
    #[flow]
    fn flow<S: Scalar>(
        &self,
        _m: Mode,
        _t: f64,
        x: &SVector<S, 2>,
        u: &SVector<S, 1>,
    ) -> SVector<S, 2> {
        SVector::from([x[1], u[0] / self.mass - self.gravity])
    }

    #[running_cost]
    fn cost<S: Scalar>(&self, _m: Mode, _t: f64, x: &SVector<S, 2>, u: &SVector<S, 1>) -> S {
        let dz = x[0] - 1.0;
        let df = u[0] - self.mass * self.gravity;
        (dz * dz * self.q + x[1] * x[1] + df * df * self.r) * 0.5
    }

    #[terminal_cost]
    fn terminal<S: Scalar>(&self, _m: Mode, _t: f64, x: &SVector<S, 2>) -> S {
        let dz = x[0] - 1.0;
        (dz * dz + x[1] * x[1]) * (self.qf * 0.5)
    }

    #[inequality]
    fn thrust_limits<S: Scalar>(
        &self,
        _m: Mode,
        _t: f64,
        _x: &SVector<S, 2>,
        u: &SVector<S, 1>,
    ) -> ConstraintVec<S, 2> {
        let mut h = ConstraintVec::new();
        h.push(u[0]);
        h.push(-u[0] + 2.0 * self.mass * self.gravity);
        h
    }
}

const HORIZON: f64 = 2.0;

/// The same problem as a dense QP over `n` piecewise-constant thrusts (exact discretisation
/// of the double integrator, running cost by 3-point Gauss–Legendre, exact for the quartic
/// integrands), solved with the box constraints by a primal-dual active-set method. Returns
/// the optimal cost and the continuous-time multiplier estimate `λ_k / h` of each bound.
fn dense_reference(n: usize) -> (f64, DVector<f64>, DVector<f64>) {
    let p = &QUAD;
    let h = HORIZON / n as f64;
    let g = p.gravity;
    // z and ż as affine functions of u: coefficient rows plus constant.
    let mut z = (DVector::<f64>::zeros(n), 0.0);
    let mut zd = (DVector::<f64>::zeros(n), 0.0);
    let mut hess = DMatrix::<f64>::zeros(n, n);
    let mut grad = DVector::<f64>::zeros(n);
    let mut c0 = 0.0;
    let gauss = [
        (0.5 - 0.5 * (0.6f64).sqrt(), 5.0 / 18.0),
        (0.5, 8.0 / 18.0),
        (0.5 + 0.5 * (0.6f64).sqrt(), 5.0 / 18.0),
    ];
    let add_square = |w: f64,
                      a: &DVector<f64>,
                      b: f64,
                      hess: &mut DMatrix<f64>,
                      grad: &mut DVector<f64>,
                      c0: &mut f64| {
        // w · ½ (aᵀu + b)²
        hess.ger(w, a, a, 1.0);
        grad.axpy(w * b, a, 1.0);
        *c0 += 0.5 * w * b * b;
    };
    for k in 0..n {
        // Inside interval k: acceleration u_k/m − g.
        let mut ek = DVector::<f64>::zeros(n);
        ek[k] = 1.0 / p.mass;
        for &(s, w) in &gauss {
            let s = s * h;
            let za = &z.0 + &zd.0 * s + &ek * (0.5 * s * s);
            let zb = z.1 + zd.1 * s - 0.5 * g * s * s - 1.0;
            add_square(w * h * p.q, &za, zb, &mut hess, &mut grad, &mut c0);
            let va = &zd.0 + &ek * s;
            let vb = zd.1 - g * s;
            add_square(w * h, &va, vb, &mut hess, &mut grad, &mut c0);
        }
        // ½ r (u_k − mg)² over the interval.
        let mut e = DVector::<f64>::zeros(n);
        e[k] = 1.0;
        add_square(h * p.r, &e, -p.mass * g, &mut hess, &mut grad, &mut c0);
        z = (
            &z.0 + &zd.0 * h + &ek * (0.5 * h * h),
            z.1 + zd.1 * h - 0.5 * g * h * h,
        );
        zd = (&zd.0 + &ek * h, zd.1 - g * h);
    }
    let z1 = (z.0.clone(), z.1 - 1.0);
    add_square(p.qf, &z1.0, z1.1, &mut hess, &mut grad, &mut c0);
    add_square(p.qf, &zd.0, zd.1, &mut hess, &mut grad, &mut c0);
    // min ½uᵀHu + gᵀu + c0, 0 ≤ u ≤ 2mg, by primal-dual active sets (Hintermüller, Ito,
    // Kunisch 2002): λ = −(Hu + g) is the signed multiplier, > 0 on the upper bound.
    let (lo, hi) = (0.0, 2.0 * p.mass * g);
    let mut u = DVector::<f64>::from_element(n, p.mass * g);
    let mut lam = DVector::<f64>::zeros(n);
    let mut sets = vec![0i8; n];
    for _ in 0..100 {
        let new: Vec<i8> = (0..n)
            .map(|i| {
                if lam[i] + (u[i] - lo) < 0.0 {
                    -1
                } else if lam[i] + (u[i] - hi) > 0.0 {
                    1
                } else {
                    0
                }
            })
            .collect();
        if new == sets && lam.iter().any(|&l| l != 0.0) {
            break;
        }
        sets = new;
        let free: Vec<usize> = (0..n).filter(|&i| sets[i] == 0).collect();
        for i in 0..n {
            if sets[i] != 0 {
                u[i] = if sets[i] < 0 { lo } else { hi };
            }
        }
        let mut rhs = -&grad;
        for i in 0..n {
            if sets[i] != 0 {
                rhs.axpy(-u[i], &hess.column(i).into_owned(), 1.0);
            }
        }
        let hff = DMatrix::from_fn(free.len(), free.len(), |a, b| hess[(free[a], free[b])]);
        let rf = DVector::from_fn(free.len(), |a, _| rhs[free[a]]);
        let uf = hff
            .cholesky()
            .expect("the reduced Hessian is positive definite")
            .solve(&rf);
        for (a, &i) in free.iter().enumerate() {
            u[i] = uf[a];
        }
        lam = -(&hess * &u + &grad);
        for &i in &free {
            lam[i] = 0.0;
        }
    }
    let cost = 0.5 * u.dot(&(&hess * &u)) + grad.dot(&u) + c0;
    // Multipliers of T ≥ 0 and of 2mg − T ≥ 0 per unit time.
    let lower = DVector::from_fn(n, |i, _| (-lam[i] / h).max(0.0));
    let upper = DVector::from_fn(n, |i, _| (lam[i] / h).max(0.0));
    (cost, lower, upper)
}

fn quad_problem() -> Problem<Quadrotor> {
    Problem::new(QUAD, ModeSchedule::single(), HORIZON).unwrap()
}

fn quad_solve(settings: &SlqSettings) -> Solution<2, 1> {
    let mut solver = Slq::new(settings.clone()).unwrap();
    // From hover.
    let hover = Policy::constant(0.0, HORIZON, SVector::from([QUAD.mass * QUAD.gravity]));
    let sol = solver
        .solve(&quad_problem(), 0.0, &SVector::zeros(), Some(&hover))
        .unwrap()
        .clone();
    for it in &sol.iterations {
        println!(
            "{:3} cost {:.8} predicted {:.8} alpha {:.4} projected {} ise(h) {:.2e}",
            it.iteration,
            it.cost,
            it.predicted_cost,
            it.alpha,
            it.projection_active,
            it.ise_inequality
        );
    }
    println!("{:?}, cost {}", sol.status, sol.cost);
    sol
}

#[test]
fn the_projected_policy_respects_the_bounds_and_the_solve_converges_at_the_optimum() {
    let (reference, lower, upper) = dense_reference(400);
    println!(
        "dense reference: cost {reference}, largest multipliers {} / {}",
        lower.max(),
        upper.max()
    );
    // The climb saturates the thrust (λ ≈ 4.9 N per N of bound); T ≥ 0 does not bind.
    assert!(upper.max() > 1.0, "the upper bound binds in the reference");
    for hessian in [
        HessianApproximation::GaussNewton,
        HessianApproximation::Hamiltonian,
    ] {
        let settings = SlqSettings {
            hessian,
            max_iterations: 100,
            ..SlqSettings::default()
        };
        let sol = quad_solve(&settings);
        let rel = (sol.cost - reference) / reference;
        println!(
            "{hessian:?}: cost {} vs dense {reference}: {rel:.2e}",
            sol.cost
        );
        // A constrained optimum says so.
        assert_eq!(sol.status, Status::Converged);
        assert!(rel.abs() < 1e-3, "cost {} vs {reference}", sol.cost);
        assert_eq!(
            sol.policy.projection(),
            InputProjection::Inequalities { max_passes: 5 }
        );
        // The policy, evaluated as the solver applied it, gives the trajectory's inputs and
        // stays within the bounds; the raw affine law alone does not.
        let sys = &quad_problem().system;
        let mut buffers = ProjectionBuffers::new(sys);
        let traj = &sol.trajectory;
        let (mut worst_bound, mut worst_diff, mut raw_excess) = (0.0f64, 0.0f64, 0.0f64);
        let umax = 2.0 * QUAD.mass * QUAD.gravity;
        for k in 0..traj.len() {
            let (t, x) = (traj.times[k], traj.states[k]);
            let left = k + 1 == traj.len();
            let u = sol.policy.evaluate(sys, t, &x, left, &mut buffers).unwrap()[0];
            worst_diff = worst_diff.max((u - traj.inputs[k][0]).abs());
            worst_bound = worst_bound.max(-u).max(u - umax);
            let raw = sol.policy.input(t, &x, left)[0];
            raw_excess = raw_excess.max(-raw).max(raw - umax);
        }
        println!(
            "policy vs trajectory {worst_diff:.2e}, bound violation {worst_bound:.2e}, raw law {raw_excess:.2e}"
        );
        assert!(worst_diff < 1e-9 && worst_bound < 1e-9);
        assert!(
            raw_excess > 1e-6,
            "the raw law should need the projection here"
        );
        assert_replays(&quad_problem(), &settings, &SVector::zeros(), &sol);
    }
}

#[test]
fn the_relaxed_barrier_violates_by_at_most_its_documented_bound() {
    // At the barrier's optimum a constraint with multiplier λ sits where the barrier's slope
    // μ(2δ − h)/δ² equals λ, so h ≥ 2δ − λ_max δ²/μ: the violation is at most
    // max(0, λ_max δ²/μ − 2δ) (see `InequalityMethod::RelaxedBarrier`).
    let (_, lower, upper) = dense_reference(400);
    let lambda = lower.max().max(upper.max());
    for (mu, delta) in [(0.01, 0.01), (0.1, 0.01), (0.01, 0.02)] {
        let settings = SlqSettings {
            inequality: InequalityMethod::RelaxedBarrier { mu, delta },
            max_iterations: 100,
            ..SlqSettings::default()
        };
        let sol = quad_solve(&settings);
        assert_eq!(sol.status, Status::Converged);
        let umax = 2.0 * QUAD.mass * QUAD.gravity;
        let violation = sol
            .trajectory
            .inputs
            .iter()
            .map(|u| (-u[0]).max(u[0] - umax))
            .fold(0.0, f64::max);
        let bound = (lambda * delta * delta / mu - 2.0 * delta).max(0.0);
        println!(
            "μ {mu}, δ {delta}: violation {violation:.4} N, bound {bound:.4} N (λ {lambda:.2})"
        );
        // 5 % for the reference's multiplier estimate on its grid.
        assert!(violation <= 1.05 * bound + 1e-9, "{violation} > {bound}");
    }
}

fn augmented_lagrangian_quadrotor() -> (Solution<2, 1>, f64, f64) {
    let (reference, _, _) = dense_reference(400);
    let settings = SlqSettings {
        inequality: InequalityMethod::AugmentedLagrangian { penalty: 100.0 },
        max_iterations: 200,
        constraint_tolerance: 1e-12,
        ..SlqSettings::default()
    };
    let sol = quad_solve(&settings);
    let umax = 2.0 * QUAD.mass * QUAD.gravity;
    let violation = sol
        .trajectory
        .inputs
        .iter()
        .map(|u| (-u[0]).max(u[0] - umax))
        .fold(0.0, f64::max);
    let rel = (sol.cost - reference) / reference;
    println!(
        "augmented Lagrangian: {:?} in {} iterations, cost {} vs dense {reference}: {rel:.2e}, violation {violation:.2e} N, ISE {:.2e}",
        sol.status,
        sol.iterations.len(),
        sol.cost,
        sol.ise_inequality
    );
    (sol, rel, violation)
}

#[test]
fn the_augmented_lagrangian_reaches_the_bounded_optimum_cost() {
    // The cost target, 0.1 % of an exactly constrained optimum (measured 1.4e-6).
    let (_, rel, _) = augmented_lagrangian_quadrotor();
    assert!(rel.abs() < 1e-3, "{rel:e} from the dense optimum");
}

/// The violation target. Measured: converged in 27 iterations, 0 N at the grid points
/// and an ISE of 0 (before the policy tracked its reference it stalled at 1.7e-3 N, with
/// 0.4 N between grid points where the gain changes at the arc's start).
#[test]
fn the_augmented_lagrangian_meets_the_bound_to_1e_6() {
    let (sol, _, violation) = augmented_lagrangian_quadrotor();
    assert_eq!(sol.status, Status::Converged);
    assert!(violation < 1e-6, "violation {violation} N");
    // Between the grid points too: the policy replayed on a 50× finer grid.
    let fine = SlqSettings {
        inequality: InequalityMethod::AugmentedLagrangian { penalty: 100.0 },
        forward: ocs::IntegratorSettings {
            max_step: 2e-4,
            ..Default::default()
        },
        ..SlqSettings::default()
    };
    let r = replay(
        &quad_problem(),
        &fine,
        None,
        0.0,
        &SVector::zeros(),
        &sol.policy,
    )
    .unwrap();
    let umax = 2.0 * QUAD.mass * QUAD.gravity;
    let between = r
        .trajectory
        .inputs
        .iter()
        .map(|u| (-u[0]).max(u[0] - umax))
        .fold(0.0, f64::max);
    println!("violation on the fine replay: {between:.2e} N");
    assert!(between < 1e-6, "{between} N between the grid points");
}
