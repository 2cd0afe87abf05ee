//! [`Image`]: one tile or one mosaic plane, a single channel of `f32`
//! samples, row-major.

use crate::error::{MosaicError, Result};

/// A single-channel image of `f32` samples, row-major (`pixels[y * width + x]`).
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    width: u32,
    height: u32,
    pixels: Vec<f32>,
}

impl Image {
    /// An image from its samples; fails unless `pixels.len() == width * height`
    /// and both sides are non-zero.
    pub fn new(width: u32, height: u32, pixels: Vec<f32>) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(MosaicError::InvalidImage {
                reason: format!("{width}x{height} has no pixels"),
            });
        }
        let expected = width as usize * height as usize;
        if pixels.len() != expected {
            return Err(MosaicError::InvalidImage {
                reason: format!(
                    "{width}x{height} needs {expected} samples, got {}",
                    pixels.len()
                ),
            });
        }
        Ok(Self {
            width,
            height,
            pixels,
        })
    }

    /// An image with every sample `value`.
    pub fn filled(width: u32, height: u32, value: f32) -> Result<Self> {
        Self::new(width, height, vec![value; width as usize * height as usize])
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// `(width, height)`.
    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// All samples, row-major.
    pub fn pixels(&self) -> &[f32] {
        &self.pixels
    }

    /// The samples, row-major, by value.
    pub fn into_pixels(self) -> Vec<f32> {
        self.pixels
    }

    /// Row `y` (panics if `y >= height`).
    pub fn row(&self, y: u32) -> &[f32] {
        let w = self.width as usize;
        &self.pixels[y as usize * w..(y as usize + 1) * w]
    }

    /// The sample at `(x, y)` (panics outside the image).
    pub fn get(&self, x: u32, y: u32) -> f32 {
        assert!(
            x < self.width && y < self.height,
            "({x}, {y}) is outside the image"
        );
        self.pixels[y as usize * self.width as usize + x as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checks_the_sample_count() {
        assert!(Image::new(2, 3, vec![0.0; 6]).is_ok());
        let e = Image::new(2, 3, vec![0.0; 5]).unwrap_err();
        assert_eq!(e.code(), "mosaic_invalid_image");
        assert!(Image::new(0, 3, vec![]).is_err());
    }

    #[test]
    fn rows_and_samples_are_row_major() {
        let img = Image::new(3, 2, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
        assert_eq!(img.row(1), &[3.0, 4.0, 5.0]);
        assert_eq!(img.get(2, 0), 2.0);
    }
}
