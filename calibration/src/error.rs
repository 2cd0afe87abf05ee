//! [`CalibrationError`]: what can go wrong measuring, fitting, storing and
//! loading a calibration, each with a stable code and operator help.

use std::path::PathBuf;

/// Result with a [`CalibrationError`].
pub type Result<T, E = CalibrationError> = std::result::Result<T, E>;

/// A calibration that cannot be measured, fitted or used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CalibrationError {
    /// A parameter is out of range.
    #[error("invalid calibration parameter: {0}")]
    InvalidParameter(String),
    /// Too few usable correspondences (shadow, no target, blur).
    #[error("not enough decoded pixels: {0}")]
    NotEnoughData(String),
    /// The fit did not converge or is degenerate.
    #[error("the alignment fit failed: {0}")]
    FitFailed(String),
    /// Reading or writing an artefact failed.
    #[error("calibration artefact {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// The artefact is damaged (bad JSON, wrong format version, checksum).
    #[error("calibration artefact {} is corrupt: {reason}", path.display())]
    Corrupt {
        /// The file or directory.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A capture's frames could not be read.
    #[error(transparent)]
    Capture(#[from] lamina_capture::CaptureError),
    /// A device failed during the calibration.
    #[error(transparent)]
    Device(#[from] lamina_drivers::DriverError),
    /// A capture names an artefact that is not in the calibrations
    /// directory searched.
    #[error("capture needs calibration {id}, which is not in {}", dir.display())]
    MissingArtefact {
        /// The artefact's id.
        id: String,
        /// The calibrations directory searched.
        dir: PathBuf,
    },
    /// The artefact was made on another rig or at other resolutions.
    #[error("calibration {id} does not match this rig: {reason}")]
    Mismatch {
        /// The artefact's id.
        id: String,
        /// What differs.
        reason: String,
    },
}

impl CalibrationError {
    /// Stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            Self::InvalidParameter(_) => "calibration_invalid_parameter",
            Self::NotEnoughData(_) => "calibration_not_enough_data",
            Self::FitFailed(_) => "calibration_fit_failed",
            Self::Io { .. } => "calibration_io",
            Self::Corrupt { .. } => "calibration_corrupt",
            Self::Mismatch { .. } => "calibration_mismatch",
            Self::MissingArtefact { .. } => "calibration_missing",
            Self::Device(e) => e.code(),
            Self::Capture(e) => e.code(),
        }
    }

    /// What the operator can do about it.
    pub fn help(&self) -> &str {
        match self {
            Self::InvalidParameter(_) => "change the value the message names",
            Self::NotEnoughData(_) => {
                "put a matte white target in front of the rig, check that the projector lights it and the exposure does not saturate, then run `lamina calibrate align` again"
            }
            Self::FitFailed(_) => {
                "check the target is flat and fills the camera view, then run `lamina calibrate align` again"
            }
            Self::Io { .. } => "check the data directory's permissions and free space",
            Self::Corrupt { .. } => {
                "the artefact cannot be used; run `lamina calibrate align` (or `field`) again to make a new one"
            }
            Self::Device(e) => e.help(),
            Self::Capture(e) => e.help(),
            Self::MissingArtefact { .. } => {
                "solve it where its calibrations are: `lamina solve DIR --calibrations <data dir>/calibrations` (the daemon's data directory holds every artefact it used)"
            }
            Self::Mismatch { .. } => {
                "calibrate this rig (`lamina calibrate align`); an artefact only fits the rig, devices and resolutions it was made with"
            }
        }
    }
}
