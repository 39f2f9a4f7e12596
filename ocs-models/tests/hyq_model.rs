//! The HyQ switched model: derivatives against finite differences (fast and reference model,
//! every mode), the fast model against the reference, the physics of the flow map (momentum
//! balance, foot velocities, static equilibrium), constraint counts, swing profiles, gait
//! expansion and TOML round trips.
//!
//! Tolerances. Derivative blocks: worst entry-wise error `|exact − fd| / max(1, |exact|)` of
//! `ocs_core::check_derivatives` (central differences, `h = 1e-6`) ≤ 1e-6 for every block.
//! Fast vs reference: every LQ entry within `1e-10 · max(1, |reference|)`. Equilibrium: every
//! acceleration ≤ 1e-9 in absolute value.

use nalgebra::{DVector, SMatrix, SVector, Vector3};
use num_dual::Dual64;
use ocs_core::{check_derivatives, EvalPoint, LqPoint, Mode, SwitchedSystem};
use ocs_models::legged::hyq::{PlannedStep, StepPlan};
use ocs_models::legged::{
    composite_inertia_rate, euler, ContactFlags, Gait, GaitPhase, GaitSchedule, Hyq, HyqSettings,
    HyqWeights, Leg, SwingProfile, HYQ_INEQUALITY_CAPACITY,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const FD_TOL: f64 = 1e-6;
const AGREE_TOL: f64 = 1e-10;

fn all_modes() -> Vec<Mode> {
    (0..16).map(Mode).collect()
}

/// Random points near standing: every state and input perturbed, times over two trot cycles.
fn random_points(hyq: &Hyq, modes: &[Mode], per_mode: usize, seed: u64) -> Vec<EvalPoint<24, 24>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x0 = hyq.standing_state();
    let mut pts = Vec::new();
    for &mode in modes {
        let u0 = hyq.gravity_compensating_input(mode);
        for _ in 0..per_mode {
            let mut x = x0;
            let mut u = u0;
            for i in 0..24 {
                let s = match i {
                    0..3 => 0.3,
                    3..6 => 0.1,
                    6..12 => 1.0,
                    _ => 0.3,
                };
                x[i] += rng.random_range(-s..s);
                u[i] += if i < 12 {
                    rng.random_range(-80.0..80.0)
                } else {
                    rng.random_range(-2.0..2.0)
                };
            }
            pts.push(EvalPoint {
                mode,
                t: rng.random_range(0.0..1.6),
                x,
                u,
            });
        }
    }
    pts
}

fn assert_blocks(name: &str, sys: &impl SwitchedSystem<24, 24>, pts: &[EvalPoint<24, 24>]) {
    let rep = check_derivatives(sys, pts).expect("model evaluates");
    println!("{name}: {rep}");
    for (block, e) in rep.blocks() {
        assert!(
            e <= FD_TOL,
            "{name}: block {block} worst error {e:e}\n{rep}"
        );
    }
}

#[test]
fn fast_model_derivatives_match_finite_differences_in_every_mode() {
    let hyq = Hyq::default();
    let pts = random_points(&hyq, &all_modes(), 20, 11);
    assert_blocks("Hyq", &hyq, &pts);
}

#[test]
fn reference_model_derivatives_match_finite_differences_in_every_mode() {
    let hyq = Hyq::default();
    let pts = random_points(&hyq, &all_modes(), 20, 12);
    assert_blocks("HyqReference", &hyq.reference(), &pts);
}

/// Worst `|a − b| / max(1, |b|)` over the active part of two LQ points.
fn lq_difference(a: &LqPoint<24, 24>, b: &LqPoint<24, 24>) -> Vec<(&'static str, f64)> {
    fn worst<const R: usize, const C: usize>(
        a: &SMatrix<f64, R, C>,
        b: &SMatrix<f64, R, C>,
        rows: usize,
    ) -> f64 {
        let mut w: f64 = 0.0;
        for i in 0..rows {
            for j in 0..C {
                w = w.max((a[(i, j)] - b[(i, j)]).abs() / b[(i, j)].abs().max(1.0));
            }
        }
        w
    }
    let n1 = b.state_input_eq.count;
    let n3 = b.ineq.count;
    let dyn_rows = |x: &nalgebra::DMatrix<f64>, y: &nalgebra::DMatrix<f64>| {
        let mut w: f64 = 0.0;
        for i in 0..n3 {
            for j in 0..x.ncols() {
                w = w.max((x[(i, j)] - y[(i, j)]).abs() / y[(i, j)].abs().max(1.0));
            }
        }
        w
    };
    let vals = DVector::from_iterator(n3, (0..n3).map(|i| a.ineq.value[i] - b.ineq.value[i]));
    vec![
        ("f", worst(&a.flow.value, &b.flow.value, 24)),
        ("A", worst(&a.flow.a, &b.flow.a, 24)),
        ("B", worst(&a.flow.b, &b.flow.b, 24)),
        ("e", worst(&a.state_input_eq.e, &b.state_input_eq.e, n1)),
        ("C", worst(&a.state_input_eq.c, &b.state_input_eq.c, n1)),
        ("D", worst(&a.state_input_eq.d, &b.state_input_eq.d, n1)),
        ("h", vals.amax()),
        ("h_x", dyn_rows(&a.ineq.dx, &b.ineq.dx)),
        ("h_u", dyn_rows(&a.ineq.du, &b.ineq.du)),
        (
            "L",
            (a.cost.value - b.cost.value).abs() / b.cost.value.abs().max(1.0),
        ),
        ("L_x", worst(&a.cost.dx, &b.cost.dx, 24)),
        ("L_u", worst(&a.cost.du, &b.cost.du, 24)),
        ("L_xx", worst(&a.cost.dxx, &b.cost.dxx, 24)),
        ("L_uu", worst(&a.cost.duu, &b.cost.duu, 24)),
        ("L_xu", worst(&a.cost.dxu, &b.cost.dxu, 24)),
    ]
}

