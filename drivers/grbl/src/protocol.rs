//! GRBL 1.1's wire format: the lines and real-time bytes a host sends, and
//! the lines it receives ([`Message`]), from gnea/grbl's
//! `doc/markdown/interface.md` and `grbl/report.c`.
//!
//! Pure functions only: no I/O, no time. [`GrblStage`](crate::GrblStage)
//! and the simulator both use them, so the two agree on every byte.

use std::fmt;

/// GRBL's serial line: 115200 baud, 8N1 (`grbl/config.h` `BAUD_RATE`).
pub const BAUD_RATE: u32 = 115_200;
/// GRBL's serial receive buffer, bytes (`[OPT:…,15,128]` on an Uno).
pub const RX_BUFFER_SIZE: usize = 128;
/// How many bytes the host lets be in flight, sent but not yet answered
/// with `ok`/`error`: one short of [`RX_BUFFER_SIZE`], as gnea's
/// `doc/script/stream.py` counts.
pub const RX_BUDGET: usize = RX_BUFFER_SIZE - 1;
/// GRBL's line buffer (`LINE_BUFFER_SIZE`): a line keeps at most one
/// character less, and a longer one is answered `error:11` unexecuted.
pub const LINE_BUFFER_SIZE: usize = 80;
/// The longest line the host sends, without its `\n` (GRBL drops white
/// space before counting; the host counts it, to be safe).
pub const MAX_LINE_LEN: usize = LINE_BUFFER_SIZE - 1;

/// Real-time command: status report query (`<…>` comes back).
pub const STATUS_QUERY: u8 = b'?';
/// Real-time command: feed hold (a jog is cancelled by it).
pub const FEED_HOLD: u8 = b'!';
/// Real-time command: cycle start / resume after a hold.
pub const CYCLE_START: u8 = b'~';
/// Real-time command: soft reset (ctrl-x). In motion it raises `ALARM:3`.
pub const SOFT_RESET: u8 = 0x18;
/// Real-time command: safety door.
pub const SAFETY_DOOR: u8 = 0x84;
/// Real-time command: jog cancel (decelerates, flushes queued jogs, Idle).
pub const JOG_CANCEL: u8 = 0x85;

/// Whether GRBL picks `byte` out of the stream as a real-time command
/// (it never reaches the line buffer).
pub fn is_realtime(byte: u8) -> bool {
    matches!(byte, STATUS_QUERY | FEED_HOLD | CYCLE_START | SOFT_RESET) || byte >= 0x80
}

/// Which firmware a welcome line names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Firmware {
    /// gnea/grbl 1.1 (Arduino Uno/Nano, CNC shield).
    Grbl,
    /// grblHAL (32-bit boards), `GrblHAL 1.1f ['$' or '$HELP' for help]`.
    GrblHal,
    /// FluidNC (ESP32), `Grbl 3.7.8 [FluidNC v3.7.8 (wifi) '$' for help]`.
    FluidNc,
}

impl fmt::Display for Firmware {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Grbl => "Grbl",
            Self::GrblHal => "grblHAL",
            Self::FluidNc => "FluidNC",
        })
    }
}

/// The welcome line a GRBL prints after every reset (power-up, DTR,
/// ctrl-x, a brown-out): `Grbl 1.1h ['$' for help]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Welcome {
    /// The firmware family.
    pub firmware: Firmware,
    /// Its version as printed (`1.1h`, `3.7.8`).
    pub version: String,
    /// The whole line as received.
    pub line: String,
}

impl Welcome {
    /// Whether lamina speaks this firmware's protocol: Grbl ≥ 1.1 (0.9's
    /// status reports differ), any grblHAL, FluidNC.
    pub fn is_supported(&self) -> bool {
        match self.firmware {
            Firmware::GrblHal | Firmware::FluidNc => true,
            Firmware::Grbl => {
                let mut parts = self.version.split('.');
                let major: u32 = parts.next().and_then(|m| m.parse().ok()).unwrap_or(0);
                let minor: u32 = parts
                    .next()
                    .map(|m| m.trim_end_matches(|c: char| c.is_ascii_alphabetic()))
                    .and_then(|m| m.parse().ok())
                    .unwrap_or(0);
                (major, minor) >= (1, 1)
            }
        }
    }

