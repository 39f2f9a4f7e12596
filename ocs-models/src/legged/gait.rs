//! Gaits as data: contact flags, periodic phase cycles, and gait schedules that expand into the
//! [`ModeSchedule`] of an optimal control problem.
//!
//! # Modes
//! A mode of the legged models is the set of feet in contact: [`Mode`]`(bits)` with bit `i` set
//! when leg `i` is in contact, legs ordered LF (bit 0), RF (bit 1), LH (bit 2), RH (bit 3)
//! ([`Leg::index`]). So `Mode(15)` is four-leg stance, `Mode(0b1001) = Mode(9)` the trot phase
//! with LF and RH on the ground, `Mode(0b0110) = Mode(6)` the other trot phase, `Mode(0)`
//! flight. Bits above bit 3 are ignored. [`ContactFlags`] converts both ways.
//!
//! # Gaits
//! A [`Gait`] is a cycle of phases `(contact flags, duration)`, repeated forever. A
//! [`GaitSchedule`] places gaits on the time axis: a list of segments `(start_k, gait_k)` with
//! strictly increasing starts. Segment `k` runs its gait from phase 0 at `start_k` until
//! `start_{k+1}` (cutting the last cycle short there); the first segment also extends
//! periodically to `−∞`, the last to `+∞`, so every time has a phase. A phase offset is a start
//! time: a gait at fraction `φ` of its cycle at time `t` starts at `t − φ T`.
//!
//! At a phase boundary the new phase is active (right-continuous), as in [`ModeSchedule`].
//! [`GaitSchedule::mode_schedule`] expands the phases overlapping a window `[t0, tf]` into
//! modes and switching times: the first mode is the one active at `t0` (its phase may have
//! started before `t0`), switching times are the phase boundaries strictly inside `(t0, tf)`,
//! and consecutive phases with equal contact flags merge into one mode. Boundaries within
//! `1e-9·max(1, |t|)` of `t0` or `tf` count as the window's ends, so that a window from or to
//! a computed switching time (`0.2 + 0.4` is not `0.6`) has no sliver intervals.
//!
//! # Numeric range
//! Times and cycle counts are `f64` (a cycle index never saturates or wraps). The rounding
//! tolerance `1e-9·max(1, |t|)` above grows with `|t|`; where it reaches half the shortest
//! phase of a gait that switches (the trot's 0.4 s phases: `|t| > 2·10⁸ s`, about six years;
//! the standing trot's 0.05 s: `|t| > 2.5·10⁷ s`), [`GaitSchedule::mode_schedule`] fails with
//! [`ScheduleError::Unresolvable`] instead of returning a schedule that lost switches, and the
//! `f64` queries ([`GaitSchedule::phase_at`], ...) return the nearest representable answer
//! (phase and swing spans stay ordered). A window may hold at most
//! [`GaitSchedule::MAX_WINDOW_PHASES`] phases ([`ScheduleError::TooManyPhases`]; segments whose
//! phases all share one contact set count as one). [`GaitSchedule::phase_end_after`] counts
//! any number of phases without a loop over them, and saturates at `+∞` only where the
//! answer exceeds the `f64` range. (At `|t − start| / T` beyond the `f64` range, within a
//! factor `T` of `f64::MAX`, the cycle index itself is `±∞` and so are the answers.)
//!
//! The model looks up each swing leg's current swing interval (lift-off and touch-down times)
//! with [`GaitSchedule::swing_interval`]; an interval may span several phases and segments.
//!
//! Gaits load from TOML, e.g. the trot shipped in `data/hyq/gaits/trot.toml`:
//!
//! ```toml
//! [[phases]]
//! contacts = ["lf", "rh"]
//! duration = 0.4
//!
//! [[phases]]
//! contacts = ["rf", "lh"]
//! duration = 0.4
//! ```

use super::kinematics::Leg;
use ocs_core::{Mode, ModeSchedule, ScheduleError};
use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

/// Why a gait or gait schedule was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GaitError {
    /// A gait needs at least one phase.
    #[error("a gait needs at least one phase")]
    NoPhases,
    /// A phase duration is not finite and positive.
    #[error("phase {index} has duration {duration:e}; durations must be finite and positive")]
    InvalidDuration {
        /// Index of the phase in its gait.
        index: usize,
        /// The duration given.
        duration: f64,
    },
    /// The phase durations sum to infinity (each is finite, their sum is not).
    #[error("the phase durations sum to {sum:e}; a gait cycle must have a finite duration")]
    InfiniteCycle {
        /// The sum, `+∞`.
        sum: f64,
    },
    /// A leg is listed twice in one phase's contacts.
    #[error("leg {0} is listed twice in one phase's contacts")]
    DuplicateLeg(Leg),
    /// A gait segment starts at a non-finite time.
    #[error("gait segment {index} starts at {start:e}; start times must be finite")]
    NonFiniteStart {
        /// Index of the segment.
        index: usize,
        /// Its start time.
        start: f64,
    },
    /// Gait segments must start at strictly increasing times.
    #[error(
        "gait segment {index} starts at {start:e}, not after the previous one at {previous:e}"
    )]
    StartNotIncreasing {
        /// Index of the segment.
        index: usize,
        /// Its start time.
        start: f64,
        /// Start of the segment before it.
        previous: f64,
    },
    /// The TOML text does not describe a gait.
    #[error("gait TOML: {0}")]
    Toml(String),
    /// A gait file could not be read.
    #[error("cannot read gait file {path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        message: String,
    },
}

