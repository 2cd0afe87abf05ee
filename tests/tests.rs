//! The end-to-end tests of the `lamina` binary, in one test binary (as
//! ripgrep does: `autotests = false` and one `[[test]]` in Cargo.toml), so a
//! build links the daemon's dependency tree into one test executable instead
//! of seven. Each module is one area; run one with
//! `cargo test --test integration daemon::`.

mod common;

#[cfg(feature = "aravis")]
mod aravis;
mod calibration;
mod cli;
mod clients;
mod console;
mod daemon;
#[cfg(feature = "dlp-usb")]
mod dlp_capture;
#[cfg(feature = "dlp-usb")]
mod dlp_replay;
mod hardware;
mod hostile;
mod medium;
mod scan;
mod scan_cli;
#[cfg(feature = "grbl")]
mod scan_grbl;
