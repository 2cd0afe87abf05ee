//! [`MockScene`]: what the simulated rig looks at (the layered object and its
//! medium) and how its devices behave (camera, timing, stage), built in or
//! read from a scene TOML file; and [`SceneError`].

use std::path::{Path, PathBuf};

use lamina_solver::forward::Layer;
use lamina_solver::textures::{TEXTURE_COUNT, texture};
use lamina_solver::{Medium, Plane, SolverError};
use serde::{Deserialize, Serialize};

use crate::alignment::Alignment;
use crate::clock::Timing;
use crate::sensor::CameraModel;

/// The simulated stage's mechanics. Every field has a default, so `[stage]`
/// may list any subset. Positions are millimetres from home, which is
/// `(0, 0)` and must lie within the travel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageModel {
    /// `[min, max]` travel of x, mm. Default `[0, 300]`.
    pub x_range_mm: [f64; 2],
    /// `[min, max]` travel of y, mm. Default `[0, 300]`.
    pub y_range_mm: [f64; 2],
    /// Speed of each axis (they move together), mm/s. Default 50.
    pub speed_mm_s: f64,
}

impl Default for StageModel {
    fn default() -> Self {
        Self {
            x_range_mm: [0.0, 300.0],
            y_range_mm: [0.0, 300.0],
            speed_mm_s: 50.0,
        }
    }
}

impl StageModel {
    /// Checks the ranges; on failure gives `(field, reason)`.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        for (field, [lo, hi]) in [
            ("x_range_mm", self.x_range_mm),
            ("y_range_mm", self.y_range_mm),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo <= 0.0 && 0.0 <= hi && lo < hi) {
                return Err((
                    field,
                    format!("[{lo}, {hi}] must be finite, increasing and contain home (0)"),
                ));
            }
        }
        if !(self.speed_mm_s.is_finite() && self.speed_mm_s > 0.0) {
            return Err((
                "speed_mm_s",
                format!("{} must be a positive number", self.speed_mm_s),
            ));
        }
        Ok(())
    }

    /// Where the stage is at power-on (unhomed): the middle of the travel.
    pub fn power_on_mm(&self) -> [f64; 2] {
        [
            0.5 * (self.x_range_mm[0] + self.x_range_mm[1]),
            0.5 * (self.y_range_mm[0] + self.y_range_mm[1]),
        ]
    }

    /// Whether `xy_mm` is within the travel.
    pub fn contains(&self, xy_mm: [f64; 2]) -> bool {
        let inside = |v: f64, [lo, hi]: [f64; 2]| v.is_finite() && v >= lo && v <= hi;
        inside(xy_mm[0], self.x_range_mm) && inside(xy_mm[1], self.y_range_mm)
    }
}

/// Projector (and camera) size of the built-in scene the daemon uses.
pub const BUILTIN_SIZE: u32 = 96;

/// Largest projector side a scene file may ask for.
pub const MAX_SIZE: u32 = 4096;

/// A scene that cannot be read or is not valid.
///
/// [`code`](Self::code) is stable (snake_case) and [`help`](Self::help) says
/// what to do, like [`lamina_drivers::DriverError`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SceneError {
    /// The scene file cannot be read.
    #[error("cannot read scene file {}: {source}", file.display())]
    Read {
        /// The scene file.
        file: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// The TOML does not parse, or has a missing, unknown or mistyped key.
    #[error("scene {}: {message}", file.display())]
    Syntax {
        /// The scene file.
        file: PathBuf,
        /// The parser's message (with line, column and key).
        message: String,
    },
    /// A value is out of its range.
    #[error("scene {}: {field}: {reason}", file.display())]
    Invalid {
        /// The scene file.
        file: PathBuf,
        /// The field (`layer[1].depth_t`, `medium.q`…).
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A layer's image is missing or cannot be decoded.
    #[error("scene {}: {field}: image {}: {reason}", file.display(), image.display())]
    LayerImage {
        /// The scene file.
        file: PathBuf,
        /// The field (`layer[0].image`).
        field: String,
        /// The image path, resolved against the scene file's folder.
        image: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The forward model rejects the scene.
    #[error("scene cannot be rendered: {0}")]
    Model(#[from] SolverError),
}

impl SceneError {
    /// Stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            Self::Read { .. } => "scene_unreadable",
            Self::Syntax { .. } => "scene_syntax",
            Self::Invalid { .. } => "scene_invalid",
            Self::LayerImage { .. } => "scene_layer_image",
            Self::Model(_) => "scene_model",
        }
    }

    /// What the operator can do about it.
    pub fn help(&self) -> &'static str {
        match self {
            Self::Read { .. } => "check the path of the scene file and its permissions",
            Self::Syntax { .. } => {
                "fix the key the message names; see mock-hw/scenes/two-layer.toml for every key"
            }
            Self::Invalid { .. } => "change the value the message names to one in its range",
            Self::LayerImage { .. } => {
                "image paths are relative to the scene file; use a grayscale PNG or TIFF, or builtin:N (0-14)"
            }
            Self::Model(_) => "check the medium and the layer depths of the scene",
        }
    }
}