/// HyQ with swing-foot tracking and the stance load ramp ([`HyqSettings::walking`]), trotting
/// from standing (stance until 0.4 s), with a planned step for every swing before 2 s.
fn walking_model() -> Hyq {
    let gait = GaitSchedule::periodic(Gait::stance(), 0.0)
        .and_then(|s| s.then(0.4, Gait::trot()))
        .unwrap();
    let mut hyq = Hyq::with_settings(HyqSettings::walking())
        .unwrap()
        .with_gait_schedule(gait.clone());
    let mut plan = StepPlan::default();
    for leg in Leg::ALL {
        let mut t = 0.0;
        while t < 2.0 {
            match gait.swing_interval(leg, t) {
                Some((lo, td)) if td.is_finite() => {
                    let k = plan.legs[leg.index()].len() as f64;
                    plan.legs[leg.index()].push(PlannedStep {
                        lift_off: lo,
                        touch_down: td,
                        step: [0.05 + 0.01 * k, -0.03 + 0.02 * leg.index() as f64],
                    });
                    t = td + 1e-3;
                }
                _ => t += 0.05,
            }
        }
    }
    assert!(plan.legs.iter().all(|l| l.len() >= 2), "{plan:?}");
    hyq.set_step_plan(plan);
    hyq
}

#[test]
fn both_models_implement_swing_tracking_and_the_load_ramp() {
    let hyq = walking_model();
    let pts = random_points(&hyq, &all_modes(), 6, 14);
    assert_blocks("Hyq walking", &hyq, &pts);
    assert_blocks("HyqReference walking", &hyq.reference(), &pts);
    let reference = hyq.reference();
    let (mut fast, mut slow) = (hyq.create_lq_point(), reference.create_lq_point());
    let mut worst: f64 = 0.0;
    let mut tracked_rows = 0;
    for p in &pts {
        hyq.lq_model(p.mode, p.t, &p.x, &p.u, &mut fast).unwrap();
        reference
            .lq_model(p.mode, p.t, &p.x, &p.u, &mut slow)
            .unwrap();
        assert_eq!(fast.state_input_eq.count, slow.state_input_eq.count);
        let swing = 4 - ContactFlags::from_mode(p.mode).stance_count();
        assert_eq!(
            fast.state_input_eq.count,
            12 + 3 * swing,
            "mode {:?}",
            p.mode
        );
        tracked_rows += 2 * swing;
        for (block, e) in lq_difference(&fast, &slow) {
            assert!(e <= AGREE_TOL, "block {block}: {e:e}");
            worst = worst.max(e);
        }
    }
    println!(
        "walking: fast vs reference over {} points: {worst:e}",
        pts.len()
    );
    assert!(tracked_rows > 0);
    // The ramp (in both costs, compared above): 0.1 s before the first lift-off u_d has moved
    // part of the lifting RF's load onto the staying LF, not all of it.
    let ud = hyq.desired_input(Mode(0b1111), 0.3);
    let weight = hyq.mass() * 9.81;
    let (lf, rf) = (ud[2], ud[5]);
    assert!(lf > 0.3 * weight && lf < 0.49 * weight, "LF {lf} N");
    assert!(rf > 0.01 * weight && rf < 0.2 * weight, "RF {rf} N");
}

