//! What GRBL's numbered `error:N` and `ALARM:N` mean, and what an operator
//! does about each (from gnea/grbl `doc/csv/error_codes_en_US.csv` and
//! `alarm_codes_en_US.csv`, grblHAL `alarms.c`, FluidNC's `alarm_name`;
//! worded for lamina).

use std::fmt;

use crate::protocol::Firmware;

/// What GRBL means by `error:code` (codes 1–38 are Grbl 1.1's; forks add
/// more).
pub fn error_meaning(code: u8) -> &'static str {
    match code {
        1 => "a G-code word has no command letter",
        2 => "a number is missing or malformed",
        3 => "the '$' command is not recognised or supported",
        4 => "a negative value where a positive one is expected",
        5 => "homing is not enabled in the settings ($22=0)",
        6 => "the step pulse must be at least 3 µs",
        7 => "reading the EEPROM failed; the affected settings were restored to defaults",
        8 => "the '$' command needs GRBL to be Idle (it is moving, holding or in alarm)",
        9 => "G-code is locked out during an alarm or a jog",
        10 => "soft limits cannot be enabled without homing",
        11 => "the line is longer than GRBL's line buffer and was not executed",
        12 => "the setting would make the step rate exceed the maximum supported",
        13 => "the safety door is open",
        14 => "the build info or startup line is too long to store",
        15 => "the jog target is beyond the machine travel; the jog was ignored",
        16 => "the jog line has no '=' or contains G-code a jog may not",
        17 => "laser mode needs PWM output",
        20 => "unsupported or invalid G-code command in the block",
        21 => "two G-code commands of the same modal group in one block",
        22 => "the feed rate is not set",
        23 => "the G-code command needs an integer value",
        24 => "two G-code commands in the block both need axis words",
        25 => "a G-code word is repeated in the block",
        26 => "no axis words in the block for a command that needs them",
        27 => "the line number is invalid",
        28 => "the G-code command is missing a required value word",
        29 => "G59.x work coordinate systems are not supported",
        30 => "G53 is only allowed with G0 and G1",
        31 => "axis words in the block where no command uses them",
        32 => "a G2/G3 arc needs at least one in-plane axis word",
        33 => "the motion target is invalid",
        34 => "the arc radius is invalid",
        35 => "a G2/G3 arc needs at least one in-plane offset word",
        36 => "unused value words in the block",
        37 => "the G43.1 tool length offset is not on the tool length axis",
        38 => "the tool number is above the supported maximum",
        _ => "not one of Grbl 1.1's error codes (see the firmware's documentation)",
    }
}

/// An `ALARM:N` of a given firmware (numbers above 9 differ between Grbl,
/// grblHAL and FluidNC).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Alarm {
    /// The number after `ALARM:`.
    pub number: u8,
    /// The firmware that raised it.
    pub firmware: Firmware,
}

impl Alarm {
    /// An alarm of `firmware`.
    pub fn new(number: u8, firmware: Firmware) -> Self {
        Self { number, firmware }
    }