    fn parse(line: &str) -> Option<Self> {
        // Noise from the boot loader may precede the name on the same line.
        let start = line.find("Grbl")?;
        let text = &line[start..];
        let (name, rest) = text.split_once(' ')?;
        let (version, tail) = rest.split_once(' ')?;
        let tail = tail.trim();
        if !version.starts_with(|c: char| c.is_ascii_digit())
            || !tail.starts_with('[')
            || !tail.ends_with(']')
            || !tail.contains("help")
        {
            return None;
        }
        let firmware = match name {
            "Grbl" if tail.contains("FluidNC") => Firmware::FluidNc,
            "Grbl" => Firmware::Grbl,
            "GrblHAL" | "grblHAL" => Firmware::GrblHal,
            _ => return None,
        };
        Some(Self {
            firmware,
            version: version.to_string(),
            line: line.to_string(),
        })
    }
}

/// The state field of a status report.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum MachineState {
    /// Ready.
    Idle,
    /// Running G-code motion.
    Run,
    /// Feed hold: `Hold:1` decelerating, `Hold:0` stopped and ready to resume.
    Hold(u8),
    /// Jogging.
    Jog,
    /// Alarm: locked until `$H`, `$X` or, after a critical one, a reset.
    Alarm,
    /// Safety door (`Door:0`…`Door:3`).
    Door(u8),
    /// G-code check mode (`$C`).
    Check,
    /// Homing (GRBL does not answer `?` then; some forks do).
    Home,
    /// Sleep mode (`$SLP`).
    Sleep,
    /// A state of a fork (grblHAL's `Tool`), as printed.
    Other(String),
}

impl MachineState {
    fn parse(field: &str) -> Self {
        let (name, sub) = match field.split_once(':') {
            Some((n, s)) => (n, s.parse().ok()),
            None => (field, None),
        };
        match name {
            "Idle" => Self::Idle,
            "Run" => Self::Run,
            "Hold" => Self::Hold(sub.unwrap_or(0)),
            "Jog" => Self::Jog,
            "Alarm" => Self::Alarm,
            "Door" => Self::Door(sub.unwrap_or(0)),
            "Check" => Self::Check,
            "Home" => Self::Home,
            "Sleep" => Self::Sleep,
            _ => Self::Other(field.to_string()),
        }
    }
}

impl fmt::Display for MachineState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Idle => f.write_str("Idle"),
            Self::Run => f.write_str("Run"),
            Self::Hold(n) => write!(f, "Hold:{n}"),
            Self::Jog => f.write_str("Jog"),
            Self::Alarm => f.write_str("Alarm"),
            Self::Door(n) => write!(f, "Door:{n}"),
            Self::Check => f.write_str("Check"),
            Self::Home => f.write_str("Home"),
            Self::Sleep => f.write_str("Sleep"),
            Self::Other(s) => f.write_str(s),
        }
    }
}

/// Positions of X, Y, Z in mm (Z 0 on a machine that reports two axes;
/// axes beyond Z are ignored).
pub type Axes = [f64; 3];

/// Which position a status report carries (`$10` bit 0 chooses).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ReportedPosition {
    /// `MPos:` machine position.
    Machine(Axes),
    /// `WPos:` work position, `MPos − WCO`.
    Work(Axes),
}

/// One real-time status report, `<Idle|MPos:0.000,0.000,0.000|FS:0,0>`.
#[derive(Clone, Debug, PartialEq)]
pub struct StatusReport {
    /// The machine state.
    pub state: MachineState,
    /// `MPos` or `WPos`.
    pub position: ReportedPosition,
    /// `WCO:` work coordinate offset, when this report has one (GRBL sends
    /// it every 10 to 30 reports and when it changes).
    pub wco: Option<Axes>,
    /// Current speed, mm/min (`F:` or the first of `FS:`).
    pub feed: Option<f64>,
    /// Input pins that are triggered (`Pn:XYZ…`), empty if none.
    pub pins: String,
}

