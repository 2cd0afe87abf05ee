//! [`Dlpc`]: one controller session over a [`Transport`] — sequence numbers,
//! reply checks, and the pattern-sequence control the rig uses: configure a
//! sequence of stored patterns, start/pause/stop it, set TRIG_OUT_1 for the
//! camera, read the status.
//!
//! Everything runs on the calling thread (the device's owner); every
//! transfer is bounded by the session's timeout and validation polling by a
//! deadline, so no call blocks for longer than a few timeouts.

use std::time::{Duration, Instant};

use lamina_drivers::{DriverError, Result};

use crate::codec::{
    Command, Controller, DisplayMode, Leds, Lut350Entry, Lut900Entry, Mailbox, Reply,
    SequenceAction, Status, TrigOut, Trigger350, Validation, continue_reply, decode_reply,
};
use crate::transport::Transport;

/// Where a sequence takes its patterns from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PatternSource {
    /// Images stored in the controller's flash (uploaded with TI's GUI).
    Flash,
    /// Bit planes of the 24-bit frames arriving on the video port (HDMI/DVI
    /// from the host's display output).
    VideoPort,
}

/// One pattern of a sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SequenceEntry {
    /// Flash image index (ignored for [`PatternSource::VideoPort`]).
    pub image_index: u8,
    /// Which pattern of the 24-bit image: on the DLPC350 the pattern number
    /// of DLPU010 Table 2-66, on the DLPC900 the bit position. For 1-bit
    /// patterns both are the bit plane 0..=23 (G0..G7, R0..R7, B0..B7).
    pub pattern: u8,
    /// Bit depth 1..=8.
    pub bit_depth: u8,
    /// LEDs lit.
    pub leds: Leds,
    /// Invert the pattern (DLPC350 only; the DLPC900 has no per-entry invert).
    pub invert: bool,
    /// Wait for TRIG_IN_1 before this pattern (else the internal timer).
    pub wait_for_trigger: bool,
}

/// TRIG_OUT_1, the line to wire to the camera's trigger input: it rises when
/// each pattern's exposure starts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TriggerOut {
    /// Active low.
    pub invert: bool,
    /// Rising-edge delay in µs relative to the pattern (DLPC350: rounded to
    /// 107.2 ns steps within −20.05..=+2.787 µs; DLPC900: whole µs).
    pub rising_delay_us: f64,
    /// Falling-edge delay in µs (same ranges).
    pub falling_delay_us: f64,
}

impl Default for TriggerOut {
    fn default() -> Self {
        Self {
            invert: false,
            rising_delay_us: 0.0,
            falling_delay_us: 0.0,
        }
    }
}

/// A pattern sequence to program.
#[derive(Clone, Debug, PartialEq)]
pub struct PatternSequence {
    /// Flash images or the video port.
    pub source: PatternSource,
    /// The patterns, in display order (1..=128 on the DLPC350).
    pub entries: Vec<SequenceEntry>,
    /// Exposure of each pattern in µs.
    pub exposure_us: u32,
    /// Pattern period in µs (≥ exposure; on the DLPC350 equal to it or at
    /// least 230 µs longer).
    pub period_us: u32,
    /// Repeat the sequence until stopped (else show it once).
    pub repeat: bool,
    /// TRIG_OUT_1 timing.
    pub trigger_out: TriggerOut,
}

/// How long validation may take before the controller is declared stuck.
pub const VALIDATION_DEADLINE: Duration = Duration::from_secs(2);

/// A session with one DLPC350 or DLPC900.
#[derive(Debug)]
pub struct Dlpc<T> {
    transport: T,
    controller: Controller,
    seq: u8,
    timeout: Duration,
}

impl<T: Transport> Dlpc<T> {
    /// A session on `transport`; each transfer waits at most `timeout`.
    pub fn new(transport: T, controller: Controller, timeout: Duration) -> Self {
        Self {
            transport,
            controller,
            seq: 0,
            timeout,
        }
    }

    /// The controller type.
    pub fn controller(&self) -> Controller {
        self.controller
    }

