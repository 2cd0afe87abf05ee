//! [`MockScene`]: what the simulated rig looks at (the layered object and its
//! medium, either one field of view or a [`Painting`] larger than it) and
//! how its devices behave (camera, timing, stage), built in or read from a
//! scene TOML file; and [`SceneError`].

use std::path::{Path, PathBuf};

use lamina_solver::forward::Layer;
use lamina_solver::textures::{TEXTURE_COUNT, texture};
use lamina_solver::{Medium, Plane, SolverError};
use serde::{Deserialize, Serialize};

use crate::alignment::Alignment;
use crate::clock::Timing;
use crate::natural::natural_texture;
use crate::painting::{MAX_PAINTING_SIZE, Painting};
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
pub const MAX_SIZE: u32 = crate::painting::MAX_FIELD_SIZE;

/// Scale of [`MockScene::builtin_painting`]: pixels per mm of painting
/// (0.1 mm per projector px).
pub const BUILTIN_PX_PER_MM: f64 = 10.0;

/// Size of [`MockScene::builtin_painting`] in fields of view, `(across,
/// down)`.
pub const BUILTIN_PAINTING_FIELDS: (f64, f64) = (3.5, 3.0);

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
                "image paths are relative to the scene file; use a grayscale PNG or TIFF, builtin:N (0-14) or natural:SEED"
            }
            Self::Model(_) => "check the medium and the layer depths of the scene",
        }
    }
}

/// The simulated world: medium and layers (the object), camera, timing and
/// stage (the devices).
///
/// Without [`painting`](Self::painting) the layers are the field of view,
/// on the projector grid, wherever the stage is. With it they are the whole
/// painting, and the camera sees the field-of-view window under the stage
/// (see [`Painting`]).
#[derive(Clone, Debug)]
pub struct MockScene {
    /// The scattering medium.
    pub medium: Medium,
    /// The layers, top first: on the projector grid, or the whole painting.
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
    /// `Some`: the layers are a painting larger than the field of view.
    pub painting: Option<Painting>,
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
    #[serde(default)]
    painting: Option<PaintingFile>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PaintingFile {
    px_per_mm: f64,
    #[serde(default)]
    width: Option<u32>,
    #[serde(default)]
    height: Option<u32>,
    #[serde(default)]
    background: Option<f32>,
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
        Self::with_builtin_devices(vec![
            Layer {
                depth_t: 5.0,
                radiance: texture(2, w, h),
            },
            Layer {
                depth_t: 15.0,
                radiance: texture(5, w, h),
            },
        ])
    }

    /// `layers` in the built-in medium (q = 0.9, σ = 4 /px, PSF radius 32)
    /// with default camera, timing, stage and alignment.
    fn with_builtin_devices(layers: Vec<Layer>) -> Self {
        Self {
            medium: Medium {
                psf_radius_px: 32,
                ..Medium::new(0.9, 4.0)
            },
            layers,
            camera: CameraModel::default(),
            timing: Timing::default(),
            stage: StageModel::default(),
            alignment: Alignment::default(),
            projector_gamma: 1.0,
            painting: None,
        }
    }

    /// A painting [`BUILTIN_PAINTING_FIELDS`] fields of view of
    /// `field_width × field_height` across and down (336 × 288 px at
    /// [`BUILTIN_SIZE`]), at [`BUILTIN_PX_PER_MM`] (33.6 × 28.8 mm), for
    /// scans without files: like [`builtin`](Self::builtin) (same medium,
    /// depths T = 5 and 15, default camera and timing), but its layers are
    /// natural textures (`natural:1` over `natural:2`, see
    /// [`natural_texture`](crate::natural_texture)) that register
    /// unambiguously anywhere. Background 0 beyond the edge. The stage's
    /// travel is the painting, `[0, width]` × `[0, height]` mm, so at
    /// power-on (the middle of the travel) the camera sees its middle.
    pub fn builtin_painting(field_width: u32, field_height: u32) -> Self {
        let (w, h) = builtin_painting_size(field_width, field_height);
        let painting = Painting {
            px_per_mm: BUILTIN_PX_PER_MM,
            field_width,
            field_height,
            background: 0.0,
        };
        let (w_mm, h_mm) = (w as f64 / BUILTIN_PX_PER_MM, h as f64 / BUILTIN_PX_PER_MM);
        Self {
            stage: StageModel {
                x_range_mm: [0.0, w_mm],
                y_range_mm: [0.0, h_mm],
                ..StageModel::default()
            },
            painting: Some(painting),
            ..Self::with_builtin_devices(vec![
                Layer {
                    depth_t: 5.0,
                    radiance: natural_texture(1, w, h),
                },
                Layer {
                    depth_t: 15.0,
                    radiance: natural_texture(2, w, h),
                },
            ])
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

    /// Projector size `(width, height)`, the field of view: the layers'
    /// size (`(0, 0)` without layers), or a painting's field.
    pub fn size(&self) -> (u32, u32) {
        if let Some(p) = &self.painting {
            return (p.field_width, p.field_height);
        }
        self.painting_size()
    }

    /// Size of the layer images `(width, height)`: the whole painting, or
    /// the field of view of a scene that is not a painting.
    pub fn painting_size(&self) -> (u32, u32) {
        self.layers.first().map_or((0, 0), |l| {
            (l.radiance.width as u32, l.radiance.height as u32)
        })
    }

    /// mm of painting per projector px, for a painting.
    pub fn mm_per_px(&self) -> Option<f64> {
        self.painting.as_ref().map(Painting::mm_per_px)
    }

    /// Each layer's depth and radiance slice: the ground truth of a scene
    /// that is the field of view; the whole painting of a painting (the
    /// truth of one tile is [`window_truth`](Self::window_truth)).
    pub fn truth(&self) -> &[Layer] {
        &self.layers
    }

    /// The whole painting's layers (to score a mosaic against), for a
    /// painting.
    pub fn painting_truth(&self) -> Option<&[Layer]> {
        self.painting.as_ref().map(|_| self.layers.as_slice())
    }

    /// The ground truth of the field of view with the stage at `xy_mm`:
    /// each layer's window of the painting (see [`Painting`]), or the
    /// layers of a scene that is not a painting (wherever the stage is).
    pub fn window_truth(&self, xy_mm: [f64; 2]) -> Vec<Layer> {
        match &self.painting {
            None => self.layers.clone(),
            Some(p) => self
                .layers
                .iter()
                .map(|l| Layer {
                    depth_t: l.depth_t,
                    radiance: p.window(&l.radiance, xy_mm),
                })
                .collect(),
        }
    }

    /// The solver's view of the object: the layers as they are (the whole
    /// painting of a painting, which the camera never sees at once).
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
    let painting = match &raw.painting {
        None => None,
        Some(p) => Some(painting(p, &raw.layer, (w, h), base, file)?),
    };
    // The layer images' size: the projector grid, or the whole painting.
    let (lw, lh) = painting.as_ref().map_or((w, h), |(_, size)| *size);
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
        let radiance = load_image(&l.image, base, file, i, lw as usize, lh as usize)?;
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
        painting: painting.map(|(p, _)| p),
    })
}

