//! The libusb side (feature `usb`): [`RusbTransport`] moves HID reports over
//! the controller's interrupt endpoints, [`DlpFactory`] lists and opens the
//! DLPC350/DLPC900 as lamina projectors, [`UsbReplayer`] resends a recorded
//! capture to any device (`lamina dlp replay`).
//!
//! The kernel's `usbhid` driver binds the controllers' HID interface; it is
//! detached while lamina holds the device and re-attached on drop. Opening
//! needs write access to `/dev/bus/usb/BBB/DDD`: `systemd/70-lamina.rules`
//! grants it to group `plugdev` (and the seat user via `uaccess`). Every
//! transfer has a timeout; nothing here blocks without one.

use std::time::Duration;

use lamina_drivers::{
    DeviceInfo, DeviceRole, Discovery, DriverError, Projector, ProjectorFactory, Result, Selector,
    Unusable,
};
use rusb::{Context, Device, DeviceHandle, Direction, TransferType, UsbContext};

use crate::codec::{Controller, REPORT_LEN};
use crate::controller::Dlpc;
use crate::projector::{DlpProjector, ShowTiming, device_info};
use crate::recording::{OutTransfer, TransferKind};
use crate::transport::Transport;

/// Default per-transfer timeout.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_millis(500);

/// A libusb failure during `operation`; the [`rusb::Error`] is kept typed.
///
/// A busy device (another program or kernel driver claimed the interface)
/// is a [`DriverError::Backend`] with this as its source; any other failure
/// travels inside the [`std::io::Error`] [`DriverError::from_io`] maps
/// ([`UsbError::into_io`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{operation}: {cause}")]
pub struct UsbError {
    /// What lamina was doing (`open`, `claim the HID interface`, …).
    pub operation: &'static str,
    /// What libusb said.
    #[source]
    pub cause: rusb::Error,
}

impl UsbError {
    /// This error as an [`std::io::Error`] of the kind libusb's error
    /// stands for (`Access` → `PermissionDenied`, `Timeout` → `TimedOut`,
    /// `NoDevice` → `NotConnected`, `Busy` → `ResourceBusy`, …; `Other`
    /// when no kind fits), with this error inside.
    pub fn into_io(self) -> std::io::Error {
        use std::io::ErrorKind as K;
        let kind = match self.cause {
            rusb::Error::Access => K::PermissionDenied,
            rusb::Error::Timeout => K::TimedOut,
            rusb::Error::NoDevice => K::NotConnected,
            rusb::Error::Busy => K::ResourceBusy,
            rusb::Error::NotFound => K::NotFound,
            rusb::Error::InvalidParam => K::InvalidInput,
            rusb::Error::Interrupted => K::Interrupted,
            rusb::Error::NoMem => K::OutOfMemory,
            rusb::Error::NotSupported => K::Unsupported,
            // A stall (`Pipe`), an overflow, a bad descriptor or a libusb
            // I/O error is not a lost device: keep them `device_io`.
            _ => K::Other,
        };
        std::io::Error::new(kind, self)
    }
}

impl lamina_drivers::BackendError for UsbError {
    fn help(&self) -> &str {
        match self.cause {
            rusb::Error::Busy => {
                "another program (TI's GUI, a second lamina) or kernel driver has claimed the \
                 controller's USB interface: close it and retry (`lsof /dev/bus/usb/BBB/DDD` \
                 finds it)"
            }
            _ => "check the USB cable and the system log (dmesg), then power-cycle the controller",
        }
    }
}

/// Maps a libusb error from `operation` on `device` (which waited up to
/// `timeout`) to the driver error an operator can act on:
/// [`DriverError::from_io`] of [`UsbError::into_io`], except that a busy
/// device is a [`UsbError`] with its own help.
pub fn usb_error(
    device: &str,
    operation: &'static str,
    e: rusb::Error,
    timeout: Duration,
) -> DriverError {
    let error = UsbError {
        operation,
        cause: e,
    };
    match e {
        rusb::Error::Busy => DriverError::backend(device, error),
        _ => DriverError::from_io(device, operation, timeout, error.into_io()),
    }
}

/// `BBB-DDD`, the id lamina lists a USB device under.
pub fn usb_id<T: UsbContext>(device: &Device<T>) -> String {
    format!("{:03}-{:03}", device.bus_number(), device.address())
}

/// HID reports over a controller's interrupt endpoints.
#[derive(Debug)]
pub struct RusbTransport {
    handle: DeviceHandle<Context>,
    interface: u8,
    reattach: bool,
    ep_in: u8,
    ep_out: u8,
    name: String,
    id: String,
}

