//! `lamina devices`: what every compiled-in backend sees, and what it cannot
//! open and why — the same list as `GET /api/v1/devices` gives under
//! `discovered`.

use anyhow::Result;

use crate::devices::Backends;

/// `lamina devices`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Runs `lamina devices`.
pub fn run(args: Args) -> Result<()> {
    let found = Backends::built_in().discover();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&found)?);
        return Ok(());
    }
    print!("{}", render(&found));
    Ok(())
}

/// The human-readable listing.
fn render(found: &[lamina_drivers::Discovery]) -> String {
    let mut out = String::new();
    for d in found {
        let head = format!("{:<9} {:<8}", d.role.as_str(), d.backend);
        if d.devices.is_empty() && d.unusable.is_empty() {
            out.push_str(&format!("{head} (none found)\n"));
        }
        for dev in &d.devices {
            let selector = match &dev.serial {
                Some(s) => format!("{}:serial={s}", dev.backend),
                None => format!("{}:{}", dev.backend, dev.id),
            };
            out.push_str(&format!("{head} {}  → {selector}\n", dev.display_name()));
        }
        for u in &d.unusable {
            out.push_str(&format!(
                "{head} cannot use {}: {} [{}]\n{:19}help: {}\n",
                u.what, u.message, u.error, "", u.help
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use lamina_drivers::{DeviceInfo, DeviceRole, Discovery, DriverError};

    #[test]
    fn the_listing_gives_selectors_and_the_help_for_what_cannot_be_opened() {
        let found = vec![
            Discovery {
                role: DeviceRole::Camera,
                backend: "aravis".into(),
                devices: vec![DeviceInfo {
                    role: DeviceRole::Camera,
                    backend: "aravis".into(),
                    id: "Aravis-Fake-GV01".into(),
                    vendor: Some("Aravis".into()),
                    model: Some("Fake".into()),
                    serial: Some("GV01".into()),
                }],
                unusable: vec![],
            },
            Discovery::from_list(
                DeviceRole::Camera,
                "v4l",
                Err(DriverError::PermissionDenied {
                    device: "/dev/video0".into(),
                }),
            ),
        ];
        let text = render(&found);
        assert!(text.contains("→ aravis:serial=GV01"), "{text}");
        assert!(
            text.contains("cannot use v4l: permission denied opening /dev/video0"),
            "{text}"
        );
        assert!(text.contains("udev rule in systemd/"), "{text}");
    }
}
