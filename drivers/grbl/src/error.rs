//! [`GrblError`]: the faults only a GRBL stage has, each with a stable
//! [`code`](GrblError::code) and the operator's next step
//! ([`help`](lamina_drivers::BackendError::help)). They travel inside
//! [`DriverError::Backend`], whose [`code`](DriverError::code) is theirs.
//!
//! Faults every device has (a timeout, an unplugged port, a bad selector)
//! are plain [`DriverError`]s.

use std::fmt;

use lamina_drivers::{BackendError, DriverError};

use crate::codes::{Alarm, error_meaning};

/// Why lamina does not trust the stage's position (and so refuses moves).
#[derive(Clone, Debug, PartialEq)]
pub enum Untrusted {
    /// Not homed since the port was opened (opening resets an Arduino).
    NeverHomed,
    /// The controller reset: its welcome line came unasked.
    Reset {
        /// The welcome line.
        welcome: String,
    },
    /// The controller raised an alarm.
    Alarm(Alarm),
    /// A homing cycle did not finish.
    HomingFailed,
    /// lamina reset the controller itself (to leave an alarm, or to stop).
    ResetByLamina,
}

impl fmt::Display for Untrusted {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NeverHomed => f.write_str("it has not been homed since the port was opened"),
            Self::Reset { welcome } => write!(
                f,
                "the controller reset unasked (it printed `{welcome}`: a power dip, a USB glitch or its reset button)"
            ),
            Self::Alarm(alarm) => write!(f, "the controller raised {alarm}"),
            Self::HomingFailed => f.write_str("the last homing cycle failed"),
            Self::ResetByLamina => f.write_str("lamina reset the controller"),
        }
    }
}

/// Who refused a target beyond the travel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RefusedBy {
    /// GRBL, with `error:15` (soft limits on, `$20=1`).
    Firmware,
    /// lamina, before sending (soft limits off, or within the home
    /// switches' pull-off).
    Lamina,
}

/// A fault of a GRBL stage.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GrblError {
    /// `ALARM:N`: the controller stopped and locked itself.
    #[error("{alarm} during {during}")]
    Alarm {
        /// The alarm.
        alarm: Alarm,
        /// What lamina was doing (`move`, `homing`, …).
        during: &'static str,
    },
    /// A target beyond the reachable travel.
    #[error(
        "target ({:.3}, {:.3}) mm is outside the stage's travel x {:?}, y {:?} mm ({})",
        target_mm[0], target_mm[1], reachable_mm[0], reachable_mm[1],
        match refused_by { RefusedBy::Firmware => "GRBL answered error:15, jog ignored", RefusedBy::Lamina => "not sent" }
    )]
    SoftLimit {
        /// The target, painting frame.
        target_mm: [f64; 2],
        /// Reachable `[min, max]` of x and y, painting frame.
        reachable_mm: [[f64; 2]; 2],
        /// Who refused it.
        refused_by: RefusedBy,
    },
    /// A move refused because the position is not trusted.
    #[error("move refused: the stage must be homed first, because {why}")]
    NotHomed {
        /// Why.
        why: Untrusted,
    },
    /// The controller reset during an operation (its welcome line came).
    #[error("the controller reset during {during} (it printed `{welcome}`): the position is lost")]
    Reset {
        /// What lamina was doing.
        during: &'static str,
        /// The welcome line.
        welcome: String,
    },
    /// The move ended (Idle) more than one step away from its target.
    #[error(
        "the stage stopped at ({:.3}, {:.3}) mm, not at the target ({:.3}, {:.3}) mm (tolerance one step, {:.4} mm){}",
        reached_mm[0], reached_mm[1], target_mm[0], target_mm[1], tolerance_mm,
        state_seen.as_deref().map(|s| format!("; it was {s} during the move")).unwrap_or_default()
    )]
    PositionMismatch {
        /// The target, painting frame.
        target_mm: [f64; 2],
        /// Where GRBL reports it stopped, painting frame.
        reached_mm: [f64; 2],
        /// The tolerance (one step, plus GRBL's rounding to 0.001 mm).
        tolerance_mm: f64,
        /// An unusual state seen during the move (a hold, the door).
        state_seen: Option<String>,
    },
    /// `$H` refused: `error:5`.
    #[error("homing is disabled in the controller ($22=0; GRBL answered error:5)")]
    HomingDisabled,
    /// `error:8` or `error:9`: the controller is locked (alarm, not idle).
    #[error("GRBL refused `{line}` with error:{code} ({})", error_meaning(*code))]
    Locked {
        /// The line sent.
        line: String,
        /// 8 or 9.
        code: u8,
    },
    /// Any other `error:N`.
    #[error("GRBL refused `{line}` with error:{code} ({})", error_meaning(*code))]
    Rejected {
        /// The line sent.
        line: String,
        /// The error number.
        code: u8,
    },
    /// A line longer than GRBL's line buffer, refused before sending.
    #[error("`{line}` is {} characters, more than GRBL's {} (not sent)", line.len(), crate::protocol::MAX_LINE_LEN)]
    LineTooLong {
        /// The line.
        line: String,
    },
    /// The controller's settings (`$$`) cannot drive the stage.
    #[error("unusable controller settings: {reason}")]
    Settings {
        /// What is missing or wrong.
        reason: String,
    },
}

