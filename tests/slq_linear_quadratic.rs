//! SLQ on linear-quadratic problems against independent solutions.

use ocs::nalgebra::{SMatrix, SVector};
use ocs::{Mode, ModeSchedule, Problem, Scalar, Slq, SlqSettings};

type M3 = SMatrix<f64, 3, 3>;

/// ẋ = Ax + Bu, L = ½(xᵀQx + uᵀRu), Φ = ½xᵀQ_f x.
struct Lti {
    a: M3,
    b: SMatrix<f64, 3, 2>,
    q: M3,
    r: SMatrix<f64, 2, 2>,
    qf: M3,
}

fn lift<S: Scalar, const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> SMatrix<S, R, C> {
    m.map(S::from)
}

#[ocs::system(states = 3, inputs = 2)]
impl Lti {
    #[flow]
    fn flow<S: Scalar>(
        &self,
        _m: Mode,
        _t: f64,
        x: &SVector<S, 3>,
        u: &SVector<S, 2>,
    ) -> SVector<S, 3> {
        lift::<S, 3, 3>(&self.a) * x + lift::<S, 3, 2>(&self.b) * u
    }
    #[running_cost]
    fn cost<S: Scalar>(&self, _m: Mode, _t: f64, x: &SVector<S, 3>, u: &SVector<S, 2>) -> S {
        (x.dot(&(lift::<S, 3, 3>(&self.q) * x)) + u.dot(&(lift::<S, 2, 2>(&self.r) * u))) * 0.5
    }
    #[terminal_cost]
    fn terminal<S: Scalar>(&self, _m: Mode, _t: f64, x: &SVector<S, 3>) -> S {
        x.dot(&(lift::<S, 3, 3>(&self.qf) * x)) * 0.5
    }
}

fn lti() -> Lti {
    Lti {
        a: M3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, -1.0, -0.5, 0.2),
        b: SMatrix::<f64, 3, 2>::new(0.0, 0.0, 1.0, 0.0, 0.0, 1.0),
        q: M3::from_diagonal(&SVector::from([1.0, 0.1, 0.5])),
        r: SMatrix::<f64, 2, 2>::new(0.2, 0.05, 0.05, 0.3),
        qf: M3::from_diagonal(&SVector::from([5.0, 2.0, 1.0])),
    }
}

/// S(t0) of the finite-horizon LQR from the matrix exponential of the Hamiltonian:
/// [X; Y](t) = exp(H (t − T)) [I; Q_f], S = Y X⁻¹.
fn riccati_by_hamiltonian(sys: &Lti, horizon: f64) -> M3 {
    let mut h = SMatrix::<f64, 6, 6>::zeros();
    let brb = sys.b * sys.r.try_inverse().unwrap() * sys.b.transpose();
    h.fixed_view_mut::<3, 3>(0, 0).copy_from(&sys.a);
    h.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-brb));
    h.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-sys.q));
    h.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(-sys.a.transpose()));
    let e = (h * (-horizon)).exp();
    let mut end = SMatrix::<f64, 6, 3>::zeros();
    end.fixed_view_mut::<3, 3>(0, 0).copy_from(&M3::identity());
    end.fixed_view_mut::<3, 3>(3, 0).copy_from(&sys.qf);
    let xy = e * end;
    let x = xy.fixed_view::<3, 3>(0, 0).into_owned();
    let y = xy.fixed_view::<3, 3>(3, 0).into_owned();
    y * x.try_inverse().unwrap()
}

fn tight() -> SlqSettings {
    let mut s = SlqSettings::default();
    s.forward.abs_tol = 1e-10;
    s.forward.rel_tol = 1e-10;
    s.backward.abs_tol = 1e-10;
    s.backward.rel_tol = 1e-10;
    s.forward.max_step = 0.02;
    s
}

#[test]
fn lqr_is_solved_in_one_iteration_and_matches_the_hamiltonian_solution() {
    let horizon = 3.0;
    let x0 = SVector::from([1.0, -0.5, 0.3]);
    let reference = riccati_by_hamiltonian(&lti(), horizon);
    let problem = Problem::new(lti(), ModeSchedule::single(), horizon).unwrap();
    let mut solver = Slq::new(tight()).unwrap();
    let sol = solver.solve(&problem, 0.0, &x0, None).unwrap();
    for it in &sol.iterations {
        println!(
            "{:3} cost {:.10} alpha {:.4} pred {:.10} n {}",
            it.iteration, it.cost, it.alpha, it.predicted_cost, it.grid_points
        );
    }
    let s0 = sol.value.hessian[0];
    let rel = (s0 - reference).abs().max() / reference.abs().max();
    println!("S(0) {s0}\nreference {reference}");
    assert!(rel < 1e-6, "S(0) relative error {rel:e}");
    let cost_ref = 0.5 * x0.dot(&(reference * x0));
    let first = &sol.iterations[0];
    assert_eq!(first.alpha, 1.0);
    assert!(
        (first.cost - cost_ref).abs() / cost_ref < 1e-6,
        "cost {} vs {cost_ref}",
        first.cost
    );
    // The value function's prediction is exact once the nominal is optimal (on the first
    // iteration the LQ data between grid points is interpolated around u = 0, a 4e-5 error).
    let last = sol.iterations.last().unwrap();
    assert!(
        (last.predicted_cost - cost_ref).abs() / cost_ref < 1e-6,
        "predicted {} vs {cost_ref}",
        last.predicted_cost
    );
    assert!((sol.cost - cost_ref).abs() / cost_ref < 1e-6);
}

