//! Opens the rig the configuration names: the simulated one (`mock-hw`) or
//! real devices through the driver factories, each in a lease slot.

use anyhow::{Context, Result, bail};
use lamina_drivers::Slot;

use crate::config::Config;
use crate::daemon::Rig;

/// Opens the rig.
pub fn open(config: &Config) -> Result<Rig> {
    if !config.rig.mock {
        bail!(
            "real device backends (aravis, v4l, kms, x11, dlp) are not built into this lamina yet; run with --mock (or [rig] mock = true) for the simulated rig"
        );
    }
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
    mock(scene, faults)
}

/// The simulated rig of `scene` with `faults`.
pub fn mock(scene: lamina_mock_hw::MockScene, faults: Vec<lamina_mock_hw::Fault>) -> Result<Rig> {
    let medium = scene.medium;
    let rig = lamina_mock_hw::MockRig::new(scene, faults).context("building the simulated rig")?;
    let projector = rig.projector();
    let camera = rig.camera();
    let resolution = projector.resolution();
    let devices = vec![projector.info(), camera.info()];
    let truth = rig
        .truth()
        .iter()
        .map(|l| (l.depth_t, l.radiance.clone()))
        .collect();
    Ok(Rig {
        projector: Slot::new(devices[0].display_name(), projector),
        camera: Slot::new(devices[1].display_name(), camera),
        devices,
        resolution,
        medium,
        truth,
        kind: "mock",
    })
}
