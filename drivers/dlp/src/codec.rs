//! The USB HID command codec of the DLPC350 and DLPC900: pure bytes, no I/O.
//!
//! This module owns the wire format: the 4-byte header, the 16-bit opcode,
//! each command's payload layout, splitting a message into 64-byte reports,
//! and checking a reply (sequence byte, error flag, length).
//!
//! # Where the layouts come from
//! Every layout below names its source; none was made up to fit this encoder:
//! - **\[DLPU018J\]** TI, *DLPC900 Programmer's Guide* (DLPU018J, 2024): §1.2 USB
//!   interface (Figure 1-4, Tables 1-5 to 1-7: flag byte, sequence byte,
//!   length, LSB first), Display Mode 0x1A1B, Pattern Display LUT Definition
//!   0x1A34, LUT Configuration 0x1A31, Start/Stop 0x1A24, Hardware Status
//!   0x1A0A, and the "Image On-The-Fly" example table whose bytes are the
//!   golden tests here.
//! - **\[dlpc350_api.cpp\]** TI's LightCrafter 4500 GUI source (a copy lives in
//!   `jakobwilm/slstudio`, `src/projector/LC4500API/dlpc350_api.cpp`): the
//!   DLPC350 `CmdList` (CMD2, CMD3, length), `DLPC350_PrepWriteCmd` (flags
//!   0x40, rolling sequence, length = payload + 2), `DLPC350_SendMsg`
//!   (messages longer than one report continue in raw 64-byte reports),
//!   `DLPC350_Read` (a NACK or a zero length is a failure).
//! - **\[dlpc900_api.cpp\]** TI's DLP SDK `dlpc900_api.cpp` and the
//!   DLPC900REF-GUI `API.c` (copy in `RhojAnn/DLPC900_CLI`, `lib/API.c`):
//!   `DLPC900_AddToPatLut` (12-byte entry), `DLPC900_SetTrigOutConfig`
//!   (5 bytes, 16-bit delays), `DLPC900_SetPatternConfig` (6 bytes),
//!   `READ_ERROR_CODE` 0x0100, and the absence of 0x1A1A/0x1A29/0x1A22 from the
//!   DLPC900 command table.
//! - **\[pycrafter4500\]** `SivyerLab/pyCrafter4500` (`pycrafter4500.py`):
//!   `send_pattern_lut` (3-byte DLPC350 entry), `set_exposure_frame_period`
//!   (exposure then period), `get_main_status` bits, `pattern_mode` order.
//! - **\[lcp4500.py\]** `Jialn/x3d_camera` (`projector_lcp4500.py`, a port of
//!   `dlpc350_api.cpp`): `dlp350_AddToPatLut`, `dlp350_CheckPatLutValidate`
//!   (validation bits), `dlp350_SetPatternConfig`, `dlp350_SetTrig1OutConfig`.
//! - **\[pycrafter6500\]** `csi-dcsc/Pycrafter6500`: `definepattern`,
//!   `configurelut` (the DLPC900 entry again, independently).
//!
//! # Reports
//! A report here is the 64 bytes of one interrupt transfer. TI's host code
//! (hidapi on Windows) prefixes a report-ID byte 0; on libusb's interrupt
//! endpoints there is no report-ID byte, so [`Message::encode`] starts at the
//! flag byte.

use std::fmt;

/// Bytes in one HID report (one interrupt transfer), without the report-ID byte.
pub const REPORT_LEN: usize = 64;
/// Header bytes: flags, sequence, 16-bit length.
pub const HEADER_LEN: usize = 4;

/// Flag bit 7: 1 = read, 0 = write \[DLPU018J Figure 1-4\].
pub const FLAG_READ: u8 = 0x80;
/// Flag bit 6: the host wants a reply \[DLPU018J Figure 1-4\].
pub const FLAG_REPLY: u8 = 0x40;
/// Flag bit 5 in a reply: command not found or failed (TI's `nack`) \[DLPU018J §1.2.2\].
pub const FLAG_ERROR: u8 = 0x20;

/// The two controllers this crate speaks to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Controller {
    /// DLPC350: DLP LightCrafter 4500 (USB 0451:6401).
    Dlpc350,
    /// DLPC900: DLP LightCrafter 6500 and 9000 (USB 0451:C900).
    Dlpc900,
}

impl Controller {
    /// Texas Instruments' USB vendor id.
    pub const VENDOR_ID: u16 = 0x0451;

    /// USB product id.
    pub fn product_id(self) -> u16 {
        match self {
            Self::Dlpc350 => 0x6401,
            Self::Dlpc900 => 0xC900,
        }
    }

    /// Backend name in selectors (`dlpc350`, `dlpc900`).
    pub fn backend(self) -> &'static str {
        match self {
            Self::Dlpc350 => "dlpc350",
            Self::Dlpc900 => "dlpc900",
        }
    }

    /// The evaluation module it ships on.
    pub fn model(self) -> &'static str {
        match self {
            Self::Dlpc350 => "DLPC350 (LightCrafter 4500)",
            Self::Dlpc900 => "DLPC900 (LightCrafter 6500/9000)",
        }
    }

    /// Both controllers.
    pub const ALL: [Controller; 2] = [Controller::Dlpc350, Controller::Dlpc900];

    /// The controller whose [`backend`](Self::backend) name is `name`
    /// (`dlpc350`, `dlpc900`).
    pub fn from_backend(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.backend() == name)
    }

    /// Native DMD resolution of the usual evaluation module: DLP4500
    /// (912×1140, diamond pixels) for the DLPC350, DLP6500 (1920×1080) for
    /// the DLPC900.
    pub fn resolution(self) -> (u32, u32) {
        match self {
            Self::Dlpc350 => (912, 1140),
            Self::Dlpc900 => (1920, 1080),
        }
    }
}