    /// The transport (for tests and diagnostics).
    pub fn transport(&self) -> &T {
        &self.transport
    }

    /// The per-transfer timeout.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    fn device(&self) -> String {
        self.transport.name().to_string()
    }

    fn protocol(&self, e: crate::codec::CodecError) -> DriverError {
        match e {
            crate::codec::CodecError::OutOfRange { what } => DriverError::InvalidSetting {
                device: self.device(),
                reason: what,
            },
            crate::codec::CodecError::Unsupported { .. } => DriverError::Unsupported {
                device: self.device(),
                what: e.to_string(),
            },
            other => DriverError::Protocol {
                device: self.device(),
                reason: other.to_string(),
            },
        }
    }

    /// Sends `cmd` and returns its checked reply (an acknowledgement for
    /// writes, the data for reads).
    pub fn transact(&mut self, cmd: &Command) -> Result<Reply> {
        let seq = self.seq;
        self.seq = self.seq.wrapping_add(1);
        let message = cmd
            .message(self.controller, seq)
            .map_err(|e| self.protocol(e))?;
        let reports = message.encode().map_err(|e| self.protocol(e))?;
        for report in &reports {
            self.transport.write_report(report, self.timeout)?;
        }
        let first = self.transport.read_report(self.timeout)?;
        let mut reply = decode_reply(cmd.name(), seq, &first).map_err(|e| self.protocol(e))?;
        if cmd.is_read() {
            // TI's DLPCxxx_Read: a zero-length reply is a failure.
            if reply.len == 0 {
                return Err(self.protocol(crate::codec::CodecError::Empty {
                    command: cmd.name(),
                }));
            }
            if reply.data.len() < reply.len && first.len() < crate::codec::REPORT_LEN {
                return Err(self.protocol(crate::codec::CodecError::Short {
                    command: cmd.name(),
                    got: first.len(),
                    need: crate::codec::HEADER_LEN + reply.len,
                }));
            }
            while reply.data.len() < reply.len {
                let more = self.transport.read_report(self.timeout)?;
                if !continue_reply(&mut reply, &more) && more.len() < crate::codec::REPORT_LEN {
                    return Err(self.protocol(crate::codec::CodecError::Short {
                        command: cmd.name(),
                        got: reply.data.len(),
                        need: reply.len,
                    }));
                }
            }
        }
        Ok(reply)
    }

    /// Sends a write and checks its acknowledgement.
    pub fn write(&mut self, cmd: &Command) -> Result<()> {
        self.transact(cmd).map(drop)
    }

    /// Sends a one-byte read and returns the byte.
    pub fn read_byte(&mut self, cmd: &Command) -> Result<u8> {
        Ok(self.transact(cmd)?.data[0])
    }

    /// The hardware, system and main status bytes.
    pub fn status(&mut self) -> Result<Status> {
        Ok(Status {
            hardware: self.read_byte(&Command::ReadHardwareStatus)?,
            system: self.read_byte(&Command::ReadSystemStatus)?,
            main: self.read_byte(&Command::ReadMainStatus)?,
        })
    }

    /// Starts the programmed sequence.
    pub fn start(&mut self) -> Result<()> {
        self.write(&Command::Sequence(SequenceAction::Start))
    }

    /// Pauses it; the next start re-displays the current pattern.
    pub fn pause(&mut self) -> Result<()> {
        self.write(&Command::Sequence(SequenceAction::Pause))
    }

    /// Stops it; the next start begins at the first pattern.
    pub fn stop(&mut self) -> Result<()> {
        self.write(&Command::Sequence(SequenceAction::Stop))
    }

    /// Back to ordinary video display.
    pub fn video_mode(&mut self) -> Result<()> {
        self.stop()?;
        self.write(&Command::SetDisplayMode(DisplayMode::Video))
    }

    /// Stops the sequencer and programs `sequence`; on the DLPC350 it is then
    /// validated (0x1A1A), on the DLPC900 the error code (0x0100) is read.
    /// Call [`start`](Self::start) afterwards.
    pub fn configure(&mut self, sequence: &PatternSequence) -> Result<()> {
        if sequence.entries.is_empty() {
            return Err(DriverError::InvalidSetting {
                device: self.device(),
                reason: "a pattern sequence needs at least one pattern".into(),
            });
        }
        if sequence.period_us < sequence.exposure_us {
            return Err(DriverError::InvalidSetting {
                device: self.device(),
                reason: format!(
                    "period {} µs is shorter than exposure {} µs",
                    sequence.period_us, sequence.exposure_us
                ),
            });
        }
        match self.controller {
            Controller::Dlpc350 => self.configure_350(sequence),
            Controller::Dlpc900 => self.configure_900(sequence),
        }
    }

    /// The DLPC350 order of \[pycrafter4500 `pattern_mode`\] and DLPU010's
    /// pattern-mode steps: stop, pattern mode, source, config, trigger
    /// mode, exposure, TRIG_OUT_1, image LUT, pattern LUT, validate.
    fn configure_350(&mut self, s: &PatternSequence) -> Result<()> {
        let n = s.entries.len();
        if n > 128 {
            return Err(self.protocol(crate::codec::CodecError::OutOfRange {
                what: format!("{n} patterns (the DLPC350 LUT holds 128)"),
            }));
        }
        let flash = s.source == PatternSource::Flash;
        // The image LUT lists the flash images in order; an entry whose image
        // differs from the previous one swaps buffers to the next image.
        let mut images: Vec<u8> = Vec::new();
        let mut swaps = Vec::with_capacity(n);
        for e in &s.entries {
            let swap = flash && images.last() != Some(&e.image_index);
            if swap {
                images.push(e.image_index);
            }
            swaps.push(swap);
        }
        self.stop()?;
        self.write(&Command::SetDisplayMode(if flash {
            DisplayMode::PatternFromFlash
        } else {
            DisplayMode::PatternFromVideo
        }))?;
        self.write(&Command::SetPatternSource { video_port: !flash })?;
        self.write(&Command::PatternConfig350 {
            entries: n as u16,
            repeat: s.repeat,
            trig_out2_every: n as u16,
            images: images.len().max(1) as u16,
        })?;
        // Trigger mode 0 = VSYNC (video port), 1 = internal or TRIG_IN.
        self.write(&Command::SetPatternTriggerMode(u8::from(flash)))?;
        self.write(&Command::ExposurePeriod {
            exposure_us: s.exposure_us,
            period_us: s.period_us,
        })?;
        let code = |us: f64| -> u8 {
            // 0xBB = 0 µs, one step = 107.2 ns, 0x00..=0xD5.
            (187.0 + us * 1000.0 / 107.2).round().clamp(0.0, 213.0) as u8
        };
        self.write(&Command::TrigOut1(TrigOut::Dlpc350 {
            invert: s.trigger_out.invert,
            rising: code(s.trigger_out.rising_delay_us),
            falling: code(s.trigger_out.falling_delay_us),
        }))?;
        if flash {
            self.write(&Command::Mailbox(Mailbox::ImageLut))?;
            self.write(&Command::MailboxAddress(0))?;
            self.write(&Command::ImageLut350(images))?;
        }
        self.write(&Command::Mailbox(Mailbox::PatternLut))?;
        for (i, (e, swap)) in s.entries.iter().zip(swaps).enumerate() {
            self.write(&Command::MailboxAddress(i as u8))?;
            self.write(&Command::PatternEntry350(Lut350Entry {
                trigger: if e.wait_for_trigger {
                    Trigger350::ExternalPositive
                } else {
                    Trigger350::Internal
                },
                pattern_number: e.pattern,
                bit_depth: e.bit_depth,
                leds: e.leds,
                invert: e.invert,
                insert_black: s.period_us > s.exposure_us,
                buffer_swap: swap,
                trig_out_previous: false,
            }))?;
        }
        self.write(&Command::Mailbox(Mailbox::Close))?;
        self.validate_350()
    }

    /// Starts validation and polls its status until it is no longer busy,
    /// at most [`VALIDATION_DEADLINE`].
    fn validate_350(&mut self) -> Result<()> {
        self.write(&Command::StartValidation)?;
        let deadline = Instant::now() + VALIDATION_DEADLINE;
        loop {
            let v = Validation(self.read_byte(&Command::ReadValidation)?);
            if !v.busy() {
                for w in v.warnings() {
                    tracing::warn!(device = %self.device(), "pattern LUT validation: {w}");
                }
                let errors = v.errors();
                if errors.is_empty() {
                    return Ok(());
                }
                return Err(DriverError::InvalidSetting {
                    device: self.device(),
                    reason: format!("pattern LUT validation failed: {}", errors.join("; ")),
                });
            }
            if Instant::now() >= deadline {
                return Err(DriverError::Timeout {
                    device: self.device(),
                    operation: "pattern LUT validation",
                    after: VALIDATION_DEADLINE,
                });
            }
            // The controller needs time to validate; poll gently.
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The DLPC900 order of \[DLPU018J\]'s pattern-mode example: stop, mode,
    /// LUT definitions, LUT configuration (which makes them effective),
    /// TRIG_OUT_1, error code.
    fn configure_900(&mut self, s: &PatternSequence) -> Result<()> {
        let flash = s.source == PatternSource::Flash;
        self.stop()?;
        self.write(&Command::SetDisplayMode(if flash {
            DisplayMode::PatternFromFlash
        } else {
            DisplayMode::PatternFromVideo
        }))?;
        for (i, e) in s.entries.iter().enumerate() {
            if e.invert {
                return Err(DriverError::Unsupported {
                    device: self.device(),
                    what: "per-pattern invert on the DLPC900".into(),
                });
            }
            self.write(&Command::PatternEntry900(Lut900Entry {
                index: i as u16,
                exposure_us: s.exposure_us,
                clear_after: true,
                bit_depth: e.bit_depth,
                leds: e.leds,
                wait_for_trigger: e.wait_for_trigger,
                dark_us: s.period_us - s.exposure_us,
                trig_out2: true,
                image_index: u16::from(e.image_index),
                bit_position: e.pattern,
            }))?;
        }
        let n = s.entries.len() as u16;
        self.write(&Command::PatternConfig900 {
            entries: n,
            count: if s.repeat { 0 } else { u32::from(n) },
        })?;
        let us = |v: f64| v.round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16;
        self.write(&Command::TrigOut1(TrigOut::Dlpc900 {
            invert: s.trigger_out.invert,
            rising: us(s.trigger_out.rising_delay_us),
            falling: us(s.trigger_out.falling_delay_us),
        }))?;
        let code = self.read_byte(&Command::ReadErrorCode)?;
        if code != 0 {
            return Err(DriverError::InvalidSetting {
                device: self.device(),
                reason: format!(
                    "the DLPC900 reports error code {code} after configuring the pattern LUT"
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::REPORT_LEN;
    use crate::transport::{ScriptedTransport, Step};

    fn report(bytes: &[u8]) -> [u8; REPORT_LEN] {
        let mut r = [0u8; REPORT_LEN];
        r[..bytes.len()].copy_from_slice(bytes);
        r
    }

    fn reply(bytes: &[u8]) -> Step {
        Step::Reply(report(bytes).to_vec())
    }

    const T: Duration = Duration::from_millis(50);

    #[test]
    fn status_reads_three_bytes_with_rolling_sequence() {
        let t = ScriptedTransport::new([
            Step::Expect(report(&[0xC0, 0, 2, 0, 0x0A, 0x1A])),
            reply(&[0xC0, 0, 1, 0, 0x01]),
            Step::Expect(report(&[0xC0, 1, 2, 0, 0x0B, 0x1A])),
            reply(&[0xC0, 1, 1, 0, 0x01]),
            Step::Expect(report(&[0xC0, 2, 2, 0, 0x0C, 0x1A])),
            reply(&[0xC0, 2, 1, 0, 0x03]),
        ]);
        let mut d = Dlpc::new(t, Controller::Dlpc350, T);
        let s = d.status().unwrap();
        assert_eq!((s.hardware, s.system, s.main), (1, 1, 3));
        assert!(s.sequencer_running() && s.dmd_parked());
        assert_eq!(d.transport().remaining(), 0);
    }

    #[test]
    fn a_nack_names_the_command() {
        let t = ScriptedTransport::new([
            Step::Expect(report(&[0x40, 0, 3, 0, 0x24, 0x1A, 2])),
            reply(&[0x60, 0, 0, 0]),
        ]);
        let mut d = Dlpc::new(t, Controller::Dlpc900, T);
        let e = d.start().unwrap_err();
        assert_eq!(e.code(), "device_protocol");
        assert!(e.to_string().contains("PAT_START_STOP"), "{e}");
        assert!(e.to_string().contains("error flag"), "{e}");
    }

    #[test]
    fn a_wrong_sequence_byte_is_a_protocol_error() {
        let t = ScriptedTransport::new([
            Step::Expect(report(&[0x40, 0, 3, 0, 0x24, 0x1A, 0])),
            reply(&[0x40, 9, 0, 0]),
        ]);
        let mut d = Dlpc::new(t, Controller::Dlpc350, T);
        let e = d.stop().unwrap_err();
        assert_eq!(e.code(), "device_protocol");
        assert!(
            e.to_string().contains("sequence 0x09, expected 0x00"),
            "{e}"
        );
    }

    #[test]
    fn short_and_empty_replies_are_errors() {
        let t = ScriptedTransport::new([
            Step::Expect(report(&[0xC0, 0, 2, 0, 0x0A, 0x1A])),
            Step::Reply(vec![0xC0, 0]),
            Step::Expect(report(&[0xC0, 1, 2, 0, 0x0A, 0x1A])),
            Step::Reply(vec![0xC0, 1, 4, 0, 1]),
            Step::Expect(report(&[0xC0, 2, 2, 0, 0x0A, 0x1A])),
            reply(&[0xC0, 2, 0, 0]),
        ]);
        let mut d = Dlpc::new(t, Controller::Dlpc350, T);
        for want in [
            "short reply: 2 bytes, need 4",
            "short reply: 5 bytes, need 8",
            "no data",
        ] {
            let e = d.read_byte(&Command::ReadHardwareStatus).unwrap_err();
            assert!(e.to_string().contains("STATUS_HW"), "{e}");
            assert!(e.to_string().contains(want), "{e}");
        }
    }

    #[test]
    fn silence_is_a_timeout_not_a_hang() {
        let t = ScriptedTransport::new([
            Step::Expect(report(&[0xC0, 0, 2, 0, 0x0A, 0x1A])),
            Step::Silence,
        ]);
        let mut d = Dlpc::new(t, Controller::Dlpc350, T);
        let e = d.status().unwrap_err();
        assert_eq!(e.code(), "device_timeout");
    }

    fn sequence(source: PatternSource) -> PatternSequence {
        let entry = SequenceEntry {
            image_index: 0,
            pattern: 0,
            bit_depth: 1,
            leds: Leds::WHITE,
            invert: false,
            wait_for_trigger: false,
        };
        PatternSequence {
            source,
            entries: vec![
                entry,
                SequenceEntry {
                    pattern: 1,
                    ..entry
                },
                SequenceEntry {
                    image_index: 1,
                    pattern: 0,
                    ..entry
                },
            ],
            exposure_us: 10_000,
            period_us: 10_000,
            repeat: true,
            trigger_out: TriggerOut::default(),
        }
    }

    /// Records what `configure` writes, acknowledging everything, so the
    /// order and payloads can be checked against the sources.
    #[derive(Debug, Default)]
    struct AckAll {
        written: Vec<[u8; REPORT_LEN]>,
        validation: Vec<u8>,
    }

    impl Transport for AckAll {
        fn name(&self) -> &str {
            "ack-all"
        }
        fn write_report(&mut self, r: &[u8; REPORT_LEN], _: Duration) -> Result<()> {
            self.written.push(*r);
            Ok(())
        }
        fn read_report(&mut self, _: Duration) -> Result<Vec<u8>> {
            let last = self.written.last().unwrap();
            let mut r = vec![last[0], last[1], 0, 0];
            if last[0] & 0x80 != 0 {
                let value = if [last[4], last[5]] == [0x1A, 0x1A] {
                    self.validation.remove(0)
                } else {
                    0
                };
                r[2] = 1;
                r.push(value);
            }
            r.resize(REPORT_LEN, 0);
            Ok(r)
        }
    }

    fn opcodes(written: &[[u8; REPORT_LEN]]) -> Vec<(u16, Vec<u8>)> {
        written
            .iter()
            .map(|r| {
                let len = usize::from(u16::from_le_bytes([r[2], r[3]]));
                (u16::from_le_bytes([r[4], r[5]]), r[6..4 + len].to_vec())
            })
            .collect()
    }

    #[test]
    fn dlpc350_configuration_follows_the_documented_order() {
        let t = AckAll {
            validation: vec![0x80, 0x00],
            ..Default::default()
        };
        let mut d = Dlpc::new(t, Controller::Dlpc350, T);
        d.configure(&sequence(PatternSource::Flash)).unwrap();
        let ops = opcodes(&d.transport().written);
        let expected: Vec<(u16, Vec<u8>)> = vec![
            (0x1A24, vec![0]),
            (0x1A1B, vec![1]),
            (0x1A22, vec![3]),
            (0x1A31, vec![2, 1, 2, 1]),
            (0x1A23, vec![1]),
            (0x1A29, vec![0x10, 0x27, 0, 0, 0x10, 0x27, 0, 0]),
            (0x1A1D, vec![0, 0xBB, 0xBB]),
            (0x1A33, vec![1]),
            (0x1A32, vec![0]),
            (0x1A34, vec![1, 0]), // two images are sent swapped, as TI does
            (0x1A33, vec![2]),
            (0x1A32, vec![0]),
            (0x1A34, vec![0x00, 0x71, 0x04]), // buffer swap to image 0
            (0x1A32, vec![1]),
            (0x1A34, vec![0x04, 0x71, 0x00]),
            (0x1A32, vec![2]),
            (0x1A34, vec![0x00, 0x71, 0x04]), // swap to image 1
            (0x1A33, vec![0]),
            (0x1A1A, vec![0]),
            (0x1A1A, vec![]),
            (0x1A1A, vec![]),
        ];
        assert_eq!(ops, expected);
    }

    #[test]
    fn dlpc350_validation_errors_are_reported() {
        let t = AckAll {
            validation: vec![0x02],
            ..Default::default()
        };
        let mut d = Dlpc::new(t, Controller::Dlpc350, T);
        let e = d
            .configure(&sequence(PatternSource::VideoPort))
            .unwrap_err();
        assert_eq!(e.code(), "device_invalid_setting");
        assert!(
            e.to_string()
                .contains("pattern numbers in the LUT are invalid"),
            "{e}"
        );
    }

    #[test]
    fn dlpc900_configuration_uses_per_entry_exposure() {
        let mut s = sequence(PatternSource::Flash);
        s.period_us = 10_500;
        s.repeat = false;
        let mut d = Dlpc::new(AckAll::default(), Controller::Dlpc900, T);
        d.configure(&s).unwrap();
        let ops = opcodes(&d.transport().written);
        assert_eq!(ops[0], (0x1A24, vec![0]));
        assert_eq!(ops[1], (0x1A1B, vec![1]));
        // Entry 2: index 2, 10000 µs, clear, 1 bit, white, dark 500 µs, image 1, bit 0.
        assert_eq!(
            ops[4],
            (
                0x1A34,
                vec![2, 0, 0x10, 0x27, 0, 0x71, 0xF4, 0x01, 0, 0, 1, 0]
            )
        );
        assert_eq!(ops[5], (0x1A31, vec![3, 0, 3, 0, 0, 0]));
        assert_eq!(ops[6], (0x1A1D, vec![0, 0, 0, 0, 0]));
        assert_eq!(ops[7], (0x0100, vec![]));
        assert_eq!(ops.len(), 8);
    }
}
