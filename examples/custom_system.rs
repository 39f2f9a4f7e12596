//! Define your own switched system: a one-legged hopper in miniature.
//!
//! A point mass moves vertically. In *stance* (mode 0) the leg pushes with a force `f ≥ 0`;
//! in *flight* (mode 1) the leg is off the ground, so its force must be zero, a state-input
//! equality constraint. This is the structure of the HyQ model (contact forces are inputs,
//! swing feet have zero force) with two states instead of 24.
//!
//! Run: `cargo run --release --example custom_system`

use ocs::nalgebra::SVector;
use ocs::{
    check_derivatives, ConstraintVec, EvalPoint, Mode, ModeSchedule, Problem, Scalar,
    SwitchedSystem,
};
use std::error::Error;

/// 1. The model: plain data, `f64` parameters. It must be `Send + Sync` (plain data is).
struct Hopper {
    mass: f64,
    gravity: f64,
    /// Height the cost tracks [m].
    target_height: f64,
}

const STANCE: Mode = Mode(0);
const FLIGHT: Mode = Mode(1);

/// 2. The model functions, each written once and generic over the scalar `S`. The macro
///    generates the `f64` evaluation and exact derivatives (forward-mode dual numbers; for
///    models of more than 8 variables the Jacobians come from a recorded tape of the
///    function, see `ocs::core::trace`) and implements `SwitchedSystem<2, 1>`. Every function takes the mode and the time, so one
///    function serves all modes.
#[ocs::system(states = 2, inputs = 1)]
impl Hopper {
    /// ẋ = f(x, u): state x = [z, ż], input u = [f].
    #[flow]
    fn flow<S: Scalar>(
        &self,
        _mode: Mode,
        _t: f64,
        x: &SVector<S, 2>,
        u: &SVector<S, 1>,
    ) -> SVector<S, 2> {
        // Mixed arithmetic puts the scalar on the left: `u[0] / m`, `x * 2.0`.
        SVector::from([x[1], u[0] / self.mass - self.gravity])
    }

    /// L(x, u): track the target height, stay slow, spend little force (relative to weight).
    #[running_cost]
    fn cost<S: Scalar>(&self, _mode: Mode, _t: f64, x: &SVector<S, 2>, u: &SVector<S, 1>) -> S {
        let dz = x[0] - self.target_height;
        let df = u[0] - self.mass * self.gravity;
        (dz * dz * 10.0 + x[1] * x[1] + df * df * 1e-4) * 0.5
    }

    /// Φ(x) at the end of every mode.
    #[terminal_cost]
    fn terminal<S: Scalar>(&self, _mode: Mode, _t: f64, x: &SVector<S, 2>) -> S {
        let dz = x[0] - self.target_height;
        (dz * dz * 100.0 + x[1] * x[1] * 10.0) * 0.5
    }

    /// g₁(x, u) = 0: in flight the leg force is zero. The count depends on the mode, so the
    /// function returns a `ConstraintVec` with room for the most any mode needs.
    #[state_input_equality]
    fn no_force_in_flight<S: Scalar>(
        &self,
        mode: Mode,
        _t: f64,
        _x: &SVector<S, 2>,
        u: &SVector<S, 1>,
    ) -> ConstraintVec<S, 1> {
        let mut g = ConstraintVec::new();
        if mode == FLIGHT {
            g.push(u[0]);
        }
        g
    }

    /// h(x, u) ≥ 0: in stance the ground can only push.
    #[inequality]
    fn unilateral<S: Scalar>(
        &self,
        mode: Mode,
        _t: f64,
        _x: &SVector<S, 2>,
        u: &SVector<S, 1>,
    ) -> ConstraintVec<S, 1> {
        let mut h = ConstraintVec::new();
        if mode == STANCE {
            h.push(u[0]);
        }
        h
    }
}

fn main() -> Result<(), Box<dyn Error>> {
    let hopper = Hopper {
        mass: 2.0,
        gravity: 9.81,
        target_height: 0.5,
    };

    // 3. The mode schedule: stance, flight, stance with switches at 0.3 s and 0.5 s. Bad
    //    schedules (non-increasing times, wrong counts) are rejected with a typed error.
    let schedule = ModeSchedule::new(vec![STANCE, FLIGHT, STANCE], vec![0.3, 0.5])?;
    let problem = Problem::new(hopper, schedule, 1.0)?;

    // 4. The LQ model at a point, from one call into preallocated storage (what the solver
    //    does at every grid point, in parallel).
    let sys = &problem.system;
    let x = SVector::from([0.45, 0.2]);
    let u = SVector::from([25.0]);
    let mut lq = sys.create_lq_point();
    for t in [0.1, 0.4] {
        let mode = problem.schedule().mode_at(t);
        sys.lq_model(mode, t, &x, &u, &mut lq)?;
        ocs::outln!("t = {t}: mode {:?}", mode);
        // nalgebra stores column-major: A = [[a00, a01], [a10, a11]] prints as [a00, a10, a01, a11].
        ocs::outln!("  f(x, u) = {:?}", lq.flow.value.as_slice());
        ocs::outln!(
            "  A (column-major) = {:?}, B = {:?}",
            lq.flow.a.as_slice(),
            lq.flow.b.as_slice()
        );
        ocs::outln!(
            "  L = {:.4}, dL/dx = {:?}, dL/du = {:?}, R = {:?}",
            lq.cost.value,
            lq.cost.dx.as_slice(),
            lq.cost.du.as_slice(),
            lq.cost.duu.as_slice()
        );
        ocs::outln!(
            "  {} state-input equalities, {} inequalities",
            lq.state_input_eq.count,
            lq.ineq.count
        );
    }

    // 5. Check the generated derivatives against central finite differences.
    let points: Vec<_> = [STANCE, FLIGHT]
        .iter()
        .flat_map(|&mode| {
            (0..10).map(move |k| EvalPoint {
                mode,
                t: 0.0,
                x: SVector::from([0.3 + 0.03 * k as f64, -0.5 + 0.1 * k as f64]),
                u: SVector::from([5.0 * k as f64]),
            })
        })
        .collect();
    let report = check_derivatives(sys, &points)?;
    ocs::outln!("{report}");
    assert!(
        report.worst() < 1e-6,
        "derivatives disagree with finite differences"
    );
    Ok(())
}
