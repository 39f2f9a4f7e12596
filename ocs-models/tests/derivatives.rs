//! Exact derivatives of every model block against central finite differences.

use nalgebra::SVector;
use ocs_core::{check_derivatives, EvalPoint, Mode, SwitchedSystem};
use ocs_models::{Cartpole, SwitchedLinear};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Bound on the worst entry-wise error (see `ocs_core::check`): central differences with
/// h = 1e-6 are accurate to ~1e-9 on these smooth functions, so 1e-6 leaves room only for
/// real mistakes.
const TOL: f64 = 1e-6;

fn random_points<const NX: usize, const NU: usize>(
    modes: &[Mode],
    per_mode: usize,
    scale: f64,
    seed: u64,
) -> Vec<EvalPoint<NX, NU>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pts = Vec::new();
    for &mode in modes {
        for _ in 0..per_mode {
            pts.push(EvalPoint {
                mode,
                t: rng.random_range(0.0..5.0),
                x: SVector::from_fn(|_, _| rng.random_range(-scale..scale)),
                u: SVector::from_fn(|_, _| rng.random_range(-scale..scale)),
            });
        }
    }
    pts
}

fn assert_all_blocks<Sys: SwitchedSystem<NX, NU>, const NX: usize, const NU: usize>(
    sys: &Sys,
    pts: &[EvalPoint<NX, NU>],
) {
    let rep = check_derivatives(sys, pts).expect("model evaluates");
    println!("{rep}");
    for (name, e) in rep.blocks() {
        assert!(e <= TOL, "block {name}: worst error {e:e} > {TOL:e}\n{rep}");
    }
}

#[test]
fn cartpole_derivatives_match_finite_differences() {
    let pts = random_points::<4, 1>(&[Mode(0)], 25, 3.0, 1);
    assert_all_blocks(&Cartpole::default(), &pts);
    // Also without the input limit (the inequality block is then empty).
    let free = Cartpole {
        input_limit: None,
        ..Cartpole::default()
    };
    assert_all_blocks(&free, &pts);
}

#[test]
fn switched_linear_derivatives_match_finite_differences_in_every_mode() {
    let pts = random_points::<3, 2>(&[Mode(0), Mode(1), Mode(2)], 20, 2.0, 2);
    let sys = SwitchedLinear::default();
    assert_all_blocks(&sys, &pts);
}

#[test]
fn switched_linear_lq_model_is_the_model_itself() {
    // For a linear-quadratic system the LQ model must reproduce A, B, Q, R exactly.
    let sys = SwitchedLinear::default();
    let mut lq = sys.create_lq_point();
    let x = SVector::from([0.3, -0.2, 0.5]);
    let u = SVector::from([0.1, 0.4]);
    for m in 0..3 {
        sys.lq_model(Mode(m), 0.0, &x, &u, &mut lq).unwrap();
        assert!((lq.flow.a - sys.a[m as usize]).abs().max() < 1e-15);
        assert!((lq.flow.b - sys.b[m as usize]).abs().max() < 1e-15);
        assert!((lq.cost.dxx - sys.q).abs().max() < 1e-14);
        assert!((lq.cost.duu - sys.r).abs().max() < 1e-14);
        assert!(lq.cost.dxu.abs().max() < 1e-15);
        assert_eq!(lq.state_input_eq.count, usize::from(m == 1));
        assert_eq!(lq.state_eq.count, usize::from(m == 2));
    }
    sys.lq_model(Mode(1), 0.0, &x, &u, &mut lq).unwrap();
    assert_eq!(
        lq.state_input_eq.d.row(0).clone_owned(),
        nalgebra::RowVector2::new(1.0, 1.0)
    );
    assert_eq!(lq.state_input_eq.c[(0, 0)], -0.5);
    assert!((lq.state_input_eq.e[0] - (0.5 - 0.15)).abs() < 1e-15);
}

#[test]
fn cartpole_flow_solves_the_mass_matrix_equation() {
    // Independent check of the dynamics: M(θ)·[θ̈, p̈] must equal the right-hand side.
    let cp = Cartpole::default();
    let x = SVector::from([0.7, 0.1, -1.3, 0.4]);
    let u = SVector::from([2.5]);
    let xd = cp.flow(Mode(0), 0.0, &x, &u);
    let acc = nalgebra::Vector2::new(xd[2], xd[3]);
    let (m, l, g) = (0.2, 0.5, 9.81);
    let rhs = nalgebra::Vector2::new(
        m * l * g * x[0].sin(),
        u[0] + m * l * x[2] * x[2] * x[0].sin(),
    );
    assert!((cp.mass_matrix(x[0]) * acc - rhs).abs().max() < 1e-12);
    assert_eq!((xd[0], xd[1]), (x[2], x[3]));
}
