//! [`DlpProjector`]: the [`Projector`] role on a DLPC350/DLPC900 in
//! pattern-sequence mode, for patterns **already stored in the controller's
//! flash**.
//!
//! Over USB alone the controller cannot be sent an arbitrary image to show
//! (the DLPC900's on-the-fly upload of compressed BMPs is not implemented
//! here). So `show` selects a pattern from the stored set: each lamina
//! [`Pattern`] the rig uses is mapped, by the operator, to the flash image
//! and bit plane that hold it ([`StoredPattern`]). `show` programs a
//! one-pattern sequence for it, validates, starts it and checks the status;
//! the camera is triggered in hardware by TRIG_OUT_1. A pattern not in the
//! set is refused with [`DriverError::Unsupported`]; to project arbitrary
//! patterns use the video port (the `kms`/`x11` backends) — possibly with the
//! controller in [`PatternSource::VideoPort`] mode configured through
//! [`Dlpc::configure`].
//!
//! All USB I/O happens on the caller's thread; every transfer is bounded by
//! the session timeout and `show` by its own `timeout`.

use std::time::{Duration, Instant};

use lamina_drivers::{DeviceInfo, DeviceRole, DriverError, Pattern, Projector, Result, Shown};

use crate::codec::Leds;
use crate::controller::{Dlpc, PatternSequence, PatternSource, SequenceEntry, TriggerOut};
use crate::stored::{PatternMap, StoredPattern};
use crate::transport::Transport;

/// Exposure timing and trigger out of the patterns `show` displays.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShowTiming {
    /// Exposure µs.
    pub exposure_us: u32,
    /// Period µs.
    pub period_us: u32,
    /// TRIG_OUT_1 to the camera.
    pub trigger_out: TriggerOut,
    /// The projector paces the camera: each `show` runs its pattern
    /// **once** — one exposure, one TRIG_OUT_1 pulse, which the camera (in
    /// hardware-trigger mode on the wired line) takes as its trigger; black
    /// (a dark frame, or blanking) too. When false the pattern repeats until
    /// the next `show`, and the camera is triggered some other way
    /// (software, or a trigger controller).
    pub paces_camera: bool,
}

impl Default for ShowTiming {
    fn default() -> Self {
        Self {
            exposure_us: 16_667,
            period_us: 16_667,
            trigger_out: TriggerOut::default(),
            paces_camera: false,
        }
    }
}

/// A DLP projector showing stored patterns. `Send`, not `Sync`: owned by one
/// thread.
#[derive(Debug)]
pub struct DlpProjector<T> {
    dlpc: Dlpc<T>,
    info: DeviceInfo,
    stored: Vec<(Pattern, StoredPattern)>,
    timing: ShowTiming,
    resolution: (u32, u32),
    shown: u64,
    opened: Instant,
}

impl<T: Transport> DlpProjector<T> {
    /// A projector over `dlpc`, listed as `info`, that can show the
    /// patterns of `stored`.
    pub fn new(
        dlpc: Dlpc<T>,
        info: DeviceInfo,
        stored: Vec<(Pattern, StoredPattern)>,
        timing: ShowTiming,
    ) -> Self {
        let resolution = dlpc.controller().resolution();
        Self {
            dlpc,
            info,
            stored,
            timing,
            resolution,
            shown: 0,
            opened: Instant::now(),
        }
    }

    /// A projector over `dlpc` that shows the patterns of `map` (written by
    /// `lamina dlp patterns` and uploaded to the flash), at the map's DMD
    /// size. Fails if the map is for the other controller.
    pub fn from_map(
        dlpc: Dlpc<T>,
        info: DeviceInfo,
        map: &PatternMap,
        timing: ShowTiming,
    ) -> Result<Self> {
        if map.controller != dlpc.controller() {
            return Err(DriverError::InvalidSetting {
                device: info.display_name(),
                reason: format!(
                    "the pattern map is for a {} but this projector is a {}; write one for it with `lamina dlp patterns --controller {}`",
                    map.controller.backend(),
                    dlpc.controller().backend(),
                    dlpc.controller().backend()
                ),
            });
        }
        let mut p = Self::new(dlpc, info, map.entries.clone(), timing);
        p.resolution = (map.width, map.height);
        Ok(p)
    }

    /// The controller session, for the rig's sequence control (configure a
    /// whole sequence, start, status).
    pub fn controller(&mut self) -> &mut Dlpc<T> {
        &mut self.dlpc
    }

