//! The linear operator of Eq. 19 of Tanaka et al., CVPR 2015 (the paper is
//! `../shared/paper/multi-frequency-illumination.txt` from the repository
//! root) for fixed depths: the forward operator `F`,
//! `x ↦ (Σ_i F_{i,f} x_i)_f` with `F_{i,f} R = crop(h_i * (P_{i,f} ∘ pad(R)))`,
//! its adjoint, the fused normal operator `Σ_f F_fᵀ F_f` and its Jacobi
//! diagonal, the process-wide cache of the blurred illuminations
//! `P_{i,f} = l_f * h_i`, and the gradient penalty `λ Σ_i ‖∇R_i‖²` with its
//! gradient.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use rayon::prelude::*;

use crate::error::{Result, SolverError};
use crate::fft::{Fft2d, Spectrum, fast_len};
use crate::pattern::CheckerPattern;
use crate::psf::{Medium, depth_psf};

/// Upper bound of the process-wide cache of blurred illuminations `l * h`.
pub const ILLUMINATION_CACHE_BYTES: usize = 512 << 20;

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
    family: [u64; 7],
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
        family: medium.psf_family.cache_bits(),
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
    pub(super) fn diagonal(&self) -> (Vec<Vec<f32>>, f64) {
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

    /// `Σ_f F_fᵀ y_f`.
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

    /// `q_f = F_f p` (written to `q`) and `Σ_f F_fᵀ q_f` (returned), fused per frame.
    pub(super) fn normal(&self, p: &[Vec<f32>], q: &mut [Vec<f32>]) -> Vec<Vec<f32>> {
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
