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
//! `l * h` (the blurred illumination `P`) is cached process-wide per domain size,
//! pitch, reduced shift, depth and medium, bounded by [`ILLUMINATION_CACHE_BYTES`].

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use rayon::prelude::*;

use crate::error::{Result, SolverError};
use crate::fft::{Complex32, Fft2d, Spectrum, fast_len};
use crate::pattern::CheckerPattern;
use crate::plane::Plane;
use crate::psf::{Medium, depth_psf};

/// Upper bound of the process-wide cache of blurred illuminations `l * h`.
pub const ILLUMINATION_CACHE_BYTES: usize = 512 << 20;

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
}

// ---------------------------------------------------------------------------
// Blurred illumination cache.

#[derive(Clone, Copy, PartialEq, Eq, Hash)]
struct IllumKey {
    width: usize,
    height: usize,
    pitch: u32,
    shift: [i64; 2],
    depth_bits: u64,
    q_bits: u64,
    sigma_bits: u64,
    radius: usize,
    normalization: crate::psf::PsfNormalization,
}

#[derive(Default)]
struct IllumCache {
    map: HashMap<IllumKey, Arc<Vec<f32>>>,
    bytes: usize,
}

fn illum_cache() -> &'static Mutex<IllumCache> {
    static CACHE: OnceLock<Mutex<IllumCache>> = OnceLock::new();
    CACHE.get_or_init(|| Mutex::new(IllumCache::default()))
}

/// `P = l * h` on the domain padded by `r`, `(W + 2r) × (H + 2r)` row-major, for
/// several depths at once (one FFT of the pattern shared by the depths).
fn blurred_illumination(
    pattern: &CheckerPattern,
    depths: &[f64],
    medium: &Medium,
    width: usize,
    height: usize,
    fft4: &Fft2d,
    kspec4: &[Spectrum],
) -> Vec<Arc<Vec<f32>>> {
    let r = medium.psf_radius_px;
    let key = |d: f64| IllumKey {
        width,
        height,
        pitch: pattern.pitch_px,
        shift: pattern.reduced_shift(),
        depth_bits: d.to_bits(),
        q_bits: medium.q.to_bits(),
        sigma_bits: medium.sigma_per_px.to_bits(),
        radius: r,
        normalization: medium.psf_normalization,
    };
    let mut out: Vec<Option<Arc<Vec<f32>>>> = {
        let c = illum_cache().lock().expect("illumination cache poisoned");
        depths
            .iter()
            .map(|&d| c.map.get(&key(d)).cloned())
            .collect()
    };
    if out.iter().all(Option::is_some) {
        return out.into_iter().map(Option::unwrap).collect();
    }
    let (pw, ph) = (width + 2 * r, height + 2 * r);
    let gw = fft4.width();
    let mut grid = fft4.grid_zeros();
    let off = -2 * r as i64;
    for (y, row) in grid.chunks_exact_mut(gw).take(height + 4 * r).enumerate() {
        for (x, v) in row[..width + 4 * r].iter_mut().enumerate() {
            *v = pattern.value(off + x as i64, off + y as i64);
        }
    }
    let mut spec = fft4.spectrum_zeros();
    fft4.forward_seq(&grid, &mut spec);
    let mut tmp = fft4.spectrum_zeros();
    let mut fresh = Vec::new();
    for (i, slot) in out.iter_mut().enumerate() {
        if slot.is_some() {
            continue;
        }
        tmp.data.copy_from_slice(&spec.data);
        tmp.mul_assign(&kspec4[i]);
        fft4.inverse_seq(&mut tmp, &mut grid);
        let mut p = Vec::with_capacity(pw * ph);
        for y in 0..ph {
            p.extend_from_slice(&grid[(y + r) * gw + r..(y + r) * gw + r + pw]);
        }
        let p = Arc::new(p);
        fresh.push((key(depths[i]), p.clone()));
        *slot = Some(p);
    }
    let mut c = illum_cache().lock().expect("illumination cache poisoned");
    for (k, p) in fresh {
        let bytes = p.len() * 4;
        if c.bytes + bytes > ILLUMINATION_CACHE_BYTES {
            c.map.clear();
            c.bytes = 0;
        }
        if bytes <= ILLUMINATION_CACHE_BYTES && c.map.insert(k, p).is_none() {
            c.bytes += bytes;
        }
    }
    out.into_iter().map(Option::unwrap).collect()
}

// ---------------------------------------------------------------------------
// The linear operator.

/// Per-task buffers of the operator: spectra (the grids are produced and
/// consumed row by row inside the transforms).
struct Workspace {
    acc: Spectrum,
    tmp: Spectrum,
}

/// `x ↦ (F_f x)_f` for one set of depths and frames.
struct Operator {
    w: usize,
    h: usize,
    r: usize,
    pw: usize,
    ph: usize,
    layers: usize,
    fft: Fft2d,
    kspec: Vec<Spectrum>,
    /// The frames' patterns.
    patterns: Vec<CheckerPattern>,
    /// The layers' PSFs.
    kernels: Vec<Arc<crate::psf::Kernel>>,
    /// `illum[f][i]`: `P_{i,f}` on the padded domain.
    illum: Vec<Vec<Arc<Vec<f32>>>>,
    /// Source index of each padded column / row (mirror padding).
    src_x: Vec<usize>,
    src_y: Vec<usize>,
    /// Frame pixels this close to the edge are left out of the data term.
    ignore_border: usize,
    /// Buffers kept between calls: allocating them afresh (several MB per
    /// task) cost page faults and zeroing on every iteration (~7% of the
    /// inversion's time, measured at 256²). Workspaces go back to the pool when
    /// their task ends, so there are about as many as threads; accumulators
    /// live until the ordered reduction, one per frame chunk.
    workspaces: Mutex<Vec<Workspace>>,
    accumulators: Mutex<Vec<Vec<Vec<f32>>>>,
}

fn reflect_table(n: usize, pad: usize) -> Vec<usize> {
    let period = 2 * n as i64;
    (0..n + 2 * pad)
        .map(|j| {
            let m = (j as i64 - pad as i64).rem_euclid(period);
            (if m < n as i64 { m } else { period - 1 - m }) as usize
        })
        .collect()
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| x as f64 * y as f64)
        .sum::<f64>()
}