    /// Programs and starts a one-pattern sequence: repeated, or run once
    /// when the projector paces the camera.
    fn show_entry(&mut self, entry: SequenceEntry, timeout: Duration, what: &str) -> Result<()> {
        let start = Instant::now();
        let sequence = PatternSequence {
            source: PatternSource::Flash,
            entries: vec![entry],
            exposure_us: self.timing.exposure_us,
            period_us: self.timing.period_us,
            repeat: !self.timing.paces_camera,
            trigger_out: self.timing.trigger_out,
        };
        self.dlpc.configure(&sequence)?;
        self.dlpc.start()?;
        let status = self.dlpc.status()?;
        if status.sequencer_error() {
            return Err(DriverError::Protocol {
                device: self.info.display_name(),
                reason: format!(
                    "sequencer error after starting {what} (hardware status {:#04x})",
                    status.hardware
                ),
            });
        }
        // A pattern shown once may already have finished its exposure.
        if !self.timing.paces_camera && !status.sequencer_running() {
            return Err(DriverError::Protocol {
                device: self.info.display_name(),
                reason: format!(
                    "sequencer not running after starting {what} (main status {:#04x})",
                    status.main
                ),
            });
        }
        if start.elapsed() > timeout {
            return Err(DriverError::Timeout {
                device: self.info.display_name(),
                operation: "show",
                after: timeout,
            });
        }
        Ok(())
    }
}

impl<T: Transport> Projector for DlpProjector<T> {
    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    fn resolution(&self) -> (u32, u32) {
        self.resolution
    }

    fn can_show(&self, pattern: &Pattern) -> bool {
        *pattern == Pattern::Black || self.stored.iter().any(|(p, _)| p == pattern)
    }

    fn show(&mut self, pattern: &Pattern, timeout: Duration) -> Result<Shown> {
        if *pattern == Pattern::Black {
            self.blank()?;
        } else {
            let Some(stored) = self
                .stored
                .iter()
                .find(|(p, _)| p == pattern)
                .map(|(_, s)| *s)
            else {
                let known: Vec<String> = self.stored.iter().map(|(p, _)| p.describe()).collect();
                return Err(DriverError::Unsupported {
                    device: self.info.display_name(),
                    what: format!(
                        "showing {} over USB: only patterns stored in the controller's flash can be shown (stored: {}); project other patterns through the video port (kms or x11 backend)",
                        pattern.describe(),
                        if known.is_empty() {
                            "none".to_string()
                        } else {
                            known.join(", ")
                        }
                    ),
                });
            };
            let entry = SequenceEntry {
                image_index: stored.image_index,
                pattern: stored.bit_plane,
                bit_depth: 1,
                leds: Leds::WHITE,
                invert: false,
                wait_for_trigger: false,
            };
            self.show_entry(entry, timeout, &pattern.describe())?;
        }
        self.shown += 1;
        Ok(Shown {
            index: self.shown,
            // Host time at the start acknowledgement; the exact latch is the
            // TRIG_OUT_1 edge the camera sees.
            at_ns: self.opened.elapsed().as_nanos() as u64,
        })
    }

    /// Shows image 0, plane 0 with every LED off.
    fn blank(&mut self) -> Result<()> {
        let entry = SequenceEntry {
            image_index: 0,
            pattern: 0,
            bit_depth: 1,
            leds: Leds::NONE,
            invert: false,
            wait_for_trigger: false,
        };
        let timeout = self.dlpc.timeout() * 64;
        self.show_entry(entry, timeout, "black")
    }
}

