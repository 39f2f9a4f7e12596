//! Bad input never panics, hangs or lies (issue 12): property tests over the public API.
//!
//! Every case runs in its own thread under `catch_unwind` with a time bound
//! ([`guarded`]), and asserts: no panic, no hang, no non-finite `Ok`, and for solves that
//! succeed the answer's invariants (cost, trajectory, policy and constraint ISEs finite; the
//! policy replays to the reported cost; with the projection method the inputs meet the
//! inequalities, [`check_consistency`]).
//!
//! Classes (weights of the total case count): schedules (TOML and `new`), solver settings
//! (TOML), gaits and gait schedules (TOML, queries far out), URDF text mutations of HyQ,
//! policies (JSON), cartpole and switched-linear solves from random finite and non-finite
//! states with random settings, warm starts with mismatched policies, and FastSLQ partition
//! times that snap onto switches.
//!
//! The case count: `OCS_PROPTEST_CASES` sets the total over all classes (default 2 000: 2 080
//! cases, 2 s in release on 2 cores). The full run of issue 12 (12 480 cases, about 12 s) is
//!
//! ```text
//! OCS_PROPTEST_CASES=12000 cargo test --release --test bad_input
//! ```
//!
//! (`PROPTEST_CASES` is ignored: the classes have very different costs, so one total is split
//! by weight.) Failing inputs are shrunk and their seeds kept in
//! `tests/bad_input.proptest-regressions`, which is committed.
//!
//! A solver bug found here and not fixed yet gets an `#[ignore]`d test with the reason (none
//! today); run such tests with `cargo test --release --test bad_input -- --ignored`.

use ocs::models::legged::HYQ_URDF;
use ocs::models::legged::{Gait, GaitSchedule, Leg, LegFrames, QuadrupedKinematics, UrdfRobot};
use ocs::models::{Cartpole, SwitchedLinear};
use ocs::nalgebra::{SMatrix, SVector};
use ocs::{
    BackwardPass, HessianApproximation, InequalityMethod, Mode, ModeSchedule, Policy, Problem, Slq,
    SlqSettings, Solution, SwitchedSystem,
};
use proptest::prelude::*;
use proptest::test_runner::{Config, FileFailurePersistence};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc;
use std::time::Duration;

// ---------------------------------------------------------------------------------------------
// Harness

/// Runs `f` in a new thread under `catch_unwind`; `Err` on a panic (with its message) or when
/// it takes longer than `limit` (the thread is left to finish on its own).
fn guarded<T: Send + 'static>(
    limit: Duration,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, String> {
    let (tx, rx) = mpsc::channel();
    std::thread::Builder::new()
        .stack_size(8 << 20)
        .spawn(move || {
            let r = catch_unwind(AssertUnwindSafe(f)).map_err(|p| {
                p.downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| p.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "non-string panic".into())
            });
            let _ = tx.send(r);
        })
        .map_err(|e| format!("cannot spawn: {e}"))?;
    match rx.recv_timeout(limit) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(msg)) => Err(format!("panicked: {msg}")),
        Err(_) => Err(format!("did not return within {limit:?}")),
    }
}

/// Total cases over all classes.
fn total_cases() -> u32 {
    std::env::var("OCS_PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000)
}

/// A proptest config for a class with `weight` parts per thousand of the total.
fn config(weight: u32) -> Config {
    Config {
        cases: (total_cases() * weight / 1000).max(4),
        failure_persistence: Some(Box::new(FileFailurePersistence::WithSource(
            "proptest-regressions",
        ))),
        // Shrinking a slow solve case can take long; a few steps show the input well enough.
        max_shrink_iters: 64,
        ..Config::default()
    }
}

/// Floats a hostile file or sensor gives: ordinary, tiny, huge, negative, zero, NaN, ±∞.
fn nasty_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -10.0..10.0f64,
        1 => Just(0.0),
        1 => Just(-0.0),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(f64::MAX),
        1 => Just(f64::MIN_POSITIVE),
        1 => Just(1e-300),
        1 => Just(1e300),
        1 => Just(-1e300),
        1 => Just(5e-324),
        1 => -1e12..1e12f64,
    ]
}

/// The float as TOML writes it.
fn toml_f64(v: f64) -> String {
    if v.is_nan() {
        "nan".into()
    } else if v == f64::INFINITY {
        "inf".into()
    } else if v == f64::NEG_INFINITY {
        "-inf".into()
    } else {
        format!("{v:e}")
    }
}

fn all_finite<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> bool {
    m.iter().all(|v| v.is_finite())
}

