//! [`GrblStageFactory`]: lists USB-serial ports and opens the one a
//! selector names as a GRBL stage.
//!
//! Discovery reads `/sys/class/tty` (serialport without libudev) and never
//! opens a port: opening resets an Arduino, which would lose a homed
//! position, and a port may be another device (the trigger board).

use std::path::Path;
use std::time::Duration;

use lamina_driver_serial::{SerialTransport, open_error, pick_port, port_info, usb_serial_ports};
use lamina_drivers::{DeviceInfo, DeviceRole, DriverError, Result, Selector, Stage, StageFactory};

use crate::frame::Origin;
use crate::stage::{GrblOptions, GrblStage, POLL_INTERVAL};

/// The symlink a udev rule can give the stage's port; a bare `grbl`
/// selector opens it when it exists.
pub const STABLE_PATH: &str = "/dev/lamina-stage";

/// The selector keys the factory understands.
const KEYS: [&str; 9] = [
    "path", "id", "serial", "vendor", "model", "origin", "feed", "boot_ms", "poll_ms",
];

/// The `grbl` stage backend.
///
/// Selector: `grbl`, `grbl:/dev/ttyUSB0` or
/// `grbl:path=/dev/ttyUSB0,origin=min,feed=3000,boot_ms=2500,poll_ms=200`:
///
/// | Key | Meaning | Default |
/// |---|---|---|
/// | `path` (or a bare id) | the serial port | [`STABLE_PATH`] if it exists, else the only USB-serial port |
/// | `serial`, `vendor`, `model` | pick a USB-serial port by its USB attributes | |
/// | `origin` | painting (0, 0): `min`, `home` or `X:Y` machine mm ([`Origin`]) | `min` |
/// | `feed` | jog feed rate, mm/min | the faster of `$110`, `$111` |
/// | `boot_ms` | wait for the welcome line after opening, ms | 2500 |
/// | `poll_ms` | status poll interval while moving, ≥ 200 ms | 200 |
#[derive(Debug, Default)]
pub struct GrblStageFactory;

impl GrblStageFactory {
    /// The factory.
    pub fn new() -> Self {
        Self
    }
}

fn info(path: &str) -> DeviceInfo {
    port_info(DeviceRole::Stage, "grbl", path)
}

/// USB-serial ports, as sysfs describes them (no port is opened).
fn usb_ports() -> Vec<DeviceInfo> {
    usb_serial_ports(DeviceRole::Stage, "grbl")
}

/// The [`GrblOptions`] a selector asks for.
pub fn options(selector: &Selector) -> Result<GrblOptions> {
    let bad = |reason: String| DriverError::BadSelector {
        selector: selector.to_string(),
        reason,
    };
    if let Some(key) = selector.keys.keys().find(|k| !KEYS.contains(&k.as_str())) {
        return Err(bad(format!(
            "unknown key '{key}' (the grbl backend knows {})",
            KEYS.join(", ")
        )));
    }
    let ms = |key: &str| -> Result<Option<Duration>> {
        selector
            .get(key)
            .map(|v| {
                v.parse::<u64>()
                    .map(Duration::from_millis)
                    .map_err(|_| bad(format!("{key} must be whole milliseconds, not '{v}'")))
            })
            .transpose()
    };
    let mut options = GrblOptions::default();
    if let Some(origin) = selector.get("origin") {
        options.origin = origin.parse::<Origin>().map_err(bad)?;
    }
    if let Some(feed) = selector.get("feed") {
        let f: f64 = feed
            .parse()
            .ok()
            .filter(|f: &f64| *f > 0.0 && f.is_finite())
            .ok_or_else(|| bad(format!("feed must be a positive mm/min, not '{feed}'")))?;
        options.feed_mm_min = Some(f);
    }
    if let Some(boot) = ms("boot_ms")? {
        options.boot_timeout = boot;
    }
    if let Some(poll) = ms("poll_ms")? {
        if poll < POLL_INTERVAL {
            return Err(bad(format!(
                "poll_ms must be at least {} (GRBL is polled at 5 Hz at most)",
                POLL_INTERVAL.as_millis()
            )));
        }
        options.poll_interval = poll;
    }
    Ok(options)
}