/// Which feet are in contact, LF, RF, LH, RH; the meaning of a [`Mode`] (bit `i` = leg `i`).
///
/// In TOML a list of the legs in contact, e.g. `["lf", "rh"]` (`[]` is flight).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "Vec<LegName>", into = "Vec<LegName>")]
pub struct ContactFlags(pub [bool; 4]);

impl ContactFlags {
    /// All four feet in contact (`Mode(15)`).
    pub const STANCE: Self = Self([true; 4]);
    /// No foot in contact (`Mode(0)`).
    pub const FLIGHT: Self = Self([false; 4]);

    /// Flags with exactly the given legs in contact.
    pub fn from_legs(legs: &[Leg]) -> Self {
        let mut f = [false; 4];
        for leg in legs {
            f[leg.index()] = true;
        }
        Self(f)
    }

    /// The flags of a mode: bit `i` of `mode.0` is leg `i` (higher bits ignored).
    pub const fn from_mode(mode: Mode) -> Self {
        let b = mode.0;
        Self([b & 1 != 0, b & 2 != 0, b & 4 != 0, b & 8 != 0])
    }

    /// The mode: `Σ_i 2^i [leg i in contact]`.
    pub const fn mode(self) -> Mode {
        let f = self.0;
        Mode(f[0] as u32 | (f[1] as u32) << 1 | (f[2] as u32) << 2 | (f[3] as u32) << 3)
    }

    /// Whether leg `leg` is in contact.
    pub const fn in_contact(self, leg: Leg) -> bool {
        self.0[leg.index()]
    }

    /// Number of feet in contact.
    pub fn stance_count(self) -> usize {
        self.0.iter().filter(|&&c| c).count()
    }

    /// The legs in contact, in leg order.
    pub fn stance_legs(self) -> impl Iterator<Item = Leg> {
        Leg::ALL.into_iter().filter(move |l| self.in_contact(*l))
    }
}

impl From<Mode> for ContactFlags {
    fn from(mode: Mode) -> Self {
        Self::from_mode(mode)
    }
}

impl From<ContactFlags> for Mode {
    fn from(flags: ContactFlags) -> Self {
        flags.mode()
    }
}

/// A leg's name in gait files.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
enum LegName {
    Lf,
    Rf,
    Lh,
    Rh,
}

impl LegName {
    fn leg(self) -> Leg {
        match self {
            LegName::Lf => Leg::Lf,
            LegName::Rf => Leg::Rf,
            LegName::Lh => Leg::Lh,
            LegName::Rh => Leg::Rh,
        }
    }
}

impl TryFrom<Vec<LegName>> for ContactFlags {
    type Error = GaitError;
    fn try_from(names: Vec<LegName>) -> Result<Self, GaitError> {
        let mut f = [false; 4];
        for n in names {
            let leg = n.leg();
            if f[leg.index()] {
                return Err(GaitError::DuplicateLeg(leg));
            }
            f[leg.index()] = true;
        }
        Ok(Self(f))
    }
}

impl From<ContactFlags> for Vec<LegName> {
    fn from(c: ContactFlags) -> Self {
        [LegName::Lf, LegName::Rf, LegName::Lh, LegName::Rh]
            .into_iter()
            .zip(c.0)
            .filter_map(|(n, on)| on.then_some(n))
            .collect()
    }
}

/// One phase of a gait: which feet are in contact, and for how long.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaitPhase {
    /// Feet in contact during the phase.
    pub contacts: ContactFlags,
    /// Duration \[s\], finite and positive.
    pub duration: f64,
}

impl GaitPhase {
    /// A phase with the given legs in contact.
    pub fn new(stance_legs: &[Leg], duration: f64) -> Self {
        Self {
            contacts: ContactFlags::from_legs(stance_legs),
            duration,
        }
    }
}

/// The file form of a gait.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GaitFile {
    phases: Vec<GaitPhase>,
}

/// A periodic gait: a cycle of phases repeated forever (see the [module docs](self)).
///
/// Validated on construction and on deserialisation: at least one phase, every duration finite
/// and positive, and a finite cycle duration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "GaitFile", into = "GaitFile")]
pub struct Gait {
    phases: Vec<GaitPhase>,
    /// `ends[j] = Σ_{i ≤ j} duration_i`: end of phase `j` relative to the cycle start.
    ends: Vec<f64>,
}

impl TryFrom<GaitFile> for Gait {
    type Error = GaitError;
    fn try_from(f: GaitFile) -> Result<Self, GaitError> {
        Gait::new(f.phases)
    }
}

impl From<Gait> for GaitFile {
    fn from(g: Gait) -> Self {
        GaitFile { phases: g.phases }
    }
}

