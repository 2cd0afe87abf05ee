//! Model-based inversion of Eq. 19 (`--method model`): the radiance slices fitted to
//! all frames at once.
//!
//! For fixed depths the frame under pattern `f` is linear in the slices,
//! `L_f = Σ_i F_{i,f} R_i` with
//! `F_{i,f} R = crop(h_i * (P_{i,f} ∘ pad(R)))`, `P_{i,f} = l_f * h_i`
//! on the domain padded by the kernel radius `r` (see [`crate::forward`] for the
//! padding conventions), and `pad` the mirror padding, whose adjoint folds the
//! border back onto the domain. [`invert`] minimises
//!
//! `Σ_f ‖Σ_i F_{i,f} R_i − L_f‖² + λ Σ_i ‖∇R_i‖²`
//!
//! by preconditioned conjugate gradients on the normal equations (CGLS form: the
//! frame residuals are updated, so the reported residual is exact). One iteration
//! costs, per frame, `L + 1` FFTs for `F p` (the layer spectra are summed before the
//! single inverse FFT) and `1 + L` for the adjoint (one FFT of the residual shared
//! by all layers), on a grid of `fast_len(W + 2r) × fast_len(H + 2r)`.
//!
//! ## Preconditioning (measured; the frequency block is the default)
//!
//! Two preconditioners are implemented and selectable ([`Preconditioner`]):
//!
//! * `FrequencyBlock`: the normal operator `Σ_f D(P_{i,f}) H_iᵀ H_j D(P_{j,f})`
//!   replaced by its stationary (Fourier-diagonal) part, a block convolution with
//!   kernel `K_ij(τ) = c_ij(τ) · g_ij(τ)`, `c_ij` the exact pattern
//!   cross-correlation (from one `2p × 2p` period of every `l * h`), `g_ij = h_i ⋆ h_j`;
//!   an `L × L` Hermitian block per frequency, inverted by Cholesky.
//! * `Jacobi`: the diagonal `Σ_f P_{i,f}(u)² Σ h_i²` per layer and pixel.
//!
//! What is fastest depends on the start. **From a zero start** both slow
//! convergence down (64², noiseless, two layers at T = 5, 15, σ = 4, diagonal3,
//! 30 iterations: none 0.977/0.907 ZNCC, Jacobi 0.913/0.693, frequency block
//! 0.906/0.480): the pattern modulation couples frequencies strongly — diagonal
//! shifts never move the checker along its anti-diagonal harmonic — and the
//! Fourier-diagonal part underestimates the curvature of the deep layer's high
//! frequencies. **From the Eq. 17 solution**, which the pipeline always passes,
//! the frequency block wins by far: on the same 64² scene, 60 iterations give
//! 0.9997/0.973 against 0.974/0.424 without it; on the 256² noisy (0.002)
//! capture 0.998/0.957 against 0.969/0.432. Eq. 17 already gets the coupled
//! low-frequency part right, and what is left is the deep layer's
//! high-frequency detail that the block inverse scales up. So it is the default.
//!
//! ## Regularisation and stopping (measured; the defaults)
//!
//! The gradient penalty `μ` sets how fast the deep layer converges as much as
//! how much noise it lets through. Two-layer diagonal3 captures (noise 0.002),
//! from the Eq. 17 start, frequency block (ZNCC top / bottom):
//!
//! | σ, size | μ = 1e-4, 60 iterations | μ = 1e-3, stall stop |
//! | --- | --- | --- |
//! | 4, 256² | 0.998 / 0.957 | 0.9997 / 0.991 after 30 |
//! | 2, 128² | 0.942 / 0.294 | 0.9991 / 0.973 after 55 |
//! | 8, 128² | 0.9998 / 0.993 | 0.9998 / 0.958 after 24 |
//!
//! With μ = 1e-3 the 256² σ = 4 fit is at 0.998 / 0.962 after 20 iterations;
//! with μ = 1e-4 it needs about 90 for 0.997 on the deep layer. The larger
//! penalty costs a little at σ = 8, where the PSFs are sharp enough that the
//! deep layer's detail is well determined. The fit stops when the residual has
//! stalled at the noise floor ([`ModelOptions::stall_tolerance`]), so broad
//! PSFs (σ = 2) get the iterations they need and sharp ones stop early.
//!
//! ## Sharing the penalty between the layers (measured; the default)
//!
//! With one `λ` for every layer the penalty does more than damp noise: it
//! smooths the shallow layer's edges, which its sharp kernel would pin down,
//! and the fit hands what it cannot put there to the deep layer, so the
//! deep slice carries the shallow layer's structure (crosstalk) and loses
//! its own. Lowering the *deep* layer's penalty makes it worse (it absorbs
//! more); lowering the *shallow* one's removes it. Two-layer diagonal3
//! captures (T = 5, 15, noise 0.002, 96², the inversion alone from the
//! Eq. 17 start, `examples/invert_curve`; ZNCC top / bottom, crosstalk):
//!
//! | σ | same `λ` | shallow `0.1 λ` | shallow `0.01 λ` | by determination |
//! | --- | --- | --- | --- | --- |
//! | 2 | 0.996 / 0.949, 0.038 | | | 0.999 / 0.967, 0.010 |
//! | 4 | 0.9995 / 0.947, 0.281 | 0.999 / 0.987, 0.025 | 0.998 / 0.988, 0.006 | 0.999 / 0.986, 0.051 |
//! | 8 | 0.9997 / 0.914, 0.393 | | | 0.9998 / 0.995, 0.049 |
//!
//! (The deep layer's penalty at `0.01 λ` with the shallow one's at `λ`:
//! 0.989 / 0.165, crosstalk 0.95.) So each layer's penalty is scaled by how
//! well the frames determine it ([`PenaltyWeights::ByDetermination`]):
//! `λ_i = λ · d_min / d_i`, `d_i` the layer's mean Jacobi diagonal
//! (`Σ h_i² · Σ_f P²`). The least determined layer keeps `λ` (a single
//! layer too), so the deep layer converges as before and the fits take no
//! longer; at σ = 2, 4, 8 the shallow layer's share is 0.24, 0.19, 0.11.
//!
//! Noisy frames need the shallow layer's penalty: on the README's main job
//! (`serve --mock`, about 1 % shot noise, depths given) the shallow slice
//! fell from 0.951 to 0.885 with its share at 0.19. So the share has a floor,
//! `min(1, (r / 0.012)²)`, `r` the relative residual the warm-up left (0.003
//! at noise 0.002, 0.0075 at 0.005, 0.012–0.015 at 1 %). The full fit
//! stalls within a few iterations of the warm-up's residual, too soon to
//! smooth a layer again, so when the warm-up's residual asks for larger
//! shares than it used, the warm-up is run again with them (only on noisy
//! frames; at noise 0.02 the shallow slice of the noise table lost 0.03
//! without it). Same captures as above at higher noise (same `λ` → by
//! determination; at 1 % and above the shares are uniform again and the
//! slices as before):
//!
//! | σ | noise 0.005 |
//! | --- | --- |
//! | 2 | 0.997 / 0.941, crosstalk 0.007 |
//! | 4 | 0.998 / 0.961, crosstalk 0.105 |
//! | 8 | 0.999 / 0.966, crosstalk 0.218 |
//!
//! The residual is not a clean noise estimate: a noise-free Table-1 scene
//! (σ = 24) left 0.0105, the penalty's own misfit, and its share rose to
//! 0.76, harmlessly. A noise factor on *all* layers grown from that residual
//! (`(r / 0.005)²`) helped the noisy captures (σ = 4, noise 0.01: 0.997 /
//! 0.957, crosstalk 0.054) but raised that Table-1 scene's deep penalty 4.4×
//! (Table-1 crosstalk 0.157 → 0.220), so it was dropped; a penalty above `λ`
//! for the deep layer also lost on the photographs (bottom mean 0.619 →
//! 0.572 with shares 1, 5.35). The photographs (`examples/photo_scenes s4
//! given`) are unchanged by the weights (bottom mean 0.619, worst 0.354
//! against 0.363): their deep layers hold fine textures (gravel, brick,
//! grass) that the deep layer's own penalty smooths; they want less of it
//! and more iterations (`lamina solve --thorough`).
//!
//! Two other ideas were measured and dropped (σ = 4, noise 0.002):
//! penalising the layers' gradients as the camera sees them,
//! `‖∇(h_i * R_i)‖²` plus a floor of the plain penalty, lets the deep layer
//! take the shallow one's detail in the frequencies its kernel hides (bottom
//! 0.69, crosstalk 0.18 with a floor of 0.01; 0.89 and 0.27 with 0.1); and a
//! continuation from `μ = 1e-3` down to `1e-5` converged no faster than
//! fitting at `1e-5` directly (0.980 in 2.3 s against 0.979 in 2.4 s).
//!
//! ## Warm-up on a third of the pitches (measured; the default)
//!
//! The number of iterations a fit needs hardly depends on how many frames it
//! fits: what converges slowly is the deep layer's high-frequency detail, and
//! the frames of every third pitch (3, 6, …, 18 px) determine it nearly as well
//! as all of them. So [`invert`] first fits those frames (a third of the cost
//! per iteration) from the given start, then all frames from that result; the
//! full fit then stalls after a few iterations at the residual it would have
//! reached alone ([`ModelOptions::warm_up_pitch_stride`]). Two-layer
//! diagonal3 captures, noise 0.002, from the Eq. 17 start (iterations
//! warm-up + full, model time on 2 cores, ZNCC top / bottom):
//!
//! | σ, size | without warm-up | with warm-up |
//! | --- | --- | --- |
//! | 4, 256² | 30, 2.16 s, 0.9997 / 0.9914 | 31 + 3, 1.35 s, 0.9998 / 0.9928 |
//! | 2, 128² | 55, 1.27 s, 0.9991 / 0.9725 | 56 + 3, 0.59 s, 0.9990 / 0.9723 |
//! | 8, 128² | 24, 0.55 s, 0.9998 / 0.9578 | 24 + 6, 0.44 s, 0.9998 / 0.9584 |
//! | 4, 128² | 32, 0.74 s, 0.9996 / 0.9234 | 33 + 3, 0.47 s, 0.9996 / 0.9237 |
//! | 4, 256², non-negative | 52, 3.24 s, 0.9992 / 0.967 | 52 + 3, 1.50 s, 0.9993 / 0.977 |
//!
//! (The 256² times are from a loaded machine; unloaded, the same fits take
//! 1.70 s and 0.94 s.)
//!
//! `l * h` (the blurred illumination `P`) is periodic with the pattern, so it is
//! kept as one `2p × 2p` period per pitch and layer (a few MB in all) and read
//! at each frame's shift.
//!
//! The module's rooms: `operator` (the linear operator `F` of Eq. 19 for fixed
//! depths, its adjoint and normal operator, the blurred illuminations and the
//! gradient penalty), `preconditioner` (the frequency-block preconditioner),
//! and here the options, the checks of the input and the conjugate gradients
//! of [`invert`].

