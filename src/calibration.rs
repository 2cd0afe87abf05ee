//! The daemon's calibrations: the artefacts under `<data_dir>/calibrations/`
//! (see `lamina_calibration::artefact`), the current alignment and field
//! that captures apply, running a calibration on the leased rig
//! (`POST /api/v1/calibrations`), and the rule that refuses a capture on a
//! rig that needs an alignment and has none.
//!
//! At start the newest artefact of each kind that loads and matches this
//! rig (kind, devices, camera and projector resolution) becomes current;
//! the others are listed with the reason they were rejected. A calibration
//! is a job on the rig thread (`sequencer::calibrate`), queued with the
//! captures, so it never overlaps one; its frames come through the same
//! lockstep loop.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use lamina_calibration::prepare;
use lamina_calibration::procedure::{self, Exposures};
use lamina_calibration::{
    Artefact, ArtefactKind, CalibrationError, CaptureCorrection, CodeOptions, FieldCorrection,
    FitOptions, ProjectorMap, ResponseLimits, RigIdentity,
};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::config::{CalibrationConfig, RequireCalibration};
use crate::rig::Rig;

/// Data-directory folder of the artefacts.
pub const DIR: &str = "calibrations";

/// Frames averaged per dark and flat of a field calibration by default.
pub const DEFAULT_FIELD_FRAMES: usize = 16;
/// The most frames a field calibration averages.
pub const MAX_FIELD_FRAMES: usize = 256;

/// `POST /api/v1/calibrations`.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationRequest {
    /// `align`, `field`, `response` or `drift`.
    #[schema(value_type = String)]
    pub kind: ArtefactKind,
    /// Camera exposure, µs (default: the capture default).
    #[serde(default)]
    pub exposure_us: Option<u32>,
    /// Frames averaged per dark and flat (field; default 16).
    #[serde(default)]
    pub frames: Option<usize>,
}

/// A failed calibration: stable code (its HTTP status is
/// `api::error::status_for_code`'s) and message.
#[derive(Debug)]
pub struct Failure {
    /// Stable code.
    pub code: String,
    /// What happened and what to do.
    pub message: String,
}

impl From<CalibrationError> for Failure {
    fn from(e: CalibrationError) -> Self {
        Self {
            code: e.code().into(),
            message: format!("{e}; {}", e.help()),
        }
    }
}

struct Loaded<T> {
    artefact: Artefact,
    data: Arc<T>,
}

#[derive(Default)]
struct Current {
    align: Option<Loaded<ProjectorMap>>,
    field: Option<Loaded<FieldCorrection>>,
}

/// The calibrations of this daemon's rig.
pub struct Calibrations {
    root: PathBuf,
    identity: RigIdentity,
    config: CalibrationConfig,
    needs_alignment: bool,
    current: Mutex<Current>,
}

impl std::fmt::Debug for Calibrations {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Calibrations")
            .field("root", &self.root)
            .finish()
    }
}

/// What a capture applies to its raw frames, and what its manifest
/// records about it.
#[derive(Debug, Clone)]
pub struct ForCapture {
    /// Field correction and resampling onto the projector grid, the one
    /// preparation the solver applies (`lamina_calibration::FramePrep`).
    pub prep: lamina_calibration::FramePrep,
    /// `calibration` in the manifest: the artefacts by id and checksum.
    pub record: lamina_capture::CalibrationUse,
}

/// The identity the artefacts of `rig` must carry.
pub fn identity(rig: &Rig) -> RigIdentity {
    RigIdentity {
        kind: rig.kind.into(),
        devices: rig
            .devices
            .iter()
            .take(2)
            .map(|d| format!("{}:{}", d.backend, d.id))
            .collect(),
        camera: [rig.camera_resolution.0, rig.camera_resolution.1],
        projector: [rig.resolution.0, rig.resolution.1],
    }
}

