//! # lamina-driver-aravis
//!
//! GenICam cameras — GigE Vision and USB3 Vision — for lamina, through the
//! [Aravis](https://github.com/AravisProject/aravis) library. This is the
//! `aravis` camera backend: [`AravisFactory`] lists and opens cameras,
//! [`AravisCamera`] implements `lamina_drivers::Camera` (Mono8/10/12/16,
//! exposure, gain, ROI, free-run / software / hardware triggers, a buffer
//! pool, unwrapped frame counters, incomplete-frame accounting), and
//! [`fake`] runs Aravis's simulated GigE Vision camera in-process for tests
//! and the simulated rig.
//!
//! # Setup
//! * Build: `apt-get install libaravis-dev libusb-1.0-0-dev` (Debian 12 ships
//!   Aravis 0.8.26; its aravis-0.8.pc requires libusb-1.0.pc, which
//!   libaravis-dev does not bring)
//!   and `cargo build --release --features aravis`. `aravis-tools` brings
//!   `arv-tool-0.8`, `arv-viewer-0.8` and `arv-fake-gv-camera-0.8`.
//! * Find a camera's selector with `lamina devices` (or
//!   `GET /api/v1/devices`): each camera is listed as `aravis:<id>` with its
//!   vendor, model and serial. Put one in the config, e.g.
//!   `camera = "aravis:serial=12345678"`.
//! * GigE Vision needs no udev rule, only a route to the camera. USB3 Vision
//!   cameras need the rule in `systemd/70-lamina.rules` (device nodes
//!   readable by the `video` group); `lamina devices` lists a camera it may
//!   not open with `device_permission_denied`.
//!
//! # Selectors
//! `aravis` alone opens the first camera found. Keys: `id` (Aravis device
//! id), `serial`, `vendor`, `model`, `ip` (a GigE Vision camera's address;
//! opened directly, without discovery), and options: `buffers=N` (stream
//! buffer pool, default 8), `roi=WxH+X+Y` (region of interest, default the
//! camera's current one), `packet_socket=on|off` (see below).
//!
//! # Network advice (GigE Vision)
//! * Use jumbo frames: set the NIC's MTU to 9000 (`ip link set eth1 mtu
//!   9000`); Aravis then negotiates the largest packet size that passes.
//! * Give the stream socket room: raise `net.core.rmem_max` (e.g.
//!   `sysctl -w net.core.rmem_max=33554432`); the driver asks for a socket
//!   buffer of four frames (at least 1 MiB), which the kernel caps there.
//! * Dedicate a NIC to the camera and keep it off busy switches: lost
//!   packets that resends cannot recover show up as incomplete frames
//!   (a `device_protocol`, and the capture re-takes the stack).
//!
//! # Quirks
//! * **Loopback.** On 127.0.0.1 (the fake camera), Aravis's packet-socket
//!   receiver loses frames when run as root; the driver turns it off for
//!   loopback addresses (the option `PACKET_SOCKET_DISABLED`) and uses a
//!   normal UDP socket. `packet_socket=off` forces the same elsewhere.
//! * **Socket buffer.** Aravis's `auto` socket buffer is one payload: for
//!   small frames that is fewer packets than a frame has once the kernel's
//!   per-packet overhead is counted, and the trailer is lost (every frame
//!   then ends incomplete). The driver uses a fixed size instead.
//! * **Frame counters** are 16-bit on GigE Vision 1.x and wrap (65535 → 1,
//!   or → 0 on cameras that do not reserve 0). [`genicam::FrameIdUnwrapper`]
//!   turns them into the 64-bit `Frame::frame_id` in which consecutive frames
//!   differ by one, so a gap always means a lost frame.
//! * **Gain.** SFNC `Gain` is in dB: lamina's linear gain `g` is set as
//!   `20·log10(g)` dB. Cameras with only `GainRaw` get `round(g)` raw units.
//! * **Pixel formats.** The shallowest unpacked mono format at least as deep
//!   as asked is chosen (12 bits → Mono12, else Mono16); `CameraMode` says
//!   which. Packed and colour formats are not read.
//!
//! # Threads
//! Aravis objects are `Send` but not `Sync`. Each [`AravisCamera`] owns one
//! worker thread that owns the `ArvCamera`, its stream and buffers; the
//! camera handle sends it commands over a channel and waits for each answer
//! for a bounded time. Aravis's own stream thread receives packets. The
//! global device list is touched under one process-wide lock.
//!
//! # Testing
//! [`transport::Transport`] is the seam: the feature logic in [`genicam`]
//! is unit-tested against a scripted register map; the crate's integration
//! tests run the whole stack against [`fake::FakeGigeCamera`] on 127.0.0.1.

