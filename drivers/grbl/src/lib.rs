//! lamina's `grbl` stage backend: an XY stage driven by a GRBL 1.1
//! controller (an Arduino with a CNC shield, or a grblHAL/FluidNC board)
//! over USB-serial, and a simulated controller on a pseudo-terminal.
//!
//! - [`GrblStageFactory`] lists ports and opens stages (backend `grbl`);
//! - [`GrblStage`] is the [`Stage`](lamina_drivers::Stage), generic over
//!   the line [`Transport`](lamina_driver_serial::Transport) of
//!   `lamina-driver-serial` (a [`SerialTransport`](lamina_driver_serial::SerialTransport)
//!   for real ports, a [`ScriptedPort`] for byte-exact tests);
//! - [`GrblError`] is every GRBL fault with a stable code and help;
//! - [`GrblSimulator`] serves a [`SimulatedGrbl`] on a pty (also as the
//!   `lamina-grbl-sim` binary), so the whole path runs without hardware,
//!   faults included.
//!
//! # Setup
//! 1. Configure the controller once with a serial terminal (115200 baud):
//!    homing on and soft limits on (`$22=1`, `$20=1`, and `$21=1` for hard
//!    limits), millimetre reports (`$13=0`), steppers held between moves
//!    (`$1=255`), the travel (`$130`, `$131`), rates (`$110`, `$111`),
//!    accelerations (`$120`, `$121`) and steps/mm (`$100`, `$101`) of the
//!    stage. lamina reads these at open and never writes settings.
//! 2. Give the port to group `dialout` (and, optionally, the stable name
//!    `/dev/lamina-stage`, which a bare `grbl` selector opens) with a udev
//!    rule matching the adapter's USB serial number; keep ModemManager off
//!    it (`ENV{ID_MM_DEVICE_IGNORE}="1"`).
//! 3. In the config: `[rig] stage = "grbl:path=/dev/ttyUSB0"`; keys in
//!    [`GrblStageFactory`] (`origin`, `feed`, `boot_ms`, `poll_ms`).
//!
//! # Coordinates
//! GRBL homes towards plus: machine space is `[-$130, 0]` × `[-$131, 0]`
//! with the switches at 0. lamina's painting frame is that space shifted
//! (and for `origin=home` mirrored) by a fixed offset ([`Origin`]): by
//! default (0, 0) is the corner away from the switches and coordinates
//! grow into the travel, so every reachable position is positive. Moves
//! keep one pull-off (`$27`) clear of the switches. Positions are reported
//! as GRBL counts them (`MPos`, or `WPos` + `WCO`), never as commanded.
//!
//! # Protocol
//! Text lines to GRBL end in `\n`; its lines end in `\r\n`. Every line is
//! answered `ok` or `error:N`; `<…>` status reports, `ALARM:N`,
//! `[MSG:…]` and the welcome line may come at any time. Real-time bytes
//! bypass the line buffer: `?` status, `!` feed hold, `~` resume, 0x85
//! jog cancel, 0x18 soft reset.
//!
//! | Call | Wire | Done when |
//! |---|---|---|
//! | open | (port opens: the Arduino resets) … welcome; 0x18 if none within `boot_ms`; `$$`; `?` | settings read, status seen |
//! | [`home`](lamina_drivers::Stage::home) | (0x18 after a critical alarm) `$H` | `ok` (no status reports while homing) |
//! | [`move_to`](lamina_drivers::Stage::move_to) | `$J=G53 G90 X… Y… F…` then `?` every 200 ms | `Idle`, within one step of the target |
//! | [`GrblStage::move_path`] | one jog per waypoint, streamed | `Idle` at the last |
//! | [`position`](lamina_drivers::Stage::position), [`status`](lamina_drivers::Stage::status) | `?` | a report |
//! | [`stop`](lamina_drivers::Stage::stop) | 0x85 | not moving |
//! | [`unlock`](lamina_drivers::Stage::unlock) | (0x18) `$X` | `ok` |
//!
//! `ok` to a jog means queued, not done: completion is the `Idle` state of
//! a later status report. Lines are streamed by character counting: at
//! most [`RX_BUDGET`] bytes sent and unanswered, so GRBL's 128-byte
//! receive buffer never overflows; a line over [`MAX_LINE_LEN`] characters
//! is refused before sending (GRBL would answer `error:11`).
//!
//! # Discovery
//! Every USB-serial port in `/sys/class/tty` is listed (vendor, product,
//! serial number), plus `/dev/lamina-stage` if it exists. Listing never
//! opens a port: opening resets an Arduino and its position is lost.
//! `open` fails with `device_timeout` if no GRBL welcome line comes.
//!
//! # Errors
//! Faults every device has are plain [`DriverError`](lamina_drivers::DriverError)s:
//! `device_timeout` (no welcome, no status report for five polls, a move
//! or homing cycle over its bound — 1.5 × the planned time plus a margin
//! — after which jogs are cancelled), `device_disconnected` (unplugged),
//! `device_not_found`, `device_busy`, `device_permission_denied`,
//! `device_unsupported` (Grbl before 1.1), `device_invalid_setting` (a
//! target that is not a number). GRBL's own faults are [`GrblError`]s
//! inside `DriverError::Backend`, whose code (`DriverError::code` gives
//! the backend's own) is:
//!
//! | Code | When |
//! |---|---|
//! | `stage_alarm` | `ALARM:N` (hard limit, soft limit, abort in motion, homing fails…), with the firmware's meaning and the next step |
//! | `stage_soft_limit` | a target beyond the travel: GRBL's `error:15`, or refused before sending |
//! | `stage_not_homed` | a move while the position is untrusted, saying why |
//! | `stage_reset` | the controller reset (welcome line) during an operation |
//! | `stage_position_mismatch` | Idle more than one step from the target |
//! | `stage_homing_disabled` | `$H` refused, `error:5` |
//! | `stage_locked` | `error:8`/`error:9`: in alarm or busy |
//! | `stage_command_rejected` | any other `error:N`, or a line too long |
//! | `stage_settings` | `$$` lacks what lamina needs, or reports inches |
//!
//! The position is untrusted from open until `home` succeeds, and again
//! after any alarm, any welcome line lamina did not cause (a silent reset:
//! brown-out, USB glitch) and any reset lamina did; a move on an untrusted
//! stage is refused, never made.
//!
//! # Threads
//! [`GrblStage`] is `Send`, not shared: one thread owns it (the rig's
//! sequencer), and every call blocks it for a bounded time (the bounds
//! above). The simulator runs its own thread, stopped when the
//! [`GrblSimulator`] drops.
//!
//! # Quirks
//! - Opening the port of an Arduino Uno/Nano resets it (DTR; Linux cannot
//!   open without it): hold the port open for a whole scan, and expect to
//!   home after every daemon start.
//! - A jog is cancelled by a feed hold (`!`) too; lamina stops with 0x85,
//!   as gnea's jogging notes advise (`!` in Idle leaves GRBL holding).
//! - Grbl prints `ALARM:N` then pauses 500 ms; after a failed homing cycle
//!   it answers `$H` and resets itself (a welcome line lamina expects).
//! - With `$20=0` GRBL does not check jog targets; lamina does.
//! - grblHAL and FluidNC number their alarms above 9 differently; the
//!   meanings follow the firmware the welcome line names.