#[test]
fn fast_model_agrees_with_the_reference_in_every_mode() {
    let mut hyq = Hyq::default();
    // A goal away from the standing state, so that every cost gradient entry is exercised.
    let mut goal = hyq.standing_state();
    goal[3] += 0.2;
    goal[8] = 0.3;
    hyq.set_goal(goal);
    let reference = hyq.reference();
    let pts = random_points(&hyq, &all_modes(), 20, 13);
    let mut fast = hyq.create_lq_point();
    let mut slow = reference.create_lq_point();
    let mut worst = std::collections::BTreeMap::<&str, f64>::new();
    for p in &pts {
        hyq.lq_model(p.mode, p.t, &p.x, &p.u, &mut fast).unwrap();
        reference
            .lq_model(p.mode, p.t, &p.x, &p.u, &mut slow)
            .unwrap();
        assert_eq!(fast.state_input_eq.count, slow.state_input_eq.count);
        assert_eq!(fast.ineq.count, slow.ineq.count);
        for (block, e) in lq_difference(&fast, &slow) {
            let w = worst.entry(block).or_insert(0.0);
            *w = w.max(e);
        }
        // Terminal cost too.
        let (mut tf, mut ts) = (Default::default(), Default::default());
        hyq.terminal_cost_quadratic(p.mode, p.t, &p.x, &mut tf);
        reference.terminal_cost_quadratic(p.mode, p.t, &p.x, &mut ts);
        let tf: ocs_core::TerminalQuadratic<24> = tf;
        let ts: ocs_core::TerminalQuadratic<24> = ts;
        let e = (tf.dxx - ts.dxx)
            .amax()
            .max((tf.dx - ts.dx).amax() / ts.dx.amax().max(1.0));
        let w = worst.entry("Phi").or_insert(0.0);
        *w = w.max(e);
    }
    println!("fast vs reference over {} points: {worst:?}", pts.len());
    for (block, e) in worst {
        assert!(e <= AGREE_TOL, "block {block}: {e:e}");
    }
}

#[test]
fn inertia_rate_is_the_time_derivative_of_the_composite_inertia() {
    let hyq = Hyq::default();
    let kin = hyq.kinematics();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..20 {
        let q = SVector::<f64, 12>::from_fn(|i, _| {
            hyq.standing_state()[12 + i] + rng.random_range(-0.4..0.4)
        });
        let qd = SVector::<f64, 12>::from_fn(|_, _| rng.random_range(-2.0..2.0));
        // I(q + ε q̇) with a dual ε: its derivative part is dI/dt along q̇, exactly.
        let qe = SVector::<Dual64, 12>::from_fn(|i, _| Dual64::new(q[i], qd[i]));
        let exact = kin.terms(&qe).inertia.map(|d| d.eps);
        let rate = composite_inertia_rate(kin, &q, &qd);
        assert!((rate - exact).amax() < 1e-12, "{}", (rate - exact).amax());
    }
}

/// World-frame angular momentum about the CoM `h_W = R I_c ω` and the CoM position.
fn angular_momentum(hyq: &Hyq, x: &SVector<f64, 24>) -> Vector3<f64> {
    let th = x.fixed_rows::<3>(0).into_owned();
    let q = x.fixed_rows::<12>(12).into_owned();
    let i_c = hyq.kinematics().terms::<f64>(&q).inertia;
    euler::rotation_zyx(&th) * i_c * x.fixed_rows::<3>(6)
}

#[test]
fn flow_satisfies_momentum_balance_and_feet_move_as_the_constraints_say() {
    let hyq = Hyq::default();
    let pts = random_points(&hyq, &[Mode(15)], 20, 21);
    let h = 1e-6;
    let (mut worst_h, mut worst_foot) = (0.0f64, 0.0f64);
    for p in &pts {
        let f = hyq.flow(p.mode, p.t, &p.x, &p.u);
        let (xp, xm) = (p.x + f * h, p.x - f * h);
        // ḣ_W = Σ (R r_i) × λ_i: the feet relative to the CoM, world frame.
        let dh = (angular_momentum(&hyq, &xp) - angular_momentum(&hyq, &xm)) / (2.0 * h);
        let com = p.x.fixed_rows::<3>(3).into_owned();
        let feet = hyq.feet_positions(&p.x);
        let mut moment = Vector3::zeros();
        let mut force = Vector3::zeros();
        for (i, foot) in feet.iter().enumerate() {
            let l = p.u.fixed_rows::<3>(3 * i).into_owned();
            moment += (foot - com).cross(&l);
            force += l;
        }
        let e = (dh - moment).amax() / moment.amax().max(1.0);
        worst_h = worst_h.max(e);
        assert!(e < 1e-8, "{dh} vs {moment}");
        // M v̇ = M g + Σ λ.
        let vdot = f.fixed_rows::<3>(9).into_owned();
        let g = Vector3::new(0.0, 0.0, -9.81);
        assert!(((vdot - g) * hyq.mass() - force).amax() < 1e-9);
        // The foot velocities are the time derivatives of the world foot positions.
        let (fp, fm) = (hyq.feet_positions(&xp), hyq.feet_positions(&xm));
        let vel = hyq.feet_velocities(&p.x, &p.u);
        for i in 0..4 {
            let fd = (fp[i] - fm[i]) / (2.0 * h);
            let e = (fd - vel[i]).amax();
            worst_foot = worst_foot.max(e);
            assert!(e < 1e-8, "foot {i}: {fd} vs {}", vel[i]);
        }
    }
    println!("momentum balance: worst relative error {worst_h:.1e}; foot velocities: {worst_foot:.1e} m/s");
}