mod operator;
mod preconditioner;
#[cfg(test)]
mod tests;

use rayon::prelude::*;

use crate::error::{Result, SolverError};
use crate::pattern::CheckerPattern;
use crate::plane::Plane;
use crate::psf::Medium;
use operator::{Operator, add_gradient_penalty, dot, gradient_energy};
use preconditioner::BlockPreconditioner;

/// How [`invert`] preconditions its conjugate gradients.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Preconditioner {
    /// Plain CG on the normal equations (fastest from a zero start, see the
    /// module documentation).
    None,
    /// Diagonal of the normal operator, `Σ_f P_{i,f}(u)² Σ h_i²` (+ the
    /// regulariser's diagonal) per layer and pixel.
    Jacobi,
    /// Per-frequency `L × L` blocks of the stationary normal operator (default:
    /// from the Eq. 17 start the pipeline uses, by far the fastest).
    #[default]
    FrequencyBlock,
}

/// How the gradient penalty `μ` is shared between the layers of [`invert`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PenaltyWeights {
    /// Every layer gets `λ = μ · c₀` (the inversion before the weights).
    Uniform,
    /// Each layer's penalty is scaled by how well the frames determine it
    /// (default): layer `i` gets `λ · max(d_min / d_i, floor)`. `d_i` is the
    /// mean per-pixel curvature of the data term for that layer
    /// (`Σ h_i² · mean Σ_f P_{i,f}²`, the Jacobi diagonal) and `d_min` the
    /// least determined layer's, which keeps the full `λ`; no layer gets more
    /// than `λ`. A shallow layer, which its sharp kernel pins down, gets less,
    /// so its edges are no longer smoothed away and left for the deep layer
    /// to carry (module documentation: the crosstalk this removes). Noisy
    /// frames need the shallow layer's penalty back:
    /// `floor = min(1, (r / noisy_residual)²)`, with `r` the relative
    /// residual the warm-up fit left (a fit without a warm-up takes
    /// `floor = 0`), so the shares return to uniform as the residual
    /// reaches `noisy_residual`.
    ByDetermination {
        /// The relative residual at which every layer gets the full `λ`
        /// again (default [`NOISY_RESIDUAL`]).
        noisy_residual: f64,
    },
}