use Leg::{Lf, Lh, Rf, Rh};

impl Gait {
    /// Validates and builds a gait from its phases.
    pub fn new(phases: Vec<GaitPhase>) -> Result<Self, GaitError> {
        if phases.is_empty() {
            return Err(GaitError::NoPhases);
        }
        let mut ends = Vec::with_capacity(phases.len());
        let mut acc = 0.0;
        for (index, p) in phases.iter().enumerate() {
            if !(p.duration.is_finite() && p.duration > 0.0) {
                return Err(GaitError::InvalidDuration {
                    index,
                    duration: p.duration,
                });
            }
            acc += p.duration;
            if !acc.is_finite() {
                return Err(GaitError::InfiniteCycle { sum: acc });
            }
            ends.push(acc);
        }
        Ok(Self { phases, ends })
    }

    /// Builds a built-in gait from phases known to be valid.
    fn builtin(phases: &[(&[Leg], f64)]) -> Self {
        let phases = phases.iter().map(|(l, d)| GaitPhase::new(l, *d)).collect();
        // The built-in phase lists are non-empty with positive durations (unit tested).
        Self::new(phases).unwrap_or_else(|_| unreachable!("built-in gaits are valid"))
    }

    /// Four-leg stance: one phase of 0.4 s (the cycle length only matters for
    /// [`GaitSchedule::phase_end_after`]). `data/hyq/gaits/stance.toml`.
    pub fn stance() -> Self {
        Self::builtin(&[(&[Lf, Rf, Lh, Rh], 0.4)])
    }

    /// Trot: diagonal pairs LF-RH and RF-LH in contact in turn, 0.4 s each (the paper,
    /// section IV-A). `data/hyq/gaits/trot.toml`.
    pub fn trot() -> Self {
        Self::builtin(&[(&[Lf, Rh], 0.4), (&[Rf, Lh], 0.4)])
    }

    /// Standing trot: the trot with short four-leg stance phases between the diagonal pairs:
    /// LF-RH 0.25 s, stance 0.05 s, RF-LH 0.25 s, stance 0.05 s (OCS2's `standing_trot`).
    /// `data/hyq/gaits/standing_trot.toml`.
    pub fn standing_trot() -> Self {
        Self::builtin(&[
            (&[Lf, Rh], 0.25),
            (&[Lf, Rf, Lh, Rh], 0.05),
            (&[Rf, Lh], 0.25),
            (&[Lf, Rf, Lh, Rh], 0.05),
        ])
    }

    /// Pace: the lateral pairs LF-LH and RF-RH in contact in turn, 0.3 s each.
    /// `data/hyq/gaits/pace.toml`.
    pub fn pace() -> Self {
        Self::builtin(&[(&[Lf, Lh], 0.3), (&[Rf, Rh], 0.3)])
    }

    /// Bound: the front pair LF-RF and the hind pair LH-RH in contact in turn, 0.3 s each.
    /// `data/hyq/gaits/bound.toml`.
    pub fn bound() -> Self {
        Self::builtin(&[(&[Lf, Rf], 0.3), (&[Lh, Rh], 0.3)])
    }

    /// Static walk: one leg swings at a time, in the order LH, LF, RH, RF, 0.3 s each, three
    /// feet always on the ground (OCS2's `static_walk`). `data/hyq/gaits/static_walk.toml`.
    pub fn static_walk() -> Self {
        Self::builtin(&[
            (&[Lf, Rf, Rh], 0.3),
            (&[Rf, Lh, Rh], 0.3),
            (&[Lf, Rf, Lh], 0.3),
            (&[Lf, Lh, Rh], 0.3),
        ])
    }

    /// The phases of one cycle.
    pub fn phases(&self) -> &[GaitPhase] {
        &self.phases
    }

    /// Cycle duration `T = Σ durations` \[s\].
    pub fn cycle_duration(&self) -> f64 {
        self.ends[self.ends.len() - 1]
    }

    /// Parses a gait from TOML (`[[phases]]` tables with `contacts` and `duration`).
    pub fn from_toml_str(text: &str) -> Result<Self, GaitError> {
        toml::from_str(text).map_err(|e| GaitError::Toml(e.to_string()))
    }

    /// Reads a gait TOML file.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self, GaitError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| GaitError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text)
    }

    /// The gait as TOML text (parses back to an equal gait).
    pub fn to_toml_string(&self) -> String {
        // Serialising plain tables of strings and floats cannot fail.
        toml::to_string(self).unwrap_or_else(|e| unreachable!("gait serialises: {e}"))
    }

    /// Whether every phase has the same contacts (then the gait never switches mode).
    fn is_uniform(&self) -> bool {
        self.phases
            .iter()
            .all(|p| p.contacts == self.phases[0].contacts)
    }

    /// Start of phase `j` relative to the cycle start.
    fn phase_start(&self, j: usize) -> f64 {
        if j == 0 {
            0.0
        } else {
            self.ends[j - 1]
        }
    }
}

