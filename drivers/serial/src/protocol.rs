//! The lamina-trigger line protocol, version [`PROTOCOL_VERSION`]: command
//! encoding and reply parsing, shared by the host driver and the simulated
//! board (the table is in the crate docs).
//!
//! Everything here is pure: bytes in, values out, so it is tested without
//! any port.

use std::fmt;
use std::time::Duration;

/// The protocol version this crate speaks (sent in `HELLO`).
pub const PROTOCOL_VERSION: u32 = 1;
/// The name a board answers `HELLO` with.
pub const BOARD_NAME: &str = "lamina-trigger";
/// Longest line (without the `\n`) either side may send.
pub const MAX_LINE: usize = 63;
/// Largest delay after the latch, microseconds (1 s).
pub const MAX_DELAY_US: u32 = 1_000_000;
/// Largest pulse width, microseconds (100 ms).
pub const MAX_WIDTH_US: u32 = 100_000;
/// Largest number of armed pulses.
pub const MAX_ARM: u32 = 1_000_000;

/// Error codes a board sends in `ERR <code> <text>`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BoardError {
    /// 1: the command word is not known.
    UnknownCommand = 1,
    /// 2: an argument is missing, extra or not a decimal number.
    BadArgument = 2,
    /// 3: an argument is outside its range.
    OutOfRange = 3,
    /// 4: the host asked for a protocol version the board does not speak.
    UnsupportedVersion = 4,
    /// 5: the line was longer than [`MAX_LINE`] bytes (it was discarded).
    LineTooLong = 5,
}

impl BoardError {
    /// The numeric code on the wire.
    pub fn code(self) -> u32 {
        self as u32
    }

    /// The error for a wire code.
    pub fn from_code(code: u32) -> Option<Self> {
        Some(match code {
            1 => Self::UnknownCommand,
            2 => Self::BadArgument,
            3 => Self::OutOfRange,
            4 => Self::UnsupportedVersion,
            5 => Self::LineTooLong,
            _ => return None,
        })
    }
}

/// A host → board command.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Command {
    /// `HELLO <version>`: identify, offering the host's protocol version.
    Hello(u32),
    /// `DELAY <µs>`: delay from the latch (or `FIRE`) to the pulse.
    Delay(u32),
    /// `WIDTH <µs>`: pulse width.
    Width(u32),
    /// `ARM <n>`: fire on the next `n` latch edges (0 disarms).
    Arm(u32),
    /// `FIRE`: one pulse now (after the delay); the reply carries the count.
    Fire,
    /// `STATUS`: armed pulses, count, errors, delay, width.
    Status,
}

impl fmt::Display for Command {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Hello(v) => write!(f, "HELLO {v}"),
            Self::Delay(us) => write!(f, "DELAY {us}"),
            Self::Width(us) => write!(f, "WIDTH {us}"),
            Self::Arm(n) => write!(f, "ARM {n}"),
            Self::Fire => f.write_str("FIRE"),
            Self::Status => f.write_str("STATUS"),
        }
    }
}

impl Command {
    /// Parses one line as the board does; the error is what the board
    /// answers. Trailing `\r` and surrounding spaces are ignored.
    pub fn parse(line: &str) -> Result<Self, (BoardError, String)> {
        let mut words = line.trim().split(' ').filter(|w| !w.is_empty());
        let word = words.next().unwrap_or("");
        let args: Vec<&str> = words.collect();
        let number = |max: u32| -> Result<u32, (BoardError, String)> {
            let [arg] = args.as_slice() else {
                return Err((BoardError::BadArgument, format!("{word} takes one number")));
            };
            let n: u32 = arg
                .parse()
                .map_err(|_| (BoardError::BadArgument, format!("not a number: {arg}")))?;
            if n > max {
                return Err((BoardError::OutOfRange, format!("{word} {n} > {max}")));
            }
            Ok(n)
        };
        let no_args = |c: Command| {
            if args.is_empty() {
                Ok(c)
            } else {
                Err((BoardError::BadArgument, format!("{word} takes no argument")))
            }
        };
        match word {
            "HELLO" => number(u32::MAX).map(Self::Hello),
            "DELAY" => number(MAX_DELAY_US).map(Self::Delay),
            "WIDTH" => match number(MAX_WIDTH_US)? {
                0 => Err((BoardError::OutOfRange, "WIDTH 0 < 1".into())),
                n => Ok(Self::Width(n)),
            },
            "ARM" => number(MAX_ARM).map(Self::Arm),
            "FIRE" => no_args(Self::Fire),
            "STATUS" => no_args(Self::Status),
            "" => Err((BoardError::UnknownCommand, "empty line".into())),
            other => Err((
                BoardError::UnknownCommand,
                format!("unknown command {other}"),
            )),
        }
    }
}

