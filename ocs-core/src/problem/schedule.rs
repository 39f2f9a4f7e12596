//! Modes and mode schedules: the predefined sequence of subsystems and their switching times.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A subsystem (mode) of a switched system.
///
/// What a mode means is the model's business: the cartpole has one, a legged robot encodes its
/// contact flags in it (bit `i` set = foot `i` in contact).
#[derive(
    Copy, Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Default, Serialize, Deserialize,
)]
pub struct Mode(pub u32);

/// Why a [`ModeSchedule`] was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ScheduleError {
    /// A schedule needs at least one mode.
    #[error("a mode schedule needs at least one mode")]
    NoModes,
    /// `I` modes need `I − 1` switching times.
    #[error("{modes} modes need {} switching times, got {events}", modes.saturating_sub(1))]
    CountMismatch {
        /// Number of modes given.
        modes: usize,
        /// Number of switching times given.
        events: usize,
    },
    /// A switching time is NaN or infinite.
    #[error("switching time {index} is not finite ({time:e})")]
    NonFinite {
        /// Index of the offending switching time.
        index: usize,
        /// Its value.
        time: f64,
    },
    /// Switching times must increase strictly.
    #[error("switching times must increase strictly: t[{index}] = {time:e} follows {previous:e}")]
    NotIncreasing {
        /// Index of the offending switching time.
        index: usize,
        /// Its value.
        time: f64,
        /// The switching time before it.
        previous: f64,
    },
    /// A schedule was asked for on a window `[t0, tf]` with a NaN or infinite end.
    #[error("the window [{t0:e}, {tf:e}] of a mode schedule must have finite ends")]
    NonFiniteWindow {
        /// Start of the window.
        t0: f64,
        /// End of the window.
        tf: f64,
    },
    /// A window holds more phases (mode intervals before merging) than a schedule is built
    /// from, e.g. a gait with microsecond phases over hours.
    #[error("the window [{t0:e}, {tf:e}] holds more than {limit} phases")]
    TooManyPhases {
        /// Start of the window.
        t0: f64,
        /// End of the window.
        tf: f64,
        /// The most phases a window may hold.
        limit: usize,
    },
    /// Phases are too short for the time resolution at this time (a gait of short phases
    /// queried very far from `t = 0`), so the schedule would lose or misorder switches.
    #[error(
        "at t = {time:e} a phase of {duration:e} s is not resolvable (time resolution \
         {resolution:e} s)"
    )]
    Unresolvable {
        /// Where.
        time: f64,
        /// The phase duration (as computed there; ≤ 0 when rounding misordered boundaries).
        duration: f64,
        /// The resolution at `time`.
        resolution: f64,
    },
}

/// A predefined mode sequence `σ_0 … σ_{I−1}` with switching times `t_1 < … < t_{I−1}`.
///
/// Mode `σ_i` is active on `[t_i, t_{i+1})`; the first mode extends to −∞ and the last to +∞, so
/// a schedule can be queried at any time and a problem's horizon `[t_0, t_f]` may start or end
/// anywhere in it. At a switching time the *new* mode is active (right-continuous).
///
/// Deserialises through [`ModeSchedule::new`], so a file cannot build a schedule `new` refuses.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ModeScheduleFile", into = "ModeScheduleFile")]
pub struct ModeSchedule {
    modes: Vec<Mode>,
    event_times: Vec<f64>,
}

/// The file form of a [`ModeSchedule`]: the same fields, checked by `new` on the way in.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModeScheduleFile {
    modes: Vec<Mode>,
    event_times: Vec<f64>,
}

impl TryFrom<ModeScheduleFile> for ModeSchedule {
    type Error = ScheduleError;
    fn try_from(f: ModeScheduleFile) -> Result<Self, ScheduleError> {
        ModeSchedule::new(f.modes, f.event_times)
    }
}

impl From<ModeSchedule> for ModeScheduleFile {
    fn from(s: ModeSchedule) -> Self {
        ModeScheduleFile {
            modes: s.modes,
            event_times: s.event_times,
        }
    }
}

// By hand for `clone_from`: the MPC copies a schedule into its problem every call, reusing
// the storage.
impl Clone for ModeSchedule {
    fn clone(&self) -> Self {
        Self {
            modes: self.modes.clone(),
            event_times: self.event_times.clone(),
        }
    }

    fn clone_from(&mut self, source: &Self) {
        self.modes.clone_from(&source.modes);
        self.event_times.clone_from(&source.event_times);
    }
}

impl ModeSchedule {
    /// Validates and builds a schedule: one more mode than switching times, all times finite
    /// and strictly increasing.
    pub fn new(modes: Vec<Mode>, event_times: Vec<f64>) -> Result<Self, ScheduleError> {
        Self::check(&modes, &event_times)?;
        Ok(Self { modes, event_times })
    }