/// A gait placed on the time axis from `start` on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaitSegment {
    /// Time at which phase 0 of the gait's first cycle begins \[s\].
    pub start: f64,
    /// The gait.
    pub gait: Gait,
}

/// The file form of a gait schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GaitScheduleFile {
    segments: Vec<GaitSegment>,
}

/// Gaits on the time axis: segments `(start_k, gait_k)` (see the [module docs](self)).
///
/// Plain data; the legged models hold one in an `Arc` and the MPC replaces it every cycle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "GaitScheduleFile", into = "GaitScheduleFile")]
pub struct GaitSchedule {
    segments: Vec<GaitSegment>,
}

impl TryFrom<GaitScheduleFile> for GaitSchedule {
    type Error = GaitError;
    fn try_from(f: GaitScheduleFile) -> Result<Self, GaitError> {
        GaitSchedule::new(f.segments)
    }
}

impl From<GaitSchedule> for GaitScheduleFile {
    fn from(s: GaitSchedule) -> Self {
        GaitScheduleFile {
            segments: s.segments,
        }
    }
}

/// The phase active at a time: its contact flags and its (possibly cut) time span.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActivePhase {
    /// Feet in contact.
    pub contacts: ContactFlags,
    /// Start of the phase \[s\].
    pub start: f64,
    /// End of the phase \[s\].
    pub end: f64,
}

/// A phase on the time axis: phase `index` of cycle `cycle` of segment `seg`.
///
/// The cycle is an integer-valued `f64`: it cannot overflow or saturate far from the
/// segment start (beyond 2⁵³ cycles consecutive cycles are no longer distinct, see the
/// [module docs](self#numeric-range)).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Cursor {
    seg: usize,
    cycle: f64,
    index: usize,
}

impl Default for GaitSchedule {
    /// Four-leg stance for all time.
    fn default() -> Self {
        Self {
            segments: vec![GaitSegment {
                start: 0.0,
                gait: Gait::stance(),
            }],
        }
    }
}

impl GaitSchedule {
    /// The most phases [`mode_schedule`](Self::mode_schedule) walks through in one window
    /// (2²⁰ ≈ 10⁶, e.g. 14 hours of 0.05 s phases); more give
    /// [`ScheduleError::TooManyPhases`]. Segments whose phases all have the same contacts
    /// count as one phase.
    pub const MAX_WINDOW_PHASES: usize = 1 << 20;

    /// Validates and builds a schedule: at least one segment, finite strictly increasing
    /// starts.
    pub fn new(segments: Vec<GaitSegment>) -> Result<Self, GaitError> {
        if segments.is_empty() {
            return Err(GaitError::NoPhases);
        }
        for (index, s) in segments.iter().enumerate() {
            if !s.start.is_finite() {
                return Err(GaitError::NonFiniteStart {
                    index,
                    start: s.start,
                });
            }
            if index > 0 && s.start <= segments[index - 1].start {
                return Err(GaitError::StartNotIncreasing {
                    index,
                    start: s.start,
                    previous: segments[index - 1].start,
                });
            }
        }
        Ok(Self { segments })
    }

    /// One gait for all time, with phase 0 of a cycle starting at `start` (and every cycle
    /// duration before and after it).
    pub fn periodic(gait: Gait, start: f64) -> Result<Self, GaitError> {
        Self::new(vec![GaitSegment { start, gait }])
    }

    /// One gait for all time, at fraction `phase ∈ [0, 1)` of its cycle at time `t`: the
    /// [`periodic`](Self::periodic) schedule starting at `t − phase · T`.
    pub fn periodic_at_phase(gait: Gait, t: f64, phase: f64) -> Result<Self, GaitError> {
        let start = t - phase * gait.cycle_duration();
        Self::periodic(gait, start)
    }

    /// Appends a segment: `gait` from phase 0 at `start`, cutting the schedule there.
    pub fn then(mut self, start: f64, gait: Gait) -> Result<Self, GaitError> {
        self.segments.push(GaitSegment { start, gait });
        Self::new(self.segments)
    }

    /// The segments.
    pub fn segments(&self) -> &[GaitSegment] {
        &self.segments
    }

    /// Parses a schedule from TOML (`[[segments]]` tables with `start` and a `gait` holding
    /// `[[segments.gait.phases]]`).
    pub fn from_toml_str(text: &str) -> Result<Self, GaitError> {
        toml::from_str(text).map_err(|e| GaitError::Toml(e.to_string()))
    }

