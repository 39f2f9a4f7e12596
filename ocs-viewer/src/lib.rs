//! Self-contained 3D replays of legged-robot runs: one HTML file per run, opened from `file://`
//! with no server and no network.
//!
//! A [`Replay`] collects the frames of a run — time `t`, HyQ-layout state `x`, input `u`, mode
//! and an optional external push — and the MPC plans made along it, then writes one HTML file
//! that draws:
//!
//! - the robot from its URDF kinematics: the base as a box, each leg's links as capsules from
//!   joint to joint, the feet as spheres (orange in stance, blue in swing), with a ground shadow;
//! - the ground with a grid; the contact forces as arrows from the feet, length proportional to
//!   magnitude (`1.2 m` for the robot's weight `M g`), orange for stance feet and blue for swing
//!   feet (a force on a swing foot is a constraint violation you want to see);
//! - the executed CoM path (blue, up to the current time) and the latest MPC plan (green, the
//!   plan with the largest plan time `≤ t`); an external push as a red arrow while it acts;
//! - controls: play/pause (space), speed, time slider, step (←/→), camera orbit (drag), zoom
//!   (wheel), pan (shift- or right-drag), follow-the-robot toggle (`f`), reset view
//!   (double-click); a readout of time, mode (stance legs) and MPC rate.
//!
//! # What is stored, and how the page draws it
//!
//! The state layout is the HyQ model's ([`ocs_models::legged::Hyq`]):
//! `x = [θ (ZYX yaw, pitch, roll), p (CoM, world), ω, v, q (12 joints)]`,
//! `u = [λ_LF, λ_RF, λ_LH, λ_RH (world forces), q̇]`. For every frame the file stores the base
//! pose — base-link origin `p_B = p − R(θ) c(q)` (with `c(q)` the whole-body CoM in the base frame,
//! [`QuadrupedKinematics::com`]) and `θ` — the joint angles `q`, the four contact forces, the mode
//! bits, the CoM `p` and the push, all quantised to integers of [`Units`] (0.1 mm, 10⁻⁴ rad,
//! 0.1 N, 0.1 ms). The robot itself is stored once: each leg joint's fixed placement `(R_k, p_k)`
//! in the previous body's frame and its axis `a_k` ([`QuadrupedKinematics::joint_origin`],
//! [`QuadrupedKinematics::joint_axis`]), and the foot offset in the knee body
//! ([`QuadrupedKinematics::foot_offset`]). The page recomputes every joint and foot position by
//! the same chain,
//!
//! ```text
//! T_B = (R(θ), p_B),   J_k = T_{k−1} (R_k, p_k),   T_k = J_k Rot(a_k, q_k),   foot = T_KFE f
//! ```
//!
//! so a frame costs about 40 small integers (≈ 200 bytes): a 10 s run at 100 frames/s with a
//! 100 Hz MPC plan of 50 points each is about 1 MB (tested in `tests/data.rs`). Between frames
//! the page interpolates linearly (the mode and the push are held from the earlier frame).
//!
//! The drawing code is a small canvas-2D renderer inside the file (flat-shaded polygons sorted by
//! depth): no WebGL, no third-party script, a few tens of kilobytes.
//!
//! # Scripting hooks
//!
//! The page fills `#ocs-status` with `ok` after its first drawn frame (or `error: …`), and
//! `#ocs-probe` with JSON of the drawn frame (time, frame index, feet positions it computed, the
//! robot's screen bounding box). `window.ocsReplay` has `seek(t)`, `play()`, `pause()`, `time()`,
//! `feet()`; the URL fragment `#t=1.2` seeks there and pauses, `#t=1.2&hide=robot` draws the
//! scene without the robot (the browser test compares the two).
//!
//! # Example
//!
//! ```
//! use ocs_core::Mode;
//! use ocs_models::legged::Hyq;
//! use ocs_viewer::Replay;
//! use nalgebra::{SVector, Vector3};
//!
//! let hyq = Hyq::default();
//! let mut replay = Replay::new(hyq.kinematics());
//! replay.set_title("HyQ standing");
//! replay.set_mpc_rate(Some(100.0));
//! let x = hyq.standing_state();
//! let stance = Mode(0b1111);
//! let u = hyq.gravity_compensating_input(stance);
//! for k in 0..50 {
//!     let t = 0.02 * k as f64;
//!     // A 60 N push from the side during the second half second.
//!     let push = (0.5..1.0).contains(&t).then(|| Vector3::new(0.0, 60.0, 0.0));
//!     replay.push_frame(t, &x, &u, stance, push)?;
//!     if k % 5 == 0 {
//!         // The MPC plan made at time t: its CoM positions (or use `add_plan_states`).
//!         let plan: Vec<Vector3<f64>> = (0..20)
//!             .map(|i| Vector3::new(0.01 * i as f64, 0.0, x[5]))
//!             .collect();
//!         replay.add_plan(t, &plan)?;
//!     }
//! }
//! assert_eq!(replay.frame_count(), 50);
//! let html = replay.to_html();
//! assert!(html.len() < 200_000);
//! // replay.write_html("out/replay.html")?;
//! # Ok::<(), ocs_viewer::ReplayError>(())
//! ```
#![warn(missing_docs)]

