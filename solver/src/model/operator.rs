//! The linear operator of Eq. 19 of Tanaka et al., CVPR 2015 (the paper is
//! `../shared/paper/multi-frequency-illumination.txt` from the repository
//! root) for fixed depths: the forward operator `F`,
//! `x ↦ (Σ_i F_{i,f} x_i)_f` with `F_{i,f} R = crop(h_i * (P_{i,f} ∘ pad(R)))`,
//! its adjoint, the fused normal operator `Σ_f F_fᵀ F_f` and its Jacobi
//! diagonal, the blurred illuminations `P_{i,f} = l_f * h_i` (one period
//! per pitch and layer), and the gradient penalty `λ Σ_i ‖∇R_i‖²` with its
//! gradient.

use std::sync::{Arc, Mutex};

use rayon::prelude::*;

use crate::error::{Result, SolverError};
use crate::fft::{Fft2d, Spectrum, fast_len};
use crate::pattern::CheckerPattern;
use crate::psf::{Medium, depth_psf};

/// The blurred illumination `P = l * h` of one pitch and one layer, for the
/// unshifted pattern, on its period: the checker is periodic with period `2p`
/// in both axes and so is its convolution with `h`, so one `2p × 2p` torus
/// (the kernel folded onto it, as the ratio matrix does) gives `P` everywhere
/// exactly, and every phase of the pitch is the same torus translated by its
/// shift. This replaced a process-wide cache of `P` on the whole padded
/// domain, one grid per frame and layer (511 MB at 1024² with 54 frames and
/// two layers, and one large FFT per frame to fill it).
struct IlluminationTorus {
    /// The period `2p`.
    period: usize,
    /// `period` rows of `row_len = padded width + period` samples, each row
    /// the torus row repeated, so that the padded domain's row at any phase is
    /// one contiguous slice.
    row_len: usize,
    data: Vec<f32>,
}

impl IlluminationTorus {
    fn new(kernel: &crate::psf::Kernel, pitch_px: u32, padded_width: usize) -> Self {
        let period = 2 * pitch_px as usize;
        let torus = crate::ratio::torus_blurred_pattern(kernel, pitch_px);
        let row_len = padded_width + period;
        let mut data = Vec::with_capacity(period * row_len);
        for y in 0..period {
            let row = &torus[y * period..(y + 1) * period];
            data.extend((0..row_len).map(|x| row[x % period] as f32));
        }
        Self {
            period,
            row_len,
            data,
        }
    }
}

/// Where one frame's illumination of one layer is read: the torus and the
/// torus coordinates of the padded domain's origin.
#[derive(Clone, Copy)]
struct IlluminationView {
    torus: usize,
    x0: usize,
    y0: usize,
}

// ---------------------------------------------------------------------------
// The linear operator.

/// Per-task buffers of the operator: spectra (the grids are produced and
/// consumed row by row inside the transforms).
pub(super) struct Workspace {
    pub(super) acc: Spectrum,
    pub(super) tmp: Spectrum,
}

/// `x ↦ (F_f x)_f` for one set of depths and frames.
pub(super) struct Operator {
    pub(super) w: usize,
    pub(super) h: usize,
    pub(super) r: usize,
    pw: usize,
    ph: usize,
    pub(super) layers: usize,
    pub(super) fft: Fft2d,
    pub(super) kspec: Vec<Spectrum>,
    /// The frames' patterns.
    pub(super) patterns: Vec<CheckerPattern>,
    /// The layers' PSFs.
    pub(super) kernels: Vec<Arc<crate::psf::Kernel>>,
    /// One torus per (pitch, layer) of the frames.
    tori: Vec<IlluminationTorus>,
    /// `views[f][i]`: where `P_{i,f}` is read.
    views: Vec<Vec<IlluminationView>>,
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

pub(super) fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| x as f64 * y as f64)
        .sum::<f64>()
}