impl StatusReport {
    /// Parses the text between `<` and `>`.
    fn parse(body: &str) -> Option<Self> {
        let mut fields = body.split('|');
        let state = MachineState::parse(fields.next()?);
        let mut position = None;
        let mut report = Self {
            state,
            position: ReportedPosition::Machine([0.0; 3]),
            wco: None,
            feed: None,
            pins: String::new(),
        };
        for field in fields {
            let (key, value) = field.split_once(':')?;
            match key {
                "MPos" => position = Some(ReportedPosition::Machine(parse_axes(value)?)),
                "WPos" => position = Some(ReportedPosition::Work(parse_axes(value)?)),
                "WCO" => report.wco = Some(parse_axes(value)?),
                "F" | "FS" => report.feed = value.split(',').next()?.parse().ok(),
                "Pn" => report.pins = value.to_string(),
                _ => {} // Bf, Ln, Ov, A and forks' fields
            }
        }
        report.position = position?;
        Some(report)
    }

    /// The machine position, from `MPos`, or from `WPos` plus the `wco`
    /// given (this report's, else the last one seen); `None` for a `WPos`
    /// report with no offset known yet.
    pub fn machine_position(&self, last_wco: Option<Axes>) -> Option<Axes> {
        match self.position {
            ReportedPosition::Machine(m) => Some(m),
            ReportedPosition::Work(w) => {
                let wco = self.wco.or(last_wco)?;
                Some([w[0] + wco[0], w[1] + wco[1], w[2] + wco[2]])
            }
        }
    }
}

fn parse_axes(value: &str) -> Option<Axes> {
    let mut axes = [0.0; 3];
    let mut n = 0;
    for (i, v) in value.split(',').enumerate() {
        let v: f64 = v.parse().ok()?;
        if !v.is_finite() {
            return None;
        }
        if i < 3 {
            axes[i] = v;
        }
        n += 1;
    }
    (n >= 2).then_some(axes)
}

/// One line received from GRBL (without `\r\n`).
#[derive(Clone, Debug, PartialEq)]
pub enum Message {
    /// `ok`: the oldest unanswered line was executed or queued.
    Ok,
    /// `error:N`: the oldest unanswered line was refused.
    Error(u8),
    /// `ALARM:N`: pushed at any time.
    Alarm(u8),
    /// `<…>`: a status report.
    Status(StatusReport),
    /// The welcome line: the controller has just reset.
    Welcome(Welcome),
    /// `[MSG:…]`: a feedback message (its text).
    Feedback(String),
    /// `$N=value` (a line of the `$$` listing); non-numeric values (some
    /// grblHAL settings are strings) are kept as `None`.
    Setting(u16, Option<f64>),
    /// Other bracketed or informational lines (`[GC:…]`, `[VER:…]`,
    /// `[OPT:…]`, `[HLP:…]`, `>…:ok` startup lines).
    Info(String),
    /// An empty line (GRBL's welcome is preceded by one).
    Empty,
    /// Anything else: noise, a line cut by a reset, bytes that are not
    /// ASCII (escaped).
    Unknown(String),
}

impl Message {
    /// Parses one received line; a trailing `\r` is ignored.
    pub fn parse(raw: &[u8]) -> Self {
        let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
        let Some(line) = std::str::from_utf8(raw).ok().filter(|l| l.is_ascii()) else {
            // A welcome behind line noise still means the controller reset:
            // missing it would be trusting a lost position.
            return match Welcome::parse(&String::from_utf8_lossy(raw)) {
                Some(w) => Self::Welcome(w),
                None => Self::Unknown(escape(raw)),
            };
        };
        let line = line.trim();
        if line.is_empty() {
            return Self::Empty;
        }
        if line == "ok" {
            return Self::Ok;
        }
        if let Some(n) = line.strip_prefix("error:") {
            return n
                .parse()
                .map_or_else(|_| Self::Unknown(line.into()), Self::Error);
        }
        if let Some(n) = line.strip_prefix("ALARM:") {
            return n
                .parse()
                .map_or_else(|_| Self::Unknown(line.into()), Self::Alarm);
        }
        if let Some(body) = line.strip_prefix('<').and_then(|l| l.strip_suffix('>')) {
            return StatusReport::parse(body)
                .map_or_else(|| Self::Unknown(line.into()), Self::Status);
        }
        if let Some(text) = line.strip_prefix("[MSG:").and_then(|l| l.strip_suffix(']')) {
            return Self::Feedback(text.to_string());
        }
        if let Some(w) = Welcome::parse(line) {
            return Self::Welcome(w);
        }
        if let Some(setting) = line.strip_prefix('$')
            && let Some((n, v)) = setting.split_once('=')
            && let Ok(n) = n.parse()
        {
            return Self::Setting(n, v.trim().parse().ok().filter(|v: &f64| v.is_finite()));
        }
        if line.starts_with('[') || line.starts_with('>') {
            return Self::Info(line.to_string());
        }
        Self::Unknown(line.to_string())
    }
}