#[test]
fn fixed_step_rk4_passes_give_the_same_lqr_solution() {
    let horizon = 3.0;
    let x0 = SVector::from([1.0, -0.5, 0.3]);
    let reference = riccati_by_hamiltonian(&lti(), horizon);
    let cost_ref = 0.5 * x0.dot(&(reference * x0));
    let mut settings = tight();
    settings.forward.method = ocs::Method::Rk4;
    settings.forward.fixed_step = 0.005;
    settings.backward.method = ocs::Method::Rk4;
    settings.backward.fixed_step = 0.005;
    let problem = Problem::new(lti(), ModeSchedule::single(), horizon).unwrap();
    let mut solver = Slq::new(settings).unwrap();
    let sol = solver.solve(&problem, 0.0, &x0, None).unwrap();
    // A 600-step fixed grid: the grid is what the step says, not what a tolerance asks.
    assert_eq!(sol.trajectory.len(), 601);
    let rel = (sol.value.hessian[0] - reference).abs().max() / reference.abs().max();
    assert!(rel < 1e-6, "S(0) relative error {rel:e}");
    assert!((sol.cost - cost_ref).abs() / cost_ref < 1e-6);
}

/// `line_search.enabled = false`: the step is taken unrolled. One iteration returns exactly
/// the policy the line search would have accepted at α = 1, with the nominal it was computed
/// around (here the zero-input rollout), and further iterations start from its rollout: on an
/// LQ problem the second iteration's nominal is the optimum.
#[test]
fn without_the_line_search_the_full_step_is_taken_unrolled() {
    let horizon = 3.0;
    let x0 = SVector::from([1.0, -0.5, 0.3]);
    let reference = riccati_by_hamiltonian(&lti(), horizon);
    let cost_ref = 0.5 * x0.dot(&(reference * x0));
    let problem = Problem::new(lti(), ModeSchedule::single(), horizon).unwrap();
    let one = |enabled: bool, iterations: usize| {
        let mut s = tight();
        s.max_iterations = iterations;
        s.line_search.enabled = enabled;
        s.line_search.batch = 1;
        let mut solver = Slq::new(s).unwrap();
        solver.solve(&problem, 0.0, &x0, None).unwrap().clone()
    };
    let checked = one(true, 1);
    let unchecked = one(false, 1);
    assert_eq!(checked.iterations[0].alpha, 1.0);
    assert_eq!(checked.iterations[0].line_search_rollouts, 1);
    let it = &unchecked.iterations[0];
    assert_eq!((it.alpha, it.line_search_rollouts), (1.0, 0));
    assert_eq!(
        unchecked.policy, checked.policy,
        "the same step, bit for bit"
    );
    assert_eq!(unchecked.value.hessian, checked.value.hessian);
    // The returned trajectory and cost are the nominal's: u = 0, the free response.
    assert!(unchecked.trajectory.inputs.iter().all(|u| u.norm() == 0.0));
    assert!(
        unchecked.cost > 1.5 * cost_ref,
        "nominal cost {} vs optimum {cost_ref}",
        unchecked.cost
    );
    assert_eq!(unchecked.status, ocs::Status::MaxIterations);
    // Iterating: the second iteration starts from the full step's rollout, the optimum, where
    // nothing is left to gain.
    let solved = one(false, 5);
    assert_eq!(solved.status, ocs::Status::Converged);
    assert_eq!(solved.iterations.len(), 2);
    assert!(
        (solved.cost - cost_ref).abs() / cost_ref < 1e-6,
        "cost {} vs {cost_ref}",
        solved.cost
    );
    let rel = (solved.value.hessian[0] - reference).abs().max() / reference.abs().max();
    assert!(rel < 1e-6, "S(0) relative error {rel:e}");
}

/// `line_search.skip_below`: an iteration whose value function predicts a smaller relative
/// change takes its step unrolled, the others search. From u = 0 the first step of an LQR
/// predicts a large change (searched); at the optimum the second predicts none (unrolled).
#[test]
fn steps_predicting_little_change_skip_the_line_search() {
    let horizon = 3.0;
    let x0 = SVector::from([1.0, -0.5, 0.3]);
    let problem = Problem::new(lti(), ModeSchedule::single(), horizon).unwrap();
    let mut s = tight();
    s.max_iterations = 2;
    s.cost_tolerance = 1e-300; // both iterations run
    s.line_search.batch = 1;
    s.line_search.skip_below = 1e-3;
    let mut solver = Slq::new(s).unwrap();
    let sol = solver.solve(&problem, 0.0, &x0, None).unwrap();
    let log: Vec<_> = sol
        .iterations
        .iter()
        .map(|i| (i.alpha, i.line_search_rollouts))
        .collect();
    assert_eq!(log, vec![(1.0, 1), (1.0, 0)], "(α, rollouts) per iteration");
    let first = &sol.iterations[0];
    assert!((first.cost - first.predicted_cost).abs() / first.cost < 1e-3);
    // Everything rejected as too small when the threshold is huge: the first step unrolled,
    // the same policy as searched.
    let mut all = tight();
    all.max_iterations = 1;
    all.line_search.skip_below = 1e9;
    let mut unrolled = Slq::new(all.clone()).unwrap();
    let a = unrolled.solve(&problem, 0.0, &x0, None).unwrap().clone();
    all.line_search.skip_below = 0.0;
    let mut searched = Slq::new(all).unwrap();
    let b = searched.solve(&problem, 0.0, &x0, None).unwrap();
    assert_eq!(a.iterations[0].line_search_rollouts, 0);
    assert!(b.iterations[0].line_search_rollouts >= 1);
    assert_eq!(a.policy, b.policy);
}