use nalgebra::{SVector, Vector3};
use ocs_core::Mode;
use ocs_models::legged::euler::rotation_zyx;
use ocs_models::legged::{Leg, LegJoint, QuadrupedKinematics};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why a frame or plan was rejected, or the file could not be written.
#[derive(Debug, Error)]
pub enum ReplayError {
    /// A frame's time is not after the previous frame's.
    #[error("frame at t = {t} is not after the previous frame at t = {previous}")]
    TimeNotIncreasing {
        /// The frame's time.
        t: f64,
        /// The previous frame's time.
        previous: f64,
    },
    /// A time, state, input, push or plan point is NaN or infinite.
    #[error("{what} at t = {t} is not finite")]
    NonFinite {
        /// The time given with it.
        t: f64,
        /// `"time"`, `"state"`, `"input"`, `"push"` or `"plan point"`.
        what: &'static str,
    },
    /// The HTML file could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
}

/// The quantisation of the embedded data: each stored integer times its unit is the value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Units {
    /// Time unit \[s\].
    pub time: f64,
    /// Length unit \[m\].
    pub length: f64,
    /// Angle unit \[rad\].
    pub angle: f64,
    /// Force unit \[N\].
    pub force: f64,
}

/// The units every replay uses: 0.1 ms, 0.1 mm, 10⁻⁴ rad, 0.1 N. Fine enough that the drawn
/// feet are within 0.2 mm of the model's, coarse enough to keep numbers to 4–5 digits.
pub const UNITS: Units = Units {
    time: 1e-4,
    length: 1e-4,
    angle: 1e-4,
    force: 0.1,
};

/// One leg's kinematic chain as the page uses it.
#[derive(Debug, Clone)]
struct LegChain {
    name: &'static str,
    /// Per joint: placement rotation (row-major), placement translation, unit axis.
    joints: [([f64; 9], [f64; 3], [f64; 3]); 3],
    foot: [f64; 3],
}

/// Sizes of the drawn primitives \[m\], derived from the kinematics.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    box_center: [f64; 3],
    box_size: [f64; 3],
    /// Radii of the hip, thigh and shank capsules.
    link_radius: [f64; 3],
    joint_radius: f64,
    foot_radius: f64,
}

/// A recorded legged run, written as one self-contained HTML file (see the [crate docs](crate)).
#[derive(Debug, Clone)]
pub struct Replay {
    kinematics: QuadrupedKinematics,
    legs: [LegChain; 4],
    geometry: Geometry,
    title: String,
    mpc_rate: Option<f64>,
    times: Vec<f64>,
    /// Per frame, quantised: base position (length), ZYX angles (angle).
    base: Vec<[i64; 6]>,
    q: Vec<[i64; 12]>,
    forces: Vec<[i64; 12]>,
    modes: Vec<u32>,
    com: Vec<[i64; 3]>,
    /// `(frame, force)` for the frames with a push.
    pushes: Vec<(usize, [i64; 3])>,
    plans: Vec<(f64, Vec<[i64; 3]>)>,
}

fn q_len(v: f64) -> i64 {
    (v / UNITS.length).round() as i64
}
fn q_ang(v: f64) -> i64 {
    (v / UNITS.angle).round() as i64
}
fn q_force(v: f64) -> i64 {
    (v / UNITS.force).round() as i64
}
fn q_time(v: f64) -> i64 {
    (v / UNITS.time).round() as i64
}

impl Replay {
    /// An empty replay of the robot `kinematics` (cloned; the replay owns its copy).
    pub fn new(kinematics: &QuadrupedKinematics) -> Self {
        let legs = Leg::ALL.map(|leg| LegChain {
            name: leg.name(),
            joints: LegJoint::ALL.map(|j| {
                let (r, p) = kinematics.joint_origin(leg, j);
                let a = kinematics.joint_axis(leg, j);
                (
                    std::array::from_fn(|i| r[(i / 3, i % 3)]),
                    p.into(),
                    a.into(),
                )
            }),
            foot: kinematics.foot_offset(leg).into(),
        });
        let geometry = Self::geometry(kinematics);
        Self {
            kinematics: kinematics.clone(),
            legs,
            geometry,
            title: format!("{} replay", kinematics.robot_name()),
            mpc_rate: None,
            times: Vec::new(),
            base: Vec::new(),
            q: Vec::new(),
            forces: Vec::new(),
            modes: Vec::new(),
            com: Vec::new(),
            pushes: Vec::new(),
            plans: Vec::new(),
        }
    }

