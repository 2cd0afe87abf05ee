//! The 8-bit PNG preview: one small pyramid level, contrast-stretched
//! between two percentiles of its covered samples (robust to hot pixels
//! and to the fill value outside the scan), uncovered pixels black.

use std::io::Cursor;
use std::path::Path;

use crate::atomic::write_bytes_atomically;
use crate::error::{MosaicError, Result};

/// The `[low, high]` percentiles (0-100) of the finite covered samples,
/// `None` if there are none.
pub(crate) fn percentile_range(
    values: &[f32],
    covered: &[bool],
    percentiles: [f64; 2],
) -> Option<[f32; 2]> {
    let mut samples: Vec<f32> = values
        .iter()
        .zip(covered)
        .filter(|(v, c)| **c && v.is_finite())
        .map(|(v, _)| *v)
        .collect();
    if samples.is_empty() {
        return None;
    }
    let n = samples.len();
    let mut at = |p: f64| {
        let rank = ((p / 100.0) * (n - 1) as f64).round() as usize;
        let (_, v, _) = samples.select_nth_unstable_by(rank.min(n - 1), f32::total_cmp);
        *v
    };
    let low = at(percentiles[0]);
    let high = at(percentiles[1]);
    Some([low, high])
}

/// Map `values` linearly so that `range[0]` is 0 and `range[1]` is 255,
/// clamping; uncovered and non-finite samples are 0.
pub(crate) fn stretch_to_u8(values: &[f32], covered: &[bool], range: [f32; 2]) -> Vec<u8> {
    let span = range[1] - range[0];
    values
        .iter()
        .zip(covered)
        .map(|(&v, &c)| {
            if !c || !v.is_finite() {
                0
            } else if !(span > 0.0) {
                128
            } else {
                (((v - range[0]) / span).clamp(0.0, 1.0) * 255.0).round() as u8
            }
        })
        .collect()
}

/// Encode an 8-bit grayscale PNG and write it atomically.
pub(crate) fn write_png(path: &Path, width: u32, height: u32, gray: Vec<u8>) -> Result<()> {
    let img = image::GrayImage::from_raw(width, height, gray)
        .ok_or_else(|| MosaicError::internal("preview buffer does not match its size"))?;
    let mut bytes = Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(|source| MosaicError::Png {
            path: path.to_path_buf(),
            source,
        })?;
    write_bytes_atomically(path, bytes.get_ref())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_ignore_uncovered_and_outliers() {
        let mut values: Vec<f32> = (0..1000).map(|i| i as f32).collect();
        values[10] = 1e9; // a hot pixel
        values.push(-5.0); // the fill value, uncovered
        let mut covered = vec![true; 1000];
        covered.push(false);
        let r = percentile_range(&values, &covered, [0.5, 99.5]).unwrap();
        assert!((r[0] - 5.0).abs() <= 1.0, "{r:?}");
        assert!((r[1] - 994.0).abs() <= 1.0, "{r:?}");
        assert!(percentile_range(&values, &vec![false; 1001], [0.5, 99.5]).is_none());
    }

    #[test]
    fn stretch_clamps_and_blackens_uncovered() {
        let g = stretch_to_u8(
            &[0.0, 5.0, 10.0, 20.0, 7.0],
            &[true, true, true, true, false],
            [0.0, 10.0],
        );
        assert_eq!(g, vec![0, 128, 255, 255, 0]);
        assert_eq!(stretch_to_u8(&[3.0], &[true], [3.0, 3.0]), vec![128]);
    }

    #[test]
    fn png_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("p.png");
        write_png(&p, 3, 2, vec![0, 50, 100, 150, 200, 250]).unwrap();
        let back = image::open(&p).unwrap().into_luma8();
        assert_eq!(back.into_raw(), vec![0, 50, 100, 150, 200, 250]);
    }
}