/// The simulated world: medium and layers (the object), camera, timing and
/// stage (the devices).
#[derive(Clone, Debug)]
pub struct MockScene {
    /// The scattering medium.
    pub medium: Medium,
    /// The layers, top first, each on the projector grid.
    pub layers: Vec<Layer>,
    /// The camera sensor.
    pub camera: CameraModel,
    /// Device timing.
    pub timing: Timing,
    /// The XY stage.
    pub stage: StageModel,
    /// Camera resolution and misalignment behind the beam splitter.
    pub alignment: Alignment,
    /// Projector gamma: a raster level `v` emits `(v/255)^gamma` (1 = linear).
    pub projector_gamma: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneFile {
    medium: MediumFile,
    #[serde(default)]
    projector: Option<ProjectorFile>,
    #[serde(default)]
    layer: Vec<LayerFile>,
    #[serde(default)]
    camera: CameraModel,
    #[serde(default)]
    timing: Timing,
    #[serde(default)]
    stage: StageModel,
    #[serde(default)]
    alignment: Alignment,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MediumFile {
    q: f64,
    sigma_per_px: f64,
    #[serde(default)]
    psf_radius_px: Option<usize>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ProjectorFile {
    width: u32,
    height: u32,
    #[serde(default)]
    gamma: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LayerFile {
    image: String,
    depth_t: f64,
}

impl MockScene {
    /// The default scene of `lamina simulate` at `width × height`: texture 2
    /// at T = 5 over texture 5 at T = 15, q = 0.9, σ = 4 /px, PSF radius 32,
    /// with default camera, timing and stage.
    pub fn builtin(width: u32, height: u32) -> Self {
        let (w, h) = (width as usize, height as usize);
        Self {
            medium: Medium {
                psf_radius_px: 32,
                ..Medium::new(0.9, 4.0)
            },
            layers: vec![
                Layer {
                    depth_t: 5.0,
                    radiance: texture(2, w, h),
                },
                Layer {
                    depth_t: 15.0,
                    radiance: texture(5, w, h),
                },
            ],
            camera: CameraModel::default(),
            timing: Timing::default(),
            stage: StageModel::default(),
            alignment: Alignment::default(),
            projector_gamma: 1.0,
        }
    }

    /// Camera size `(width, height)`: the projector's unless `[alignment]`
    /// says otherwise.
    pub fn camera_size(&self) -> (u32, u32) {
        self.alignment.camera_size(self.size())
    }

    /// Reads a scene TOML file; layer images are relative to its folder.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self, SceneError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        parse(&text, base, path)
    }

    /// Parses scene TOML `text`; layer images are relative to `base_dir`.
    /// Errors name the file as `<base_dir>/<inline scene>`.
    pub fn from_toml_str(text: &str, base_dir: impl AsRef<Path>) -> Result<Self, SceneError> {
        let base = base_dir.as_ref();
        parse(text, base, &base.join("<inline scene>"))
    }

    /// Projector size `(width, height)`; `(0, 0)` without layers.
    pub fn size(&self) -> (u32, u32) {
        self.layers.first().map_or((0, 0), |l| {
            (l.radiance.width as u32, l.radiance.height as u32)
        })
    }

    /// The ground truth: each layer's depth and radiance slice.
    pub fn truth(&self) -> &[Layer] {
        &self.layers
    }

    /// The solver's view of the object.
    pub fn solver_scene(&self) -> lamina_solver::forward::Scene {
        lamina_solver::forward::Scene {
            medium: self.medium,
            layers: self.layers.clone(),
        }
    }
}

fn parse(text: &str, base: &Path, file: &Path) -> Result<MockScene, SceneError> {
    let raw: SceneFile = toml::from_str(text).map_err(|e| SceneError::Syntax {
        file: file.to_path_buf(),
        message: e.to_string().trim_end().to_string(),
    })?;
    let invalid = |field: &str, reason: String| SceneError::Invalid {
        file: file.to_path_buf(),
        field: field.to_string(),
        reason,
    };
    let medium = Medium {
        psf_radius_px: raw.medium.psf_radius_px.unwrap_or(32),
        ..Medium::new(raw.medium.q, raw.medium.sigma_per_px)
    };
    if !(medium.q > -1.0 && medium.q < 1.0) {
        return Err(invalid(
            "medium.q",
            format!("{} must be in (-1, 1)", medium.q),
        ));
    }
    if !(medium.sigma_per_px.is_finite() && medium.sigma_per_px > 0.0) {
        return Err(invalid(
            "medium.sigma_per_px",
            format!("{} must be a positive number", medium.sigma_per_px),
        ));
    }
    if medium.psf_radius_px == 0 || medium.psf_radius_px > 256 {
        return Err(invalid(
            "medium.psf_radius_px",
            format!("{} must be in 1..=256", medium.psf_radius_px),
        ));
    }
    let (w, h) = raw
        .projector
        .as_ref()
        .map_or((BUILTIN_SIZE, BUILTIN_SIZE), |p| (p.width, p.height));
    let projector_gamma = raw.projector.as_ref().and_then(|p| p.gamma).unwrap_or(1.0);
    if !(projector_gamma.is_finite() && (0.2..=5.0).contains(&projector_gamma)) {
        return Err(invalid(
            "projector.gamma",
            format!("{projector_gamma} must be in 0.2..=5"),
        ));
    }
    for (field, v) in [("projector.width", w), ("projector.height", h)] {
        if v == 0 || v > MAX_SIZE {
            return Err(invalid(field, format!("{v} must be in 1..={MAX_SIZE}")));
        }
    }
    if raw.layer.is_empty() {
        return Err(invalid(
            "layer",
            "a scene needs at least one [[layer]] with image and depth_t".into(),
        ));
    }
    let mut layers = Vec::with_capacity(raw.layer.len());
    for (i, l) in raw.layer.iter().enumerate() {
        if !(l.depth_t.is_finite() && l.depth_t > 1.0) {
            return Err(invalid(
                &format!("layer[{i}].depth_t"),
                format!(
                    "optical depth T = {} must be > 1 (the RTE series diverges at T <= 1)",
                    l.depth_t
                ),
            ));
        }
        let radiance = load_image(&l.image, base, file, i, w as usize, h as usize)?;
        layers.push(Layer {
            depth_t: l.depth_t,
            radiance,
        });
    }
    if let Err((field, reason)) = raw.camera.validate() {
        return Err(invalid(&format!("camera.{field}"), reason));
    }
    if let Err((field, reason)) = raw.timing.validate() {
        return Err(invalid(&format!("timing.{field}"), reason));
    }
    if let Err((field, reason)) = raw.stage.validate() {
        return Err(invalid(&format!("stage.{field}"), reason));
    }
    if let Err((field, reason)) = raw.alignment.validate() {
        return Err(invalid(&format!("alignment.{field}"), reason));
    }
    Ok(MockScene {
        medium,
        layers,
        camera: raw.camera,
        timing: raw.timing,
        stage: raw.stage,
        alignment: raw.alignment,
        projector_gamma,
    })
}

/// A layer's radiance: `builtin:N`, or an image file resampled to `w × h`
/// and scaled by its maximum to `[0, 1]` (as `lamina simulate` does).
fn load_image(
    spec: &str,
    base: &Path,
    file: &Path,
    index: usize,
    w: usize,
    h: usize,
) -> Result<Plane, SceneError> {
    let field = format!("layer[{index}].image");
    if let Some(id) = spec.strip_prefix("builtin:") {
        return match id.parse::<usize>() {
            Ok(id) if id < TEXTURE_COUNT => Ok(texture(id, w, h)),
            _ => Err(SceneError::Invalid {
                file: file.to_path_buf(),
                field,
                reason: format!(
                    "'{spec}': builtin textures are builtin:0 to builtin:{}",
                    TEXTURE_COUNT - 1
                ),
            }),
        };
    }
    let image = base.join(spec);
    let bad = |reason: String| SceneError::LayerImage {
        file: file.to_path_buf(),
        field: field.clone(),
        image: image.clone(),
        reason,
    };
    if spec.is_empty() {
        return Err(bad("the image path is empty".into()));
    }
    if !image.is_file() {
        return Err(bad("no such file".into()));
    }
    lamina_capture::read_radiance(&image, w, h).map_err(|e| bad(e.to_string()))
}
