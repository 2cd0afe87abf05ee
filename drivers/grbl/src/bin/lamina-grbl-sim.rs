//! `lamina-grbl-sim`: serves a simulated GRBL 1.1 controller on a
//! pseudo-terminal until standard input closes (Ctrl-D), the process is
//! killed, or an `unplug` fault pulls the cable. Point lamina at the
//! printed selector, e.g. `[rig] stage = "grbl:path=/dev/pts/5"`.
//!
//! ```text
//! lamina-grbl-sim [--boot-delay-ms MS] [--time-scale S] [--welcome LINE]
//!                 [--set N=VALUE]... [--fault FAULT]...
//! ```
//!
//! - `--boot-delay-ms`: from opening the port to the welcome line (an
//!   Arduino's boot loader; default 1500);
//! - `--time-scale`: real seconds per simulated second (0.1 runs motion
//!   ten times faster; default 1);
//! - `--welcome`: the welcome line (`GrblHAL 1.1f ['$' or '$HELP' for help]`);
//! - `--set`: a `$N` setting (`--set 130=300 --set 22=0`), on top of
//!   Grbl's defaults with soft limits, hard limits and homing on;
//! - `--fault`: `hard-limit@N`, `reset@N`, `unplug@N`,
//!   `lost-steps@N:DX:DY`, `hold@N`, `mute@N` (halfway through the N-th
//!   move) or `no-home-switches`.

use std::io::Read;
use std::process::ExitCode;
use std::time::Duration;

use lamina_driver_grbl::{Fault, GrblSimulator, SimConfig};

const USAGE: &str = "usage: lamina-grbl-sim [--boot-delay-ms MS] [--time-scale S] [--welcome LINE] [--set N=VALUE]... [--fault hard-limit@N|reset@N|unplug@N|lost-steps@N:DX:DY|hold@N|mute@N|no-home-switches]...";

fn parse(args: &[String]) -> Result<SimConfig, String> {
    let mut config = SimConfig {
        boot_delay: Duration::from_millis(1500),
        ..SimConfig::default()
    };
    let mut args = args.iter();
    while let Some(flag) = args.next() {
        let mut value = || {
            args.next()
                .cloned()
                .ok_or_else(|| format!("{flag} needs a value"))
        };
        match flag.as_str() {
            "--boot-delay-ms" => {
                let v = value()?;
                let ms: u64 = v
                    .parse()
                    .map_err(|_| format!("--boot-delay-ms {v}: not ms"))?;
                config.boot_delay = Duration::from_millis(ms);
            }
            "--time-scale" => {
                let v = value()?;
                config.time_scale = v
                    .parse()
                    .ok()
                    .filter(|s: &f64| *s >= 0.0 && s.is_finite())
                    .ok_or_else(|| format!("--time-scale {v}: not a scale ≥ 0"))?;
            }
            "--welcome" => config.welcome = value()?,
            "--set" => {
                let v = value()?;
                let (n, x) = v
                    .split_once('=')
                    .and_then(|(n, x)| Some((n.parse::<u16>().ok()?, x.parse::<f64>().ok()?)))
                    .ok_or_else(|| format!("--set {v}: expected N=VALUE"))?;
                config.settings.set(n, x);
            }
            "--fault" => config.faults.push(value()?.parse::<Fault>()?),
            "-h" | "--help" => return Err(USAGE.to_string()),
            other => return Err(format!("unknown argument '{other}'\n{USAGE}")),
        }
    }
    lamina_driver_grbl::MachineConfig::from_settings(&config.settings)
        .map_err(|p| format!("the settings describe no usable machine: {p}"))?;
    Ok(config)
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let config = match parse(&args) {
        Ok(c) => c,
        Err(message) => {
            eprintln!("{message}");
            return ExitCode::from(2);
        }
    };
    let faults: Vec<String> = config.faults.iter().map(Fault::to_string).collect();
    let sim = match GrblSimulator::spawn(config) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("cannot create a pseudo-terminal: {e}");
            return ExitCode::FAILURE;
        }
    };
    println!("{}", sim.selector());
    eprintln!(
        "serving a simulated GRBL controller (faults: {}); close stdin (Ctrl-D) to stop",
        if faults.is_empty() {
            "none".to_string()
        } else {
            faults.join(", ")
        }
    );
    // Stdin closing ends the simulator; so does an unplug fault.
    let (done_tx, done_rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut sink = Vec::new();
        let _ = std::io::stdin().read_to_end(&mut sink);
        let _ = done_tx.send(());
    });
    while done_rx.recv_timeout(Duration::from_millis(100)).is_err() {
        if sim.finished() {
            eprintln!("unplugged");
            break;
        }
    }
    let s = sim.snapshot();
    eprintln!(
        "stopped: {} moves, {} homing cycles, {} resets, {} port openings",
        s.moves,
        s.homed,
        s.resets,
        sim.opens()
    );
    ExitCode::SUCCESS
}
