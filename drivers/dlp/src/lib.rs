//! TI DLP projectors over USB.
//!
//! This crate drives the two DLP controllers whose USB protocol TI
//! documents — the **DLPC350** (DLP LightCrafter 4500, USB `0451:6401`,
//! programmer's guide DLPU010) and the **DLPC900** (LightCrafter 6500 and
//! 9000, USB `0451:c900`, programmer's guide DLPU018) — in pattern-sequence
//! mode, and it replays recorded USB captures for the devices whose
//! protocol TI does not publish, such as the **DLP LightCommander**.
//!
//! # Layers
//! - [`codec`] — pure bytes: the 64-byte HID reports (flags, sequence,
//!   length, opcode, payload), every command lamina sends, reply checks.
//!   Always built; unit-tested against the bytes printed in TI's guide and
//!   two independent open-source implementations (see the module doc).
//! - [`transport`] — the seam: [`Transport`] writes and reads one report with
//!   a timeout. [`ScriptedTransport`] plays a script in memory.
//! - [`controller`] — [`Dlpc`]: a session (rolling sequence numbers, NACK
//!   and sequence checks, each error naming TI's command) and the rig's
//!   device-control API: [`Dlpc::configure`] a [`PatternSequence`] of stored
//!   patterns with its exposure, period and TRIG_OUT_1 timing,
//!   [`Dlpc::start`]/[`pause`](Dlpc::pause)/[`stop`](Dlpc::stop),
//!   [`Dlpc::status`].
//! - [`projector`] — [`DlpProjector`], the lamina `Projector`.
//! - [`stored`] — [`PatternMap`]: which flash image and bit plane holds each
//!   pattern, and the 24-bit BMPs to upload.
//! - [`recording`] — USBPcap/usbmon pcapng captures → host→device transfers.
//! - `usb` (feature `usb`) — the rusb transport, the `dlpc350`/`dlpc900`
//!   factories, and the replayer.
//!
//! # What `show` can do over USB, and what it cannot
//! Over USB alone these controllers display patterns **stored in their
//! flash** (uploaded once with TI's GUI) or **bit planes of the video
//! port** input. They cannot be sent an arbitrary lamina checker through
//! this crate (the DLPC900's on-the-fly BMP upload is not implemented). So:
//! - [`DlpProjector::show`](lamina_drivers::Projector::show) shows a pattern
//!   only if the rig told it where that pattern is stored
//!   ([`StoredPattern`]: flash image and bit plane); anything else is
//!   refused with `device_unsupported` and a message saying so. Black is
//!   always possible (all LEDs off).
//! - Sequences: [`Dlpc::configure`] programs many stored patterns at once,
//!   each exposure pulsing **TRIG_OUT_1** — wire it to the camera's trigger
//!   input and run the camera in hardware-trigger mode; the projector then
//!   paces the capture.
//! - For arbitrary patterns, drive the projector's HDMI/DVI input with the
//!   `kms` or `x11` backend (in video mode, or in video-pattern mode set up
//!   here with [`PatternSource::VideoPort`]).
//!
//! Which pattern is where is the operator's [`PatternMap`] ([`stored`]):
//! `lamina dlp patterns` renders the images to upload with TI's GUI and
//! writes the map; `[rig.dlp] patterns` names it, and the rig builds the
//! projector with [`DlpProjector::from_map`]. The bare factory `open` knows
//! no stored patterns (black only).
//!
//! # The LightCommander: replay, not protocol
//! The DLP LightCommander has no public USB protocol and no published
//! vendor/product ids; TI ships a Windows DLL and GUI only. Its DVI input
//! (video or real-time structured-light mode) is what a Linux host drives,
//! through the video backends. For its USB side `lamina dlp replay
//! FILE.pcapng` resends, in order, the host→device control and
//! interrupt/bulk OUT transfers that TI's own tool sent in a Wireshark/
//! USBPcap capture ([`recording`]). **That is a replay of a recording, not a
//! protocol implementation**: nothing is interpreted, replies are not
//! checked, and what the recording did is all it can do.
//!
//! # Setup
//! - Build with `cargo build --release --features dlp-usb`. libusb is
//!   compiled from source (rusb's `vendored` feature): no `libusb-1.0-0-dev`
//!   is needed, only a C compiler.
//! - Install `systemd/70-lamina.rules` (into `/etc/udev/rules.d/`, then
//!   `udevadm control --reload && udevadm trigger`). It gives group
//!   `plugdev` and the logged-in seat user (`uaccess`) access to
//!   `0451:6401` and `0451:c900`. Without it opening fails with
//!   `device_permission_denied`, and `lamina devices` lists the controller
//!   as unusable with that help.
//! - Selectors: `dlpc350`, `dlpc900`, or `dlpc350:id=001-004` (bus-address
//!   as listed by `lamina devices`), plus `timeout_ms=N` (per transfer,
//!   default 500).
//!
//! # Quirks
//! - The kernel's `usbhid` binds the controllers; lamina detaches it while
//!   the device is open and re-attaches it on close.
//! - Reports here carry no report-ID byte: TI's Windows code prepends a 0
//!   for hidapi, libusb's interrupt endpoints do not.
//! - Every write asks for an acknowledgement (as TI's API does), so a NACK
//!   is seen at the command that caused it. A reply with another sequence
//!   byte (for example one arriving late after a timeout) is an error, not
//!   silently taken for the next command's.
//! - The DLPC350 needs the exposure equal to the period or at least 230 µs
//!   shorter; it validates the LUT on request (0x1A1A). The DLPC900 has no
//!   validation command: lamina reads its error code (0x0100) instead.
//! - pyCrafter4500 notes that after leaving video mode a second start may
//!   be needed; lamina checks the main status after starting and reports a
//!   sequencer that is not running.
//!
//! # Threads
//! Nothing here spawns threads. A [`Dlpc`] / [`DlpProjector`] is `Send`, not
//! `Sync`, and all its I/O runs on the thread that owns it; every transfer
//! has a timeout and validation polling a deadline.

pub mod codec;
pub mod controller;
pub mod projector;
pub mod recording;
pub mod stored;
pub mod transport;
#[cfg(feature = "usb")]
pub mod usb;

pub use codec::{Controller, Leds, Status};
pub use controller::{Dlpc, PatternSequence, PatternSource, SequenceEntry, TriggerOut};
pub use projector::{DlpProjector, ShowTiming};
pub use stored::{PatternMap, StoredPattern};
pub use transport::{ScriptedTransport, Step, Transport};
