//! The backends of the simulated rig (`[rig] mock = true`, `--mock`): the
//! `mock` backend of every role, built over one [`MockRig`] from the
//! `[rig] mock_*` keys. [`crate::rig::open`] opens them through the same
//! factories and selectors as real devices, so the daemon does not know it
//! drives a simulation: the ground truth reaches the capture's manifest
//! through [`lamina_drivers::Camera::known_scene`], and the white
//! calibration target through the `mock` [`lamina_drivers::ReferenceTarget`].
//!
//! Two compositions for bring-up and tests live here too: the aravis
//! camera backend against Aravis's fake GigE Vision camera rendering the
//! scene (`mock_camera = "aravis-fake"`), a real DLP projector mirrored
//! into the simulation (`mock_projector = "dlpc350"`), and a real stage
//! (the GRBL backend, against a controller or `lamina-grbl-sim`) carrying
//! the simulated camera's window over the painting (`mock_stage =
//! "grbl:path=…"`).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use lamina_drivers::{
    Camera, CameraFactory, DeviceInfo, DeviceRole, DriverError, Pattern, Projector,
    ProjectorFactory, Selector, Shown, TriggerController,
};
use lamina_mock_hw::{MockFactory, MockRig};

use crate::config::{Config, TRIGGER_FROM_PROJECTOR};
use crate::devices::Backends;

/// The selector of every simulated device.
pub const SELECTOR: &str = lamina_mock_hw::BACKEND;