/// Default [`PenaltyWeights::ByDetermination::noisy_residual`]: 0.012, the
/// relative residual of the README's main job (`serve --mock`, about 1 %
/// shot noise), where the shallow slice was best with the uniform penalty
/// (0.951 against 0.885 with its share by determination; module
/// documentation).
pub const NOISY_RESIDUAL: f64 = 0.012;

impl Default for PenaltyWeights {
    fn default() -> Self {
        Self::ByDetermination {
            noisy_residual: NOISY_RESIDUAL,
        }
    }
}

/// Options of [`invert`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModelOptions {
    /// Iteration cap, of the warm-up and of the fit to all frames each
    /// (default 60; the stall stop usually ends the fit first).
    /// Started from the Eq. 17 solution (as the pipeline does) with the
    /// frequency-block preconditioner and the default μ, the 256² two-layer
    /// diagonal3 capture (σ = 4, noise 0.002) reaches ZNCC 0.998/0.962 after 20
    /// and 0.9997/0.991 after 30 iterations without the warm-up (see the module
    /// documentation for other σ, for μ = 1e-4 and for the warm-up).
    pub max_iterations: usize,
    /// Stop when the (preconditioned) gradient norm falls below this fraction of
    /// its initial value (default 1e-6: the well-determined low frequencies dominate
    /// the gradient, so a looser value stops long before the deep layer converges;
    /// 1e-3 stopped after 8 iterations at 0.84/0.56 ZNCC in the 64² test).
    pub tolerance: f64,
    /// Stop when the relative residual has fallen by less than this fraction of
    /// itself per iteration, averaged over the last 3 iterations (default 2e-3:
    /// the data misfit has reached the noise floor). `0` disables it. Measured
    /// on the two-layer diagonal3 captures (noise 0.002): at σ = 4 (256²) it
    /// stops after about 30 iterations, at σ = 2 (128²) after about 55, where
    /// the deep layer needs them.
    pub stall_tolerance: f64,
    /// Weight `μ` of the gradient penalty, dimensionless: `λ = μ · c₀` with `c₀` the
    /// data term's mean curvature at zero frequency (`≈ Σ_f mean(P_{i,f}²)` for
    /// unit-sum kernels). Default `1e-3`: it keeps the noise in the frequencies the
    /// deep PSF erases from being amplified, and it makes the deep layer converge
    /// in a third of the iterations `1e-4` needs (module documentation).
    /// `0` disables it.
    pub regularization: f64,
    /// How `μ` is shared between the layers (default
    /// [`PenaltyWeights::ByDetermination`]).
    pub penalty_weights: PenaltyWeights,
    /// Constrain the slices to be `≥ 0` (active-set projected CG with restarts).
    /// Default false.
    pub non_negative: bool,
    /// The preconditioner (default [`Preconditioner::FrequencyBlock`]).
    pub preconditioner: Preconditioner,
    /// Leave the frame pixels within this many px of the edge out of the data
    /// term (default 0). The depth search fits crops of larger captures, whose
    /// edges the mirror padding does not model; ignoring a band keeps that model
    /// error out of the residual.
    pub ignore_border_px: usize,
    /// Warm-up (default 3): before the fit to all frames, the same fit to the
    /// frames of every N-th pitch (ascending from the finest, never fewer than
    /// [`MIN_WARM_UP_PITCHES`]), whose result starts the full fit. `1` turns
    /// it off; `0` is an error. The iterations a fit needs hardly depend on how
    /// many frames it fits, and most of them go into the deep layer's detail,
    /// which a third of the pitches already pins down, so the full fit then
    /// stalls within a few iterations. Measured on the 256² two-layer
    /// diagonal3 capture (σ = 4, noise 0.002): 31 warm-up iterations on 18
    /// frames and 3 on all 54 in 0.94 s, ZNCC 0.9998/0.993, against 30
    /// iterations on 54 frames in 1.70 s, 0.9997/0.991, at the same final
    /// residual (module documentation).
    pub warm_up_pitch_stride: usize,
}

