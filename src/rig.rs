//! Opens the rig the configuration names: the simulated one (`mock-hw`) or
//! real devices through the backend factories of [`crate::devices`], each in
//! a lease slot.

use anyhow::{Context, Result, bail};
use lamina_drivers::{Selector, Slot};

use crate::config::Config;
use crate::daemon::Rig;
use crate::devices::Backends;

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
    let projector = backends
        .open_projector(&projector_sel)
        .map_err(|e| opened("projector", &projector_sel, e))?;
    let camera = backends
        .open_camera(&camera_sel)
        .map_err(|e| opened("camera", &camera_sel, e))?;
    let trigger = match selector("trigger", &config.rig.trigger)? {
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
        {
            bail!(
                "[rig] mock = true but {what} = '{s}': the simulated rig's devices are all 'mock' (set mock = false for real devices)"
            );
        }
    }
    let mut rig = mock(scene, faults)?;
    let sim = rig.sim.take().expect("a mock rig keeps its simulation");
    if config.rig.trigger.is_some() {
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
