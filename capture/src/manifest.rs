//! The `manifest.json` of a `lamina.capture/1` directory.

use std::collections::HashSet;
use std::path::{Component, Path};

use lamina_solver::Medium;
use lamina_solver::pattern::CheckerPattern;
use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Result};
use crate::{FORMAT, FORMAT_RAW};

/// The manifest of a capture directory (`manifest.json`).
///
/// Unknown fields are refused, at the top level and in every frame, truth and
/// medium entry, so that a misspelt field is an error rather than silently
/// ignored; free-form data goes under `metadata`, which may hold anything.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always [`FORMAT`] (`"lamina.capture/1"`).
    pub format: String,
    /// Projector grid width in pixels; every frame has this width.
    pub width: u32,
    /// Projector grid height in pixels; every frame has this height.
    pub height: u32,
    /// The frames, in acquisition order.
    pub frames: Vec<FrameEntry>,
    /// The scattering medium, when known (simulations always record it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub medium: Option<Medium>,
    /// Ground-truth layers of a simulated capture (empty for real ones).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub truth: Vec<TruthEntry>,
    /// The camera's raw frames (format `lamina.capture/2`): every frame has
    /// this size instead of the grid's and holds the camera's counts as they
    /// were read out.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraFrames>,
    /// The calibration that puts raw frames on the projector grid (format
    /// `lamina.capture/2`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationUse>,
    /// Free-form JSON (rig, operator, simulation parameters…); `null` if absent.
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub metadata: serde_json::Value,
}

/// The size and depth of a capture's raw camera frames.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CameraFrames {
    /// Frame width, camera pixels.
    pub width: u32,
    /// Frame height, camera pixels.
    pub height: u32,
    /// Significant bits per sample (the camera's readout depth).
    pub bit_depth: u8,
}

/// One file of a calibration artefact, by checksum.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, Eq, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ArtefactFile {
    /// Its name inside the artefact's directory.
    pub name: String,
    /// SHA-256 of its bytes, lowercase hex.
    pub sha256: String,
}

/// A calibration artefact a capture's frames need.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ArtefactUse {
    /// The artefact's id (its directory under `<data dir>/calibrations/`).
    pub id: String,
    /// When it was made (RFC 3339).
    pub created: String,
    /// Its data files, by checksum: the solve refuses an artefact whose
    /// files differ.
    pub files: Vec<ArtefactFile>,
    /// What it measured, for people (residuals, dark and flat statistics).
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub detail: serde_json::Value,
}

/// The calibration that puts a capture's raw frames on the projector grid:
/// field correction (per camera pixel), then resampling.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationUse {
    /// The alignment (camera → projector map); `None`: no map (camera and
    /// projector coincide), or a nominal resize when `nominal_resize`.
    #[serde(default)]
    pub align: Option<ArtefactUse>,
    /// The dark/flat field correction, if one was current.
    #[serde(default)]
    pub field: Option<ArtefactUse>,
    /// How frames are resampled onto the grid (`inverse`, `bicubic`,
    /// `bilinear`).
    pub interpolation: String,
    /// No alignment was allowed (`allow_uncalibrated`): the camera frame is
    /// stretched onto the grid.
    #[serde(default)]
    pub nominal_resize: bool,
    /// The rig needed an alignment and the capture ran without one.
    #[serde(default)]
    pub uncalibrated: bool,
}

/// What a frame shows.
#[derive(
    Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Hash, Default, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum FrameKind {
    /// A checker pattern of the entry's pitch and shift (the default).
    #[default]
    Pattern,
    /// Projector dark (all black): the ambient and sensor offset.
    Dark,
    /// Projector fully on (all white).
    Flat,
}

impl FrameKind {
    fn is_pattern(&self) -> bool {
        *self == FrameKind::Pattern
    }
}

/// One frame of the manifest.
///
/// `frame_id`, `timestamp_ns`, `exposure_us` and `kind` are optional
/// acquisition fields (filled in by the capture daemon); they are omitted from
/// the JSON when absent (`kind` when it is `"pattern"`) and round-trip exactly.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameEntry {
    /// Checker square size in projector pixels (≥ 1 for pattern frames).
    pub pitch_px: u32,
    /// Checker shift `(s_x, s_y)` in projector pixels.
    pub shift_px: [i64; 2],
    /// The image file, relative to the capture directory, `/`-separated.
    pub file: String,
    /// Acquisition sequence number.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_id: Option<u64>,
    /// Acquisition time, nanoseconds since the Unix epoch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp_ns: Option<u64>,
    /// Exposure time in microseconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposure_us: Option<f64>,
    /// Pattern, dark or flat frame (default pattern).
    #[serde(default, skip_serializing_if = "FrameKind::is_pattern")]
    pub kind: FrameKind,
}