mod arv;
pub mod fake;
mod ffi;
pub mod genicam;
pub mod transport;
mod worker;

use std::collections::BTreeSet;
use std::sync::Mutex;
use std::time::Duration;

use lamina_drivers::{
    Camera, CameraFactory, DeviceInfo, DeviceRole, Discovery, DriverError, Result, Selector,
    Unusable,
};

pub use ffi::ListedDevice;
pub use genicam::{CameraOptions, FrameStats, MonoFormat};
pub use worker::{AravisCamera, CALL_TIMEOUT};

/// The backend name in selectors.
pub const BACKEND: &str = "aravis";

/// How long opening a camera may take (GenICam XML download included).
const OPEN_TIMEOUT: Duration = Duration::from_secs(10);

/// Names (Aravis ids, serials, addresses) of the cameras this process has
/// open: discovery does not probe those, it would fight our own worker for
/// the device.
static OPEN: Mutex<BTreeSet<String>> = Mutex::new(BTreeSet::new());

/// Lists and opens GenICam cameras through Aravis.
#[derive(Debug, Default)]
pub struct AravisFactory {}

impl AravisFactory {
    /// The factory.
    pub fn new() -> Self {
        Self {}
    }
}

fn info_of(d: &ListedDevice) -> DeviceInfo {
    let some = |s: &str| (!s.is_empty()).then(|| s.to_string());
    DeviceInfo {
        role: DeviceRole::Camera,
        backend: BACKEND.into(),
        id: d.id.clone(),
        vendor: some(&d.vendor),
        model: some(&d.model),
        serial: some(&d.serial),
    }
}

/// Whether `selector` names `d` (its generic keys, and `ip`).
fn selects(selector: &Selector, d: &ListedDevice) -> bool {
    selector.matches(&info_of(d)) && selector.get("ip").is_none_or(|ip| ip == d.address)
}

fn is_loopback(address: &str) -> bool {
    address
        .parse::<std::net::IpAddr>()
        .is_ok_and(|a| a.is_loopback())
}

/// Parses `WxH+X+Y`.
fn parse_roi(s: &str) -> Option<(i64, i64, i64, i64)> {
    let (size, rest) = s.split_once('+')?;
    let (x, y) = rest.split_once('+')?;
    let (w, h) = size.split_once('x')?;
    Some((
        x.parse().ok()?,
        y.parse().ok()?,
        w.parse().ok()?,
        h.parse().ok()?,
    ))
}

/// The options `selector` asks for.
fn options_of(selector: &Selector) -> Result<(CameraOptions, Option<bool>)> {
    let bad = |reason: String| DriverError::BadSelector {
        selector: selector.to_string(),
        reason,
    };
    let known = [
        "id",
        "serial",
        "vendor",
        "model",
        "ip",
        "buffers",
        "roi",
        "packet_socket",
    ];
    if let Some(k) = selector.keys.keys().find(|k| !known.contains(&k.as_str())) {
        return Err(bad(format!(
            "unknown key '{k}' (the aravis backend knows {})",
            known.join(", ")
        )));
    }
    let mut options = CameraOptions::default();
    if let Some(b) = selector.get("buffers") {
        options.buffers = b
            .parse()
            .ok()
            .filter(|n| (1..=256).contains(n))
            .ok_or_else(|| bad(format!("buffers={b}: expected 1 to 256")))?;
    }
    if let Some(r) = selector.get("roi") {
        options.roi = Some(
            parse_roi(r)
                .filter(|(x, y, w, h)| *x >= 0 && *y >= 0 && *w > 0 && *h > 0)
                .ok_or_else(|| bad(format!("roi={r}: expected WxH+X+Y, e.g. 640x480+16+8")))?,
        );
    }
    let packet_socket = match selector.get("packet_socket") {
        None => None,
        Some("on") => Some(true),
        Some("off") => Some(false),
        Some(v) => return Err(bad(format!("packet_socket={v}: expected on or off"))),
    };
    Ok((options, packet_socket))
}

