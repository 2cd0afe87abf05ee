//! The paper's §5.1 simulation experiments as reusable protocols: the validity of
//! the approximation of Eq. 10 (Fig. 4), the two-layer recovery of Table 1 and the
//! three-layer example of Fig. 5. `lamina reproduce` prints them beside the
//! paper's numbers; the test suite runs them at reduced sizes.

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::error::Result;
use crate::forward::{Layer, Scene};
use crate::metrics::zncc;
use crate::pattern::{CheckerPattern, PhaseScheme, default_pitches};
use crate::pipeline::{DepthChoice, Pipeline, SolveOptions, SolveOutput};
use crate::plane::Plane;
use crate::psf::Medium;
use crate::ratio::NoStore;
use crate::separate::StreamingSeparator;
use crate::simulate::{Noise, add_noise, render_capture};
use crate::textures::{TEXTURE_COUNT, texture};

/// A simulated layered scene with its capture.
#[derive(Debug, Clone)]
pub struct SimulatedCapture {
    /// The scene (truth).
    pub scene: Scene,
    /// Frames in plan order.
    pub frames: Vec<(CheckerPattern, Plane)>,
}

/// Render a capture of `layers` (texture id, T) at `size` px.
pub fn simulate_textures(
    layers: &[(usize, f64)],
    size: usize,
    medium: Medium,
    scheme: PhaseScheme,
    noise: Noise,
    seed: u64,
) -> Result<SimulatedCapture> {
    let planes: Vec<(Plane, f64)> = layers
        .iter()
        .map(|&(id, t)| (texture(id, size, size), t))
        .collect();
    simulate_planes(&planes, medium, scheme, noise, seed)
}

/// Render a capture of `layers` (radiance, T), all of one size: scenes from
/// images other than the built-in textures (photographs, in the tests).
pub fn simulate_planes(
    layers: &[(Plane, f64)],
    medium: Medium,
    scheme: PhaseScheme,
    noise: Noise,
    seed: u64,
) -> Result<SimulatedCapture> {
    let scene = Scene {
        medium,
        layers: layers
            .iter()
            .map(|(radiance, t)| Layer {
                depth_t: *t,
                radiance: radiance.clone(),
            })
            .collect(),
    };
    let plan = scheme.plan(&default_pitches());
    let mut rendered = render_capture(&scene, &plan)?;
    add_noise(&mut rendered, noise, seed)?;
    Ok(SimulatedCapture {
        scene,
        frames: plan.into_iter().zip(rendered).collect(),
    })
}

/// Solve a simulated capture with `opts`.
pub fn solve_capture(capture: &SimulatedCapture, opts: &SolveOptions) -> Result<SolveOutput> {
    let mut p = Pipeline::new(capture.scene.medium, opts.clone())?;
    for (pat, f) in &capture.frames {
        p.push(*pat, f.clone())?;
    }
    p.finish(&NoStore, &|| false, &|_, _, _| {})
}

/// ZNCC of each true layer against the recovered slice nearest in depth.
pub fn layer_scores(capture: &SimulatedCapture, out: &SolveOutput) -> Vec<f64> {
    capture
        .scene
        .layers
        .iter()
        .map(|l| {
            let i = (0..out.depths.len())
                .min_by(|&a, &b| {
                    (out.depths[a] - l.depth_t)
                        .abs()
                        .total_cmp(&(out.depths[b] - l.depth_t).abs())
                })
                .expect("at least one slice");
            zncc(&l.radiance, &out.slices[i])
        })
        .collect()
}

/// Crosstalk of a solve (issue 19): the largest [`metrics::crosstalk`] of a
/// recovered slice with the truth of a layer it does not recover (a slice
/// recovers the true layer nearest it in depth). A slice that carries another
/// layer's structure (the top layer's texture printed through into the bottom
/// slice) scores high; what the two truths share by themselves does not
/// count. 0 when the scene has one layer.
///
/// [`metrics::crosstalk`]: crate::metrics::crosstalk
pub fn crosstalk(capture: &SimulatedCapture, out: &SolveOutput) -> f64 {
    layer_crosstalk(&capture.scene.layers, out)
}

/// [`crosstalk`] against the true `layers` of a scene.
pub fn layer_crosstalk(layers: &[Layer], out: &SolveOutput) -> f64 {
    out.slices
        .iter()
        .zip(&out.depths)
        .flat_map(|(slice, &depth)| {
            let own = (0..layers.len())
                .min_by(|&a, &b| {
                    (layers[a].depth_t - depth)
                        .abs()
                        .total_cmp(&(layers[b].depth_t - depth).abs())
                })
                .expect("the scene has layers");
            layers
                .iter()
                .enumerate()
                .filter(move |(j, _)| *j != own)
                .map(move |(_, l)| {
                    crate::metrics::crosstalk(slice, &layers[own].radiance, &l.radiance)
                })
        })
        .fold(0.0, f64::max)
}

/// Max, mean and min.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct Stats {
    /// Largest value.
    pub max: f64,
    /// Mean value.
    pub mean: f64,
    /// Smallest value.
    pub min: f64,
}

impl Stats {
    /// Of a non-empty list.
    pub fn of(v: &[f64]) -> Stats {
        let n = v.len().max(1) as f64;
        Stats {
            max: v.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            mean: v.iter().sum::<f64>() / n,
            min: v.iter().cloned().fold(f64::INFINITY, f64::min),
        }
    }
}