impl GrblError {
    /// Stable machine-readable code (an HTTP error code of the daemon).
    pub fn code(&self) -> &'static str {
        match self {
            Self::Alarm { .. } => "stage_alarm",
            Self::SoftLimit { .. } => "stage_soft_limit",
            Self::NotHomed { .. } => "stage_not_homed",
            Self::Reset { .. } => "stage_reset",
            Self::PositionMismatch { .. } => "stage_position_mismatch",
            Self::HomingDisabled => "stage_homing_disabled",
            Self::Locked { .. } => "stage_locked",
            Self::Rejected { .. } | Self::LineTooLong { .. } => "stage_command_rejected",
            Self::Settings { .. } => "stage_settings",
        }
    }

    /// This error as a [`DriverError`] of `device`.
    pub fn on(self, device: &str) -> DriverError {
        DriverError::backend(device, self)
    }
}

impl BackendError for GrblError {
    fn code(&self) -> &'static str {
        GrblError::code(self)
    }

    fn help(&self) -> &str {
        match self {
            Self::Alarm { alarm, .. } => alarm.help(),
            Self::SoftLimit { .. } => {
                "choose a target inside the travel the stage reports (its limits); if the travel is wrong, correct $130/$131 in the controller"
            }
            Self::NotHomed { .. } => {
                "home the stage (it resets the controller out of an alarm first), then retry; a scan re-homes and checks its last tile before it continues"
            }
            Self::Reset { .. } => {
                "check the controller's power supply and USB cable (a ferrite, a powered hub), then home the stage and resume"
            }
            Self::PositionMismatch { .. } => {
                "something stopped the move early (a feed hold or door input, an override); check the controller's inputs, then home the stage and retry"
            }
            Self::HomingDisabled => {
                "lamina only moves a stage it has homed: fit home switches and enable homing ($22=1, and $20=1 for soft limits)"
            }
            Self::Locked { .. } => {
                "the controller is in an alarm or busy: home the stage (which clears the alarm) and retry"
            }
            Self::Rejected { code: 13, .. } => "close the safety door, then retry",
            Self::Rejected { .. } | Self::LineTooLong { .. } => {
                "this controller refuses what lamina sends: report the line and the controller's welcome line with the log"
            }
            Self::Settings { .. } => {
                "set the named settings with a serial terminal ($N=value), then reopen the stage"
            }
        }
    }
}

/// Finds the [`GrblError`] inside a [`DriverError::Backend`], if it is one.
pub fn grbl_error(error: &DriverError) -> Option<&GrblError> {
    match error {
        DriverError::Backend { source, .. } => {
            let source: &(dyn std::error::Error + 'static) = &**source;
            source.downcast_ref::<GrblError>()
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::Firmware;

    #[test]
    fn codes_are_stable_distinct_and_reachable_through_driver_error() {
        let alarm = Alarm::new(1, Firmware::Grbl);
        let errors = [
            GrblError::Alarm {
                alarm,
                during: "move",
            },
            GrblError::SoftLimit {
                target_mm: [1.0, 2.0],
                reachable_mm: [[0.0, 1.0]; 2],
                refused_by: RefusedBy::Firmware,
            },
            GrblError::NotHomed {
                why: Untrusted::NeverHomed,
            },
            GrblError::Reset {
                during: "move",
                welcome: "Grbl 1.1h ['$' for help]".into(),
            },
            GrblError::PositionMismatch {
                target_mm: [1.0, 2.0],
                reached_mm: [1.5, 2.0],
                tolerance_mm: 0.004,
                state_seen: None,
            },
            GrblError::HomingDisabled,
            GrblError::Locked {
                line: "$J=…".into(),
                code: 8,
            },
            GrblError::Rejected {
                line: "G0".into(),
                code: 20,
            },
            GrblError::Settings { reason: "r".into() },
        ];
        let mut codes: Vec<&str> = errors.iter().map(GrblError::code).collect();
        codes.sort();
        codes.dedup();
        assert_eq!(codes.len(), errors.len());
        for e in errors {
            let code = e.code();
            assert!(code.starts_with("stage_"));
            assert!(!e.help().is_empty());
            let d = e.clone().on("/dev/ttyUSB0");
            assert_eq!(d.code(), code);
            assert_eq!(grbl_error(&d), Some(&e));
            assert!(d.to_string().starts_with("/dev/ttyUSB0: "), "{d}");
        }
        let d = GrblError::Alarm {
            alarm,
            during: "move",
        }
        .on("/dev/ttyUSB0");
        assert_eq!(
            d.to_string(),
            "/dev/ttyUSB0: ALARM:1 (hard limit: a limit switch closed during motion and the controller stopped at once; the position is lost) during move"
        );
        assert!(d.help().contains("limit switch wiring"));
        assert_eq!(DriverError::Cancelled.code(), "cancelled");
    }
}