impl AravisFactory {
    /// Opens the camera at `address` (a GigE Vision IP) or with Aravis id
    /// `id`, whichever is given.
    fn open_at(
        &self,
        aravis_id: String,
        listed: Option<&ListedDevice>,
        options: CameraOptions,
        packet_socket: bool,
    ) -> Result<AravisCamera> {
        let provisional = DeviceInfo {
            role: DeviceRole::Camera,
            backend: BACKEND.into(),
            id: listed.map_or_else(|| aravis_id.clone(), |d| d.id.clone()),
            vendor: None,
            model: None,
            serial: None,
        };
        let name = provisional.display_name();
        // The worker reports the identity it read, so the camera's
        // DeviceInfo is the device's own even when opened by address.
        let (identity_tx, identity_rx) = std::sync::mpsc::sync_channel(1);
        let open_id = aravis_id.clone();
        let camera = AravisCamera::spawn(provisional.clone(), options, OPEN_TIMEOUT, move || {
            let t = arv::ArvTransport::open(&open_id, packet_socket)
                .map_err(|e| genicam::map_error(&name, e))?;
            let _ = identity_tx.send(t.identity());
            Ok(t)
        })?;
        let (vendor, model, serial, device_id) = identity_rx
            .recv_timeout(Duration::from_secs(1))
            .unwrap_or_default();
        let some = |s: String| (!s.is_empty()).then_some(s);
        let info = DeviceInfo {
            id: listed.map_or_else(
                || some(device_id.clone()).unwrap_or(aravis_id.clone()),
                |d| d.id.clone(),
            ),
            vendor: some(vendor),
            model: some(model),
            serial: some(serial),
            ..provisional
        };
        let mut names = vec![aravis_id, info.id.clone()];
        names.extend(info.serial.clone());
        names.extend(listed.map(|d| d.address.clone()).filter(|a| !a.is_empty()));
        let held: Vec<Held> = names.iter().map(|n| Held::new(n)).collect();
        Ok(camera.with_info(info).with_companion(Box::new(held)))
    }

    /// Opens the camera `selector` names, as the concrete type (with
    /// [`AravisCamera::stats`]).
    pub fn open_camera(&self, selector: &Selector) -> Result<AravisCamera> {
        if selector.backend != BACKEND {
            return Err(DriverError::BadSelector {
                selector: selector.to_string(),
                reason: format!("not an {BACKEND} selector"),
            });
        }
        let (options, packet_socket) = options_of(selector)?;
        let generic = ["id", "serial", "vendor", "model"];
        let by_address_only =
            selector.get("ip").is_some() && !generic.iter().any(|k| selector.get(k).is_some());
        if let (true, Some(ip)) = (by_address_only, selector.get("ip")) {
            // Straight to the address: works without discovery (routed
            // cameras, loopback).
            let packet_socket = packet_socket.unwrap_or(!is_loopback(ip));
            return self.open_at(ip.to_string(), None, options, packet_socket);
        }
        let found: Vec<ListedDevice> = arv::list_devices()
            .into_iter()
            .filter(|d| selects(selector, d))
            .collect();
        let Some(d) = found.first() else {
            return Err(DriverError::NotFound {
                role: "camera",
                selector: selector.to_string(),
            });
        };
        let packet_socket = packet_socket.unwrap_or(!is_loopback(&d.address));
        self.open_at(d.id.clone(), Some(d), options, packet_socket)
    }
}

