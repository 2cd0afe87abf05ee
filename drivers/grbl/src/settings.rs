//! GRBL's `$N=value` settings (`$$`), and the [`MachineConfig`] lamina
//! reads from them: travel, speeds, accelerations, homing.

use std::collections::BTreeMap;
use std::fmt;

use crate::protocol::{Axes, format_mm};

/// A `$$` listing: setting number to value (non-numeric settings of forks
/// are left out).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Settings(pub BTreeMap<u16, f64>);

impl Settings {
    /// The value of `$number`.
    pub fn get(&self, number: u16) -> Option<f64> {
        self.0.get(&number).copied()
    }

    /// Sets `$number`.
    pub fn set(&mut self, number: u16, value: f64) {
        self.0.insert(number, value);
    }

    /// Grbl 1.1's defaults (`defaults.h`, generic machine), with what a
    /// scanning stage needs switched on: soft limits, hard limits and
    /// homing (`$20=1`, `$21=1`, `$22=1`), steppers held between moves
    /// (`$1=255`).
    pub fn scanner_defaults() -> Self {
        let values = [
            (0, 10.0),
            (1, 255.0),
            (2, 0.0),
            (3, 0.0),
            (4, 0.0),
            (5, 0.0),
            (6, 0.0),
            (10, 1.0),
            (11, 0.010),
            (12, 0.002),
            (13, 0.0),
            (20, 1.0),
            (21, 1.0),
            (22, 1.0),
            (23, 0.0),
            (24, 25.0),
            (25, 500.0),
            (26, 250.0),
            (27, 1.0),
            (30, 1000.0),
            (31, 0.0),
            (32, 0.0),
            (100, 250.0),
            (101, 250.0),
            (102, 250.0),
            (110, 500.0),
            (111, 500.0),
            (112, 500.0),
            (120, 10.0),
            (121, 10.0),
            (122, 10.0),
            (130, 200.0),
            (131, 200.0),
            (132, 200.0),
        ];
        Self(values.into_iter().collect())
    }

    /// The `$$` listing as Grbl 1.1 prints it: flags and masks as
    /// integers, the rest with 3 decimals.
    pub fn listing(&self) -> Vec<String> {
        self.0
            .iter()
            .map(|(&n, &v)| {
                if is_integer_setting(n) {
                    format!("${n}={}", v as i64)
                } else {
                    format!("${n}={}", format_mm(v))
                }
            })
            .collect()
    }
}

/// Whether Grbl 1.1 prints `$number` as an integer (`report.c`).
pub fn is_integer_setting(number: u16) -> bool {
    matches!(number, 0..=6 | 10 | 13 | 20..=23 | 26 | 28 | 32)
}

/// The settings lamina needs, read from a `$$` listing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MachineConfig {
    /// `$100`–`$102`, steps/mm (Z 0 if the machine has none).
    pub steps_per_mm: Axes,
    /// `$110`–`$112`, mm/min.
    pub max_rate_mm_min: Axes,
    /// `$120`–`$122`, mm/s².
    pub acceleration_mm_s2: Axes,
    /// `$130`–`$132`, mm: machine space is `[-travel, 0]` per axis.
    pub max_travel_mm: Axes,
    /// `$20`: GRBL refuses jogs beyond the travel (`error:15`).
    pub soft_limits: bool,
    /// `$21`: limit switches raise `ALARM:1`.
    pub hard_limits: bool,
    /// `$22`: `$H` homes, and GRBL starts locked in Alarm.
    pub homing: bool,
    /// `$23`: bit *i* set = axis *i* homes towards minus.
    pub homing_dir_mask: u8,
    /// `$24`, mm/min: the slow locate speed.
    pub homing_feed_mm_min: f64,
    /// `$25`, mm/min: the seek speed.
    pub homing_seek_mm_min: f64,
    /// `$26`, ms.
    pub homing_debounce_ms: f64,
    /// `$27`, mm: how far homing backs off the switches.
    pub homing_pulloff_mm: f64,
    /// `$10` bit 0: status reports carry `MPos` (else `WPos`).
    pub reports_machine_position: bool,
}

/// What is wrong with a `$$` listing.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SettingsProblem(pub String);