impl Operator {
    fn new(
        patterns: &[CheckerPattern],
        depths: &[f64],
        medium: &Medium,
        w: usize,
        h: usize,
        ignore_border: usize,
    ) -> Result<Self> {
        medium.validate()?;
        if 2 * ignore_border >= w.min(h) {
            return Err(SolverError::InvalidParameter(format!(
                "ignoring {ignore_border} px at the border leaves nothing of a {w}x{h} frame"
            )));
        }
        if depths.is_empty() {
            return Err(SolverError::NotEnoughData("no depths to fit".into()));
        }
        for &d in depths {
            if d.is_nan() || d <= 1.0 {
                return Err(SolverError::DepthTooShallow(d));
            }
        }
        let r = medium.psf_radius_px;
        let kernels = depths
            .iter()
            .map(|&d| depth_psf(d, medium))
            .collect::<Result<Vec<_>>>()?;
        let fft = Fft2d::new(
            fast_len((w + 2 * r).max(4 * r + 1)),
            fast_len((h + 2 * r).max(4 * r + 1)),
        );
        let kspec: Vec<Spectrum> = kernels.iter().map(|k| fft.kernel_spectrum(k)).collect();
        let fft4 = Fft2d::new(fast_len(w + 4 * r), fast_len(h + 4 * r));
        let kspec4: Vec<Spectrum> = kernels.iter().map(|k| fft4.kernel_spectrum(k)).collect();
        let illum: Vec<Vec<Arc<Vec<f32>>>> = patterns
            .par_iter()
            .map(|p| blurred_illumination(p, depths, medium, w, h, &fft4, &kspec4))
            .collect();
        Ok(Self {
            w,
            h,
            r,
            pw: w + 2 * r,
            ph: h + 2 * r,
            layers: depths.len(),
            fft,
            kspec,
            patterns: patterns.to_vec(),
            kernels,
            illum,
            src_x: reflect_table(w, r),
            src_y: reflect_table(h, r),
            ignore_border,
            workspaces: Mutex::new(Vec::new()),
            accumulators: Mutex::new(Vec::new()),
        })
    }

    fn frames(&self) -> usize {
        self.illum.len()
    }

    fn workspace(&self) -> Workspace {
        Workspace {
            acc: self.fft.spectrum_zeros(),
            tmp: self.fft.spectrum_zeros(),
        }
    }

    /// Mirror padding, `W × H → (W + 2r) × (H + 2r)`.
    fn pad(&self, x: &[f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.pw * self.ph);
        for &sy in &self.src_y {
            let row = &x[sy * self.w..(sy + 1) * self.w];
            out.extend(self.src_x.iter().map(|&sx| row[sx]));
        }
        out
    }

