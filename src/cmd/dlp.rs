//! `lamina dlp`: TI DLP tools, built with the `dlp-usb` feature.
//! - `patterns --controller dlpc350 --out DIR`: renders the capture
//!   patterns as 1-bit planes of 24-bit BMPs to store in a DLPC350/DLPC900's
//!   flash, and writes the map (`dlp-patterns.toml`) `[rig.dlp] patterns`
//!   names.
//! - `replay FILE.pcapng`: resends, in order, the host→device USB transfers
//!   of a capture recorded from TI's own tool (the DLP LightCommander has no
//!   published USB protocol). A replay of a recording, not a protocol
//!   implementation: the payloads are not interpreted and the device's
//!   replies are not checked.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use lamina_driver_dlp::recording::{OutTransfer, Recording, parse_pcapng};
use lamina_driver_dlp::usb::UsbReplayer;

/// `lamina dlp`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    action: Action,
}

#[derive(Debug, clap::Subcommand)]
enum Action {
    /// Resend the host→device transfers of a USB capture to a device.
    ///
    /// FILE is a pcapng capture from Wireshark with USBPcap (Windows) or
    /// usbmon (Linux), recorded while TI's own tool (e.g. the DLP
    /// LightCommander GUI) configured the projector. The control transfers
    /// (class and vendor requests; enumeration requests are left to the
    /// host) and interrupt/bulk OUT transfers are resent in order. This is a
    /// replay of a recording, NOT an implementation of the device's
    /// protocol: nothing is interpreted, replies are not checked, and only
    /// what the recording did can be done.
    Replay(ReplayArgs),
    /// Render the capture patterns into images for a DLPC350/DLPC900's flash.
    ///
    /// Over USB these controllers show only patterns stored in their flash.
    /// This writes every checker a capture with these pitches and phases
    /// shows, and white (flat frames), as 1-bit planes packed 24 to a 24-bit
    /// BMP (plane 0–7 green, 8–15 red, 16–23 blue), and the map
    /// `dlp-patterns.toml`. Upload `image-NN.bmp` as flash image NN with
    /// TI's GUI, then set `[rig.dlp] patterns` to the map.
    Patterns(PatternsArgs),
}

#[derive(Debug, clap::Args)]
struct PatternsArgs {
    /// The controller: dlpc350 (LightCrafter 4500) or dlpc900 (6500/9000).
    #[arg(long)]
    controller: String,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// DMD size WxH (default: the controller's evaluation module, 912x1140
    /// for the DLPC350 and 1920x1080 for the DLPC900; 2560x1600 for a
    /// LightCrafter 9000).
    #[arg(long)]
    size: Option<String>,
    /// Pitches, px (e.g. `3-20` or `4,8,16`).
    #[arg(long, default_value = "3-20")]
    pitches: String,
    /// Phases per pitch (diagonal shifts of round(k·p/phases), as captures use).
    #[arg(long, default_value_t = 3)]
    phases: u32,
}

#[derive(Debug, clap::Args)]
struct ReplayArgs {
    /// The capture (pcapng).
    file: PathBuf,
    /// Target device: VID:PID in hex, optionally @BBB-DDD (bus-address as
    /// `lsusb` shows). Default: the VID:PID the capture's device descriptor
    /// names.
    #[arg(long, value_name = "VID:PID[@BBB-DDD]")]
    device: Option<String>,
    /// The recorded device address to take transfers from, when the capture
    /// holds several devices.
    #[arg(long, value_name = "N")]
    recorded_address: Option<u16>,
    /// Print what would be sent and send nothing.
    #[arg(long)]
    dry_run: bool,
    /// Timeout of each transfer in milliseconds.
    #[arg(long, default_value_t = 1000)]
    timeout_ms: u64,
}

/// Runs `lamina dlp …`.
pub fn run(args: Args) -> Result<()> {
    match args.action {
        Action::Replay(a) => replay(a),
        Action::Patterns(a) => patterns(a),
    }
}

/// `lamina dlp patterns`.
fn patterns(args: PatternsArgs) -> Result<()> {
    use lamina_driver_dlp::{Controller, PatternMap};
    use lamina_drivers::Pattern;

    let Some(controller) = Controller::from_backend(&args.controller) else {
        bail!(
            "--controller '{}': expected dlpc350 or dlpc900",
            args.controller
        );
    };
    let size = match &args.size {
        Some(s) => {
            let (w, h) = super::parse_size(s)?;
            (u32::try_from(w)?, u32::try_from(h)?)
        }
        None => controller.resolution(),
    };
    let pitches = super::parse_pitches(&args.pitches)?;
    crate::sequencer::plan::check_pitches(&pitches, args.phases)
        .map_err(|e| anyhow::anyhow!("--{}: {}", e.field, e.message))?;
    let mut wanted = vec![Pattern::White];
    for &p in &pitches {
        for shift_px in crate::sequencer::plan::phase_shifts(p, args.phases) {
            wanted.push(Pattern::Checker(lamina_drivers::CheckerPattern {
                pitch_px: p,
                shift_px,
            }));
        }
    }
    let map = PatternMap::assign(controller, size, &wanted)?;
    let written = map.save(&args.out)?;
    println!(
        "{} patterns ({} pitches × {} phases, and white) in {} flash images of {}x{} for the {}:",
        map.entries.len(),
        pitches.len(),
        args.phases,
        map.image_count(),
        size.0,
        size.1,
        controller.model()
    );
    for path in &written {
        println!("  {}", path.display());
    }
    println!(
        "Upload image-NN.bmp as flash image NN with TI's GUI, then set in the config:\n  [rig.dlp]\n  patterns = \"{}\"",
        args.out.join(lamina_driver_dlp::stored::MAP_FILE).display()
    );
    Ok(())
}