/// The feedback message of a critical alarm: GRBL ignores everything but
/// a soft reset after it.
pub const MSG_RESET_TO_CONTINUE: &str = "Reset to continue";
/// The feedback message of the alarm lock (after a reset with homing on).
pub const MSG_ALARM_LOCK: &str = "'$H'|'$X' to unlock";
/// The feedback message of `$X`.
pub const MSG_UNLOCKED: &str = "Caution: Unlocked";

/// A coordinate as lamina sends it: mm with GRBL's 3 decimals, no `-0`.
pub fn format_mm(value: f64) -> String {
    let s = format!("{value:.3}");
    if s == "-0.000" { "0.000".into() } else { s }
}

/// A feed rate as lamina sends it: mm/min, at most 3 decimals, trailing
/// zeros dropped (`F1000`, `F12.5`).
pub fn format_feed(feed_mm_min: f64) -> String {
    let s = format!("{feed_mm_min:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// The jog line that moves X and Y to `target` in machine coordinates at
/// `feed_mm_min`: `$J=G53 G90 X-10.000 Y-20.000 F1000`. A jog (unlike
/// `G0`) beyond the soft limits is refused with `error:15` rather than an
/// alarm, and is cancelled by `!` or 0x85.
pub fn jog_line(target: [f64; 2], feed_mm_min: f64) -> String {
    format!(
        "$J=G53 G90 X{} Y{} F{}",
        format_mm(target[0]),
        format_mm(target[1]),
        format_feed(feed_mm_min)
    )
}

/// Bytes as text: printable ASCII as is, the rest `\xNN`.
pub fn escape(bytes: &[u8]) -> String {
    let mut s = String::with_capacity(bytes.len());
    for &b in bytes {
        if b.is_ascii_graphic() || b == b' ' {
            s.push(b as char);
        } else {
            s.push_str(&format!("\\x{b:02x}"));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn responses_and_push_messages_parse() {
        assert_eq!(Message::parse(b"ok\r"), Message::Ok);
        assert_eq!(Message::parse(b"error:15\r"), Message::Error(15));
        assert_eq!(Message::parse(b"ALARM:1\r"), Message::Alarm(1));
        assert_eq!(Message::parse(b"\r"), Message::Empty);
        assert_eq!(
            Message::parse(b"[MSG:'$H'|'$X' to unlock]\r"),
            Message::Feedback(MSG_ALARM_LOCK.into())
        );
        assert_eq!(
            Message::parse(b"$130=200.000"),
            Message::Setting(130, Some(200.0))
        );
        assert_eq!(Message::parse(b"$22=1"), Message::Setting(22, Some(1.0)));
        assert_eq!(Message::parse(b"$300=grblHAL"), Message::Setting(300, None));
        assert_eq!(
            Message::parse(b"[OPT:V,15,128]"),
            Message::Info("[OPT:V,15,128]".into())
        );
        assert_eq!(
            Message::parse(b"error:x"),
            Message::Unknown("error:x".into())
        );
        assert_eq!(
            Message::parse(b"\xffok"),
            Message::Unknown("\\xffok".into())
        );
    }

    #[test]
    fn status_reports_parse_with_either_position_and_any_fields() {
        let Message::Status(r) =
            Message::parse(b"<Jog|MPos:-10.500,-2.000,-1.000|FS:480,0|Pn:XZ>\r")
        else {
            panic!()
        };
        assert_eq!(r.state, MachineState::Jog);
        assert_eq!(r.position, ReportedPosition::Machine([-10.5, -2.0, -1.0]));
        assert_eq!(r.feed, Some(480.0));
        assert_eq!(r.pins, "XZ");
        assert_eq!(r.machine_position(None), Some([-10.5, -2.0, -1.0]));

        let Message::Status(r) =
            Message::parse(b"<Hold:1|WPos:1.000,2.000,3.000|Bf:15,128|WCO:-5.000,-5.000,0.000>")
        else {
            panic!()
        };
        assert_eq!(r.state, MachineState::Hold(1));
        assert_eq!(r.machine_position(None), Some([-4.0, -3.0, 3.0]));
        let Message::Status(r) = Message::parse(b"<Idle|WPos:1.000,2.000,3.000|FS:0,0>") else {
            panic!()
        };
        assert_eq!(r.machine_position(None), None);
        assert_eq!(
            r.machine_position(Some([1.0, 1.0, 1.0])),
            Some([2.0, 3.0, 4.0])
        );
        // grblHAL with more axes, a fork's state.
        let Message::Status(r) = Message::parse(b"<Tool|MPos:1.000,2.000,3.000,4.000>") else {
            panic!()
        };
        assert_eq!(r.state, MachineState::Other("Tool".into()));
        assert_eq!(r.machine_position(None), Some([1.0, 2.0, 3.0]));
        // Cut by a reset: not a report.
        assert!(matches!(
            Message::parse(b"<Jog|MPos:1.0"),
            Message::Unknown(_)
        ));
        assert!(matches!(
            Message::parse(b"<Idle|FS:0,0>"),
            Message::Unknown(_)
        ));
    }

    #[test]
    fn welcome_lines_of_grbl_grblhal_and_fluidnc_are_recognised() {
        let w = |line: &str| match Message::parse(line.as_bytes()) {
            Message::Welcome(w) => Some((w.firmware, w.version.clone(), w.is_supported())),
            _ => None,
        };
        assert_eq!(
            w("Grbl 1.1h ['$' for help]\r"),
            Some((Firmware::Grbl, "1.1h".into(), true))
        );
        assert_eq!(
            w("GrblHAL 1.1f ['$' or '$HELP' for help]"),
            Some((Firmware::GrblHal, "1.1f".into(), true))
        );
        assert_eq!(
            w("Grbl 3.7.8 [FluidNC v3.7.8 (wifi) '$' for help]"),
            Some((Firmware::FluidNc, "3.7.8".into(), true))
        );
        // Line noise before it (a reset cuts the line being sent).
        assert_eq!(
            w("xxGrbl 1.1f ['$' for help]"),
            Some((Firmware::Grbl, "1.1f".into(), true))
        );
        let Message::Welcome(noisy) = Message::parse(b"\xff\xfeGrbl 1.1h ['$' for help]\r") else {
            panic!()
        };
        assert_eq!(noisy.version, "1.1h");
        assert_eq!(
            w("Grbl 0.9j ['$' for help]"),
            Some((Firmware::Grbl, "0.9j".into(), false))
        );
        assert_eq!(w("Grbl is great [help]x"), None);
        assert_eq!(w("[MSG:Grbl 1.1h ['$' for help]]"), None);
    }

    #[test]
    fn jog_lines_are_machine_coordinates_with_three_decimals() {
        assert_eq!(
            jog_line([-150.0, -87.5], 1000.0),
            "$J=G53 G90 X-150.000 Y-87.500 F1000"
        );
        assert_eq!(
            jog_line([-0.0001, -1.23456], 12.5),
            "$J=G53 G90 X0.000 Y-1.235 F12.5"
        );
        assert!(jog_line([-9999.999, -9999.999], 99999.999).len() <= MAX_LINE_LEN);
        assert!(is_realtime(b'?') && is_realtime(JOG_CANCEL) && !is_realtime(b'$'));
    }
}
