//! [`SerialTriggerFactory`]: lists USB-serial ports and opens the one a
//! selector names as a lamina-trigger board.
//!
//! Discovery reads `/sys/class/tty` (serialport is built without libudev,
//! so no -dev package is needed): every USB-serial port is listed with its
//! USB vendor, product and serial number, plus the stable udev symlink
//! `/dev/lamina-trigger` when it exists. Listing never opens a port, since
//! opening resets most Arduino-class boards.

use std::path::Path;
use std::time::Duration;

use lamina_drivers::{
    DeviceInfo, DeviceRole, DriverError, Result, Selector, TriggerController, TriggerFactory,
};

use crate::controller::SerialTrigger;
use crate::transport::{SerialTransport, open_error};

/// The symlink the udev rule in `systemd/70-lamina.rules` creates.
pub const STABLE_PATH: &str = "/dev/lamina-trigger";
/// How long `open` waits for the board's `HELLO` by default (an Arduino Uno
/// spends about 1.5 s in its bootloader after the port opens).
pub const DEFAULT_HELLO_TIMEOUT: Duration = Duration::from_secs(3);

/// The `serial` trigger backend.
///
/// Selector keys: `path` (or a bare id: `serial:/dev/ttyACM0`), `serial`
/// (USB serial number), `hello_ms` (handshake timeout). A bare `serial`
/// opens [`STABLE_PATH`], or the only USB-serial port if there is one.
#[derive(Debug, Default)]
pub struct SerialTriggerFactory;

impl SerialTriggerFactory {
    /// The factory.
    pub fn new() -> Self {
        Self
    }
}

fn info(path: &str) -> DeviceInfo {
    port_info(DeviceRole::Trigger, "serial", path)
}

fn usb_ports() -> Vec<DeviceInfo> {
    usb_serial_ports(DeviceRole::Trigger, "serial")
}

/// The one port of `listed` that `selector` matches, for a selector that
/// names no path: the stable udev name `stable` when it is among them (it
/// is one of the others too), else the only match. None is
/// [`DriverError::NotFound`]; several are a [`DriverError::BadSelector`]
/// listing them.
pub fn pick_port(
    selector: &Selector,
    listed: Vec<DeviceInfo>,
    role: DeviceRole,
    backend: &str,
    stable: &str,
) -> Result<DeviceInfo> {
    let mut matching: Vec<DeviceInfo> =
        listed.into_iter().filter(|d| selector.matches(d)).collect();
    match matching.len() {
        0 => Err(DriverError::NotFound {
            role: role.as_str(),
            selector: selector.to_string(),
        }),
        _ if matching.iter().any(|d| d.id == stable) => Ok(port_info(role, backend, stable)),
        1 => Ok(matching.remove(0)),
        n => Err(DriverError::BadSelector {
            selector: selector.to_string(),
            reason: format!(
                "{n} serial ports match; name one with {backend}:path=… ({})",
                matching
                    .iter()
                    .map(|d| d.id.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }),
    }
}

/// The serial port `path` as a device of `role` for `backend`, known by
/// its path only.
pub fn port_info(role: DeviceRole, backend: &str, path: &str) -> DeviceInfo {
    DeviceInfo {
        role,
        backend: backend.into(),
        id: path.to_string(),
        vendor: None,
        model: None,
        serial: None,
    }
}

/// Every USB-serial port as sysfs describes it (vendor, product, serial
/// number), as a device of `role` for `backend`: for any backend on a
/// serial line (the trigger board, a GRBL stage). No port is opened
/// (opening resets an Arduino).
pub fn usb_serial_ports(role: DeviceRole, backend: &str) -> Vec<DeviceInfo> {
    // serialport's sysfs scan panics when /sys/class/tty is absent
    // (containers without sysfs): then there is nothing to list.
    if !Path::new("/sys/class/tty").is_dir() {
        return Vec::new();
    }
    let Ok(ports) = serialport::available_ports() else {
        return Vec::new();
    };
    ports
        .into_iter()
        .filter_map(|p| match p.port_type {
            serialport::SerialPortType::UsbPort(usb) => Some(DeviceInfo {
                vendor: usb
                    .manufacturer
                    .or_else(|| Some(format!("{:04x}", usb.vid))),
                model: usb.product.or_else(|| Some(format!("{:04x}", usb.pid))),
                serial: usb.serial_number,
                ..port_info(role, backend, &p.port_name)
            }),
            _ => None,
        })
        .collect()
}

impl TriggerFactory for SerialTriggerFactory {
    fn backend(&self) -> &'static str {
        "serial"
    }

    fn list(&self) -> Result<Vec<DeviceInfo>> {
        let mut found = Vec::new();
        if Path::new(STABLE_PATH).exists() {
            found.push(info(STABLE_PATH));
        }
        found.extend(usb_ports());
        Ok(found)
    }

    fn open(&self, selector: &Selector) -> Result<Box<dyn TriggerController>> {
        let hello_timeout = match selector.get("hello_ms") {
            None => DEFAULT_HELLO_TIMEOUT,
            Some(ms) => {
                Duration::from_millis(ms.parse().map_err(|_| DriverError::BadSelector {
                    selector: selector.to_string(),
                    reason: format!("hello_ms must be milliseconds, not '{ms}'"),
                })?)
            }
        };
        let device = match selector.get("path").or_else(|| selector.get("id")) {
            Some(path) => info(path),
            None => pick_port(
                selector,
                self.list()?,
                DeviceRole::Trigger,
                "serial",
                STABLE_PATH,
            )?,
        };
        let transport = SerialTransport::open(&device.id).map_err(|e| open_error(&device.id, e))?;
        let trigger = SerialTrigger::connect(transport, device, hello_timeout)?;
        Ok(Box::new(trigger))
    }
}