/// The [`DeviceInfo`] of a controller with id `id`.
pub fn device_info(controller: crate::codec::Controller, id: String) -> DeviceInfo {
    DeviceInfo {
        role: DeviceRole::Projector,
        backend: controller.backend().into(),
        id,
        vendor: Some("Texas Instruments".into()),
        model: Some(controller.model().into()),
        serial: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{Controller, REPORT_LEN};

    /// Acknowledges every write; answers reads with validation OK and the
    /// sequencer running.
    #[derive(Debug, Default)]
    struct Healthy {
        written: Vec<[u8; REPORT_LEN]>,
    }

    impl Transport for Healthy {
        fn name(&self) -> &str {
            "healthy"
        }
        fn write_report(&mut self, r: &[u8; REPORT_LEN], _: Duration) -> Result<()> {
            self.written.push(*r);
            Ok(())
        }
        fn read_report(&mut self, _: Duration) -> Result<Vec<u8>> {
            let last = self.written.last().unwrap();
            let mut r = vec![last[0], last[1], 0, 0];
            if last[0] & 0x80 != 0 {
                r[2] = 1;
                r.push(match [last[5], last[4]] {
                    [0x1A, 0x0A] => 0x01, // initialised
                    [0x1A, 0x0C] => 0x02, // sequencer running
                    _ => 0x00,
                });
            }
            r.resize(REPORT_LEN, 0);
            Ok(r)
        }
    }

    fn projector() -> DlpProjector<Healthy> {
        let checker = Pattern::Checker(lamina_drivers::CheckerPattern {
            pitch_px: 8,
            shift_px: [0, 0],
        });
        DlpProjector::new(
            Dlpc::new(
                Healthy::default(),
                Controller::Dlpc350,
                Duration::from_millis(20),
            ),
            device_info(Controller::Dlpc350, "001-002".into()),
            vec![(
                checker,
                StoredPattern {
                    image_index: 3,
                    bit_plane: 5,
                },
            )],
            ShowTiming::default(),
        )
    }

    #[test]
    fn show_programs_the_stored_pattern_and_starts() {
        let mut p = projector();
        let shown = p
            .show(
                &Pattern::Checker(lamina_drivers::CheckerPattern {
                    pitch_px: 8,
                    shift_px: [0, 0],
                }),
                Duration::from_secs(5),
            )
            .unwrap();
        assert_eq!(shown.index, 1);
        let w = &p.controller().transport().written;
        // The image LUT holds image 3; the one entry is plane 5, white, swap.
        assert!(w.iter().any(|r| r[4..7] == [0x34, 0x1A, 3]));
        assert!(
            w.iter()
                .any(|r| r[4..9] == [0x34, 0x1A, 5 << 2, 0x71, 0x04])
        );
        // Start came after the LUT.
        let start = w.iter().rposition(|r| r[4..7] == [0x24, 0x1A, 2]).unwrap();
        let lut = w.iter().rposition(|r| r[4..6] == [0x34, 0x1A]).unwrap();
        assert!(start > lut);
    }

    #[test]
    fn show_refuses_patterns_not_stored() {
        let mut p = projector();
        let e = p
            .show(
                &Pattern::Checker(lamina_drivers::CheckerPattern {
                    pitch_px: 9,
                    shift_px: [1, 0],
                }),
                Duration::from_secs(1),
            )
            .unwrap_err();
        assert_eq!(e.code(), "device_unsupported");
        let text = e.to_string();
        assert!(text.contains("checker p=9 s=(1,0)"), "{text}");
        assert!(text.contains("stored: checker p=8 s=(0,0)"), "{text}");
        assert!(p.controller().transport().written.is_empty());
    }

    #[test]
    fn pacing_runs_each_pattern_once_and_repeats_otherwise() {
        let checker = Pattern::Checker(lamina_drivers::CheckerPattern {
            pitch_px: 8,
            shift_px: [0, 0],
        });
        for paces_camera in [false, true] {
            let mut p = projector();
            p.timing.paces_camera = paces_camera;
            p.show(&checker, Duration::from_secs(5)).unwrap();
            p.show(&Pattern::Black, Duration::from_secs(5)).unwrap();
            let configs: Vec<_> = p
                .controller()
                .transport()
                .written
                .iter()
                .filter(|r| r[4..6] == [0x31, 0x1A])
                .map(|r| r[6..10].to_vec())
                .collect();
            // One entry, repeat flag, TRIG_OUT_2 every pattern, one image.
            let repeat = u8::from(!paces_camera);
            assert_eq!(
                configs,
                vec![vec![0, repeat, 0, 0]; 2],
                "paces {paces_camera}"
            );
        }
    }

    #[test]
    fn a_map_opens_at_its_size_and_only_on_its_controller() {
        let checker = Pattern::Checker(lamina_drivers::CheckerPattern {
            pitch_px: 5,
            shift_px: [2, 2],
        });
        let map = PatternMap::assign(
            Controller::Dlpc350,
            (640, 480),
            std::slice::from_ref(&checker),
        )
        .unwrap();
        let dlpc = |c| Dlpc::new(Healthy::default(), c, Duration::from_millis(20));
        let p = DlpProjector::from_map(
            dlpc(Controller::Dlpc350),
            device_info(Controller::Dlpc350, "001-002".into()),
            &map,
            ShowTiming::default(),
        )
        .unwrap();
        assert_eq!(p.resolution(), (640, 480));
        assert!(p.can_show(&checker) && p.can_show(&Pattern::Black));
        assert!(!p.can_show(&Pattern::White));
        let e = DlpProjector::from_map(
            dlpc(Controller::Dlpc900),
            device_info(Controller::Dlpc900, "001-003".into()),
            &map,
            ShowTiming::default(),
        )
        .unwrap_err();
        assert_eq!(e.code(), "device_invalid_setting");
        assert!(e.to_string().contains("--controller dlpc900"), "{e}");
    }

    #[test]
    fn black_turns_the_leds_off() {
        let mut p = projector();
        p.show(&Pattern::Black, Duration::from_secs(1)).unwrap();
        let w = &p.controller().transport().written;
        assert!(w.iter().any(|r| r[4..9] == [0x34, 0x1A, 0, 0x01, 0x04]));
        assert_eq!(p.resolution(), (912, 1140));
    }
}
