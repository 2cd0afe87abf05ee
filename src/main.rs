//! # lamina
//!
//! A daemon and command line for multi-frequency illumination (Tanaka et al.,
//! CVPR 2015): it recovers the hidden inner layers of translucent objects —
//! paintings, murals, paper — from checker patterns of 18 pitches projected by a
//! coaxial projector-camera rig.
//!
//! This binary wires the library crates together:
//! `lamina-solver` (pure numerics), `lamina-capture` (the `lamina.capture/1`
//! directory format), `lamina-drivers` (device traits) and `lamina-mock-hw`
//! (the simulated rig). `serve` is the acquisition daemon: the HTTP API
//! (`api`), the lockstep sequencer and solver threads (`sequencer`), the job
//! store (`store`). Offline commands: `simulate` renders a capture of a
//! simulated scene, `solve` recovers slices from a capture, `reproduce` runs the
//! paper's §5.1 experiments beside the paper's numbers.

mod api;
mod cache;
mod calibration;
mod cmd;
mod config;
mod daemon;
mod devices;
mod progress;
mod rig;
mod rig_requests;
mod scan;
mod sequencer;
mod server;
mod session;
mod simulated;
mod store;

/// This program's name and version, as results, manifests and calibrations
/// record it.
pub const SOFTWARE: &str = concat!("lamina ", env!("CARGO_PKG_VERSION"));

use anyhow::Result;
use clap::{Parser, Subcommand};

/// See inside paintings: multi-frequency illumination on a coaxial projector-camera rig.
#[derive(Debug, Parser)]
#[command(name = "lamina", version, about, long_about = None)]
struct Cli {
    /// More log output (-v info, -vv debug).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// Log as JSON lines instead of human-readable text.
    #[arg(long, global = true)]
    log_json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Render a lamina.capture/1 directory of a simulated layered scene (Eq. 18–19).
    Simulate(cmd::simulate::Args),
    /// Recover the inner slices of a capture directory.
    Solve(cmd::solve::Args),
    /// Run the paper's §5.1 experiments and print our numbers beside the paper's.
    Reproduce(cmd::reproduce::Args),
    /// Simulate the built-in two-layer scene and solve it: the whole method in one command.
    Demo(cmd::demo::Args),
    /// Measure the solver's speed and memory on simulated captures and print the figures.
    Bench(cmd::bench::Args),
    /// Run the acquisition daemon (HTTP API, sequencer, store); `--mock` for the simulated rig.
    Serve(cmd::serve::Args),
    /// Start a capture on a running daemon, follow it, and download its results.
    Capture(cmd::capture::Args),
    /// Calibrate the rig of a running daemon (align, field, response, drift) or list calibrations.
    Calibrate(cmd::calibrate::Args),
    /// Unattended scans of a region on the XY stage: `plan` prints a region's tile grid; `start`, `status`, `pause`, `resume`, `cancel` drive a running daemon's scans.
    Scan(cmd::scan::Args),
    /// List the devices every compiled-in backend sees, and what cannot be opened and why.
    Devices(cmd::devices::Args),
    /// TI DLP tools: `patterns` renders the flash images of the capture patterns, `replay` resends a recorded USB capture.
    #[cfg(feature = "dlp-usb")]
    Dlp(cmd::dlp::Args),
    /// Check a configuration file, or print the commented example.
    Config {
        #[command(subcommand)]
        action: cmd::config::Action,
    },
}

fn main() {
    let cli = Cli::parse();
    init_logging(cli.verbose, cli.log_json);
    let result: Result<()> = match cli.command {
        Command::Simulate(a) => cmd::simulate::run(a),
        Command::Solve(a) => cmd::solve::run(a),
        Command::Reproduce(a) => cmd::reproduce::run(a),
        Command::Demo(a) => cmd::demo::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Serve(a) => cmd::serve::run(a),
        Command::Capture(a) => cmd::capture::run(a),
        Command::Calibrate(a) => cmd::calibrate::run(a),
        Command::Scan(a) => cmd::scan::run(a),
        Command::Devices(a) => cmd::devices::run(a),
        #[cfg(feature = "dlp-usb")]
        Command::Dlp(a) => cmd::dlp::run(a),
        Command::Config { action } => cmd::config::run(action),
    };
    if let Err(e) = result {
        // One line: the cause chain, then (for our own errors) what to do about it.
        let chain: Vec<String> = e.chain().map(|c| c.to_string()).collect();
        eprintln!("error: {}", chain.join(": "));
        std::process::exit(1);
    }
}

/// Whether log lines carry ANSI colour: only on a terminal, and never when
/// `NO_COLOR` is set to anything but the empty string (no-color.org). A log
/// written to a file, a pipe or journald is plain text.
fn colour_on_stderr(stderr_is_terminal: bool, no_color: Option<&std::ffi::OsStr>) -> bool {
    stderr_is_terminal && no_color.is_none_or(|v| v.is_empty())
}

fn init_logging(verbose: u8, json: bool) {
    use tracing_subscriber::EnvFilter;
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = EnvFilter::try_from_env("LAMINA_LOG").unwrap_or_else(|_| EnvFilter::new(default));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(colour_on_stderr(
            std::io::IsTerminal::is_terminal(&std::io::stderr()),
            std::env::var_os("NO_COLOR").as_deref(),
        ))
        .with_writer(std::io::stderr);
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
}

#[cfg(test)]
mod tests {
    use super::colour_on_stderr;
    use std::ffi::OsStr;

    #[test]
    fn colour_only_on_a_terminal_and_never_under_no_color() {
        assert!(colour_on_stderr(true, None));
        assert!(colour_on_stderr(true, Some(OsStr::new(""))));
        assert!(!colour_on_stderr(true, Some(OsStr::new("1"))));
        assert!(!colour_on_stderr(false, None));
        assert!(!colour_on_stderr(false, Some(OsStr::new(""))));
    }
}