impl fmt::Display for Controller {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.backend())
    }
}

/// A message before framing: one command and its payload.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Message {
    /// Read (true) or write.
    pub read: bool,
    /// Ask the controller for a reply (an ACK/NACK for writes, the data for reads).
    pub reply: bool,
    /// Sequence byte, echoed in the reply.
    pub seq: u8,
    /// 16-bit opcode, CMD2 in the high byte, CMD3 in the low byte.
    pub opcode: u16,
    /// Payload after the opcode.
    pub payload: Vec<u8>,
}

impl Message {
    /// The message as 64-byte reports: the header (flags, sequence, length =
    /// opcode + payload, LSB first), the opcode LSB first, the payload; what
    /// does not fit the first report continues raw in the next ones, the
    /// last zero-padded (\[DLPU018J\] §1.2, \[dlpc350_api.cpp\] `DLPC350_SendMsg`).
    pub fn encode(&self) -> Result<Vec<[u8; REPORT_LEN]>, CodecError> {
        let len = self.payload.len() + 2;
        let len16 = u16::try_from(len).map_err(|_| CodecError::OutOfRange {
            what: format!("message of {len} bytes (at most 65535)"),
        })?;
        let mut flags = 0;
        if self.read {
            flags |= FLAG_READ;
        }
        if self.reply {
            flags |= FLAG_REPLY;
        }
        let mut bytes = Vec::with_capacity(HEADER_LEN + len);
        bytes.push(flags);
        bytes.push(self.seq);
        bytes.extend_from_slice(&len16.to_le_bytes());
        bytes.extend_from_slice(&self.opcode.to_le_bytes());
        bytes.extend_from_slice(&self.payload);
        Ok(bytes
            .chunks(REPORT_LEN)
            .map(|chunk| {
                let mut report = [0u8; REPORT_LEN];
                report[..chunk.len()].copy_from_slice(chunk);
                report
            })
            .collect())
    }
}

/// What can be wrong with a command or a reply.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    /// The controller set the error flag (TI's NACK).
    #[error(
        "{command}: the controller answered with the error flag set (command unknown or failed)"
    )]
    Nack {
        /// TI's name of the command.
        command: &'static str,
    },
    /// The reply carries another command's sequence byte.
    #[error(
        "{command}: reply has sequence {got:#04x}, expected {expected:#04x} (a stale or foreign reply)"
    )]
    Sequence {
        /// TI's name of the command.
        command: &'static str,
        /// What was sent.
        expected: u8,
        /// What came back.
        got: u8,
    },
    /// Fewer bytes than the header, or than the header says.
    #[error("{command}: short reply: {got} bytes, need {need}")]
    Short {
        /// TI's name of the command.
        command: &'static str,
        /// Bytes received.
        got: usize,
        /// Bytes needed.
        need: usize,
    },
    /// A read answered with no data.
    #[error("{command}: reply carries no data")]
    Empty {
        /// TI's name of the command.
        command: &'static str,
    },
    /// The command does not exist on this controller.
    #[error("{command} does not exist on the {controller}")]
    Unsupported {
        /// TI's name of the command.
        command: &'static str,
        /// The controller asked.
        controller: Controller,
    },
    /// A field is out of its documented range.
    #[error("{what} is out of range")]
    OutOfRange {
        /// Which field and value.
        what: String,
    },
}

/// A checked reply: its flags and its data (the bytes after the header).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Reply {
    /// Flag byte as received.
    pub flags: u8,
    /// Sequence byte as received (equal to the request's).
    pub seq: u8,
    /// Length from the header.
    pub len: usize,
    /// The data bytes present in this report (at most `len`).
    pub data: Vec<u8>,
}

/// Checks the first report of a reply to the command `command` sent with
/// sequence `expected_seq`: at least a header, the error flag clear, the
/// same sequence byte. `data` holds what of the `len` data bytes this report
/// carries; a longer reply continues in further raw reports (see
/// [`continue_reply`]).
pub fn decode_reply(
    command: &'static str,
    expected_seq: u8,
    report: &[u8],
) -> Result<Reply, CodecError> {
    if report.len() < HEADER_LEN {
        return Err(CodecError::Short {
            command,
            got: report.len(),
            need: HEADER_LEN,
        });
    }
    let flags = report[0];
    if flags & FLAG_ERROR != 0 {
        return Err(CodecError::Nack { command });
    }
    let seq = report[1];
    if seq != expected_seq {
        return Err(CodecError::Sequence {
            command,
            expected: expected_seq,
            got: seq,
        });
    }
    let len = usize::from(u16::from_le_bytes([report[2], report[3]]));
    let here = (report.len() - HEADER_LEN).min(len);
    Ok(Reply {
        flags,
        seq,
        len,
        data: report[HEADER_LEN..HEADER_LEN + here].to_vec(),
    })
}

/// Appends a continuation report of `reply` (raw data, no header); returns
/// whether the reply is now complete.
pub fn continue_reply(reply: &mut Reply, report: &[u8]) -> bool {
    let missing = reply.len - reply.data.len();
    let take = missing.min(report.len());
    reply.data.extend_from_slice(&report[..take]);
    reply.data.len() == reply.len
}

