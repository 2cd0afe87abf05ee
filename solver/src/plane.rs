//! `Plane`: a row-major `f32` image, the unit of data every equation works on.

use crate::error::{Result, SolverError};

/// A row-major grayscale image of `f32` samples.
#[derive(Clone, PartialEq)]
pub struct Plane {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `width * height` samples, row after row.
    pub data: Vec<f32>,
}

impl std::fmt::Debug for Plane {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Plane({}x{})", self.width, self.height)
    }
}

impl Plane {
    /// A plane of zeros.
    pub fn zeros(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    /// A plane filled with `value`.
    pub fn filled(width: usize, height: usize, value: f32) -> Self {
        Self {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    /// Wrap samples; fails when the length is not `width * height`.
    pub fn from_vec(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        if data.len() != width * height {
            return Err(SolverError::SizeMismatch(format!(
                "{} samples for a {width}x{height} plane",
                data.len()
            )));
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// A plane computed pixel by pixel from `f(x, y)`.
    pub fn from_fn(width: usize, height: usize, mut f: impl FnMut(usize, usize) -> f32) -> Self {
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        Self {
            width,
            height,
            data,
        }
    }

    /// Sample at `(x, y)`.
    #[inline]
    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Mutable sample at `(x, y)`.
    #[inline]
    pub fn get_mut(&mut self, x: usize, y: usize) -> &mut f32 {
        &mut self.data[y * self.width + x]
    }

    /// Number of pixels.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// True for a 0-pixel plane.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Same width and height as `other`.
    pub fn same_size(&self, other: &Plane) -> bool {
        self.width == other.width && self.height == other.height
    }

    /// Fails unless `other` has the same size.
    pub fn check_same_size(&self, other: &Plane, what: &str) -> Result<()> {
        if self.same_size(other) {
            Ok(())
        } else {
            Err(SolverError::SizeMismatch(format!(
                "{what}: {}x{} vs {}x{}",
                self.width, self.height, other.width, other.height
            )))
        }
    }

    /// Mean of all samples (in `f64`).
    pub fn mean(&self) -> f64 {
        if self.data.is_empty() {
            return 0.0;
        }
        self.data.iter().map(|&v| v as f64).sum::<f64>() / self.data.len() as f64
    }

    /// Largest sample (`-inf` for an empty plane).
    pub fn max(&self) -> f32 {
        self.data.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    }

    /// Smallest sample (`+inf` for an empty plane).
    pub fn min(&self) -> f32 {
        self.data.iter().copied().fold(f32::INFINITY, f32::min)
    }

    /// Multiply every sample by `k`.
    pub fn scale(&mut self, k: f32) {
        self.data.iter_mut().for_each(|v| *v *= k);
    }

    /// `self += k * other`.
    pub fn add_scaled(&mut self, other: &Plane, k: f32) {
        debug_assert!(self.same_size(other));
        self.data
            .iter_mut()
            .zip(&other.data)
            .for_each(|(a, &b)| *a += k * b);
    }

    /// The sub-rectangle at `(x0, y0)` of size `w x h`.
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Plane {
        Plane::from_fn(w, h, |x, y| self.get(x0 + x, y0 + y))
    }

    /// Nearest-neighbour free bilinear resample to `w x h` (used for textures).
    pub fn resize_bilinear(&self, w: usize, h: usize) -> Plane {
        let sx = self.width as f64 / w as f64;
        let sy = self.height as f64 / h as f64;
        Plane::from_fn(w, h, |x, y| {
            let fx = ((x as f64 + 0.5) * sx - 0.5).clamp(0.0, (self.width - 1) as f64);
            let fy = ((y as f64 + 0.5) * sy - 0.5).clamp(0.0, (self.height - 1) as f64);
            let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
            let (tx, ty) = ((fx - x0 as f64) as f32, (fy - y0 as f64) as f32);
            let top = self.get(x0, y0) * (1.0 - tx) + self.get(x1, y0) * tx;
            let bottom = self.get(x0, y1) * (1.0 - tx) + self.get(x1, y1) * tx;
            top * (1.0 - ty) + bottom * ty
        })
    }

    /// Mirror-pad by `pad` pixels on every side (symmetric, edge pixel repeated:
    /// `... c b a | a b c ... x y z | z y x ...`). Pads wider than the plane reflect
    /// again, so any pad is valid.
    pub fn mirror_pad(&self, pad: usize) -> Plane {
        let (w, h) = (self.width as i64, self.height as i64);
        let reflect = |i: i64, n: i64| -> usize {
            let period = 2 * n;
            let m = i.rem_euclid(period);
            (if m < n { m } else { period - 1 - m }) as usize
        };
        let p = pad as i64;
        Plane::from_fn(self.width + 2 * pad, self.height + 2 * pad, |x, y| {
            self.get(reflect(x as i64 - p, w), reflect(y as i64 - p, h))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mirror_pad_reflects_with_edge_repeated() {
        let p = Plane::from_vec(3, 1, vec![1.0, 2.0, 3.0]).unwrap();
        let q = p.mirror_pad(2);
        assert_eq!(q.width, 7);
        assert_eq!(&q.data[0..7], &[2.0, 1.0, 1.0, 2.0, 3.0, 3.0, 2.0]);
    }

    #[test]
    fn from_vec_checks_length() {
        assert!(Plane::from_vec(2, 2, vec![0.0; 3]).is_err());
    }
}
