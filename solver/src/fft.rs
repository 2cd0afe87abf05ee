//! 2-D real FFT convolution on a fixed `W × H` grid.
//!
//! [`Fft2d`] plans a real-to-complex transform of a row-major `f32` grid: rows are
//! transformed with `realfft` (`W/2 + 1` bins each), the half spectrum is transposed
//! and its columns transformed with `rustfft`. The resulting [`Spectrum`] is stored
//! *bin-major*: all `H` frequencies of horizontal bin `kx` are contiguous
//! (`data[kx * H + ky]`). The inverse runs the other way round and is normalised,
//! so `inverse(forward(x)) = x`.
//!
//! Convolutions are circular on the grid; callers pad so that wrap-around never
//! reaches the samples they keep. [`Fft2d::kernel_spectrum`] places a centred
//! [`Kernel`] with its origin at `(0, 0)` (negative offsets wrap), so a pointwise
//! product of spectra is `(f * h)(x) = Σ_k h(k) f(x − k)`; the product with the
//! conjugate kernel spectrum is the correlation, the adjoint of that convolution.
//!
//! Plans are shared `Arc`s and [`Fft2d`] is `Send + Sync`; scratch space is
//! allocated per call (per rayon task). [`Fft2d::forward`] and [`Fft2d::inverse`]
//! parallelise rows and columns with rayon on large grids; the `_seq` variants never
//! do, for callers that already run many transforms in parallel.

use std::ops::Range;
use std::sync::Arc;

use rayon::prelude::*;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::{Fft, FftPlanner};

pub use rustfft::num_complex::Complex32;

use crate::plane::Plane;
use crate::psf::Kernel;

/// Grids with at least this many samples are transformed in parallel by
/// [`Fft2d::forward`] / [`Fft2d::inverse`].
pub const PARALLEL_MIN_SAMPLES: usize = 128 * 128;

/// The smallest `m ≥ n` of the form `2^a 3^b 5^c 7^d` (fast FFT sizes).
pub fn fast_len(n: usize) -> usize {
    let mut m = n.max(1);
    loop {
        let mut k = m;
        for p in [2, 3, 5, 7] {
            while k.is_multiple_of(p) {
                k /= p;
            }
        }
        if k == 1 {
            return m;
        }
        m += 1;
    }
}

/// A half spectrum of a real `W × H` grid: `bins = W/2 + 1` columns of `H`
/// frequencies, bin-major (`data[kx * height + ky]`).
#[derive(Clone, PartialEq)]
pub struct Spectrum {
    /// `W/2 + 1` horizontal bins.
    pub bins: usize,
    /// `H` vertical frequencies.
    pub height: usize,
    /// `bins * height` values, bin after bin.
    pub data: Vec<Complex32>,
}

impl std::fmt::Debug for Spectrum {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Spectrum({} bins x {})", self.bins, self.height)
    }
}

impl Spectrum {
    /// A spectrum of zeros.
    pub fn zeros(bins: usize, height: usize) -> Self {
        Self {
            bins,
            height,
            data: vec![Complex32::new(0.0, 0.0); bins * height],
        }
    }

    /// Set every value to zero.
    pub fn clear(&mut self) {
        self.data.fill(Complex32::new(0.0, 0.0));
    }

    /// `self += a ∘ b`.
    pub fn mul_acc(&mut self, a: &Spectrum, b: &Spectrum) {
        multiply_accumulate(&mut self.data, &a.data, &b.data);
    }

    /// `self += a ∘ conj(b)`.
    pub fn mul_conj_acc(&mut self, a: &Spectrum, b: &Spectrum) {
        multiply_conj_accumulate(&mut self.data, &a.data, &b.data);
    }

    /// `self = a ∘ conj(b)` (one pass instead of a copy and a product).
    pub fn set_mul_conj(&mut self, a: &Spectrum, b: &Spectrum) {
        debug_assert!(self.data.len() == a.data.len() && a.data.len() == b.data.len());
        for ((c, &x), &y) in self.data.iter_mut().zip(&a.data).zip(&b.data) {
            *c = x * y.conj();
        }
    }