/// Painting size of `field_width × field_height` fields of view at
/// [`BUILTIN_PAINTING_FIELDS`].
fn builtin_painting_size(field_width: u32, field_height: u32) -> (usize, usize) {
    let (across, down) = BUILTIN_PAINTING_FIELDS;
    (
        (across * f64::from(field_width)).round() as usize,
        (down * f64::from(field_height)).round() as usize,
    )
}

/// The `[painting]` table: the painting (its field is the projector grid
/// `field`) and the size of its layer images, given or the first image
/// file's own.
fn painting(
    raw: &PaintingFile,
    layers: &[LayerFile],
    field: (u32, u32),
    base: &Path,
    file: &Path,
) -> Result<(Painting, (u32, u32)), SceneError> {
    let invalid = |field: &str, reason: String| SceneError::Invalid {
        file: file.to_path_buf(),
        field: format!("painting.{field}"),
        reason,
    };
    let painting = Painting {
        px_per_mm: raw.px_per_mm,
        field_width: field.0,
        field_height: field.1,
        background: raw.background.unwrap_or(0.0),
    };
    if let Err((field, reason)) = painting.validate() {
        return Err(invalid(field, reason));
    }
    let size = match (raw.width, raw.height) {
        (Some(w), Some(h)) => (w, h),
        (None, None) => {
            let Some((i, l)) = layers
                .iter()
                .enumerate()
                .find(|(_, l)| !is_procedural(&l.image))
            else {
                return Err(invalid(
                    "width",
                    "a painting whose layers are all builtin: or natural: textures needs width and height".into(),
                ));
            };
            let image = base.join(&l.image);
            let plane = lamina_capture::read_plane(&image).map_err(|e| SceneError::LayerImage {
                file: file.to_path_buf(),
                field: format!("layer[{i}].image"),
                image: image.clone(),
                reason: e.to_string(),
            })?;
            (plane.width as u32, plane.height as u32)
        }
        (Some(_), None) => {
            return Err(invalid(
                "height",
                "give both width and height, or neither".into(),
            ));
        }
        (None, Some(_)) => {
            return Err(invalid(
                "width",
                "give both width and height, or neither".into(),
            ));
        }
    };
    for (field, v) in [("width", size.0), ("height", size.1)] {
        if v == 0 || v > MAX_PAINTING_SIZE {
            return Err(invalid(
                field,
                format!("{v} px must be in 1..={MAX_PAINTING_SIZE}"),
            ));
        }
    }
    Ok((painting, size))
}

/// Whether a layer's image is generated, not read from a file.
fn is_procedural(spec: &str) -> bool {
    spec.starts_with("builtin:") || spec.starts_with("natural:")
}

/// A layer's radiance: `builtin:N`, `natural:SEED`, or an image file
/// resampled to `w × h` and scaled by its maximum to `[0, 1]` (as
/// `lamina simulate` does).
fn load_image(
    spec: &str,
    base: &Path,
    file: &Path,
    index: usize,
    w: usize,
    h: usize,
) -> Result<Plane, SceneError> {
    let field = format!("layer[{index}].image");
    if let Some(seed) = spec.strip_prefix("natural:") {
        return match seed.parse::<u64>() {
            Ok(seed) => Ok(natural_texture(seed, w, h)),
            Err(_) => Err(SceneError::Invalid {
                file: file.to_path_buf(),
                field,
                reason: format!("'{spec}': natural textures are natural:SEED, SEED a number"),
            }),
        };
    }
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
