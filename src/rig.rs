//! Opens the rig the configuration names: the simulated one (`mock-hw`) or
//! real devices through the backend factories of [`crate::devices`], each in
//! a lease slot. A DLPC350/DLPC900 projector is opened here rather than by
//! its bare factory, with the stored-pattern map and timing of `[rig.dlp]`.

use anyhow::{Context, Result, bail};
use lamina_drivers::{Camera, DeviceInfo, Projector, Selector, Slot, Stage, TriggerController};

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
    /// What they are.
    pub devices: Vec<DeviceInfo>,
    /// Projector grid, px.
    pub resolution: (u32, u32),
    /// Camera frame size, px.
    pub camera_resolution: (u32, u32),
    /// The medium recorded with each capture and used to solve it.
    pub medium: lamina_solver::Medium,
    /// Ground truth of a simulated rig (depth, radiance); empty for real rigs.
    pub truth: Vec<(f64, lamina_solver::Plane)>,
    /// `mock` or `real`, for the manifest.
    pub kind: &'static str,
    /// The simulation behind a mock rig (its scene and shared device state);
    /// `None` for real rigs.
    pub sim: Option<lamina_mock_hw::MockRig>,
}

impl std::fmt::Debug for Rig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rig")
            .field("devices", &self.devices)
            .field("resolution", &self.resolution)
            .finish()
    }
}