#[test]
fn standing_with_balancing_forces_is_an_equilibrium() {
    let hyq = Hyq::default();
    let x = hyq.standing_state();
    let com = x.fixed_rows::<3>(3).into_owned();
    let feet = hyq.feet_positions(&x);
    for f in &feet {
        assert!(f[2].abs() < 1e-3, "foot not on the ground: {f}");
    }
    // Forces balancing gravity and the moment about the CoM: the least-norm solution of
    // Σ λ_i = M g e_z, Σ (p_f,i − p) × λ_i = 0.
    let mut a = SMatrix::<f64, 6, 12>::zeros();
    for (i, foot) in feet.iter().enumerate() {
        let r = foot - com;
        let rx = nalgebra::Matrix3::new(0.0, -r[2], r[1], r[2], 0.0, -r[0], -r[1], r[0], 0.0);
        a.fixed_view_mut::<3, 3>(0, 3 * i)
            .copy_from(&nalgebra::Matrix3::identity());
        a.fixed_view_mut::<3, 3>(3, 3 * i).copy_from(&rx);
    }
    let mut rhs = SVector::<f64, 6>::zeros();
    rhs[2] = hyq.mass() * 9.81;
    let lambda = a.transpose() * (a * a.transpose()).cholesky().unwrap().solve(&rhs);
    let mut u = SVector::<f64, 24>::zeros();
    u.fixed_rows_mut::<12>(0).copy_from(&lambda);
    let stance = Mode(15);
    for (name, f) in [
        ("Hyq", hyq.flow(stance, 0.0, &x, &u)),
        ("HyqReference", hyq.reference().flow(stance, 0.0, &x, &u)),
    ] {
        println!(
            "{name}: largest rate at the standing equilibrium {:.1e}",
            f.amax()
        );
        assert!(f.amax() < 1e-9, "{name}: flow at equilibrium {f}");
    }
    let mut g = SVector::<f64, 24>::zeros();
    let n = hyq
        .state_input_equality(stance, 0.0, &x, &u, &mut g)
        .unwrap();
    assert_eq!(n, 12);
    assert!(g.rows(0, n).amax() < 1e-12);
    let mut h = DVector::zeros(HYQ_INEQUALITY_CAPACITY);
    let n = hyq.inequality(stance, 0.0, &x, &u, &mut h).unwrap();
    assert!(h.rows(0, n).min() > 0.0, "inequalities {}", h.rows(0, n));
    // Every foot carries weight, well inside the friction cone.
    for i in 0..4 {
        assert!(lambda[3 * i + 2] > 100.0);
    }
}

#[test]
fn constraint_counts_per_mode() {
    let hyq = Hyq::default();
    let x = hyq.standing_state();
    let mut g = SVector::<f64, 24>::zeros();
    let mut h = DVector::zeros(HYQ_INEQUALITY_CAPACITY);
    for mode in all_modes() {
        let stance = ContactFlags::from_mode(mode).stance_count();
        let swing = 4 - stance;
        let u = hyq.gravity_compensating_input(mode);
        let n1 = hyq.state_input_equality(mode, 0.1, &x, &u, &mut g).unwrap();
        assert_eq!(n1, 12 + swing, "{mode:?}");
        let n3 = hyq.inequality(mode, 0.1, &x, &u, &mut h).unwrap();
        // Unilateral + friction cone per stance foot, 24 position and 24 velocity limits.
        assert_eq!(n3, 2 * stance + 48, "{mode:?}");
    }
    // A trot phase: 14 equalities, as the paper states (12 + number of swing legs).
    assert_eq!(
        hyq.state_input_equality(
            Mode(9),
            0.1,
            &x,
            &hyq.gravity_compensating_input(Mode(9)),
            &mut g
        )
        .unwrap(),
        14
    );
    // Without the joint limits only the contact inequalities remain.
    let bare = Hyq::with_settings(HyqSettings {
        joint_position_limits: false,
        joint_velocity_limits: false,
        ..HyqSettings::default()
    })
    .unwrap();
    assert_eq!(
        bare.inequality(
            Mode(9),
            0.0,
            &x,
            &hyq.gravity_compensating_input(Mode(9)),
            &mut h
        )
        .unwrap(),
        4
    );
}

#[test]
fn gravity_compensating_input_shares_the_weight() {
    let hyq = Hyq::default();
    let w = hyq.mass() * 9.81;
    for mode in all_modes() {
        let u = hyq.gravity_compensating_input(mode);
        let flags = ContactFlags::from_mode(mode);
        let n = flags.stance_count();
        let total: f64 = (0..4).map(|i| u[3 * i + 2]).sum();
        assert!((total - if n > 0 { w } else { 0.0 }).abs() < 1e-9);
        for leg in Leg::ALL {
            let fz = u[3 * leg.index() + 2];
            if flags.in_contact(leg) {
                assert!((fz - w / n as f64).abs() < 1e-9);
            } else {
                assert_eq!(fz, 0.0);
            }
        }
        assert!(u.rows(12, 12).iter().all(|&v| v == 0.0));
    }
}