/// Which pattern source the controller sequences from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DisplayMode {
    /// Ordinary video display of the video port.
    Video,
    /// Pattern sequence of images stored in the controller's flash
    /// (DLPC350: pattern mode + source flash; DLPC900: pre-stored pattern mode).
    PatternFromFlash,
    /// Pattern sequence of bit planes streamed through the video port
    /// (DLPC350: pattern mode + source video port; DLPC900: video pattern mode).
    PatternFromVideo,
    /// DLPC900 only: pattern on-the-fly (images loaded over USB/I2C).
    PatternOnTheFly,
}

/// Start, pause or stop the pattern sequence (0x1A24 on both controllers).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SequenceAction {
    /// Stop; the next start begins at the first pattern.
    Stop = 0,
    /// Pause; the next start re-displays the current pattern.
    Pause = 1,
    /// Start.
    Start = 2,
}

/// LED selection, bit 0 red, bit 1 green, bit 2 blue (both controllers).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Leds(pub u8);

impl Leds {
    /// No LED (DLPC900: all LEDs disabled; DLPC350: "no LED, pass through").
    pub const NONE: Leds = Leds(0);
    /// Red.
    pub const RED: Leds = Leds(0b001);
    /// Green.
    pub const GREEN: Leds = Leds(0b010);
    /// Blue.
    pub const BLUE: Leds = Leds(0b100);
    /// All three.
    pub const WHITE: Leds = Leds(0b111);
}

/// DLPC350 input trigger of a LUT entry \[pycrafter4500 `send_pattern_lut`\].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Trigger350 {
    /// Internal trigger (the exposure/period timer).
    Internal = 0,
    /// TRIG_IN_1 rising edge.
    ExternalPositive = 1,
    /// TRIG_IN_1 falling edge.
    ExternalNegative = 2,
    /// No trigger: continue from the previous pattern.
    Continue = 3,
}

/// One DLPC350 pattern LUT entry, 3 bytes (24 bits, LSB first):
/// bits 1:0 trigger, 7:2 pattern number, 11:8 bit depth, 15:12 LEDs,
/// 16 invert, 17 insert black, 18 buffer swap, 19 trigger-out-previous
/// (\[pycrafter4500\] `send_pattern_lut`, \[lcp4500.py\] `dlp350_AddToPatLut`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Lut350Entry {
    /// Input trigger.
    pub trigger: Trigger350,
    /// Pattern number within the 24-bit image (DLPU010 Table 2-66; for
    /// 1-bit patterns the bit plane 0..=23: G0..G7, R0..R7, B0..B7).
    pub pattern_number: u8,
    /// Bit depth 1..=8.
    pub bit_depth: u8,
    /// LEDs on.
    pub leds: Leds,
    /// Invert the pattern.
    pub invert: bool,
    /// Insert a black fill after the pattern (needs 230 µs before the next).
    pub insert_black: bool,
    /// Swap to the next image of the image LUT before this pattern.
    pub buffer_swap: bool,
    /// Keep TRIG_OUT_1 high from the previous pattern (shared exposure).
    pub trig_out_previous: bool,
}

impl Lut350Entry {
    /// The 3 payload bytes.
    pub fn to_bytes(&self) -> Result<[u8; 3], CodecError> {
        if self.pattern_number > 0x3F {
            return Err(range(
                "DLPC350 pattern number",
                self.pattern_number,
                "0..=63",
            ));
        }
        if !(1..=8).contains(&self.bit_depth) {
            return Err(range("DLPC350 bit depth", self.bit_depth, "1..=8"));
        }
        if self.leds.0 > 7 {
            return Err(range("LED select", self.leds.0, "0..=7"));
        }
        let mut word: u32 = self.trigger as u32 & 0x3;
        word |= u32::from(self.pattern_number & 0x3F) << 2;
        word |= u32::from(self.bit_depth & 0xF) << 8;
        word |= u32::from(self.leds.0 & 0x7) << 12;
        word |= u32::from(self.invert) << 16;
        word |= u32::from(self.insert_black) << 17;
        word |= u32::from(self.buffer_swap) << 18;
        word |= u32::from(self.trig_out_previous) << 19;
        let b = word.to_le_bytes();
        Ok([b[0], b[1], b[2]])
    }
}

/// One DLPC900 pattern LUT entry, 12 bytes (\[DLPU018J\] Pattern Display LUT
/// Definition 0x1A34; \[dlpc900_api.cpp\] `DLPC900_AddToPatLut`):
/// bytes 1:0 pattern index, 4:2 exposure µs, 5 = bit 0 clear, bits 3:1 bit
/// depth − 1, bits 6:4 LEDs, bit 7 wait for trigger; 8:6 dark time µs;
/// 9 bit 0 = 1 disables TRIG_OUT_2; 11:10 = bits 10:0 image index, 15:11 bit
/// position.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Lut900Entry {
    /// Index of this entry in the LUT.
    pub index: u16,
    /// Exposure in µs (24 bits).
    pub exposure_us: u32,
    /// Clear the pattern after the exposure.
    pub clear_after: bool,
    /// Bit depth 1..=8.
    pub bit_depth: u8,
    /// LEDs on.
    pub leds: Leds,
    /// Wait for TRIG_IN_1 before displaying.
    pub wait_for_trigger: bool,
    /// Dark time after the exposure in µs (24 bits).
    pub dark_us: u32,
    /// Pulse TRIG_OUT_2 for this pattern.
    pub trig_out2: bool,
    /// Image (flash or on-the-fly) index, 11 bits.
    pub image_index: u16,
    /// Bit position within the 24-bit image, 0..=23.
    pub bit_position: u8,
}