    /// Primitive sizes from the robot's dimensions: the base box spans the hips (HAA joints)
    /// lengthwise with a margin, and reaches the hips sideways; the capsule radii scale with the
    /// thigh length (HFE to KFE).
    fn geometry(k: &QuadrupedKinematics) -> Geometry {
        let hips = Leg::ALL.map(|leg| k.joint_origin(leg, LegJoint::Haa).1);
        let thigh = k.joint_origin(Leg::Lf, LegJoint::Kfe).1.norm().max(0.05);
        let (mut lo, mut hi) = (hips[0], hips[0]);
        for h in &hips {
            lo = lo.inf(h);
            hi = hi.sup(h);
        }
        let center = (lo + hi) / 2.0;
        let height = 0.5 * thigh;
        Geometry {
            box_center: center.into(),
            box_size: [
                hi.x - lo.x + 0.8 * thigh,
                (hi.y - lo.y).max(0.5 * thigh),
                height,
            ],
            link_radius: [0.13 * thigh, 0.1 * thigh, 0.075 * thigh],
            joint_radius: 0.13 * thigh,
            foot_radius: 0.085 * thigh,
        }
    }

    /// Sets the page title (default `"<robot> replay"`).
    pub fn set_title(&mut self, title: impl Into<String>) -> &mut Self {
        self.title = title.into();
        self
    }

    /// Sets the MPC rate shown in the readout \[Hz\]; `None` (the default) shows an offline plan.
    pub fn set_mpc_rate(&mut self, hz: Option<f64>) -> &mut Self {
        self.mpc_rate = hz.filter(|r| r.is_finite());
        self
    }

    /// Records the frame at time `t` (after the previous frame's): state `x` and input `u` in the
    /// HyQ layout, the `mode` (bit `i` = leg `i` in stance) and the external `push` acting on
    /// the base at that time (world frame \[N\], `None` when nothing pushes).
    pub fn push_frame(
        &mut self,
        t: f64,
        x: &SVector<f64, 24>,
        u: &SVector<f64, 24>,
        mode: Mode,
        push: Option<Vector3<f64>>,
    ) -> Result<(), ReplayError> {
        let non_finite = |what| ReplayError::NonFinite { t, what };
        if !t.is_finite() {
            return Err(non_finite("time"));
        }
        if let Some(&previous) = self.times.last() {
            if t <= previous {
                return Err(ReplayError::TimeNotIncreasing { t, previous });
            }
        }
        if !x.iter().all(|v| v.is_finite()) {
            return Err(non_finite("state"));
        }
        if !u.iter().all(|v| v.is_finite()) {
            return Err(non_finite("input"));
        }
        if let Some(f) = &push {
            if !f.iter().all(|v| v.is_finite()) {
                return Err(non_finite("push"));
            }
        }
        let theta = x.fixed_rows::<3>(0).into_owned();
        let p = x.fixed_rows::<3>(3).into_owned();
        let q = x.fixed_rows::<12>(12).into_owned();
        let base = p - rotation_zyx(&theta) * self.kinematics.com(&q);
        self.times.push(t);
        self.base.push([
            q_len(base.x),
            q_len(base.y),
            q_len(base.z),
            q_ang(theta[0]),
            q_ang(theta[1]),
            q_ang(theta[2]),
        ]);
        self.q.push(std::array::from_fn(|i| q_ang(q[i])));
        self.forces.push(std::array::from_fn(|i| q_force(u[i])));
        self.modes.push(mode.0 & 0b1111);
        self.com.push([q_len(p.x), q_len(p.y), q_len(p.z)]);
        if let Some(f) = push {
            self.pushes.push((
                self.times.len() - 1,
                [q_force(f.x), q_force(f.y), q_force(f.z)],
            ));
        }
        Ok(())
    }