/// The board's state as `STATUS` reports it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Status {
    /// Latch-triggered pulses still armed.
    pub armed: u32,
    /// Pulses fired since power-up.
    pub count: u64,
    /// Error replies sent plus latch edges missed since power-up.
    pub errors: u64,
    /// Delay, microseconds.
    pub delay_us: u32,
    /// Pulse width, microseconds.
    pub width_us: u32,
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "armed={} count={} errors={} delay={} width={}",
            self.armed, self.count, self.errors, self.delay_us, self.width_us
        )
    }
}

/// A board → host reply to one command.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Reply {
    /// `HELLO lamina-trigger <protocol> <firmware>`.
    Hello {
        /// The board's protocol version.
        protocol: u32,
        /// Firmware version string (no spaces).
        firmware: String,
    },
    /// `OK DELAY <µs>`.
    Delay(u32),
    /// `OK WIDTH <µs>`.
    Width(u32),
    /// `OK ARM <n>`.
    Arm(u32),
    /// `OK FIRE <count>`.
    Fired(u64),
    /// `OK STATUS armed=… count=… errors=… delay=… width=…`.
    Status(Status),
    /// `ERR <code> <text>`.
    Error {
        /// The wire code ([`BoardError::from_code`]); unknown codes are kept.
        code: u32,
        /// The board's text.
        text: String,
    },
}

impl fmt::Display for Reply {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Hello { protocol, firmware } => {
                write!(f, "HELLO {BOARD_NAME} {protocol} {firmware}")
            }
            Self::Delay(us) => write!(f, "OK DELAY {us}"),
            Self::Width(us) => write!(f, "OK WIDTH {us}"),
            Self::Arm(n) => write!(f, "OK ARM {n}"),
            Self::Fired(c) => write!(f, "OK FIRE {c}"),
            Self::Status(s) => write!(f, "OK STATUS {s}"),
            Self::Error { code, text } => write!(f, "ERR {code} {text}"),
        }
    }
}

/// Why a received line is not a reply.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Garbled {
    /// The line as received, escaped for printing.
    pub received: String,
}

/// Shows received bytes in a log: printable ASCII as is, the rest as
/// `\xNN`, cut after 80 characters.
pub fn escape(bytes: &[u8]) -> String {
    let mut s: String = bytes
        .iter()
        .take(80)
        .flat_map(|b| std::ascii::escape_default(*b))
        .map(char::from)
        .collect();
    if bytes.len() > 80 {
        s.push('…');
    }
    s
}

impl Reply {
    /// Parses one received line (without its `\n`; a trailing `\r` is
    /// ignored).
    pub fn parse(line: &[u8]) -> Result<Self, Garbled> {
        let garbled = || Garbled {
            received: escape(line),
        };
        let text = std::str::from_utf8(line).map_err(|_| garbled())?;
        let text = text.strip_suffix('\r').unwrap_or(text);
        if !text.is_ascii() || text.chars().any(|c| c.is_ascii_control()) {
            return Err(garbled());
        }
        let words: Vec<&str> = text.split(' ').collect();
        let num = |s: &str| s.parse::<u64>().map_err(|_| garbled());
        let num32 = |s: &str| s.parse::<u32>().map_err(|_| garbled());
        match words.as_slice() {
            ["HELLO", name, protocol, firmware] if *name == BOARD_NAME => Ok(Self::Hello {
                protocol: num32(protocol)?,
                firmware: firmware.to_string(),
            }),
            ["OK", "DELAY", us] => Ok(Self::Delay(num32(us)?)),
            ["OK", "WIDTH", us] => Ok(Self::Width(num32(us)?)),
            ["OK", "ARM", n] => Ok(Self::Arm(num32(n)?)),
            ["OK", "FIRE", c] => Ok(Self::Fired(num(c)?)),
            ["OK", "STATUS", fields @ ..] => {
                let mut status = Status::default();
                let mut seen = 0u8;
                for field in fields {
                    let (key, value) = field.split_once('=').ok_or_else(garbled)?;
                    match key {
                        "armed" => status.armed = num32(value)?,
                        "count" => status.count = num(value)?,
                        "errors" => status.errors = num(value)?,
                        "delay" => status.delay_us = num32(value)?,
                        "width" => status.width_us = num32(value)?,
                        // Later protocol revisions may add fields.
                        _ => continue,
                    }
                    seen += 1;
                }
                if seen < 5 {
                    return Err(garbled());
                }
                Ok(Self::Status(status))
            }
            ["ERR", code, rest @ ..] => Ok(Self::Error {
                code: num32(code)?,
                text: rest.join(" "),
            }),
            _ => Err(garbled()),
        }
    }
}

