//! Phase correlation of two equally sized crops (Kuglin & Hines 1975; the
//! pairwise step of ASHLAR, Fiji Stitching and MIST): the translation
//! between them from the peak of the inverse FFT of their normalised
//! cross-power spectrum, refined to sub-pixel by a parabola through the peak
//! and its neighbours.
//!
//! Both crops are made zero-mean, tapered by a Hann window (so the crop
//! borders do not correlate with each other at zero shift) and zero-padded
//! by the largest shift looked for (so a shift does not wrap around).

use rustfft::num_complex::Complex;
use rustfft::{FftDirection, FftPlanner};

/// A translation between two crops and how sharply it was found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ShiftEstimate {
    /// `[x, y]` in pixels such that `b(u) ≈ a(u + shift)`.
    pub shift: [f64; 2],
    /// Height of the phase-correlation peak, 1 for identical content and
    /// near 0 for unrelated crops.
    pub peak: f64,
}

/// Reusable FFT plans for phase correlation.
pub(crate) struct PhaseCorrelator {
    planner: FftPlanner<f64>,
}

impl PhaseCorrelator {
    pub(crate) fn new() -> Self {
        Self {
            planner: FftPlanner::new(),
        }
    }

    /// The shift of `b` against `a` (both `width` x `height`, row-major),
    /// looking up to `max_shift` pixels far; `None` if either crop has no
    /// texture (constant) or the crops are too small to correlate.
    pub(crate) fn estimate(
        &mut self,
        a: &[f64],
        b: &[f64],
        width: usize,
        height: usize,
        max_shift: f64,
    ) -> Option<ShiftEstimate> {
        debug_assert_eq!(a.len(), width * height);
        debug_assert_eq!(b.len(), width * height);
        if width < 4 || height < 4 {
            return None;
        }
        let reach = max_shift.max(0.0).ceil() as usize + 1;
        let padded_w = fast_fft_len(width + reach.min(width));
        let padded_h = fast_fft_len(height + reach.min(height));
        let window_x = hann(width);
        let window_y = hann(height);
        let mut fa = windowed(a, width, height, &window_x, &window_y, padded_w, padded_h)?;
        let mut fb = windowed(b, width, height, &window_x, &window_y, padded_w, padded_h)?;
        self.fft2(&mut fa, padded_w, padded_h, FftDirection::Forward);
        self.fft2(&mut fb, padded_w, padded_h, FftDirection::Forward);
        let largest = fa
            .iter()
            .zip(&fb)
            .map(|(x, y)| (x * y.conj()).norm())
            .fold(0.0f64, f64::max);
        if !(largest > 0.0) {
            return None;
        }
        let floor = largest * 1e-12;
        for (x, y) in fa.iter_mut().zip(&fb) {
            let c = *x * y.conj();
            *x = c / (c.norm() + floor);
        }
        self.fft2(&mut fa, padded_w, padded_h, FftDirection::Inverse);
        let scale = 1.0 / (padded_w * padded_h) as f64;
        let surface: Vec<f64> = fa.iter().map(|c| c.re * scale).collect();
        let (best, peak) =
            surface
                .iter()
                .copied()
                .enumerate()
                .fold(
                    (0, f64::NEG_INFINITY),
                    |acc, (i, v)| if v > acc.1 { (i, v) } else { acc },
                );
        let (px, py) = (best % padded_w, best / padded_w);
        let at = |x: usize, y: usize| surface[y * padded_w + x];
        let dx = parabola_vertex(
            at((px + padded_w - 1) % padded_w, py),
            peak,
            at((px + 1) % padded_w, py),
        );
        let dy = parabola_vertex(
            at(px, (py + padded_h - 1) % padded_h),
            peak,
            at(px, (py + 1) % padded_h),
        );
        // With b(u) = a(u + s), FA·conj(FB) = |FA|² e^{-iks}: the peak sits
        // at +s (mod the padded size).
        let signed = |p: usize, n: usize| {
            if p > n / 2 {
                p as f64 - n as f64
            } else {
                p as f64
            }
        };
        Some(ShiftEstimate {
            shift: [signed(px, padded_w) + dx, signed(py, padded_h) + dy],
            peak,
        })
    }

    fn fft2(&mut self, data: &mut [Complex<f64>], width: usize, height: usize, dir: FftDirection) {
        // Rows: one contiguous batch of `height` transforms of length `width`.
        self.planner.plan_fft(width, dir).process(data);
        let mut columns = vec![Complex::new(0.0, 0.0); width * height];
        for y in 0..height {
            for x in 0..width {
                columns[x * height + y] = data[y * width + x];
            }
        }
        self.planner.plan_fft(height, dir).process(&mut columns);
        for x in 0..width {
            for y in 0..height {
                data[y * width + x] = columns[x * height + y];
            }
        }
    }
}