    /// Records the plan an MPC made at time `t`: the planned CoM positions (world), in order.
    /// The page shows, at each time, the plan with the largest plan time not after it.
    pub fn add_plan<'a>(
        &mut self,
        t: f64,
        com: impl IntoIterator<Item = &'a Vector3<f64>>,
    ) -> Result<(), ReplayError> {
        if !t.is_finite() {
            return Err(ReplayError::NonFinite { t, what: "time" });
        }
        let mut points = Vec::new();
        for c in com {
            if !c.iter().all(|v| v.is_finite()) {
                return Err(ReplayError::NonFinite {
                    t,
                    what: "plan point",
                });
            }
            points.push([q_len(c.x), q_len(c.y), q_len(c.z)]);
        }
        self.plans.push((t, points));
        Ok(())
    }

    /// [`Replay::add_plan`] from planned states in the HyQ layout (their CoM `p = x[3..6]`).
    pub fn add_plan_states<'a>(
        &mut self,
        t: f64,
        states: impl IntoIterator<Item = &'a SVector<f64, 24>>,
    ) -> Result<(), ReplayError> {
        let com: Vec<Vector3<f64>> = states
            .into_iter()
            .map(|x| x.fixed_rows::<3>(3).into_owned())
            .collect();
        self.add_plan(t, &com)
    }

    /// Number of recorded frames.
    pub fn frame_count(&self) -> usize {
        self.times.len()
    }

    /// Number of recorded plans.
    pub fn plan_count(&self) -> usize {
        self.plans.len()
    }

    /// The embedded data as JSON (the format the page reads; see the [crate docs](crate)).
    pub fn to_json(&self) -> String {
        let mut s = String::with_capacity(256 * self.times.len() + 4096);
        let g = &self.geometry;
        s.push_str("{\"format\":\"ocs-replay/1\",\"title\":");
        json_string(&mut s, &self.title);
        s.push_str(",\"mpc_rate_hz\":");
        match self.mpc_rate {
            Some(r) => push_f64(&mut s, r),
            None => s.push_str("null"),
        }
        let _ = write!(
            s,
            ",\"units\":{{\"time\":{},\"length\":{},\"angle\":{},\"force\":{}}}",
            UNITS.time, UNITS.length, UNITS.angle, UNITS.force
        );
        s.push_str(",\"robot\":{\"name\":");
        json_string(&mut s, self.kinematics.robot_name());
        s.push_str(",\"mass\":");
        push_f64(&mut s, self.kinematics.total_mass());
        s.push_str(",\"base_box\":{\"center\":");
        push_floats(&mut s, &g.box_center);
        s.push_str(",\"size\":");
        push_floats(&mut s, &g.box_size);
        s.push_str("},\"link_radius\":");
        push_floats(&mut s, &g.link_radius);
        s.push_str(",\"joint_radius\":");
        push_f64(&mut s, g.joint_radius);
        s.push_str(",\"foot_radius\":");
        push_f64(&mut s, g.foot_radius);
        s.push_str(",\"legs\":[");
        for (l, leg) in self.legs.iter().enumerate() {
            if l > 0 {
                s.push(',');
            }
            s.push_str("{\"name\":");
            json_string(&mut s, leg.name);
            s.push_str(",\"joints\":[");
            for (k, (r, p, a)) in leg.joints.iter().enumerate() {
                if k > 0 {
                    s.push(',');
                }
                s.push_str("{\"rot\":");
                push_floats(&mut s, r);
                s.push_str(",\"pos\":");
                push_floats(&mut s, p);
                s.push_str(",\"axis\":");
                push_floats(&mut s, a);
                s.push('}');
            }
            s.push_str("],\"foot\":");
            push_floats(&mut s, &leg.foot);
            s.push('}');
        }
        let _ = write!(s, "]}},\"frames\":{{\"count\":{},\"t\":", self.times.len());
        push_ints(&mut s, self.times.iter().map(|&t| q_time(t)));
        s.push_str(",\"base\":");
        push_ints(&mut s, self.base.iter().flatten().copied());
        s.push_str(",\"q\":");
        push_ints(&mut s, self.q.iter().flatten().copied());
        s.push_str(",\"force\":");
        push_ints(&mut s, self.forces.iter().flatten().copied());
        s.push_str(",\"mode\":");
        push_ints(&mut s, self.modes.iter().map(|&m| i64::from(m)));
        s.push_str(",\"com\":");
        push_ints(&mut s, self.com.iter().flatten().copied());
        s.push_str(",\"push\":");
        push_ints(
            &mut s,
            self.pushes
                .iter()
                .flat_map(|(k, f)| [*k as i64, f[0], f[1], f[2]]),
        );
        s.push_str("},\"plans\":[");
        let mut order: Vec<usize> = (0..self.plans.len()).collect();
        order.sort_by(|&a, &b| self.plans[a].0.total_cmp(&self.plans[b].0));
        for (i, &p) in order.iter().enumerate() {
            if i > 0 {
                s.push(',');
            }
            let (t, points) = &self.plans[p];
            let _ = write!(s, "{{\"t\":{},\"com\":", q_time(*t));
            push_ints(&mut s, points.iter().flatten().copied());
            s.push('}');
        }
        s.push_str("]}");
        s
    }

    /// The whole page: markup, style, the data and the drawing script, in one string.
    pub fn to_html(&self) -> String {
        let json = self.to_json();
        let mut s = String::with_capacity(json.len() + SCRIPT.len() + STYLE.len() + 4096);
        s.push_str("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n");
        s.push_str("<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n");
        s.push_str("<meta name=\"generator\" content=\"ocs-viewer\">\n<title>");
        html_escape(&mut s, &self.title);
        s.push_str("</title>\n<style>\n");
        s.push_str(STYLE);
        s.push_str("</style>\n</head>\n<body>\n");
        s.push_str(BODY);
        s.push_str("<script type=\"application/json\" id=\"ocs-data\">");
        s.push_str(&json);
        s.push_str("</script>\n<script>\n");
        s.push_str(SCRIPT);
        s.push_str("</script>\n</body>\n</html>\n");
        s
    }

    /// Writes [`Replay::to_html`] to `path` (creating its directory if needed).
    pub fn write_html(&self, path: impl AsRef<Path>) -> Result<(), ReplayError> {
        let path = path.as_ref();
        let io = |source| ReplayError::Io {
            path: path.to_path_buf(),
            source,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        std::fs::write(path, self.to_html()).map_err(io)
    }
}

