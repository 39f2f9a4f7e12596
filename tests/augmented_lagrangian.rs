//! State-only equalities to the exact optimum: a point mass whose middle mode runs along a
//! rail `y = 0.2`, against the exactly constrained optimum in closed form (continuous time,
//! no grid). The paper's penalty stays far off; the augmented Lagrangian, whose junction
//! conditions make the state arrive on the rail at rest (the optimal multiplier has an
//! impulse and a dipole at each junction), reaches the optimum.

use ocs::nalgebra::{Matrix2, SVector, Vector2};
use ocs::{
    ConstraintVec, IntegratorSettings, Mode, ModeSchedule, Problem, Scalar, Slq, SlqSettings,
    Solution, StateConstraintMethod, Status,
};

/// y'' = a; cost ½ r a², and at the final time ½ w ‖x − x_f‖² (mode 2 only).
struct Rail {
    r: f64,
    w: f64,
    height: f64,
}

const RAIL: Rail = Rail {
    r: 1.0,
    w: 10.0,
    height: 0.2,
};

#[ocs::system(states = 2, inputs = 1)]
impl Rail {
    #[flow]
    fn flow<S: Scalar>(
        &self,
        _m: Mode,
        _t: f64,
        x: &SVector<S, 2>,
        u: &SVector<S, 1>,
    ) -> SVector<S, 2> {
        SVector::from([x[1], u[0]])
    }

    #[running_cost]
    fn cost<S: Scalar>(&self, _m: Mode, _t: f64, _x: &SVector<S, 2>, u: &SVector<S, 1>) -> S {
        u[0] * u[0] * (0.5 * self.r)
    }

    #[terminal_cost]
    fn terminal<S: Scalar>(&self, mode: Mode, _t: f64, x: &SVector<S, 2>) -> S {
        if mode == Mode(2) {
            (x[0] * x[0] + x[1] * x[1]) * (0.5 * self.w)
        } else {
            S::zero()
        }
    }

    #[state_equality]
    fn on_the_rail<S: Scalar>(
        &self,
        mode: Mode,
        _t: f64,
        x: &SVector<S, 2>,
    ) -> ConstraintVec<S, 1> {
        let mut g = ConstraintVec::new();
        if mode == Mode(1) {
            g.push(x[0] - self.height);
        }
        g
    }
}

/// The exact optimum. On the rail `y ≡ 0.2` forces `ẏ ≡ 0` and `a ≡ 0` (zero cost), so mode 0
/// is the minimum-energy transfer from rest at 0 to rest at 0.2 in 1 s, `½ r dᵀ W⁻¹ d` with the
/// double integrator's Gramian `W = [[T³/3, T²/2], [T²/2, T]]`, and mode 2 the free-end LQ from
/// rest at 0.2, `min ½ r ∫a² + ½ w ‖e − Lu‖² = ½ eᵀ (W/r + I/w)⁻¹ e` with `e` the target minus
/// the free motion.
fn exact_cost() -> f64 {
    let t = 1.0f64;
    let gram = Matrix2::new(t.powi(3) / 3.0, t * t / 2.0, t * t / 2.0, t);
    let d = Vector2::new(RAIL.height, 0.0);
    let transfer = 0.5 * RAIL.r * d.dot(&(gram.try_inverse().unwrap() * d));
    let e = Vector2::new(-RAIL.height, 0.0);
    let m = gram / RAIL.r + Matrix2::identity() / RAIL.w;
    let free_end = 0.5 * e.dot(&(m.try_inverse().unwrap() * e));
    transfer + free_end
}

fn solve(settings: SlqSettings) -> Solution<2, 1> {
    let schedule = ModeSchedule::new(vec![Mode(0), Mode(1), Mode(2)], vec![1.0, 2.0]).unwrap();
    let problem = Problem::new(RAIL, schedule, 3.0).unwrap();
    let mut solver = Slq::new(settings).unwrap();
    let sol = solver
        .solve(&problem, 0.0, &SVector::zeros(), None)
        .unwrap()
        .clone();
    for it in &sol.iterations {
        println!(
            "{:3} cost {:.8} merit {:.8} ise(g₂) {:.2e} alpha {:.3} ρ {}",
            it.iteration, it.cost, it.merit, it.ise_state, it.alpha, it.penalty
        );
    }
    sol
}

/// The largest |y − 0.2| at the grid points of the rail mode.
fn rail_violation(sol: &Solution<2, 1>) -> f64 {
    let t = &sol.trajectory;
    (0..t.len())
        .filter(|&k| t.modes[k] == Mode(1))
        .map(|k| (t.states[k][0] - RAIL.height).abs())
        .fold(0.0, f64::max)
}

/// The largest |ẏ| at the junctions (t = 1 and 2): the state must meet the rail at rest.
fn junction_speed(sol: &Solution<2, 1>) -> f64 {
    let t = &sol.trajectory;
    (0..t.len())
        .filter(|&k| (t.times[k] - 1.0).abs() < 1e-12 || (t.times[k] - 2.0).abs() < 1e-12)
        .map(|k| t.states[k][1].abs())
        .fold(0.0, f64::max)
}

#[test]
fn the_augmented_lagrangian_reaches_the_exactly_constrained_optimum() {
    let reference = exact_cost();
    let penalty = solve(SlqSettings {
        max_iterations: 60,
        ..SlqSettings::default()
    });
    let gap = (penalty.cost - reference) / reference;
    println!(
        "penalty (ρ up to 1e6): cost {} vs exact {reference}: {:.2} %, {:.1e} off the rail",
        penalty.cost,
        gap * 100.0,
        rail_violation(&penalty)
    );
    // A 5 ms grid: on the default 10 ms one the solve is still 1.0e-6 off the rail after 400
    // iterations (4e-6 in cost): the line search cannot resolve merit changes below the
    // policy's re-interpolation on each new nominal grid (O(h²) times the feedback gain,
    // which the junction terms make large near the switches). ρ starts at 10 and grows only
    // when an update does not cut the violation to a quarter.
    let al = solve(SlqSettings {
        state_constraints: StateConstraintMethod::AugmentedLagrangian,
        state_penalty: 10.0,
        state_penalty_max: 1e5,
        max_iterations: 400,
        constraint_tolerance: 1e-14,
        forward: IntegratorSettings {
            max_step: 0.005,
            ..IntegratorSettings::default()
        },
        ..SlqSettings::default()
    });
    let rel = (al.cost - reference) / reference;
    let (off, speed) = (rail_violation(&al), junction_speed(&al));
    println!(
        "augmented Lagrangian: {:?} after {} iterations, cost {} vs exact {reference}: {rel:.3e}, {off:.1e} off the rail, {speed:.1e} m/s across it at the junctions",
        al.status,
        al.iterations.len(),
        al.cost,
    );
    // The targets: 0.1 % in cost, 1e-6 in violation (measured: converged in 51
    // iterations, 3.6e-7 and 2.3e-7, the speed 9e-8 m/s; before the junction terms −5.8 % and
    // 2e-4 off the rail).
    assert!(gap < -0.1, "the penalty stays {gap} off");
    assert!(al.status != Status::Stalled);
    assert!(rel.abs() < 1e-3, "{rel:e} from the exact optimum");
    assert!(off < 1e-6, "{off:e} off the rail");
    assert!(speed < 1e-5, "{speed:e} m/s across the rail at a junction");
}