    /// `self ∘= b`.
    pub fn mul_assign(&mut self, b: &Spectrum) {
        multiply_in_place(&mut self.data, &b.data);
    }

    /// `self ∘= conj(b)`.
    pub fn mul_conj_assign(&mut self, b: &Spectrum) {
        multiply_conj_in_place(&mut self.data, &b.data);
    }
}

/// `acc += a ∘ b`, element by element.
#[inline]
pub fn multiply_accumulate(acc: &mut [Complex32], a: &[Complex32], b: &[Complex32]) {
    debug_assert!(acc.len() == a.len() && a.len() == b.len());
    for ((c, &x), &y) in acc.iter_mut().zip(a).zip(b) {
        *c += x * y;
    }
}

/// `acc += a ∘ conj(b)`, element by element (the adjoint of [`multiply_accumulate`] in `a`).
#[inline]
pub fn multiply_conj_accumulate(acc: &mut [Complex32], a: &[Complex32], b: &[Complex32]) {
    debug_assert!(acc.len() == a.len() && a.len() == b.len());
    for ((c, &x), &y) in acc.iter_mut().zip(a).zip(b) {
        *c += x * y.conj();
    }
}

/// `a ∘= b`.
#[inline]
pub fn multiply_in_place(a: &mut [Complex32], b: &[Complex32]) {
    debug_assert_eq!(a.len(), b.len());
    for (x, &y) in a.iter_mut().zip(b) {
        *x *= y;
    }
}

/// `a ∘= conj(b)`.
#[inline]
pub fn multiply_conj_in_place(a: &mut [Complex32], b: &[Complex32]) {
    debug_assert_eq!(a.len(), b.len());
    for (x, &y) in a.iter_mut().zip(b) {
        *x *= y.conj();
    }
}

/// A 2-D real FFT planned for one grid size.
#[derive(Clone)]
pub struct Fft2d {
    width: usize,
    height: usize,
    bins: usize,
    r2c: Arc<dyn RealToComplex<f32>>,
    c2r: Arc<dyn ComplexToReal<f32>>,
    col_fwd: Arc<dyn Fft<f32>>,
    col_inv: Arc<dyn Fft<f32>>,
}

impl std::fmt::Debug for Fft2d {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Fft2d({}x{})", self.width, self.height)
    }
}

/// Number of rows (or columns) one rayon task handles, for `len`-sample lines.
fn lines_per_task(len: usize) -> usize {
    (8192 / len.max(1)).max(1)
}