impl Lut900Entry {
    /// The 12 payload bytes.
    pub fn to_bytes(&self) -> Result<[u8; 12], CodecError> {
        if self.exposure_us > 0xFF_FFFF {
            return Err(range(
                "DLPC900 exposure (µs)",
                self.exposure_us,
                "0..=16777215",
            ));
        }
        if self.dark_us > 0xFF_FFFF {
            return Err(range(
                "DLPC900 dark time (µs)",
                self.dark_us,
                "0..=16777215",
            ));
        }
        if !(1..=8).contains(&self.bit_depth) {
            return Err(range("DLPC900 bit depth", self.bit_depth, "1..=8"));
        }
        if self.leds.0 > 7 {
            return Err(range("LED select", self.leds.0, "0..=7"));
        }
        if self.image_index > 0x7FF {
            return Err(range("DLPC900 image index", self.image_index, "0..=2047"));
        }
        if self.bit_position > 23 {
            return Err(range("DLPC900 bit position", self.bit_position, "0..=23"));
        }
        let mut out = [0u8; 12];
        out[0..2].copy_from_slice(&self.index.to_le_bytes());
        out[2..5].copy_from_slice(&self.exposure_us.to_le_bytes()[..3]);
        let mut options = u8::from(self.clear_after);
        options |= ((self.bit_depth - 1) & 0x7) << 1;
        options |= (self.leds.0 & 0x7) << 4;
        options |= u8::from(self.wait_for_trigger) << 7;
        out[5] = options;
        out[6..9].copy_from_slice(&self.dark_us.to_le_bytes()[..3]);
        out[9] = u8::from(!self.trig_out2);
        let last = (self.image_index & 0x7FF) | (u16::from(self.bit_position & 0x1F) << 11);
        out[10..12].copy_from_slice(&last.to_le_bytes());
        Ok(out)
    }
}

/// DLPC350 mailboxes (0x1A33) \[lcp4500.py `dlp350_OpenMailBox`\].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mailbox {
    /// Close all mailboxes.
    Close = 0,
    /// The image index LUT.
    ImageLut = 1,
    /// The pattern definition LUT.
    PatternLut = 2,
}

/// TRIG_OUT_1 configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrigOut {
    /// DLPC350 (0x1A1D, 3 bytes: invert, rising, falling): delays in steps of
    /// 107.2 ns, 0xBB = 0 µs \[lcp4500.py `dlp350_SetTrig1OutConfig`\].
    Dlpc350 {
        /// Active low.
        invert: bool,
        /// Rising-edge delay code.
        rising: u8,
        /// Falling-edge delay code.
        falling: u8,
    },
    /// DLPC900 (0x1A1D, 5 bytes: invert, rising i16, falling i16, LSB first)
    /// \[dlpc900_api.cpp `DLPC900_SetTrigOutConfig`\].
    Dlpc900 {
        /// Active low.
        invert: bool,
        /// Rising-edge delay.
        rising: i16,
        /// Falling-edge delay.
        falling: i16,
    },
}

/// The commands lamina sends, each with TI's name for error messages.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Command {
    /// 0x1A1B `DISP_MODE` (write).
    SetDisplayMode(DisplayMode),
    /// 0x1A22 `PAT_DISP_MODE`, DLPC350 only: 0 = video port, 3 = flash.
    SetPatternSource {
        /// Stream from the video port instead of flash.
        video_port: bool,
    },
    /// 0x1A23 `PAT_TRIG_MODE`, DLPC350 only: 0 = VSYNC, 1 = internal or TRIG_IN.
    SetPatternTriggerMode(u8),
    /// 0x1A31 `PAT_CONFIG` on the DLPC350: 4 bytes, entries − 1, repeat,
    /// patterns for TRIG_OUT_2 − 1, images − 1 \[lcp4500.py `dlp350_SetPatternConfig`\].
    PatternConfig350 {
        /// LUT entries 1..=128.
        entries: u16,
        /// Repeat the sequence.
        repeat: bool,
        /// Patterns between TRIG_OUT_2 pulses 1..=256.
        trig_out2_every: u16,
        /// Image LUT entries 1..=64.
        images: u16,
    },
    /// 0x1A31 `PAT_CONFIG` on the DLPC900: entries (u16), patterns to
    /// display (u32, 0 = repeat forever) \[DLPU018J Table 2-139\].
    PatternConfig900 {
        /// LUT entries.
        entries: u16,
        /// Patterns to display, 0 = forever.
        count: u32,
    },
    /// 0x1A33 `MBOX_CONTROL`, DLPC350.
    Mailbox(Mailbox),
    /// 0x1A32 `MBOX_ADDRESS`, DLPC350: offset 0..=127 in the open mailbox.
    MailboxAddress(u8),
    /// 0x1A34 `MBOX_DATA` with one DLPC350 pattern entry.
    PatternEntry350(Lut350Entry),
    /// 0x1A34 `MBOX_DATA` with the DLPC350 image LUT (flash image indices).
    ImageLut350(Vec<u8>),
    /// 0x1A34 Pattern Display LUT Definition, DLPC900.
    PatternEntry900(Lut900Entry),
    /// 0x1A29 `PAT_EXPO_PRD`, DLPC350: exposure then frame period, µs, u32
    /// each (\[pycrafter4500\] `set_exposure_frame_period`).
    ExposurePeriod {
        /// Exposure µs.
        exposure_us: u32,
        /// Frame period µs.
        period_us: u32,
    },
    /// 0x1A1D `TRIG_OUT1_CTL`.
    TrigOut1(TrigOut),
    /// 0x1A1A `LUT_VALID` write: start validation (DLPC350).
    StartValidation,
    /// 0x1A1A `LUT_VALID` read: validation status (DLPC350).
    ReadValidation,
    /// 0x1A24 `PAT_START_STOP`.
    Sequence(SequenceAction),
    /// 0x1A0A `STATUS_HW` read.
    ReadHardwareStatus,
    /// 0x1A0B `STATUS_SYS` read.
    ReadSystemStatus,
    /// 0x1A0C `STATUS_MAIN` read.
    ReadMainStatus,
    /// 0x0100 `READ_ERROR_CODE`, DLPC900 \[dlpc900_api.cpp CmdList\].
    ReadErrorCode,
}

