//! lamina's `serial` trigger-controller backend: an Arduino-class board on a
//! USB-serial port fires the camera's trigger input when the projector has
//! latched a pattern, and counts the pulses.
//!
//! - [`SerialTriggerFactory`] lists and opens boards (backend `serial`);
//! - [`SerialTrigger`] is the [`TriggerController`](lamina_drivers::TriggerController);
//! - [`Transport`] is the seam between the protocol and the port
//!   ([`SerialTransport`] for real ports, [`ScriptedTransport`] for
//!   byte-exact tests); it is line-based and knows nothing of triggers, so a
//!   serial XY stage can reuse it;
//! - [`SimulatedController`] serves the same protocol on a pseudo-terminal
//!   (also as the `lamina-trigger-sim` binary), so the whole path runs
//!   without hardware.
//!
//! The firmware is `drivers/firmware/lamina-trigger/` (sketch, wiring and
//! flashing in its README).
//!
//! # Setup
//! 1. Flash `drivers/firmware/lamina-trigger/lamina-trigger.ino` with
//!    arduino-cli (see its README) and wire pin 3 to the camera's
//!    opto-isolated trigger input, pin 2 to the projector's trigger out.
//! 2. Install `systemd/70-lamina.rules` (to `/etc/udev/rules.d/`): it gives
//!    the port to group `dialout` and creates `/dev/lamina-trigger`. The
//!    service user must be in `dialout`.
//! 3. In the config: `[rig] trigger = "serial"` (or
//!    `"serial:path=/dev/ttyACM0"`), `trigger_line` = the camera input line.
//!
//! # Discovery
//! serialport is built without its default `libudev` feature, so this crate
//! builds with no -dev package. Ports are found by scanning `/sys/class/tty`:
//! every USB-serial port is listed (vendor, product, serial number from
//! sysfs), plus `/dev/lamina-trigger` if the udev rule made it. Listing never
//! opens a port (opening resets an Arduino Uno); `open` sends `HELLO` and
//! fails with `device_protocol` or `device_timeout` if the port is some
//! other device.
//!
//! # Protocol (version 1)
//! 115200 baud, 8N1, no flow control. ASCII lines ending in `\n` (a `\r`
//! before it is ignored), at most 63 bytes. Commands are upper-case words
//! with decimal arguments separated by one space. The host sends one command
//! and waits for its one reply line; the board never sends anything else,
//! except informational lines starting with `#` (a boot banner), which the
//! host skips.
//!
//! | Command | Reply | Effect |
//! |---|---|---|
//! | `HELLO <v>` | `HELLO lamina-trigger <protocol> <firmware>` | identify; `<v>` is the host's protocol version; the host refuses a board whose `<protocol>` differs |
//! | `DELAY <µs>` | `OK DELAY <µs>` | delay from the latch edge (or from `FIRE`) to the pulse, 0 to 1 000 000 |
//! | `WIDTH <µs>` | `OK WIDTH <µs>` | pulse width, 1 to 100 000 (power-up default 100) |
//! | `ARM <n>` | `OK ARM <n>` | fire on each of the next `n` rising edges of the latch input (0 disarms), `n` ≤ 1 000 000 |
//! | `FIRE` | `OK FIRE <count>` | one pulse now: wait the delay, pulse, then reply with the pulse count since power-up |
//! | `STATUS` | `OK STATUS armed=<n> count=<c> errors=<e> delay=<µs> width=<µs>` | the state; later versions may add `key=value` fields, which hosts ignore |
//!
//! Any command may instead get `ERR <code> <text>`:
//!
//! | Code | Meaning | lamina error |
//! |---|---|---|
//! | 1 | unknown command | `device_protocol` |
//! | 2 | bad argument: missing, extra, or not a decimal number | `device_protocol` |
//! | 3 | argument out of range | `device_invalid_setting` |
//! | 4 | protocol version not supported (`HELLO`) | `device_unsupported` |
//! | 5 | line longer than 63 bytes (discarded) | `device_protocol` |
//!
//! `errors` counts error replies plus latch edges that arrived while a
//! pulse was still in progress.
//!
//! # Errors
//! No wait is unbounded: each command has a timeout (`fire`'s is the
//! caller's, the others [`COMMAND_TIMEOUT`], the handshake
//! `hello_ms`, default 3 s). A reply that is not in the table is
//! `device_protocol` naming what was sent and what was received
//! (escaped); silence is `device_timeout`; a closed or unplugged port is
//! `device_disconnected`; a port the service may not open is
//! `device_permission_denied` (whose help names the udev rule). Before each
//! command the host discards unread input, so a late reply to a command that
//! timed out is not taken for the next one's. A pulse count that goes
//! backwards (the board reset) is a protocol error.
//!
//! # Threads
//! [`SerialTrigger`] is `Send`, not shared: the sequencer thread owns it and
//! every call blocks that thread for at most its timeout. The simulator runs
//! its own thread, stopped when the [`SimulatedController`] drops.
//!
//! # Quirks
//! - Arduino Uno/Nano (ATmega328 with a USB bridge) reset when the port
//!   opens (DTR), and are deaf for ~1.5 s: `open` resends `HELLO` every
//!   250 ms within the handshake timeout. Leonardo/Micro (native USB) do not.
//! - Ports are opened exclusively (`TIOCEXCL` and `flock`): a second lamina
//!   or a serial monitor gets `device_busy`.

mod controller;
mod factory;
mod protocol;
mod sim;
mod transport;

pub use controller::{COMMAND_TIMEOUT, HELLO_RETRY, SerialTrigger};
pub use factory::{
    DEFAULT_HELLO_TIMEOUT, STABLE_PATH, SerialTriggerFactory, pick_port, port_info,
    usb_serial_ports,
};
pub use protocol::{
    BOARD_NAME, BoardError, Command, MAX_ARM, MAX_DELAY_US, MAX_LINE, MAX_WIDTH_US,
    PROTOCOL_VERSION, Reply, Status, escape,
};
pub use sim::{Board, Fault, SIM_FIRMWARE, SimulatedController};
pub use transport::{
    BAUD_RATE, MAX_RECEIVED_LINE, ScriptedTransport, SerialTransport, Step, Transport, open_error,
    to_driver_error,
};