thread_local! {
    /// The half-spectrum row buffer of the calling thread, reused across
    /// transforms: allocating it per call (hundreds of kB) cost page faults and
    /// zeroing on every FFT of the model inversion (~10% of its time).
    static ROWS: std::cell::RefCell<Vec<Complex32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` with the calling thread's row buffer, `len` long (contents
/// unspecified).
fn with_rows<R>(len: usize, f: impl FnOnce(&mut [Complex32]) -> R) -> R {
    ROWS.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, Complex32::new(0.0, 0.0));
            }
            f(&mut buf[..len])
        }
        // Re-entered from a nested transform on the same thread: a fresh buffer.
        Err(_) => f(&mut vec![Complex32::new(0.0, 0.0); len]),
    })
}

impl Fft2d {
    /// Plan transforms of a `width × height` grid (both ≥ 1).
    pub fn new(width: usize, height: usize) -> Self {
        assert!(width > 0 && height > 0, "empty FFT grid");
        let mut real = RealFftPlanner::<f32>::new();
        let mut complex = FftPlanner::<f32>::new();
        Self {
            width,
            height,
            bins: width / 2 + 1,
            r2c: real.plan_fft_forward(width),
            c2r: real.plan_fft_inverse(width),
            col_fwd: complex.plan_fft_forward(height),
            col_inv: complex.plan_fft_inverse(height),
        }
    }

    /// Grid width.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Grid height.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Number of horizontal bins, `W/2 + 1`.
    pub fn bins(&self) -> usize {
        self.bins
    }

    /// Samples of the grid, `W * H`.
    pub fn len(&self) -> usize {
        self.width * self.height
    }

    /// Never true (grids are non-empty).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// A zero spectrum of this grid.
    pub fn spectrum_zeros(&self) -> Spectrum {
        Spectrum::zeros(self.bins, self.height)
    }

    /// A zero real grid (`W * H` samples).
    pub fn grid_zeros(&self) -> Vec<f32> {
        vec![0.0; self.len()]
    }

    fn parallel(&self) -> bool {
        self.len() >= PARALLEL_MIN_SAMPLES && rayon::current_num_threads() > 1
    }

    /// Forward transform of a row-major `W × H` grid (parallel when large).
    pub fn forward(&self, input: &[f32], out: &mut Spectrum) {
        self.forward_impl(input, out, self.parallel());
    }

    /// Forward transform, always on the calling thread.
    pub fn forward_seq(&self, input: &[f32], out: &mut Spectrum) {
        self.forward_impl(input, out, false);
    }

    /// Forward transform of a plane of exactly the grid size.
    pub fn forward_plane(&self, plane: &Plane) -> Spectrum {
        assert_eq!((plane.width, plane.height), (self.width, self.height));
        let mut s = self.spectrum_zeros();
        self.forward(&plane.data, &mut s);
        s
    }

    /// Normalised inverse transform into a row-major `W × H` grid. `spec` is used
    /// as scratch space and holds garbage afterwards.
    pub fn inverse(&self, spec: &mut Spectrum, out: &mut [f32]) {
        self.inverse_impl(spec, out, self.parallel());
    }

    /// Normalised inverse transform, always on the calling thread.
    pub fn inverse_seq(&self, spec: &mut Spectrum, out: &mut [f32]) {
        self.inverse_impl(spec, out, false);
    }

    /// The spectrum of a centred kernel placed with wrap-around (offset `(dx, dy)`
    /// at grid index `(dx mod W, dy mod H)`). Samples that wrap onto each other add.
    pub fn kernel_spectrum(&self, kernel: &Kernel) -> Spectrum {
        let mut grid = self.grid_zeros();
        let r = kernel.radius as i64;
        let (w, h) = (self.width as i64, self.height as i64);
        for dy in -r..=r {
            let gy = dy.rem_euclid(h) as usize;
            for dx in -r..=r {
                let v = kernel.at(dx, dy);
                if v != 0.0 {
                    let gx = dx.rem_euclid(w) as usize;
                    grid[gy * self.width + gx] += v as f32;
                }
            }
        }
        let mut s = self.spectrum_zeros();
        self.forward(&grid, &mut s);
        s
    }

    /// Circular convolution of a grid with a kernel spectrum, in place.
    pub fn convolve(&self, grid: &mut [f32], kernel: &Spectrum) {
        let mut s = self.spectrum_zeros();
        self.forward(grid, &mut s);
        s.mul_assign(kernel);
        self.inverse(&mut s, grid);
    }

    /// Forward transform of a grid whose rows outside `nonzero_rows` are all
    /// zero (they are not read), on the calling thread: the row transforms of
    /// the zero rows are skipped.
    pub fn forward_seq_rows(&self, input: &[f32], out: &mut Spectrum, nonzero_rows: Range<usize>) {
        let w = self.width;
        assert_eq!(
            input.len(),
            w * self.height,
            "input is not {w}x{}",
            self.height
        );
        self.forward_seq_rows_with(out, nonzero_rows, |y, row| {
            row.copy_from_slice(&input[y * w..(y + 1) * w]);
        });
    }

    /// Normalised inverse transform that writes only the rows in `rows` of
    /// `out` (the others are left as they were), on the calling thread.
    pub fn inverse_seq_rows(&self, spec: &mut Spectrum, out: &mut [f32], rows: Range<usize>) {
        let w = self.width;
        assert_eq!(
            out.len(),
            w * self.height,
            "output is not {w}x{}",
            self.height
        );
        self.inverse_seq_rows_with(spec, rows, |y, row, norm| {
            for (d, &v) in out[y * w..(y + 1) * w].iter_mut().zip(row) {
                *d = v * norm;
            }
        });
    }

    /// Forward transform of a grid produced row by row, on the calling thread:
    /// `fill(y, row)` writes row `y` (all `W` samples) for each `y` in
    /// `nonzero_rows`; the other rows are zero. Producing the rows straight
    /// into the transform's input saves a pass over a whole grid per transform
    /// (the model inversion's products `P · x`).
    pub fn forward_seq_rows_with(
        &self,
        out: &mut Spectrum,
        nonzero_rows: Range<usize>,
        mut fill: impl FnMut(usize, &mut [f32]),
    ) {
        let (w, h, b) = (self.width, self.height, self.bins);
        assert_eq!((out.bins, out.height), (b, h), "spectrum of the wrong size");
        assert!(
            nonzero_rows.start <= nonzero_rows.end && nonzero_rows.end <= h,
            "row range outside the grid"
        );
        with_rows(h * b, |rows| {
            rows[..nonzero_rows.start * b].fill(Complex32::new(0.0, 0.0));
            rows[nonzero_rows.end * b..].fill(Complex32::new(0.0, 0.0));
            let mut line = vec![0.0f32; w];
            let mut scratch = self.r2c.make_scratch_vec();
            for y in nonzero_rows {
                fill(y, &mut line);
                // Lengths are right by construction; realfft cannot fail here.
                let _ = self.r2c.process_with_scratch(
                    &mut line,
                    &mut rows[y * b..(y + 1) * b],
                    &mut scratch,
                );
            }
            transpose(rows, h, b, &mut out.data, false);
        });
        let mut scratch = vec![Complex32::new(0.0, 0.0); self.col_fwd.get_inplace_scratch_len()];
        self.col_fwd
            .process_with_scratch(&mut out.data, &mut scratch);
    }

    /// Normalised inverse transform consumed row by row, on the calling
    /// thread: `sink(y, row, norm)` receives row `y` for each `y` in `rows`,
    /// *unnormalised*, with the factor `norm` that normalises it (the caller
    /// folds it into its own pass). `spec` holds garbage afterwards.
    pub fn inverse_seq_rows_with(
        &self,
        spec: &mut Spectrum,
        rows: Range<usize>,
        mut sink: impl FnMut(usize, &[f32], f32),
    ) {
        let (w, h, b) = (self.width, self.height, self.bins);
        assert!(
            rows.start <= rows.end && rows.end <= h,
            "row range outside the grid"
        );
        assert_eq!(
            (spec.bins, spec.height),
            (b, h),
            "spectrum of the wrong size"
        );
        let mut scratch = vec![Complex32::new(0.0, 0.0); self.col_inv.get_inplace_scratch_len()];
        self.col_inv
            .process_with_scratch(&mut spec.data, &mut scratch);
        let norm = 1.0 / (w * h) as f32;
        let even = w % 2 == 0;
        with_rows(h * b, |buf| {
            transpose(&spec.data, b, h, buf, false);
            let mut line = vec![0.0f32; w];
            let mut scratch = self.c2r.make_scratch_vec();
            for y in rows {
                let s = &mut buf[y * b..(y + 1) * b];
                // The DC (and Nyquist) bins of a real row are real; drop rounding noise.
                s[0].im = 0.0;
                if even {
                    s[b - 1].im = 0.0;
                }
                let _ = self.c2r.process_with_scratch(s, &mut line, &mut scratch);
                sink(y, &line, norm);
            }
        });
    }

    fn forward_impl(&self, input: &[f32], out: &mut Spectrum, par: bool) {
        let (w, h, b) = (self.width, self.height, self.bins);
        assert_eq!(input.len(), w * h, "input is not {w}x{h}");
        assert_eq!((out.bins, out.height), (b, h), "spectrum of the wrong size");
        with_rows(h * b, |rows| self.forward_with(input, out, par, rows));
    }

    fn forward_with(&self, input: &[f32], out: &mut Spectrum, par: bool, rows: &mut [Complex32]) {
        let (w, h, b) = (self.width, self.height, self.bins);
        // Rows: real -> complex into a row-major (H x bins) buffer.
        let row_job = |scratch: &mut (Vec<f32>, Vec<Complex32>),
                       (src, dst): (&[f32], &mut [Complex32])| {
            for (s, d) in src.chunks_exact(w).zip(dst.chunks_exact_mut(b)) {
                scratch.0.copy_from_slice(s);
                // Lengths are right by construction; realfft cannot fail here.
                let _ = self
                    .r2c
                    .process_with_scratch(&mut scratch.0, d, &mut scratch.1);
            }
        };
        let init = || (vec![0.0f32; w], self.r2c.make_scratch_vec());
        let g = lines_per_task(w);
        if par {
            input
                .par_chunks(w * g)
                .zip(rows.par_chunks_mut(b * g))
                .for_each_init(init, row_job);
        } else {
            let mut sc = init();
            row_job(&mut sc, (input, rows));
        }
        // Transpose to bin-major and transform the columns.
        transpose(rows, h, b, &mut out.data, par);
        let scratch_len = self.col_fwd.get_inplace_scratch_len();
        let col_job = |scratch: &mut Vec<Complex32>, chunk: &mut [Complex32]| {
            self.col_fwd.process_with_scratch(chunk, scratch);
        };
        let init = || vec![Complex32::new(0.0, 0.0); scratch_len];
        let g = lines_per_task(h);
        if par {
            out.data.par_chunks_mut(h * g).for_each_init(init, col_job);
        } else {
            let mut sc = init();
            col_job(&mut sc, &mut out.data);
        }
    }

    fn inverse_impl(&self, spec: &mut Spectrum, out: &mut [f32], par: bool) {
        let (w, h, b) = (self.width, self.height, self.bins);
        assert_eq!(out.len(), w * h, "output is not {w}x{h}");
        assert_eq!(
            (spec.bins, spec.height),
            (b, h),
            "spectrum of the wrong size"
        );
        let scratch_len = self.col_inv.get_inplace_scratch_len();
        let col_job = |scratch: &mut Vec<Complex32>, chunk: &mut [Complex32]| {
            self.col_inv.process_with_scratch(chunk, scratch);
        };
        let init = || vec![Complex32::new(0.0, 0.0); scratch_len];
        let g = lines_per_task(h);
        if par {
            spec.data.par_chunks_mut(h * g).for_each_init(init, col_job);
        } else {
            let mut sc = init();
            col_job(&mut sc, &mut spec.data);
        }
        with_rows(h * b, |rows| {
            transpose(&spec.data, b, h, rows, par);
            self.inverse_rows_with(rows, out, par);
        });
    }

    /// The row (complex → real) half of the inverse.
    fn inverse_rows_with(&self, rows: &mut [Complex32], out: &mut [f32], par: bool) {
        let (w, b) = (self.width, self.bins);
        let norm = 1.0 / (w * self.height) as f32;
        let even = w % 2 == 0;
        let row_job = |scratch: &mut Vec<Complex32>, (src, dst): (&mut [Complex32], &mut [f32])| {
            for (s, d) in src.chunks_exact_mut(b).zip(dst.chunks_exact_mut(w)) {
                // The DC (and Nyquist) bins of a real row are real; drop rounding noise.
                s[0].im = 0.0;
                if even {
                    s[b - 1].im = 0.0;
                }
                let _ = self.c2r.process_with_scratch(s, d, scratch);
                d.iter_mut().for_each(|v| *v *= norm);
            }
        };
        let init = || self.c2r.make_scratch_vec();
        let g = lines_per_task(w);
        if par {
            rows.par_chunks_mut(b * g)
                .zip(out.par_chunks_mut(w * g))
                .for_each_init(init, row_job);
        } else {
            let mut sc = init();
            row_job(&mut sc, (rows, out));
        }
    }
}

/// Transpose a row-major `rows × cols` matrix into `dst` (row-major `cols × rows`).
fn transpose(src: &[Complex32], rows: usize, cols: usize, dst: &mut [Complex32], par: bool) {
    debug_assert_eq!(src.len(), rows * cols);
    debug_assert_eq!(dst.len(), rows * cols);
    const TILE: usize = 16;
    // One task fills TILE output rows (= TILE source columns).
    let job = |(t, chunk): (usize, &mut [Complex32])| {
        let c0 = t * TILE;
        let nc = chunk.len() / rows;
        for r0 in (0..rows).step_by(TILE) {
            let r1 = (r0 + TILE).min(rows);
            for r in r0..r1 {
                let s = &src[r * cols + c0..r * cols + c0 + nc];
                for (j, &v) in s.iter().enumerate() {
                    chunk[j * rows + r] = v;
                }
            }
        }
    };
    if par {
        dst.par_chunks_mut(rows * TILE).enumerate().for_each(job);
    } else {
        dst.chunks_mut(rows * TILE).enumerate().for_each(job);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive_dft(input: &[f32], w: usize, h: usize, kx: usize, ky: usize) -> (f64, f64) {
        let (mut re, mut im) = (0.0, 0.0);
        for y in 0..h {
            for x in 0..w {
                let a = -2.0
                    * std::f64::consts::PI
                    * ((kx * x) as f64 / w as f64 + (ky * y) as f64 / h as f64);
                re += input[y * w + x] as f64 * a.cos();
                im += input[y * w + x] as f64 * a.sin();
            }
        }
        (re, im)
    }

    fn test_signal(w: usize, h: usize) -> Vec<f32> {
        (0..w * h)
            .map(|i| ((i * 7919) % 101) as f32 / 101.0 - 0.3)
            .collect()
    }

    #[test]
    fn fast_len_is_smooth_and_minimal() {
        assert_eq!(fast_len(1), 1);
        assert_eq!(fast_len(11), 12);
        assert_eq!(fast_len(320), 320);
        assert_eq!(fast_len(321), 324);
        assert_eq!(fast_len(1153), 1176);
        assert_eq!(fast_len(97), 98);
    }

    #[test]
    fn forward_matches_naive_dft_and_round_trips() {
        for &(w, h) in &[(12, 10), (9, 7), (160, 130)] {
            let fft = Fft2d::new(w, h);
            let x = test_signal(w, h);
            let mut s = fft.spectrum_zeros();
            fft.forward(&x, &mut s);
            for &(kx, ky) in &[(0, 0), (1, 0), (0, 1), (w / 2, h - 1), (2, 3)] {
                let (re, im) = naive_dft(&x, w, h, kx, ky);
                let v = s.data[kx * h + ky];
                let scale = (w * h) as f64;
                assert!(
                    (v.re as f64 - re).abs() < 1e-4 * scale,
                    "{w}x{h} ({kx},{ky})"
                );
                assert!(
                    (v.im as f64 - im).abs() < 1e-4 * scale,
                    "{w}x{h} ({kx},{ky})"
                );
            }
            let mut back = fft.grid_zeros();
            fft.inverse(&mut s, &mut back);
            for (a, b) in x.iter().zip(&back) {
                assert!((a - b).abs() < 1e-5, "{w}x{h}: {a} vs {b}");
            }
            // Sequential and parallel agree.
            let mut s2 = fft.spectrum_zeros();
            fft.forward_seq(&x, &mut s2);
            let mut back2 = fft.grid_zeros();
            fft.inverse_seq(&mut s2, &mut back2);
            assert!(back.iter().zip(&back2).all(|(a, b)| (a - b).abs() < 1e-6));
        }
    }

    #[test]
    fn row_ranged_transforms_equal_the_full_ones() {
        let (w, h) = (20, 17);
        let fft = Fft2d::new(w, h);
        let mut grid = vec![0.0f32; w * h];
        for (i, v) in grid.iter_mut().enumerate().skip(4 * w).take(9 * w) {
            *v = ((i * 37 % 101) as f32 / 50.0) - 1.0;
        }
        let mut full = fft.spectrum_zeros();
        fft.forward_seq(&grid, &mut full);
        // A dirty spectrum: the ranged transform must overwrite every value.
        let mut ranged = Spectrum {
            data: vec![Complex32::new(7.0, -3.0); full.data.len()],
            ..fft.spectrum_zeros()
        };
        fft.forward_seq_rows(&grid, &mut ranged, 4..13);
        assert_eq!(full.data, ranged.data);
        // The ranged inverse writes exactly the asked rows.
        let mut back_full = vec![0.0f32; w * h];
        fft.inverse_seq(&mut full.clone(), &mut back_full);
        let mut back = vec![9.0f32; w * h];
        fft.inverse_seq_rows(&mut full, &mut back, 6..11);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if (6..11).contains(&y) {
                    assert_eq!(back[i], back_full[i]);
                    assert!((back[i] - grid[i]).abs() < 1e-5);
                } else {
                    assert_eq!(back[i], 9.0);
                }
            }
        }
    }

    #[test]
    fn row_producing_and_consuming_transforms_equal_the_grid_ones() {
        let (w, h) = (20, 17);
        let fft = Fft2d::new(w, h);
        let mut grid = vec![0.0f32; w * h];
        for (i, v) in grid.iter_mut().enumerate().skip(3 * w).take(10 * w) {
            *v = ((i * 53 % 97) as f32 / 40.0) - 1.2;
        }
        let mut full = fft.spectrum_zeros();
        fft.forward_seq(&grid, &mut full);
        let mut produced = Spectrum {
            data: vec![Complex32::new(5.0, 1.0); full.data.len()],
            ..fft.spectrum_zeros()
        };
        let mut asked = Vec::new();
        fft.forward_seq_rows_with(&mut produced, 3..13, |y, row| {
            asked.push(y);
            row.copy_from_slice(&grid[y * w..(y + 1) * w]);
        });
        assert_eq!(asked, (3..13).collect::<Vec<_>>());
        assert_eq!(full.data, produced.data);
        let mut back = fft.grid_zeros();
        fft.inverse_seq(&mut full.clone(), &mut back);
        let mut seen = Vec::new();
        fft.inverse_seq_rows_with(&mut full, 5..9, |y, row, norm| {
            seen.push(y);
            for (x, &v) in row.iter().enumerate() {
                assert!((v * norm - back[y * w + x]).abs() < 1e-6, "row {y} col {x}");
                assert!((v * norm - grid[y * w + x]).abs() < 1e-5);
            }
        });
        assert_eq!(seen, vec![5, 6, 7, 8]);
    }

    #[test]
    fn kernel_product_is_circular_convolution_and_conj_is_correlation() {
        let (w, h) = (14, 11);
        let fft = Fft2d::new(w, h);
        let radius = 2;
        let values: Vec<f64> = (0..25).map(|i| (i as f64 * 0.37).sin() + 1.1).collect();
        let k = Kernel { radius, values };
        let ks = fft.kernel_spectrum(&k);
        let x = test_signal(w, h);
        let mut conv = x.clone();
        fft.convolve(&mut conv, &ks);
        let mut s = fft.spectrum_zeros();
        fft.forward(&x, &mut s);
        s.mul_conj_assign(&ks);
        let mut corr = fft.grid_zeros();
        fft.inverse(&mut s, &mut corr);
        for y in 0..h as i64 {
            for xx in 0..w as i64 {
                let (mut c, mut r) = (0.0, 0.0);
                for dy in -2..=2i64 {
                    for dx in -2..=2i64 {
                        let src = |ox: i64, oy: i64| {
                            x[(oy.rem_euclid(h as i64) * w as i64 + ox.rem_euclid(w as i64))
                                as usize] as f64
                        };
                        c += k.at(dx, dy) * src(xx - dx, y - dy);
                        r += k.at(dx, dy) * src(xx + dx, y + dy);
                    }
                }
                let i = (y * w as i64 + xx) as usize;
                assert!((conv[i] as f64 - c).abs() < 1e-4, "conv at {xx},{y}");
                assert!((corr[i] as f64 - r).abs() < 1e-4, "corr at {xx},{y}");
            }
        }
    }
}