    /// The schedule as TOML text.
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| unreachable!("gait schedule serialises: {e}"))
    }

    fn seg_begin(&self, s: usize) -> f64 {
        if s == 0 {
            f64::NEG_INFINITY
        } else {
            self.segments[s].start
        }
    }

    fn seg_end(&self, s: usize) -> f64 {
        self.segments
            .get(s + 1)
            .map_or(f64::INFINITY, |next| next.start)
    }

    fn contacts(&self, c: Cursor) -> ContactFlags {
        self.segments[c.seg].gait.phases[c.index].contacts
    }

    /// Time span of a phase, cut to its segment.
    fn span(&self, c: Cursor) -> (f64, f64) {
        let seg = &self.segments[c.seg];
        let period = seg.gait.cycle_duration();
        let base = seg.start + c.cycle * period;
        let start = base + seg.gait.phase_start(c.index);
        // The end is the next phase's start, computed the same way (exactly contiguous).
        let end = if c.index + 1 < seg.gait.phases.len() {
            base + seg.gait.ends[c.index]
        } else {
            seg.start + (c.cycle + 1.0) * period
        };
        (
            start.max(self.seg_begin(c.seg)),
            end.min(self.seg_end(c.seg)),
        )
    }

    /// The phase of segment `s` containing `t` (`start ≤ t < end`).
    fn locate_in(&self, s: usize, t: f64) -> Cursor {
        let seg = &self.segments[s];
        let period = seg.gait.cycle_duration();
        let tau = t - seg.start;
        let cycle = (tau / period).floor();
        let r = tau - cycle * period;
        let n = seg.gait.phases.len();
        let index = seg.gait.ends.partition_point(|&e| e <= r).min(n - 1);
        Cursor {
            seg: s,
            cycle,
            index,
        }
    }

    /// The phase active at `t` (right-continuous).
    fn locate(&self, t: f64) -> Cursor {
        let s = self
            .segments
            .partition_point(|g| g.start <= t)
            .saturating_sub(1);
        self.locate_in(s, t)
    }

    fn next(&self, c: Cursor) -> Cursor {
        let n = self.segments[c.seg].gait.phases.len();
        let cand = if c.index + 1 < n {
            Cursor {
                index: c.index + 1,
                ..c
            }
        } else {
            Cursor {
                cycle: c.cycle + 1.0,
                index: 0,
                ..c
            }
        };
        // (The last segment never ends, even where its times overflow to +∞.)
        if c.seg + 1 < self.segments.len() && self.raw_start(cand) >= self.seg_end(c.seg) {
            Cursor {
                seg: c.seg + 1,
                cycle: 0.0,
                index: 0,
            }
        } else {
            cand
        }
    }

    /// Start of a phase, not cut to its segment.
    fn raw_start(&self, c: Cursor) -> f64 {
        let seg = &self.segments[c.seg];
        seg.start + c.cycle * seg.gait.cycle_duration() + seg.gait.phase_start(c.index)
    }

    /// The last phase of segment `s` that starts before the next segment (`None` for the
    /// last segment, which never ends).
    fn last_in(&self, s: usize) -> Option<Cursor> {
        let end = self.segments.get(s + 1)?.start;
        let p = self.locate_in(s, end);
        Some(if self.raw_start(p) >= end {
            self.step_back(p)
        } else {
            p
        })
    }

    /// The phase before `c` in the same segment (possibly in the previous cycle).
    fn step_back(&self, c: Cursor) -> Cursor {
        if c.index > 0 {
            Cursor {
                index: c.index - 1,
                ..c
            }
        } else {
            Cursor {
                cycle: c.cycle - 1.0,
                index: self.segments[c.seg].gait.phases.len() - 1,
                ..c
            }
        }
    }

    fn prev(&self, c: Cursor) -> Cursor {
        if c.seg > 0 && c.cycle == 0.0 && c.index == 0 {
            // The phase of the previous segment that the start of this one cuts.
            let s = c.seg - 1;
            let t = self.segments[c.seg].start;
            let mut p = self.locate_in(s, t);
            if self.span(p).0 >= t {
                // `t` falls on a phase boundary of segment `s`: take the phase ending there.
                p = self.step_back(p);
            }
            return p;
        }
        self.step_back(c)
    }

    /// [`locate`](Self::locate), taking a boundary within rounding of `t` (`1e-9·max(1, |t|)`)
    /// as passed, so that windows starting at a computed switching time do not begin with a
    /// sliver of the previous phase.
    fn locate_snapped(&self, t: f64) -> Cursor {
        let c = self.locate(t);
        if self.span(c).1 - t <= snap_tolerance(t) {
            self.next(c)
        } else {
            c
        }
    }

    /// The phase active at `t` (right-continuous: at a boundary, the phase starting there).
    ///
    /// `start ≤ end` always holds: beyond the time resolution (module docs), where rounding
    /// can invert a span, it is widened to contain `t`.
    pub fn phase_at(&self, t: f64) -> ActivePhase {
        let c = self.locate(t);
        let (start, end) = widened(self.span(c), t);
        ActivePhase {
            contacts: self.contacts(c),
            start,
            end,
        }
    }

    /// Feet in contact at `t`.
    pub fn contacts_at(&self, t: f64) -> ContactFlags {
        self.contacts(self.locate(t))
    }

    /// The mode active at `t` (see the [module docs](self) for the bits).
    pub fn mode_at(&self, t: f64) -> Mode {
        self.contacts_at(t).mode()
    }

    /// End of the `n`-th phase from `t` on: `n = 1` is the end of the phase active at `t`,
    /// `n = 2` the end of the next one, and so on (`n = 0` gives `t`). Counts gait phases,
    /// not merged modes. The MPC of the paper ends its horizon at
    /// `phase_end_after(t, n + 1)` for `n` complete phases ahead.
    ///
    /// Takes time independent of `n` (whole cycles are counted, not walked): any `n` up to
    /// `usize::MAX` is fine. The answer is `+∞` only where it exceeds the `f64` range; phase
    /// counts above 2⁵³ within one segment are rounded to `f64` (see the
    /// [module docs](self#numeric-range)).
    pub fn phase_end_after(&self, t: f64, n: usize) -> f64 {
        if n == 0 {
            return t;
        }
        let mut c = self.locate_snapped(t);
        // Phases still to step over after `c`.
        let mut left = n - 1;
        loop {
            let phases = self.segments[c.seg].gait.phases.len() as f64;
            let in_segment = self.last_in(c.seg).map(|last| {
                ((last.cycle - c.cycle) * phases + last.index as f64 - c.index as f64).max(0.0)
            });
            match in_segment {
                // `left` more phases leave the segment: continue from the next one.
                Some(rest) if (left as f64) > rest => {
                    left -= rest as usize + 1;
                    c = Cursor {
                        seg: c.seg + 1,
                        cycle: 0.0,
                        index: 0,
                    };
                }
                _ => {
                    let total = c.index as f64 + left as f64;
                    let cycles = (total / phases).floor();
                    let index =
                        ((total - cycles * phases).max(0.0) as usize).min(phases as usize - 1);
                    let end = Cursor {
                        cycle: c.cycle + cycles,
                        index,
                        ..c
                    };
                    return self.span(end).1;
                }
            }
        }
    }

    /// The modes and switching times on `[t0, tf]` (see the [module docs](self)): the mode at
    /// `t0` first, then every change of contact flags strictly inside `(t0, tf)`.
    ///
    /// Fails with [`ScheduleError::NonFiniteWindow`] for a non-finite window,
    /// [`ScheduleError::TooManyPhases`] for a window of more than
    /// [`MAX_WINDOW_PHASES`](Self::MAX_WINDOW_PHASES) phases, and
    /// [`ScheduleError::Unresolvable`] where `f64` no longer separates phase boundaries.
    pub fn mode_schedule(&self, t0: f64, tf: f64) -> Result<ModeSchedule, ScheduleError> {
        let mut schedule = ModeSchedule::single();
        self.mode_schedule_into(t0, tf, &mut schedule)?;
        Ok(schedule)
    }

    /// [`mode_schedule`](Self::mode_schedule) written into `out`, reusing its storage (the
    /// MPC's horizon every call, without allocating). On an error `out` is left valid but
    /// meaningless ([`ModeSchedule::rebuild`]).
    pub fn mode_schedule_into(
        &self,
        t0: f64,
        tf: f64,
        out: &mut ModeSchedule,
    ) -> Result<(), ScheduleError> {
        if !(t0.is_finite() && tf.is_finite()) {
            return Err(ScheduleError::NonFiniteWindow { t0, tf });
        }
        out.rebuild(|modes, events| self.fill_mode_schedule(t0, tf, modes, events))
    }

    fn fill_mode_schedule(
        &self,
        t0: f64,
        tf: f64,
        modes: &mut Vec<Mode>,
        events: &mut Vec<f64>,
    ) -> Result<(), ScheduleError> {
        let mut c = self.locate_snapped(t0);
        modes.push(self.contacts(c).mode());
        if tf > t0 {
            let end = tf - snap_tolerance(tf);
            let resolution = 2.0 * snap_tolerance(t0.abs().max(tf.abs()));
            let resolvable = |seg: usize| {
                let gait = &self.segments[seg].gait;
                let shortest = gait
                    .phases
                    .iter()
                    .map(|p| p.duration)
                    .fold(f64::MAX, f64::min);
                if gait.is_uniform() || shortest > resolution {
                    Ok(())
                } else {
                    Err(ScheduleError::Unresolvable {
                        time: t0,
                        duration: shortest,
                        resolution,
                    })
                }
            };
            resolvable(c.seg)?;
            let mut previous = self.span(c).0;
            let mut walked = 0;
            loop {
                let seg = c.seg;
                if self.segments[c.seg].gait.is_uniform() {
                    // No switch inside this segment: go straight to the next one.
                    if c.seg + 1 == self.segments.len() {
                        break;
                    }
                    c = Cursor {
                        seg: c.seg + 1,
                        cycle: 0.0,
                        index: 0,
                    };
                } else {
                    c = self.next(c);
                }
                walked += 1;
                if walked > Self::MAX_WINDOW_PHASES {
                    return Err(ScheduleError::TooManyPhases {
                        t0,
                        tf,
                        limit: Self::MAX_WINDOW_PHASES,
                    });
                }
                let (start, _) = self.span(c);
                if start >= end {
                    break;
                }
                if c.seg != seg {
                    resolvable(c.seg)?;
                }
                if start <= previous {
                    return Err(ScheduleError::Unresolvable {
                        time: start,
                        duration: start - previous,
                        resolution: snap_tolerance(start),
                    });
                }
                previous = start;
                let m = self.contacts(c).mode();
                if Some(&m) != modes.last() && start > t0 {
                    modes.push(m);
                    events.push(start);
                }
            }
        }
        Ok(())
    }

    /// Lift-off and touch-down times of the swing of `leg` going on at `t`, or `None` if the
    /// leg is in contact at `t`.
    ///
    /// The interval is closed: at a touch-down time (where the schedule already reports
    /// contact) the swing that just ended is returned, and within `1e-9·max(1, |t|)` of a
    /// lift-off the swing about to start, so that a solver evaluating a swing mode at its
    /// boundaries finds its swing. A leg that never touches down (or never lifted off) gets
    /// `+∞` (`−∞`). Lift-off ≤ touch-down always holds (beyond the time resolution of the
    /// module docs, by widening an interval that rounding inverted to contain `t`).
    pub fn swing_interval(&self, leg: Leg, t: f64) -> Option<(f64, f64)> {
        let tol = snap_tolerance(t);
        let swinging = |c: Cursor| !self.contacts(c).in_contact(leg);
        let mut c = self.locate(t);
        if !swinging(c) {
            let (start, end) = self.span(c);
            let p = self.prev(c);
            let n = self.next(c);
            if t - start <= tol && swinging(p) {
                c = p;
            } else if end - t <= tol && swinging(n) {
                c = n;
            } else {
                return None;
            }
        }
        // Every phase of every segment, twice: enough to cross any segment once.
        let limit = 2 * self
            .segments
            .iter()
            .map(|s| s.gait.phases.len())
            .sum::<usize>()
            + 2;
        let (mut lift_off, mut touch_down) = self.span(c);
        let mut b = c;
        let mut found = false;
        for _ in 0..limit {
            b = self.prev(b);
            if !swinging(b) {
                found = true;
                break;
            }
            lift_off = self.span(b).0;
        }
        if !found {
            lift_off = f64::NEG_INFINITY;
        }
        let mut f = c;
        found = false;
        for _ in 0..limit {
            f = self.next(f);
            if !swinging(f) {
                found = true;
                break;
            }
            touch_down = self.span(f).1;
        }
        if !found {
            touch_down = f64::INFINITY;
        }
        Some(widened((lift_off, touch_down), t))
    }
}

