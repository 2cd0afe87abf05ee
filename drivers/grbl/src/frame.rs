//! The painting frame: where lamina's stage coordinates (mm, as
//! [`Position`](lamina_drivers::Position) reports them) sit in GRBL's
//! machine space.
//!
//! After homing towards plus (GRBL's default, `$23=0`) machine space is
//! `[-travel, 0]` on each axis, the home switches at 0 and the carriage
//! parked at `-pulloff`. lamina maps it with a fixed offset (and, for
//! [`Origin::Home`], a sign), never through GRBL's work offsets (`G54`,
//! `G92`), which a startup line or another program could change.

use std::fmt;
use std::str::FromStr;

use crate::settings::MachineConfig;

/// Where the painting frame's (0, 0) is, as a selector's `origin=` says.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Origin {
    /// `origin=min` (the default): the corner of the travel away from the
    /// home switches when homing towards plus, machine `(-$130, -$131)`;
    /// painting axes point the machine's way, so every reachable position
    /// is positive (the usual CNC work origin, front left).
    TravelMinimum,
    /// `origin=home`: the corner of the home switches; painting axes point
    /// away from them (inwards), so positions are positive too, and the
    /// parked carriage is at (pull-off, pull-off).
    Home,
    /// `origin=X:Y`: the machine coordinates (mm) of painting (0, 0), axes
    /// pointing the machine's way (`origin=-150:-100`).
    Machine([f64; 2]),
}

impl FromStr for Origin {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "min" => Ok(Self::TravelMinimum),
            "home" => Ok(Self::Home),
            _ => {
                let bad = || format!("origin must be min, home or X:Y in machine mm, not '{s}'");
                let (x, y) = s.split_once(':').ok_or_else(bad)?;
                let x: f64 = x.parse().map_err(|_| bad())?;
                let y: f64 = y.parse().map_err(|_| bad())?;
                if !(x.is_finite() && y.is_finite()) {
                    return Err(bad());
                }
                Ok(Self::Machine([x, y]))
            }
        }
    }
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TravelMinimum => f.write_str("min"),
            Self::Home => f.write_str("home"),
            Self::Machine([x, y]) => write!(f, "{x}:{y}"),
        }
    }
}

/// `painting = sign × (machine − origin)` per axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// Machine coordinates of painting (0, 0), mm.
    pub origin_machine: [f64; 2],
    /// +1 or −1 per axis.
    pub sign: [f64; 2],
}

impl Frame {
    /// The frame `origin` names on a machine configured as `config`.
    pub fn new(origin: Origin, config: &MachineConfig) -> Self {
        let travel = [config.max_travel_mm[0], config.max_travel_mm[1]];
        match origin {
            Origin::TravelMinimum => Self {
                origin_machine: [-travel[0], -travel[1]],
                sign: [1.0, 1.0],
            },
            Origin::Home => {
                let axis = |i: usize| {
                    if config.homes_to_plus(i) {
                        (0.0, -1.0)
                    } else {
                        (-travel[i], 1.0)
                    }
                };
                let (x, y) = (axis(0), axis(1));
                Self {
                    origin_machine: [x.0, y.0],
                    sign: [x.1, y.1],
                }
            }
            Origin::Machine(m) => Self {
                origin_machine: m,
                sign: [1.0, 1.0],
            },
        }
    }

    /// Machine coordinates of a painting position.
    pub fn to_machine(&self, painting: [f64; 2]) -> [f64; 2] {
        [0, 1].map(|i| self.origin_machine[i] + self.sign[i] * painting[i])
    }

    /// Painting coordinates of a machine position.
    pub fn to_painting(&self, machine: [f64; 2]) -> [f64; 2] {
        // `+ 0.0` turns −0 into 0.
        [0, 1].map(|i| self.sign[i] * (machine[i] - self.origin_machine[i]) + 0.0)
    }

    /// A machine box `[[min, max]; 2]` in painting coordinates (sorted).
    pub fn box_to_painting(&self, machine: [[f64; 2]; 2]) -> [[f64; 2]; 2] {
        [0, 1].map(|i| {
            let a = self.sign[i] * (machine[i][0] - self.origin_machine[i]) + 0.0;
            let b = self.sign[i] * (machine[i][1] - self.origin_machine[i]) + 0.0;
            [a.min(b), a.max(b)]
        })
    }
}

/// The machine box lamina moves within: GRBL's `[-travel, 0]`, less the
/// pull-off at the home-switch end of each axis (a jog to 0 would close
/// the switch and raise a hard-limit alarm).
pub fn reachable_machine_box(config: &MachineConfig) -> [[f64; 2]; 2] {
    [0, 1].map(|i| {
        let travel = config.max_travel_mm[i];
        let clearance = if config.homing {
            config.homing_pulloff_mm.max(0.0)
        } else {
            0.0
        };
        if config.homes_to_plus(i) {
            [-travel, -clearance]
        } else {
            [-travel + clearance, 0.0]
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::Settings;

    fn config(mask: u8) -> MachineConfig {
        let mut s = Settings::scanner_defaults();
        s.set(130, 300.0);
        s.set(131, 200.0);
        s.set(23, f64::from(mask));
        MachineConfig::from_settings(&s).unwrap()
    }

    #[test]
    fn the_default_origin_is_the_far_corner_with_machine_directions() {
        let c = config(0);
        let f = Frame::new(Origin::TravelMinimum, &c);
        assert_eq!(f.to_machine([0.0, 0.0]), [-300.0, -200.0]);
        assert_eq!(f.to_machine([10.0, 20.0]), [-290.0, -180.0]);
        assert_eq!(f.to_painting([-1.0, -1.0]), [299.0, 199.0]);
        let reach = f.box_to_painting(reachable_machine_box(&c));
        assert_eq!(reach, [[0.0, 299.0], [0.0, 199.0]]);
    }

    #[test]
    fn the_home_origin_points_away_from_the_switches() {
        let f = Frame::new(Origin::Home, &config(0));
        assert_eq!(f.to_painting([-1.0, -1.0]), [1.0, 1.0]);
        assert_eq!(f.to_machine([10.0, 20.0]), [-10.0, -20.0]);
        // Y homing towards minus: its switch at -travel.
        let c = config(0b10);
        let f = Frame::new(Origin::Home, &c);
        assert_eq!(f.to_painting([-1.0, -199.0]), [1.0, 1.0]);
        let reach = f.box_to_painting(reachable_machine_box(&c));
        assert_eq!(reach, [[1.0, 300.0], [1.0, 200.0]]);
    }

    #[test]
    fn origins_parse_from_selector_values() {
        assert_eq!("min".parse::<Origin>(), Ok(Origin::TravelMinimum));
        assert_eq!("home".parse::<Origin>(), Ok(Origin::Home));
        assert_eq!(
            "-150:-100.5".parse::<Origin>(),
            Ok(Origin::Machine([-150.0, -100.5]))
        );
        for bad in ["", "x", "1:", "1:y", "nan:0", "1,2"] {
            assert!(bad.parse::<Origin>().is_err(), "{bad}");
        }
        let f = Frame::new(Origin::Machine([-150.0, -100.0]), &config(0));
        assert_eq!(f.to_machine([-10.0, 0.0]), [-160.0, -100.0]);
    }
}