#[test]
fn swing_profile_boundary_values_and_apex() {
    let p = SwingProfile::new(0.12);
    let (lo, td) = (0.4, 0.8);
    assert_eq!(p.velocity(lo, td, lo), 0.0);
    assert_eq!(p.velocity(lo, td, td), 0.0);
    assert_eq!(p.height(lo, td, lo), 0.0);
    assert_eq!(p.height(lo, td, td), 0.0);
    assert!((p.height(lo, td, 0.6) - 0.12).abs() < 1e-15);
    assert!(p.velocity(lo, td, 0.6).abs() < 1e-15);
    // The apex is the maximum, rising before it and falling after.
    for k in 1..100 {
        let t = lo + (td - lo) * k as f64 / 100.0;
        assert!(p.height(lo, td, t) <= 0.12 + 1e-15);
        assert_eq!(p.velocity(lo, td, t) > 0.0, t < 0.6 - 1e-12, "t = {t}");
    }
    // The velocity integrates to the height (trapezoid rule, 10⁴ steps).
    let steps = 10_000;
    let dt = (td - lo) / steps as f64;
    let mut z = 0.0;
    for k in 0..steps {
        let t = lo + k as f64 * dt;
        z += 0.5 * (p.velocity(lo, td, t) + p.velocity(lo, td, t + dt)) * dt;
        if k + 1 == steps / 2 {
            assert!((z - 0.12).abs() < 1e-8);
        }
    }
    assert!(z.abs() < 1e-12);
    // Outside the swing, and for an unbounded swing, no motion.
    assert_eq!(p.velocity(lo, td, 0.3), 0.0);
    assert_eq!(p.velocity(lo, f64::INFINITY, 0.5), 0.0);
}

#[test]
fn swing_constraint_follows_the_gait_schedule() {
    let hyq = Hyq::default(); // trot from t = 0: LF-RH stance on [0, 0.4), RF-LH on [0.4, 0.8)
    let apex = hyq.settings().swing_height;
    let mode = Mode(9);
    // RF and LH swing on [0, 0.4): zero normal velocity at both ends, rising in the first half.
    for leg in [Leg::Rf, Leg::Lh] {
        assert_eq!(
            hyq.gait_schedule().swing_interval(leg, 0.1),
            Some((0.0, 0.4))
        );
        assert_eq!(hyq.swing_velocity(leg, 0.0), 0.0);
        assert!(hyq.swing_velocity(leg, 0.1) > 0.0);
        assert!(hyq.swing_velocity(leg, 0.3) < 0.0);
        // At the touch-down time the schedule is already in the next phase; the swing
        // that just ended is still found (velocity 0).
        assert_eq!(
            hyq.gait_schedule().swing_interval(leg, 0.4),
            Some((0.0, 0.4))
        );
        assert_eq!(hyq.swing_velocity(leg, 0.4), 0.0);
    }
    assert_eq!(hyq.gait_schedule().swing_interval(Leg::Lf, 0.1), None);
    // The equality residual of a swing foot at rest is −c(t).
    let x = hyq.standing_state();
    let u = hyq.gravity_compensating_input(mode);
    let mut g = SVector::<f64, 24>::zeros();
    hyq.state_input_equality(mode, 0.1, &x, &u, &mut g).unwrap();
    // Rows: LF (3), RF normal + force (4), LH normal + force (4), RH (3).
    let c = hyq.swing_velocity(Leg::Rf, 0.1);
    assert!((g[3] + c).abs() < 1e-12 && (g[7] + c).abs() < 1e-12);
    assert!(c > 0.0 && c < 32.0 * apex / 0.4);
}