/// The crop made zero-mean and windowed, in the top-left corner of a
/// zero-padded complex buffer; `None` if it is constant.
fn windowed(
    pixels: &[f64],
    width: usize,
    height: usize,
    window_x: &[f64],
    window_y: &[f64],
    padded_w: usize,
    padded_h: usize,
) -> Option<Vec<Complex<f64>>> {
    let n = pixels.len() as f64;
    let mean = pixels.iter().sum::<f64>() / n;
    let variance = pixels.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    if !(variance > 1e-20 * (mean * mean).max(1e-30)) || !variance.is_finite() {
        return None;
    }
    let mut out = vec![Complex::new(0.0, 0.0); padded_w * padded_h];
    for y in 0..height {
        for x in 0..width {
            out[y * padded_w + x].re = (pixels[y * width + x] - mean) * window_x[x] * window_y[y];
        }
    }
    Some(out)
}

/// A Hann window of `n` samples without zero end points.
fn hann(n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| 0.5 - 0.5 * (2.0 * std::f64::consts::PI * (i as f64 + 0.5) / n as f64).cos())
        .collect()
}

/// The offset of the vertex of the parabola through `(-1, left)`,
/// `(0, centre)`, `(1, right)`, within ±0.5.
fn parabola_vertex(left: f64, centre: f64, right: f64) -> f64 {
    let curvature = left - 2.0 * centre + right;
    if curvature < 0.0 {
        (0.5 * (left - right) / curvature).clamp(-0.5, 0.5)
    } else {
        0.0
    }
}

/// The smallest length `>= n` whose only prime factors are 2, 3 and 5.
pub(crate) fn fast_fft_len(n: usize) -> usize {
    let mut m = n.max(1);
    loop {
        let mut r = m;
        for p in [2, 3, 5] {
            while r.is_multiple_of(p) {
                r /= p;
            }
        }
        if r == 1 {
            return m;
        }
        m += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lattice(x: i64, y: i64, octave: u64) -> f64 {
        let mut z = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
            ^ octave.wrapping_mul(0x1656_67B1_9E37_79F9);
        z = (z ^ (z >> 31)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 29)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 32)) >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    }

    /// Multi-octave value noise, continuous, sampled at any real position.
    fn texture(x: f64, y: f64) -> f64 {
        let mut v = 0.0;
        for (octave, scale) in [23.0f64, 9.0, 4.0].into_iter().enumerate() {
            let (sx, sy) = (x / scale, y / scale);
            let (gx, gy) = (sx.floor(), sy.floor());
            let (fx, fy) = (sx - gx, sy - gy);
            let (fx, fy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
            let (gx, gy, o) = (gx as i64, gy as i64, octave as u64);
            let top = lattice(gx, gy, o) * (1.0 - fx) + lattice(gx + 1, gy, o) * fx;
            let bottom = lattice(gx, gy + 1, o) * (1.0 - fx) + lattice(gx + 1, gy + 1, o) * fx;
            v += (top * (1.0 - fy) + bottom * fy) * scale;
        }
        v
    }

    fn crop(ox: f64, oy: f64, w: usize, h: usize) -> Vec<f64> {
        (0..h)
            .flat_map(|y| (0..w).map(move |x| texture(x as f64 + ox, y as f64 + oy)))
            .collect()
    }

    #[test]
    fn finds_integer_shifts_with_the_right_sign() {
        let mut pc = PhaseCorrelator::new();
        for &(sx, sy) in &[(0.0, 0.0), (3.0, -2.0), (-5.0, 4.0), (7.0, 7.0)] {
            let a = crop(0.0, 0.0, 48, 96);
            // b(u) = a(u + s)
            let b = crop(sx, sy, 48, 96);
            let est = pc.estimate(&a, &b, 48, 96, 10.0).unwrap();
            assert!(
                (est.shift[0] - sx).abs() < 0.1 && (est.shift[1] - sy).abs() < 0.1,
                "expected ({sx}, {sy}), got {:?}",
                est.shift
            );
            assert!(est.peak > 0.2, "peak {}", est.peak);
        }
    }

    #[test]
    fn refines_to_sub_pixel() {
        let mut pc = PhaseCorrelator::new();
        let a = crop(0.0, 0.0, 64, 64);
        let b = crop(2.3, -1.6, 64, 64);
        let est = pc.estimate(&a, &b, 64, 64, 8.0).unwrap();
        assert!((est.shift[0] - 2.3).abs() < 0.25, "{:?}", est.shift);
        assert!((est.shift[1] + 1.6).abs() < 0.25, "{:?}", est.shift);
    }

    #[test]
    fn constant_crops_have_no_shift() {
        let mut pc = PhaseCorrelator::new();
        let a = vec![3.0; 32 * 32];
        let b = crop(0.0, 0.0, 32, 32);
        assert!(pc.estimate(&a, &b, 32, 32, 4.0).is_none());
        assert!(pc.estimate(&b, &a, 32, 32, 4.0).is_none());
    }

    #[test]
    fn fast_lengths() {
        assert_eq!(fast_fft_len(1), 1);
        assert_eq!(fast_fft_len(7), 8);
        assert_eq!(fast_fft_len(43), 45);
        assert_eq!(fast_fft_len(97), 100);
        assert_eq!(fast_fft_len(512), 512);
    }
}
