//! The macro reference HyQ differentiated from its tapes (the macro's default at 48
//! variables) agrees with dual numbers over the same functions, in every mode, and a macro
//! model that branches on its state stays exact on both sides of the branch.

use nalgebra::SVector;
use ocs_core::ad::{self, XuFunction};
use ocs_core::{FlowLinear, InequalityLq, Mode, Scalar, StateInputEqualityLq, SwitchedSystem};
use ocs_models::legged::hyq_reference::functions::{Contact, Flow, Limits};
use ocs_models::legged::{Hyq, HyqSettings, HYQ_INEQUALITY_CAPACITY};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn dual<F: XuFunction<24, 24>>(
    f: &F,
    x: &SVector<f64, 24>,
    u: &SVector<f64, 24>,
) -> (usize, Vec<f64>, Vec<[f64; 48]>) {
    let mut v = vec![0.0; 64];
    let mut j = vec![[0.0; 48]; 64];
    let (n, _) = ad::jacobian::<F, 24, 24, 6>(f, x, u, |i, y| v[i] = y, |i, k, d| j[i][k] = d);
    (n, v, j)
}

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-10 * (1.0 + b.abs()),
        "{what}: tape {a} vs dual {b}"
    );
}

#[test]
fn reference_tapes_agree_with_dual_numbers_in_every_mode() {
    // The paper's model and the MPC's (swing-foot tracking and the stance load ramp).
    for hyq in [
        Hyq::default(),
        Hyq::with_settings(HyqSettings::walking()).unwrap(),
    ] {
        agree_in_every_mode(&hyq);
    }
}

fn agree_in_every_mode(hyq: &Hyq) {
    let r = hyq.reference();
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let mut flow = FlowLinear::<24, 24>::default();
    let mut eq = StateInputEqualityLq::<24, 24>::default();
    let mut ineq = InequalityLq::new(HYQ_INEQUALITY_CAPACITY, 24, 24);
    for point in 0..48 {
        let mode = Mode(point % 16);
        let t = rng.random_range(0.0..1.0);
        let mut x = hyq.standing_state();
        let mut u = hyq.gravity_compensating_input(mode);
        for i in 0..24 {
            x[i] += rng.random_range(-0.1..0.1);
            u[i] += rng.random_range(-5.0..5.0);
        }
        r.flow_linear(mode, t, &x, &u, &mut flow);
        let (_, v, j) = dual(&Flow(&r, mode, t), &x, &u);
        for i in 0..24 {
            close(flow.value[i], v[i], "flow");
            for (k, &dual_d) in j[i].iter().enumerate() {
                let d = if k < 24 {
                    flow.a[(i, k)]
                } else {
                    flow.b[(i, k - 24)]
                };
                close(d, dual_d, &format!("flow ∂{i}/∂{k}"));
            }
        }
        r.state_input_equality_linear(mode, t, &x, &u, &mut eq)
            .unwrap();
        let (n, v, j) = dual(&Contact(&r, mode, t), &x, &u);
        assert_eq!(eq.count, n);
        for i in 0..n {
            close(eq.e[i], v[i], "contact");
            for (k, &dual_d) in j[i].iter().enumerate() {
                let d = if k < 24 {
                    eq.c[(i, k)]
                } else {
                    eq.d[(i, k - 24)]
                };
                close(d, dual_d, &format!("contact ∂{i}/∂{k}"));
            }
        }
        r.inequality_linear(mode, t, &x, &u, &mut ineq).unwrap();
        let (n, v, j) = dual(&Limits(&r, mode, t), &x, &u);
        assert_eq!(ineq.count, n);
        for i in 0..n {
            close(ineq.value[i], v[i], "inequality");
            for (k, &dual_d) in j[i].iter().enumerate() {
                let d = if k < 24 {
                    ineq.dx[(i, k)]
                } else {
                    ineq.du[(i, k - 24)]
                };
                close(d, dual_d, &format!("inequality ∂{i}/∂{k}"));
            }
        }
    }
}

/// Twelve states, branching on a state value: each side is its own tape, both exact.
struct Kinked;

#[ocs_derive::system(states = 12, inputs = 1)]
impl Kinked {
    #[flow]
    fn flow<S: Scalar>(
        &self,
        _m: Mode,
        t: f64,
        x: &SVector<S, 12>,
        u: &SVector<S, 1>,
    ) -> SVector<S, 12> {
        SVector::from_fn(|i, _| {
            let y = x[(i + 1) % 12];
            if x[i] > S::c(0.0) {
                x[i] * y * 2.0 + u[0] * t
            } else {
                (x[i] * 3.0).sin() - y * y + u[0]
            }
        })
    }
    #[running_cost]
    fn cost<S: Scalar>(&self, _m: Mode, _t: f64, x: &SVector<S, 12>, u: &SVector<S, 1>) -> S {
        x.norm_squared() + u[0] * u[0]
    }
}

#[test]
fn branching_macro_model_is_exact_on_both_sides() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut out = FlowLinear::<12, 1>::default();
    for _ in 0..20 {
        let x = SVector::<f64, 12>::from_fn(|_, _| rng.random_range(-1.0..1.0));
        let u = SVector::<f64, 1>::from([rng.random_range(-1.0..1.0)]);
        let t = rng.random_range(0.0..2.0);
        Kinked.flow_linear(Mode(0), t, &x, &u, &mut out);
        for i in 0..12 {
            let j = (i + 1) % 12;
            let y = x[j];
            let (fi, dxi, dy, du) = if x[i] > 0.0 {
                (x[i] * y * 2.0 + u[0] * t, 2.0 * y, 2.0 * x[i], t)
            } else {
                (
                    (x[i] * 3.0).sin() - y * y + u[0],
                    3.0 * (x[i] * 3.0).cos(),
                    -2.0 * y,
                    1.0,
                )
            };
            close(out.value[i], fi, "value");
            for k in 0..12 {
                let want = if k == i {
                    dxi
                } else if k == j {
                    dy
                } else {
                    0.0
                };
                close(out.a[(i, k)], want, &format!("∂f{i}/∂x{k}"));
            }
            close(out.b[(i, 0)], du, "∂f/∂u");
        }
    }
}