    /// Rebuilds the schedule in place, reusing its storage (no allocation once it has held a
    /// schedule as long): `fill` pushes the modes and switching times into the emptied
    /// vectors, which are then checked as [`new`](Self::new) checks them. On an error (of
    /// `fill` or of the check) the schedule is left valid but meaningless: the first mode
    /// pushed (or `Mode(0)`) for all time.
    pub fn rebuild(
        &mut self,
        fill: impl FnOnce(&mut Vec<Mode>, &mut Vec<f64>) -> Result<(), ScheduleError>,
    ) -> Result<(), ScheduleError> {
        self.modes.clear();
        self.event_times.clear();
        let result = fill(&mut self.modes, &mut self.event_times)
            .and_then(|()| Self::check(&self.modes, &self.event_times));
        if result.is_err() {
            self.modes.truncate(1);
            if self.modes.is_empty() {
                self.modes.push(Mode(0));
            }
            self.event_times.clear();
        }
        result
    }

    fn check(modes: &[Mode], event_times: &[f64]) -> Result<(), ScheduleError> {
        if modes.is_empty() {
            return Err(ScheduleError::NoModes);
        }
        if event_times.len() + 1 != modes.len() {
            return Err(ScheduleError::CountMismatch {
                modes: modes.len(),
                events: event_times.len(),
            });
        }
        for (index, &time) in event_times.iter().enumerate() {
            if !time.is_finite() {
                return Err(ScheduleError::NonFinite { index, time });
            }
            if index > 0 && time <= event_times[index - 1] {
                return Err(ScheduleError::NotIncreasing {
                    index,
                    time,
                    previous: event_times[index - 1],
                });
            }
        }
        Ok(())
    }

    /// One mode, `Mode(0)`, active for all time.
    pub fn single() -> Self {
        Self::constant(Mode(0))
    }

    /// One given mode active for all time.
    pub fn constant(mode: Mode) -> Self {
        Self {
            modes: vec![mode],
            event_times: Vec::new(),
        }
    }

    /// The mode sequence.
    pub fn modes(&self) -> &[Mode] {
        &self.modes
    }

    /// The switching times.
    pub fn event_times(&self) -> &[f64] {
        &self.event_times
    }

    /// Index `i` of the mode active at `t` (`t_i ≤ t < t_{i+1}`).
    pub fn index_at(&self, t: f64) -> usize {
        self.event_times.partition_point(|&te| te <= t)
    }

    /// The mode active at `t`.
    pub fn mode_at(&self, t: f64) -> Mode {
        self.modes[self.index_at(t)]
    }

    /// The pieces of `[t0, tf]` on which one mode is active, in order:
    /// `(mode index, mode, start, end)`. Empty if `tf ≤ t0`.
    pub fn intervals(
        &self,
        t0: f64,
        tf: f64,
    ) -> impl Iterator<Item = (usize, Mode, f64, f64)> + '_ {
        let first = self.index_at(t0);
        let last = if tf > t0 {
            self.index_at_left(tf)
        } else {
            first
        };
        (first..=last).filter_map(move |i| {
            let start = if i == first {
                t0
            } else {
                self.event_times[i - 1]
            };
            let end = if i == last { tf } else { self.event_times[i] };
            (end > start).then_some((i, self.modes[i], start, end))
        })
    }

    /// Switching times strictly inside `(t0, tf)`.
    pub fn events_within(&self, t0: f64, tf: f64) -> impl Iterator<Item = f64> + '_ {
        self.event_times
            .iter()
            .copied()
            .filter(move |&te| te > t0 && te < tf)
    }

    /// Index of the mode active just before `t` (left limit).
    fn index_at_left(&self, t: f64) -> usize {
        self.event_times.partition_point(|&te| te < t)
    }
}

