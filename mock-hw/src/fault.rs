//! Fault injection: [`Fault`] (`KIND@FRAME`) and what each [`FaultKind`] does
//! to the simulated camera.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// What goes wrong. Each kind fires once, at the exposure request whose
/// 0-based index since the rig was created is [`Fault::at_frame`], unless it
/// says it persists.
///
/// Exposure requests are counted rig-wide: every software trigger, every
/// hardware pulse that reaches a camera started in hardware mode, and every
/// free-run grab. As long as the camera was opened once and no trigger was
/// ignored, the index equals the [`Frame::frame_id`](lamina_drivers::Frame::frame_id)
/// the exposure gets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FaultKind {
    /// `drop`: the exposure happens (the frame counter increments and the
    /// sensor is busy for it) but the frame is never delivered. A `grab`
    /// waiting for it times out; the next delivered frame shows a gap in
    /// `frame_id`.
    Drop,
    /// `stale`: the delivered frame shows the pattern that was on the mirror
    /// *before* the last `show` (a one-pattern lag), with a normal counter
    /// and timestamp.
    Stale,
    /// `timeout`: the frame is late. It is held back: a `grab` waiting for it
    /// times out (the frame stays queued), and it is only delivered once a
    /// later exposure has been requested, by the next `grab`. The consumer
    /// then receives the old frame (its own `frame_id`, timestamp and image)
    /// where it expected the new one, followed by the new one.
    Timeout,
    /// `disconnect`: from that exposure request on, every camera call
    /// (including that trigger) fails with
    /// [`DriverError::Disconnected`](lamina_drivers::DriverError::Disconnected).
    /// Persists, also across re-opening the camera.
    Disconnect,
    /// `ignore-trigger`: the trigger is accepted but ignored: no exposure, no
    /// counter increment, so the `grab` waiting for it times out.
    IgnoreTrigger,
    /// `slow`: from that exposure on, readout takes 20× longer. Persists.
    Slow,
    /// `shift`: from that exposure on, the camera sees everything displaced
    /// by [`FaultKind::SHIFT_PX`] camera px in +x (the image content moves
    /// right), as if the camera had been knocked relative to the projector
    /// after the rig was aligned: camera pixel `(x, y)` sees what pixel
    /// `(x − SHIFT_PX, y)` saw before, and the columns the shift uncovers
    /// see beyond the projector's field (dark). Counters, timing and the
    /// other faults are unaffected. Persists, also across re-opening the
    /// camera; [`MockRig::camera_to_projector`](crate::MockRig::camera_to_projector)
    /// (the ground truth) includes it once it has fired.
    Shift,
}

impl FaultKind {
    /// Every kind, in the order of the help text.
    pub const ALL: [FaultKind; 7] = [
        FaultKind::Drop,
        FaultKind::Stale,
        FaultKind::Timeout,
        FaultKind::Disconnect,
        FaultKind::IgnoreTrigger,
        FaultKind::Slow,
        FaultKind::Shift,
    ];

    /// Readout slow-down factor of [`FaultKind::Slow`].
    pub const SLOW_FACTOR: u64 = 20;

    /// How far [`FaultKind::Shift`] moves the camera's image, camera px in
    /// +x. On a camera of the projector's size that is ten times the
    /// default drift threshold (0.3 projector px), and inside the range the
    /// drift check measures exactly (a quarter of its default 16 px phase
    /// period).
    pub const SHIFT_PX: f64 = 3.0;

    /// The CLI name (`drop`, `ignore-trigger`, …).
    pub fn name(&self) -> &'static str {
        match self {
            FaultKind::Drop => "drop",
            FaultKind::Stale => "stale",
            FaultKind::Timeout => "timeout",
            FaultKind::Disconnect => "disconnect",
            FaultKind::IgnoreTrigger => "ignore-trigger",
            FaultKind::Slow => "slow",
            FaultKind::Shift => "shift",
        }
    }

    /// Whether the fault stays in force after the exposure it fires at.
    pub fn persists(&self) -> bool {
        matches!(
            self,
            FaultKind::Disconnect | FaultKind::Slow | FaultKind::Shift
        )
    }

    /// Comma-separated list of the kind names, for help texts.
    pub fn names() -> String {
        Self::ALL.map(|k| k.name()).join(", ")
    }
}

impl fmt::Display for FaultKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One injected fault: `kind` at the 0-based exposure request `at_frame`.
///
/// The string form is `KIND@FRAME` (`drop@20`, `ignore-trigger@7`), which is
/// also its serde form.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Fault {
    /// What goes wrong.
    pub kind: FaultKind,
    /// The 0-based exposure request count (since the rig was created) at
    /// which it fires.
    pub at_frame: u64,
}