impl RusbTransport {
    /// Opens `device`, finds the interface with an interrupt IN and OUT
    /// endpoint, detaches the kernel driver from it and claims it. `name`
    /// appears in errors.
    pub fn open(device: &Device<Context>, name: String) -> Result<Self> {
        let err = |op, e| usb_error(&name, op, e, Duration::ZERO);
        let config = device
            .active_config_descriptor()
            .or_else(|_| device.config_descriptor(0))
            .map_err(|e| err("read the configuration descriptor", e))?;
        let mut found = None;
        for interface in config.interfaces() {
            for alt in interface.descriptors() {
                let ep = |dir| {
                    alt.endpoint_descriptors()
                        .find(|e| {
                            e.transfer_type() == TransferType::Interrupt && e.direction() == dir
                        })
                        .map(|e| e.address())
                };
                if let (Some(i), Some(o)) = (ep(Direction::In), ep(Direction::Out)) {
                    found.get_or_insert((alt.interface_number(), i, o));
                }
            }
        }
        let (interface, ep_in, ep_out) = found.ok_or_else(|| DriverError::Unsupported {
            device: name.clone(),
            what: "a USB device without an interrupt IN/OUT interface (not a DLPC HID controller)"
                .into(),
        })?;
        let handle = device.open().map_err(|e| err("open", e))?;
        // usbhid owns the interface by default; take it for the session.
        let reattach = matches!(handle.kernel_driver_active(interface), Ok(true));
        if reattach {
            handle
                .detach_kernel_driver(interface)
                .map_err(|e| err("detach the kernel HID driver", e))?;
        }
        handle
            .claim_interface(interface)
            .map_err(|e| err("claim the HID interface", e))?;
        Ok(Self {
            handle,
            interface,
            reattach,
            ep_in,
            ep_out,
            name,
            id: usb_id(device),
        })
    }

    /// The device's `BBB-DDD` id.
    pub fn id(&self) -> &str {
        &self.id
    }
}

impl Drop for RusbTransport {
    fn drop(&mut self) {
        let _ = self.handle.release_interface(self.interface);
        if self.reattach {
            let _ = self.handle.attach_kernel_driver(self.interface);
        }
    }
}

impl Transport for RusbTransport {
    fn name(&self) -> &str {
        &self.name
    }

    fn write_report(&mut self, report: &[u8; REPORT_LEN], timeout: Duration) -> Result<()> {
        let n = self
            .handle
            .write_interrupt(self.ep_out, report, timeout)
            .map_err(|e| usb_error(&self.name, "write report", e, timeout))?;
        if n != REPORT_LEN {
            return Err(DriverError::Protocol {
                device: self.name.clone(),
                reason: format!("short write: {n} of {REPORT_LEN} bytes"),
            });
        }
        Ok(())
    }

    fn read_report(&mut self, timeout: Duration) -> Result<Vec<u8>> {
        let mut buf = vec![0u8; REPORT_LEN];
        let n = self
            .handle
            .read_interrupt(self.ep_in, &mut buf, timeout)
            .map_err(|e| usb_error(&self.name, "read report", e, timeout))?;
        buf.truncate(n);
        Ok(buf)
    }
}

/// Lists and opens the DLPC350 or the DLPC900 as a lamina projector.
///
/// Selector keys: `id=BBB-DDD` (bus-address, as listed), `timeout_ms=N`
/// (per transfer, default 500). The projector [`open`](ProjectorFactory::open)
/// returns knows no stored patterns (`show` refuses everything but black);
/// the rig opens a [`session`](Self::open_session) and builds the projector
/// with the `[rig.dlp]` map ([`DlpProjector::from_map`]).
#[derive(Debug)]
pub struct DlpFactory {
    controller: Controller,
}

impl DlpFactory {
    /// The factory for `controller`.
    pub fn new(controller: Controller) -> Self {
        Self { controller }
    }

    /// The matching devices. A host where libusb cannot start (no USB
    /// subsystem, no `/dev/bus/usb`) has none, rather than an error.
    fn devices(&self) -> Result<Vec<Device<Context>>> {
        let ctx = match Context::new() {
            Ok(ctx) => ctx,
            Err(e) => {
                tracing::debug!(
                    backend = self.controller.backend(),
                    "libusb unavailable: {e}"
                );
                return Ok(Vec::new());
            }
        };
        let list = ctx.devices().map_err(|e| {
            usb_error(
                self.controller.backend(),
                "list USB devices",
                e,
                Duration::ZERO,
            )
        })?;
        Ok(list
            .iter()
            .filter(|d| {
                d.device_descriptor().is_ok_and(|desc| {
                    desc.vendor_id() == Controller::VENDOR_ID
                        && desc.product_id() == self.controller.product_id()
                })
            })
            .collect())
    }

