//! [`CaptureDir`] reads a capture directory, [`CaptureWriter`] writes one.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use lamina_solver::pattern::CheckerPattern;
use lamina_solver::{Medium, Plane};
use serde::{Deserialize, Serialize};

use crate::FORMAT_RAW;
use crate::atomic::{sync_dir, write_atomic};
use crate::error::{CaptureError, Result};
use crate::image_io::{self, read_plane};
use crate::manifest::{
    CalibrationUse, CameraFrames, FrameEntry, FrameKind, Manifest, TruthEntry, check_relative_path,
};

/// The manifest's file name inside a capture directory.
pub const MANIFEST_FILE: &str = "manifest.json";

/// An opened capture directory: its root and validated manifest. Frames are
/// read on demand.
#[derive(Debug, Clone)]
pub struct CaptureDir {
    /// The capture directory.
    pub root: PathBuf,
    /// Its manifest, validated.
    pub manifest: Manifest,
}

impl CaptureDir {
    /// Read and validate `dir/manifest.json` (format, non-empty grid, pitches
    /// ≥ 1, file names relative and without `..`). Frame files are not touched.
    pub fn open(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::InvalidData {
                CaptureError::BadManifest {
                    path: path.clone(),
                    reason: "not UTF-8 text".into(),
                }
            } else {
                CaptureError::read(&path, e)
            }
        })?;
        let manifest = Manifest::from_json(&text, &path)?;
        Ok(Self {
            root: dir.to_path_buf(),
            manifest,
        })
    }

    /// The on-disk path of a manifest file name.
    pub fn path_of(&self, file: &str) -> PathBuf {
        self.root.join(file)
    }

    /// Number of frame entries (all kinds).
    pub fn frame_count(&self) -> usize {
        self.manifest.frames.len()
    }

    /// Read frame `i` (any kind) and check its size (the projector grid's,
    /// or the camera's for raw frames: [`Manifest::frame_size`]). Integer
    /// samples become `f32` counts as they are; float samples are kept.
    pub fn read_frame(&self, i: usize) -> Result<Plane> {
        let entry = self
            .manifest
            .frames
            .get(i)
            .ok_or(CaptureError::NoSuchFrame {
                index: i,
                count: self.manifest.frames.len(),
            })?;
        self.read_sized(&entry.file, self.manifest.frame_size())
    }

    fn read_sized(&self, file: &str, expected: (u32, u32)) -> Result<Plane> {
        let path = self.path_of(file);
        let plane = read_plane(&path)?;
        let got = (plane.width as u32, plane.height as u32);
        if plane.width != expected.0 as usize || plane.height != expected.1 as usize {
            return Err(CaptureError::WrongSize {
                path,
                expected,
                got,
            });
        }
        Ok(plane)
    }

    /// The pattern frames (`kind` `"pattern"`, in manifest order) with their
    /// patterns, read one at a time as the iterator advances. Dark and flat
    /// frames are skipped; read them with [`read_frame`](Self::read_frame).
    pub fn frames(&self) -> impl Iterator<Item = Result<(CheckerPattern, Plane)>> + '_ {
        self.manifest
            .frames
            .iter()
            .enumerate()
            .filter(|(_, e)| e.kind == FrameKind::Pattern)
            .map(|(i, e)| self.read_frame(i).map(|p| (e.pattern(), p)))
    }

    /// What this capture's results record of where they came from: its id
    /// (`metadata.job`) and scale (`metadata.mm_per_px`) when the daemon
    /// recorded them, and the writer `software`.
    pub fn provenance(&self, software: &str) -> crate::Provenance {
        let metadata = &self.manifest.metadata;
        crate::Provenance {
            software: software.to_string(),
            capture_id: metadata["job"].as_str().map(str::to_string),
            mm_per_px: metadata["mm_per_px"].as_f64().filter(|mm| *mm > 0.0),
        }
    }

    /// All ground-truth layers `(depth_t, radiance)` (empty for real captures).
    pub fn read_truth(&self) -> Result<Vec<(f64, Plane)>> {
        self.manifest
            .truth
            .iter()
            .map(|t| {
                self.read_sized(&t.file, (self.manifest.width, self.manifest.height))
                    .map(|p| (t.depth_t, p))
            })
            .collect()
    }
}