#[test]
fn gait_expansion_across_window_boundaries() {
    let trot = GaitSchedule::periodic(Gait::trot(), 0.0).unwrap();
    let close = |a: &[f64], b: &[f64]| {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12)
    };
    // A window starting inside a phase: the first mode is the one active at t0.
    let s = trot.mode_schedule(0.1, 1.3).unwrap();
    assert_eq!(s.modes(), &[Mode(9), Mode(6), Mode(9), Mode(6)]);
    assert!(
        close(s.event_times(), &[0.4, 0.8, 1.2]),
        "{:?}",
        s.event_times()
    );
    // Boundaries exactly at the window ends are not switches inside it.
    let s = trot.mode_schedule(0.4, 1.2).unwrap();
    assert_eq!(s.modes(), &[Mode(6), Mode(9)]);
    assert!(close(s.event_times(), &[0.8]));
    // Before the start time the gait extends periodically.
    let s = trot.mode_schedule(-0.5, 0.1).unwrap();
    assert_eq!(s.modes(), &[Mode(9), Mode(6), Mode(9)]);
    assert!(
        close(s.event_times(), &[-0.4, 0.0]),
        "{:?}",
        s.event_times()
    );
    // A phase offset is a start time: the trot started 0.1 s into its second phase.
    let shifted = GaitSchedule::periodic(Gait::trot(), -0.5).unwrap();
    let s = shifted.mode_schedule(0.0, 1.0).unwrap();
    assert_eq!(s.modes(), &[Mode(6), Mode(9), Mode(6)]);
    assert!(close(s.event_times(), &[0.3, 0.7]), "{:?}", s.event_times());
    assert_eq!(
        GaitSchedule::periodic_at_phase(Gait::trot(), 0.0, 0.625).unwrap(),
        shifted
    );
    // A window from and to computed switching times (0.2 + 0.4 ≠ 0.6 in floating point)
    // has no sliver intervals at its ends.
    let late = GaitSchedule::periodic(Gait::trot(), 0.2).unwrap();
    let s = late.mode_schedule(0.6, 1.4).unwrap();
    assert_eq!(s.modes(), &[Mode(6), Mode(9)]);
    assert!(close(s.event_times(), &[1.0]), "{:?}", s.event_times());
    assert!((late.phase_end_after(0.6, 2) - 1.4).abs() < 1e-12);
    // Stance: one mode, no switches.
    let stance = GaitSchedule::periodic(Gait::stance(), 0.0).unwrap();
    let s = stance.mode_schedule(0.0, 3.0).unwrap();
    assert_eq!(s.modes(), &[Mode(15)]);
    assert!(s.event_times().is_empty());
    // Stance, then a standing trot from t = 1.0 cut short by a stance at 1.45: equal
    // neighbouring phases merge, the cut phase ends at the new segment.
    let mixed = GaitSchedule::periodic(Gait::stance(), 0.0)
        .unwrap()
        .then(1.0, Gait::standing_trot())
        .unwrap()
        .then(1.45, Gait::stance())
        .unwrap();
    let s = mixed.mode_schedule(0.5, 2.0).unwrap();
    assert_eq!(s.modes(), &[Mode(15), Mode(9), Mode(15), Mode(6), Mode(15)]);
    let ev = s.event_times();
    let expect = [1.0, 1.25, 1.3, 1.45];
    assert_eq!(ev.len(), 4);
    for (a, b) in ev.iter().zip(expect) {
        assert!((a - b).abs() < 1e-12, "{ev:?}");
    }
    // The solver's view matches the schedule's at every time.
    for k in 0..150 {
        let t = 0.5 + 0.01 * k as f64 + 0.003;
        assert_eq!(s.mode_at(t), mixed.mode_at(t), "t = {t}");
    }
    // Swing intervals across segments: RF lifts off where the trot segment begins, LF swings
    // on [1.3, 1.45), cut by the stance segment.
    let (lo, td) = mixed.swing_interval(Leg::Rf, 1.1).unwrap();
    assert!((lo - 1.0).abs() < 1e-12 && (td - 1.25).abs() < 1e-12);
    let (lo, td) = mixed.swing_interval(Leg::Lf, 1.35).unwrap();
    assert!((lo - 1.3).abs() < 1e-12 && (td - 1.45).abs() < 1e-12);
    assert_eq!(mixed.swing_interval(Leg::Rf, 1.35), None);
    // A schedule evaluated at the end of one window and the start of the next agrees.
    let a = trot.mode_schedule(0.0, 0.9).unwrap();
    let b = trot.mode_schedule(0.9, 2.0).unwrap();
    assert_eq!(a.mode_at(0.85), b.mode_at(0.9));
    // MPC horizon ends: n phases ahead.
    assert!((trot.phase_end_after(0.1, 1) - 0.4).abs() < 1e-15);
    assert!((trot.phase_end_after(0.1, 3) - 1.2).abs() < 1e-12);
    assert_eq!(trot.phase_end_after(0.1, 0), 0.1);
}

#[test]
fn swing_interval_spans_phases_with_the_same_leg_in_the_air() {
    // LH swings through two phases in a row (a flying-trot-like gait).
    let g = Gait::new(vec![
        GaitPhase::new(&[Leg::Lf, Leg::Rf, Leg::Rh], 0.2),
        GaitPhase::new(&[Leg::Lf, Leg::Rf], 0.1),
        GaitPhase::new(&[Leg::Lf, Leg::Rf, Leg::Lh, Leg::Rh], 0.3),
    ])
    .unwrap();
    let s = GaitSchedule::periodic(g, 0.0).unwrap();
    assert_eq!(
        s.swing_interval(Leg::Lh, 0.25),
        Some((0.0, 0.30000000000000004))
    );
    let (lo, td) = s.swing_interval(Leg::Lh, 0.65).unwrap();
    assert!((lo - 0.6).abs() < 1e-12 && (td - 0.9).abs() < 1e-12);
    // A leg that never touches down.
    let fly = GaitSchedule::periodic(
        Gait::new(vec![GaitPhase::new(&[Leg::Lf], 0.3)]).unwrap(),
        0.0,
    )
    .unwrap();
    assert_eq!(
        fly.swing_interval(Leg::Rh, 0.1),
        Some((f64::NEG_INFINITY, f64::INFINITY))
    );
}