/// The `mock` backends of the simulated rig `config` describes.
pub fn backends(config: &Config) -> Result<Backends> {
    let scene = match &config.rig.mock_scene {
        Some(path) => lamina_mock_hw::MockScene::from_toml_file(path)
            .with_context(|| format!("mock scene {}", path.display()))?,
        // The built-in painting, several fields of view wide: captures see
        // the window under the stage, and a scan runs with no files.
        None => lamina_mock_hw::MockScene::builtin_painting(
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
        ("reference", &config.rig.reference),
    ] {
        if let Some(s) = sel
            && s != SELECTOR
            && !(what == "trigger" && s == TRIGGER_FROM_PROJECTOR)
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
    let sim = MockRig::new(scene, rig_faults).context("building the simulated rig")?;
    over(sim, config, &camera_faults)
}

/// The `mock` backends over `sim`, composed as `config`'s `[rig] mock_*`
/// keys ask (`camera_faults`: the `drop` faults of the aravis fake camera).
pub fn over(
    sim: MockRig,
    config: &Config,
    camera_faults: &[lamina_mock_hw::Fault],
) -> Result<Backends> {
    let aravis_fake = config.rig.mock_camera == "aravis-fake";
    if let Some(dir) = &config.rig.mock_tap {
        sim.set_tap(dir.clone())
            .with_context(|| format!("mock camera tap {}", dir.display()))?;
    }
    let mock = MockFactory::new(sim.clone());
    let mut b = Backends {
        mm_per_px: sim.scene().mm_per_px(),
        ..Backends::default()
    };
    if config.rig.mock_stage == crate::config::NO_STAGE {
        // No stage: `rig::open` asks for none.
    } else if config.rig.mock_stage == "mock" {
        b.stages.push(Box::new(mock.clone()));
    } else {
        let sel: Selector = config
            .rig
            .mock_stage
            .parse()
            .map_err(|e| anyhow::anyhow!("[rig] mock_stage: {e}"))?;
        b.stages.push(Box::new(WindowedStageFactory {
            real: crate::devices::Backends::built_in(),
            selector: sel,
            window: sim.window(),
        }));
    }
    b.triggers.push(Box::new(mock.clone()));
    b.references.push(Box::new(mock.clone()));
    if config.rig.mock_projector != "mock" {
        let sel: Selector = config
            .rig
            .mock_projector
            .parse()
            .map_err(|e| anyhow::anyhow!("[rig] mock_projector: {e}"))?;
        let device = crate::devices::open_dlp(&sel, config)?;
        tracing::info!(projector = %device.info().display_name(), "simulated rig with a real projector: patterns go to it and to the simulation");
        b.projectors.push(Box::new(MirroredFactory {
            device: Mutex::new(Some(device)),
            sim: sim.clone(),
            paces: config.projector_paces_camera(),
        }));
        b.cameras.push(Box::new(mock));
    } else if aravis_fake {
        let shown = Arc::new(Mutex::new(Pattern::Black));
        b.projectors.push(Box::new(TrackingFactory {
            sim: sim.clone(),
            shown: shown.clone(),
        }));
        b.cameras.push(Box::new(FakeGigeFactory {
            sim,
            shown,
            drop_frames: camera_faults.iter().map(|f| f.at_frame).collect(),
        }));
    } else {
        b.projectors.push(Box::new(mock.clone()));
        b.cameras.push(Box::new(mock));
    }
    Ok(b)
}

/// The `mock` stage of a simulated rig whose stage is real
/// (`[rig] mock_stage`): it opens the real one and moves the simulated
/// camera's window to where the real stage reports it arrived.
struct WindowedStageFactory {
    real: Backends,
    selector: Selector,
    window: lamina_mock_hw::WindowHandle,
}

impl lamina_drivers::StageFactory for WindowedStageFactory {
    fn backend(&self) -> &'static str {
        SELECTOR
    }
    fn list(&self) -> lamina_drivers::Result<Vec<DeviceInfo>> {
        Ok(vec![lamina_mock_hw::info(DeviceRole::Stage)])
    }
    fn open(&self, _selector: &Selector) -> lamina_drivers::Result<Box<dyn lamina_drivers::Stage>> {
        let inner = self.real.open_stage(&self.selector)?;
        Ok(Box::new(WindowedStage {
            inner,
            window: self.window.clone(),
        }))
    }
}

/// A real stage over the simulated painting: each position it reports
/// after homing or a move is where the simulated camera looks (the
/// stage's frame is the painting's, in mm).
struct WindowedStage {
    inner: Box<dyn lamina_drivers::Stage>,
    window: lamina_mock_hw::WindowHandle,
}

impl WindowedStage {
    fn arrived(&self, p: lamina_drivers::Position) -> lamina_drivers::Position {
        self.window.set_position_mm(p.xy_mm);
        p
    }
}

impl lamina_drivers::Stage for WindowedStage {
    fn info(&self) -> DeviceInfo {
        self.inner.info()
    }
    fn home(&mut self) -> lamina_drivers::Result<lamina_drivers::Position> {
        let p = self.inner.home()?;
        Ok(self.arrived(p))
    }
    fn move_to(&mut self, xy_mm: [f64; 2]) -> lamina_drivers::Result<lamina_drivers::Position> {
        let p = self.inner.move_to(xy_mm)?;
        Ok(self.arrived(p))
    }
    fn position(&mut self) -> lamina_drivers::Result<lamina_drivers::Position> {
        self.inner.position()
    }
    fn status(&mut self) -> lamina_drivers::Result<lamina_drivers::StageStatus> {
        self.inner.status()
    }
    fn stop(&mut self) -> lamina_drivers::Result<()> {
        self.inner.stop()
    }
    fn unlock(&mut self) -> lamina_drivers::Result<()> {
        self.inner.unlock()
    }
    fn limits(&self) -> Option<lamina_drivers::StageLimits> {
        self.inner.limits()
    }
}

/// A factory that holds one opened device hands it out once.
fn taken(role: DeviceRole) -> DriverError {
    DriverError::Busy {
        device: format!("the simulated rig's {}", role.as_str()),
        holder: "the rig opened at start".into(),
        waited: Duration::ZERO,
    }
}

/// Opens the real DLP projector wrapped so the simulation sees each
/// pattern too ([`MirroredProjector`]).
struct MirroredFactory {
    device: Mutex<Option<Box<dyn Projector>>>,
    sim: MockRig,
    paces: bool,
}

impl ProjectorFactory for MirroredFactory {
    fn backend(&self) -> &'static str {
        SELECTOR
    }
    fn list(&self) -> lamina_drivers::Result<Vec<DeviceInfo>> {
        Ok(vec![lamina_mock_hw::info(DeviceRole::Projector)])
    }
    fn open(&self, _selector: &Selector) -> lamina_drivers::Result<Box<dyn Projector>> {
        let device = self
            .device
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
            .ok_or_else(|| taken(DeviceRole::Projector))?;
        Ok(Box::new(MirroredProjector {
            device,
            sim: self.sim.projector(),
            trigger_wire: self.paces.then(|| self.sim.trigger()),
        }))
    }
}