mod codes;
mod error;
mod factory;
mod frame;
mod motion;
mod protocol;
mod script;
mod settings;
mod sim;
mod stage;

pub use codes::{Alarm, error_meaning};
pub use error::{GrblError, RefusedBy, Untrusted, grbl_error};
pub use factory::{GrblStageFactory, STABLE_PATH, options};
pub use frame::{Frame, Origin, reachable_machine_box};
pub use motion::{LinearMove, Trapezoid};
pub use protocol::{
    Axes, BAUD_RATE, CYCLE_START, FEED_HOLD, Firmware, JOG_CANCEL, LINE_BUFFER_SIZE, MAX_LINE_LEN,
    MSG_ALARM_LOCK, MSG_RESET_TO_CONTINUE, MSG_UNLOCKED, MachineState, Message, RX_BUDGET,
    RX_BUFFER_SIZE, ReportedPosition, SAFETY_DOOR, SOFT_RESET, STATUS_QUERY, StatusReport, Welcome,
    escape, format_feed, format_mm, is_realtime, jog_line,
};
pub use script::{ScriptedPort, Wire};
pub use settings::{MachineConfig, Settings, SettingsProblem, is_integer_setting};
pub use sim::{
    Fault, GRBL_WELCOME, GrblSimulator, PLANNER_BLOCKS, Received, SimConfig, SimSnapshot, SimState,
    SimulatedGrbl,
};
pub use stage::{
    COMMAND_TIMEOUT, DEFAULT_BOOT_TIMEOUT, GrblOptions, GrblStage, HOMING_MARGIN, MOVE_MARGIN,
    POLL_INTERVAL, RESET_TIMEOUT, UNANSWERED_POLLS,
};
