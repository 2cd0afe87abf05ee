//! The versioned calibration artefact: one directory per calibration,
//! `<root>/<id>/calibration.json` (format `lamina.calibration/1`: what was
//! measured, on which rig and devices, at which resolutions, when, by which
//! software, and the fit with its residuals) beside binary files listed in
//! it with their size and SHA-256 (`map.bin` for an alignment, `field.bin`
//! for a field calibration). A directory is written under a temporary name,
//! fsynced and renamed into place, so a reader never sees half an artefact.
//! Loading checks the format, every checksum and the rig; a corrupt or
//! mismatched artefact is an error that says which.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::drift::DriftReport;
use crate::error::{CalibrationError, Result};
use crate::field::{FieldCorrection, FieldStats};
use crate::fit::{AlignmentFit, FitOptions, ResidualStats};
use crate::map::{Interpolation, ProjectorMap};
use crate::patterns::{CodeOptions, DecodeStats};
use crate::response::ResponseReport;

/// The format tag this version writes and reads.
pub const FORMAT: &str = "lamina.calibration/1";
/// The artefact's JSON file.
pub const MANIFEST: &str = "calibration.json";
/// The alignment's binary map.
pub const MAP_FILE: &str = "map.bin";
/// The field calibration's dark and gain.
pub const FIELD_FILE: &str = "field.bin";

/// The rig an artefact belongs to.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RigIdentity {
    /// `mock` or `real`.
    pub kind: String,
    /// The devices, `backend:id` (projector first, then camera).
    pub devices: Vec<String>,
    /// Camera size, px.
    pub camera: [u32; 2],
    /// Projector size, px.
    pub projector: [u32; 2],
}

/// Which calibration an artefact holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArtefactKind {
    /// Camera → projector map.
    Align,
    /// Dark and flat fields.
    Field,
    /// Radiometric response report.
    Response,
    /// A drift check's result.
    Drift,
}

impl ArtefactKind {
    /// Its name in ids and routes.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Align => "align",
            Self::Field => "field",
            Self::Response => "response",
            Self::Drift => "drift",
        }
    }
}

/// The alignment part of an artefact.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlignmentRecord {
    /// The patterns used.
    pub code: CodeOptions,
    /// How the fit was made.
    pub fit_options: FitOptions,
    /// The fitted map.
    pub fit: AlignmentFit,
    /// Its residuals.
    pub residuals: ResidualStats,
    /// What decoding kept.
    pub decode: DecodeStats,
    /// Projector pixels the camera sees.
    pub projector_pixels_valid: usize,
    /// How frames are resampled with it.
    pub interpolation: Interpolation,
}

/// One binary file of an artefact.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    /// File name inside the artefact directory.
    pub name: String,
    /// Size, bytes.
    pub bytes: u64,
    /// SHA-256, lowercase hex.
    pub sha256: String,
}