/// Settings of the Table-1 protocol.
#[derive(Clone, Debug, Serialize)]
pub struct Table1Protocol {
    /// Number of scenes (the paper: 20).
    pub scenes: usize,
    /// Side of the square scenes, px.
    pub size: usize,
    /// Depths of the two layers.
    pub depths: [f64; 2],
    /// Medium (σ = 24/px, q = 0.9 by default).
    pub medium: Medium,
    /// Phase scheme (full18).
    pub scheme: PhaseScheme,
    /// Camera noise.
    pub noise: Noise,
    /// Seed of the texture pairing and noise.
    pub seed: u64,
}

impl Default for Table1Protocol {
    fn default() -> Self {
        Self {
            scenes: 20,
            size: 96,
            depths: [5.0, 15.0],
            medium: Medium::new(0.9, 24.0),
            scheme: PhaseScheme::Full18,
            noise: Noise::None,
            seed: 2015,
        }
    }
}

/// The texture pairs of the protocol: distinct textures, drawn at random from the 15.
pub fn texture_pairs(scenes: usize, seed: u64) -> Vec<(usize, usize)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..scenes)
        .map(|_| {
            let mut ids: Vec<usize> = (0..TEXTURE_COUNT).collect();
            ids.shuffle(&mut rng);
            let _ = rng.random::<u8>();
            (ids[0], ids[1])
        })
        .collect()
}

/// One scene's outcome.
#[derive(Clone, Debug, Serialize)]
pub struct SceneOutcome {
    /// Texture ids (top, bottom).
    pub textures: (usize, usize),
    /// Depths the solve recovered.
    pub depths: Vec<f64>,
    /// ZNCC per true layer (top, bottom).
    pub zncc: Vec<f64>,
    /// Whether every true depth was found within `tolerance` and nothing else.
    pub found: bool,
    /// [`crosstalk`] of the solve.
    pub crosstalk: f64,
    /// Solve wall time, s.
    pub seconds: f64,
}

/// Relative tolerance of "found": within 10% of the true `T`.
pub const FOUND_TOLERANCE: f64 = 0.10;

/// Whether `selected` is exactly the `truth` depths, each within 10%.
pub fn depths_found(truth: &[f64], selected: &[f64]) -> bool {
    truth.len() == selected.len()
        && truth.iter().all(|&t| {
            selected
                .iter()
                .any(|&s| (s - t).abs() <= FOUND_TOLERANCE * t + 1e-9)
        })
}

/// Run the Table-1 protocol with `opts` (depths given or automatic). Scenes run
/// one after another (each solve is parallel inside); `progress(done, total)`.
pub fn table1(
    protocol: &Table1Protocol,
    opts: &SolveOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<SceneOutcome>> {
    let pairs = texture_pairs(protocol.scenes, protocol.seed);
    let mut out = Vec::new();
    for (i, &(top, bottom)) in pairs.iter().enumerate() {
        let cap = simulate_textures(
            &[(top, protocol.depths[0]), (bottom, protocol.depths[1])],
            protocol.size,
            protocol.medium,
            protocol.scheme,
            protocol.noise,
            protocol.seed + i as u64,
        )?;
        let started = std::time::Instant::now();
        let res = solve_capture(&cap, opts)?;
        let seconds = started.elapsed().as_secs_f64();
        let found = depths_found(&protocol.depths, &res.depths);
        out.push(SceneOutcome {
            textures: (top, bottom),
            depths: res.depths.clone(),
            zncc: layer_scores(&cap, &res),
            crosstalk: crosstalk(&cap, &res),
            found,
            seconds,
        });
        progress(i + 1, pairs.len());
    }
    Ok(out)
}

/// Options with the protocol's true depths given.
pub fn given_depths(opts: &SolveOptions, depths: &[f64]) -> SolveOptions {
    SolveOptions {
        depths: DepthChoice::Given(depths.to_vec()),
        ..opts.clone()
    }
}

/// One cell of the approximation experiment (Fig. 4).
#[derive(Clone, Debug, Serialize)]
pub struct ApproximationCell {
    /// Optical depth.
    pub depth_t: f64,
    /// Pitch, px.
    pub pitch_px: u32,
    /// Mean ZNCC over textures between `D_T(p)` and `R_T`.
    pub mean_zncc: f64,
}

/// Fig. 4: one-layer scenes, ZNCC between the direct component `D_T(p)` of Eq. 6
/// and the radiance slice, for each depth and pitch, averaged over textures.
pub fn approximation(
    depths: &[f64],
    textures: usize,
    size: usize,
    medium: Medium,
    scheme: PhaseScheme,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<ApproximationCell>> {
    let pitches = default_pitches();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let per_depth: Vec<Vec<ApproximationCell>> = depths
        .iter()
        .map(|&t| -> Result<Vec<ApproximationCell>> {
            let scores: Vec<Vec<f64>> = (0..textures)
                .into_par_iter()
                .map(|id| -> Result<Vec<f64>> {
                    let cap = simulate_textures(&[(id, t)], size, medium, scheme, Noise::None, 0)?;
                    let mut sep = StreamingSeparator::new();
                    for (p, f) in &cap.frames {
                        sep.push(p, f)?;
                    }
                    let truth = &cap.scene.layers[0].radiance;
                    let z = sep
                        .finish()?
                        .iter()
                        .map(|s| zncc(&s.direct, truth))
                        .collect();
                    progress(
                        done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1,
                        depths.len() * textures,
                    );
                    Ok(z)
                })
                .collect::<Result<_>>()?;
            Ok(pitches
                .iter()
                .enumerate()
                .map(|(i, &p)| ApproximationCell {
                    depth_t: t,
                    pitch_px: p,
                    mean_zncc: scores.iter().map(|s| s[i]).sum::<f64>() / scores.len() as f64,
                })
                .collect())
        })
        .collect::<Result<_>>()?;
    Ok(per_depth.into_iter().flatten().collect())
}