/// Whole microseconds of `d`, if it is a whole number of them no larger
/// than `max`.
pub fn whole_micros(d: Duration, max: u32) -> Option<u32> {
    if !d.subsec_nanos().is_multiple_of(1000) {
        return None;
    }
    u32::try_from(d.as_micros()).ok().filter(|us| *us <= max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_encode_as_the_table_says_and_parse_back() {
        let cases = [
            (Command::Hello(1), "HELLO 1"),
            (Command::Delay(2500), "DELAY 2500"),
            (Command::Width(100), "WIDTH 100"),
            (Command::Arm(54), "ARM 54"),
            (Command::Fire, "FIRE"),
            (Command::Status, "STATUS"),
        ];
        for (cmd, wire) in cases {
            assert_eq!(cmd.to_string(), wire);
            assert_eq!(Command::parse(wire), Ok(cmd.clone()));
            assert_eq!(Command::parse(&format!(" {wire}\r")), Ok(cmd));
        }
    }

    #[test]
    fn the_board_rejects_bad_commands_with_the_right_code() {
        let code = |l: &str| Command::parse(l).unwrap_err().0;
        assert_eq!(code("JUMP"), BoardError::UnknownCommand);
        assert_eq!(code("fire"), BoardError::UnknownCommand);
        assert_eq!(code(""), BoardError::UnknownCommand);
        assert_eq!(code("DELAY"), BoardError::BadArgument);
        assert_eq!(code("DELAY x"), BoardError::BadArgument);
        assert_eq!(code("DELAY -1"), BoardError::BadArgument);
        assert_eq!(code("DELAY 1 2"), BoardError::BadArgument);
        assert_eq!(code("FIRE 1"), BoardError::BadArgument);
        assert_eq!(code("DELAY 1000001"), BoardError::OutOfRange);
        assert_eq!(code("WIDTH 0"), BoardError::OutOfRange);
        assert_eq!(code("WIDTH 100001"), BoardError::OutOfRange);
        assert_eq!(code("ARM 1000001"), BoardError::OutOfRange);
        for c in 1..=5 {
            assert_eq!(BoardError::from_code(c).unwrap().code(), c);
        }
        assert_eq!(BoardError::from_code(6), None);
    }

    #[test]
    fn replies_round_trip_and_garbage_is_reported_escaped() {
        let status = Status {
            armed: 3,
            count: 17,
            errors: 1,
            delay_us: 2500,
            width_us: 100,
        };
        let cases = [
            (
                Reply::Hello {
                    protocol: 1,
                    firmware: "1.0.0".into(),
                },
                "HELLO lamina-trigger 1 1.0.0",
            ),
            (Reply::Delay(2500), "OK DELAY 2500"),
            (Reply::Width(100), "OK WIDTH 100"),
            (Reply::Arm(3), "OK ARM 3"),
            (Reply::Fired(17), "OK FIRE 17"),
            (
                Reply::Status(status),
                "OK STATUS armed=3 count=17 errors=1 delay=2500 width=100",
            ),
            (
                Reply::Error {
                    code: 3,
                    text: "WIDTH 0 < 1".into(),
                },
                "ERR 3 WIDTH 0 < 1",
            ),
        ];
        for (reply, wire) in cases {
            assert_eq!(reply.to_string(), wire);
            assert_eq!(Reply::parse(wire.as_bytes()), Ok(reply.clone()));
            assert_eq!(Reply::parse(format!("{wire}\r").as_bytes()), Ok(reply));
        }
        // Unknown STATUS fields are skipped; missing ones are garbage.
        assert!(
            Reply::parse(b"OK STATUS armed=0 count=1 errors=0 delay=0 width=1 temp=40").is_ok()
        );
        for bad in [
            &b"OK STATUS armed=0 count=1"[..],
            b"OK FIRE x",
            b"HELLO other-board 1 1.0",
            b"\xff\xfe\x00OK",
            b"OK FIRE 1\x1b[0m",
            b"",
        ] {
            let g = Reply::parse(bad).unwrap_err();
            assert_eq!(g.received, escape(bad));
        }
        assert_eq!(escape(b"\xff\x00A"), "\\xff\\x00A");
    }

    #[test]
    fn durations_must_be_whole_microseconds_in_range() {
        assert_eq!(
            whole_micros(Duration::from_micros(2500), MAX_DELAY_US),
            Some(2500)
        );
        assert_eq!(whole_micros(Duration::from_nanos(1500), MAX_DELAY_US), None);
        assert_eq!(whole_micros(Duration::from_secs(2), MAX_DELAY_US), None);
        assert_eq!(
            whole_micros(Duration::from_secs(1), MAX_DELAY_US),
            Some(1_000_000)
        );
    }
}