/// The page's style sheet.
const STYLE: &str = include_str!("viewer.css");
/// The page's markup (controls, readout, status), before the data and the script.
const BODY: &str = include_str!("viewer.html");
/// The page's drawing and control code.
const SCRIPT: &str = include_str!("viewer.js");

fn push_f64(s: &mut String, v: f64) {
    // Robot constants to a micrometre; Display gives the shortest round-trip form.
    let r = (v * 1e6).round() / 1e6;
    let _ = write!(s, "{}", if r == 0.0 { 0.0 } else { r });
}

fn push_floats(s: &mut String, v: &[f64]) {
    s.push('[');
    for (i, x) in v.iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        push_f64(s, *x);
    }
    s.push(']');
}

fn push_ints(s: &mut String, v: impl Iterator<Item = i64>) {
    s.push('[');
    for (i, x) in v.enumerate() {
        if i > 0 {
            s.push(',');
        }
        let _ = write!(s, "{x}");
    }
    s.push(']');
}

/// A JSON string literal that is also safe inside a `<script>` element (`<` escaped).
fn json_string(s: &mut String, v: &str) {
    s.push('"');
    for c in v.chars() {
        match c {
            '"' => s.push_str("\\\""),
            '\\' => s.push_str("\\\\"),
            '<' => s.push_str("\\u003c"),
            c if (c as u32) < 0x20 => {
                let _ = write!(s, "\\u{:04x}", c as u32);
            }
            c => s.push(c),
        }
    }
    s.push('"');
}

fn html_escape(s: &mut String, v: &str) {
    for c in v.chars() {
        match c {
            '<' => s.push_str("&lt;"),
            '>' => s.push_str("&gt;"),
            '&' => s.push_str("&amp;"),
            '"' => s.push_str("&quot;"),
            c => s.push(c),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_strings_cannot_close_the_script() {
        let mut s = String::new();
        json_string(&mut s, "a</script>\"\n");
        assert_eq!(s, "\"a\\u003c/script>\\\"\\u000a\"");
    }

    #[test]
    fn rejects_bad_frames() {
        let k = QuadrupedKinematics::hyq();
        let mut r = Replay::new(&k);
        let x = SVector::<f64, 24>::zeros();
        let u = SVector::<f64, 24>::zeros();
        r.push_frame(0.0, &x, &u, Mode(15), None).unwrap();
        assert!(matches!(
            r.push_frame(0.0, &x, &u, Mode(15), None),
            Err(ReplayError::TimeNotIncreasing { .. })
        ));
        let mut bad = x;
        bad[4] = f64::NAN;
        assert!(matches!(
            r.push_frame(0.1, &bad, &u, Mode(15), None),
            Err(ReplayError::NonFinite { what: "state", .. })
        ));
        assert!(matches!(
            r.push_frame(
                0.1,
                &x,
                &u,
                Mode(15),
                Some(Vector3::new(f64::INFINITY, 0.0, 0.0))
            ),
            Err(ReplayError::NonFinite { what: "push", .. })
        ));
        assert_eq!(r.frame_count(), 1);
    }
}