    /// Opens the controller session on the first device `selector` matches.
    pub fn open_session(&self, selector: &Selector) -> Result<Dlpc<RusbTransport>> {
        let timeout = match selector.get("timeout_ms") {
            None => DEFAULT_TIMEOUT,
            Some(v) => Duration::from_millis(v.parse().map_err(|_| DriverError::BadSelector {
                selector: selector.to_string(),
                reason: format!("timeout_ms '{v}' is not a whole number"),
            })?),
        };
        for device in self.devices()? {
            let info = device_info(self.controller, usb_id(&device));
            if selector.matches(&info) {
                let transport =
                    RusbTransport::open(&device, format!("{}:{}", info.backend, info.id))?;
                return Ok(Dlpc::new(transport, self.controller, timeout));
            }
        }
        Err(DriverError::NotFound {
            role: "projector",
            selector: selector.to_string(),
        })
    }
}

impl ProjectorFactory for DlpFactory {
    fn backend(&self) -> &'static str {
        self.controller.backend()
    }

    fn list(&self) -> Result<Vec<DeviceInfo>> {
        Ok(self
            .devices()?
            .iter()
            .map(|d| device_info(self.controller, usb_id(d)))
            .collect())
    }

    /// Lists the controllers and tries to open each: one lamina may not
    /// open (no udev rule) is listed as unusable with the help to fix it.
    fn discover(&self) -> Discovery {
        let devices = match self.devices() {
            Ok(d) => d,
            Err(e) => return Discovery::from_list(DeviceRole::Projector, self.backend(), Err(e)),
        };
        let mut found = Discovery::from_list(DeviceRole::Projector, self.backend(), Ok(Vec::new()));
        for d in devices {
            let info = device_info(self.controller, usb_id(&d));
            match d.open() {
                Ok(_) => found.devices.push(info),
                Err(e) => {
                    let e = usb_error(&info.display_name(), "open", e, Duration::ZERO);
                    found.unusable.push(Unusable::new(info.display_name(), &e));
                }
            }
        }
        found
    }

    fn open(&self, selector: &Selector) -> Result<Box<dyn Projector>> {
        let dlpc = self.open_session(selector)?;
        let info = device_info(self.controller, dlpc.transport().id().to_string());
        Ok(Box::new(DlpProjector::new(
            dlpc,
            info,
            Vec::new(),
            ShowTiming::default(),
        )))
    }
}

/// The `dlpc350` and `dlpc900` factories, for the daemon's backend registry.
pub fn factories() -> Vec<Box<dyn ProjectorFactory>> {
    vec![
        Box::new(DlpFactory::new(Controller::Dlpc350)),
        Box::new(DlpFactory::new(Controller::Dlpc900)),
    ]
}

/// Resends recorded OUT transfers to one device (`lamina dlp replay`).
#[derive(Debug)]
pub struct UsbReplayer {
    handle: DeviceHandle<Context>,
    device: Device<Context>,
    claimed: Vec<(u8, bool)>,
    name: String,
}

impl UsbReplayer {
    /// Opens the first device with `vendor_id:product_id` (and, if given,
    /// `bus`/`address`).
    pub fn open(vendor_id: u16, product_id: u16, bus_address: Option<(u8, u8)>) -> Result<Self> {
        let name = format!("{vendor_id:04x}:{product_id:04x}");
        let err = |op, e| usb_error(&name, op, e, Duration::ZERO);
        let ctx = Context::new().map_err(|e| err("initialise libusb", e))?;
        let devices = ctx.devices().map_err(|e| err("list USB devices", e))?;
        let device = devices
            .iter()
            .find(|d| {
                d.device_descriptor().is_ok_and(|desc| {
                    desc.vendor_id() == vendor_id && desc.product_id() == product_id
                }) && bus_address.is_none_or(|(b, a)| d.bus_number() == b && d.address() == a)
            })
            .ok_or_else(|| DriverError::NotFound {
                role: "USB device",
                selector: name.clone(),
            })?;
        let handle = device.open().map_err(|e| err("open", e))?;
        let name = format!("{name} ({})", usb_id(&device));
        Ok(Self {
            handle,
            device,
            claimed: Vec::new(),
            name,
        })
    }

