//! [`SerialTrigger`]: the [`TriggerController`] that speaks the
//! lamina-trigger protocol through any [`Transport`].
//!
//! One command, one reply: each call discards stale input (a late reply to
//! a command that timed out), writes one line and reads until the reply,
//! skipping `#` comment lines, all within the call's timeout.

use std::time::{Duration, Instant};

use lamina_drivers::{DeviceInfo, DriverError, Result, TriggerController};

use crate::protocol::{
    BoardError, Command, MAX_DELAY_US, MAX_WIDTH_US, PROTOCOL_VERSION, Reply, Status, whole_micros,
};
use crate::transport::{Transport, to_driver_error};

/// How long one configuration or status command may take.
pub const COMMAND_TIMEOUT: Duration = Duration::from_millis(500);
/// How long each `HELLO` attempt waits before it is sent again (a board
/// that resets when the port opens is deaf for a moment).
pub const HELLO_RETRY: Duration = Duration::from_millis(250);

/// A lamina-trigger board behind a [`Transport`].
#[derive(Debug)]
pub struct SerialTrigger<T: Transport> {
    transport: T,
    info: DeviceInfo,
    firmware: String,
    last_count: Option<u64>,
}

impl<T: Transport> SerialTrigger<T> {
    /// Greets the board (`HELLO`, resent every [`HELLO_RETRY`] for up to
    /// `hello_timeout`) and checks it speaks our protocol version.
    pub fn connect(transport: T, info: DeviceInfo, hello_timeout: Duration) -> Result<Self> {
        let mut trigger = Self {
            transport,
            info,
            firmware: String::new(),
            last_count: None,
        };
        let deadline = Instant::now() + hello_timeout;
        loop {
            let attempt = HELLO_RETRY.min(deadline.saturating_duration_since(Instant::now()));
            match trigger.call(Command::Hello(PROTOCOL_VERSION), attempt, "hello") {
                Ok(Reply::Hello { protocol, firmware }) => {
                    if protocol != PROTOCOL_VERSION {
                        return Err(DriverError::Unsupported {
                            device: trigger.device(),
                            what: format!(
                                "lamina-trigger protocol {protocol} (firmware {firmware}); this lamina speaks {PROTOCOL_VERSION}: flash drivers/firmware/lamina-trigger"
                            ),
                        });
                    }
                    trigger.firmware = firmware;
                    return Ok(trigger);
                }
                Ok(other) => {
                    return Err(trigger.unexpected(&Command::Hello(PROTOCOL_VERSION), &other));
                }
                Err(DriverError::Timeout { .. }) if Instant::now() < deadline => continue,
                Err(DriverError::Timeout { operation, .. }) => {
                    return Err(DriverError::Timeout {
                        device: trigger.device(),
                        operation,
                        after: hello_timeout,
                    });
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// The firmware version the board reported.
    pub fn firmware(&self) -> &str {
        &self.firmware
    }

    /// The transport (tests inspect what was written).
    pub fn transport(&self) -> &T {
        &self.transport
    }

    /// Arms `n` pulses fired by the projector's latch input (0 disarms).
    pub fn arm(&mut self, n: u32) -> Result<()> {
        let cmd = Command::Arm(n);
        match self.call(cmd.clone(), COMMAND_TIMEOUT, "arm")? {
            Reply::Arm(got) if got == n => Ok(()),
            other => Err(self.unexpected(&cmd, &other)),
        }
    }

    /// The board's state.
    pub fn status(&mut self) -> Result<Status> {
        match self.call(Command::Status, COMMAND_TIMEOUT, "status")? {
            Reply::Status(s) => Ok(s),
            other => Err(self.unexpected(&Command::Status, &other)),
        }
    }

    fn device(&self) -> String {
        self.info.id.clone()
    }

    fn unexpected(&self, sent: &Command, got: &Reply) -> DriverError {
        DriverError::Protocol {
            device: self.device(),
            reason: format!("sent `{sent}`, got the reply `{got}`"),
        }
    }

    /// Sends `cmd` and returns its reply; `ERR` replies become errors.
    fn call(&mut self, cmd: Command, timeout: Duration, operation: &'static str) -> Result<Reply> {
        let device = self.device();
        let io = |e| to_driver_error(&device, operation, timeout, e);
        self.transport.discard_input().map_err(io)?;
        let line = cmd.to_string();
        self.transport.write_line(&line).map_err(io)?;
        let deadline = Instant::now() + timeout;
        let reply = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let received = self.transport.read_line(left).map_err(io)?;
            if received.first() == Some(&b'#') {
                continue; // informational line (boot banner)
            }
            break Reply::parse(&received).map_err(|g| DriverError::Protocol {
                device: device.clone(),
                reason: format!("sent `{line}`, received `{}`", g.received),
            })?;
        };
        match reply {
            Reply::Error { code, text } => {
                let reason = format!("board rejected `{line}`: ERR {code} {text}");
                Err(match BoardError::from_code(code) {
                    Some(BoardError::OutOfRange) => DriverError::InvalidSetting { device, reason },
                    Some(BoardError::UnsupportedVersion) => DriverError::Unsupported {
                        device,
                        what: reason,
                    },
                    _ => DriverError::Protocol { device, reason },
                })
            }
            reply => Ok(reply),
        }
    }

    fn check_count(&mut self, count: u64) -> Result<u64> {
        if let Some(last) = self.last_count
            && count < last
        {
            return Err(DriverError::Protocol {
                device: self.device(),
                reason: format!(
                    "pulse count went back from {last} to {count} (did the board reset?)"
                ),
            });
        }
        self.last_count = Some(count);
        Ok(count)
    }
}

impl<T: Transport> TriggerController for SerialTrigger<T> {
    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    /// Sends `DELAY` then `WIDTH`. Both must be whole microseconds; the
    /// delay at most 1 s, the width 1 µs to 100 ms.
    fn configure(&mut self, delay: Duration, width: Duration) -> Result<()> {
        let invalid = |reason: String| DriverError::InvalidSetting {
            device: self.device(),
            reason,
        };
        let delay_us = whole_micros(delay, MAX_DELAY_US)
            .ok_or_else(|| invalid(format!("delay {delay:?} must be whole µs, at most 1 s")))?;
        let width_us = whole_micros(width, MAX_WIDTH_US)
            .filter(|w| *w > 0)
            .ok_or_else(|| invalid(format!("width {width:?} must be whole µs, 1 µs to 100 ms")))?;
        for (cmd, want) in [
            (Command::Delay(delay_us), Reply::Delay(delay_us)),
            (Command::Width(width_us), Reply::Width(width_us)),
        ] {
            let got = self.call(cmd.clone(), COMMAND_TIMEOUT, "configure")?;
            if got != want {
                return Err(self.unexpected(&cmd, &got));
            }
        }
        Ok(())
    }

    /// Sends `FIRE`; the board pulses after its delay and answers with its
    /// pulse count, which must not go backwards.
    fn fire(&mut self, timeout: Duration) -> Result<u64> {
        match self.call(Command::Fire, timeout, "fire")? {
            Reply::Fired(count) => self.check_count(count),
            other => Err(self.unexpected(&Command::Fire, &other)),
        }
    }

    fn count(&mut self) -> Result<u64> {
        let count = self.status()?.count;
        self.check_count(count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transport::{ScriptedTransport, Step};
    use lamina_drivers::DeviceRole;

    fn info() -> DeviceInfo {
        DeviceInfo {
            role: DeviceRole::Trigger,
            backend: "serial".into(),
            id: "/dev/lamina-trigger".into(),
            vendor: None,
            model: None,
            serial: None,
        }
    }

    fn expect(l: &str) -> Step {
        Step::Expect(l.into())
    }
    fn reply(l: &str) -> Step {
        Step::Reply(l.as_bytes().to_vec())
    }

    fn connected(rest: Vec<Step>) -> SerialTrigger<ScriptedTransport> {
        let mut steps = vec![
            expect("HELLO 1"),
            reply("# lamina-trigger booting"),
            reply("HELLO lamina-trigger 1 1.0.0"),
        ];
        steps.extend(rest);
        SerialTrigger::connect(
            ScriptedTransport::new(steps),
            info(),
            Duration::from_secs(1),
        )
        .unwrap()
    }

    #[test]
    fn a_capture_sequence_is_the_documented_bytes_on_the_wire() {
        let mut t = connected(vec![
            expect("DELAY 2500"),
            reply("OK DELAY 2500"),
            expect("WIDTH 100"),
            reply("OK WIDTH 100"),
            expect("FIRE"),
            reply("OK FIRE 1"),
            expect("FIRE"),
            reply("OK FIRE 2"),
            expect("STATUS"),
            reply("OK STATUS armed=0 count=2 errors=0 delay=2500 width=100"),
            expect("ARM 54"),
            reply("OK ARM 54"),
        ]);
        assert_eq!(t.firmware(), "1.0.0");
        t.configure(Duration::from_micros(2500), Duration::from_micros(100))
            .unwrap();
        assert_eq!(t.fire(Duration::from_secs(1)).unwrap(), 1);
        assert_eq!(t.fire(Duration::from_secs(1)).unwrap(), 2);
        assert_eq!(t.count().unwrap(), 2);
        t.arm(54).unwrap();
        assert!(t.transport().remaining().is_empty());
        assert_eq!(
            t.transport().written(),
            [
                "HELLO 1",
                "DELAY 2500",
                "WIDTH 100",
                "FIRE",
                "FIRE",
                "STATUS",
                "ARM 54"
            ]
        );
    }

    #[test]
    fn hello_is_resent_until_the_board_answers() {
        let steps = vec![
            expect("HELLO 1"),
            Step::Silence,
            expect("HELLO 1"),
            reply("HELLO lamina-trigger 1 1.0.0"),
        ];
        let t = SerialTrigger::connect(
            ScriptedTransport::new(steps),
            info(),
            Duration::from_secs(5),
        )
        .unwrap();
        assert_eq!(t.transport().written(), ["HELLO 1", "HELLO 1"]);
    }

    #[test]
    fn a_board_of_another_protocol_version_is_unsupported() {
        let steps = vec![expect("HELLO 1"), reply("HELLO lamina-trigger 2 2.0.0")];
        let e = SerialTrigger::connect(
            ScriptedTransport::new(steps),
            info(),
            Duration::from_secs(1),
        )
        .unwrap_err();
        assert_eq!(e.code(), "device_unsupported");
        assert!(e.to_string().contains("protocol 2"), "{e}");
        let steps = vec![expect("HELLO 1"), reply("ERR 4 protocol 1 not supported")];
        let e = SerialTrigger::connect(
            ScriptedTransport::new(steps),
            info(),
            Duration::from_secs(1),
        )
        .unwrap_err();
        assert_eq!(e.code(), "device_unsupported");
    }

    #[test]
    fn board_errors_and_wrong_replies_are_reported_with_what_was_received() {
        let mut t = connected(vec![
            expect("DELAY 0"),
            reply("ERR 3 DELAY 0 out of range"),
            expect("FIRE"),
            reply("OK DELAY 7"),
            expect("FIRE"),
            reply("ERR 1 unknown command FIRE"),
            expect("FIRE"),
            Step::Reply(b"\x00\xffOK".to_vec()),
        ]);
        let e = t
            .configure(Duration::ZERO, Duration::from_micros(1))
            .unwrap_err();
        assert_eq!(e.code(), "device_invalid_setting");
        assert!(e.to_string().contains("ERR 3 DELAY 0 out of range"), "{e}");
        let e = t.fire(Duration::from_secs(1)).unwrap_err();
        assert_eq!(e.code(), "device_protocol");
        assert!(
            e.to_string()
                .contains("sent `FIRE`, got the reply `OK DELAY 7`"),
            "{e}"
        );
        let e = t.fire(Duration::from_secs(1)).unwrap_err();
        assert!(e.to_string().contains("ERR 1 unknown command"), "{e}");
        let e = t.fire(Duration::from_secs(1)).unwrap_err();
        assert_eq!(e.code(), "device_protocol");
        assert!(e.to_string().contains("received `\\x00\\xffOK`"), "{e}");
    }

    #[test]
    fn a_count_going_backwards_is_a_protocol_error() {
        let mut t = connected(vec![
            expect("FIRE"),
            reply("OK FIRE 9"),
            expect("FIRE"),
            reply("OK FIRE 1"),
        ]);
        assert_eq!(t.fire(Duration::from_secs(1)).unwrap(), 9);
        let e = t.fire(Duration::from_secs(1)).unwrap_err();
        assert!(e.to_string().contains("went back from 9 to 1"), "{e}");
    }

    #[test]
    fn silence_and_a_closed_port_are_timeout_and_disconnected() {
        let mut t = connected(vec![expect("FIRE"), Step::Silence, Step::Close]);
        let e = t.fire(Duration::from_millis(20)).unwrap_err();
        assert_eq!(e.code(), "device_timeout");
        assert!(e.to_string().contains("fire timed out after 20ms"), "{e}");
        let e = t.count().unwrap_err();
        assert_eq!(e.code(), "device_disconnected");
    }

    #[test]
    fn settings_out_of_range_are_refused_before_anything_is_sent() {
        let mut t = connected(vec![]);
        for (d, w) in [
            (Duration::from_secs(2), Duration::from_micros(100)),
            (Duration::from_nanos(1500), Duration::from_micros(100)),
            (Duration::ZERO, Duration::ZERO),
            (Duration::ZERO, Duration::from_millis(101)),
        ] {
            assert_eq!(
                t.configure(d, w).unwrap_err().code(),
                "device_invalid_setting"
            );
        }
        assert_eq!(t.transport().written(), ["HELLO 1"]);
    }
}
