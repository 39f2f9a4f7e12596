//! Bad input and numerical breakdown give typed errors naming where they happened.

use ocs::nalgebra::SVector;
use ocs::{ConstraintVec, Mode, ModeSchedule, Problem, Scalar, Slq, SlqSettings, SolverError};

/// ẋ = a·x² + u (blows up from x0 = 1 when a = 1 and u = 0), with options to break the cost
/// or the constraints.
struct Toy {
    a: f64,
    input_weight: f64,
    duplicate_constraint: bool,
    /// The running cost is NaN where `x` exceeds this.
    nan_cost_above: f64,
}

#[ocs::system(states = 1, inputs = 2)]
impl Toy {
    #[flow]
    fn flow<S: Scalar>(
        &self,
        _m: Mode,
        _t: f64,
        x: &SVector<S, 1>,
        u: &SVector<S, 2>,
    ) -> SVector<S, 1> {
        SVector::from([x[0] * x[0] * self.a + u[0] + u[1]])
    }
    #[running_cost]
    fn cost<S: Scalar>(&self, _m: Mode, _t: f64, x: &SVector<S, 1>, u: &SVector<S, 2>) -> S {
        let broken = if x[0].value() > self.nan_cost_above {
            f64::NAN
        } else {
            0.0
        };
        (x[0] * x[0] + (u[0] * u[0] + u[1] * u[1]) * self.input_weight) * 0.5 + broken
    }
    #[state_input_equality]
    fn g<S: Scalar>(
        &self,
        mode: Mode,
        _t: f64,
        _x: &SVector<S, 1>,
        u: &SVector<S, 2>,
    ) -> ConstraintVec<S, 2> {
        let mut g = ConstraintVec::new();
        if self.duplicate_constraint && mode == Mode(1) {
            g.push(u[0]);
            g.push(u[0] * 2.0);
        }
        g
    }
}

fn solve(toy: Toy, schedule: ModeSchedule, t0: f64, tf: f64, x0: f64) -> Result<(), SolverError> {
    let problem = Problem::new(toy, schedule, tf).unwrap();
    let mut solver = Slq::new(SlqSettings::default()).unwrap();
    solver
        .solve(&problem, t0, &SVector::from([x0]), None)
        .map(|_| ())
}

fn ok_toy() -> Toy {
    Toy {
        a: 0.0,
        input_weight: 1.0,
        duplicate_constraint: false,
        nan_cost_above: f64::INFINITY,
    }
}

#[test]
fn a_well_posed_toy_solves() {
    solve(ok_toy(), ModeSchedule::single(), 0.0, 1.0, 1.0).unwrap();
}

#[test]
fn empty_or_non_finite_horizons_are_rejected() {
    assert!(matches!(
        solve(ok_toy(), ModeSchedule::single(), 1.0, 1.0, 1.0),
        Err(SolverError::EmptyHorizon { t0, tf }) if t0 == 1.0 && tf == 1.0
    ));
    assert!(matches!(
        solve(ok_toy(), ModeSchedule::single(), 2.0, 1.0, 1.0),
        Err(SolverError::EmptyHorizon { .. })
    ));
    assert!(matches!(
        solve(ok_toy(), ModeSchedule::single(), f64::NAN, 1.0, 1.0),
        Err(SolverError::EmptyHorizon { .. })
    ));
    assert!(Problem::new(ok_toy(), ModeSchedule::single(), f64::INFINITY).is_err());
}

#[test]
fn a_non_finite_initial_state_is_rejected() {
    let e = solve(ok_toy(), ModeSchedule::single(), 0.0, 1.0, f64::NAN).unwrap_err();
    assert!(
        matches!(e, SolverError::NonFiniteInitialState { index: 0, value } if value.is_nan()),
        "{e}"
    );
}

#[test]
fn a_diverging_initial_rollout_is_a_forward_pass_error() {
    let toy = Toy { a: 1.0, ..ok_toy() };
    let err = solve(toy, ModeSchedule::single(), 0.0, 5.0, 1.0).unwrap_err();
    assert!(matches!(err, SolverError::Forward(_)), "{err:?}");
    println!("{err}");
}

/// `ẋ = x²` from 1 reaches 2 at t = 0.5, where the cost turns NaN: the error names the
/// running cost, the time and the mode, not a non-finite state.
#[test]
fn a_nan_running_cost_names_the_function_time_and_mode() {
    let toy = Toy {
        a: 1.0,
        nan_cost_above: 2.0,
        ..ok_toy()
    };
    let err = solve(toy, ModeSchedule::constant(Mode(4)), 0.0, 0.9, 1.0).unwrap_err();
    match &err {
        SolverError::Model(ocs::ModelError::NonFinite {
            function: "running_cost",
            t,
            mode: Mode(4),
        }) => assert!((0.45..0.55).contains(t), "t = {t}"),
        other => panic!("expected the running cost named, got {other:?}"),
    }
    assert!(
        err.to_string().contains("running_cost is not finite"),
        "{err}"
    );
}

#[test]
fn an_input_cost_without_curvature_names_the_time_and_mode() {
    let toy = Toy {
        input_weight: 0.0,
        ..ok_toy()
    };
    let err = solve(toy, ModeSchedule::constant(Mode(3)), 0.0, 1.0, 1.0).unwrap_err();
    assert!(
        matches!(err, SolverError::InputCostNotPositiveDefinite { t, mode: Mode(3) } if t.is_finite()),
        "{err:?}"
    );
}

#[test]
fn dependent_constraints_are_a_singular_constraint_jacobian() {
    let toy = Toy {
        duplicate_constraint: true,
        ..ok_toy()
    };
    let schedule = ModeSchedule::new(vec![Mode(0), Mode(1)], vec![0.5]).unwrap();
    let err = solve(toy, schedule, 0.0, 1.0, 1.0).unwrap_err();
    match err {
        SolverError::SingularConstraintJacobian { t, mode } => {
            assert_eq!(mode, Mode(1));
            assert!(t >= 0.5, "t = {t}");
        }
        other => panic!("expected a singular constraint Jacobian, got {other:?}"),
    }
}

#[test]
fn invalid_settings_are_rejected_by_the_constructor() {
    let settings = SlqSettings {
        max_iterations: 0,
        ..SlqSettings::default()
    };
    assert!(matches!(
        Slq::<1, 2>::new(settings),
        Err(SolverError::Settings(_))
    ));
}

/// The operating-point start evaluates the held state on a grid of `forward.max_step`: a tiny
/// step is refused by `forward.max_steps` instead of building 10⁹ points.
#[test]
fn an_operating_grid_beyond_max_steps_is_refused() {
    let problem = Problem::new(ok_toy(), ModeSchedule::single(), 1.0).unwrap();
    let mut settings = SlqSettings::default();
    settings.forward.max_step = 1e-9;
    settings.forward.min_step = 1e-12;
    let mut solver = Slq::new(settings).unwrap();
    let hold = |_t: f64, _m: Mode| SVector::<f64, 2>::zeros();
    let start = std::time::Instant::now();
    let err = solver
        .solve_from(
            &problem,
            0.0,
            &SVector::from([1.0]),
            ocs::Start::Operating(&hold),
        )
        .unwrap_err();
    assert!(
        matches!(
            err,
            SolverError::Forward(ocs::IntegratorError::TooManySteps { steps: 100_000, .. })
        ),
        "{err:?}"
    );
    assert!(
        start.elapsed().as_secs_f64() < 1.0,
        "refused up front, not after the grid"
    );
}