impl StageFactory for GrblStageFactory {
    fn backend(&self) -> &'static str {
        "grbl"
    }

    fn list(&self) -> Result<Vec<DeviceInfo>> {
        let mut found = Vec::new();
        if Path::new(STABLE_PATH).exists() {
            found.push(info(STABLE_PATH));
        }
        found.extend(usb_ports());
        Ok(found)
    }

    fn open(&self, selector: &Selector) -> Result<Box<dyn Stage>> {
        Ok(Box::new(self.open_grbl(selector)?))
    }
}

impl GrblStageFactory {
    /// [`open`](StageFactory::open), keeping the type: for what only a GRBL
    /// stage does ([`GrblStage::move_path`], [`GrblStage::reset`], …).
    pub fn open_grbl(&self, selector: &Selector) -> Result<GrblStage<SerialTransport>> {
        let options = options(selector)?;
        let device = match selector.get("path").or_else(|| selector.get("id")) {
            // The USB attributes, if sysfs knows the port.
            Some(path) => usb_ports()
                .into_iter()
                .find(|d| d.id == path)
                .unwrap_or_else(|| info(path)),
            None => pick_port(
                selector,
                self.list()?,
                DeviceRole::Stage,
                "grbl",
                STABLE_PATH,
            )?,
        };
        let transport =
            SerialTransport::open(&device.id).map_err(|e| match open_error(&device.id, e) {
                DriverError::NotFound { .. } => DriverError::NotFound {
                    role: "stage",
                    selector: selector.to_string(),
                },
                other => other,
            })?;
        GrblStage::connect(transport, device, options)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sel(s: &str) -> Selector {
        s.parse().unwrap()
    }

    #[test]
    fn selector_keys_become_options() {
        let o = options(&sel(
            "grbl:path=/dev/ttyUSB0,origin=home,feed=1500,boot_ms=100,poll_ms=250",
        ))
        .unwrap();
        assert_eq!(o.origin, Origin::Home);
        assert_eq!(o.feed_mm_min, Some(1500.0));
        assert_eq!(o.boot_timeout, Duration::from_millis(100));
        assert_eq!(o.poll_interval, Duration::from_millis(250));
        let o = options(&sel("grbl")).unwrap();
        assert_eq!(o, GrblOptions::default());
        assert_eq!(o.poll_interval, Duration::from_millis(200));
        assert_eq!(
            options(&sel("grbl:origin=-150:-100")).unwrap().origin,
            Origin::Machine([-150.0, -100.0])
        );
    }

    #[test]
    fn bad_selectors_say_what_is_wrong() {
        for (s, why) in [
            ("grbl:orgin=min", "unknown key 'orgin'"),
            ("grbl:origin=corner", "origin must be"),
            ("grbl:feed=-3", "feed must be"),
            ("grbl:poll_ms=50", "at least 200"),
            ("grbl:boot_ms=1.5", "whole milliseconds"),
        ] {
            let e = options(&sel(s)).unwrap_err();
            assert_eq!(e.code(), "device_bad_selector", "{s}");
            assert!(e.to_string().contains(why), "{s}: {e}");
        }
    }

    #[test]
    fn a_missing_port_is_a_stage_not_found() {
        let e = GrblStageFactory::new()
            .open(&sel("grbl:path=/dev/no-such-tty"))
            .err()
            .unwrap();
        assert_eq!(e.code(), "device_not_found");
        assert!(e.to_string().contains("no stage matches"), "{e}");
        // Listing never fails (no sysfs: nothing to list).
        let listed = GrblStageFactory::new().list().unwrap();
        assert!(
            listed
                .iter()
                .all(|d| d.backend == "grbl" && d.role == DeviceRole::Stage)
        );
    }
}