/// Fewest pitches a warm-up ([`ModelOptions::warm_up_pitch_stride`]) keeps;
/// a capture with fewer than twice as many gets none.
pub const MIN_WARM_UP_PITCHES: usize = 6;

impl Default for ModelOptions {
    fn default() -> Self {
        Self {
            max_iterations: 60,
            tolerance: 1e-6,
            stall_tolerance: 2e-3,
            regularization: 1e-3,
            penalty_weights: PenaltyWeights::default(),
            non_negative: false,
            preconditioner: Preconditioner::FrequencyBlock,
            ignore_border_px: 0,
            warm_up_pitch_stride: 3,
        }
    }
}

/// The result of [`invert`].
#[derive(Clone, Debug)]
pub struct ModelFit {
    /// One slice per depth, on the projector grid.
    pub slices: Vec<Plane>,
    /// Iterations run on all frames.
    pub iterations: usize,
    /// Iterations of the warm-up on a subset of the pitches
    /// ([`ModelOptions::warm_up_pitch_stride`]; 0 when there was none).
    pub warm_up_iterations: usize,
    /// `‖model − L‖ / ‖L‖` over all frames at the end.
    pub relative_residual: f64,
    /// The relative residual on all frames before the first and after every
    /// iteration (the warm-up's are not in it).
    pub residual_history: Vec<f64>,
    /// The whole objective at the end, relative to `‖L‖²`:
    /// `(‖model − L‖² + λ Σ_i ‖∇R_i‖²) / ‖L‖²` (the squared relative residual
    /// when there is no gradient penalty).
    pub relative_objective: f64,
    /// Each layer's share of the penalty `λ` ([`PenaltyWeights`]).
    pub penalty_shares: Vec<f64>,
}

// ---------------------------------------------------------------------------
// Public API.

fn check_frames(frames: &[(CheckerPattern, Plane)]) -> Result<(usize, usize)> {
    let first = frames
        .first()
        .ok_or_else(|| SolverError::NotEnoughData("no frames to fit".into()))?;
    let (w, h) = (first.1.width, first.1.height);
    if w == 0 || h == 0 {
        return Err(SolverError::InvalidParameter(format!(
            "empty frame {w}x{h}"
        )));
    }
    for (i, (_, f)) in frames.iter().enumerate() {
        first.1.check_same_size(f, &format!("frame {i}"))?;
        if f.data.len() != w * h {
            return Err(SolverError::SizeMismatch(format!(
                "frame {i}: bad sample count"
            )));
        }
        if let Some(p) = f.data.iter().position(|v| !v.is_finite()) {
            return Err(SolverError::InvalidParameter(format!(
                "frame {i} has a non-finite sample at index {p}"
            )));
        }
    }
    for (i, (p, _)) in frames.iter().enumerate() {
        if p.pitch_px == 0 {
            return Err(SolverError::InvalidParameter(format!("frame {i}: pitch 0")));
        }
    }
    Ok((w, h))
}

fn check_slices(slices: &[Plane], depths: &[f64], w: usize, h: usize, what: &str) -> Result<()> {
    if slices.len() != depths.len() {
        return Err(SolverError::SizeMismatch(format!(
            "{what}: {} slices for {} depths",
            slices.len(),
            depths.len()
        )));
    }
    for (i, s) in slices.iter().enumerate() {
        if s.width != w || s.height != h || s.data.len() != w * h {
            return Err(SolverError::SizeMismatch(format!(
                "{what} {i}: {}x{} vs frames {w}x{h}",
                s.width, s.height
            )));
        }
    }
    Ok(())
}

/// Iterations over which [`ModelOptions::stall_tolerance`] averages the
/// residual's decrease.
const STALL_WINDOW: usize = 3;

/// Whether the relative residual fell by less than `tolerance` per iteration,
/// relative to its value, over the last [`STALL_WINDOW`] iterations.
fn stalled(history: &[f64], tolerance: f64) -> bool {
    if tolerance <= 0.0 || history.len() <= STALL_WINDOW {
        return false;
    }
    let now = history[history.len() - 1];
    let before = history[history.len() - 1 - STALL_WINDOW];
    now > 0.0 && (before - now) / (STALL_WINDOW as f64 * now) < tolerance
}