#[test]
fn trot_problem_has_the_paper_structure() {
    let hyq = Hyq::default();
    let problem = hyq.trot_problem(4, 0.2).unwrap();
    assert!((problem.final_time() - 1.8).abs() < 1e-12);
    assert_eq!(
        problem.schedule().modes(),
        &[Mode(9), Mode(6), Mode(9), Mode(6)]
    );
    let ev = problem.schedule().event_times();
    for (k, t) in ev.iter().enumerate() {
        assert!((t - (0.6 + 0.4 * k as f64)).abs() < 1e-12);
    }
    // The model inside the problem carries the same gait (swing profiles match the modes).
    let sys = &problem.system;
    assert!(sys.swing_velocity(Leg::Rf, 0.3) > 0.0);
    assert_eq!(sys.swing_velocity(Leg::Lf, 0.3), 0.0);
    assert!(sys.swing_velocity(Leg::Lf, 0.7) > 0.0);
    // The MPC replaces the gait in place.
    let mut problem = problem;
    problem
        .system
        .set_gait_schedule(GaitSchedule::periodic(Gait::stance(), 0.0).unwrap());
    assert_eq!(problem.system.swing_velocity(Leg::Lf, 0.7), 0.0);
}

#[test]
fn shipped_gait_files_are_the_constructors_and_round_trip() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/data/hyq/gaits");
    for (name, gait) in [
        ("stance", Gait::stance()),
        ("trot", Gait::trot()),
        ("standing_trot", Gait::standing_trot()),
        ("pace", Gait::pace()),
        ("bound", Gait::bound()),
        ("static_walk", Gait::static_walk()),
    ] {
        let file = Gait::from_toml_file(format!("{dir}/{name}.toml")).unwrap();
        assert_eq!(file, gait, "{name}");
        assert_eq!(Gait::from_toml_str(&gait.to_toml_string()).unwrap(), gait);
    }
    let sched = GaitSchedule::periodic(Gait::stance(), 0.0)
        .unwrap()
        .then(1.0, Gait::trot())
        .unwrap();
    assert_eq!(
        GaitSchedule::from_toml_str(&sched.to_toml_string()).unwrap(),
        sched
    );
    // Bad gaits are rejected with a reason.
    for bad in [
        "phases = []",
        "[[phases]]\ncontacts = [\"lf\"]\nduration = 0.0",
        "[[phases]]\ncontacts = [\"lf\", \"lf\"]\nduration = 0.1",
        "[[phases]]\ncontacts = [\"xx\"]\nduration = 0.1",
        "[[phases]]\ncontacts = [\"lf\"]\nduration = 0.1\nspeed = 2",
    ] {
        assert!(Gait::from_toml_str(bad).is_err(), "{bad}");
    }
}

#[test]
fn weights_and_settings_round_trip_through_toml() {
    let file = concat!(env!("CARGO_MANIFEST_DIR"), "/data/hyq/task.toml");
    let settings = HyqSettings::from_toml_file(file).unwrap();
    assert_eq!(settings, HyqSettings::default());
    // The file lists every field (so that it documents them all).
    let listed: toml::Table = toml::from_str(&std::fs::read_to_string(file).unwrap()).unwrap();
    let all: toml::Table = toml::from_str(&settings.to_toml_string()).unwrap();
    for key in all.keys() {
        assert!(listed.contains_key(key), "task.toml does not list `{key}`");
    }
    assert_eq!(
        HyqSettings::from_toml_str(&settings.to_toml_string()).unwrap(),
        settings
    );
    let w = HyqWeights::default();
    let text = toml::to_string(&w).unwrap();
    assert_eq!(toml::from_str::<HyqWeights>(&text).unwrap(), w);
    // The documented diagonals.
    let q = w.state.diagonal();
    let mut expect_q = [0.0; 24];
    expect_q[..3].copy_from_slice(&[1000.0; 3]);
    expect_q[5] = 1000.0;
    expect_q[6..9].copy_from_slice(&[100.0; 3]);
    expect_q[12..].copy_from_slice(&[100.0; 12]);
    assert_eq!(q.as_slice(), &expect_q);
    let r = w.input.diagonal();
    for leg in 0..4 {
        for i in 0..3 {
            assert!((r[3 * leg + i] - 1e-3).abs() < 1e-18);
        }
        assert!((r[12 + 3 * leg] - 1.5).abs() < 1e-12);
        assert!((r[13 + 3 * leg] - 1.0).abs() < 1e-12);
        assert!((r[14 + 3 * leg] - 1.0).abs() < 1e-12);
    }
    let qf = w.final_state.diagonal();
    assert!(qf.rows(0, 6).iter().all(|&v| v == 1000.0));
    assert!(qf.rows(6, 6).iter().all(|&v| v == 100.0));
    assert!(qf.rows(12, 12).iter().all(|&v| v == 10.0));
    // A file naming only what it changes.
    let s = HyqSettings::from_toml_str("friction_coefficient = 0.5\n[weights.input]\nscale = 1e-2\ncontact_force = [1.0, 1.0, 2.0]\njoint_velocity = [1.0, 1.0, 1.0]\n").unwrap();
    assert_eq!(s.friction_coefficient, 0.5);
    assert_eq!(s.weights.state, HyqWeights::default().state);
    assert_eq!(s.weights.input.contact_force[2], 2.0);
    // Incomplete tables, unknown keys and bad values are errors.
    assert!(HyqSettings::from_toml_str("[weights.input]\nscale = 1.0\n").is_err());
    assert!(HyqSettings::from_toml_str("friction = 0.5\n").is_err());
    assert!(HyqSettings::from_toml_str("friction_coefficient = -1.0\n").is_err());
    assert!(HyqSettings::from_toml_str("[weights.input]\nscale = 1.0\ncontact_force = [0.0, 1.0, 1.0]\njoint_velocity = [1.0, 1.0, 1.0]\n").is_err());
}