/// How [`CaptureWriter`] stores frames.
///
/// The 16-bit formats take counts: each sample is clamped to `[0, 65535]` and
/// rounded to nearest (NaN becomes 0), so scale the plane to counts first.
/// `Tiff32Float` is lossless.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameFormat {
    /// 32-bit float TIFF (`.tiff`), lossless. The default.
    #[default]
    Tiff32Float,
    /// 16-bit unsigned TIFF (`.tiff`), clamped and rounded.
    Tiff16,
    /// 16-bit unsigned PNG (`.png`), clamped and rounded.
    Png16,
}

impl FrameFormat {
    /// Names accepted by [`FromStr`](std::str::FromStr), for help texts.
    pub const NAMES: [&'static str; 3] = ["tiff32f", "tiff16", "png16"];

    /// The file extension, without the dot.
    pub fn extension(&self) -> &'static str {
        match self {
            Self::Tiff32Float | Self::Tiff16 => "tiff",
            Self::Png16 => "png",
        }
    }

    /// Encode a plane in this format.
    pub fn encode(&self, path: &Path, plane: &Plane) -> Result<Vec<u8>> {
        self.encode_described(path, plane, None)
    }

    /// Encode a plane in this format, with `description` as the TIFF
    /// formats' `ImageDescription` (PNG frames carry none).
    pub fn encode_described(
        &self,
        path: &Path,
        plane: &Plane,
        description: Option<&str>,
    ) -> Result<Vec<u8>> {
        match self {
            Self::Tiff32Float => image_io::encode_tiff_f32_described(path, plane, description),
            Self::Tiff16 => image_io::encode_tiff_u16_described(path, plane, description),
            Self::Png16 => image_io::encode_png_u16(path, plane),
        }
    }
}

impl std::str::FromStr for FrameFormat {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "tiff32f" => Ok(Self::Tiff32Float),
            "tiff16" => Ok(Self::Tiff16),
            "png16" => Ok(Self::Png16),
            other => Err(format!(
                "unknown frame format '{other}' (expected one of {})",
                Self::NAMES.join(", ")
            )),
        }
    }
}

impl std::fmt::Display for FrameFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(Self::NAMES[*self as usize])
    }
}

/// Writes a capture directory. Each file is written atomically, and the
/// manifest last (by [`finish`](Self::finish)), so a partial directory — a
/// writer dropped early, a crash — never looks like a complete capture.
///
/// Frames go to `frames/p<pitch:02>_s<sx>_<sy>.<ext>` (a `_<n>` suffix keeps
/// repeated patterns apart), truth layers to `truth/layer_<i>.tiff` (32-bit float).
#[derive(Debug)]
pub struct CaptureWriter {
    root: PathBuf,
    manifest: Manifest,
    frame_format: FrameFormat,
    used: HashSet<String>,
}