/// Fit the slices at `depths` to all frames at once (Eq. 19, least squares).
///
/// `frames`: (pattern, observed frame) pairs on the projector grid; `depths`: the
/// layers' `T`; `init`: optional starting slices (the pipeline passes the Eq. 17
/// solution). `cancel` is polled once per iteration; `progress` receives
/// `(iteration, relative residual)` after each one.
pub fn invert(
    frames: &[(CheckerPattern, Plane)],
    depths: &[f64],
    medium: &Medium,
    init: Option<&[Plane]>,
    opts: &ModelOptions,
    cancel: &(dyn Fn() -> bool + Sync),
    progress: &(dyn Fn(usize, f64) + Sync),
) -> Result<ModelFit> {
    invert_with_noise(frames, depths, medium, init, opts, None, cancel, progress)
}

/// [`invert`], with the relative residual a warm-up left (`None` for a fit
/// without one), which sets the floor of the penalty's shares
/// ([`PenaltyWeights::ByDetermination`]).
#[allow(clippy::too_many_arguments)]
fn invert_with_noise(
    frames: &[(CheckerPattern, Plane)],
    depths: &[f64],
    medium: &Medium,
    init: Option<&[Plane]>,
    opts: &ModelOptions,
    noise_residual: Option<f64>,
    cancel: &(dyn Fn() -> bool + Sync),
    progress: &(dyn Fn(usize, f64) + Sync),
) -> Result<ModelFit> {
    let (w, h) = check_frames(frames)?;
    if let Some(s) = init {
        check_slices(s, depths, w, h, "initial slice")?;
    }
    if !(opts.regularization >= 0.0 && opts.regularization.is_finite()) {
        return Err(SolverError::InvalidParameter(format!(
            "regularization = {} must be a finite number >= 0",
            opts.regularization
        )));
    }
    if opts.warm_up_pitch_stride == 0 {
        return Err(SolverError::InvalidParameter(
            "warm_up_pitch_stride = 0: use 1 to fit all frames from the start".into(),
        ));
    }
    let warm_up = match warm_up_frames(frames, opts) {
        Some(subset) => {
            // `done`: iterations already reported, so progress never goes back.
            let fit_subset = |noise: Option<f64>, done: usize| {
                invert_with_noise(
                    &subset,
                    depths,
                    medium,
                    init,
                    &ModelOptions {
                        warm_up_pitch_stride: 1,
                        ..*opts
                    },
                    noise,
                    cancel,
                    &|it: usize, res: f64| progress(done + it, res),
                )
            };
            let first = fit_subset(noise_residual, 0)?;
            // Noisy frames raise the shallow layers' shares; the full fit
            // stalls within a few iterations of the warm-up's residual, too
            // soon to smooth a layer again, so the warm-up is redone with the
            // shares its residual asks for (measured: at 2 % noise the
            // shallow slice lost 0.028 ZNCC without it).
            let asked = penalty_floor(opts.penalty_weights, Some(first.relative_residual));
            let used = first
                .penalty_shares
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min);
            if noise_residual.is_none() && asked > 1.5 * used {
                let again = fit_subset(Some(first.relative_residual), first.iterations)?;
                Some(ModelFit {
                    iterations: first.iterations + again.iterations,
                    ..again
                })
            } else {
                Some(first)
            }
        }
        None => None,
    };
    let warm_up_iterations = warm_up.as_ref().map_or(0, |f| f.iterations);
    let noise_residual = warm_up
        .as_ref()
        .map(|f| f.relative_residual)
        .or(noise_residual);
    let init = warm_up.as_ref().map(|f| &f.slices[..]).or(init);
    let progress = |it: usize, res: f64| progress(warm_up_iterations + it, res);
    let patterns: Vec<CheckerPattern> = frames.iter().map(|(p, _)| *p).collect();
    let op = Operator::new(&patterns, depths, medium, w, h, opts.ignore_border_px)?;
    let l = depths.len();
    let n = w * h;
    if cancel() {
        return Err(SolverError::Cancelled);
    }
    // The observed frames are read where they are (masked on the fly by the
    // operator): a copy of the capture was a frame-sized array per frame.
    let observed = |f: usize| &frames[f].1.data[..];
    let b_norm = op.residual(None, &observed, false).1.sqrt();
    let mut x: Vec<Vec<f32>> = match init {
        Some(s) => s
            .iter()
            .map(|p| {
                if opts.non_negative {
                    p.data.iter().map(|&v| v.max(0.0)).collect()
                } else {
                    p.data.clone()
                }
            })
            .collect(),
        None => vec![vec![0.0; n]; l],
    };
    let mut history = Vec::new();
    let mut iterations = 0usize;
    // Restart interval of the projected variant.
    let restart = if opts.non_negative { 10 } else { usize::MAX };
    let mut gamma0: Option<f64> = None;
    let rel = |r2: f64| {
        if b_norm > 0.0 {
            r2.max(0.0).sqrt() / b_norm
        } else {
            0.0
        }
    };

    let (jacobi_diag, dc_curvature) = op.diagonal();
    let lambda = (opts.regularization * dc_curvature) as f32;
    let weights = penalty_weights(&jacobi_diag, opts.penalty_weights, noise_residual);
    let lambdas: Vec<f32> = weights.iter().map(|&s| lambda * s as f32).collect();
    let block = (opts.preconditioner == Preconditioner::FrequencyBlock)
        .then(|| BlockPreconditioner::new(&op, opts.regularization, &weights));
    let inv_diag: Option<Vec<Vec<f32>>> =
        (opts.preconditioner == Preconditioner::Jacobi).then(|| {
            jacobi_diag
                .iter()
                .zip(&lambdas)
                .map(|(d, &li)| d.iter().map(|&v| 1.0 / (v + 4.0 * li).max(1e-12)).collect())
                .collect()
        });

    'outer: loop {
        // The residual r = b − F x is never stored: `data_gradient` is Fᵀ r
        // and `r2` = ‖r‖², both exact here and then updated along each step
        // (‖r − α q‖² = ‖r‖² − 2α ⟨Fᵀ r, p⟩ + α² ‖q‖² with q = F p).
        let start = (!x.iter().all(|xi| xi.iter().all(|&v| v == 0.0))).then_some(&x[..]);
        let (gradient, mut r2) = op.residual(start, &observed, b_norm > 0.0);
        if history.is_empty() {
            history.push(rel(r2));
        }
        let Some(mut data_gradient) = gradient else {
            break;
        };
        // The gradient s = Fᵀ r − λ DᵀD x.
        let mut s = data_gradient.clone();
        if lambda > 0.0 {
            for ((si, xi), &li) in s.iter_mut().zip(&x).zip(&lambdas) {
                add_gradient_penalty(xi, w, h, -li, si);
            }
        }
        // Active set of the projected variant: pinned at 0 with the gradient pushing down.
        let mask: Option<Vec<Vec<bool>>> = opts.non_negative.then(|| {
            x.iter()
                .zip(&s)
                .map(|(xi, si)| {
                    xi.iter()
                        .zip(si)
                        .map(|(&a, &g)| a > 0.0 || g > 0.0)
                        .collect()
                })
                .collect()
        });
        let apply_mask = |v: &mut [Vec<f32>]| {
            if let Some(m) = &mask {
                for (vi, mi) in v.iter_mut().zip(m) {
                    vi.iter_mut().zip(mi).for_each(|(a, &free)| {
                        if !free {
                            *a = 0.0
                        }
                    });
                }
            }
        };
        apply_mask(&mut s);
        let precondition = |s: &[Vec<f32>]| -> Vec<Vec<f32>> {
            let mut z = if let Some(b) = &block {
                b.apply(&op, s)
            } else if let Some(d) = &inv_diag {
                s.iter()
                    .zip(d)
                    .map(|(si, di)| si.iter().zip(di).map(|(&a, &b)| a * b).collect())
                    .collect()
            } else {
                s.to_vec()
            };
            apply_mask(&mut z);
            z
        };
        let mut z = precondition(&s);
        let mut gamma: f64 = s.iter().zip(&z).map(|(a, b)| dot(a, b)).sum();
        if gamma0.is_none() {
            gamma0 = Some(gamma);
        }
        let mut p = z.clone();
        let mut inner = 0usize;
        while iterations < opts.max_iterations {
            if cancel() {
                return Err(SolverError::Cancelled);
            }
            if gamma.is_nan() || gamma <= 0.0 {
                break 'outer;
            }
            let (mut t, q2) = op.normal(&p);
            let residual_along_p: f64 = data_gradient.iter().zip(&p).map(|(a, b)| dot(a, b)).sum();
            let mut delta = q2;
            let data_step = t.clone();
            if lambda > 0.0 {
                for ((ti, pi), &li) in t.iter_mut().zip(&p).zip(&lambdas) {
                    add_gradient_penalty(pi, w, h, li, ti);
                }
                delta = t.iter().zip(&p).map(|(a, b)| dot(a, b)).sum();
            }
            apply_mask(&mut t);
            if delta.is_nan() || delta <= 0.0 {
                break 'outer;
            }
            let alpha = gamma / delta;
            let af = alpha as f32;
            for (xi, pi) in x.iter_mut().zip(&p) {
                xi.iter_mut().zip(pi).for_each(|(a, &b)| *a += af * b);
            }
            r2 += alpha * (alpha * q2 - 2.0 * residual_along_p);
            for (gi, ti) in data_gradient.iter_mut().zip(&data_step) {
                gi.iter_mut().zip(ti).for_each(|(a, &b)| *a -= af * b);
            }
            for (si, ti) in s.iter_mut().zip(&t) {
                si.iter_mut().zip(ti).for_each(|(a, &b)| *a -= af * b);
            }
            z = precondition(&s);
            let gamma_new: f64 = s.iter().zip(&z).map(|(a, b)| dot(a, b)).sum();
            let beta = (gamma_new / gamma) as f32;
            gamma = gamma_new;
            for (pi, zi) in p.iter_mut().zip(&z) {
                pi.iter_mut().zip(zi).for_each(|(a, &b)| *a = b + beta * *a);
            }
            iterations += 1;
            inner += 1;
            let rr = rel(r2);
            history.push(rr);
            progress(iterations, rr);
            let g0 = gamma0.unwrap_or(0.0);
            if g0 > 0.0 && (gamma / g0).sqrt() < opts.tolerance {
                break;
            }
            if stalled(&history, opts.stall_tolerance) {
                break;
            }
            if inner >= restart {
                break;
            }
        }
        if opts.non_negative {
            let mut clamped = false;
            for xi in &mut x {
                for v in xi.iter_mut() {
                    if *v < 0.0 {
                        *v = 0.0;
                        clamped = true;
                    }
                }
            }
            if iterations < opts.max_iterations && inner >= restart {
                continue 'outer;
            }
            if clamped {
                // Exact residual of the projected slices.
                let r2 = op.residual(Some(&x), &observed, false).1;
                if let Some(last) = history.last_mut() {
                    *last = rel(r2);
                }
            }
        }
        break;
    }
    let relative_residual = *history.last().unwrap_or(&0.0);
    let penalty: f64 = if lambda > 0.0 && b_norm > 0.0 {
        x.iter()
            .zip(&lambdas)
            .map(|(xi, &li)| gradient_energy(xi, w, h) * li as f64)
            .sum::<f64>()
            / (b_norm * b_norm)
    } else {
        0.0
    };
    Ok(ModelFit {
        relative_objective: relative_residual * relative_residual + penalty,
        penalty_shares: weights,
        slices: x
            .into_iter()
            .map(|d| Plane::from_vec(w, h, d))
            .collect::<Result<Vec<_>>>()?,
        iterations,
        warm_up_iterations,
        relative_residual,
        residual_history: history,
    })
}