/// `(a, b)`, or, when rounding far out inverted it (`a > b`), the span from `min(a, t)` to
/// `max(b, t)`.
fn widened((a, b): (f64, f64), t: f64) -> (f64, f64) {
    if a > b {
        (a.min(t), b.max(t))
    } else {
        (a, b)
    }
}

/// Phase boundaries closer than this to a query time count as reached: `1e-9·max(1, |t|)`.
fn snap_tolerance(t: f64) -> f64 {
    1e-9 * t.abs().max(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_gaits_are_valid() {
        for g in [
            Gait::stance(),
            Gait::trot(),
            Gait::standing_trot(),
            Gait::pace(),
            Gait::bound(),
            Gait::static_walk(),
        ] {
            assert!(g.cycle_duration() > 0.0);
            assert_eq!(Gait::new(g.phases().to_vec()).unwrap(), g);
        }
    }

    #[test]
    fn mode_bits() {
        assert_eq!(ContactFlags::STANCE.mode(), Mode(15));
        assert_eq!(ContactFlags::from_legs(&[Lf, Rh]).mode(), Mode(9));
        assert_eq!(ContactFlags::from_legs(&[Rf, Lh]).mode(), Mode(6));
        for b in 0..16 {
            assert_eq!(ContactFlags::from_mode(Mode(b)).mode(), Mode(b));
        }
    }

    #[test]
    fn durations_summing_to_infinity_are_refused() {
        let big = GaitPhase::new(&[Lf], f64::MAX);
        assert_eq!(
            Gait::new(vec![big, big]),
            Err(GaitError::InfiniteCycle { sum: f64::INFINITY })
        );
        let text = "[[phases]]\ncontacts = []\nduration = 1e308\n\
                    [[phases]]\ncontacts = []\nduration = 1e308\n";
        let e = Gait::from_toml_str(text).unwrap_err().to_string();
        assert!(e.contains("finite duration"), "{e}");
    }

    fn mixed() -> GaitSchedule {
        GaitSchedule::periodic(Gait::trot(), 0.1)
            .unwrap()
            .then(1.0, Gait::static_walk())
            .unwrap()
            .then(2.05, Gait::standing_trot())
            .unwrap()
    }

    #[test]
    fn phase_end_after_counts_without_walking() {
        let s = mixed();
        // Against stepping phase by phase, from before, inside and after the segments.
        for t in [-3.0, 0.1, 0.3, 0.95, 1.0, 1.7, 2.05, 2.2, 9.0] {
            let mut c = s.locate_snapped(t);
            for n in 1..40 {
                assert_eq!(s.phase_end_after(t, n), s.span(c).1, "t {t}, n {n}");
                c = s.next(c);
            }
        }
        // Any count terminates and stays finite where the answer is.
        let far = s.phase_end_after(0.0, usize::MAX);
        assert!(far.is_finite() && far > 1e18, "{far}");
        assert!(s.phase_end_after(0.0, usize::MAX / 2) <= far);
        let long = GaitSchedule::periodic(Gait::stance(), 0.0).unwrap();
        assert!(long.phase_end_after(1e300, usize::MAX).is_finite());
        let huge = Gait::new(vec![GaitPhase::new(&[Lf], 1e300)]).unwrap();
        let s = GaitSchedule::periodic(huge, 0.0).unwrap();
        assert_eq!(s.phase_end_after(0.0, usize::MAX), f64::INFINITY);
    }

    #[test]
    fn far_from_the_start_nothing_saturates_or_loops() {
        let s = mixed();
        for t in [1e15, -1e15, 1e100, -1e300, 1e307, -1e307] {
            let p = s.phase_at(t);
            assert!(p.start <= p.end, "{t}: {p:?}");
            let _ = s.swing_interval(Leg::Lf, t);
            // Beyond the resolution the answer is the nearest `f64`, up to rounding of `t`.
            let e3 = s.phase_end_after(t, 3);
            assert!(e3.is_finite() && e3 >= t - 1e-15 * t.abs(), "{t:e}: {e3:e}");
            match s.mode_schedule(t, t + 1e-3 * t.abs()) {
                Ok(_) | Err(ScheduleError::Unresolvable { .. }) => {}
                Err(ScheduleError::TooManyPhases { .. }) => {}
                Err(e) => panic!("{t:e}: {e}"),
            }
        }
        // 10⁶ s out the standing trot resolves, 10⁸ s out it does not (0.05 s phases).
        let m = s.mode_schedule(1e6, 1e6 + 0.6).unwrap();
        assert_eq!(m.modes().len(), 5, "{m:?}");
        let e = s.mode_schedule(1e8, 1e8 + 1.0).unwrap_err();
        assert!(matches!(e, ScheduleError::Unresolvable { .. }), "{e}");
        assert!(e.to_string().contains("not resolvable"), "{e}");
        for t in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let _ = s.phase_at(t);
            let _ = s.swing_interval(Leg::Rh, t);
            let _ = s.phase_end_after(t, usize::MAX);
        }
    }

    #[test]
    fn windows_are_finite_and_bounded() {
        let s = mixed();
        let e = s.mode_schedule(0.0, f64::NAN).unwrap_err();
        assert!(matches!(e, ScheduleError::NonFiniteWindow { .. }), "{e}");
        assert!(e.to_string().contains("finite ends"), "{e}");
        let e = s.mode_schedule(f64::NEG_INFINITY, 1.0).unwrap_err();
        assert!(matches!(e, ScheduleError::NonFiniteWindow { .. }), "{e}");
        let fine = Gait::new(vec![
            GaitPhase::new(&[Lf], 1e-4),
            GaitPhase::new(&[Rf], 1e-4),
        ])
        .unwrap();
        let s = GaitSchedule::periodic(fine, 0.0).unwrap();
        assert_eq!(
            s.mode_schedule(0.0, 1e3),
            Err(ScheduleError::TooManyPhases {
                t0: 0.0,
                tf: 1e3,
                limit: GaitSchedule::MAX_WINDOW_PHASES
            })
        );
        // One contact set: any window is one mode, however many phases it spans.
        let stance = Gait::new(vec![GaitPhase::new(&[Lf, Rf, Lh, Rh], 1e-9); 3]).unwrap();
        let s = GaitSchedule::periodic(stance, 0.0)
            .unwrap()
            .then(1e6, Gait::trot())
            .unwrap();
        let m = s.mode_schedule(-1e6, 1e6 + 0.5).unwrap();
        assert_eq!(m.modes(), &[Mode(15), Mode(9), Mode(6)]);
        assert_eq!(m.event_times(), &[1e6, 1e6 + 0.4]);
    }

    #[test]
    fn mode_schedule_into_reuses_storage_and_matches_mode_schedule() {
        let s = mixed();
        let mut out = ModeSchedule::single();
        for (t0, tf) in [(-3.0, 2.0), (0.1, 0.35), (5.0, 5.0), (1e6, 1e6 + 0.6)] {
            s.mode_schedule_into(t0, tf, &mut out).unwrap();
            assert_eq!(out, s.mode_schedule(t0, tf).unwrap(), "[{t0}, {tf}]");
        }
        let e = s.mode_schedule_into(1e8, 1e8 + 1.0, &mut out).unwrap_err();
        assert_eq!(Err(e), s.mode_schedule(1e8, 1e8 + 1.0));
        assert!(out.modes().len() == 1 && out.event_times().is_empty());
    }

    #[test]
    fn prev_and_next_are_inverse_across_segments() {
        let s = mixed();
        let mut c = s.locate(-3.0);
        for _ in 0..40 {
            let n = s.next(c);
            assert_eq!(s.prev(n), c, "{c:?} -> {n:?}");
            assert_eq!(s.span(c).1, s.span(n).0);
            assert!(s.span(n).1 > s.span(n).0);
            c = n;
        }
    }
}