/// Opens the rig.
pub fn open(config: &Config) -> Result<Rig> {
    if config.rig.mock {
        return open_mock(config);
    }
    let backends = Backends::built_in();
    let selector = |what: &str, s: &Option<String>| -> Result<Option<Selector>> {
        s.as_deref()
            .map(|s| {
                s.parse::<Selector>()
                    .map_err(|e| anyhow::anyhow!("[rig] {what}: {e}"))
            })
            .transpose()
    };
    let (Some(projector_sel), Some(camera_sel)) = (
        selector("projector", &config.rig.projector)?,
        selector("camera", &config.rig.camera)?,
    ) else {
        bail!(
            "a real rig needs [rig] projector and camera selectors (list devices with `lamina devices`), or use --mock"
        );
    };
    let opened = |role: &str, sel: &Selector, e: lamina_drivers::DriverError| {
        anyhow::anyhow!("opening {role} '{sel}': {e} ({})", e.help())
    };
    let projector = if cfg!(feature = "dlp-usb") && config.dlp_backend().is_some() {
        open_dlp(&projector_sel, config)?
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
    let stage = match selector("stage", &config.rig.stage)? {
        Some(sel) => Some(
            backends
                .open_stage(&sel)
                .map_err(|e| opened("stage", &sel, e))?,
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
    let mut devices = vec![projector.info(), camera.info()];
    devices.extend(trigger.as_ref().map(|t| t.info()));
    devices.extend(stage.as_ref().map(|s| s.info()));
    Ok(Rig {
        projector: Slot::new(projector.info().display_name(), projector),
        camera: Slot::new(camera.info().display_name(), camera),
        trigger: trigger.map(|t| Slot::new(t.info().display_name(), t)),
        trigger_line: config.rig.trigger_line,
        projector_paces_camera: paces,
        stage: stage.map(|s| Slot::new(s.info().display_name(), s)),
        devices,
        resolution,
        camera_resolution,
        medium: config.medium.to_medium(),
        truth: Vec::new(),
        kind: "real",
        sim: None,
    })
}

/// The simulated rig the `[rig]` section describes.
fn open_mock(config: &Config) -> Result<Rig> {
    let scene = match &config.rig.mock_scene {
        Some(path) => lamina_mock_hw::MockScene::from_toml_file(path)
            .with_context(|| format!("mock scene {}", path.display()))?,
        None => lamina_mock_hw::MockScene::builtin(
            lamina_mock_hw::BUILTIN_SIZE,
            lamina_mock_hw::BUILTIN_SIZE,
        ),
    };
    let faults = config
        .rig
        .mock_faults
        .iter()
        .map(|f| {
            f.parse::<lamina_mock_hw::Fault>()
                .map_err(|e| anyhow::anyhow!("{e}"))
        })
        .collect::<Result<Vec<_>>>()?;
    for (what, sel) in [
        ("projector", &config.rig.projector),
        ("camera", &config.rig.camera),
        ("trigger", &config.rig.trigger),
        ("stage", &config.rig.stage),
    ] {
        if let Some(s) = sel
            && s != "mock"
            && !(what == "trigger" && s == crate::config::TRIGGER_FROM_PROJECTOR)
        {
            bail!(
                "[rig] mock = true but {what} = '{s}': the simulated rig's devices are all 'mock' (set mock = false for real devices)"
            );
        }
    }
    let aravis_fake = config.rig.mock_camera == "aravis-fake";
    // The aravis fake drops frames itself; the mock rig then sees no faults.
    let (rig_faults, camera_faults) = if aravis_fake {
        (Vec::new(), faults)
    } else {
        (faults, Vec::new())
    };
    let mut rig = mock(scene, rig_faults)?;
    let sim = rig.sim.take().expect("a mock rig keeps its simulation");
    if aravis_fake {
        attach_aravis_fake(&mut rig, &sim, &camera_faults)?;
    }
    let paces = config.projector_paces_camera();
    if config.rig.mock_projector != "mock" {
        let sel: Selector = config
            .rig
            .mock_projector
            .parse()
            .map_err(|e| anyhow::anyhow!("[rig] mock_projector: {e}"))?;
        let device = open_dlp(&sel, config)?;
        let info = device.info();
        tracing::info!(projector = %info.display_name(), "simulated rig with a real projector: patterns go to it and to the simulation");
        rig.devices[0] = info.clone();
        rig.projector = Slot::new(
            info.display_name(),
            Box::new(MirroredProjector {
                device,
                sim: sim.projector(),
                trigger_wire: paces.then(|| sim.trigger()),
            }),
        );
        rig.projector_paces_camera = paces;
        rig.trigger_line = config.rig.trigger_line;
    }
    if config.rig.trigger.is_some() && !paces {
        let board = sim.trigger();
        rig.devices.push(board.info());
        rig.trigger = Some(Slot::new(board.info().display_name(), board));
        rig.trigger_line = config.rig.trigger_line;
    }
    if config.rig.stage.is_some() {
        let stage = sim.stage();
        rig.devices.push(stage.info());
        rig.stage = Some(Slot::new(stage.info().display_name(), stage));
    }
    if let Some(dir) = &config.rig.mock_tap {
        sim.set_tap(dir.clone())
            .with_context(|| format!("mock camera tap {}", dir.display()))?;
    }
    rig.sim = Some(sim);
    Ok(rig)
}

/// The simulated rig of `scene` with `faults` (software triggers, no stage).
pub fn mock(scene: lamina_mock_hw::MockScene, faults: Vec<lamina_mock_hw::Fault>) -> Result<Rig> {
    let medium = scene.medium;
    let rig = lamina_mock_hw::MockRig::new(scene, faults).context("building the simulated rig")?;
    let projector = rig.projector();
    let camera = rig.camera();
    let resolution = projector.resolution();
    let camera_resolution = rig.camera_size();
    let devices = vec![projector.info(), camera.info()];
    let truth = rig
        .truth()
        .iter()
        .map(|l| (l.depth_t, l.radiance.clone()))
        .collect();
    Ok(Rig {
        projector: Slot::new(devices[0].display_name(), projector),
        camera: Slot::new(devices[1].display_name(), camera),
        trigger: None,
        trigger_line: 0,
        projector_paces_camera: false,
        stage: None,
        devices,
        resolution,
        camera_resolution,
        medium,
        truth,
        kind: "mock",
        sim: Some(rig),
    })
}

/// Replaces the mock rig's camera with the aravis backend talking to an
/// in-process fake GigE Vision camera on 127.0.0.1, whose frames are the
/// scene under the pattern the mock projector shows (through the mock
/// sensor model); `drop` faults lose a frame's packets.
///
/// The projector is wrapped so each pattern is recorded once `show` has
/// returned: the sequencer only triggers after that, and the fake fills a
/// frame on a later tick of its own thread than the trigger's
/// acknowledgement, so every frame shows its own pattern (no lag).
#[cfg(feature = "aravis")]
fn attach_aravis_fake(
    rig: &mut Rig,
    sim: &lamina_mock_hw::MockRig,
    faults: &[lamina_mock_hw::Fault],
) -> Result<()> {
    use std::sync::{Arc, Mutex};

    use lamina_driver_aravis::fake::{FakeGigeCamera, FakeOptions, FillRequest};
    use lamina_drivers::{Camera, Pattern};

    let (width, height) = sim.scene().size();
    let shown = Arc::new(Mutex::new(Pattern::Black));
    let projector = sim.projector();
    let tracking: Box<dyn lamina_drivers::Projector> = Box::new(TrackingProjector {
        inner: projector,
        shown: shown.clone(),
    });
    let adc_bits = u32::from(sim.scene().camera.adc_bits);
    let render = sim.clone();
    let fill = move |r: &FillRequest| -> Vec<u16> {
        let pattern = shown.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let counts = render
            .expose(&pattern, r.exposure_us, f64::from(r.gain_raw), r.frame_id)
            .unwrap_or_else(|e| {
                tracing::error!("rendering a fake camera frame: {e}");
                vec![0; (r.width * r.height) as usize]
            });
        // The sensor's counts in the full range of the format set.
        let bits = (r.pixel_format >> 16) & 0xff;
        counts
            .into_iter()
            .map(|c| {
                if bits >= adc_bits {
                    c << (bits - adc_bits).min(15)
                } else {
                    c >> (adc_bits - bits)
                }
            })
            .collect()
    };
    let fake = FakeGigeCamera::start(
        FakeOptions {
            serial: "LAMINA-SIM".into(),
            width,
            height,
            drop_frames: faults.iter().map(|f| f.at_frame).collect(),
            ..FakeOptions::default()
        },
        fill,
    )
    .map_err(|e| anyhow::anyhow!("starting the fake GigE camera: {e} ({})", e.help()))?;
    let camera = fake
        .into_camera()
        .map_err(|e| anyhow::anyhow!("opening the fake GigE camera: {e} ({})", e.help()))?;
    let info = camera.info();
    tracing::info!(camera = %info.display_name(), "simulated rig with the aravis camera backend against the fake GigE camera on 127.0.0.1");
    rig.devices[1] = info.clone();
    rig.camera = Slot::new(info.display_name(), Box::new(camera));
    rig.projector = Slot::new(rig.devices[0].display_name(), tracking);
    Ok(())
}

#[cfg(not(feature = "aravis"))]
fn attach_aravis_fake(
    _rig: &mut Rig,
    _sim: &lamina_mock_hw::MockRig,
    _faults: &[lamina_mock_hw::Fault],
) -> Result<()> {
    bail!("[rig] mock_camera = 'aravis-fake' needs a lamina built with --features aravis")
}

/// A projector that records the pattern on the mirror once `show` (or
/// `blank`) returned: what the fake camera renders.
#[cfg(feature = "aravis")]
struct TrackingProjector {
    inner: Box<dyn lamina_drivers::Projector>,
    shown: std::sync::Arc<std::sync::Mutex<lamina_drivers::Pattern>>,
}

#[cfg(feature = "aravis")]
impl lamina_drivers::Projector for TrackingProjector {
    fn info(&self) -> lamina_drivers::DeviceInfo {
        self.inner.info()
    }

    fn resolution(&self) -> (u32, u32) {
        self.inner.resolution()
    }

    fn show(
        &mut self,
        pattern: &lamina_drivers::Pattern,
        timeout: std::time::Duration,
    ) -> lamina_drivers::Result<lamina_drivers::Shown> {
        let shown = self.inner.show(pattern, timeout)?;
        *self.shown.lock().unwrap_or_else(|p| p.into_inner()) = pattern.clone();
        Ok(shown)
    }

    fn can_show(&self, pattern: &lamina_drivers::Pattern) -> bool {
        self.inner.can_show(pattern)
    }

    fn blank(&mut self) -> lamina_drivers::Result<()> {
        self.inner.blank()?;
        *self.shown.lock().unwrap_or_else(|p| p.into_inner()) = lamina_drivers::Pattern::Black;
        Ok(())
    }
}

/// Opens a DLPC350/DLPC900 with the stored patterns and timing of
/// `[rig.dlp]`.
#[cfg(feature = "dlp-usb")]
fn open_dlp(selector: &Selector, config: &Config) -> Result<Box<dyn lamina_drivers::Projector>> {
    use lamina_driver_dlp::projector::device_info;
    use lamina_driver_dlp::usb::DlpFactory;
    use lamina_driver_dlp::{Controller, DlpProjector, PatternMap, ShowTiming, TriggerOut};

    let Some(controller) = Controller::from_backend(&selector.backend) else {
        bail!(
            "'{}' is not a DLP controller backend (dlpc350, dlpc900)",
            selector.backend
        );
    };
    let d = &config.rig.dlp;
    let map = match &d.patterns {
        Some(path) => {
            PatternMap::load(path).map_err(|e| anyhow::anyhow!("[rig.dlp] patterns: {e}"))?
        }
        None => {
            tracing::warn!(
                "[rig.dlp] patterns is not set: the {} can show black only, so captures will be refused; write the map with `lamina dlp patterns`",
                controller.backend()
            );
            PatternMap::assign(controller, controller.resolution(), &[])
                .map_err(|e| anyhow::anyhow!("{e}"))?
        }
    };
    let timing = ShowTiming {
        exposure_us: d.exposure_us,
        period_us: d.period_us,
        trigger_out: TriggerOut {
            invert: d.trigger_out_invert,
            rising_delay_us: d.trigger_out_rising_delay_us,
            falling_delay_us: d.trigger_out_falling_delay_us,
        },
        paces_camera: config.projector_paces_camera(),
    };
    let failed = |e: lamina_drivers::DriverError| {
        anyhow::anyhow!("opening projector '{selector}': {e} ({})", e.help())
    };
    let dlpc = DlpFactory::new(controller)
        .open_session(selector)
        .map_err(failed)?;
    let info = device_info(controller, dlpc.transport().id().to_string());
    tracing::info!(
        projector = %info.display_name(),
        stored = map.entries.len(),
        paces_camera = timing.paces_camera,
        "DLP projector showing stored patterns"
    );
    Ok(Box::new(
        DlpProjector::from_map(dlpc, info, &map, timing).map_err(failed)?,
    ))
}

#[cfg(not(feature = "dlp-usb"))]
fn open_dlp(selector: &Selector, _config: &Config) -> Result<Box<dyn lamina_drivers::Projector>> {
    bail!(
        "projector '{selector}' needs the DLP USB backend: rebuild with `cargo build --release --features dlp-usb`"
    )
}

/// A real projector in a simulated rig: each pattern goes to the device and
/// to the simulation (which the simulated camera renders); the projector
/// grid is the simulated scene's (its top-left corner on the device). When
/// the projector paces the camera, the wire from its trigger output to the
/// camera is simulated too: each shown pattern fires the simulated camera.
struct MirroredProjector {
    device: Box<dyn lamina_drivers::Projector>,
    sim: Box<dyn lamina_drivers::Projector>,
    trigger_wire: Option<Box<dyn lamina_drivers::TriggerController>>,
}

impl lamina_drivers::Projector for MirroredProjector {
    fn info(&self) -> lamina_drivers::DeviceInfo {
        self.device.info()
    }

    fn resolution(&self) -> (u32, u32) {
        self.sim.resolution()
    }

    fn show(
        &mut self,
        pattern: &lamina_drivers::Pattern,
        timeout: std::time::Duration,
    ) -> lamina_drivers::Result<lamina_drivers::Shown> {
        let shown = self.device.show(pattern, timeout)?;
        self.sim.show(pattern, timeout)?;
        if let Some(wire) = self.trigger_wire.as_mut() {
            wire.fire(timeout)?;
        }
        Ok(shown)
    }

    fn blank(&mut self) -> lamina_drivers::Result<()> {
        self.device.blank()?;
        self.sim.blank()
    }

    fn can_show(&self, pattern: &lamina_drivers::Pattern) -> bool {
        self.device.can_show(pattern)
    }
}