/// The share of `λ` each layer gets ([`PenaltyWeights`]), from the Jacobi
/// diagonal of the data term and the warm-up's relative residual.
fn penalty_weights(
    jacobi_diag: &[Vec<f32>],
    weights: PenaltyWeights,
    noise_residual: Option<f64>,
) -> Vec<f64> {
    let curvature: Vec<f64> = jacobi_diag
        .iter()
        .map(|d| d.iter().map(|&v| v as f64).sum::<f64>() / d.len().max(1) as f64)
        .collect();
    match weights {
        PenaltyWeights::Uniform => vec![1.0; curvature.len()],
        PenaltyWeights::ByDetermination { .. } => {
            let least = curvature.iter().copied().fold(f64::INFINITY, f64::min);
            if !(least > 0.0 && least.is_finite()) {
                return vec![1.0; curvature.len()];
            }
            let floor = penalty_floor(weights, noise_residual);
            curvature.iter().map(|&c| (least / c).max(floor)).collect()
        }
    }
}

/// The smallest share [`PenaltyWeights::ByDetermination`] gives a layer
/// after a warm-up left the relative residual `noise_residual` (0 without
/// one, 1 for uniform weights).
fn penalty_floor(weights: PenaltyWeights, noise_residual: Option<f64>) -> f64 {
    match (weights, noise_residual) {
        (PenaltyWeights::Uniform, _) => 1.0,
        (PenaltyWeights::ByDetermination { noisy_residual }, Some(r)) if noisy_residual > 0.0 => {
            (r / noisy_residual).powi(2).min(1.0)
        }
        (PenaltyWeights::ByDetermination { .. }, _) => 0.0,
    }
}