/// `max |a − b|` over `max(|b|, 1)` entrywise.
fn rel_error<const R: usize, const C: usize>(
    a: &nalgebra::SMatrix<f64, R, C>,
    b: &nalgebra::SMatrix<f64, R, C>,
) -> f64 {
    a.iter()
        .zip(b.iter())
        .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
        .fold(0.0, f64::max)
}

/// The solver's projection of HyQ's LQ points takes the sparse path (diagonal `R`, `D` in
/// blocks); it must give the dense path's numbers to rounding (1e-9 relative to each entry or
/// absolute below 1), in every mode, for the default and the walking model, also with
/// inequality rows pinned as equalities as the solver does for projected inputs, and fail
/// where the dense path fails.
#[test]
fn the_sparse_projection_equals_the_dense_one_on_hyq_points() {
    use ocs_core::slq::riccati::ProjectedLq;
    for (name, hyq) in [("default", Hyq::default()), ("walking", walking_model())] {
        let mut lq = hyq.create_lq_point();
        let (mut fast, mut dense) = (ProjectedLq::default(), ProjectedLq::default());
        for (k, p) in random_points(&hyq, &all_modes(), 6, 10).iter().enumerate() {
            hyq.lq_model(p.mode, p.t, &p.x, &p.u, &mut lq).unwrap();
            for pin in [0, 1, 3] {
                let mut l = lq.clone();
                let eq = &mut l.state_input_eq;
                for i in 0..pin.min(l.ineq.count) {
                    if eq.count == 24 {
                        break;
                    }
                    let row = eq.count;
                    for j in 0..24 {
                        eq.c[(row, j)] = l.ineq.dx[(i, j)];
                        eq.d[(row, j)] = l.ineq.du[(i, j)];
                    }
                    eq.e[row] = l.ineq.value[i];
                    eq.count += 1;
                }
                let (a, b) = (fast.project(&l, 2.0), dense.project_dense(&l, 2.0));
                assert_eq!(a, b, "{name} point {k} ({:?}), {pin} pinned", p.mode);
                if a.is_ok() {
                    let what = format!("{name} point {k} ({:?}), {pin} pinned", p.mode);
                    let err = [
                        rel_error(&fast.a, &dense.a),
                        rel_error(&fast.q, &dense.q),
                        rel_error(&fast.qv, &dense.qv),
                        rel_error(&fast.w, &dense.w),
                        rel_error(&fast.c, &dense.c),
                        rel_error(&fast.e, &dense.e),
                        rel_error(&fast.cre, &dense.cre),
                        (fast.ere - dense.ere).abs() / dense.ere.abs().max(1.0),
                    ];
                    assert!(err.iter().all(|&e| e < 1e-9), "{what}: {err:?}");
                    assert_eq!(
                        (fast.b, fast.pt, fast.r),
                        (dense.b, dense.pt, dense.r),
                        "{what}"
                    );
                }
            }
        }
    }
}

/// The fused rollout evaluation is the three functions it replaces, bit for bit.
#[test]
fn rollout_terms_are_flow_cost_and_contact_equalities() {
    for hyq in [
        Hyq::default(),
        Hyq::with_settings(HyqSettings::walking()).unwrap(),
    ] {
        for p in random_points(&hyq, &all_modes(), 4, 17) {
            let mut g1 = SVector::<f64, 24>::from_element(f64::NAN);
            let (f, l, n) = hyq.rollout_terms(p.mode, p.t, &p.x, &p.u, &mut g1).unwrap();
            let mut g1_ref = SVector::<f64, 24>::zeros();
            let n_ref = hyq
                .state_input_equality(p.mode, p.t, &p.x, &p.u, &mut g1_ref)
                .unwrap();
            assert_eq!(f, hyq.flow(p.mode, p.t, &p.x, &p.u), "{:?}", p.mode);
            assert_eq!(l, hyq.running_cost(p.mode, p.t, &p.x, &p.u));
            assert_eq!(n, n_ref);
            assert!(n > 0, "every HyQ mode has contact or swing equalities");
            assert_eq!(g1.rows(0, n), g1_ref.rows(0, n));
        }
    }
}
