//! The device backends compiled into this `lamina`, as factories per role,
//! discovery across all of them (`lamina devices`, `GET /api/v1/devices`),
//! and the opening of a DLP projector with the stored-pattern map and
//! timing of `[rig.dlp]`.
//!
//! Each real backend lives in its own crate under `drivers/` behind a cargo
//! feature of the same name; a backend that was not compiled in is still
//! listed, as unusable, with the feature that would build it. Adding a
//! backend is one `#[cfg(feature = …)]` line in [`Backends::built_in`].

use lamina_drivers::{
    Camera, CameraFactory, DeviceRole, Discovery, DriverError, Projector, ProjectorFactory,
    ReferenceFactory, ReferenceTarget, Selector, Stage, StageFactory, TriggerController,
    TriggerFactory, Unusable,
};

/// Every backend this binary knows, by role.
#[derive(Default)]
pub struct Backends {
    /// Camera factories.
    pub cameras: Vec<Box<dyn CameraFactory>>,
    /// Projector factories.
    pub projectors: Vec<Box<dyn ProjectorFactory>>,
    /// Stage factories.
    pub stages: Vec<Box<dyn StageFactory>>,
    /// Trigger-controller factories.
    pub triggers: Vec<Box<dyn TriggerFactory>>,
    /// White-reference-target factories.
    pub references: Vec<Box<dyn ReferenceFactory>>,
    /// mm of painting per projector pixel, when the devices know it (the
    /// simulated painting); `[scan] mm_per_px` overrides it.
    pub mm_per_px: Option<f64>,
    /// Backends known to lamina but not compiled in: (role, backend, feature).
    pub missing: Vec<(DeviceRole, &'static str, &'static str)>,
}

/// Every real backend lamina has: (role, backend name, cargo feature).
pub const KNOWN: &[(DeviceRole, &str, &str)] = &[
    (DeviceRole::Camera, "aravis", "aravis"),
    (DeviceRole::Camera, "v4l", "v4l"),
    (DeviceRole::Projector, "kms", "kms"),
    (DeviceRole::Projector, "x11", "x11"),
    (DeviceRole::Projector, "dlpc350", "dlp-usb"),
    (DeviceRole::Projector, "dlpc900", "dlp-usb"),
    (DeviceRole::Trigger, "serial", "serial"),
    (DeviceRole::Stage, "grbl", "grbl"),
];

impl Backends {
    /// The real backends compiled into this binary.
    pub fn built_in() -> Self {
        #[allow(unused_mut)]
        let mut b = Self::default();
        // One line per backend crate, behind its feature:
        // #[cfg(feature = "aravis")]
        // b.cameras.push(Box::new(lamina_driver_aravis::AravisFactory::new()));
        #[cfg(feature = "v4l")]
        b.cameras
            .push(Box::new(lamina_driver_v4l::V4lFactory::new()));
        #[cfg(feature = "serial")]
        b.triggers
            .push(Box::new(lamina_driver_serial::SerialTriggerFactory::new()));
        #[cfg(feature = "grbl")]
        b.stages
            .push(Box::new(lamina_driver_grbl::GrblStageFactory::new()));
        #[cfg(feature = "dlp-usb")]
        b.projectors.extend(lamina_driver_dlp::usb::factories());
        #[cfg(feature = "kms")]
        b.projectors
            .push(Box::new(lamina_driver_display::KmsFactory::new()));
        #[cfg(feature = "x11")]
        b.projectors
            .push(Box::new(lamina_driver_display::X11Factory::new()));
        #[cfg(feature = "aravis")]
        b.cameras
            .push(Box::new(lamina_driver_aravis::AravisFactory::new()));
        b.note_missing();
        b
    }

    /// Records every [`KNOWN`] backend that no factory serves.
    fn note_missing(&mut self) {
        let present: Vec<(DeviceRole, &str)> = self
            .cameras
            .iter()
            .map(|f| (DeviceRole::Camera, f.backend()))
            .chain(
                self.projectors
                    .iter()
                    .map(|f| (DeviceRole::Projector, f.backend())),
            )
            .chain(self.stages.iter().map(|f| (DeviceRole::Stage, f.backend())))
            .chain(
                self.triggers
                    .iter()
                    .map(|f| (DeviceRole::Trigger, f.backend())),
            )
            .chain(
                self.references
                    .iter()
                    .map(|f| (DeviceRole::Reference, f.backend())),
            )
            .collect();
        self.missing = KNOWN
            .iter()
            .filter(|(role, name, _)| !present.contains(&(*role, *name)))
            .copied()
            .collect();
    }