impl Fault {
    /// `kind` at exposure request `at_frame`.
    pub fn new(kind: FaultKind, at_frame: u64) -> Self {
        Self { kind, at_frame }
    }

    /// Whether this fault acts on exposure request `index`: exactly there,
    /// or from there on for persistent kinds.
    pub fn applies_at(&self, index: u64) -> bool {
        if self.kind.persists() {
            index >= self.at_frame
        } else {
            index == self.at_frame
        }
    }

    /// Parses a comma-separated list (`drop@20,slow@3`); empty gives none.
    pub fn parse_list(s: &str) -> Result<Vec<Fault>, FaultParseError> {
        s.split(',')
            .map(str::trim)
            .filter(|p| !p.is_empty())
            .map(str::parse)
            .collect()
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}@{}", self.kind, self.at_frame)
    }
}

/// A fault string that does not parse; the message lists the kinds.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error(
    "bad fault '{input}': {reason}; a fault is KIND@FRAME, KIND one of {kinds} and FRAME the 0-based exposure count (e.g. drop@20)",
    kinds = FaultKind::names()
)]
pub struct FaultParseError {
    /// The string as given.
    pub input: String,
    /// What is wrong with it.
    pub reason: String,
}

impl FromStr for Fault {
    type Err = FaultParseError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |reason: String| FaultParseError {
            input: s.to_string(),
            reason,
        };
        let (kind, frame) = s
            .trim()
            .split_once('@')
            .ok_or_else(|| bad("no '@'".into()))?;
        let kind = FaultKind::ALL
            .into_iter()
            .find(|k| k.name() == kind)
            .ok_or_else(|| bad(format!("unknown kind '{kind}'")))?;
        let at_frame = frame
            .parse()
            .map_err(|_| bad(format!("frame '{frame}' is not a non-negative integer")))?;
        Ok(Self { kind, at_frame })
    }
}

impl TryFrom<String> for Fault {
    type Error = FaultParseError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<Fault> for String {
    fn from(f: Fault) -> String {
        f.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_kind_and_round_trips() {
        for kind in FaultKind::ALL {
            let s = format!("{}@17", kind.name());
            let f: Fault = s.parse().unwrap();
            assert_eq!(f, Fault::new(kind, 17));
            assert_eq!(f.to_string(), s);
        }
        assert_eq!(
            "ignore-trigger@7".parse::<Fault>().unwrap(),
            Fault::new(FaultKind::IgnoreTrigger, 7)
        );
        assert_eq!(
            Fault::parse_list("drop@20, slow@3,").unwrap(),
            vec![
                Fault::new(FaultKind::Drop, 20),
                Fault::new(FaultKind::Slow, 3)
            ]
        );
        assert!(Fault::parse_list("").unwrap().is_empty());
    }

    #[test]
    fn bad_strings_say_what_is_wrong_and_list_the_kinds() {
        for (input, reason) in [
            ("drop", "no '@'"),
            ("explode@3", "unknown kind 'explode'"),
            ("drop@-1", "frame '-1'"),
            ("drop@x", "frame 'x'"),
            ("@4", "unknown kind ''"),
            ("Drop@4", "unknown kind 'Drop'"),
        ] {
            let err = input.parse::<Fault>().unwrap_err();
            let msg = err.to_string();
            assert!(msg.contains(reason), "{input}: {msg}");
            assert!(msg.contains(&format!("'{input}'")), "{msg}");
            assert!(
                msg.contains("drop, stale, timeout, disconnect, ignore-trigger, slow, shift"),
                "{msg}"
            );
        }
        assert!(Fault::parse_list("drop@1,bogus").is_err());
    }

    #[test]
    fn persistence() {
        let d = Fault::new(FaultKind::Disconnect, 3);
        assert!(!d.applies_at(2) && d.applies_at(3) && d.applies_at(9));
        let s = Fault::new(FaultKind::Stale, 3);
        assert!(!s.applies_at(2) && s.applies_at(3) && !s.applies_at(4));
        let b = Fault::new(FaultKind::Shift, 3);
        assert!(!b.applies_at(2) && b.applies_at(3) && b.applies_at(9));
    }

    #[test]
    fn serde_uses_the_string_form() {
        #[derive(Deserialize)]
        struct W {
            f: Vec<Fault>,
        }
        let w: W = toml::from_str("f = [\"drop@2\", \"slow@5\"]").unwrap();
        assert_eq!(w.f[1], Fault::new(FaultKind::Slow, 5));
        assert!(toml::from_str::<W>("f = [\"nope@2\"]").is_err());
    }
}