/// `calibration.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Artefact {
    /// [`FORMAT`].
    pub format: String,
    /// Unique id, `<kind>-<yyyymmddThhmmssZ>-<8 hex>`.
    pub id: String,
    /// Which calibration.
    pub kind: ArtefactKind,
    /// When it was measured, RFC 3339 UTC.
    pub created: String,
    /// Software that made it (`lamina 0.1.0`).
    pub software: String,
    /// The rig it belongs to.
    pub rig: RigIdentity,
    /// Alignment (kind `align`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alignment: Option<AlignmentRecord>,
    /// Field statistics (kind `field`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<FieldStats>,
    /// Response report (kind `response`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub response: Option<ResponseReport>,
    /// Drift check (kind `drift`), against `against`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift: Option<DriftReport>,
    /// The alignment a drift check compared with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub against: Option<String>,
    /// Binary files.
    #[serde(default)]
    pub files: Vec<FileEntry>,
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CalibrationError + '_ {
    move |source| CalibrationError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Artefact {
    /// A new artefact of `kind` (id derived from `created` and the content
    /// once [`save`](Self::save)d).
    pub fn new(kind: ArtefactKind, created: &str, software: &str, rig: RigIdentity) -> Self {
        Self {
            format: FORMAT.into(),
            id: String::new(),
            kind,
            created: created.into(),
            software: software.into(),
            rig,
            alignment: None,
            field: None,
            response: None,
            drift: None,
            against: None,
            files: Vec::new(),
        }
    }

    /// Writes the artefact with its binary `files` into `<root>/<id>/`
    /// (atomically: temporary directory, fsync, rename); sets and returns the id.
    pub fn save(&mut self, root: &Path, files: &[(&str, &[u8])]) -> Result<String> {
        fs::create_dir_all(root).map_err(io(root))?;
        let mut hasher = Sha256::new();
        self.files = files
            .iter()
            .map(|(name, data)| {
                let sum = hex(&Sha256::digest(data));
                hasher.update(sum.as_bytes());
                FileEntry {
                    name: (*name).into(),
                    bytes: data.len() as u64,
                    sha256: sum,
                }
            })
            .collect();
        self.id.clear();
        hasher.update(serde_json::to_vec(self).expect("serialisable"));
        let stamp: String = self
            .created
            .chars()
            .filter(|c| c.is_ascii_digit() || *c == 'T')
            .take(15)
            .collect();
        self.id = format!(
            "{}-{}Z-{}",
            self.kind.as_str(),
            stamp,
            &hex(&hasher.finalize())[..8]
        );
        let tmp = root.join(format!(".tmp-{}", self.id));
        let dir = root.join(&self.id);
        let _ = fs::remove_dir_all(&tmp);
        fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        let write = |name: &str, data: &[u8]| -> Result<()> {
            let p = tmp.join(name);
            let mut f = fs::File::create(&p).map_err(io(&p))?;
            f.write_all(data).map_err(io(&p))?;
            f.sync_all().map_err(io(&p))
        };
        for (name, data) in files {
            write(name, data)?;
        }
        write(
            MANIFEST,
            &serde_json::to_vec_pretty(self).expect("serialisable"),
        )?;
        fs::rename(&tmp, &dir).map_err(io(&dir))?;
        if let Ok(d) = fs::File::open(root) {
            let _ = d.sync_all();
        }
        Ok(self.id.clone())
    }

    /// Reads `<dir>/calibration.json` and checks the format and the
    /// checksums of its files.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST);
        let corrupt = |reason: String| CalibrationError::Corrupt {
            path: path.clone(),
            reason,
        };
        let text = fs::read(&path).map_err(io(&path))?;
        let value: serde_json::Value =
            serde_json::from_slice(&text).map_err(|e| corrupt(format!("not JSON: {e}")))?;
        match value.get("format").and_then(|f| f.as_str()) {
            Some(FORMAT) => {}
            Some(other) => {
                return Err(corrupt(format!(
                    "format '{other}' is not {FORMAT} (made by another version of lamina?)"
                )));
            }
            None => return Err(corrupt("no format field".into())),
        }
        let a: Artefact =
            serde_json::from_value(value).map_err(|e| corrupt(format!("bad field: {e}")))?;
        if dir.file_name().and_then(|n| n.to_str()) != Some(a.id.as_str()) {
            return Err(corrupt(format!(
                "id '{}' does not match its directory name",
                a.id
            )));
        }
        for f in &a.files {
            let p = dir.join(&f.name);
            let data = fs::read(&p).map_err(|e| corrupt(format!("{}: {e}", f.name)))?;
            if data.len() as u64 != f.bytes || hex(&Sha256::digest(&data)) != f.sha256 {
                return Err(CalibrationError::Corrupt {
                    path: p,
                    reason: "size or SHA-256 does not match calibration.json".into(),
                });
            }
        }
        if let Some(al) = &a.alignment {
            al.fit.validate().map_err(|e| corrupt(e.to_string()))?;
        }
        Ok(a)
    }

    /// Fails unless the artefact was made on `rig` (same kind, devices and
    /// resolutions).
    pub fn check_rig(&self, rig: &RigIdentity) -> Result<()> {
        let mismatch = |reason: String| CalibrationError::Mismatch {
            id: self.id.clone(),
            reason,
        };
        let r = &self.rig;
        if r.camera != rig.camera {
            return Err(mismatch(format!(
                "made for a {}x{} camera, this camera is {}x{}",
                r.camera[0], r.camera[1], rig.camera[0], rig.camera[1]
            )));
        }
        if r.projector != rig.projector {
            return Err(mismatch(format!(
                "made for a {}x{} projector, this projector is {}x{}",
                r.projector[0], r.projector[1], rig.projector[0], rig.projector[1]
            )));
        }
        if r.kind != rig.kind || r.devices != rig.devices {
            return Err(mismatch(format!(
                "made on rig {} [{}], this rig is {} [{}]",
                r.kind,
                r.devices.join(", "),
                rig.kind,
                rig.devices.join(", ")
            )));
        }
        Ok(())
    }

    fn file(&self, dir: &Path, name: &str) -> Result<Vec<u8>> {
        if !self.files.iter().any(|f| f.name == name) {
            return Err(CalibrationError::Corrupt {
                path: dir.to_path_buf(),
                reason: format!("{} lists no {name}", MANIFEST),
            });
        }
        let p = dir.join(name);
        fs::read(&p).map_err(io(&p))
    }

    /// The projector map of an alignment artefact in `dir`.
    pub fn projector_map(&self, dir: &Path) -> Result<ProjectorMap> {
        let al = self
            .alignment
            .as_ref()
            .ok_or_else(|| CalibrationError::Corrupt {
                path: dir.to_path_buf(),
                reason: format!(
                    "{} is a {} artefact, not an alignment",
                    self.id,
                    self.kind.as_str()
                ),
            })?;
        let bytes = self.file(dir, MAP_FILE)?;
        ProjectorMap::from_bytes(
            &bytes,
            al.fit.projector[0] as usize,
            al.fit.projector[1] as usize,
            (al.fit.camera[0] as usize, al.fit.camera[1] as usize),
        )
        .map_err(|e| CalibrationError::Corrupt {
            path: dir.join(MAP_FILE),
            reason: e.to_string(),
        })
    }

    /// The projector map of an alignment artefact in `dir` as captures
    /// resample with it: with the fit's imaging operator (for
    /// [`Interpolation::Inverse`](crate::Interpolation::Inverse)). The
    /// daemon and `lamina solve` both load maps through this.
    pub fn resampling_map(&self, dir: &Path) -> Result<ProjectorMap> {
        let map = self.projector_map(dir)?;
        let fit = &self
            .alignment
            .as_ref()
            .expect("projector_map checked the kind")
            .fit;
        Ok(map.with_view(fit))
    }

    /// The dark/gain of a field artefact in `dir`.
    pub fn field_correction(&self, dir: &Path) -> Result<FieldCorrection> {
        let stats = self.field.ok_or_else(|| CalibrationError::Corrupt {
            path: dir.to_path_buf(),
            reason: format!(
                "{} is a {} artefact, not a field",
                self.id,
                self.kind.as_str()
            ),
        })?;
        let bytes = self.file(dir, FIELD_FILE)?;
        FieldCorrection::from_bytes(
            &bytes,
            self.rig.camera[0] as usize,
            self.rig.camera[1] as usize,
            stats,
        )
        .map_err(|e| CalibrationError::Corrupt {
            path: dir.join(FIELD_FILE),
            reason: e.to_string(),
        })
    }
}

/// Every artefact under `root`, newest first (by `created`, then id); each
/// directory that does not load is listed as its error.
pub fn list(root: &Path) -> Vec<(PathBuf, Result<Artefact>)> {
    let Ok(rd) = fs::read_dir(root) else {
        return Vec::new();
    };
    let mut out: Vec<(PathBuf, Result<Artefact>)> = rd
        .flatten()
        .filter(|e| e.path().is_dir() && !e.file_name().to_string_lossy().starts_with('.'))
        .map(|e| {
            let p = e.path();
            let a = Artefact::load(&p);
            (p, a)
        })
        .collect();
    out.sort_by(|a, b| {
        let key = |x: &(PathBuf, Result<Artefact>)| match &x.1 {
            Ok(a) => (a.created.clone(), a.id.clone()),
            Err(_) => (String::new(), x.0.display().to_string()),
        };
        key(b).cmp(&key(a))
    });
    out
}