/// A real projector in a simulated rig: each pattern goes to the device and
/// to the simulation (which the simulated camera renders); the projector
/// grid is the simulated scene's (its top-left corner on the device). When
/// the projector paces the camera, the wire from its trigger output to the
/// camera is simulated too: each shown pattern fires the simulated camera.
struct MirroredProjector {
    device: Box<dyn Projector>,
    sim: Box<dyn Projector>,
    trigger_wire: Option<Box<dyn TriggerController>>,
}

impl Projector for MirroredProjector {
    fn info(&self) -> DeviceInfo {
        self.device.info()
    }

    fn resolution(&self) -> (u32, u32) {
        self.sim.resolution()
    }

    fn show(&mut self, pattern: &Pattern, timeout: Duration) -> lamina_drivers::Result<Shown> {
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

    fn can_show(&self, pattern: &Pattern) -> bool {
        self.device.can_show(pattern)
    }
}

/// The mock projector, recording what it shows for the fake GigE camera.
struct TrackingFactory {
    sim: MockRig,
    shown: Arc<Mutex<Pattern>>,
}

impl ProjectorFactory for TrackingFactory {
    fn backend(&self) -> &'static str {
        SELECTOR
    }
    fn list(&self) -> lamina_drivers::Result<Vec<DeviceInfo>> {
        Ok(vec![lamina_mock_hw::info(DeviceRole::Projector)])
    }
    fn open(&self, _selector: &Selector) -> lamina_drivers::Result<Box<dyn Projector>> {
        Ok(Box::new(TrackingProjector {
            inner: self.sim.projector(),
            shown: self.shown.clone(),
        }))
    }
}

/// A projector that records the pattern on the mirror once `show` (or
/// `blank`) returned: what the fake camera renders.
struct TrackingProjector {
    inner: Box<dyn Projector>,
    shown: Arc<Mutex<Pattern>>,
}

impl Projector for TrackingProjector {
    fn info(&self) -> DeviceInfo {
        self.inner.info()
    }

    fn resolution(&self) -> (u32, u32) {
        self.inner.resolution()
    }

    fn show(&mut self, pattern: &Pattern, timeout: Duration) -> lamina_drivers::Result<Shown> {
        let shown = self.inner.show(pattern, timeout)?;
        *self.shown.lock().unwrap_or_else(|p| p.into_inner()) = pattern.clone();
        Ok(shown)
    }

    fn can_show(&self, pattern: &Pattern) -> bool {
        self.inner.can_show(pattern)
    }

    fn blank(&mut self) -> lamina_drivers::Result<()> {
        self.inner.blank()?;
        *self.shown.lock().unwrap_or_else(|p| p.into_inner()) = Pattern::Black;
        Ok(())
    }
}

/// The aravis camera backend talking to an in-process fake GigE Vision
/// camera on 127.0.0.1, whose frames are the scene under the pattern the
/// mock projector shows (through the mock sensor model); `drop` faults lose
/// a frame's packets.
///
/// The projector records each pattern once `show` has returned: the
/// sequencer only triggers after that, and the fake fills a frame on a
/// later tick of its own thread than the trigger's acknowledgement, so
/// every frame shows its own pattern (no lag).
struct FakeGigeFactory {
    sim: MockRig,
    shown: Arc<Mutex<Pattern>>,
    drop_frames: Vec<u64>,
}

impl CameraFactory for FakeGigeFactory {
    fn backend(&self) -> &'static str {
        SELECTOR
    }
    fn list(&self) -> lamina_drivers::Result<Vec<DeviceInfo>> {
        Ok(vec![lamina_mock_hw::info(DeviceRole::Camera)])
    }
    fn open(&self, _selector: &Selector) -> lamina_drivers::Result<Box<dyn Camera>> {
        let camera = open_fake_gige(&self.sim, &self.shown, &self.drop_frames)?;
        Ok(Box::new(SceneCamera {
            inner: camera,
            sim: self.sim.clone(),
        }))
    }
}

#[cfg(feature = "aravis")]
fn open_fake_gige(
    sim: &MockRig,
    shown: &Arc<Mutex<Pattern>>,
    drop_frames: &[u64],
) -> lamina_drivers::Result<Box<dyn Camera>> {
    use lamina_driver_aravis::fake::{FakeGigeCamera, FakeOptions, FillRequest};

    let (width, height) = sim.scene().size();
    let adc_bits = u32::from(sim.scene().camera.adc_bits);
    let render = sim.clone();
    let shown = shown.clone();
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
            drop_frames: drop_frames.to_vec(),
            ..FakeOptions::default()
        },
        fill,
    )?;
    let camera = fake.into_camera()?;
    tracing::info!(camera = %camera.info().display_name(), "simulated rig with the aravis camera backend against the fake GigE camera on 127.0.0.1");
    Ok(Box::new(camera))
}