impl FrameEntry {
    /// A pattern frame with no acquisition fields.
    pub fn new(pattern: CheckerPattern, file: impl Into<String>) -> Self {
        Self {
            pitch_px: pattern.pitch_px,
            shift_px: pattern.shift_px,
            file: file.into(),
            frame_id: None,
            timestamp_ns: None,
            exposure_us: None,
            kind: FrameKind::Pattern,
        }
    }

    /// The projected checker pattern.
    pub fn pattern(&self) -> CheckerPattern {
        CheckerPattern {
            pitch_px: self.pitch_px,
            shift_px: self.shift_px,
        }
    }
}

/// One ground-truth layer of a simulated capture.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TruthEntry {
    /// Optical depth `T` of the layer.
    pub depth_t: f64,
    /// The layer's radiance image, relative to the capture directory.
    pub file: String,
}

impl Manifest {
    /// An empty manifest of the current format.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            format: FORMAT.to_string(),
            width,
            height,
            frames: Vec::new(),
            medium: None,
            truth: Vec::new(),
            camera: None,
            calibration: None,
            metadata: serde_json::Value::Null,
        }
    }

    /// The size every frame file has: the camera's for raw frames, else the
    /// projector grid's.
    pub fn frame_size(&self) -> (u32, u32) {
        match &self.camera {
            Some(c) => (c.width, c.height),
            None => (self.width, self.height),
        }
    }

    /// Parse and [validate](Self::validate) manifest JSON; `path` names the file
    /// in errors.
    ///
    /// The `format` field is checked before anything else, so a capture of
    /// another version is refused as [`CaptureError::UnsupportedFormat`] even if
    /// its other fields differ.
    pub fn from_json(text: &str, path: &Path) -> Result<Self> {
        let bad = |reason: String| CaptureError::BadManifest {
            path: path.to_path_buf(),
            reason,
        };
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|e| bad(format!("not valid JSON: {e}")))?;
        let Some(obj) = value.as_object() else {
            return Err(bad("the manifest must be a JSON object".into()));
        };
        match obj.get("format") {
            None => {
                return Err(bad(format!(
                    "no \"format\" field (expected \"{FORMAT}\"): is this a lamina capture?"
                )));
            }
            Some(serde_json::Value::String(s)) if s == FORMAT || s == FORMAT_RAW => {}
            Some(serde_json::Value::String(s)) => {
                return Err(CaptureError::UnsupportedFormat { found: s.clone() });
            }
            Some(other) => {
                return Err(CaptureError::UnsupportedFormat {
                    found: other.to_string(),
                });
            }
        }
        // Parse the text again (not the Value) so serde errors carry line and column.
        let manifest: Manifest = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        manifest.validate().map_err(bad)?;
        Ok(manifest)
    }

    /// Pretty-printed JSON with a trailing newline.
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).expect("a manifest always serialises");
        s.push('\n');
        s
    }

    /// Check the invariants [`CaptureDir::open`](crate::CaptureDir::open) relies
    /// on: the format, a non-empty grid, pitches ≥ 1 on pattern frames, finite
    /// depths and exposures, a valid medium, and file names that are relative,
    /// `/`-separated, free of `..`, and not used twice.
    pub fn validate(&self) -> std::result::Result<(), String> {
        match (self.format.as_str(), &self.camera) {
            (FORMAT, None) | (FORMAT_RAW, Some(_)) => {}
            (FORMAT, Some(_)) => {
                return Err(format!(
                    "format '{FORMAT}' has frames on the projector grid; raw camera frames (\"camera\") need '{FORMAT_RAW}'"
                ));
            }
            (FORMAT_RAW, None) => {
                return Err(format!(
                    "format '{FORMAT_RAW}' holds raw camera frames: \"camera\" (width, height, bit_depth) is missing"
                ));
            }
            (other, _) => {
                return Err(format!(
                    "format is '{other}', expected '{FORMAT}' or '{FORMAT_RAW}'"
                ));
            }
        }
        if let Some(c) = &self.camera
            && (c.width == 0 || c.height == 0 || !(1..=16).contains(&c.bit_depth))
        {
            return Err(format!(
                "camera frames {}x{} at {} bits are not a camera's",
                c.width, c.height, c.bit_depth
            ));
        }
        if self.width == 0 || self.height == 0 {
            return Err(format!(
                "the projector grid {}x{} is empty",
                self.width, self.height
            ));
        }
        let mut files = HashSet::new();
        let mut check_file = |what: String, file: &str| -> std::result::Result<(), String> {
            check_relative_path(file).map_err(|r| format!("{what}: file '{file}' {r}"))?;
            let key = file.trim_start_matches("./").to_string();
            if !files.insert(key) {
                return Err(format!("{what}: file '{file}' is listed twice"));
            }
            Ok(())
        };
        for (i, f) in self.frames.iter().enumerate() {
            if f.kind == FrameKind::Pattern && f.pitch_px == 0 {
                return Err(format!("frame {i}: pitch_px must be at least 1"));
            }
            if let Some(e) = f.exposure_us
                && !(e.is_finite() && e >= 0.0)
            {
                return Err(format!("frame {i}: exposure_us = {e} is not a duration"));
            }
            check_file(format!("frame {i}"), &f.file)?;
        }
        for (i, t) in self.truth.iter().enumerate() {
            if !t.depth_t.is_finite() {
                return Err(format!("truth {i}: depth_t = {} is not finite", t.depth_t));
            }
            check_file(format!("truth {i}"), &t.file)?;
        }
        if let Some(m) = &self.medium {
            m.validate().map_err(|e| format!("medium: {e}"))?;
        }
        Ok(())
    }
}

