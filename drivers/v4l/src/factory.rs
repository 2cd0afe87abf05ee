//! [`V4lFactory`]: lists `/dev/video*` capture nodes and opens the one a
//! selector names as a [`V4lCamera`].

use std::time::Duration;

use lamina_drivers::{
    Camera, CameraFactory, DeviceInfo, DeviceRole, Discovery, DriverError, Result, Selector,
    Unusable,
};

use crate::camera::{V4lCamera, V4lOptions};
use crate::device::{VideoDevice, to_driver_error};
use crate::real::V4l2Device;

/// The `v4l` camera backend.
///
/// Selector keys: `path` (or a bare id: `v4l:/dev/video0`), `size=WxH`,
/// `gain_unity`, `settle_us`, `buffers` (see [`V4lOptions`]). A bare `v4l`
/// opens the only capture node, if there is exactly one.
#[derive(Debug, Default)]
pub struct V4lFactory;

impl V4lFactory {
    /// The factory.
    pub fn new() -> Self {
        Self
    }
}

fn nodes() -> Vec<String> {
    let mut paths: Vec<String> = v4l::context::enum_devices()
        .iter()
        .map(|n| n.path().display().to_string())
        .collect();
    paths.sort();
    paths
}

/// What `path` is, or why it cannot be used; `Ok(None)` for nodes that are
/// not single-planar capture (UVC metadata nodes).
fn probe(path: &str) -> Result<Option<DeviceInfo>> {
    let mut dev =
        V4l2Device::open(path).map_err(|e| to_driver_error(path, "open", Duration::ZERO, e))?;
    let caps = dev
        .caps()
        .map_err(|e| to_driver_error(path, "query capabilities", Duration::ZERO, e))?;
    if !caps.capture || !caps.streaming {
        return Ok(None);
    }
    Ok(Some(DeviceInfo {
        role: DeviceRole::Camera,
        backend: "v4l".into(),
        id: path.to_string(),
        vendor: Some(caps.driver),
        model: Some(caps.card),
        serial: Some(caps.bus),
    }))
}

/// Parses the [`V4lOptions`] keys of `selector`.
pub fn options(selector: &Selector) -> Result<V4lOptions> {
    let bad = |reason: String| DriverError::BadSelector {
        selector: selector.to_string(),
        reason,
    };
    let mut o = V4lOptions::default();
    if let Some(size) = selector.get("size") {
        let parsed = size
            .split_once('x')
            .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
            .filter(|(w, h): &(u32, u32)| *w > 0 && *h > 0);
        o.size = Some(parsed.ok_or_else(|| bad(format!("size must be WxH, not '{size}'")))?);
    }
    if let Some(g) = selector.get("gain_unity") {
        o.gain_unity = g
            .parse()
            .ok()
            .filter(|g: &f64| g.is_finite() && *g > 0.0)
            .ok_or_else(|| bad(format!("gain_unity must be a positive number, not '{g}'")))?;
    }
    if let Some(s) = selector.get("settle_us") {
        o.settle_us = s
            .parse()
            .map_err(|_| bad(format!("settle_us must be microseconds, not '{s}'")))?;
    }
    if let Some(b) = selector.get("buffers") {
        o.buffers = b
            .parse()
            .ok()
            .filter(|b| (2..=32).contains(b))
            .ok_or_else(|| bad(format!("buffers must be 2 to 32, not '{b}'")))?;
    }
    Ok(o)
}

impl CameraFactory for V4lFactory {
    fn backend(&self) -> &'static str {
        "v4l"
    }

    fn list(&self) -> Result<Vec<DeviceInfo>> {
        Ok(nodes()
            .iter()
            .filter_map(|p| probe(p).ok().flatten())
            .collect())
    }

    /// Like `list`, and nodes that cannot be opened (permission, busy) are
    /// listed with the reason.
    fn discover(&self) -> Discovery {
        let mut d = Discovery::from_list(DeviceRole::Camera, "v4l", Ok(Vec::new()));
        for path in nodes() {
            match probe(&path) {
                Ok(Some(info)) => d.devices.push(info),
                Ok(None) => {}
                Err(e) => d.unusable.push(Unusable::new(&path, &e)),
            }
        }
        d
    }

    fn open(&self, selector: &Selector) -> Result<Box<dyn Camera>> {
        let options = options(selector)?;
        let info = match selector.get("path").or_else(|| selector.get("id")) {
            Some(path) => probe(path)?.ok_or_else(|| DriverError::Unsupported {
                device: path.to_string(),
                what: "single-planar video capture with streaming (is this a metadata node?)"
                    .into(),
            })?,
            None => {
                let mut found: Vec<DeviceInfo> = self
                    .list()?
                    .into_iter()
                    .filter(|d| selector.matches(d))
                    .collect();
                match found.len() {
                    1 => found.remove(0),
                    0 => {
                        return Err(DriverError::NotFound {
                            role: "camera",
                            selector: selector.to_string(),
                        });
                    }
                    n => {
                        return Err(DriverError::BadSelector {
                            selector: selector.to_string(),
                            reason: format!(
                                "{n} V4L2 cameras match; name one with v4l:path=… ({})",
                                found
                                    .iter()
                                    .map(|d| d.id.as_str())
                                    .collect::<Vec<_>>()
                                    .join(", ")
                            ),
                        });
                    }
                }
            }
        };
        let device = V4l2Device::open(&info.id)
            .map_err(|e| to_driver_error(&info.id, "open", Duration::ZERO, e))?;
        Ok(Box::new(V4lCamera::new(device, info, options)?))
    }
}