impl CaptureWriter {
    /// Start a capture in `dir` (created if missing) on a `width x height`
    /// projector grid. Refuses a directory that already holds a `manifest.json`.
    pub fn create(dir: &Path, width: u32, height: u32, frame_format: FrameFormat) -> Result<Self> {
        let manifest_path = dir.join(MANIFEST_FILE);
        if width == 0 || height == 0 {
            return Err(CaptureError::invalid(
                &manifest_path,
                format!("the projector grid {width}x{height} is empty"),
            ));
        }
        std::fs::create_dir_all(dir).map_err(|e| CaptureError::io(dir, e))?;
        // The new directory's entry is durable in its parent (`captures/`)
        // before anything is written into it.
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            sync_dir(parent).map_err(|e| CaptureError::io(parent, e))?;
        }
        if manifest_path.exists() {
            return Err(CaptureError::AlreadyExists {
                path: manifest_path,
            });
        }
        Ok(Self {
            root: dir.to_path_buf(),
            manifest: Manifest::new(width, height),
            frame_format,
            used: HashSet::new(),
        })
    }

    /// The manifest as it stands (frames added so far).
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    fn unique_name(&mut self, stem: &str, ext: &str) -> String {
        let mut name = format!("{stem}.{ext}");
        let mut n = 2;
        while self.used.contains(&name) {
            name = format!("{stem}_{n}.{ext}");
            n += 1;
        }
        self.used.insert(name.clone());
        name
    }

    /// Records that the frames are the camera's raw frames (format
    /// `lamina.capture/2`): each frame added from now on must have the
    /// camera's size; truth layers stay on the projector grid.
    pub fn set_camera(&mut self, camera: CameraFrames) {
        self.manifest.format = FORMAT_RAW.to_string();
        self.manifest.camera = Some(camera);
    }

    /// Records the calibration that puts the raw frames on the grid.
    pub fn set_calibration(&mut self, calibration: CalibrationUse) {
        self.manifest.calibration = Some(calibration);
    }

    fn check_size(&self, path: &Path, plane: &Plane, expected: (u32, u32)) -> Result<()> {
        if plane.width != expected.0 as usize || plane.height != expected.1 as usize {
            return Err(CaptureError::WrongSize {
                path: path.to_path_buf(),
                expected,
                got: (plane.width as u32, plane.height as u32),
            });
        }
        Ok(())
    }

    /// Write a pattern frame and list it.
    pub fn add_frame(&mut self, pattern: CheckerPattern, plane: &Plane) -> Result<()> {
        self.add_frame_entry(FrameEntry::new(pattern, ""), plane)
    }

    /// Write a frame with acquisition fields (`frame_id`, `timestamp_ns`,
    /// `exposure_us`, `kind`) and list it. An empty `entry.file` lets the writer
    /// choose the name; otherwise it must be a valid relative name not yet used.
    pub fn add_frame_entry(&mut self, mut entry: FrameEntry, plane: &Plane) -> Result<()> {
        if entry.file.is_empty() {
            let [sx, sy] = entry.shift_px;
            let stem = match entry.kind {
                FrameKind::Pattern => format!("frames/p{:02}_s{sx}_{sy}", entry.pitch_px),
                FrameKind::Dark => "frames/dark".to_string(),
                FrameKind::Flat => "frames/flat".to_string(),
            };
            entry.file = self.unique_name(&stem, self.frame_format.extension());
        } else {
            check_relative_path(&entry.file).map_err(|r| {
                CaptureError::invalid(&self.root, format!("file '{}' {r}", entry.file))
            })?;
            if self.used.contains(&entry.file) {
                return Err(CaptureError::invalid(
                    self.root.join(&entry.file),
                    "the file name is already used in this capture",
                ));
            }
            self.used.insert(entry.file.clone());
        }
        let path = self.root.join(&entry.file);
        if entry.kind == FrameKind::Pattern && entry.pitch_px == 0 {
            return Err(CaptureError::invalid(&path, "pitch_px must be at least 1"));
        }
        self.check_size(&path, plane, self.manifest.frame_size())?;
        ensure_parent(&path)?;
        // The frame's own record in its file, for tools that read TIFF tags
        // and not the manifest: the manifest entry as one line of JSON
        // (kind, pitch, shift, frame counter, timestamp, exposure).
        let description = serde_json::to_value(&entry)
            .and_then(|mut v| {
                // The manifest leaves out the default kind; a lone file says it.
                v["kind"] = serde_json::to_value(entry.kind)?;
                serde_json::to_string(&v)
            })
            .map_err(|e| CaptureError::invalid(&path, format!("describing the frame: {e}")))?;
        let bytes = self
            .frame_format
            .encode_described(&path, plane, Some(&description))?;
        write_atomic(&path, &bytes).map_err(|e| CaptureError::io(&path, e))?;
        self.manifest.frames.push(entry);
        Ok(())
    }

    /// Write a ground-truth layer (32-bit float TIFF) and list it.
    pub fn add_truth(&mut self, depth_t: f64, plane: &Plane) -> Result<()> {
        let name = format!("truth/layer_{}.tiff", self.manifest.truth.len());
        let path = self.root.join(&name);
        self.check_size(&path, plane, (self.manifest.width, self.manifest.height))?;
        ensure_parent(&path)?;
        image_io::write_tiff_f32(&path, plane)?;
        self.used.insert(name.clone());
        self.manifest.truth.push(TruthEntry {
            depth_t,
            file: name,
        });
        Ok(())
    }

    /// Record the scattering medium.
    pub fn set_medium(&mut self, medium: Medium) {
        self.manifest.medium = Some(medium);
    }

    /// Record free-form metadata (replaces any set before).
    pub fn set_metadata(&mut self, metadata: serde_json::Value) {
        self.manifest.metadata = metadata;
    }

    /// Validate and write `manifest.json` (atomically), completing the capture.
    pub fn finish(self) -> Result<Manifest> {
        let path = self.root.join(MANIFEST_FILE);
        self.manifest
            .validate()
            .map_err(|reason| CaptureError::BadManifest {
                path: path.clone(),
                reason,
            })?;
        // The frame files' renames, and their directories' entries, are
        // durable before the manifest names them.
        for sub in ["frames", "truth"] {
            let d = self.root.join(sub);
            if !d.is_dir() {
                continue;
            }
            sync_dir(&d).map_err(|e| CaptureError::io(&d, e))?;
        }
        sync_dir(&self.root).map_err(|e| CaptureError::io(&self.root, e))?;
        write_atomic(&path, self.manifest.to_json().as_bytes())
            .map_err(|e| CaptureError::io(&path, e))?;
        Ok(self.manifest)
    }
}