    /// Adjoint of [`Operator::pad`]: fold the border back onto the domain.
    fn fold(&self, g: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; self.w * self.h];
        for (py, &sy) in self.src_y.iter().enumerate() {
            let src = &g[py * self.pw..(py + 1) * self.pw];
            let row = &mut out[sy * self.w..(sy + 1) * self.w];
            for (&v, &sx) in src.iter().zip(&self.src_x) {
                row[sx] += v;
            }
        }
        out
    }

    /// `out = F_f x` (the padded slices `xpad`), on the domain.
    fn forward_frame(&self, f: usize, xpad: &[Vec<f32>], ws: &mut Workspace, out: &mut [f32]) {
        let pw = self.pw;
        ws.acc.clear();
        for ((p, xi), ks) in self.illum[f].iter().zip(xpad).zip(&self.kspec) {
            // The product P · x is formed straight into the transform's rows.
            self.fft
                .forward_seq_rows_with(&mut ws.tmp, 0..self.ph, |y, row| {
                    let a = &p[y * pw..(y + 1) * pw];
                    let b = &xi[y * pw..(y + 1) * pw];
                    for ((d, &u), &v) in row.iter_mut().zip(a).zip(b) {
                        *d = u * v;
                    }
                    row[pw..].fill(0.0);
                });
            ws.acc.mul_acc(&ws.tmp, ks);
        }
        let (r, w) = (self.r, self.w);
        // Only the domain's rows are kept.
        self.fft
            .inverse_seq_rows_with(&mut ws.acc, r..r + self.h, |y, row, norm| {
                let dst = &mut out[(y - r) * w..(y - r + 1) * w];
                for (d, &v) in dst.iter_mut().zip(&row[r..r + w]) {
                    *d = v * norm;
                }
                self.mask_border_row(y - r, dst);
            });
    }

    /// Zero the frame pixels left out of the data term (the mask `M` of
    /// `min ||M (F x − b)||²`; `M² = M`, so applying it in both the forward and
    /// the adjoint keeps the normal operator `Fᵀ M F`).
    fn mask_border(&self, frame: &mut [f32]) {
        if self.ignore_border == 0 {
            return;
        }
        let w = self.w;
        for (y, row) in frame.chunks_mut(w).enumerate() {
            self.mask_border_row(y, row);
        }
    }

    /// [`Operator::mask_border`] for row `y` of a frame.
    fn mask_border_row(&self, y: usize, row: &mut [f32]) {
        let b = self.ignore_border;
        if b == 0 {
            return;
        }
        if y < b || y + b >= self.h {
            row.iter_mut().for_each(|v| *v = 0.0);
        } else {
            let w = row.len();
            row[..b].iter_mut().for_each(|v| *v = 0.0);
            row[w - b..].iter_mut().for_each(|v| *v = 0.0);
        }
    }

    /// `acc_i += (F_{i,f})ᵀ y` before folding (on the padded domain).
    fn adjoint_frame(&self, f: usize, y: &[f32], ws: &mut Workspace, acc: &mut [Vec<f32>]) {
        let (r, w, pw) = (self.r, self.w, self.pw);
        // The residual grid: the (masked) frame at offset (r, r), zero elsewhere;
        // rows outside the domain are zero and not transformed.
        self.fft
            .forward_seq_rows_with(&mut ws.acc, r..r + self.h, |yy, row| {
                row.fill(0.0);
                let dst = &mut row[r..r + w];
                dst.copy_from_slice(&y[(yy - r) * w..(yy - r + 1) * w]);
                self.mask_border_row(yy - r, dst);
            });
        for (i, acc_i) in acc.iter_mut().enumerate() {
            ws.tmp.set_mul_conj(&ws.acc, &self.kspec[i]);
            let p = &self.illum[f][i];
            self.fft
                .inverse_seq_rows_with(&mut ws.tmp, 0..self.ph, |yy, row, norm| {
                    let a = &p[yy * pw..(yy + 1) * pw];
                    let dst = &mut acc_i[yy * pw..(yy + 1) * pw];
                    for ((d, &u), &v) in dst.iter_mut().zip(a).zip(&row[..pw]) {
                        *d += u * (v * norm);
                    }
                });
        }
    }

    /// The diagonal of `Σ_f F_fᵀ F_f` per layer (interior approximation: the
    /// kernel energy `Σ h²` times `Σ_f P²`), and the data curvature at zero
    /// frequency, `mean_i mean_u Σ_f P_{i,f}² (Σ h_i)²`.
    fn diagonal(&self) -> (Vec<Vec<f32>>, f64) {
        let (w, h, r, pw) = (self.w, self.h, self.r, self.pw);
        let per_layer: Vec<(Vec<f32>, f64)> = (0..self.layers)
            .into_par_iter()
            .map(|i| {
                let k = &self.kernels[i];
                let energy: f64 = k.values.iter().map(|v| v * v).sum();
                let mass: f64 = k.sum();
                let mut d = vec![0.0f64; w * h];
                for f in 0..self.frames() {
                    let p = &self.illum[f][i];
                    for y in 0..h {
                        let src = &p[(y + r) * pw + r..(y + r) * pw + r + w];
                        d[y * w..(y + 1) * w]
                            .iter_mut()
                            .zip(src)
                            .for_each(|(a, &v)| *a += (v as f64) * (v as f64));
                    }
                }
                let mean = d.iter().sum::<f64>() / (w * h) as f64;
                (
                    d.into_iter().map(|v| (v * energy) as f32).collect(),
                    mean * mass * mass,
                )
            })
            .collect();
        let dc = per_layer.iter().map(|p| p.1).sum::<f64>() / self.layers as f64;
        (per_layer.into_iter().map(|p| p.0).collect(), dc)
    }

    /// `(F_f x)_f` for all frames.
    fn forward(&self, x: &[Vec<f32>]) -> Vec<Vec<f32>> {
        let xpad: Vec<Vec<f32>> = x.iter().map(|xi| self.pad(xi)).collect();
        let mut out = vec![vec![0.0f32; self.w * self.h]; self.frames()];
        out.par_iter_mut()
            .enumerate()
            .with_min_len(2)
            .for_each_init(
                || self.workspace(),
                |ws, (f, o)| self.forward_frame(f, &xpad, ws, o),
            );
        out
    }

    /// A workspace from the pool (contents unspecified).
    fn take_workspace(&self) -> Workspace {
        let reused = self.workspaces.lock().expect("buffer pool poisoned").pop();
        reused.unwrap_or_else(|| self.workspace())
    }

    fn put_workspaces(&self, ws: impl IntoIterator<Item = Workspace>) {
        self.workspaces
            .lock()
            .expect("buffer pool poisoned")
            .extend(ws);
    }

    /// A zeroed accumulator from the pool.
    fn take_acc(&self) -> Vec<Vec<f32>> {
        let reused = self
            .accumulators
            .lock()
            .expect("buffer pool poisoned")
            .pop();
        match reused {
            Some(mut acc) => {
                acc.iter_mut().for_each(|a| a.fill(0.0));
                acc
            }
            None => self.zero_acc(),
        }
    }

    /// Sums the tasks' accumulators in task order (the same capture gives the
    /// same slices bit for bit, whatever the thread count or scheduling), folds
    /// the sum onto the domain and returns the accumulators to the pool.
    fn reduce_and_fold(&self, mut parts: Vec<Vec<Vec<f32>>>) -> Vec<Vec<f32>> {
        let Some((first, rest)) = parts.split_first_mut() else {
            return vec![vec![0.0; self.w * self.h]; self.layers];
        };
        for b in rest.iter() {
            for (ai, bi) in first.iter_mut().zip(b) {
                ai.iter_mut().zip(bi).for_each(|(u, v)| *u += v);
            }
        }
        let out = first.iter().map(|a| self.fold(a)).collect();
        self.accumulators
            .lock()
            .expect("buffer pool poisoned")
            .extend(parts);
        out
    }

    fn zero_acc(&self) -> Vec<Vec<f32>> {
        vec![vec![0.0f32; self.pw * self.ph]; self.layers]
    }

    /// `Σ_f F_fᵀ y_f`.
    fn adjoint(&self, ys: &[Vec<f32>]) -> Vec<Vec<f32>> {
        let len = reduction_chunk(ys.len());
        let parts: Vec<Vec<Vec<f32>>> = ys
            .par_chunks(len)
            .enumerate()
            .map(|(c, chunk)| {
                let (mut ws, mut acc) = (self.take_workspace(), self.take_acc());
                for (k, y) in chunk.iter().enumerate() {
                    self.adjoint_frame(c * len + k, y, &mut ws, &mut acc);
                }
                self.put_workspaces([ws]);
                acc
            })
            .collect();
        self.reduce_and_fold(parts)
    }

    /// `q_f = F_f p` (written to `q`) and `Σ_f F_fᵀ q_f` (returned), fused per frame.
    fn normal(&self, p: &[Vec<f32>], q: &mut [Vec<f32>]) -> Vec<Vec<f32>> {
        let ppad: Vec<Vec<f32>> = p.iter().map(|pi| self.pad(pi)).collect();
        let len = reduction_chunk(q.len());
        let parts: Vec<Vec<Vec<f32>>> = q
            .par_chunks_mut(len)
            .enumerate()
            .map(|(c, chunk)| {
                let (mut ws, mut acc) = (self.take_workspace(), self.take_acc());
                for (k, qf) in chunk.iter_mut().enumerate() {
                    let f = c * len + k;
                    self.forward_frame(f, &ppad, &mut ws, qf);
                    self.adjoint_frame(f, qf, &mut ws, &mut acc);
                }
                self.put_workspaces([ws]);
                acc
            })
            .collect();
        self.reduce_and_fold(parts)
    }
}

// ---------------------------------------------------------------------------
// Regulariser: forward differences inside the domain (Neumann boundary).

/// `Dᵀ D x` for the forward-difference gradient, added scaled by `lambda` to `out`.
/// `Σ ‖∇x‖²` over the 4-neighbour edges (`xᵀ 𝓛 x` for the graph Laplacian
/// [`add_gradient_penalty`] applies).
fn gradient_energy(x: &[f32], w: usize, h: usize) -> f64 {
    let mut s = 0.0f64;
    for y in 0..h {
        let row = &x[y * w..(y + 1) * w];
        for xx in 0..w {
            if xx + 1 < w {
                s += ((row[xx + 1] - row[xx]) as f64).powi(2);
            }
            if y + 1 < h {
                s += ((x[(y + 1) * w + xx] - row[xx]) as f64).powi(2);
            }
        }
    }
    s
}

