//! # lamina-calibration
//!
//! Measures how a coaxial projector-camera rig departs from the paper's
//! assumption that camera pixel `c` and projector pixel `c` coincide, and
//! undoes it for every capture. Pure: no devices and no I/O beyond reading
//! and writing its own artefacts. The procedures ([`procedure`]) see the
//! rig through [`procedure::Exposures`]; the daemon's rig thread projects
//! the patterns and grabs (and verifies) the frames.
//!
//! * **Alignment** ([`patterns`], [`fit`], [`map`]): Gray-code plus
//!   phase-shift patterns along both projector axes, with inverses
//!   ([`CodeSet`]), decoded to a sub-pixel projector coordinate per camera
//!   pixel with shadow and low-contrast masks ([`Decoded`]); a homography
//!   plus a smooth polynomial residual fitted to them ([`AlignmentFit`],
//!   [`ResidualStats`]); inverted once into a per-projector-pixel camera
//!   coordinate ([`ProjectorMap`]) that resamples each camera frame onto
//!   the projector grid.
//! * **Field** ([`field`]): dark frames (projector black) and flat frames
//!   (projector white on a uniform target) give a per-pixel offset and
//!   gain ([`FieldCorrection`]), applied before resampling.
//! * **Response** ([`response`]): projector and camera ramps; warns when the
//!   projector's gamma is not 1 or the camera saturates.
//! * **Drift** ([`drift`]): a few phase patterns compared with the stored
//!   map ([`DriftCheck`]); over the threshold (0.3 projector px by default)
//!   the daemon refuses to scan.
//! * **Artefacts** ([`artefact`]): versioned, checksummed directories
//!   (`lamina.calibration/1`) that name their rig, devices and resolutions;
//!   a corrupt or mismatched one is rejected with a clear error.
//!
//! [`CaptureCorrection`] is what a capture applies to each camera frame:
//! field correction at the camera's resolution, then resampling.
//!
//! ```
//! use lamina_calibration::{AlignmentFit, CaptureCorrection, Interpolation, ProjectorMap};
//! use lamina_solver::Plane;
//!
//! // A camera of twice the projector's resolution, perfectly centred.
//! let fit = AlignmentFit::nominal((64, 48), (32, 24));
//! let correction = CaptureCorrection {
//!     field: None,
//!     map: Some(ProjectorMap::from_fit(&fit, None)),
//!     interpolation: Interpolation::Bicubic,
//! };
//! let camera = Plane::filled(64, 48, 100.0);
//! let on_grid = correction.to_projector_grid(camera).unwrap();
//! assert_eq!((on_grid.width, on_grid.height), (32, 24));
//! assert!((on_grid.get(10, 10) - 100.0).abs() < 1e-3);
//! ```

pub mod artefact;
pub mod drift;
mod error;
pub mod field;
pub mod fit;
pub mod map;
pub mod patterns;
pub mod prepare;
pub mod procedure;
pub mod response;

pub use artefact::{Artefact, ArtefactKind, RigIdentity};
pub use drift::{DEFAULT_THRESHOLD_PX, DriftCheck, DriftReport};
pub use error::{CalibrationError, Result};
pub use field::{FieldCorrection, FieldStats};
pub use fit::{AlignmentFit, FitOptions, ResidualStats};
pub use map::{Interpolation, ProjectorMap};
pub use patterns::{CodeOptions, CodePattern, CodeSet, DecodeStats, Decoded};
pub use prepare::{FramePrep, correction_for, solver_frames};
pub use response::{ResponseLimits, ResponseReport};

use lamina_drivers::{Frame, Pattern};
use lamina_solver::Plane;

/// A camera frame as `f32` counts.
pub fn frame_plane(frame: &Frame) -> Plane {
    Plane {
        width: frame.width as usize,
        height: frame.height as usize,
        data: frame.pixels.iter().map(|&v| f32::from(v)).collect(),
    }
}

/// A calibration pattern as what the projector shows.
pub fn raster(pattern: &CodePattern, width: u32, height: u32) -> Pattern {
    Pattern::Raster {
        width,
        height,
        pixels: std::sync::Arc::from(pattern.pixels.as_slice()),
    }
}

/// Everything an alignment measures, from the frames of a [`CodeSet`].
#[derive(Clone, Debug)]
pub struct Alignment {
    /// The decoded correspondences.
    pub decoded: Decoded,
    /// The fitted map.
    pub fit: AlignmentFit,
    /// Its residuals.
    pub residuals: ResidualStats,
    /// The map inverted onto the projector grid.
    pub map: ProjectorMap,
}

/// Decodes `frames` (in `set`'s order), fits the map and inverts it.
pub fn align(set: &CodeSet, frames: &[Plane], options: &FitOptions) -> Result<Alignment> {
    let decoded = set.decode(frames)?;
    let (fit, residuals) = fit::fit(&decoded, (set.width, set.height), options)?;
    let map = ProjectorMap::from_fit(&fit, Some(&decoded));
    Ok(Alignment {
        decoded,
        fit,
        residuals,
        map,
    })
}

/// What a capture does to each camera frame before verification and
/// separation: dark/flat correction at the camera's resolution, then
/// resampling onto the projector grid. With neither, frames pass unchanged
/// (a rig whose camera is the projector grid).
#[derive(Clone, Debug, Default)]
pub struct CaptureCorrection {
    /// Dark and flat field.
    pub field: Option<FieldCorrection>,
    /// The alignment's projector map.
    pub map: Option<ProjectorMap>,
    /// How the map reads the camera frame.
    pub interpolation: Interpolation,
}

impl CaptureCorrection {
    /// The camera frame on the projector grid.
    pub fn to_projector_grid(&self, mut camera: Plane) -> Result<Plane> {
        if let Some(f) = &self.field {
            f.apply(&mut camera)?;
        }
        match &self.map {
            Some(m) => m.resample(&camera, self.interpolation),
            None => Ok(camera),
        }
    }
}