impl Operator {
    pub(super) fn new(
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
        let pw = w + 2 * r;
        // One torus per distinct (pitch, layer), in order of first use.
        let mut pitch_index: Vec<u32> = Vec::new();
        for p in patterns {
            if !pitch_index.contains(&p.pitch_px) {
                pitch_index.push(p.pitch_px);
            }
        }
        let layers = depths.len();
        let tori: Vec<IlluminationTorus> = pitch_index
            .par_iter()
            .flat_map_iter(|&p| {
                kernels
                    .iter()
                    .map(move |k| IlluminationTorus::new(k, p, pw))
                    .collect::<Vec<_>>()
            })
            .collect();
        let views: Vec<Vec<IlluminationView>> = patterns
            .iter()
            .map(|p| {
                let slot = pitch_index
                    .iter()
                    .position(|&q| q == p.pitch_px)
                    .expect("listed above");
                let n = 2 * p.pitch_px as i64;
                // Padded index 0 is pattern coordinate −r; the phase is the
                // unshifted torus read at (coordinate − shift).
                let [sx, sy] = p.reduced_shift();
                let x0 = (-(r as i64) - sx).rem_euclid(n) as usize;
                let y0 = (-(r as i64) - sy).rem_euclid(n) as usize;
                (0..layers)
                    .map(|i| IlluminationView {
                        torus: slot * layers + i,
                        x0,
                        y0,
                    })
                    .collect()
            })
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
            tori,
            views,
            src_x: reflect_table(w, r),
            src_y: reflect_table(h, r),
            ignore_border,
            workspaces: Mutex::new(Vec::new()),
            accumulators: Mutex::new(Vec::new()),
        })
    }

    fn frames(&self) -> usize {
        self.views.len()
    }

    /// Row `py` of `P_{i,f}` on the padded domain (`W + 2r` samples).
    fn illumination_row(&self, f: usize, i: usize, py: usize) -> &[f32] {
        let v = self.views[f][i];
        let t = &self.tori[v.torus];
        let y = (v.y0 + py) % t.period;
        let start = y * t.row_len + v.x0;
        &t.data[start..start + self.pw]
    }

    fn workspace(&self) -> Workspace {
        Workspace {
            acc: self.fft.spectrum_zeros(),
            tmp: self.fft.spectrum_zeros(),
        }
    }

    /// Mirror padding, `W × H → (W + 2r) × (H + 2r)`.
    pub(super) fn pad(&self, x: &[f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.pw * self.ph);
        for &sy in &self.src_y {
            let row = &x[sy * self.w..(sy + 1) * self.w];
            out.extend(self.src_x.iter().map(|&sx| row[sx]));
        }
        out
    }

    /// Adjoint of [`Operator::pad`]: fold the border back onto the domain.
    pub(super) fn fold(&self, g: &[f32]) -> Vec<f32> {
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
        for (i, (xi, ks)) in xpad.iter().zip(&self.kspec).enumerate() {
            // The product P · x is formed straight into the transform's rows.
            self.fft
                .forward_seq_rows_with(&mut ws.tmp, 0..self.ph, |y, row| {
                    let a = self.illumination_row(f, i, y);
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
    pub(super) fn mask_border(&self, frame: &mut [f32]) {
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
            self.fft
                .inverse_seq_rows_with(&mut ws.tmp, 0..self.ph, |yy, row, norm| {
                    let a = self.illumination_row(f, i, yy);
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
    pub(super) fn diagonal(&self) -> (Vec<Vec<f32>>, f64) {
        let (w, h, r) = (self.w, self.h, self.r);
        let per_layer: Vec<(Vec<f32>, f64)> = (0..self.layers)
            .into_par_iter()
            .map(|i| {
                let k = &self.kernels[i];
                let energy: f64 = k.values.iter().map(|v| v * v).sum();
                let mass: f64 = k.sum();
                let mut d = vec![0.0f64; w * h];
                for f in 0..self.frames() {
                    for y in 0..h {
                        let src = &self.illumination_row(f, i, y + r)[r..r + w];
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
    pub(super) fn forward(&self, x: &[Vec<f32>]) -> Vec<Vec<f32>> {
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
    pub(super) fn take_workspace(&self) -> Workspace {
        let reused = self.workspaces.lock().expect("buffer pool poisoned").pop();
        reused.unwrap_or_else(|| self.workspace())
    }

    pub(super) fn put_workspaces(&self, ws: impl IntoIterator<Item = Workspace>) {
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

    /// `Σ_f F_fᵀ y_f` (the tests' reference for the fused passes).
    #[cfg(test)]
    pub(super) fn adjoint(&self, ys: &[Vec<f32>]) -> Vec<Vec<f32>> {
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

    /// `Σ_f F_fᵀ F_f p` (returned with `Σ_f ‖F_f p‖²`), fused per frame: each
    /// `q_f = F_f p` lives only in its task's buffer (the conjugate gradients
    /// track the residual's norm from these sums instead of keeping the frames'
    /// residuals, which took two frame-sized copies of the capture).
    pub(super) fn normal(&self, p: &[Vec<f32>]) -> (Vec<Vec<f32>>, f64) {
        let ppad: Vec<Vec<f32>> = p.iter().map(|pi| self.pad(pi)).collect();
        let frames: Vec<usize> = (0..self.frames()).collect();
        let len = reduction_chunk(frames.len());
        let parts: Vec<(Vec<Vec<f32>>, f64)> = frames
            .par_chunks(len)
            .map(|chunk| {
                let (mut ws, mut acc) = (self.take_workspace(), self.take_acc());
                let mut qf = vec![0.0f32; self.w * self.h];
                let mut energy = 0.0f64;
                for &f in chunk {
                    self.forward_frame(f, &ppad, &mut ws, &mut qf);
                    energy += dot(&qf, &qf);
                    self.adjoint_frame(f, &qf, &mut ws, &mut acc);
                }
                self.put_workspaces([ws]);
                (acc, energy)
            })
            .collect();
        let energy = parts.iter().map(|p| p.1).sum();
        (
            self.reduce_and_fold(parts.into_iter().map(|p| p.0).collect()),
            energy,
        )
    }

    /// The residual `r_f = M (b_f − F_f x)` of every frame (`observed(f)` is
    /// `b_f`), reduced as it is made: returns `Σ_f F_fᵀ r_f` (when `adjoint`)
    /// and `Σ_f ‖r_f‖²`. With `x = None` the model is zero (`r_f = M b_f`).
    /// No frame-sized array outlives its task.
    pub(super) fn residual<'a>(
        &self,
        x: Option<&[Vec<f32>]>,
        observed: &(dyn Fn(usize) -> &'a [f32] + Sync),
        adjoint: bool,
    ) -> (Option<Vec<Vec<f32>>>, f64) {
        let xpad: Option<Vec<Vec<f32>>> = x.map(|x| x.iter().map(|xi| self.pad(xi)).collect());
        let frames: Vec<usize> = (0..self.frames()).collect();
        let len = reduction_chunk(frames.len());
        let parts: Vec<(Option<Vec<Vec<f32>>>, f64)> = frames
            .par_chunks(len)
            .map(|chunk| {
                let mut ws = self.take_workspace();
                let mut acc = adjoint.then(|| self.take_acc());
                let mut rf = vec![0.0f32; self.w * self.h];
                let mut energy = 0.0f64;
                for &f in chunk {
                    let b = observed(f);
                    match &xpad {
                        Some(xpad) => {
                            self.forward_frame(f, xpad, &mut ws, &mut rf);
                            rf.iter_mut().zip(b).for_each(|(m, &o)| *m = o - *m);
                        }
                        None => rf.copy_from_slice(b),
                    }
                    self.mask_border(&mut rf);
                    energy += dot(&rf, &rf);
                    if let Some(acc) = acc.as_mut() {
                        self.adjoint_frame(f, &rf, &mut ws, acc);
                    }
                }
                self.put_workspaces([ws]);
                (acc, energy)
            })
            .collect();
        let energy = parts.iter().map(|p| p.1).sum();
        let accs: Option<Vec<Vec<Vec<f32>>>> = parts.into_iter().map(|p| p.0).collect();
        (accs.map(|a| self.reduce_and_fold(a)), energy)
    }
}

/// Frames per accumulator chunk of the adjoint: a fixed split (not rayon's
/// adaptive one), so that floating-point sums happen in the same order on
/// every run.
fn reduction_chunk(frames: usize) -> usize {
    const CHUNKS: usize = 8;
    frames.div_ceil(CHUNKS).max(1)
}

// ---------------------------------------------------------------------------
// Regulariser: forward differences inside the domain (Neumann boundary).

/// `Dᵀ D x` for the forward-difference gradient, added scaled by `lambda` to `out`.
/// `Σ ‖∇x‖²` over the 4-neighbour edges (`xᵀ 𝓛 x` for the graph Laplacian
/// [`add_gradient_penalty`] applies).
pub(super) fn gradient_energy(x: &[f32], w: usize, h: usize) -> f64 {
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

pub(super) fn add_gradient_penalty(x: &[f32], w: usize, h: usize, lambda: f32, out: &mut [f32]) {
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