fn add_gradient_penalty(x: &[f32], w: usize, h: usize, lambda: f32, out: &mut [f32]) {
    for y in 0..h {
        for xx in 0..w {
            let i = y * w + xx;
            let v = x[i];
            let mut s = 0.0f32;
            if xx > 0 {
                s += v - x[i - 1];
            }
            if xx + 1 < w {
                s += v - x[i + 1];
            }
            if y > 0 {
                s += v - x[i - w];
            }
            if y + 1 < h {
                s += v - x[i + w];
            }
            out[i] += lambda * s;
        }
    }
}

// ---------------------------------------------------------------------------
// Preconditioner.

/// Inverse per-frequency blocks of the stationary normal operator.
struct BlockPreconditioner {
    layers: usize,
    /// `layers²` values per bin, row-major block, bin-major like [`Spectrum`].
    inverse: Vec<Complex32>,
}

impl BlockPreconditioner {
    /// The stationary blocks without regulariser; `lambda_of` turns the DC curvature
    /// into `λ`, which is added as `λ |D̂(k)|²` before inversion.
    fn new(op: &Operator, mu: f64) -> Self {
        let fft = &op.fft;
        let l = op.layers;
        let (gw, gh) = (fft.width(), fft.height());
        let r = op.r;
        let pairs: Vec<(usize, usize)> = (0..l).flat_map(|i| (i..l).map(move |j| (i, j))).collect();
        // c_ij(τ) = Σ_f mean_u P_{i,f}(u) P_{j,f}(u − τ), exactly, from one period
        // (2p × 2p) of each pattern: P is l * h with the kernel wrapped onto the
        // period torus, and the cross-correlation is an FFT on that torus. This is
        // the stationary average over an infinite domain, and positive semi-definite.
        let lag = 2 * r as i64;
        let side = (2 * lag + 1) as usize;
        // A BTreeMap and an ordered reduction: deterministic sums.
        let mut by_pitch: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
        for (f, p) in op.patterns.iter().enumerate() {
            by_pitch.entry(p.pitch_px).or_default().push(f);
        }
        let zero_c = || vec![vec![0.0f64; side * side]; pairs.len()];
        let corr: Vec<Vec<f64>> = by_pitch
            .into_par_iter()
            .map(|(pitch, fs)| {
                let n = 2 * pitch as usize;
                let tfft = Fft2d::new(n, n);
                let wrapped: Vec<Spectrum> =
                    op.kernels.iter().map(|k| tfft.kernel_spectrum(k)).collect();
                let mut acc = zero_c();
                let mut grid = tfft.grid_zeros();
                let mut lspec = tfft.spectrum_zeros();
                for f in fs {
                    let pat = op.patterns[f];
                    for (y, row) in grid.chunks_exact_mut(n).enumerate() {
                        for (x, v) in row.iter_mut().enumerate() {
                            *v = pat.value(x as i64, y as i64);
                        }
                    }
                    tfft.forward_seq(&grid, &mut lspec);
                    let pspec: Vec<Spectrum> = wrapped
                        .iter()
                        .map(|hk| {
                            let mut p = lspec.clone();
                            p.mul_assign(hk);
                            p
                        })
                        .collect();
                    for (k, &(i, j)) in pairs.iter().enumerate() {
                        let mut c = tfft.spectrum_zeros();
                        c.mul_conj_acc(&pspec[i], &pspec[j]);
                        tfft.inverse_seq(&mut c, &mut grid);
                        let norm = 1.0 / (n * n) as f64;
                        for ty in -lag..=lag {
                            let py = ty.rem_euclid(n as i64) as usize;
                            let row = &mut acc[k][(ty + lag) as usize * side..][..side];
                            for (tx, o) in (-lag..=lag).zip(row.iter_mut()) {
                                let px = tx.rem_euclid(n as i64) as usize;
                                *o += grid[py * n + px] as f64 * norm;
                            }
                        }
                    }
                }
                acc
            })
            .collect::<Vec<_>>()
            .into_iter()
            .fold(zero_c(), |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    x.iter_mut().zip(y).for_each(|(u, v)| *u += v);
                }
                a
            });
        // K_ij(τ) = c_ij(τ) g_ij(τ) with g_ij = h_i ⋆ h_j (zero beyond 2r); its
        // spectrum per pair.
        let blocks: Vec<Spectrum> = pairs
            .par_iter()
            .zip(corr)
            .map(|(&(i, j), c)| {
                let mut g = fft.spectrum_zeros();
                g.data
                    .iter_mut()
                    .zip(op.kspec[i].data.iter().zip(&op.kspec[j].data))
                    .for_each(|(o, (&a, &b))| *o = a.conj() * b);
                let mut gg = fft.grid_zeros();
                fft.inverse_seq(&mut g, &mut gg);
                let mut k = fft.grid_zeros();
                for ty in -lag..=lag {
                    let gy = ty.rem_euclid(gh as i64) as usize;
                    for tx in -lag..=lag {
                        let gx = tx.rem_euclid(gw as i64) as usize;
                        let idx = gy * gw + gx;
                        let ci = (ty + lag) as usize * side + (tx + lag) as usize;
                        k[idx] = (c[ci] * gg[idx] as f64) as f32;
                    }
                }
                let mut s = fft.spectrum_zeros();
                fft.forward_seq(&k, &mut s);
                s
            })
            .collect();
        let pair_index = |i: usize, j: usize| {
            let (a, b) = if i <= j { (i, j) } else { (j, i) };
            pairs.iter().position(|&p| p == (a, b)).expect("pair")
        };
        let dc_curvature = (0..l)
            .map(|i| blocks[pair_index(i, i)].data[0].re as f64)
            .sum::<f64>()
            / l as f64;
        let lambda = mu * dc_curvature;
        let ridge = 1e-6 * dc_curvature;
        let bins = fft.bins();
        let mut inverse = vec![Complex32::new(0.0, 0.0); bins * gh * l * l];
        inverse
            .par_chunks_mut(gh * l * l)
            .enumerate()
            .for_each(|(kx, chunk)| {
                let sx = (std::f64::consts::PI * kx as f64 / gw as f64).sin();
                let mut m = vec![(0.0f64, 0.0f64); l * l];
                for ky in 0..gh {
                    let sy = (std::f64::consts::PI * ky as f64 / gh as f64).sin();
                    let d2 = 4.0 * (sx * sx + sy * sy);
                    let b = kx * gh + ky;
                    for i in 0..l {
                        for j in 0..l {
                            let v = blocks[pair_index(i, j)].data[b];
                            // Blocks hold (i ≤ j); the lower triangle is the conjugate.
                            m[i * l + j] = if i <= j {
                                (v.re as f64, v.im as f64)
                            } else {
                                (v.re as f64, -v.im as f64)
                            };
                        }
                        m[i * l + i].0 += lambda * d2 + ridge;
                        m[i * l + i].1 = 0.0;
                    }
                    let inv = hermitian_inverse(&m, l, ridge);
                    for (o, v) in chunk[ky * l * l..(ky + 1) * l * l].iter_mut().zip(inv) {
                        *o = Complex32::new(v.0 as f32, v.1 as f32);
                    }
                }
            });
        Self { layers: l, inverse }
    }

    /// `z = M⁻¹ s`, slices on the domain.
    fn apply(&self, op: &Operator, s: &[Vec<f32>]) -> Vec<Vec<f32>> {
        let fft = &op.fft;
        let (w, h) = (op.w, op.h);
        let l = self.layers;
        // The operator's pooled workspaces, one per layer: `acc` holds the
        // gradient's spectrum, `tmp` the preconditioned one.
        let mut bufs: Vec<Workspace> = (0..l).map(|_| op.take_workspace()).collect();
        bufs.par_iter_mut().zip(s).for_each(|(b, si)| {
            fft.forward_seq_rows_with(&mut b.acc, 0..h, |y, row| {
                row[..w].copy_from_slice(&si[y * w..(y + 1) * w]);
                row[w..].fill(0.0);
            });
        });
        let mut outs: Vec<Spectrum> = bufs
            .iter_mut()
            .map(|b| std::mem::replace(&mut b.tmp, Spectrum::zeros(0, 0)))
            .collect();
        let n = outs[0].data.len();
        for b in 0..n {
            let blk = &self.inverse[b * l * l..(b + 1) * l * l];
            for (i, o) in outs.iter_mut().enumerate() {
                let mut acc = Complex32::new(0.0, 0.0);
                for (j, sj) in bufs.iter().enumerate() {
                    acc += blk[i * l + j] * sj.acc.data[b];
                }
                o.data[b] = acc;
            }
        }
        let z = bufs
            .par_iter_mut()
            .zip(outs)
            .map(|(b, mut o)| {
                let mut z = vec![0.0f32; w * h];
                fft.inverse_seq_rows_with(&mut o, 0..h, |y, row, norm| {
                    for (d, &v) in z[y * w..(y + 1) * w].iter_mut().zip(&row[..w]) {
                        *d = v * norm;
                    }
                });
                b.tmp = o;
                z
            })
            .collect();
        op.put_workspaces(bufs);
        z
    }
}