    /// Asks every backend what it sees; backends not compiled in are listed
    /// as unusable with the feature that builds them.
    pub fn discover(&self) -> Vec<Discovery> {
        let mut out: Vec<Discovery> = Vec::new();
        out.extend(self.cameras.iter().map(|f| f.discover()));
        out.extend(self.projectors.iter().map(|f| f.discover()));
        out.extend(self.stages.iter().map(|f| f.discover()));
        out.extend(self.triggers.iter().map(|f| f.discover()));
        out.extend(self.references.iter().map(|f| f.discover()));
        for (role, backend, feature) in &self.missing {
            out.push(Discovery {
                role: *role,
                backend: backend.to_string(),
                devices: Vec::new(),
                unusable: vec![Unusable {
                    what: backend.to_string(),
                    error: "backend_not_built".into(),
                    message: format!("the {backend} backend is not built into this lamina"),
                    help: format!("rebuild with `cargo build --release --features {feature}`"),
                }],
            });
        }
        out
    }

    fn not_built(&self, role: DeviceRole, selector: &Selector) -> DriverError {
        let known = self
            .missing
            .iter()
            .find(|(r, b, _)| *r == role && *b == selector.backend);
        DriverError::BadSelector {
            selector: selector.to_string(),
            reason: match known {
                Some((_, b, feature)) => {
                    format!("the {b} backend is not built in (rebuild with --features {feature})")
                }
                None => format!("no {} backend named '{}'", role.as_str(), selector.backend),
            },
        }
    }

    /// Opens the camera `selector` names.
    pub fn open_camera(&self, selector: &Selector) -> lamina_drivers::Result<Box<dyn Camera>> {
        match self
            .cameras
            .iter()
            .find(|f| f.backend() == selector.backend)
        {
            Some(f) => f.open(selector),
            None => Err(self.not_built(DeviceRole::Camera, selector)),
        }
    }

    /// Opens the projector `selector` names.
    pub fn open_projector(
        &self,
        selector: &Selector,
    ) -> lamina_drivers::Result<Box<dyn Projector>> {
        match self
            .projectors
            .iter()
            .find(|f| f.backend() == selector.backend)
        {
            Some(f) => f.open(selector),
            None => Err(self.not_built(DeviceRole::Projector, selector)),
        }
    }

    /// Opens the stage `selector` names.
    pub fn open_stage(&self, selector: &Selector) -> lamina_drivers::Result<Box<dyn Stage>> {
        match self.stages.iter().find(|f| f.backend() == selector.backend) {
            Some(f) => f.open(selector),
            None => Err(self.not_built(DeviceRole::Stage, selector)),
        }
    }

    /// Opens the trigger controller `selector` names.
    pub fn open_trigger(
        &self,
        selector: &Selector,
    ) -> lamina_drivers::Result<Box<dyn TriggerController>> {
        match self
            .triggers
            .iter()
            .find(|f| f.backend() == selector.backend)
        {
            Some(f) => f.open(selector),
            None => Err(self.not_built(DeviceRole::Trigger, selector)),
        }
    }
}

impl Backends {
    /// Opens the white reference target `selector` names.
    pub fn open_reference(
        &self,
        selector: &Selector,
    ) -> lamina_drivers::Result<Box<dyn ReferenceTarget>> {
        match self
            .references
            .iter()
            .find(|f| f.backend() == selector.backend)
        {
            Some(f) => f.open(selector),
            None => Err(self.not_built(DeviceRole::Reference, selector)),
        }
    }
}

/// Opens a DLPC350/DLPC900 with the stored patterns and timing of
/// `[rig.dlp]`.
#[cfg(feature = "dlp-usb")]
pub fn open_dlp(
    selector: &Selector,
    config: &crate::config::Config,
) -> anyhow::Result<Box<dyn lamina_drivers::Projector>> {
    use lamina_driver_dlp::projector::device_info;
    use lamina_driver_dlp::usb::DlpFactory;
    use lamina_driver_dlp::{Controller, DlpProjector, PatternMap, ShowTiming, TriggerOut};

    let Some(controller) = Controller::from_backend(&selector.backend) else {
        anyhow::bail!(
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
pub fn open_dlp(
    selector: &Selector,
    _config: &crate::config::Config,
) -> anyhow::Result<Box<dyn lamina_drivers::Projector>> {
    anyhow::bail!(
        "projector '{selector}' needs the DLP USB backend: rebuild with `cargo build --release --features dlp-usb`"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_known_backend_is_either_built_or_listed_as_missing() {
        let b = Backends::built_in();
        let found = b.discover();
        for (role, backend, _) in KNOWN {
            assert!(
                found
                    .iter()
                    .any(|d| d.role == *role && d.backend == *backend),
                "{backend} missing from discovery"
            );
        }
        for (role, backend, feature) in &b.missing {
            let d = found
                .iter()
                .find(|d| d.role == *role && d.backend == *backend)
                .unwrap();
            assert_eq!(d.unusable[0].error, "backend_not_built");
            assert!(d.unusable[0].help.contains(feature));
        }
    }

    #[test]
    fn opening_an_unknown_backend_names_it() {
        let b = Backends::built_in();
        let e = b
            .open_camera(&"nosuch:serial=1".parse().unwrap())
            .err()
            .unwrap();
        assert_eq!(e.code(), "device_bad_selector");
        assert!(e.to_string().contains("no camera backend named 'nosuch'"));
    }
}