impl Default for ModeSchedule {
    fn default() -> Self {
        Self::single()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rebuild_checks_as_new_does_and_always_leaves_a_valid_schedule() {
        let mut s = ModeSchedule::new(vec![Mode(1), Mode(2), Mode(3)], vec![1.0, 2.0]).unwrap();
        s.rebuild(|m, e| {
            m.extend([Mode(4), Mode(5)]);
            e.push(0.5);
            Ok(())
        })
        .unwrap();
        assert_eq!(
            s,
            ModeSchedule::new(vec![Mode(4), Mode(5)], vec![0.5]).unwrap()
        );
        let e = s.rebuild(|m, e| {
            m.extend([Mode(6), Mode(7), Mode(8)]);
            e.extend([1.0, 1.0]);
            Ok(())
        });
        assert!(matches!(
            e,
            Err(ScheduleError::NotIncreasing { index: 1, .. })
        ));
        assert_eq!(s, ModeSchedule::constant(Mode(6)));
        let e = s.rebuild(|_, _| Err(ScheduleError::NoModes));
        assert_eq!(e, Err(ScheduleError::NoModes));
        assert_eq!(s, ModeSchedule::single());
        // `clone_from` copies.
        let src = ModeSchedule::new(vec![Mode(1), Mode(2)], vec![3.0]).unwrap();
        s.clone_from(&src);
        assert_eq!(s, src);
    }

    #[test]
    fn rejects_each_kind_of_bad_schedule() {
        assert_eq!(
            ModeSchedule::new(vec![], vec![]),
            Err(ScheduleError::NoModes)
        );
        assert_eq!(
            ModeSchedule::new(vec![Mode(0), Mode(1)], vec![]),
            Err(ScheduleError::CountMismatch {
                modes: 2,
                events: 0
            })
        );
        assert_eq!(
            ModeSchedule::new(vec![Mode(0)], vec![1.0]),
            Err(ScheduleError::CountMismatch {
                modes: 1,
                events: 1
            })
        );
        assert!(matches!(
            ModeSchedule::new(vec![Mode(0), Mode(1)], vec![f64::NAN]),
            Err(ScheduleError::NonFinite { index: 0, .. })
        ));
        assert!(matches!(
            ModeSchedule::new(vec![Mode(0), Mode(1)], vec![f64::INFINITY]),
            Err(ScheduleError::NonFinite { index: 0, .. })
        ));
        assert_eq!(
            ModeSchedule::new(vec![Mode(0), Mode(1), Mode(2)], vec![1.0, 1.0]),
            Err(ScheduleError::NotIncreasing {
                index: 1,
                time: 1.0,
                previous: 1.0
            })
        );
        assert_eq!(
            ModeSchedule::new(vec![Mode(0), Mode(1), Mode(2)], vec![2.0, 1.0]),
            Err(ScheduleError::NotIncreasing {
                index: 1,
                time: 1.0,
                previous: 2.0
            })
        );
        let msg = ModeSchedule::new(vec![Mode(0), Mode(1)], vec![])
            .unwrap_err()
            .to_string();
        assert!(msg.contains("2 modes need 1 switching times"), "{msg}");
    }

    #[test]
    fn deserialisation_checks_like_new() {
        let ok: ModeSchedule = toml::from_str("modes = [1, 2]\nevent_times = [0.5]").unwrap();
        assert_eq!(
            ok,
            ModeSchedule::new(vec![Mode(1), Mode(2)], vec![0.5]).unwrap()
        );
        let text = toml::to_string(&ok).unwrap();
        assert_eq!(toml::from_str::<ModeSchedule>(&text).unwrap(), ok);
        for (bad, expected) in [
            ("modes = []\nevent_times = []", "at least one mode"),
            ("modes = [0]\nevent_times = [1.0]", "1 modes need 0"),
            (
                "modes = [0, 1, 2]\nevent_times = [2.0, 1.0]",
                "increase strictly",
            ),
            ("modes = [0, 1]\nevent_times = [nan]", "not finite"),
            ("modes = [0]\nevent_times = []\nx = 1", "unknown field"),
        ] {
            let e = toml::from_str::<ModeSchedule>(bad).unwrap_err().to_string();
            assert!(e.contains(expected), "{bad}: {e}");
        }
    }

    #[test]
    fn active_mode_is_right_continuous() {
        let s = ModeSchedule::new(vec![Mode(3), Mode(5), Mode(3)], vec![1.0, 2.0]).unwrap();
        assert_eq!(s.mode_at(-10.0), Mode(3));
        assert_eq!(s.mode_at(0.999), Mode(3));
        assert_eq!(s.mode_at(1.0), Mode(5));
        assert_eq!(s.index_at(1.5), 1);
        assert_eq!(s.mode_at(2.0), Mode(3));
        assert_eq!(s.index_at(100.0), 2);
    }

    #[test]
    fn intervals_cover_the_horizon_exactly() {
        let s = ModeSchedule::new(vec![Mode(0), Mode(1), Mode(2)], vec![1.0, 2.0]).unwrap();
        let v: Vec<_> = s.intervals(0.5, 2.0).collect();
        assert_eq!(v, vec![(0, Mode(0), 0.5, 1.0), (1, Mode(1), 1.0, 2.0)]);
        let v: Vec<_> = s.intervals(1.0, 3.0).collect();
        assert_eq!(v, vec![(1, Mode(1), 1.0, 2.0), (2, Mode(2), 2.0, 3.0)]);
        let v: Vec<_> = s.intervals(1.2, 1.8).collect();
        assert_eq!(v, vec![(1, Mode(1), 1.2, 1.8)]);
        assert_eq!(s.intervals(1.0, 1.0).count(), 0);
        assert_eq!(s.events_within(1.0, 3.0).collect::<Vec<_>>(), vec![2.0]);
    }
}