impl Command {
    /// TI's name of the command (as in `CmdList`).
    pub fn name(&self) -> &'static str {
        match self {
            Self::SetDisplayMode(_) => "DISP_MODE",
            Self::SetPatternSource { .. } => "PAT_DISP_MODE",
            Self::SetPatternTriggerMode(_) => "PAT_TRIG_MODE",
            Self::PatternConfig350 { .. } | Self::PatternConfig900 { .. } => "PAT_CONFIG",
            Self::Mailbox(_) => "MBOX_CONTROL",
            Self::MailboxAddress(_) => "MBOX_ADDRESS",
            Self::PatternEntry350(_) | Self::ImageLut350(_) | Self::PatternEntry900(_) => {
                "MBOX_DATA"
            }
            Self::ExposurePeriod { .. } => "PAT_EXPO_PRD",
            Self::TrigOut1(_) => "TRIG_OUT1_CTL",
            Self::StartValidation | Self::ReadValidation => "LUT_VALID",
            Self::Sequence(_) => "PAT_START_STOP",
            Self::ReadHardwareStatus => "STATUS_HW",
            Self::ReadSystemStatus => "STATUS_SYS",
            Self::ReadMainStatus => "STATUS_MAIN",
            Self::ReadErrorCode => "READ_ERROR_CODE",
        }
    }

    /// Whether this is a read (the reply carries data).
    pub fn is_read(&self) -> bool {
        matches!(
            self,
            Self::ReadValidation
                | Self::ReadHardwareStatus
                | Self::ReadSystemStatus
                | Self::ReadMainStatus
                | Self::ReadErrorCode
        )
    }

    /// Opcode and payload on `controller`.
    pub fn encode(&self, controller: Controller) -> Result<(u16, Vec<u8>), CodecError> {
        use Controller::{Dlpc350, Dlpc900};
        let unsupported = || CodecError::Unsupported {
            command: self.name(),
            controller,
        };
        let out = match (self, controller) {
            // DLPC350: 0 video, 1 pattern [pycrafter4500 set_display_mode];
            // DLPC900: 0 video, 1 pre-stored, 2 video pattern, 3 on-the-fly
            // [DLPU018J Display Mode Selection].
            (Self::SetDisplayMode(mode), Dlpc350) => {
                let v = match mode {
                    DisplayMode::Video => 0,
                    DisplayMode::PatternFromFlash | DisplayMode::PatternFromVideo => 1,
                    DisplayMode::PatternOnTheFly => return Err(unsupported()),
                };
                (0x1A1B, vec![v])
            }
            (Self::SetDisplayMode(mode), Dlpc900) => {
                let v = match mode {
                    DisplayMode::Video => 0,
                    DisplayMode::PatternFromFlash => 1,
                    DisplayMode::PatternFromVideo => 2,
                    DisplayMode::PatternOnTheFly => 3,
                };
                (0x1A1B, vec![v])
            }
            // [pycrafter4500 set_pattern_input_source]: 0 video, 3 flash.
            (Self::SetPatternSource { video_port }, Dlpc350) => {
                (0x1A22, vec![if *video_port { 0 } else { 3 }])
            }
            (Self::SetPatternTriggerMode(mode), Dlpc350) => {
                if *mode > 4 {
                    return Err(range("DLPC350 pattern trigger mode", *mode, "0..=4"));
                }
                (0x1A23, vec![*mode])
            }
            (
                Self::PatternConfig350 {
                    entries,
                    repeat,
                    trig_out2_every,
                    images,
                },
                Dlpc350,
            ) => {
                let one_based = |v: u16, max: u16, what: &str| {
                    if v == 0 || v > max {
                        Err(range(what, v, &format!("1..={max}")))
                    } else {
                        Ok((v - 1) as u8)
                    }
                };
                (
                    0x1A31,
                    vec![
                        one_based(*entries, 128, "DLPC350 LUT entries")?,
                        u8::from(*repeat),
                        one_based(*trig_out2_every, 256, "DLPC350 patterns per TRIG_OUT_2")?,
                        one_based(*images, 64, "DLPC350 image LUT entries")?,
                    ],
                )
            }
            (Self::PatternConfig900 { entries, count }, Dlpc900) => {
                if *entries == 0 || *entries > 0x7FF {
                    return Err(range("DLPC900 LUT entries", *entries, "1..=2047"));
                }
                let mut p = entries.to_le_bytes().to_vec();
                p.extend_from_slice(&count.to_le_bytes());
                (0x1A31, p)
            }
            (Self::Mailbox(m), Dlpc350) => (0x1A33, vec![*m as u8]),
            (Self::MailboxAddress(a), Dlpc350) => {
                if *a > 127 {
                    return Err(range("DLPC350 mailbox address", *a, "0..=127"));
                }
                (0x1A32, vec![*a])
            }
            (Self::PatternEntry350(e), Dlpc350) => (0x1A34, e.to_bytes()?.to_vec()),
            (Self::ImageLut350(images), Dlpc350) => {
                if images.is_empty() || images.len() > 64 {
                    return Err(range("DLPC350 image LUT length", images.len(), "1..=64"));
                }
                // TI sends two entries swapped ("special case if 2 entries" in
                // DLPC350_SendImageLut, kept in [lcp4500.py dlp350_SendImageLut]).
                let mut p = images.clone();
                if p.len() == 2 {
                    p.swap(0, 1);
                }
                (0x1A34, p)
            }
            (Self::PatternEntry900(e), Dlpc900) => (0x1A34, e.to_bytes()?.to_vec()),
            (
                Self::ExposurePeriod {
                    exposure_us,
                    period_us,
                },
                Dlpc350,
            ) => {
                // "Either the exposure time must be equivalent to the frame
                // period, or … less than the frame period by 230 µs"
                // [pycrafter4500 set_exposure_frame_period docstring].
                if !(exposure_us == period_us || exposure_us.saturating_add(230) <= *period_us) {
                    return Err(CodecError::OutOfRange {
                        what: format!(
                            "exposure {exposure_us} µs with frame period {period_us} µs (equal, or at least 230 µs shorter)"
                        ),
                    });
                }
                let mut p = exposure_us.to_le_bytes().to_vec();
                p.extend_from_slice(&period_us.to_le_bytes());
                (0x1A29, p)
            }
            (
                Self::TrigOut1(TrigOut::Dlpc350 {
                    invert,
                    rising,
                    falling,
                }),
                Dlpc350,
            ) => (0x1A1D, vec![u8::from(*invert), *rising, *falling]),
            (
                Self::TrigOut1(TrigOut::Dlpc900 {
                    invert,
                    rising,
                    falling,
                }),
                Dlpc900,
            ) => {
                let mut p = vec![u8::from(*invert)];
                p.extend_from_slice(&rising.to_le_bytes());
                p.extend_from_slice(&falling.to_le_bytes());
                (0x1A1D, p)
            }
            // [pycrafter4500 start_pattern_lut_validate]: write one 0 byte.
            (Self::StartValidation, Dlpc350) => (0x1A1A, vec![0]),
            (Self::ReadValidation, Dlpc350) => (0x1A1A, vec![]),
            (Self::Sequence(a), _) => (0x1A24, vec![*a as u8]),
            (Self::ReadHardwareStatus, _) => (0x1A0A, vec![]),
            (Self::ReadSystemStatus, _) => (0x1A0B, vec![]),
            (Self::ReadMainStatus, _) => (0x1A0C, vec![]),
            (Self::ReadErrorCode, Dlpc900) => (0x0100, vec![]),
            _ => return Err(unsupported()),
        };
        Ok(out)
    }

    /// The framed message with sequence `seq`: reads and writes both ask for
    /// a reply, as TI's `PrepReadCmd`/`PrepWriteCmd` do, so every write is
    /// acknowledged and a NACK is seen.
    pub fn message(&self, controller: Controller, seq: u8) -> Result<Message, CodecError> {
        let (opcode, payload) = self.encode(controller)?;
        Ok(Message {
            read: self.is_read(),
            reply: true,
            seq,
            opcode,
            payload,
        })
    }
}