/// A file name must stay inside the capture directory: relative, `/`-separated,
/// no `..`, no empty name.
pub(crate) fn check_relative_path(file: &str) -> std::result::Result<(), &'static str> {
    if file.is_empty() {
        return Err("is empty");
    }
    if file.contains('\\') {
        return Err("contains '\\'; use '/' as the separator");
    }
    if file.starts_with('/') || file.contains(':') {
        return Err("must be a path relative to the capture directory");
    }
    let mut normal = 0;
    for c in Path::new(file).components() {
        match c {
            Component::Normal(_) => normal += 1,
            Component::CurDir => {}
            Component::ParentDir => return Err("must not contain '..'"),
            Component::RootDir | Component::Prefix(_) => {
                return Err("must be a path relative to the capture directory");
            }
        }
    }
    if normal == 0 || file.ends_with('/') {
        return Err("does not name a file");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("cap/manifest.json")
    }

    const MINIMAL: &str = r#"{"format": "lamina.capture/1", "width": 4, "height": 3,
        "frames": [{"pitch_px": 3, "shift_px": [0, 0], "file": "frames/a.tiff"}]}"#;

    #[test]
    fn minimal_manifest_parses_with_defaults() {
        let m = Manifest::from_json(MINIMAL, p()).unwrap();
        assert_eq!((m.width, m.height), (4, 3));
        assert_eq!(m.frames[0].kind, FrameKind::Pattern);
        assert_eq!(m.frames[0].frame_id, None);
        assert!(m.truth.is_empty() && m.medium.is_none() && m.metadata.is_null());
        // Absent optional fields stay absent.
        let j = m.to_json();
        for k in [
            "medium",
            "truth",
            "metadata",
            "kind",
            "frame_id",
            "exposure_us",
        ] {
            assert!(!j.contains(k), "{k} in {j}");
        }
    }

    #[test]
    fn full_manifest_round_trips() {
        let mut m = Manifest::new(8, 6);
        m.frames.push(FrameEntry {
            frame_id: Some(17),
            timestamp_ns: Some(1_700_000_000_123_456_789),
            exposure_us: Some(1250.5),
            kind: FrameKind::Pattern,
            ..FrameEntry::new(
                CheckerPattern {
                    pitch_px: 5,
                    shift_px: [-2, 3],
                },
                "frames/p05.tiff",
            )
        });
        m.frames.push(FrameEntry {
            kind: FrameKind::Dark,
            ..FrameEntry::new(
                CheckerPattern {
                    pitch_px: 0,
                    shift_px: [0, 0],
                },
                "frames/dark.png",
            )
        });
        m.frames.push(FrameEntry {
            kind: FrameKind::Flat,
            ..FrameEntry::new(
                CheckerPattern {
                    pitch_px: 1,
                    shift_px: [0, 0],
                },
                "./frames/flat.png",
            )
        });
        m.medium = Some(Medium::new(0.8, 3.5));
        m.truth.push(TruthEntry {
            depth_t: 5.0,
            file: "truth/layer_0.tiff".into(),
        });
        m.metadata = serde_json::json!({"rig": {"camera": "x"}, "anything": [1, 2]});
        let j = m.to_json();
        assert!(
            j.contains("\"dark\"") && j.contains("\"timestamp_ns\""),
            "{j}"
        );
        let back = Manifest::from_json(&j, p()).unwrap();
        assert_eq!(back, m);
    }

    #[test]
    fn unknown_format_is_refused_with_the_message() {
        let text = MINIMAL.replace("lamina.capture/1", "lamina.capture/3");
        let e = Manifest::from_json(&text, p()).unwrap_err();
        assert_eq!(e.code(), "capture_unsupported_format");
        assert_eq!(
            e.to_string(),
            "unsupported capture format 'lamina.capture/3': this lamina reads lamina.capture/1 and lamina.capture/2"
        );
        // Format 2 holds raw camera frames: without `camera` it is refused,
        // and format 1 with `camera` too.
        let text = MINIMAL.replace("lamina.capture/1", "lamina.capture/2");
        let e = Manifest::from_json(&text, p()).unwrap_err();
        assert!(e.to_string().contains("\"camera\""), "{e}");
        let raw = MINIMAL.replacen(
            "\"width\": 4,",
            "\"camera\": {\"width\": 8, \"height\": 6, \"bit_depth\": 12}, \"width\": 4,",
            1,
        );
        let e = Manifest::from_json(&raw, p()).unwrap_err();
        assert!(e.to_string().contains("lamina.capture/2"), "{e}");
        let m =
            Manifest::from_json(&raw.replace("lamina.capture/1", "lamina.capture/2"), p()).unwrap();
        assert_eq!(m.frame_size(), (8, 6));
        assert_eq!((m.width, m.height), (4, 3));
        // Even with fields this version does not know.
        let text = r#"{"format": "lamina.capture/9", "whatever": 1}"#;
        let e = Manifest::from_json(text, p()).unwrap_err();
        assert_eq!(e.code(), "capture_unsupported_format");
    }

    #[test]
    fn unknown_fields_are_refused_everywhere_but_metadata() {
        for (from, to) in [
            (r#""width": 4"#, r#""width": 4, "widht": 4"#),
            (r#""pitch_px": 3"#, r#""pitch_px": 3, "exposure": 3"#),
        ] {
            let text = MINIMAL.replace(from, to);
            let e = Manifest::from_json(&text, p()).unwrap_err();
            assert_eq!(e.code(), "capture_bad_manifest", "{e}");
            assert!(e.to_string().contains("unknown field"), "{e}");
            assert!(e.to_string().contains("manifest.json"), "{e}");
        }
        let text = MINIMAL.replace(
            r#""width": 4"#,
            r#""width": 4, "metadata": {"widht": 1, "x": [null]}"#,
        );
        Manifest::from_json(&text, p()).unwrap();
    }

    #[test]
    fn bad_values_are_refused() {
        let cases = [
            (r#""width": 4"#, r#""width": 0"#, "empty"),
            (r#""pitch_px": 3"#, r#""pitch_px": 0"#, "pitch_px"),
            (r#""frames/a.tiff""#, r#""../x.tiff""#, ".."),
            (r#""frames/a.tiff""#, r#""frames/../../x.tiff""#, ".."),
            (r#""frames/a.tiff""#, r#""/etc/x.tiff""#, "relative"),
            (r#""frames/a.tiff""#, r#""C:/x.tiff""#, "relative"),
            (r#""frames/a.tiff""#, r#""frames\\a.tiff""#, "separator"),
            (r#""frames/a.tiff""#, r#""""#, "empty"),
        ];
        for (from, to, needle) in cases {
            let text = MINIMAL.replace(from, to);
            assert_ne!(text, MINIMAL);
            let e = Manifest::from_json(&text, p()).unwrap_err();
            assert_eq!(e.code(), "capture_bad_manifest", "{to}: {e}");
            assert!(e.to_string().contains(needle), "{to}: {e}");
        }
    }

    #[test]
    fn duplicate_files_are_refused() {
        let text = MINIMAL.replace(
            r#"{"pitch_px": 3, "shift_px": [0, 0], "file": "frames/a.tiff"}"#,
            r#"{"pitch_px": 3, "shift_px": [0, 0], "file": "frames/a.tiff"},
               {"pitch_px": 4, "shift_px": [0, 0], "file": "./frames/a.tiff"}"#,
        );
        let e = Manifest::from_json(&text, p()).unwrap_err();
        assert!(e.to_string().contains("twice"), "{e}");
    }

    #[test]
    fn not_json_or_no_format_is_a_bad_manifest() {
        for text in ["{", "[]", r#"{"width": 3}"#] {
            let e = Manifest::from_json(text, p()).unwrap_err();
            assert_eq!(e.code(), "capture_bad_manifest", "{text}");
        }
    }
}