/// The frames of the warm-up fit: those of every `stride`-th pitch, ascending
/// from the finest; `None` when the options or the capture leave no warm-up
/// (stride 1, no iterations, or fewer than `2 ×` [`MIN_WARM_UP_PITCHES`] pitches).
fn warm_up_frames(
    frames: &[(CheckerPattern, Plane)],
    opts: &ModelOptions,
) -> Option<Vec<(CheckerPattern, Plane)>> {
    if opts.max_iterations == 0 {
        return None;
    }
    let (stride, kept) = crate::pattern::every_nth_pitch(
        frames.iter().map(|(p, _)| p.pitch_px),
        opts.warm_up_pitch_stride,
        MIN_WARM_UP_PITCHES,
    );
    if stride == 1 {
        return None;
    }
    Some(
        frames
            .iter()
            .filter(|(p, _)| kept.contains(&p.pitch_px))
            .cloned()
            .collect(),
    )
}

/// The data misfit for given slices (used by depth selection):
/// `Σ_f ‖model − L_f‖² / Σ_f ‖L_f‖²`.
pub fn relative_misfit(
    frames: &[(CheckerPattern, Plane)],
    depths: &[f64],
    medium: &Medium,
    slices: &[Plane],
) -> Result<f64> {
    relative_misfit_inside(frames, depths, medium, slices, 0)
}

/// [`relative_misfit`] over the frame pixels more than `ignore_border_px` from
/// the edge (as [`ModelOptions::ignore_border_px`] fits them).
pub fn relative_misfit_inside(
    frames: &[(CheckerPattern, Plane)],
    depths: &[f64],
    medium: &Medium,
    slices: &[Plane],
    ignore_border_px: usize,
) -> Result<f64> {
    let (w, h) = check_frames(frames)?;
    check_slices(slices, depths, w, h, "slice")?;
    let patterns: Vec<CheckerPattern> = frames.iter().map(|(p, _)| *p).collect();
    let op = Operator::new(&patterns, depths, medium, w, h, ignore_border_px)?;
    let x: Vec<Vec<f32>> = slices.iter().map(|s| s.data.clone()).collect();
    let fx = op.forward(&x);
    let (num, den) = ordered_pair_sum(
        frames
            .par_iter()
            .zip(fx)
            .map(|((_, o), m)| {
                let mut num = 0.0f64;
                let mut den = 0.0f64;
                let band = ignore_border_px;
                for (y, (orow, mrow)) in o.data.chunks(w).zip(m.chunks(w)).enumerate() {
                    if y < band || y + band >= h {
                        continue;
                    }
                    for (&a, &b) in orow[band..w - band].iter().zip(&mrow[band..w - band]) {
                        num += ((a - b) as f64).powi(2);
                        den += (a as f64).powi(2);
                    }
                }
                (num, den)
            })
            .collect(),
    );
    Ok(if den > 0.0 { num / den } else { 0.0 })
}

