//! `lamina-capture`: all file I/O of lamina — the `lamina.capture/1` and
//! `/2` capture directory, single-image TIFF/PNG reading and writing, atomic writes, and the
//! writers of a run's `results/` directory. The solver crate stays pure numerics.
//!
//! - [`CaptureDir`] opens a capture and streams its frames as
//!   [`Plane`](lamina_solver::Plane)s with their
//!   [`CheckerPattern`](lamina_solver::pattern::CheckerPattern)s.
//!   `lamina_calibration::solver_frames` gives them as the solver takes
//!   them (onto the grid with the calibration the manifest names, then
//!   [`dark_corrected`]), exactly as the daemon prepares them.
//! - [`CaptureWriter`] writes one, frame by frame, manifest last.
//! - [`read_plane`], [`write_tiff_f32`], [`write_tiff_u16`], [`write_png_u16`],
//!   [`write_png_u8_preview`], [`robust_range`]: single images.
//! - [`write_results`] writes a solve's whole `results/` directory (slices,
//!   depth profile, thickness, the typed [`Summary`]) and swaps it in
//!   atomically; [`read_summary`] reads the summary back. The daemon and
//!   `lamina solve` write through it, the API reads through it.
//! - [`write_slice`], [`write_depth_profile`], [`write_thickness`]: single results.
//! - [`write_atomic`]: temp file, fsync, rename, fsync the directory.
//! - [`CaptureError`]: every error names its file and has a stable
//!   [`code`](CaptureError::code) and a [`help`](CaptureError::help) text.
//!
//! # The format `lamina.capture/1`
//!
//! A capture is a directory holding `manifest.json` and the image files it
//! names (by convention under `frames/` and `truth/`):
//!
//! ```json
//! { "format": "lamina.capture/1", "width": 256, "height": 256,
//!   "frames": [ {"pitch_px": 3, "shift_px": [0, 0], "file": "frames/p03_s0_0.tiff"},
//!               {"pitch_px": 3, "shift_px": [1, 1], "file": "frames/p03_s1_1.tiff",
//!                "frame_id": 1, "timestamp_ns": 1700000000000000000,
//!                "exposure_us": 8000.0, "kind": "pattern"} ],
//!   "medium": {"q": 0.9, "sigma_per_px": 4.0, "psf_radius_px": 32,
//!              "psf_normalization": "unit_sum"},
//!   "truth": [ {"depth_t": 5.0, "file": "truth/layer_0.tiff"} ],
//!   "metadata": { "anything": "free JSON" } }
//! ```
//!
//! - `format` must be `"lamina.capture/1"` (frames on the projector grid) or
//!   `"lamina.capture/2"` (raw camera frames); any other value is refused
//!   ("unsupported capture format 'X': this lamina reads …"), checked before
//!   any other field.
//! - `width`, `height` (> 0): the projector grid. Every truth image is on
//!   this grid, and so is every frame of format 1.
//! - `camera` (format 2 only, required there): `{width, height, bit_depth}`
//!   of the raw frames, each stored exactly as the camera read it out.
//! - `calibration` (format 2): what puts the raw frames on the grid: `align`
//!   and `field` (each `{id, created, files: [{name, sha256}], detail}`, an
//!   artefact under the data directory's `calibrations/`), `interpolation`,
//!   `nominal_resize` (no alignment: the frame stretched onto the grid) and
//!   `uncalibrated`.
//! - `frames` (required, may be empty), in acquisition order: `pitch_px` (checker
//!   square size, ≥ 1 for pattern frames), `shift_px` `[s_x, s_y]`, `file`; and
//!   the optional acquisition fields `frame_id` (u64), `timestamp_ns` (u64,
//!   since the Unix epoch), `exposure_us` (f64 ≥ 0) and `kind` (`"pattern"`,
//!   the default, `"dark"` or `"flat"`).
//! - `medium` (optional): the scattering medium, as
//!   [`lamina_solver::Medium`].
//! - `truth` (optional): ground-truth layers of simulated captures, each an
//!   optical depth `depth_t` and a `file`.
//! - `metadata` (optional): any JSON.
//! - File names are relative to the directory, `/`-separated, without `..`,
//!   absolute paths or drive letters, and each names one file only once.
//! - **Unknown fields are refused** everywhere except inside `metadata`, so a
//!   typo (`"widht"`) is an error instead of being silently ignored. A future
//!   format version that adds fields changes `format`.
//! - Images: single-channel (grayscale), linear, 8- or 16-bit unsigned PNG or
//!   TIFF, or 32-bit float TIFF (recognised by content, not extension).
//!   Integer samples are read as counts (a `u16` 1000 is 1000.0); float as is.
//! - Writers write every file atomically and the manifest last, so a directory
//!   without `manifest.json` is an incomplete capture.

mod atomic;
mod capture;
mod error;
mod image_io;
mod manifest;
mod ome_stack;
mod results;
mod run_results;
mod schemas;

pub use atomic::write_atomic;
pub use capture::{CaptureDir, CaptureWriter, FrameFormat, MANIFEST_FILE, dark_corrected};
pub use error::{CaptureError, Result};
pub use image_io::{
    decode_plane, quantize_u16, read_plane, read_radiance, robust_range, write_png_u8_preview,
    write_png_u16, write_tiff_f32, write_tiff_u16,
};
pub use manifest::{
    ArtefactFile, ArtefactUse, CalibrationUse, CameraFrames, FrameEntry, FrameKind, Manifest,
    TruthEntry,
};
pub use ome_stack::{Provenance, VALUE_MEANING, encode_ome_stack, write_ome_stack};
pub use results::{
    DepthProfile, depth_profile_svg, thickness_image, viridis, write_depth_profile, write_slice,
    write_thickness,
};
pub use run_results::{
    SLICE_STACK_FILE, SUMMARY_FILE, Summary, SummaryMedium, SummarySelection, TruthScore,
    read_summary, truth_scores, write_results,
};
pub use schemas::{manifest_schema, published_schemas, summary_schema};

/// The capture format of frames on the projector grid (simulations, rigs
/// that need no correction).
pub const FORMAT: &str = "lamina.capture/1";
/// The capture format of raw camera frames: each frame exactly as the
/// camera gave it (`camera` gives its size and bit depth), with the
/// calibration artefacts that put it on the projector grid named in
/// `calibration` (id and checksums). Whoever solves applies them.
pub const FORMAT_RAW: &str = "lamina.capture/2";
