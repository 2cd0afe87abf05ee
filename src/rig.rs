//! Opens the rig the configuration names through backend factories, each
//! device in a lease slot: the real backends of [`crate::devices`], or the
//! simulated rig's `mock` backends of [`crate::simulated`] (the daemon
//! drives both the same way). A DLPC350/DLPC900 projector is opened with
//! the stored-pattern map and timing of `[rig.dlp]`
//! ([`crate::devices::open_dlp`]).

use anyhow::{Result, bail};
use lamina_drivers::{
    Camera, DeviceInfo, Projector, ReferenceTarget, Selector, Slot, Stage, TriggerController,
};

use crate::config::Config;
use crate::devices::Backends;

/// The devices of the rig, each in a lease slot.
pub struct Rig {
    /// The projector.
    pub projector: Slot<Box<dyn Projector>>,
    /// The camera.
    pub camera: Slot<Box<dyn Camera>>,
    /// The trigger controller wired to the camera's input, if the rig has one.
    pub trigger: Option<Slot<Box<dyn TriggerController>>>,
    /// The camera input line the trigger controller drives.
    pub trigger_line: u8,
    /// The projector's trigger output fires the camera (`[rig] trigger =
    /// "projector"`): the camera runs in hardware-trigger mode on
    /// `trigger_line` and each `show` is its trigger.
    pub projector_paces_camera: bool,
    /// The XY stage, if the rig has one (unattended scans).
    pub stage: Option<Slot<Box<dyn Stage>>>,
    /// What the stage reported of its travel and speeds when it was opened
    /// (scans are planned against it while the stage itself is leased).
    pub stage_limits: Option<lamina_drivers::StageLimits>,
    /// mm of painting per projector pixel: `[scan] mm_per_px`, else what
    /// the devices know (the simulated painting's scale).
    pub mm_per_px: Option<f64>,
    /// The white reference target, if the rig has one: the `align`, `field`
    /// and `response` calibrations put it in front of the object.
    pub reference: Option<Slot<Box<dyn ReferenceTarget>>>,
    /// What they are.
    pub devices: Vec<DeviceInfo>,
    /// Projector grid, px.
    pub resolution: (u32, u32),
    /// Camera frame size, px.
    pub camera_resolution: (u32, u32),
    /// The medium recorded with each capture and used to solve it.
    pub medium: lamina_solver::Medium,
    /// `mock` (the configuration asks for the simulated rig) or `real`, for
    /// the manifest and the calibration artefacts' rig identity.
    pub kind: &'static str,
}

impl std::fmt::Debug for Rig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rig")
            .field("devices", &self.devices)
            .field("resolution", &self.resolution)
            .finish()
    }
}

/// Opens the rig: the devices `[rig]` names, through the backend factories
/// (the real ones built into this binary, or the simulated rig's `mock`
/// backends of [`crate::simulated`]: the same path either way).
pub fn open(config: &Config) -> Result<Rig> {
    let backends = if config.rig.mock {
        crate::simulated::backends(config)?
    } else {
        Backends::built_in()
    };
    open_with(config, &backends)
}