/// The invariants of a solve that returned `Ok`.
fn check_solution<const NX: usize, const NU: usize>(s: &Solution<NX, NU>) -> Result<(), String> {
    let t = &s.trajectory;
    let finite = s.cost.is_finite()
        && s.merit.is_finite()
        && s.ise_state_input.is_finite()
        && s.ise_state.is_finite()
        && !t.times.is_empty()
        && t.times.iter().all(|v| v.is_finite())
        && t.times.windows(2).all(|w| w[0] <= w[1])
        && t.states.iter().all(all_finite)
        && t.inputs.iter().all(all_finite)
        && s.policy.feedforward().iter().all(all_finite)
        && s.policy.gains().iter().all(all_finite)
        && s.iterations.iter().all(|i| i.cost.is_finite());
    if finite {
        Ok(())
    } else {
        Err(format!(
            "Ok({:?}) with non-finite data: cost {}, merit {}, ISEs {} {}",
            s.status, s.cost, s.merit, s.ise_state_input, s.ise_state
        ))
    }
}

/// A successful solve's answer is what it says: replaying its policy gives its cost (to 1e-6
/// relative), and with the projection method its inputs meet the inequalities (to 1e-6; the
/// models here have inequalities affine in `u`, which one projection pass meets exactly).
fn check_consistency<Sys, const NX: usize, const NU: usize>(
    problem: &Problem<Sys>,
    settings: &SlqSettings,
    x0: &SVector<f64, NX>,
    s: &Solution<NX, NU>,
) -> Result<(), String>
where
    Sys: SwitchedSystem<NX, NU>,
{
    let replay = ocs::replay(problem, settings, None, 0.0, x0, &s.policy)
        .map_err(|e| format!("Ok({:?}) whose policy does not replay: {e}", s.status))?;
    if (replay.cost - s.cost).abs() > 1e-6 * (1.0 + s.cost.abs()) {
        return Err(format!(
            "Ok({:?}) with cost {} but its policy replays to {}",
            s.status, s.cost, replay.cost
        ));
    }
    if matches!(settings.inequality, InequalityMethod::Projection { .. }) {
        let sys = &problem.system;
        let mut h = ocs::nalgebra::DVector::zeros(sys.capacities().inequality);
        let t = &s.trajectory;
        for k in 0..t.len() {
            let n = sys
                .inequality(t.modes[k], t.times[k], &t.states[k], &t.inputs[k], &mut h)
                .map_err(|e| e.to_string())?;
            if let Some(v) = h.iter().take(n).find(|&&v| v < -1e-6) {
                return Err(format!(
                    "Ok({:?}) whose trajectory violates an inequality by {v:e} at t = {}",
                    s.status, t.times[k]
                ));
            }
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Schedules

fn schedule_toml() -> impl Strategy<Value = String> {
    (
        prop::collection::vec(0u32..20, 0..6),
        prop::collection::vec(nasty_f64(), 0..6),
    )
        .prop_map(|(modes, times)| {
            let m: Vec<String> = modes.iter().map(|m| m.to_string()).collect();
            let t: Vec<String> = times.iter().map(|&v| toml_f64(v)).collect();
            format!(
                "modes = [{}]\nevent_times = [{}]\n",
                m.join(", "),
                t.join(", ")
            )
        })
}

proptest! {
    #![proptest_config(config(150))]

    #[test]
    fn schedules_from_files_keep_their_invariants(text in schedule_toml(), t in nasty_f64(),
                                                  t2 in nasty_f64()) {
        let r = guarded(Duration::from_secs(5), move || {
            let parsed = toml::from_str::<ModeSchedule>(&text);
            if let Ok(s) = &parsed {
                let e = s.event_times();
                assert_eq!(s.modes().len(), e.len() + 1, "{text}");
                assert!(e.iter().all(|v| v.is_finite()), "{text}");
                assert!(e.windows(2).all(|w| w[0] < w[1]), "{text}");
                let _ = s.mode_at(t);
                let n = s.intervals(t.min(t2), t.max(t2)).count();
                assert!(n <= s.modes().len());
                let _ = s.events_within(t, t2).count();
            }
            // `new` and deserialisation agree.
            let direct: Result<ModeSchedule, _> = toml::from_str::<toml::Value>(&text)
                .map_err(|e| e.to_string())
                .and_then(|v| {
                    let modes = v["modes"].as_array().unwrap().iter()
                        .map(|m| Mode(m.as_integer().unwrap() as u32)).collect();
                    let times = v["event_times"].as_array().unwrap().iter()
                        .map(|t| t.as_float().unwrap()).collect();
                    ModeSchedule::new(modes, times).map_err(|e| e.to_string())
                });
            assert_eq!(parsed.is_ok(), direct.is_ok(), "{text}");
        });
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
    }
}

// ---------------------------------------------------------------------------------------------
// Settings

/// One `key = value` line (with its table) of a settings file, values hostile.
fn settings_line() -> impl Strategy<Value = String> {
    let int_key = prop::sample::select(vec![
        "max_iterations",
        "threads",
        "partitions.count",
        "line_search.batch",
        "forward.max_steps",
        "backward.max_steps",
    ]);
    let float_key = prop::sample::select(vec![
        "cost_tolerance",
        "stall_tolerance",
        "constraint_tolerance",
        "constraint_merit_weight",
        "state_penalty",
        "state_penalty_growth",
        "state_penalty_max",
        "time_limit",
        "partitions.prediction_tolerance",
        "line_search.max_step",
        "line_search.min_step",
        "line_search.armijo",
        "forward.abs_tol",
        "forward.rel_tol",
        "forward.max_step",
        "forward.min_step",
        "forward.fixed_step",
        "backward.max_step",
        "backward.min_step",
        "backward.fixed_step",
    ]);
    let int_value = prop_oneof![
        Just(0i64),
        1i64..8,
        Just(1 << 20),
        Just(1 << 40),
        Just(i64::MAX),
        Just(-1),
        Just(100_000),
    ];
    prop_oneof![
        (int_key, int_value).prop_map(|(k, v)| line(k, &v.to_string())),
        (float_key, nasty_f64()).prop_map(|(k, v)| line(k, &toml_f64(v))),
        (0usize..4, 0usize..1500).prop_map(|(m, passes)| {
            [
                format!("[inequality]\nmethod = \"projection\"\nmax_passes = {passes}\n"),
                "[inequality]\nmethod = \"relaxed_barrier\"\nmu = 0.01\ndelta = -1.0\n".into(),
                "[inequality]\nmethod = \"augmented_lagrangian\"\npenalty = nan\n".into(),
                "[partitions]\ntimes = [0.5, 0.25]\n".into(),
            ][m]
                .clone()
        }),
    ]
}

fn line(key: &str, value: &str) -> String {
    match key.split_once('.') {
        Some((table, k)) => format!("[{table}]\n{k} = {value}\n"),
        None => format!("{key} = {value}\n"),
    }
}

proptest! {
    #![proptest_config(config(250))]

    #[test]
    fn settings_files_validate_or_name_the_field(lines in prop::collection::vec(settings_line(), 1..4)) {
        // Top-level keys first, then one table each (TOML forbids repeating a table).
        let mut top = String::new();
        let mut tables: Vec<(String, String)> = Vec::new();
        for l in &lines {
            if let Some(rest) = l.strip_prefix('[') {
                let (table, body) = rest.split_once("]\n").unwrap();
                if !tables.iter().any(|(t, _)| t == table) {
                    tables.push((table.to_string(), body.to_string()));
                }
            } else if !top.contains(l.split('=').next().unwrap()) {
                top.push_str(l);
            }
        }
        let mut text = top;
        for (t, body) in tables {
            text += &format!("[{t}]\n{body}");
        }
        let shown = text.clone();
        let r = guarded(Duration::from_secs(10), move || {
            match SlqSettings::from_toml(&text) {
                Ok(s) => {
                    s.validate().unwrap();
                    assert!(s.max_iterations <= 10_000 && s.threads <= 1024, "{text}");
                    assert!(s.partitions.count <= 1024 && s.line_search.batch <= 64, "{text}");
                    if s.threads <= 4 {
                        // A solver can be built from every valid settings value.
                        Slq::<4, 1>::new(s).unwrap();
                    }
                }
                Err(e) => {
                    let msg = e.to_string();
                    assert!(msg.starts_with("setting `") || msg.starts_with("settings file"), "{msg}");
                }
            }
        });
        prop_assert!(r.is_ok(), "{}\n{}", shown, r.unwrap_err());
    }
}

// ---------------------------------------------------------------------------------------------
// Gaits

fn gait_toml() -> impl Strategy<Value = String> {
    let duration = prop_oneof![
        6 => 0.01..1.0f64,
        1 => Just(1e308),
        1 => Just(f64::MAX),
        1 => Just(1e-9),
        1 => Just(1e-300),
        1 => nasty_f64(),
    ];
    let contacts = prop::collection::vec(
        prop::sample::select(vec!["lf", "rf", "lh", "rh", "xx"]),
        0..5,
    );
    prop::collection::vec((contacts, duration), 0..5).prop_map(|phases| {
        phases
            .iter()
            .map(|(c, d)| {
                let legs: Vec<String> = c.iter().map(|l| format!("\"{l}\"")).collect();
                format!(
                    "[[phases]]\ncontacts = [{}]\nduration = {}\n",
                    legs.join(", "),
                    toml_f64(*d)
                )
            })
            .collect()
    })
}

fn query_time() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -5.0..5.0f64,
        1 => Just(1e8),
        1 => Just(1e15),
        1 => Just(-1e300),
        1 => nasty_f64(),
    ]
}

proptest! {
    #![proptest_config(config(150))]

    #[test]
    fn gaits_from_files_answer_every_query(
        text in gait_toml(), second in gait_toml(),
        start in nasty_f64(), t in query_time(), span in prop_oneof![0.0..3.0f64, Just(1e7)],
        n in prop_oneof![0usize..20, Just(usize::MAX), Just(usize::MAX / 3)],
    ) {
        let shown = format!("{text}---\n{second}\nstart {start}, t {t}, span {span}, n {n}");
        let r = guarded(Duration::from_secs(10), move || {
            let Ok(gait) = Gait::from_toml_str(&text) else { return };
            assert!(gait.cycle_duration().is_finite() && gait.cycle_duration() > 0.0);
            let again = Gait::from_toml_str(&gait.to_toml_string()).unwrap();
            assert_eq!(again, gait);
            let Ok(mut s) = GaitSchedule::periodic(gait, start) else { return };
            if let Ok(g2) = Gait::from_toml_str(&second) {
                if let Ok(s2) = s.clone().then(start + 1.0, g2) {
                    s = s2;
                }
            }
            let p = s.phase_at(t);
            assert!(p.start <= p.end || p.start.is_nan() || p.end.is_nan(), "{p:?}");
            let end = s.phase_end_after(t, n);
            assert!(!end.is_nan() || t.is_nan(), "phase_end_after {end}");
            for leg in Leg::ALL {
                if let Some((a, b)) = s.swing_interval(leg, t) {
                    assert!(a <= b || a.is_nan() || b.is_nan(), "swing ({a}, {b})");
                }
            }
            if let Ok(m) = s.mode_schedule(t, t + span) {
                assert!(m.event_times().iter().all(|&e| e > t && e < t + span));
            }
            let round = GaitSchedule::from_toml_str(&s.to_toml_string()).unwrap();
            assert_eq!(round, s);
        });
        prop_assert!(r.is_ok(), "{}\n{}", shown, r.unwrap_err());
    }
}

// ---------------------------------------------------------------------------------------------
// URDF

/// A mutation of the HyQ URDF text: a number replaced, an element cut out, or a run of bytes
/// cut or duplicated.
#[derive(Clone, Debug)]
enum Mutation {
    Number { which: usize, value: String },
    CutTag { which: usize },
    CutBytes { at: usize, len: usize },
    Duplicate { at: usize, len: usize },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let value = prop_oneof![
        nasty_f64().prop_map(toml_f64),
        Just("x".to_string()),
        Just(String::new()),
        Just("1 2".to_string()),
        Just("-1e300".to_string()),
        Just("1e7".to_string()),
    ];
    prop_oneof![
        4 => (0usize..2000, value).prop_map(|(which, value)| Mutation::Number { which, value }),
        1 => (0usize..400).prop_map(|which| Mutation::CutTag { which }),
        1 => (0usize..60_000, 0usize..200).prop_map(|(at, len)| Mutation::CutBytes { at, len }),
        1 => (0usize..60_000, 0usize..400).prop_map(|(at, len)| Mutation::Duplicate { at, len }),
    ]
}

fn mutate(text: &str, m: &Mutation) -> String {
    let floor = |i: usize| {
        let mut i = i.min(text.len());
        while !text.is_char_boundary(i) {
            i -= 1;
        }
        i
    };
    match m {
        Mutation::Number { which, value } => {
            // The `which`-th quoted attribute value (mod their count).
            let quotes: Vec<usize> = text.match_indices("=\"").map(|(i, _)| i + 2).collect();
            let start = quotes[which % quotes.len()];
            let end = start + text[start..].find('"').unwrap();
            format!("{}{}{}", &text[..start], value, &text[end..])
        }
        Mutation::CutTag { which } => {
            let tags: Vec<usize> = text.match_indices('<').map(|(i, _)| i).collect();
            let start = tags[which % tags.len()];
            let end = start + text[start..].find('>').unwrap() + 1;
            format!("{}{}", &text[..start], &text[end..])
        }
        Mutation::CutBytes { at, len } => {
            let a = floor(*at);
            let b = floor(a + len);
            format!("{}{}", &text[..a], &text[b..])
        }
        Mutation::Duplicate { at, len } => {
            let a = floor(*at);
            let b = floor(a + len);
            format!("{}{}{}", &text[..b], &text[a..b], &text[b..])
        }
    }
}

proptest! {
    #![proptest_config(config(100))]

    #[test]
    fn mutated_urdfs_load_with_physical_sense_or_a_typed_error(muts in prop::collection::vec(mutation(), 1..3)) {
        let shown = format!("{muts:?}");
        let r = guarded(Duration::from_secs(10), move || {
            let mut text = HYQ_URDF.to_string();
            for m in &muts {
                text = mutate(&text, m);
            }
            match UrdfRobot::parse(&text) {
                Ok(robot) => {
                    for l in robot.links() {
                        if let Some(i) = &l.inertial {
                            assert!(i.mass > 0.0 && i.mass <= 1e6, "{}: {}", l.name, i.mass);
                        }
                    }
                    for j in robot.joints() {
                        if let Some(l) = &j.limit {
                            assert!(l.lower <= l.upper && l.velocity >= 0.0 && l.effort >= 0.0);
                        }
                    }
                    if let Ok(kin) = QuadrupedKinematics::from_urdf(&robot, &LegFrames::default()) {
                        assert!(kin.total_mass().is_finite() && kin.total_mass() > 0.0);
                    }
                }
                Err(e) => {
                    assert!(!e.to_string().is_empty());
                }
            }
        });
        prop_assert!(r.is_ok(), "{}\n{}", shown, r.unwrap_err());
    }
}

// ---------------------------------------------------------------------------------------------
// Policies

fn policy_json() -> impl Strategy<Value = String> {
    (
        0usize..5,
        0usize..5,
        0usize..5,
        prop::collection::vec(nasty_f64(), 0..6),
        nasty_f64(),
    )
        .prop_map(|(n_ff, n_gains, n_modes, times, v)| {
            let num = |x: f64| {
                if x.is_finite() {
                    format!("{x:e}")
                } else {
                    "null".into()
                }
            };
            let times: Vec<String> = times.iter().map(|&t| num(t)).collect();
            let ff: Vec<String> = (0..n_ff).map(|_| format!("[{}]", num(v))).collect();
            let gain = format!("[{0},{0},{0},{0}]", num(v));
            let gains: Vec<String> = (0..n_gains).map(|_| gain.clone()).collect();
            let modes: Vec<String> = (0..n_modes).map(|m| m.to_string()).collect();
            format!(
                "{{\"times\":[{}],\"feedforward\":[{}],\"gains\":[{}],\"modes\":[{}]}}",
                times.join(","),
                ff.join(","),
                gains.join(","),
                modes.join(",")
            )
        })
}

proptest! {
    #![proptest_config(config(100))]

    #[test]
    fn policies_from_files_keep_their_invariants(text in policy_json(), t in nasty_f64(),
                                                 x in nasty_f64()) {
        let shown = text.clone();
        let r = guarded(Duration::from_secs(5), move || {
            if let Ok(p) = serde_json::from_str::<Policy<4, 1>>(&text) {
                let n = p.len();
                assert!(n >= 1);
                assert_eq!(p.feedforward().len(), n);
                assert_eq!(p.gains().len(), n);
                assert_eq!(p.modes().len(), n);
                assert!(p.times().iter().all(|t| t.is_finite()));
                let u = p.input(t, &SVector::from([x; 4]), false);
                if t.is_finite() && x.is_finite() && x.abs() < 1e100 {
                    assert!(u[0].is_finite() || p.gains()[0][0].abs() > 1e100, "{u}");
                }
                let _ = p.mode_at(t, true);
            }
        });
        prop_assert!(r.is_ok(), "{}\n{}", shown, r.unwrap_err());
    }
}

// ---------------------------------------------------------------------------------------------
// Solves

/// Settings a user might try, cheap enough to solve many times.
#[derive(Clone, Debug)]
struct SolveSettings {
    iterations: usize,
    hessian: bool,
    inequality: u8,
    partitioned: bool,
    partitions: usize,
    batch: usize,
    max_step: f64,
}

fn solve_settings() -> impl Strategy<Value = SolveSettings> {
    (
        1usize..5,
        any::<bool>(),
        0u8..3,
        any::<bool>(),
        1usize..6,
        1usize..4,
        0.005..0.05f64,
    )
        .prop_map(
            |(iterations, hessian, inequality, partitioned, partitions, batch, max_step)| {
                SolveSettings {
                    iterations,
                    hessian,
                    inequality,
                    partitioned,
                    partitions,
                    batch,
                    max_step,
                }
            },
        )
}

impl SolveSettings {
    fn build(&self) -> SlqSettings {
        let mut s = SlqSettings {
            max_iterations: self.iterations,
            threads: 1,
            hessian: if self.hessian {
                HessianApproximation::Hamiltonian
            } else {
                HessianApproximation::GaussNewton
            },
            inequality: match self.inequality {
                0 => InequalityMethod::default(),
                1 => InequalityMethod::relaxed_barrier(),
                _ => InequalityMethod::augmented_lagrangian_default(),
            },
            backward_pass: if self.partitioned {
                BackwardPass::Partitioned
            } else {
                BackwardPass::Sequential
            },
            time_limit: Some(20.0),
            ..SlqSettings::default()
        };
        s.partitions.count = self.partitions;
        s.line_search.batch = self.batch;
        s.forward.max_step = self.max_step;
        s
    }
}

/// Initial states: ordinary, large, or with a non-finite entry.
fn state<const N: usize>() -> impl Strategy<Value = [f64; N]> {
    prop_oneof![
        6 => prop::array::uniform(-4.0..4.0f64),
        1 => prop::array::uniform(-1e3..1e3f64),
        1 => prop::array::uniform(nasty_f64()),
    ]
}

/// Solves and checks: `Err` is fine, `Ok` must hold its invariants.
fn solve_checked<Sys, const NX: usize, const NU: usize>(
    problem: Problem<Sys>,
    settings: SlqSettings,
    x0: [f64; NX],
    warm: Option<Policy<NX, NU>>,
) -> Result<(), String>
where
    Sys: SwitchedSystem<NX, NU> + 'static,
{
    let mut solver = match Slq::new(settings) {
        Ok(s) => s,
        Err(e) => return Err(format!("valid settings refused: {e}")),
    };
    let x0 = SVector::from(x0);
    let settings = solver.settings().clone();
    match solver.solve(&problem, 0.0, &x0, warm.as_ref()) {
        Ok(_) if !x0.iter().all(|v| v.is_finite()) => {
            Err(format!("Ok from the non-finite state {x0:?}"))
        }
        Ok(sol) => {
            check_solution(sol)?;
            check_consistency(&problem, &settings, &x0, sol)
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            Ok(())
        }
    }
}

fn cartpole(limit: Option<f64>) -> Cartpole {
    Cartpole {
        input_limit: limit,
        ..Cartpole::default()
    }
}

proptest! {
    #![proptest_config(config(40))]

    #[test]
    fn cartpole_solves_from_any_state(x0 in state::<4>(), settings in solve_settings(),
                                      tf in 0.2..3.0f64, limited in any::<bool>()) {
        let shown = format!("x0 {x0:?}, tf {tf}, {settings:?}, limited {limited}");
        let r = guarded(Duration::from_secs(60), move || {
            let cp = cartpole(limited.then_some(5.0));
            let problem = Problem::new(cp, ModeSchedule::single(), tf).unwrap();
            solve_checked(problem, settings.build(), x0, None)
        });
        prop_assert!(matches!(r, Ok(Ok(()))), "{}\n{:?}", shown, r);
    }
}

/// A three-mode schedule on `[0, tf]` from two fractions.
fn three_modes(tf: f64, a: f64, b: f64) -> ModeSchedule {
    let (a, b) = (a.min(b), a.max(b) + 1e-3);
    ModeSchedule::new(vec![Mode(0), Mode(1), Mode(2)], vec![a * tf, b * tf]).unwrap()
}

proptest! {
    #![proptest_config(config(40))]

    #[test]
    fn switched_linear_solves_from_any_state(x0 in state::<3>(), settings in solve_settings(),
                                             tf in 0.3..3.0f64, a in 0.05..0.9f64, b in 0.05..0.9f64) {
        let shown = format!("x0 {x0:?}, tf {tf}, switches at {a}, {b}, {settings:?}");
        let r = guarded(Duration::from_secs(60), move || {
            let problem = Problem::new(SwitchedLinear::default(), three_modes(tf, a, b), tf).unwrap();
            solve_checked(problem, settings.build(), x0, None)
        });
        prop_assert!(matches!(r, Ok(Ok(()))), "{}\n{:?}", shown, r);
    }
}

/// Partition start times near the switches: on them, a rounding error away, or two snapping
/// onto the same switch.
fn partition_times() -> impl Strategy<Value = Vec<(usize, f64)>> {
    let offset = prop_oneof![
        Just(0.0),
        Just(1e-12),
        Just(-1e-12),
        Just(5e-10),
        Just(-5e-10),
        Just(1e-3),
        -0.2..0.2f64,
    ];
    prop::collection::vec((0usize..2, offset), 1..4)
}

/// The FastSLQ settings and sorted, deduplicated partition times (relative offsets from the
/// switches at `a·tf`, `b·tf`).
fn fast_settings(
    tf: f64,
    schedule: &ModeSchedule,
    times: &[(usize, f64)],
    its: usize,
) -> SlqSettings {
    let mut s = SlqSettings::fast();
    s.max_iterations = its;
    s.threads = 1;
    let e = schedule.event_times();
    let mut t: Vec<f64> = times.iter().map(|&(k, d)| e[k] + d * tf).collect();
    t.sort_by(f64::total_cmp);
    t.dedup();
    s.partitions.times = t;
    s
}

proptest! {
    #![proptest_config(config(40))]

    #[test]
    fn fastslq_partitions_near_switches(tf in 0.5..3.0f64, a in 0.1..0.8f64, b in 0.1..0.8f64,
                                        times in partition_times(), its in 2usize..5) {
        let schedule = three_modes(tf, a, b);
        let settings = fast_settings(tf, &schedule, &times, its);
        let shown = format!("tf {tf}, switches {:?}, partitions {:?}", schedule.event_times(),
                            settings.partitions.times);
        let r = guarded(Duration::from_secs(60), move || {
            let problem = Problem::new(SwitchedLinear::default(), schedule, tf).unwrap();
            solve_checked(problem, settings, [1.0, -0.5, 0.3], None)
        });
        prop_assert!(matches!(r, Ok(Ok(()))), "{}\n{:?}", shown, r);
    }
}

/// A valid policy that does not belong to the problem: another horizon, modes, length, values.
fn foreign_policy() -> impl Strategy<Value = Policy<4, 1>> {
    (
        1usize..30,
        -5.0..5.0f64,
        0.01..4.0f64,
        -50.0..50.0f64,
        -20.0..20.0f64,
        0u32..16,
    )
        .prop_map(|(n, t0, dur, u, k, mode)| {
            let times: Vec<f64> = (0..n).map(|i| t0 + dur * i as f64 / n as f64).collect();
            Policy::new(
                times,
                vec![SVector::from([u]); n],
                vec![SMatrix::from_element(k); n],
                vec![Mode(mode); n],
            )
            .unwrap()
        })
}

proptest! {
    #![proptest_config(config(40))]

    #[test]
    fn warm_starts_with_foreign_policies(policy in foreign_policy(), x0 in state::<4>(),
                                         settings in solve_settings(), tf in 0.2..3.0f64) {
        let shown = format!("policy span {:?}, x0 {x0:?}, tf {tf}, {settings:?}", policy.span());
        let r = guarded(Duration::from_secs(60), move || {
            let problem = Problem::new(cartpole(Some(5.0)), ModeSchedule::single(), tf).unwrap();
            solve_checked(problem, settings.build(), x0, Some(policy))
        });
        prop_assert!(matches!(r, Ok(Ok(()))), "{}\n{:?}", shown, r);
    }
}

// ---------------------------------------------------------------------------------------------
// Models refusing bad parameters up front

proptest! {
    #![proptest_config(config(130))]

    #[test]
    fn cartpole_parameters_validate(limit in nasty_f64(), mass in nasty_f64(), w in nasty_f64()) {
        let cp = Cartpole {
            input_limit: Some(limit),
            pole_mass: mass,
            final_weight: [w, 1.0, 1.0, 1.0],
            ..Cartpole::default()
        };
        let ok = limit.is_finite() && limit > 0.0 && mass.is_finite() && mass > 0.0
            && w.is_finite() && w >= 0.0;
        prop_assert_eq!(cp.validate().is_ok(), ok, "{:?}", cp);
        let text = format!("input_limit = {}\npole_mass = {}\nfinal_weight = [{}, 1.0, 1.0, 1.0]\n",
                           toml_f64(limit), toml_f64(mass), toml_f64(w));
        prop_assert_eq!(toml::from_str::<Cartpole>(&text).is_ok(), ok, "{}", text);
    }
}

// ---------------------------------------------------------------------------------------------
// Solver bugs found by the classes above, pinned as single cases until fixed.

#[test]
fn a_nan_initial_state_is_refused() {
    let problem = Problem::new(cartpole(Some(5.0)), ModeSchedule::single(), 1.0).unwrap();
    let mut solver = Slq::<4, 1>::new(SlqSettings::default()).unwrap();
    let r = solver.solve(
        &problem,
        0.0,
        &SVector::from([f64::NAN, 0.0, 0.0, 0.0]),
        None,
    );
    assert!(r.is_err());
}

/// The solve of a cartpole whose input limit was set by hand, bypassing `Cartpole::validate`.
fn solve_with_limit(limit: f64) -> Result<(ocs::Status, f64, f64), String> {
    let problem = Problem::new(cartpole(Some(limit)), ModeSchedule::single(), 5.0).unwrap();
    let mut solver = Slq::<4, 1>::new(SlqSettings::default()).unwrap();
    match solver.solve(&problem, 0.0, &Cartpole::initial_state(), None) {
        Ok(s) => {
            let max_u = s
                .trajectory
                .inputs
                .iter()
                .map(|u| u[0].abs())
                .fold(0.0, f64::max);
            Ok((s.status, max_u, s.cost))
        }
        Err(e) => Err(e.to_string()),
    }
}

#[test]
fn a_nan_inequality_is_an_error() {
    let r = solve_with_limit(f64::NAN);
    assert!(r.is_err(), "NaN limit: {r:?}");
    let e = r.unwrap_err();
    assert!(e.contains("inequality"), "{e}");
}

/// `|u| ≤ −5` (rows `−5 − u ≥ 0`, `u − 5 ≥ 0`) used to return a quiet `Ok(Converged)`.
#[test]
fn an_infeasible_limit_is_refused_up_front() {
    match solve_with_limit(-5.0) {
        Err(e) => {
            assert!(
                e.contains("infeasible") && e.contains("rows 0 and 1"),
                "{e}"
            );
            assert!(e.contains("-1e1"), "the gap −10 is named: {e}");
        }
        Ok((status, max_u, cost)) => panic!("Ok({status:?}), max |u| {max_u}, cost {cost}"),
    }
    // A zero-width limit is feasible (u = 0) and still solves.
    assert!(solve_with_limit(0.0).is_ok());
}

/// HyQ from perturbed standing states (the slow cases found with the issue: 13–113 s for one
/// or two iterations, diverging line-search candidates integrated to the step limit, before
/// the line search's divergence bound): each returns, `Ok` or `Err`, within seconds (0.01–0.2 s
/// each measured here). Set `OCS_PRINT_HYQ_STARTS=1` to print each case's time and outcome.
#[test]
fn hyq_from_perturbed_states_returns_within_seconds() {
    use ocs::models::legged::Hyq;
    let print = std::env::var_os("OCS_PRINT_HYQ_STARTS").is_some();
    // (name, gait, state index, offset): index 0 yaw, 1 pitch, 2 roll, 5 height.
    type Case = (&'static str, fn() -> Gait, usize, f64);
    let cases: [Case; 10] = [
        ("trot, roll +0.5", Gait::trot, 2, 0.5),
        ("trot, yaw +1", Gait::trot, 0, 1.0),
        ("trot, height +0.2", Gait::trot, 5, 0.2),
        ("trot, height -0.2", Gait::trot, 5, -0.2),
        ("trot, height +0.3", Gait::trot, 5, 0.3),
        ("trot, height -0.3", Gait::trot, 5, -0.3),
        ("trot, roll +0.3", Gait::trot, 2, 0.3),
        ("static walk, roll +0.3", Gait::static_walk, 2, 0.3),
        ("pace, pitch +0.3", Gait::pace, 1, 0.3),
        (
            "trot, pitch +pi/2",
            Gait::trot,
            1,
            std::f64::consts::FRAC_PI_2,
        ),
    ];
    for (name, gait, index, offset) in cases {
        let r = guarded(Duration::from_secs(10), move || {
            let gait = GaitSchedule::periodic(gait(), 0.0).unwrap();
            let hyq = Hyq::default().with_gait_schedule(gait);
            let problem = hyq.problem(0.0, 1.2).unwrap();
            let mut x0 = hyq.standing_state();
            x0[index] += offset;
            let operating = |_t: f64, mode: Mode| hyq.gravity_compensating_input(mode);
            let settings = SlqSettings {
                max_iterations: 2,
                threads: 1,
                ..SlqSettings::default()
            };
            let mut solver = Slq::new(settings).unwrap();
            let start = std::time::Instant::now();
            let r = solver
                .solve_from(&problem, 0.0, &x0, ocs::Start::Operating(&operating))
                .map(|s| {
                    assert!(s.cost.is_finite(), "a non-finite Ok");
                    (s.status, s.cost)
                })
                .map_err(|e| e.to_string());
            (r, start.elapsed())
        });
        match r {
            Ok((outcome, elapsed)) => {
                if print {
                    println!("{name}: {elapsed:.2?}, {outcome:?}");
                }
                // At pitch π/2 the ZYX Euler-angle rates are singular (1/cos ϑ ≈ 1.6e16): the
                // error names the mode and the model's size, not only a time.
                if let Err(e) = outcome {
                    if offset == std::f64::consts::FRAC_PI_2 {
                        assert!(e.contains("in mode") && e.contains("largest entry"), "{e}");
                    }
                }
            }
            Err(e) => panic!("{name}: {e}"),
        }
    }
}