/// The DLPC350 validation status byte (0x1A1A read)
/// \[lcp4500.py `dlp350_CheckPatLutValidate`\].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Validation(pub u8);

impl Validation {
    /// Bit 7: the controller is still validating.
    pub fn busy(self) -> bool {
        self.0 & 0x80 != 0
    }
    /// Errors that make the sequence unusable (bits 0 and 1).
    pub fn errors(self) -> Vec<&'static str> {
        let mut out = Vec::new();
        if self.0 & 0x01 != 0 {
            out.push("exposure or frame period settings are invalid");
        }
        if self.0 & 0x02 != 0 {
            out.push("pattern numbers in the LUT are invalid");
        }
        out
    }
    /// Warnings (bits 2 to 4).
    pub fn warnings(self) -> Vec<&'static str> {
        let mut out = Vec::new();
        if self.0 & 0x04 != 0 {
            out.push("continuous TRIG_OUT_1 request or overlapping black sectors");
        }
        if self.0 & 0x08 != 0 {
            out.push("post vector not inserted before an externally triggered vector");
        }
        if self.0 & 0x10 != 0 {
            out.push("frame period and exposure differ by less than 230 µs");
        }
        out
    }
}

/// The three status bytes (0x1A0A, 0x1A0B, 0x1A0C).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Status {
    /// Hardware status.
    pub hardware: u8,
    /// System status.
    pub system: u8,
    /// Main status.
    pub main: u8,
}