/// Opens the devices `[rig]` names from `backends`.
pub fn open_with(config: &Config, backends: &Backends) -> Result<Rig> {
    // The simulated rig's devices need no selectors: each role is `mock`.
    use crate::config::NO_STAGE;
    let or_mock = |s: &Option<String>| {
        s.clone().or_else(|| {
            config
                .rig
                .mock
                .then(|| crate::simulated::SELECTOR.to_string())
        })
    };
    let selector = |what: &str, s: &Option<String>| -> Result<Option<Selector>> {
        s.as_deref()
            .map(|s| {
                s.parse::<Selector>()
                    .map_err(|e| anyhow::anyhow!("[rig] {what}: {e}"))
            })
            .transpose()
    };
    let (Some(projector_sel), Some(camera_sel)) = (
        selector("projector", &or_mock(&config.rig.projector))?,
        selector("camera", &or_mock(&config.rig.camera))?,
    ) else {
        bail!(
            "a real rig needs [rig] projector and camera selectors (list devices with `lamina devices`), or use --mock"
        );
    };
    let opened = |role: &str, sel: &Selector, e: lamina_drivers::DriverError| {
        anyhow::anyhow!("opening {role} '{sel}': {e} ({})", e.help())
    };
    let projector =
        if !config.rig.mock && cfg!(feature = "dlp-usb") && config.dlp_backend().is_some() {
            crate::devices::open_dlp(&projector_sel, config)?
        } else {
            backends
                .open_projector(&projector_sel)
                .map_err(|e| opened("projector", &projector_sel, e))?
        };
    let paces = config.projector_paces_camera();
    let camera = backends
        .open_camera(&camera_sel)
        .map_err(|e| opened("camera", &camera_sel, e))?;
    let trigger = match selector("trigger", &config.rig.trigger)? {
        Some(_) if paces => None,
        Some(sel) => Some(
            backends
                .open_trigger(&sel)
                .map_err(|e| opened("trigger controller", &sel, e))?,
        ),
        None => None,
    };
    // The simulated rig has its stage (a scan runs with no config), unless
    // `mock_stage = "none"` (a rig without one, as scans meet it).
    let stage_selector = if config.rig.mock && config.rig.mock_stage == NO_STAGE {
        None
    } else {
        or_mock(&config.rig.stage)
    };
    let stage = match selector("stage", &stage_selector)? {
        Some(sel) => Some(
            backends
                .open_stage(&sel)
                .map_err(|e| opened("stage", &sel, e))?,
        ),
        None => None,
    };
    let reference = match selector("reference", &or_mock(&config.rig.reference))? {
        Some(sel) => Some(
            backends
                .open_reference(&sel)
                .map_err(|e| opened("reference target", &sel, e))?,
        ),
        None => None,
    };
    let resolution = projector.resolution();
    // The camera's frame size, from its default mode.
    let mut camera = camera;
    let camera_resolution = camera
        .configure(&lamina_drivers::CameraConfig::default())
        .map(|m| (m.width, m.height))
        .map_err(|e| opened("camera", &camera_sel, e))?;
    // A camera that knows its scene knows the medium the layers are in.
    let medium = match camera.known_scene() {
        Some(known) => {
            tracing::info!(
                layers = known.layers.len(),
                "the camera knows the scene in front of it: its medium replaces [medium], its layers are each capture's ground truth"
            );
            medium_of(&known.medium)
        }
        None => config.medium.to_medium(),
    };
    let mut devices = vec![projector.info(), camera.info()];
    devices.extend(trigger.as_ref().map(|t| t.info()));
    devices.extend(stage.as_ref().map(|s| s.info()));
    let stage_limits = stage.as_ref().and_then(|s| s.limits());
    devices.extend(reference.as_ref().map(|r| r.info()));
    Ok(Rig {
        projector: Slot::new(projector.info().display_name(), projector),
        camera: Slot::new(camera.info().display_name(), camera),
        trigger: trigger.map(|t| Slot::new(t.info().display_name(), t)),
        trigger_line: config.rig.trigger_line,
        projector_paces_camera: paces,
        stage: stage.map(|s| Slot::new(s.info().display_name(), s)),
        stage_limits,
        mm_per_px: config.scan.mm_per_px.or(backends.mm_per_px),
        reference: reference.map(|r| Slot::new(r.info().display_name(), r)),
        devices,
        resolution,
        camera_resolution,
        medium,
        kind: if config.rig.mock { "mock" } else { "real" },
    })
}

/// The solver's medium of a scene a camera knows.
pub fn medium_of(known: &lamina_drivers::KnownMedium) -> lamina_solver::Medium {
    lamina_solver::Medium {
        q: known.q,
        sigma_per_px: known.sigma_per_px,
        psf_radius_px: known.psf_radius_px,
        psf_normalization: if known.unit_sum {
            lamina_solver::PsfNormalization::UnitSum
        } else {
            lamina_solver::PsfNormalization::None
        },
        ..lamina_solver::Medium::default()
    }
}

/// The ground truth of a scene a camera knows: each layer's depth and
/// radiance on the projector grid.
pub fn truth_of(known: &lamina_drivers::KnownScene) -> Vec<(f64, lamina_solver::Plane)> {
    known
        .layers
        .iter()
        .filter_map(|l| {
            lamina_solver::Plane::from_vec(l.width, l.height, l.radiance.clone())
                .ok()
                .map(|p| (l.depth_t, p))
        })
        .collect()
}