#[cfg(not(feature = "aravis"))]
fn open_fake_gige(
    _sim: &MockRig,
    _shown: &Arc<Mutex<Pattern>>,
    _drop_frames: &[u64],
) -> lamina_drivers::Result<Box<dyn Camera>> {
    Err(DriverError::Unsupported {
        device: "the simulated rig's camera".into(),
        what: "mock_camera = 'aravis-fake' without the aravis backend (rebuild with --features aravis)"
            .into(),
    })
}

/// A real camera backend looking at the simulated scene: it reports the
/// scene as the mock camera would.
struct SceneCamera {
    inner: Box<dyn Camera>,
    sim: MockRig,
}

impl Camera for SceneCamera {
    fn info(&self) -> DeviceInfo {
        self.inner.info()
    }
    fn configure(
        &mut self,
        config: &lamina_drivers::CameraConfig,
    ) -> lamina_drivers::Result<lamina_drivers::CameraMode> {
        self.inner.configure(config)
    }
    fn start(&mut self, trigger: lamina_drivers::TriggerMode) -> lamina_drivers::Result<()> {
        self.inner.start(trigger)
    }
    fn trigger(&mut self) -> lamina_drivers::Result<()> {
        self.inner.trigger()
    }
    fn grab(&mut self, timeout: Duration) -> lamina_drivers::Result<lamina_drivers::Frame> {
        self.inner.grab(timeout)
    }
    fn stop(&mut self) -> lamina_drivers::Result<()> {
        self.inner.stop()
    }
    fn known_scene(&self) -> Option<lamina_drivers::KnownScene> {
        // The window of the painting under the stage (None behind the
        // white target).
        self.sim.known_scene()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_simulated_rig_opens_through_the_factories_like_a_real_one() {
        let mut config = Config::default();
        config.rig.mock = true;
        config.rig.stage = Some("mock".into());
        let rig = crate::rig::open(&config).unwrap();
        let roles: Vec<DeviceRole> = rig.devices.iter().map(|d| d.role).collect();
        assert_eq!(
            roles,
            [
                DeviceRole::Projector,
                DeviceRole::Camera,
                DeviceRole::Stage,
                DeviceRole::Reference
            ]
        );
        assert!(rig.devices.iter().all(|d| d.backend == "mock"));
        assert!(rig.reference.is_some() && rig.trigger.is_none());
        // The medium is the scene's, as its camera reports it.
        let scene = lamina_mock_hw::MockScene::builtin(
            lamina_mock_hw::BUILTIN_SIZE,
            lamina_mock_hw::BUILTIN_SIZE,
        );
        assert_eq!(rig.medium, scene.medium);
        assert_eq!(rig.kind, "mock");
        // A real device in a simulated rig is refused, naming the key.
        config.rig.camera = Some("v4l:path=/dev/video0".into());
        let e = crate::rig::open(&config).err().unwrap().to_string();
        assert!(e.contains("camera = 'v4l:path=/dev/video0'"), "{e}");
    }

    #[test]
    fn the_daemon_core_does_not_know_the_simulation() {
        // Only this module, the configuration's validation of the mock_*
        // keys and the benchmark commands name the simulated rig's crate
        // (test modules, `tests.rs`, build simulated rigs of their own).
        let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let mut stack = vec![src.clone()];
        let mut named = Vec::new();
        while let Some(dir) = stack.pop() {
            for e in std::fs::read_dir(&dir).unwrap().flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else if !p.ends_with("tests.rs")
                    && std::fs::read_to_string(&p)
                        .unwrap()
                        .contains(concat!("lamina_", "mock_hw"))
                {
                    named.push(p.strip_prefix(&src).unwrap().display().to_string());
                }
            }
        }
        named.sort();
        assert_eq!(
            named,
            [
                "cmd/bench.rs",
                "cmd/bench_capture.rs",
                "cmd/bench_scan.rs",
                "config.rs",
                "simulated.rs"
            ],
            "the daemon drives the simulated rig through the factories only"
        );
    }
}