impl CameraFactory for AravisFactory {
    fn backend(&self) -> &'static str {
        BACKEND
    }

    fn list(&self) -> Result<Vec<DeviceInfo>> {
        Ok(arv::list_devices().iter().map(info_of).collect())
    }

    /// Lists the cameras Aravis sees and tries to open each one this process
    /// does not hold already; one that refuses (permission, another
    /// controller) is listed as unusable with the error.
    fn discover(&self) -> Discovery {
        let mut discovery = Discovery {
            role: DeviceRole::Camera,
            backend: BACKEND.into(),
            devices: Vec::new(),
            unusable: Vec::new(),
        };
        let held: BTreeSet<String> = OPEN.lock().unwrap_or_else(|p| p.into_inner()).clone();
        for d in arv::list_devices() {
            let info = info_of(&d);
            let ours = [&d.id, &d.serial, &d.address, &d.physical_id]
                .into_iter()
                .any(|k| !k.is_empty() && held.contains(k));
            if ours {
                discovery.devices.push(info);
                continue;
            }
            match arv::ArvTransport::open(&d.id, !is_loopback(&d.address)) {
                Ok(t) => {
                    drop(t);
                    discovery.devices.push(info);
                }
                Err(e) => {
                    let e = genicam::map_error(&info.display_name(), e);
                    discovery
                        .unusable
                        .push(Unusable::new(info.display_name(), &e));
                }
            }
        }
        discovery
    }

    fn open(&self, selector: &Selector) -> Result<Box<dyn Camera>> {
        Ok(Box::new(self.open_camera(selector)?))
    }
}

/// Marks Aravis id `id` as held by this process while the guard lives.
#[derive(Debug)]
pub(crate) struct Held(String);

impl Held {
    pub(crate) fn new(id: &str) -> Self {
        OPEN.lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(id.to_string());
        Self(id.to_string())
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        OPEN.lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&self.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selector_options_parse_and_refuse_with_the_reason() {
        let s: Selector = "aravis:serial=GV01,buffers=4,roi=64x48+8+2,packet_socket=off"
            .parse()
            .unwrap();
        let (o, ps) = options_of(&s).unwrap();
        assert_eq!(o.buffers, 4);
        assert_eq!(o.roi, Some((8, 2, 64, 48)));
        assert_eq!(ps, Some(false));
        for (bad, needle) in [
            ("aravis:bogus=1", "unknown key 'bogus'"),
            ("aravis:buffers=0", "buffers=0"),
            ("aravis:roi=64x48", "roi=64x48"),
            ("aravis:packet_socket=maybe", "packet_socket"),
        ] {
            let e = options_of(&bad.parse().unwrap()).unwrap_err();
            assert_eq!(e.code(), "device_bad_selector");
            assert!(e.to_string().contains(needle), "{bad}: {e}");
        }
    }

    #[test]
    fn selectors_match_listed_devices_by_every_key() {
        let d = ListedDevice {
            id: "Aravis-Fake-GV01".into(),
            physical_id: "00:00:00:00:00:01".into(),
            vendor: "Aravis".into(),
            model: "Fake".into(),
            serial: "GV01".into(),
            protocol: "GigEVision".into(),
            address: "127.0.0.1".into(),
        };
        for yes in [
            "aravis",
            "aravis:serial=GV01",
            "aravis:ip=127.0.0.1,model=Fake",
            "aravis:Aravis-Fake-GV01",
        ] {
            assert!(selects(&yes.parse().unwrap(), &d), "{yes}");
        }
        for no in ["aravis:serial=GV02", "aravis:ip=10.0.0.1,serial=GV01"] {
            assert!(!selects(&no.parse().unwrap(), &d), "{no}");
        }
        assert!(is_loopback("127.0.0.1") && !is_loopback("192.0.2.1") && !is_loopback(""));
    }
}