impl fmt::Display for SettingsProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl MachineConfig {
    /// Reads the configuration; refuses settings lamina cannot work with
    /// (missing X/Y settings, inches, non-positive travel or speeds).
    pub fn from_settings(s: &Settings) -> Result<Self, SettingsProblem> {
        let required = [100, 101, 110, 111, 120, 121, 130, 131, 22];
        let missing: Vec<String> = required
            .iter()
            .filter(|n| s.get(**n).is_none())
            .map(|n| format!("${n}"))
            .collect();
        if !missing.is_empty() {
            return Err(SettingsProblem(format!(
                "the $$ listing lacks {}",
                missing.join(", ")
            )));
        }
        if s.get(13).unwrap_or(0.0) != 0.0 {
            return Err(SettingsProblem(
                "$13=1 reports inches; lamina needs millimetres ($13=0)".into(),
            ));
        }
        let axes = |base: u16| -> Axes {
            [
                s.get(base).unwrap_or(0.0),
                s.get(base + 1).unwrap_or(0.0),
                s.get(base + 2).unwrap_or(0.0),
            ]
        };
        let config = Self {
            steps_per_mm: axes(100),
            max_rate_mm_min: axes(110),
            acceleration_mm_s2: axes(120),
            max_travel_mm: axes(130),
            soft_limits: s.get(20).unwrap_or(0.0) != 0.0,
            hard_limits: s.get(21).unwrap_or(0.0) != 0.0,
            homing: s.get(22).unwrap_or(0.0) != 0.0,
            homing_dir_mask: s.get(23).unwrap_or(0.0) as u8,
            homing_feed_mm_min: s.get(24).unwrap_or(25.0),
            homing_seek_mm_min: s.get(25).unwrap_or(500.0),
            homing_debounce_ms: s.get(26).unwrap_or(250.0),
            homing_pulloff_mm: s.get(27).unwrap_or(1.0),
            reports_machine_position: (s.get(10).unwrap_or(1.0) as u32) & 1 == 1,
        };
        for (name, base, values) in [
            ("steps/mm", 100, config.steps_per_mm),
            ("max rate", 110, config.max_rate_mm_min),
            ("acceleration", 120, config.acceleration_mm_s2),
            ("max travel", 130, config.max_travel_mm),
        ] {
            for (i, v) in values.iter().take(2).enumerate() {
                if !(*v > 0.0) {
                    return Err(SettingsProblem(format!(
                        "${}={v}: the {name} of {} must be positive",
                        base + i as u16,
                        ["X", "Y"][i]
                    )));
                }
            }
        }
        if !(config.homing_seek_mm_min > 0.0 && config.homing_feed_mm_min > 0.0) {
            return Err(SettingsProblem(
                "the homing speeds ($24, $25) must be positive".into(),
            ));
        }
        Ok(config)
    }

    /// Whether the machine has a Z axis (`$132` > 0).
    pub fn has_z(&self) -> bool {
        self.max_travel_mm[2] > 0.0 && self.steps_per_mm[2] > 0.0
    }

    /// Whether axis `i` homes towards plus (its home switch at machine 0).
    pub fn homes_to_plus(&self, axis: usize) -> bool {
        self.homing_dir_mask & (1 << axis) == 0
    }

    /// One step of axis `i`, mm.
    pub fn step_mm(&self, axis: usize) -> f64 {
        1.0 / self.steps_per_mm[axis]
    }

    /// An upper bound of how long `$H` takes: for each cycle (Z alone,
    /// then X and Y together) a seek over 1.5 × the travel at `$25`, a
    /// locate over 5 × the pull-off at `$24`, the pull-offs and debounce
    /// delays.
    pub fn homing_seconds(&self) -> f64 {
        let cycle = |travel: f64| {
            let seek = 1.5 * travel / self.homing_seek_mm_min * 60.0;
            let locate = 5.0 * self.homing_pulloff_mm / self.homing_feed_mm_min * 60.0;
            let pulloffs = 2.0 * self.homing_pulloff_mm / self.homing_feed_mm_min * 60.0;
            seek + locate + pulloffs + 3.0 * self.homing_debounce_ms / 1000.0
        };
        let xy = cycle(self.max_travel_mm[0].max(self.max_travel_mm[1]));
        let z = if self.has_z() {
            cycle(self.max_travel_mm[2])
        } else {
            0.0
        };
        xy + z
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_listing_prints_like_grbl_and_reads_back() {
        let s = Settings::scanner_defaults();
        let listing = s.listing();
        assert!(listing.contains(&"$22=1".to_string()));
        assert!(listing.contains(&"$130=200.000".to_string()));
        assert!(listing.contains(&"$11=0.010".to_string()));
        let c = MachineConfig::from_settings(&s).unwrap();
        assert_eq!(c.max_travel_mm, [200.0, 200.0, 200.0]);
        assert!(c.soft_limits && c.hard_limits && c.homing && c.has_z());
        assert!(c.homes_to_plus(0) && c.reports_machine_position);
        assert!((c.step_mm(0) - 0.004).abs() < 1e-12);
        // Z then XY: each a 36 s seek (1.5 × 200 mm at 500 mm/min), a 12 s
        // locate (5 × 1 mm at 25 mm/min), 4.8 s of pull-off, 0.75 s debounce.
        let t = c.homing_seconds();
        assert!((t - 2.0 * 53.55).abs() < 1e-9, "{t}");
    }

    #[test]
    fn unusable_settings_are_refused_with_what_is_wrong() {
        let mut s = Settings::scanner_defaults();
        s.0.remove(&131);
        s.0.remove(&22);
        let e = MachineConfig::from_settings(&s).unwrap_err();
        assert_eq!(e.0, "the $$ listing lacks $131, $22");
        let mut s = Settings::scanner_defaults();
        s.set(13, 1.0);
        assert!(
            MachineConfig::from_settings(&s)
                .unwrap_err()
                .0
                .contains("inches")
        );
        let mut s = Settings::scanner_defaults();
        s.set(111, 0.0);
        assert_eq!(
            MachineConfig::from_settings(&s).unwrap_err().0,
            "$111=0: the max rate of Y must be positive"
        );
    }
}
