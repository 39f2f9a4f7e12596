//! The data embedded in the replay page, parsed back out of the HTML and checked against the
//! run: frame count, times, joint angles, modes, pushes, plans, and the feet positions the page
//! computes from the embedded link placements, recomputed here independently and compared with
//! `Hyq::feet_positions`.

mod common;

use common::{synthetic_run, PUSH_END, PUSH_START};
use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use serde_json::Value;

/// The JSON inside `<script type="application/json" id="ocs-data">`.
fn embedded_data(html: &str) -> Value {
    let open = "<script type=\"application/json\" id=\"ocs-data\">";
    let start = html.find(open).expect("data element") + open.len();
    let len = html[start..]
        .find("</script>")
        .expect("end of data element");
    serde_json::from_str(&html[start..start + len]).expect("embedded data is JSON")
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn vec3(v: &Value) -> Vector3<f64> {
    Vector3::from_column_slice(&floats(v))
}

/// Feet (world) from the embedded robot and frame `k`, by the chain the page uses, written
/// with nalgebra's own rotations (axis-angle, Euler) rather than the page's formulas.
fn feet_from_file(data: &Value, k: usize) -> [Vector3<f64>; 4] {
    let units = &data["units"];
    let (length, angle) = (
        units["length"].as_f64().unwrap(),
        units["angle"].as_f64().unwrap(),
    );
    let base = floats(&data["frames"]["base"]);
    let q = floats(&data["frames"]["q"]);
    let b = &base[6 * k..6 * k + 6];
    // from_euler_angles(roll, pitch, yaw) = Rz(yaw) Ry(pitch) Rx(roll).
    let rb = Rotation3::from_euler_angles(b[5] * angle, b[4] * angle, b[3] * angle);
    let pb = Vector3::new(b[0], b[1], b[2]) * length;
    let legs = data["robot"]["legs"].as_array().unwrap();
    std::array::from_fn(|l| {
        let leg = &legs[l];
        let (mut r, mut p) = (*rb.matrix(), pb);
        for (j, joint) in leg["joints"].as_array().unwrap().iter().enumerate() {
            let rot = Matrix3::from_row_slice(&floats(&joint["rot"]));
            p += r * vec3(&joint["pos"]);
            let axis = Unit::new_normalize(vec3(&joint["axis"]));
            r = r * rot * Rotation3::from_axis_angle(&axis, q[12 * k + 3 * l + j] * angle).matrix();
        }
        p + r * vec3(&leg["foot"])
    })
}

#[test]
fn embedded_data_matches_the_run() {
    let (hyq, frames, replay) = synthetic_run(2.0, 0.01, 5, 20);
    let html = replay.to_html();
    let data = embedded_data(&html);
    assert_eq!(data["format"], "ocs-replay/1");
    let f = &data["frames"];
    let n = frames.len();
    assert_eq!(n, 201);
    assert_eq!(replay.frame_count(), n);
    assert_eq!(f["count"].as_u64(), Some(n as u64));
    for (key, width) in [
        ("t", 1),
        ("base", 6),
        ("q", 12),
        ("force", 12),
        ("mode", 1),
        ("com", 3),
    ] {
        assert_eq!(f[key].as_array().unwrap().len(), width * n, "{key}");
    }
    let units = &data["units"];
    let (time, angle, force, length) = (
        units["time"].as_f64().unwrap(),
        units["angle"].as_f64().unwrap(),
        units["force"].as_f64().unwrap(),
        units["length"].as_f64().unwrap(),
    );
    let (t, q, lam, modes, com) = (
        floats(&f["t"]),
        floats(&f["q"]),
        floats(&f["force"]),
        floats(&f["mode"]),
        floats(&f["com"]),
    );
    let mut worst_foot = 0.0f64;
    for (k, fr) in frames.iter().enumerate() {
        assert!(
            (t[k] * time - fr.t).abs() <= 0.5 * time + 1e-12,
            "time of frame {k}"
        );
        for j in 0..12 {
            assert!(
                (q[12 * k + j] * angle - fr.x[12 + j]).abs() <= 0.5 * angle + 1e-12,
                "joint {j} at frame {k}"
            );
            assert!((lam[12 * k + j] * force - fr.u[j]).abs() <= 0.5 * force + 1e-9);
        }
        for i in 0..3 {
            assert!((com[3 * k + i] * length - fr.x[3 + i]).abs() <= 0.5 * length + 1e-12);
        }
        assert_eq!(modes[k] as u32, fr.mode.0);
        let model = hyq.feet_positions(&fr.x);
        let drawn = feet_from_file(&data, k);
        for l in 0..4 {
            worst_foot = worst_foot.max((model[l] - drawn[l]).norm());
        }
    }
    // Quantisation only: 0.1 mm base position, 1e-4 rad over lever arms below 1 m.
    println!("worst foot error over {n} frames: {:.2e} m", worst_foot);
    assert!(
        worst_foot < 5e-4,
        "feet from the file are {worst_foot} m off the model's"
    );

    // Joint angles of one frame, spelled out.
    let k = 137;
    let got: Vec<f64> = (0..12).map(|j| q[12 * k + j] * angle).collect();
    let want: Vec<f64> = frames[k].x.fixed_rows::<12>(12).iter().copied().collect();
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-4, "frame {k}: {got:?} vs {want:?}");
    }

    // Pushes: exactly the frames in [PUSH_START, PUSH_END), 120 N sideways.
    let push = floats(&f["push"]);
    let pushed: Vec<usize> = push.chunks(4).map(|c| c[0] as usize).collect();
    let want: Vec<usize> = (0..n)
        .filter(|&k| (PUSH_START..PUSH_END).contains(&frames[k].t))
        .collect();
    assert_eq!(pushed, want);
    assert!(push
        .chunks(4)
        .all(|c| c[1] == 0.0 && c[2] * force == 120.0 && c[3] == 0.0));

    // Plans: every 5th frame, 20 points, sorted by time, first point the CoM at the plan time.
    let plans = data["plans"].as_array().unwrap();
    assert_eq!(plans.len(), replay.plan_count());
    assert_eq!(plans.len(), 41);
    for (i, p) in plans.iter().enumerate() {
        let fr = &frames[5 * i];
        assert!((p["t"].as_f64().unwrap() * time - fr.t).abs() < 1e-9);
        let pts = floats(&p["com"]);
        assert_eq!(pts.len(), 60);
        assert!((pts[2] * length - fr.x[5]).abs() <= 0.5 * length + 1e-12);
    }

    // The robot: four legs of three joints, masses and sizes that make sense.
    let robot = &data["robot"];
    assert_eq!(robot["name"], "hyq");
    assert!((robot["mass"].as_f64().unwrap() - hyq.mass()).abs() < 1e-5);
    let size = floats(&robot["base_box"]["size"]);
    assert!(size.iter().all(|&s| s > 0.05 && s < 2.0), "{size:?}");
    assert_eq!(data["title"], "synthetic trot");
    assert!((data["mpc_rate_hz"].as_f64().unwrap() - 20.0).abs() < 1e-9);
}

#[test]
fn a_ten_second_run_stays_small() {
    // 10 s at 100 frames/s with a 100 Hz MPC, each plan 50 CoM points.
    let (_, _, replay) = synthetic_run(10.0, 0.01, 1, 50);
    let html = replay.to_html();
    let mb = html.len() as f64 / 1e6;
    println!(
        "10 s, {} frames, {} plans of 50 points: {:.2} MB ({:.0} bytes/frame without plans)",
        replay.frame_count(),
        replay.plan_count(),
        mb,
        {
            let (_, _, bare) = synthetic_run(10.0, 0.01, 1_000_000, 1);
            (bare.to_html().len() - html_overhead()) as f64 / bare.frame_count() as f64
        }
    );
    assert!(mb < 4.0, "{mb} MB");
}

/// Size of a one-frame page: the script, style and robot.
fn html_overhead() -> usize {
    let (_, _, one) = synthetic_run(0.0, 0.01, 1, 1);
    one.to_html().len()
}