impl Status {
    /// Hardware bit 0: internal initialisation succeeded \[DLPU018J Hardware Status\].
    pub fn initialised(&self) -> bool {
        self.hardware & 0x01 != 0
    }
    /// Hardware bits 6 and 7: the sequencer aborted or detected an error.
    pub fn sequencer_error(&self) -> bool {
        self.hardware & 0xC0 != 0
    }
    /// Main bit 1: the sequencer is running \[pycrafter4500 `get_main_status`\].
    pub fn sequencer_running(&self) -> bool {
        self.main & 0x02 != 0
    }
    /// Main bit 0: the DMD micromirrors are parked.
    pub fn dmd_parked(&self) -> bool {
        self.main & 0x01 != 0
    }
}

fn range(what: &str, value: impl fmt::Display, allowed: &str) -> CodecError {
    CodecError::OutOfRange {
        what: format!("{what} {value} (allowed {allowed})"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).unwrap())
            .collect()
    }

    fn padded(s: &str) -> [u8; REPORT_LEN] {
        let mut r = [0u8; REPORT_LEN];
        let b = hex(s);
        r[..b.len()].copy_from_slice(&b);
        r
    }

    // DLPU018J Table 1-5, Read Operation Example: 0x00 (report ID) 0xC0 0x11
    // 0x02 0x00 0x00 0x11. Without the report ID byte.
    #[test]
    fn read_frame_matches_dlpu018j_table_1_5() {
        let m = Message {
            read: true,
            reply: true,
            seq: 0x11,
            opcode: 0x1100,
            payload: vec![],
        };
        assert_eq!(m.encode().unwrap(), vec![padded("C0 11 02 00 00 11")]);
    }

    // DLPU018J Table 1-7, Write Operation Example (curtain color 511 each,
    // no reply): 0x00 0x00 0x12 0x08 0x00 0x00 0x11 0xFF 0x01 0xFF 0x01 0xFF 0x01.
    #[test]
    fn write_frame_matches_dlpu018j_table_1_7() {
        let m = Message {
            read: false,
            reply: false,
            seq: 0x12,
            opcode: 0x1100,
            payload: hex("FF 01 FF 01 FF 01"),
        };
        assert_eq!(
            m.encode().unwrap(),
            vec![padded("00 12 08 00 00 11 FF 01 FF 01 FF 01")]
        );
    }

    // DLPU018J, "Image On-The-Fly" example table, steps 1-4 and 19.
    #[test]
    fn dlpc900_payloads_match_the_dlpu018j_example() {
        let c = Controller::Dlpc900;
        let pattern0 = Lut900Entry {
            index: 0,
            exposure_us: 200,
            clear_after: true,
            bit_depth: 1,
            leds: Leds::RED,
            wait_for_trigger: false,
            dark_us: 0,
            trig_out2: true,
            image_index: 0,
            bit_position: 0,
        };
        let pattern1 = Lut900Entry {
            index: 1,
            exposure_us: 400,
            bit_depth: 2,
            leds: Leds::GREEN,
            bit_position: 1,
            ..pattern0
        };
        let cases = [
            (
                Command::SetDisplayMode(DisplayMode::PatternOnTheFly),
                0x1A1B,
                "03",
            ),
            (
                Command::PatternEntry900(pattern0),
                0x1A34,
                "00 00 C8 00 00 11 00 00 00 00 00 00",
            ),
            (
                Command::PatternEntry900(pattern1),
                0x1A34,
                "01 00 90 01 00 23 00 00 00 00 00 08",
            ),
            (
                Command::PatternConfig900 {
                    entries: 2,
                    count: 0,
                },
                0x1A31,
                "02 00 00 00 00 00",
            ),
            (Command::Sequence(SequenceAction::Start), 0x1A24, "02"),
        ];
        for (cmd, opcode, payload) in cases {
            assert_eq!(cmd.encode(c).unwrap(), (opcode, hex(payload)), "{cmd:?}");
        }
    }

    // pycrafter4500 get_main_status: command('r', 0x00, 0x1a, 0x0c, []) →
    // flags 0xC0, seq 0, length 2, then CMD3 (0x0C) before CMD2 (0x1A).
    #[test]
    fn dlpc350_status_read_matches_pycrafter4500() {
        let m = Command::ReadMainStatus
            .message(Controller::Dlpc350, 0)
            .unwrap();
        assert_eq!(m.encode().unwrap(), vec![padded("C0 00 02 00 0C 1A")]);
    }

    // The DLPC350 LUT entry from two independent implementations:
    // - pycrafter4500 pattern_mode(bit_depth=1, led_color=0b111), first entry:
    //   trig_type 1, pat_num 7 → byte0 = '000111'+'01' = 0x1D,
    //   byte1 = '0111'+'0001' = 0x71, byte2 = 0.
    // - lcp4500.py dlp350_AddToPatLut defaults (TrigType 0, PatNum 0,
    //   BitDepth 1, LEDSelect 7, InsertBlack) → lutWord 0x027100.
    #[test]
    fn dlpc350_lut_entry_matches_two_sources() {
        let first = Lut350Entry {
            trigger: Trigger350::ExternalPositive,
            pattern_number: 7,
            bit_depth: 1,
            leds: Leds::WHITE,
            invert: false,
            insert_black: false,
            buffer_swap: false,
            trig_out_previous: false,
        };
        assert_eq!(first.to_bytes().unwrap(), [0x1D, 0x71, 0x00]);
        let defaults = Lut350Entry {
            trigger: Trigger350::Internal,
            pattern_number: 0,
            insert_black: true,
            ..first
        };
        assert_eq!(defaults.to_bytes().unwrap(), [0x00, 0x71, 0x02]);
        // A full report: write + reply (0x40, TI PrepWriteCmd), length 3 + 2.
        let m = Command::PatternEntry350(first)
            .message(Controller::Dlpc350, 5)
            .unwrap();
        assert_eq!(
            m.encode().unwrap(),
            vec![padded("40 05 05 00 34 1A 1D 71 00")]
        );
    }

    // lcp4500.py dlp350_SetExposure_FramePeriod defaults: exposure 0x4010,
    // period 0x411A, exposure bytes first, LSB first.
    #[test]
    fn dlpc350_exposure_period_layout() {
        let cmd = Command::ExposurePeriod {
            exposure_us: 0x4010,
            period_us: 0x411A,
        };
        assert_eq!(
            cmd.encode(Controller::Dlpc350).unwrap(),
            (0x1A29, hex("10 40 00 00 1A 41 00 00"))
        );
        let too_close = Command::ExposurePeriod {
            exposure_us: 1000,
            period_us: 1100,
        };
        assert!(matches!(
            too_close.encode(Controller::Dlpc350),
            Err(CodecError::OutOfRange { .. })
        ));
    }

    // lcp4500.py dlp350_SetPatternConfig: [numLutEntries-1, repeat,
    // numPatsForTrigOut2-1, numImages-1]; dlp350_SetTrig1OutConfig defaults
    // [invert 0, 0xBB, 0xBB].
    #[test]
    fn dlpc350_config_and_trigger_layouts() {
        let cfg = Command::PatternConfig350 {
            entries: 9,
            repeat: false,
            trig_out2_every: 9,
            images: 1,
        };
        assert_eq!(
            cfg.encode(Controller::Dlpc350).unwrap(),
            (0x1A31, hex("08 00 08 00"))
        );
        let trig = Command::TrigOut1(TrigOut::Dlpc350 {
            invert: false,
            rising: 0xBB,
            falling: 0xBB,
        });
        assert_eq!(
            trig.encode(Controller::Dlpc350).unwrap(),
            (0x1A1D, hex("00 BB BB"))
        );
        // dlpc900_api.cpp DLPC900_SetTrigOutConfig: invert, rising LSB/MSB, falling LSB/MSB.
        let trig900 = Command::TrigOut1(TrigOut::Dlpc900 {
            invert: true,
            rising: -20,
            falling: 300,
        });
        assert_eq!(
            trig900.encode(Controller::Dlpc900).unwrap(),
            (0x1A1D, hex("01 EC FF 2C 01"))
        );
    }

    #[test]
    fn commands_missing_on_a_controller_are_refused_by_name() {
        let e = Command::StartValidation
            .encode(Controller::Dlpc900)
            .unwrap_err();
        assert_eq!(e.to_string(), "LUT_VALID does not exist on the dlpc900");
        assert!(Command::ReadErrorCode.encode(Controller::Dlpc350).is_err());
        assert!(
            Command::SetDisplayMode(DisplayMode::PatternOnTheFly)
                .encode(Controller::Dlpc350)
                .is_err()
        );
    }

    #[test]
    fn long_messages_continue_in_raw_reports() {
        let m = Message {
            read: false,
            reply: true,
            seq: 1,
            opcode: 0x1A34,
            payload: (0..100u8).collect(),
        };
        let reports = m.encode().unwrap();
        assert_eq!(reports.len(), 2);
        assert_eq!(&reports[0][..6], &[0x40, 1, 102, 0, 0x34, 0x1A]);
        assert_eq!(reports[0][6], 0);
        assert_eq!(reports[0][63], 57);
        assert_eq!(reports[1][0], 58);
        assert_eq!(reports[1][41], 99);
        assert!(reports[1][42..].iter().all(|&b| b == 0));
    }

    #[test]
    fn replies_are_checked_for_error_flag_sequence_and_length() {
        let ok = decode_reply("STATUS_MAIN", 7, &padded("C0 07 01 00 03")).unwrap();
        assert_eq!((ok.len, ok.data.clone()), (1, vec![3]));
        assert_eq!(
            decode_reply("STATUS_MAIN", 7, &padded("E0 07 01 00 03")).unwrap_err(),
            CodecError::Nack {
                command: "STATUS_MAIN"
            }
        );
        let e = decode_reply("PAT_START_STOP", 7, &padded("40 06 00 00")).unwrap_err();
        assert!(e.to_string().contains("PAT_START_STOP"), "{e}");
        assert!(matches!(
            e,
            CodecError::Sequence {
                expected: 7,
                got: 6,
                ..
            }
        ));
        assert!(matches!(
            decode_reply("STATUS_HW", 0, &[0xC0, 0]).unwrap_err(),
            CodecError::Short {
                got: 2,
                need: 4,
                ..
            }
        ));
        // A reply longer than one report continues raw.
        let mut long = decode_reply("X", 1, &padded("C0 01 64 00")).unwrap();
        assert_eq!(long.data.len(), 60);
        assert!(continue_reply(&mut long, &[9u8; 64]));
        assert_eq!(long.data.len(), 100);
    }

    #[test]
    fn validation_and_status_bits() {
        assert!(Validation(0x80).busy());
        assert_eq!(Validation(0x03).errors().len(), 2);
        assert_eq!(Validation(0x1C).warnings().len(), 3);
        assert!(Validation(0).errors().is_empty());
        let s = Status {
            hardware: 0x01,
            system: 0x01,
            main: 0x02,
        };
        assert!(s.initialised() && s.sequencer_running() && !s.dmd_parked());
        assert!(!s.sequencer_error());
    }
}
