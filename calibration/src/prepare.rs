//! The frames as the solver takes them: raw camera frames (the record, as
//! `lamina.capture/2` stores them) field-corrected and resampled onto the
//! projector grid with the calibration the manifest names, then
//! dark-subtracted by the capture's last dark frame. [`FramePrep`] is the
//! one place this happens: the daemon streams each verified frame through
//! it while it captures, and `lamina solve` runs the stored frames through
//! it ([`solver_frames`]), so both solve the same planes bit for bit.

use std::path::Path;

use lamina_capture::{
    ArtefactFile, ArtefactUse, CalibrationUse, CaptureDir, FrameKind, Manifest, dark_corrected,
};
use lamina_solver::Plane;
use lamina_solver::pattern::CheckerPattern;

use crate::artefact::Artefact;
use crate::error::{CalibrationError, Result};
use crate::{AlignmentFit, CaptureCorrection, Interpolation, ProjectorMap};

/// How a capture records an artefact it applied: id, date, file checksums.
pub fn artefact_use(artefact: &Artefact, detail: serde_json::Value) -> ArtefactUse {
    ArtefactUse {
        id: artefact.id.clone(),
        created: artefact.created.clone(),
        files: artefact
            .files
            .iter()
            .map(|f| ArtefactFile {
                name: f.name.clone(),
                sha256: f.sha256.clone(),
            })
            .collect(),
        detail,
    }
}

/// The interpolation's name in a manifest.
pub fn interpolation_name(i: Interpolation) -> String {
    serde_json::to_value(i)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default()
}

/// Loads the artefact `used` names from `calibrations`, checking that its
/// files are the ones the capture recorded.
fn load_used(used: &ArtefactUse, calibrations: &Path) -> Result<(Artefact, std::path::PathBuf)> {
    let dir = calibrations.join(&used.id);
    if !dir.join("calibration.json").is_file() {
        return Err(CalibrationError::MissingArtefact {
            id: used.id.clone(),
            dir: calibrations.to_path_buf(),
        });
    }
    let artefact = Artefact::load(&dir)?;
    for f in &used.files {
        if !artefact
            .files
            .iter()
            .any(|a| a.name == f.name && a.sha256 == f.sha256)
        {
            return Err(CalibrationError::Mismatch {
                id: used.id.clone(),
                reason: format!(
                    "its {} is not the one the capture was taken with (SHA-256 {})",
                    f.name, f.sha256
                ),
            });
        }
    }
    Ok((artefact, dir))
}

/// The correction `manifest` names, with its artefacts loaded from
/// `calibrations` (the data directory's `calibrations/`). A manifest of
/// frames on the grid (`lamina.capture/1`) needs none.
pub fn correction_for(manifest: &Manifest, calibrations: &Path) -> Result<CaptureCorrection> {
    let (Some(camera), Some(used)) = (&manifest.camera, &manifest.calibration) else {
        return Ok(CaptureCorrection::default());
    };
    correction_of(
        used,
        (camera.width, camera.height),
        (manifest.width, manifest.height),
        calibrations,
    )
}

/// The correction `used` describes, for `camera`-sized frames onto the
/// `grid`.
pub fn correction_of(
    used: &CalibrationUse,
    camera: (u32, u32),
    grid: (u32, u32),
    calibrations: &Path,
) -> Result<CaptureCorrection> {
    let interpolation: Interpolation = serde_json::from_value(serde_json::Value::String(
        used.interpolation.clone(),
    ))
    .map_err(|_| {
        CalibrationError::InvalidParameter(format!(
            "unknown interpolation '{}' in the manifest",
            used.interpolation
        ))
    })?;
    let mut correction = CaptureCorrection {
        interpolation,
        ..CaptureCorrection::default()
    };
    if let Some(align) = &used.align {
        let (a, dir) = load_used(align, calibrations)?;
        correction.map = Some(a.resampling_map(&dir)?);
    } else if used.nominal_resize {
        let nominal = AlignmentFit::nominal(camera, grid);
        correction.map = Some(ProjectorMap::from_fit(&nominal, None));
    }
    if let Some(field) = &used.field {
        let (a, dir) = load_used(field, calibrations)?;
        correction.field = Some(a.field_correction(&dir)?);
    }
    Ok(correction)
}

/// Prepares a capture's frames for the solver, in acquisition order.
#[derive(Debug, Clone)]
pub struct FramePrep {
    correction: CaptureCorrection,
    dark: Option<Plane>,
}

impl FramePrep {
    /// Preparation with `correction` (the default: frames already on the grid).
    pub fn new(correction: CaptureCorrection) -> Self {
        Self {
            correction,
            dark: None,
        }
    }

    /// Whether frames change on the way to the grid at all.
    pub fn is_active(&self) -> bool {
        self.correction.map.is_some() || self.correction.field.is_some()
    }

    /// A raw frame (camera counts as `f32`) on the projector grid:
    /// field-corrected per camera pixel, then resampled.
    pub fn to_grid(&self, raw: Plane) -> Result<Plane> {
        if !self.is_active() {
            return Ok(raw);
        }
        self.correction.to_projector_grid(raw)
    }

    /// Takes the next frame, on the grid: a dark frame is remembered (and
    /// subtracted from the pattern frames after it), a flat frame is
    /// recorded only, a pattern frame comes back as the solver takes it.
    pub fn accept(&mut self, kind: FrameKind, grid: Plane) -> Option<Plane> {
        match kind {
            FrameKind::Dark => {
                self.dark = Some(grid);
                None
            }
            FrameKind::Flat => None,
            FrameKind::Pattern => Some(dark_corrected(grid, self.dark.as_ref())),
        }
    }
}

/// The pattern frames of a stored capture as the solver takes them, in
/// manifest order, read one at a time: each raw frame through `prep`
/// ([`FramePrep::to_grid`], then [`FramePrep::accept`]). What the daemon
/// pushed into its pipeline while it took the capture.
pub fn solver_frames(
    dir: &CaptureDir,
    mut prep: FramePrep,
) -> impl Iterator<Item = Result<(CheckerPattern, Plane)>> + '_ {
    dir.manifest
        .frames
        .iter()
        .enumerate()
        .filter_map(move |(i, e)| {
            let grid = match dir.read_frame(i) {
                Ok(raw) => prep.to_grid(raw),
                Err(err) => return Some(Err(err.into())),
            };
            match grid {
                Ok(grid) => prep.accept(e.kind, grid).map(|p| Ok((e.pattern(), p))),
                Err(err) => Some(Err(err)),
            }
        })
}