/// Sum of pairs in order (deterministic whatever the thread count).
fn ordered_pair_sum(v: Vec<(f64, f64)>) -> (f64, f64) {
    v.into_iter()
        .fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1))
}

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;
    use crate::forward::{ForwardModel, Layer, Scene};
    use crate::pattern::{PhaseScheme, default_pitches};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    pub fn zncc(a: &Plane, b: &Plane) -> f64 {
        let (ma, mb) = (a.mean(), b.mean());
        let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
        for (&x, &y) in a.data.iter().zip(&b.data) {
            let (u, v) = (x as f64 - ma, y as f64 - mb);
            sab += u * v;
            saa += u * u;
            sbb += v * v;
        }
        sab / (saa * sbb).sqrt()
    }

    /// Smooth random blobs plus stripes, in about [0.1, 0.9].
    pub fn texture(w: usize, h: usize, seed: u64) -> Plane {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let blobs: Vec<(f32, f32, f32, f32)> = (0..12)
            .map(|_| {
                (
                    rng.random_range(0.0..w as f32),
                    rng.random_range(0.0..h as f32),
                    rng.random_range(2.0..8.0f32),
                    rng.random_range(-1.0..1.0f32),
                )
            })
            .collect();
        let (fx, fy, ph) = (
            rng.random_range(0.1..0.5f32),
            rng.random_range(0.1..0.5f32),
            rng.random_range(0.0..6.0f32),
        );
        Plane::from_fn(w, h, |x, y| {
            let (x, y) = (x as f32, y as f32);
            let mut v = 0.5 + 0.12 * (fx * x + fy * y + ph).sin();
            for &(cx, cy, s, a) in &blobs {
                let d2 = (x - cx).powi(2) + (y - cy).powi(2);
                v += 0.3 * a * (-d2 / (2.0 * s * s)).exp();
            }
            v.clamp(0.05, 0.95)
        })
    }

    pub fn medium() -> Medium {
        Medium::new(0.9, 4.0)
    }

    pub fn capture(
        w: usize,
        h: usize,
        depths: &[f64],
    ) -> (Vec<Plane>, Vec<(CheckerPattern, Plane)>) {
        let truth: Vec<Plane> = (0..depths.len())
            .map(|i| texture(w, h, 11 + i as u64))
            .collect();
        let scene = Scene {
            medium: medium(),
            layers: depths
                .iter()
                .zip(&truth)
                .map(|(&d, r)| Layer {
                    depth_t: d,
                    radiance: r.clone(),
                })
                .collect(),
        };
        let model = ForwardModel::new(&scene).unwrap();
        let frames = PhaseScheme::Diagonal3
            .plan(&default_pitches())
            .into_iter()
            .map(|p| (p, model.render(&p)))
            .collect();
        (truth, frames)
    }

    pub fn capture_noisy(
        w: usize,
        h: usize,
        depths: &[f64],
        noise: f32,
    ) -> (Vec<Plane>, Vec<(CheckerPattern, Plane)>) {
        let (truth, mut frames) = capture(w, h, depths);
        if noise > 0.0 {
            let mut rng = ChaCha8Rng::seed_from_u64(99);
            for (_, f) in &mut frames {
                let sd = noise * f.max();
                let nd = Normal::new(0.0, sd).unwrap();
                f.data.iter_mut().for_each(|v| *v += nd.sample(&mut rng));
            }
        }
        (truth, frames)
    }
}

#[cfg(test)]
mod diag {
    use super::tests_support::*;
    use super::*;

    #[test]
    #[ignore]
    fn diagnose() {
        let n: usize = std::env::var("N")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(64);
        let mu: f64 = std::env::var("MU")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(1e-4);
        let it: usize = std::env::var("IT")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(60);
        let noise: f32 = std::env::var("NOISE")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0);
        let pc = std::env::var("PC").unwrap_or_default();
        let depths: Vec<f64> = std::env::var("DEPTHS")
            .unwrap_or("5,15".into())
            .split(',')
            .map(|v| v.parse().unwrap())
            .collect();
        let (truth, frames) = capture_noisy(n, n, &depths, noise);
        let opts = ModelOptions {
            max_iterations: it,
            regularization: mu,
            tolerance: 1e-9,
            preconditioner: match pc.as_str() {
                "none" => Preconditioner::None,
                "block" => Preconditioner::FrequencyBlock,
                _ => Preconditioner::Jacobi,
            },
            ..Default::default()
        };
        let t = std::time::Instant::now();
        let fit = invert(
            &frames,
            &depths,
            &medium(),
            None,
            &opts,
            &|| false,
            &|k, r| {
                if k % 5 == 0 {
                    eprintln!("  it {k} res {r:.3e}");
                }
            },
        )
        .unwrap();
        eprintln!(
            "time {:.3}s iterations {} residual {:.3e} zncc {:.4} {:.4}",
            t.elapsed().as_secs_f64(),
            fit.iterations,
            fit.relative_residual,
            zncc(&fit.slices[0], &truth[0]),
            zncc(fit.slices.last().unwrap(), truth.last().unwrap())
        );
    }
}