/// A replay target: vendor id, product id, and optionally (bus, address).
type Target = (u16, u16, Option<(u8, u8)>);

/// `VID:PID[@BBB-DDD]`.
fn parse_device(s: &str) -> Result<Target> {
    let bad = || format!("--device '{s}' is not VID:PID[@BBB-DDD] in hex, e.g. 0451:c900");
    let (ids, at) = match s.split_once('@') {
        Some((ids, at)) => (ids, Some(at)),
        None => (s, None),
    };
    let (v, p) = ids.split_once(':').with_context(bad)?;
    let vid = u16::from_str_radix(v, 16).with_context(bad)?;
    let pid = u16::from_str_radix(p, 16).with_context(bad)?;
    let at = match at {
        None => None,
        Some(at) => {
            let (b, a) = at.split_once('-').with_context(bad)?;
            Some((b.parse().with_context(bad)?, a.parse().with_context(bad)?))
        }
    };
    Ok((vid, pid, at))
}

/// The transfers to send: those of one recorded device, without standard
/// (enumeration) requests; and how many were left out.
fn select(
    rec: &Recording,
    recorded_address: Option<u16>,
) -> Result<(Vec<OutTransfer>, (u16, u16), usize)> {
    let targets = rec.targets();
    let target = match recorded_address {
        Some(a) => *targets
            .iter()
            .find(|(_, addr)| *addr == a)
            .with_context(|| {
                format!("the capture sends nothing to recorded address {a} (it has {targets:?})")
            })?,
        None => match targets.as_slice() {
            [] => bail!("the capture holds no host-to-device transfers"),
            [one] => *one,
            many => bail!(
                "the capture sends to {} devices (bus, address) {many:?}; choose one with --recorded-address",
                many.len()
            ),
        },
    };
    let all: Vec<&OutTransfer> = rec
        .transfers
        .iter()
        .filter(|t| (t.bus, t.address) == target)
        .collect();
    let chosen: Vec<OutTransfer> = all
        .iter()
        .filter(|t| !t.is_standard_request())
        .map(|t| (*t).clone())
        .collect();
    let skipped = all.len() - chosen.len();
    Ok((chosen, target, skipped))
}

fn replay(args: ReplayArgs) -> Result<()> {
    let bytes = std::fs::read(&args.file)
        .with_context(|| format!("cannot read {}", args.file.display()))?;
    let rec = parse_pcapng(&bytes).with_context(|| format!("{}", args.file.display()))?;
    let (transfers, (bus, address), skipped) = select(&rec, args.recorded_address)?;
    let recorded_ids = rec
        .devices
        .iter()
        .find(|d| (d.bus, d.address) == (bus, address))
        .map(|d| (d.vendor_id, d.product_id));
    let (vid, pid, at) = match (&args.device, recorded_ids) {
        (Some(d), _) => parse_device(d)?,
        (None, Some((v, p))) => (v, p, None),
        (None, None) => bail!(
            "the capture does not name the device's VID:PID (no device descriptor in it); pass --device VID:PID"
        ),
    };
    println!(
        "{}: {} transfers to recorded device {bus}-{address} ({skipped} enumeration requests left out), target {vid:04x}:{pid:04x}",
        args.file.display(),
        transfers.len(),
    );
    println!("(a replay of a recording, not a protocol implementation; replies are not checked)");
    if args.dry_run {
        for (i, t) in transfers.iter().enumerate() {
            println!("#{} {}", i + 1, t.describe());
        }
        return Ok(());
    }
    let timeout = Duration::from_millis(args.timeout_ms);
    let mut replayer =
        UsbReplayer::open(vid, pid, at).map_err(|e| anyhow::anyhow!("{e} ({})", e.help()))?;
    for (i, t) in transfers.iter().enumerate() {
        replayer.send(t, timeout).map_err(|e| {
            anyhow::anyhow!(
                "transfer #{} of {} ({}) failed: {e} ({})",
                i + 1,
                transfers.len(),
                t.describe().chars().take(80).collect::<String>(),
                e.help()
            )
        })?;
    }
    println!("sent {} transfers", transfers.len());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_selectors_parse() {
        assert_eq!(parse_device("0451:c900").unwrap(), (0x0451, 0xC900, None));
        assert_eq!(
            parse_device("0451:6401@001-004").unwrap(),
            (0x0451, 0x6401, Some((1, 4)))
        );
        for bad in ["0451", "zz:01", "0451:c900@1", "0451:c900@a-b"] {
            assert!(parse_device(bad).is_err(), "{bad}");
        }
    }
}