impl Calibrations {
    /// Loads the current artefacts for `rig` from `<data_dir>/calibrations`.
    pub fn open(data_dir: &std::path::Path, rig: &Rig, config: CalibrationConfig) -> Self {
        let identity = identity(rig);
        let needs_alignment = match config.require {
            RequireCalibration::Always => true,
            RequireCalibration::Never => false,
            RequireCalibration::Auto => rig.camera_resolution != rig.resolution,
        };
        let c = Self {
            root: data_dir.join(DIR),
            identity,
            config,
            needs_alignment,
            current: Mutex::new(Current::default()),
        };
        let mut cur = Current::default();
        for (dir, a) in lamina_calibration::artefact::list(&c.root) {
            let a = match a.and_then(|a| a.check_rig(&c.identity).map(|()| a)) {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!(dir = %dir.display(), code = e.code(), "calibration not used: {e}");
                    continue;
                }
            };
            match a.kind {
                ArtefactKind::Align if cur.align.is_none() => match c.load_map(&a, &dir) {
                    Ok(m) => cur.align = Some(m),
                    Err(e) => tracing::warn!(id = %a.id, "alignment not used: {e}"),
                },
                ArtefactKind::Field if cur.field.is_none() => match a.field_correction(&dir) {
                    Ok(f) => {
                        cur.field = Some(Loaded {
                            artefact: a,
                            data: Arc::new(f),
                        })
                    }
                    Err(e) => tracing::warn!(id = %a.id, "field calibration not used: {e}"),
                },
                _ => {}
            }
        }
        if let Some(a) = &cur.align {
            tracing::info!(id = %a.artefact.id, "alignment loaded");
        } else if c.needs_alignment {
            tracing::warn!(
                "this rig needs an alignment and has none: captures are refused until `lamina calibrate align` (or allow_uncalibrated)"
            );
        }
        *c.current.lock().expect("calibration lock") = cur;
        c
    }

    fn load_map(
        &self,
        a: &Artefact,
        dir: &std::path::Path,
    ) -> Result<Loaded<ProjectorMap>, CalibrationError> {
        let map = a.resampling_map(dir)?;
        Ok(Loaded {
            artefact: a.clone(),
            data: Arc::new(map),
        })
    }

    /// Whether captures need an alignment.
    pub fn needs_alignment(&self) -> bool {
        self.needs_alignment
    }

    /// Whether an alignment is current.
    pub fn has_alignment(&self) -> bool {
        self.current
            .lock()
            .expect("calibration lock")
            .align
            .is_some()
    }

    /// Every artefact on disk, newest first: its JSON (with `current`), or
    /// the directory and why it cannot be used.
    pub fn list(&self) -> Vec<serde_json::Value> {
        let cur = self.current.lock().expect("calibration lock");
        let current_ids: Vec<&str> = [
            cur.align.as_ref().map(|l| l.artefact.id.as_str()),
            cur.field.as_ref().map(|l| l.artefact.id.as_str()),
        ]
        .into_iter()
        .flatten()
        .collect();
        lamina_calibration::artefact::list(&self.root)
            .into_iter()
            .map(
                |(dir, a)| match a.and_then(|a| a.check_rig(&self.identity).map(|()| a)) {
                    Ok(a) => {
                        let mut v = serde_json::to_value(&a).unwrap_or_default();
                        if let Some(al) = v.get_mut("alignment").and_then(|x| x.as_object_mut()) {
                            al.remove("fit");
                        }
                        v["current"] = current_ids.contains(&a.id.as_str()).into();
                        v
                    }
                    Err(e) => serde_json::json!({
                        "dir": dir.file_name().map(|n| n.to_string_lossy().to_string()),
                        "usable": false,
                        "error": { "error": e.code(), "message": format!("{e}; {}", e.help()) },
                    }),
                },
            )
            .collect()
    }

    /// What a capture applies; `Err` when the rig needs an alignment, none
    /// is current, and the request does not allow that.
    pub fn for_capture(&self, allow_uncalibrated: bool) -> Result<ForCapture, Failure> {
        let cur = self.current.lock().expect("calibration lock");
        if cur.align.is_none() && self.needs_alignment && !allow_uncalibrated {
            return Err(Failure {
                code: "calibration_required".into(),
                message: format!(
                    "this rig needs an alignment (camera {}x{}, projector {}x{}) and has no valid one: run `lamina calibrate align`, or set \"allow_uncalibrated\": true to capture without it",
                    self.identity.camera[0],
                    self.identity.camera[1],
                    self.identity.projector[0],
                    self.identity.projector[1]
                ),
            });
        }
        let mut correction = CaptureCorrection {
            interpolation: self.config.interpolation,
            ..CaptureCorrection::default()
        };
        let mut record = lamina_capture::CalibrationUse {
            align: None,
            field: None,
            interpolation: String::new(),
            nominal_resize: false,
            uncalibrated: false,
        };
        if let Some(a) = &cur.align {
            correction.map = Some((*a.data).clone());
            let al = a.artefact.alignment.as_ref().expect("align");
            record.align = Some(prepare::artefact_use(
                &a.artefact,
                serde_json::json!({ "residuals": al.residuals }),
            ));
        } else if self.identity.camera != self.identity.projector {
            // No alignment allowed: the camera frame stretched onto the grid.
            let nominal = lamina_calibration::AlignmentFit::nominal(
                (self.identity.camera[0], self.identity.camera[1]),
                (self.identity.projector[0], self.identity.projector[1]),
            );
            correction.map = Some(ProjectorMap::from_fit(&nominal, None));
            correction.interpolation = lamina_calibration::Interpolation::Bicubic;
            record.nominal_resize = true;
            record.uncalibrated = true;
        } else {
            record.uncalibrated = self.needs_alignment;
        }
        if let Some(f) = &cur.field {
            correction.field = Some((*f.data).clone());
            let st = &f.data.stats;
            record.field = Some(prepare::artefact_use(
                &f.artefact,
                serde_json::json!({
                    "dark": { "frames": st.dark_frames, "mean_adu": st.dark_mean_adu, "std_adu": st.dark_std_adu },
                    "flat": { "frames": st.flat_frames, "p01_relative": st.flat_p01_relative, "p99_relative": st.flat_p99_relative },
                }),
            ));
        }
        record.interpolation = prepare::interpolation_name(correction.interpolation);
        Ok(ForCapture {
            prep: lamina_calibration::FramePrep::new(correction),
            record,
        })
    }

    /// Runs one calibration through `rig` (the rig thread's lockstep)
    /// and stores its artefact; an alignment or field becomes current.
    /// `exposure_us`/`gain` from the request or the capture defaults.
    pub fn measure(
        &self,
        cal: &mut dyn Exposures,
        req: &CalibrationRequest,
        exposure_us: u32,
        gain: f64,
        created: &str,
    ) -> Result<Artefact, Failure> {
        let software = crate::SOFTWARE.to_string();
        let mut artefact = Artefact::new(req.kind, created, &software, self.identity.clone());
        match req.kind {
            ArtefactKind::Align => {
                let code = CodeOptions::default();
                let fit_options = FitOptions::default();
                let (_, a) = procedure::run_align(cal, code, &fit_options)?;
                artefact.alignment = Some(lamina_calibration::artefact::AlignmentRecord {
                    code,
                    fit_options,
                    fit: a.fit.clone(),
                    residuals: a.residuals,
                    decode: a.decoded.stats,
                    projector_pixels_valid: a.map.valid_count(),
                    interpolation: self.config.interpolation,
                });
                let bytes = a.map.to_bytes();
                artefact.save(
                    &self.root,
                    &[(lamina_calibration::artefact::MAP_FILE, &bytes)],
                )?;
                let dir = self.root.join(&artefact.id);
                let loaded = self.load_map(&artefact, &dir)?;
                self.current.lock().expect("calibration lock").align = Some(loaded);
            }
            ArtefactKind::Field => {
                let n = req.frames.unwrap_or(DEFAULT_FIELD_FRAMES);
                let f = procedure::run_field(cal, n)?;
                artefact.field = Some(f.stats);
                let bytes = f.to_bytes();
                artefact.save(
                    &self.root,
                    &[(lamina_calibration::artefact::FIELD_FILE, &bytes)],
                )?;
                self.current.lock().expect("calibration lock").field = Some(Loaded {
                    artefact: artefact.clone(),
                    data: Arc::new(f),
                });
            }
            ArtefactKind::Response => {
                let exposures: Vec<u32> = [0.25, 0.5, 1.0, 2.0]
                    .iter()
                    .map(|k| ((f64::from(exposure_us) * k) as u32).max(1))
                    .collect();
                let r = procedure::run_response(
                    cal,
                    11,
                    &exposures,
                    exposure_us,
                    gain,
                    &ResponseLimits::default(),
                )?;
                for w in &r.warnings {
                    tracing::warn!("calibrate response: {w}");
                }
                artefact.response = Some(r);
                artefact.save(&self.root, &[])?;
            }
            ArtefactKind::Drift => {
                let report = self.drift(cal)?;
                artefact.against = self
                    .current
                    .lock()
                    .expect("calibration lock")
                    .align
                    .as_ref()
                    .map(|a| a.artefact.id.clone());
                artefact.drift = Some(report);
                artefact.save(&self.root, &[])?;
                if report.exceeded {
                    tracing::error!(drift_px = report.drift_px, "rig drift over the threshold");
                }
            }
        }
        Ok(artefact)
    }

    /// The drift check against the current alignment.
    pub fn drift(
        &self,
        cal: &mut dyn Exposures,
    ) -> Result<lamina_calibration::DriftReport, Failure> {
        let (fit, code) = {
            let cur = self.current.lock().expect("calibration lock");
            let a = cur.align.as_ref().ok_or_else(|| Failure {
                code: "calibration_required".into(),
                message: "the drift check compares with the current alignment, and there is none: run `lamina calibrate align` first".into(),
            })?;
            let al = a.artefact.alignment.as_ref().expect("align");
            (al.fit.clone(), al.code)
        };
        Ok(procedure::run_drift(
            cal,
            &fit,
            code,
            self.config.drift_threshold_px,
        )?)
    }
}