    /// What the firmware means by it.
    pub fn meaning(&self) -> &'static str {
        match (self.number, self.firmware) {
            (1, _) => {
                "hard limit: a limit switch closed during motion and the controller stopped at once; the position is lost"
            }
            (2, _) => {
                "soft limit: a G-code target beyond the machine travel; the position is retained"
            }
            (3, _) => "reset while in motion: the controller cannot vouch for the position",
            (4, _) => "probe fail: the probe was not in its expected state before the probe cycle",
            (5, _) => "probe fail: the probe did not make contact within the programmed travel",
            (6, _) => "homing fail: the homing cycle was reset",
            (7, _) => "homing fail: the safety door opened during homing",
            (8, _) => "homing fail: pulling off did not clear the limit switch",
            (9, _) => "homing fail: no limit switch found within the search distance",
            (10, Firmware::Grbl) => "homing fail: the second switch of a dual axis did not trigger",
            (10, Firmware::GrblHal) => "emergency stop asserted",
            (10, Firmware::FluidNc) => "spindle control fault",
            (11, Firmware::GrblHal) => "homing required",
            (11, Firmware::FluidNc) => "a control pin was on at start-up",
            (12, Firmware::GrblHal) => "a limit switch is engaged",
            (12, Firmware::FluidNc) => "ambiguous switch: a limit switch is engaged",
            (13, Firmware::GrblHal) => "probe protection triggered",
            (13, Firmware::FluidNc) => "hard stop",
            (14, Firmware::GrblHal) => "spindle at-speed timeout",
            (14, Firmware::FluidNc) => "unhomed: homing required",
            (15, Firmware::GrblHal) => {
                "homing fail: the second switch of an auto-squared axis was not found"
            }
            (15, Firmware::FluidNc) => "initialisation failed",
            (16, Firmware::GrblHal) => "power-on self-test failed",
            (17, Firmware::GrblHal) => "motor fault",
            (18, Firmware::GrblHal) => "homing fail: bad configuration",
            _ => "not an alarm this firmware documents",
        }
    }

    /// What the operator does next.
    pub fn help(&self) -> &'static str {
        match (self.number, self.firmware) {
            (1, _) => {
                "check that nothing blocks the stage (the painting, its frame, a cable) and that the limit switch wiring is sound, then home the stage: homing resets the controller first and re-establishes the position"
            }
            (2, _) => {
                "lamina only jogs, which cannot raise this: look for a startup line ($N) or another program sending G-code, then home the stage"
            }
            (3, _) => "home the stage: steps may have been lost while it was stopped",
            (4 | 5, _) => {
                "lamina does not probe: remove G38 from the startup lines ($N), then home the stage"
            }
            (6, _) => "home the stage again and let the cycle finish",
            (7, _) | (10, Firmware::GrblHal) => {
                "clear the door or emergency stop input, then home the stage"
            }
            (8, _) => "raise the homing pull-off ($27) or check the switch wiring, then home again",
            (9, _) | (10, Firmware::Grbl) | (15, Firmware::GrblHal) => {
                "check that the stage can reach its home switches (wiring, a jammed axis, a motor without power) and that the max travel ($130, $131) is not too small, then home again"
            }
            (11, Firmware::GrblHal) | (14, Firmware::FluidNc) => "home the stage",
            (12, _) => {
                "move the stage off the engaged limit switch by hand or check its wiring, then home"
            }
            (16 | 17, Firmware::GrblHal) => {
                "power-cycle the controller and check the motor drivers, then home"
            }
            _ => "see the firmware's alarm list, clear the cause, then home the stage",
        }
    }

    /// Whether the firmware blocks everything but a soft reset after it
    /// (`[MSG:Reset to continue]`).
    pub fn is_critical(&self) -> bool {
        matches!(
            (self.number, self.firmware),
            (1 | 2, _) | (10, Firmware::GrblHal)
        )
    }
}

impl fmt::Display for Alarm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ALARM:{} ({})", self.number, self.meaning())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_documented_code_has_its_own_meaning() {
        let unknown = error_meaning(200);
        for code in (1..=17).chain(20..=38) {
            assert_ne!(error_meaning(code), unknown, "error:{code}");
        }
        assert_eq!(error_meaning(18), unknown);
        let hard = Alarm::new(1, Firmware::Grbl);
        assert!(hard.meaning().starts_with("hard limit"));
        assert!(hard.help().contains("home the stage"));
        assert!(hard.is_critical());
        assert!(!Alarm::new(9, Firmware::Grbl).is_critical());
        // Numbers above 9 depend on the firmware.
        assert_ne!(
            Alarm::new(10, Firmware::Grbl).meaning(),
            Alarm::new(10, Firmware::GrblHal).meaning()
        );
        assert!(Alarm::new(10, Firmware::GrblHal).is_critical());
        assert_eq!(
            Alarm::new(2, Firmware::Grbl).to_string(),
            "ALARM:2 (soft limit: a G-code target beyond the machine travel; the position is retained)"
        );
    }
}