fn ensure_parent(path: &Path) -> Result<()> {
    match path.parent() {
        Some(parent) => std::fs::create_dir_all(parent).map_err(|e| CaptureError::io(parent, e)),
        None => Ok(()),
    }
}

/// A pattern frame prepared for the separation (Eq. 6) and the model fit:
/// `frame − dark` per pixel, clamped at 0 (a dark frame is the projector
/// black: the camera's offset and the scene's ambient light), after the
/// frame is on the projector grid. `lamina_calibration::FramePrep`, the one
/// preparation the daemon's recorder and `lamina solve` share, calls it.
pub fn dark_corrected(mut frame: Plane, dark: Option<&Plane>) -> Plane {
    if let Some(dark) = dark {
        for (value, offset) in frame.data.iter_mut().zip(&dark.data) {
            *value = (*value - offset).max(0.0);
        }
    }
    frame
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::atomic::durability;

    /// A TIFF frame carries its own record: its manifest entry as JSON in
    /// `ImageDescription`, and its pixels exactly as given.
    #[test]
    fn a_tiff_frame_describes_its_pattern_counter_and_timestamp() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("c");
        let mut w = CaptureWriter::create(&dir, 4, 3, FrameFormat::Tiff16).unwrap();
        let plane = Plane::from_fn(4, 3, |x, y| (x + 4 * y) as f32 * 100.0);
        let mut entry = FrameEntry::new(
            CheckerPattern {
                pitch_px: 6,
                shift_px: [2, 2],
            },
            "",
        );
        entry.frame_id = Some(41);
        entry.timestamp_ns = Some(1_234_567_890);
        entry.exposure_us = Some(5000.0);
        w.add_frame_entry(entry, &plane).unwrap();
        let manifest = w.finish().unwrap();
        let path = dir.join(&manifest.frames[0].file);
        let mut d = tiff::decoder::Decoder::new(std::fs::File::open(&path).unwrap()).unwrap();
        let description = d
            .get_tag_ascii_string(tiff::tags::Tag::ImageDescription)
            .unwrap();
        let v: serde_json::Value = serde_json::from_str(&description).unwrap();
        assert_eq!(v["pitch_px"], 6, "{v}");
        assert_eq!(v["shift_px"], serde_json::json!([2, 2]));
        assert_eq!(v["frame_id"], 41);
        assert_eq!(v["timestamp_ns"], 1_234_567_890u64);
        assert_eq!(v["kind"], "pattern");
        match d.read_image().unwrap() {
            tiff::decoder::DecodingResult::U16(px) => {
                let want: Vec<u16> = plane.data.iter().map(|v| *v as u16).collect();
                assert_eq!(px, want);
            }
            other => panic!("not 16-bit: {other:?}"),
        }
    }

    /// A capture directory's entry in `captures/` is fsynced when it is
    /// created, and the directory itself (holding `frames/`) before the
    /// manifest is renamed into it: after a power cut a manifest never names
    /// a directory or frames that are not there.
    #[test]
    fn the_capture_directory_is_durable_before_and_under_its_manifest() {
        let tmp = tempfile::tempdir().unwrap();
        let captures = tmp.path().join("captures");
        let dir = captures.join("job-1");
        durability::take();
        let mut w = CaptureWriter::create(&dir, 4, 3, FrameFormat::Tiff16).unwrap();
        assert_eq!(
            durability::take(),
            vec![format!("sync {}", captures.display())],
            "creating the directory"
        );
        let pattern = CheckerPattern {
            pitch_px: 3,
            shift_px: [0, 0],
        };
        w.add_frame(pattern, &Plane::filled(4, 3, 100.0)).unwrap();
        durability::take();
        w.finish().unwrap();
        let steps = durability::take();
        let manifest = format!("rename {}", dir.join(MANIFEST_FILE).display());
        let at = |step: &str| {
            steps
                .iter()
                .position(|s| s == step)
                .unwrap_or_else(|| panic!("no {step:?} in {steps:?}"))
        };
        assert!(
            at(&format!("sync {}", dir.join("frames").display())) < at(&manifest),
            "{steps:?}"
        );
        assert!(
            at(&format!("sync {}", dir.display())) < at(&manifest),
            "{steps:?}"
        );
    }
}