    /// Claims the interface that owns `endpoint`, detaching its kernel driver.
    fn claim_for(&mut self, endpoint: u8) -> Result<()> {
        let err = |name: &str, op, e| usb_error(name, op, e, Duration::ZERO);
        let config = self
            .device
            .active_config_descriptor()
            .map_err(|e| err(&self.name, "read the configuration descriptor", e))?;
        let owner = config
            .interfaces()
            .flat_map(|i| i.descriptors())
            .find(|alt| alt.endpoint_descriptors().any(|e| e.address() == endpoint))
            .map(|alt| alt.interface_number())
            .ok_or_else(|| DriverError::Unsupported {
                device: self.name.clone(),
                what: format!("endpoint {endpoint:#04x} (the device has no such endpoint)"),
            })?;
        if self.claimed.iter().any(|(i, _)| *i == owner) {
            return Ok(());
        }
        let reattach = matches!(self.handle.kernel_driver_active(owner), Ok(true));
        if reattach {
            self.handle
                .detach_kernel_driver(owner)
                .map_err(|e| err(&self.name, "detach the kernel driver", e))?;
        }
        self.handle
            .claim_interface(owner)
            .map_err(|e| err(&self.name, "claim the interface", e))?;
        self.claimed.push((owner, reattach));
        Ok(())
    }

    /// Sends one recorded transfer.
    pub fn send(&mut self, t: &OutTransfer, timeout: Duration) -> Result<()> {
        let n = match t.kind {
            TransferKind::Control {
                request_type,
                request,
                value,
                index,
            } => self
                .handle
                .write_control(request_type, request, value, index, &t.data, timeout)
                .map_err(|e| usb_error(&self.name, "control transfer", e, timeout))?,
            TransferKind::Interrupt { endpoint } => {
                self.claim_for(endpoint)?;
                self.handle
                    .write_interrupt(endpoint, &t.data, timeout)
                    .map_err(|e| usb_error(&self.name, "interrupt transfer", e, timeout))?
            }
            TransferKind::Bulk { endpoint } => {
                self.claim_for(endpoint)?;
                self.handle
                    .write_bulk(endpoint, &t.data, timeout)
                    .map_err(|e| usb_error(&self.name, "bulk transfer", e, timeout))?
            }
        };
        if n != t.data.len() {
            return Err(DriverError::Protocol {
                device: self.name.clone(),
                reason: format!("short write: {n} of {} bytes", t.data.len()),
            });
        }
        Ok(())
    }
}

impl Drop for UsbReplayer {
    fn drop(&mut self) {
        for (interface, reattach) in &self.claimed {
            let _ = self.handle.release_interface(*interface);
            if *reattach {
                let _ = self.handle.attach_kernel_driver(*interface);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(e: rusb::Error) -> DriverError {
        usb_error(
            "dlpc350:001-004",
            "claim the HID interface",
            e,
            Duration::from_millis(9),
        )
    }

    #[test]
    fn a_busy_controller_is_a_usb_error_with_its_own_help() {
        let e = map(rusb::Error::Busy);
        assert_eq!(e.code(), "device_backend");
        assert!(
            e.help().contains("claimed the controller's USB interface"),
            "{}",
            e.help()
        );
        assert!(!e.is_transient());
        assert_eq!(
            e.to_string(),
            format!(
                "dlpc350:001-004: claim the HID interface: {}",
                rusb::Error::Busy
            )
        );
        let DriverError::Backend { source, .. } = &e else {
            panic!("{e:?}")
        };
        assert_eq!(
            std::error::Error::source(&**source).and_then(|s| s.downcast_ref::<rusb::Error>()),
            Some(&rusb::Error::Busy)
        );
    }

    #[test]
    fn other_libusb_errors_map_as_io_errors_keeping_the_cause() {
        let code = |e| map(e).code();
        assert_eq!(code(rusb::Error::Access), "device_permission_denied");
        assert_eq!(code(rusb::Error::Timeout), "device_timeout");
        assert_eq!(code(rusb::Error::NoDevice), "device_disconnected");
        for e in [
            rusb::Error::Pipe,
            rusb::Error::Io,
            rusb::Error::Other,
            rusb::Error::NotFound,
        ] {
            assert_eq!(code(e), "device_io", "{e:?}");
        }
        match map(rusb::Error::Timeout) {
            DriverError::Timeout {
                operation, after, ..
            } => {
                assert_eq!(operation, "claim the HID interface");
                assert_eq!(after, Duration::from_millis(9));
            }
            other => panic!("{other:?}"),
        }
        let DriverError::Disconnected { reason, .. } = map(rusb::Error::NoDevice) else {
            panic!()
        };
        assert!(reason.starts_with("claim the HID interface: "), "{reason}");
        let DriverError::Io { source, .. } = map(rusb::Error::Pipe) else {
            panic!()
        };
        let inner = source.get_ref().and_then(|e| e.downcast_ref::<UsbError>());
        assert_eq!(
            inner,
            Some(&UsbError {
                operation: "claim the HID interface",
                cause: rusb::Error::Pipe
            })
        );
    }
}