/// Inverse of a Hermitian positive `l × l` matrix (complex as `(re, im)`), by
/// Cholesky; the ridge is increased until the factorisation succeeds.
fn hermitian_inverse(m: &[(f64, f64)], l: usize, ridge: f64) -> Vec<(f64, f64)> {
    type C = (f64, f64);
    let mul = |a: C, b: C| (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0);
    let conj = |a: C| (a.0, -a.1);
    let mut extra = 0.0;
    loop {
        let mut lo = vec![(0.0f64, 0.0f64); l * l];
        let mut ok = true;
        for j in 0..l {
            let mut d = m[j * l + j].0 + extra;
            for k in 0..j {
                let v = lo[j * l + k];
                d -= v.0 * v.0 + v.1 * v.1;
            }
            if d.is_nan() || d <= 0.0 {
                ok = false;
                break;
            }
            let d = d.sqrt();
            lo[j * l + j] = (d, 0.0);
            for i in j + 1..l {
                let mut s = m[i * l + j];
                for k in 0..j {
                    let t = mul(lo[i * l + k], conj(lo[j * l + k]));
                    s = (s.0 - t.0, s.1 - t.1);
                }
                lo[i * l + j] = (s.0 / d, s.1 / d);
            }
        }
        if ok {
            // inverse = L⁻ᴴ L⁻¹: solve column by column.
            let mut inv = vec![(0.0f64, 0.0f64); l * l];
            for c in 0..l {
                // Forward: L y = e_c.
                let mut y = vec![(0.0f64, 0.0f64); l];
                for i in 0..l {
                    let mut s = if i == c { (1.0, 0.0) } else { (0.0, 0.0) };
                    for k in 0..i {
                        let t = mul(lo[i * l + k], y[k]);
                        s = (s.0 - t.0, s.1 - t.1);
                    }
                    let d = lo[i * l + i].0;
                    y[i] = (s.0 / d, s.1 / d);
                }
                // Backward: Lᴴ x = y.
                let mut x = vec![(0.0f64, 0.0f64); l];
                for i in (0..l).rev() {
                    let mut s = y[i];
                    for k in i + 1..l {
                        let t = mul(conj(lo[k * l + i]), x[k]);
                        s = (s.0 - t.0, s.1 - t.1);
                    }
                    let d = lo[i * l + i].0;
                    x[i] = (s.0 / d, s.1 / d);
                }
                for i in 0..l {
                    inv[i * l + c] = x[i];
                }
            }
            return inv;
        }
        extra = if extra == 0.0 {
            ridge.max(1e-30)
        } else {
            extra * 10.0
        };
    }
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

fn norm2_frames(fr: &[Vec<f32>]) -> f64 {
    ordered_sum(fr.par_iter().map(|f| dot(f, f)).collect())
}

/// Frames per accumulator chunk of the adjoint: a fixed split (not rayon's
/// adaptive one), so that floating-point sums happen in the same order on
/// every run.
fn reduction_chunk(frames: usize) -> usize {
    const CHUNKS: usize = 8;
    frames.div_ceil(CHUNKS).max(1)
}

/// Sum in index order (rayon's `sum` order depends on scheduling).
fn ordered_sum(v: Vec<f64>) -> f64 {
    v.iter().sum()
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
        Some(subset) => Some(invert(
            &subset,
            depths,
            medium,
            init,
            &ModelOptions {
                warm_up_pitch_stride: 1,
                ..*opts
            },
            cancel,
            progress,
        )?),
        None => None,
    };
    let warm_up_iterations = warm_up.as_ref().map_or(0, |f| f.iterations);
    let init = warm_up.as_ref().map(|f| &f.slices[..]).or(init);
    let progress = |it: usize, res: f64| progress(warm_up_iterations + it, res);
    let patterns: Vec<CheckerPattern> = frames.iter().map(|(p, _)| *p).collect();
    let op = Operator::new(&patterns, depths, medium, w, h, opts.ignore_border_px)?;
    let l = depths.len();
    let n = w * h;
    if cancel() {
        return Err(SolverError::Cancelled);
    }
    let (jacobi_diag, dc_curvature) = op.diagonal();
    let lambda = (opts.regularization * dc_curvature) as f32;
    let block = (opts.preconditioner == Preconditioner::FrequencyBlock)
        .then(|| BlockPreconditioner::new(&op, opts.regularization));
    let inv_diag: Option<Vec<Vec<f32>>> =
        (opts.preconditioner == Preconditioner::Jacobi).then(|| {
            jacobi_diag
                .iter()
                .map(|d| {
                    d.iter()
                        .map(|&v| 1.0 / (v + 4.0 * lambda).max(1e-12))
                        .collect()
                })
                .collect()
        });

    let observed: Vec<Vec<f32>> = frames
        .iter()
        .map(|(_, f)| {
            let mut d = f.data.clone();
            op.mask_border(&mut d);
            d
        })
        .collect();
    let b_norm = norm2_frames(&observed).sqrt();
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
    let mut q: Vec<Vec<f32>> = vec![vec![0.0; n]; frames.len()];
    // Restart interval of the projected variant.
    let restart = if opts.non_negative { 10 } else { usize::MAX };
    let mut gamma0: Option<f64> = None;

    'outer: loop {
        // Residual frames r = b − F x and gradient s = Fᵀ r − λ DᵀD x.
        let mut res: Vec<Vec<f32>> = if x.iter().all(|xi| xi.iter().all(|&v| v == 0.0)) {
            observed.clone()
        } else {
            let fx = op.forward(&x);
            observed
                .par_iter()
                .zip(fx)
                .map(|(o, m)| o.iter().zip(m).map(|(&a, b)| a - b).collect())
                .collect()
        };
        let rel = |res: &[Vec<f32>]| {
            if b_norm > 0.0 {
                norm2_frames(res).sqrt() / b_norm
            } else {
                0.0
            }
        };
        if history.is_empty() {
            history.push(rel(&res));
        }
        if b_norm == 0.0 {
            break;
        }
        let mut s = op.adjoint(&res);
        if lambda > 0.0 {
            for (si, xi) in s.iter_mut().zip(&x) {
                add_gradient_penalty(xi, w, h, -lambda, si);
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
            let mut t = op.normal(&p, &mut q);
            let mut delta: f64 = norm2_frames(&q);
            if lambda > 0.0 {
                for (ti, pi) in t.iter_mut().zip(&p) {
                    add_gradient_penalty(pi, w, h, lambda, ti);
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
            res.par_iter_mut().zip(&q).for_each(|(ri, qi)| {
                ri.iter_mut().zip(qi).for_each(|(a, &b)| *a -= af * b);
            });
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
            let rr = rel(&res);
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
                let fx = op.forward(&x);
                let r2 = ordered_sum(
                    observed
                        .par_iter()
                        .zip(fx)
                        .map(|(o, m)| {
                            o.iter()
                                .zip(m)
                                .map(|(&a, b)| ((a - b) as f64).powi(2))
                                .sum::<f64>()
                        })
                        .collect(),
                );
                if let Some(last) = history.last_mut() {
                    *last = r2.sqrt() / b_norm;
                }
            }
        }
        break;
    }
    let relative_residual = *history.last().unwrap_or(&0.0);
    let penalty: f64 = if lambda > 0.0 && b_norm > 0.0 {
        x.iter().map(|xi| gradient_energy(xi, w, h)).sum::<f64>() * lambda as f64
            / (b_norm * b_norm)
    } else {
        0.0
    };
    Ok(ModelFit {
        relative_objective: relative_residual * relative_residual + penalty,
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
mod tests {
    use super::tests_support::*;
    use super::*;
    use crate::pattern::PhaseScheme;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn adjoint_is_the_adjoint() {
        let (w, h) = (37, 29);
        let mut m = medium();
        m.psf_radius_px = 9;
        let patterns = PhaseScheme::Diagonal3.plan(&[3, 5, 8]);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // With and without a masked border band (the operator is then M F).
        for border in [4usize, 0] {
            let op = Operator::new(&patterns, &[3.0, 9.0], &m, w, h, border).unwrap();
            let x: Vec<Vec<f32>> = (0..2)
                .map(|_| (0..w * h).map(|_| rng.random_range(-1.0..1.0)).collect())
                .collect();
            let y: Vec<Vec<f32>> = (0..patterns.len())
                .map(|_| (0..w * h).map(|_| rng.random_range(-1.0..1.0)).collect())
                .collect();
            let fx = op.forward(&x);
            let fty = op.adjoint(&y);
            let lhs: f64 = fx.iter().zip(&y).map(|(a, b)| dot(a, b)).sum();
            let rhs: f64 = x.iter().zip(&fty).map(|(a, b)| dot(a, b)).sum();
            assert!(
                (lhs - rhs).abs() <= 1e-4 * lhs.abs().max(rhs.abs()),
                "{lhs} vs {rhs}"
            );
            // The fused normal operator agrees with forward + adjoint.
            let mut q = vec![vec![0.0; w * h]; patterns.len()];
            let n = op.normal(&x, &mut q);
            let n2 = op.adjoint(&fx);
            for (a, b) in n.iter().flatten().zip(n2.iter().flatten()) {
                assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()));
            }
            if border > 0 {
                assert!(
                    fx[0][0] == 0.0 && fx[0][w * h - 1] == 0.0,
                    "border is masked"
                );
                continue;
            }
            // Pad and fold are adjoint.
            let xp = op.pad(&x[0]);
            let g: Vec<f32> = (0..xp.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
            let (a, b) = (dot(&xp, &g), dot(&x[0], &op.fold(&g)));
            assert!((a - b).abs() < 1e-6 * a.abs().max(1.0));
        }
    }

    #[test]
    fn forward_operator_matches_forward_model() {
        let (truth, frames) = capture(40, 36, &[5.0, 15.0]);
        let misfit = relative_misfit(&frames, &[5.0, 15.0], &medium(), &truth).unwrap();
        assert!(misfit < 1e-9, "misfit {misfit}");
        let zeros = vec![Plane::zeros(40, 36); 2];
        let m0 = relative_misfit(&frames, &[5.0, 15.0], &medium(), &zeros).unwrap();
        assert!((m0 - 1.0).abs() < 1e-12);
    }

    #[test]
    fn recovers_two_layers_with_true_depths() {
        let depths = [5.0, 15.0];
        let (truth, frames) = capture(64, 64, &depths);
        // From a zero start plain CG is the faster choice (module docs); the
        // default preconditioner is tested from the Eq. 17 start the pipeline uses.
        let opts = ModelOptions {
            preconditioner: Preconditioner::None,
            ..ModelOptions::default()
        };
        let fit = invert(
            &frames,
            &depths,
            &medium(),
            None,
            &opts,
            &|| false,
            &|_, _| {},
        )
        .unwrap();
        let (z0, z1) = (
            zncc(&fit.slices[0], &truth[0]),
            zncc(&fit.slices[1], &truth[1]),
        );
        eprintln!(
            "iterations {} residual {:.2e} zncc {z0:.4} {z1:.4}",
            fit.iterations, fit.relative_residual
        );
        assert!(z0 >= 0.95, "top zncc {z0}");
        assert!(z1 >= 0.8, "bottom zncc {z1}");
        // From the zero start the relative residual starts at 1.
        assert!(fit.relative_residual < 0.01, "{}", fit.relative_residual);
        // Starting from the (perturbed) truth converges at least as well.
        let init: Vec<Plane> = truth
            .iter()
            .map(|t| {
                let mut p = t.clone();
                p.scale(0.8);
                p
            })
            .collect();
        let fit2 = invert(
            &frames,
            &depths,
            &medium(),
            Some(&init),
            &opts,
            &|| false,
            &|_, _| {},
        )
        .unwrap();
        assert!(zncc(&fit2.slices[0], &truth[0]) >= z0 - 0.01);
        // Non-negative variant.
        let nn = ModelOptions {
            non_negative: true,
            ..opts
        };
        let fit3 = invert(
            &frames,
            &depths,
            &medium(),
            None,
            &nn,
            &|| false,
            &|_, _| {},
        )
        .unwrap();
        assert!(fit3.slices.iter().all(|s| s.min() >= 0.0));
        assert!(zncc(&fit3.slices[0], &truth[0]) >= 0.95);
    }

    #[test]
    fn stall_rule_compares_the_last_three_iterations() {
        // 1% per iteration over the last three: not stalled at 2e-3.
        let falling = [1.0, 0.5, 1.03 * 1.03 * 1.03, 1.03 * 1.03, 1.03, 1.0];
        assert!(!stalled(&falling, 2e-3));
        // 0.1% per iteration: stalled.
        let flat = [1.0, 1.003, 1.002, 1.001, 1.0];
        assert!(stalled(&flat, 2e-3));
        assert!(!stalled(&flat, 0.0), "0 disables the rule");
        assert!(!stalled(&flat[..3], 2e-3), "too short a history");
        // A residual that rises (numerical noise at the floor) is stalled.
        assert!(stalled(&[1.0, 0.99, 0.99, 0.99, 0.995], 2e-3));
    }

    /// The stall stop ends the fit at the noise floor: well before the cap,
    /// with the residual a long run reaches.
    #[test]
    fn inversion_stops_when_the_residual_stalls() {
        let depths = [5.0, 15.0];
        let (_, frames) = capture_noisy(48, 48, &depths, 0.002);
        let run = |opts: &ModelOptions| {
            invert(
                &frames,
                &depths,
                &medium(),
                None,
                opts,
                &|| false,
                &|_, _| {},
            )
            .unwrap()
        };
        let long = ModelOptions {
            max_iterations: 150,
            preconditioner: Preconditioner::None,
            stall_tolerance: 0.0,
            ..ModelOptions::default()
        };
        let full = run(&long);
        let stopped = run(&ModelOptions {
            stall_tolerance: 2e-3,
            ..long
        });
        eprintln!(
            "stall stop after {} iterations, residual {:.4e} vs {:.4e} after {}",
            stopped.iterations, stopped.relative_residual, full.relative_residual, full.iterations
        );
        assert!(stopped.iterations + 20 < full.iterations, "never stalled");
        assert!(
            stopped.relative_residual <= 1.05 * full.relative_residual,
            "stopped early: {} vs {}",
            stopped.relative_residual,
            full.relative_residual
        );
        assert!(stalled(&stopped.residual_history, 2e-3));
    }

    #[test]
    fn warm_up_fits_every_third_pitch_of_a_full_capture_only() {
        let plan = |pitches: &[u32]| -> Vec<(CheckerPattern, Plane)> {
            PhaseScheme::Diagonal3
                .plan(pitches)
                .into_iter()
                .map(|p| (p, Plane::zeros(4, 4)))
                .collect()
        };
        let pitches_of = |f: &[(CheckerPattern, Plane)]| -> Vec<u32> {
            let mut p: Vec<u32> = f.iter().map(|(p, _)| p.pitch_px).collect();
            p.dedup();
            p
        };
        let all: Vec<u32> = (3..=20).collect();
        let opts = ModelOptions::default();
        let sub = warm_up_frames(&plan(&all), &opts).expect("a warm-up on 18 pitches");
        assert_eq!(pitches_of(&sub), vec![3, 6, 9, 12, 15, 18]);
        assert_eq!(sub.len(), 18, "all three phases of each kept pitch");
        let every_other = ModelOptions {
            warm_up_pitch_stride: 2,
            ..opts
        };
        let sub = warm_up_frames(&plan(&all), &every_other).unwrap();
        assert_eq!(pitches_of(&sub), (3..=20).step_by(2).collect::<Vec<_>>());
        // Never fewer than six pitches: 17 allow a stride of 2 only, 11 none.
        let sub = warm_up_frames(&plan(&all[..17]), &opts).unwrap();
        assert_eq!(pitches_of(&sub).len(), 9);
        assert!(warm_up_frames(&plan(&all[..11]), &opts).is_none());
        // Off, or nothing to iterate.
        let off = ModelOptions {
            warm_up_pitch_stride: 1,
            ..opts
        };
        assert!(warm_up_frames(&plan(&all), &off).is_none());
        let none = ModelOptions {
            max_iterations: 0,
            ..opts
        };
        assert!(warm_up_frames(&plan(&all), &none).is_none());
        // 0 is refused.
        let (_, frames) = capture(24, 24, &[5.0]);
        let zero = ModelOptions {
            warm_up_pitch_stride: 0,
            ..opts
        };
        let err = invert(
            &frames,
            &[5.0],
            &medium(),
            None,
            &zero,
            &|| false,
            &|_, _| {},
        )
        .unwrap_err();
        assert!(err.to_string().contains("warm_up_pitch_stride"), "{err}");
    }

    /// The warm-up on a third of the pitches leaves the full fit a few
    /// iterations to the same residual, and the progress counts on across both.
    #[test]
    fn warm_up_reaches_the_residual_of_the_full_fit_in_fewer_full_iterations() {
        let depths = [5.0, 15.0];
        let (truth, frames) = capture_noisy(48, 48, &depths, 0.002);
        let run = |stride: usize| {
            let seen = Mutex::new(Vec::new());
            let fit = invert(
                &frames,
                &depths,
                &medium(),
                None,
                &ModelOptions {
                    max_iterations: 200,
                    preconditioner: Preconditioner::None,
                    warm_up_pitch_stride: stride,
                    ..ModelOptions::default()
                },
                &|| false,
                &|it, _| seen.lock().unwrap().push(it),
            )
            .unwrap();
            (fit, seen.into_inner().unwrap())
        };
        let (cold, _) = run(1);
        let (warm, seen) = run(3);
        eprintln!(
            "without warm-up {} iterations, residual {:.5e}; with {}+{}, {:.5e}",
            cold.iterations,
            cold.relative_residual,
            warm.warm_up_iterations,
            warm.iterations,
            warm.relative_residual
        );
        assert_eq!(cold.warm_up_iterations, 0);
        assert!(warm.warm_up_iterations > 0);
        assert!(
            2 * warm.iterations < cold.iterations,
            "{} full iterations after the warm-up, {} without",
            warm.iterations,
            cold.iterations
        );
        assert!(
            (warm.relative_residual / cold.relative_residual - 1.0).abs() < 0.01,
            "{} vs {}",
            warm.relative_residual,
            cold.relative_residual
        );
        for (a, b) in warm.slices.iter().zip(&truth) {
            assert!(zncc(a, b) > 0.9, "zncc {}", zncc(a, b));
        }
        // The history is the full fit's; progress runs 1, 2, … over both.
        assert_eq!(warm.residual_history.len(), warm.iterations + 1);
        let total = warm.warm_up_iterations + warm.iterations;
        assert_eq!(seen, (1..=total).collect::<Vec<_>>());
    }

    /// The reported residual agrees with an independent evaluation of the
    /// forward model at the fitted slices (with and without a border band), and
    /// the objective adds the gradient penalty to it.
    #[test]
    fn reported_residual_and_objective_match_an_independent_evaluation() {
        let depths = [5.0, 15.0];
        let (_, frames) = capture_noisy(48, 48, &depths, 0.002);
        let fit_with = |mu: f64, border: usize| {
            invert(
                &frames,
                &depths,
                &medium(),
                None,
                &ModelOptions {
                    max_iterations: 8,
                    regularization: mu,
                    ignore_border_px: border,
                    ..ModelOptions::default()
                },
                &|| false,
                &|_, _| {},
            )
            .unwrap()
        };
        for (mu, border) in [(0.0, 0), (1e-3, 0), (1e-3, 6)] {
            let fit = fit_with(mu, border);
            let misfit =
                relative_misfit_inside(&frames, &depths, &medium(), &fit.slices, border).unwrap();
            let reported = fit.relative_residual.powi(2);
            assert!(
                (misfit - reported).abs() <= 1e-3 * reported,
                "μ {mu}, border {border}: reported {reported:.6e}, evaluated {misfit:.6e}"
            );
            if mu == 0.0 {
                assert_eq!(fit.relative_objective, reported);
            } else {
                assert!(
                    fit.relative_objective > 1.01 * reported,
                    "penalty missing: {} vs {reported}",
                    fit.relative_objective
                );
            }
        }
        // The border band is left out: the inside misfit differs from the whole one.
        let fit = fit_with(1e-3, 0);
        let whole = relative_misfit(&frames, &depths, &medium(), &fit.slices).unwrap();
        let inside = relative_misfit_inside(&frames, &depths, &medium(), &fit.slices, 6).unwrap();
        assert!((whole - inside).abs() > 1e-3 * whole, "{whole} vs {inside}");
    }

    /// The same frames give the same slices bit for bit, whatever the number
    /// of threads: sums are taken in a fixed order (a conservator re-solving
    /// a capture must get the same picture).
    #[test]
    fn inversion_is_deterministic_across_thread_counts() {
        let depths = [5.0, 15.0];
        let (_, frames) = capture(40, 36, &depths);
        let opts = ModelOptions {
            max_iterations: 15,
            ..ModelOptions::default()
        };
        let solve = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    invert(
                        &frames,
                        &depths,
                        &medium(),
                        None,
                        &opts,
                        &|| false,
                        &|_, _| {},
                    )
                    .unwrap()
                })
        };
        let one = solve(1);
        for threads in [3, 5] {
            let other = solve(threads);
            assert_eq!(one.iterations, other.iterations);
            for (a, b) in one.slices.iter().zip(&other.slices) {
                assert!(
                    a.data
                        .iter()
                        .zip(&b.data)
                        .all(|(x, y)| x.to_bits() == y.to_bits()),
                    "slices differ between 1 and {threads} threads"
                );
            }
        }
    }

    #[test]
    fn cancel_and_bad_input() {
        let (_, frames) = capture(24, 20, &[5.0]);
        let r = invert(
            &frames,
            &[5.0],
            &medium(),
            None,
            &ModelOptions::default(),
            &|| true,
            &|_, _| {},
        );
        assert!(matches!(r, Err(SolverError::Cancelled)));
        let bad = vec![Plane::zeros(23, 20)];
        assert!(
            invert(
                &frames,
                &[5.0],
                &medium(),
                Some(&bad),
                &ModelOptions::default(),
                &|| false,
                &|_, _| {}
            )
            .is_err()
        );
        assert!(
            invert(
                &[],
                &[5.0],
                &medium(),
                None,
                &ModelOptions::default(),
                &|| false,
                &|_, _| {}
            )
            .is_err()
        );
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
