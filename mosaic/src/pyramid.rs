//! The resolution pyramid: each level the 2 x 2 mean of the one above,
//! computed band by band as the level above is produced, so no level is
//! ever held whole.
//!
//! Level sizes halve, rounding up (an odd last row or column averages the
//! one or two samples it has), until a level fits in one tile. A reduced
//! sample averages only the covered samples below it and is uncovered
//! (fill value) only if none is, so the mosaic's ragged border does not
//! darken the reduced levels.

use rayon::prelude::*;

use crate::assemble::{AssembledMosaic, Band};
use crate::error::{MosaicError, Result};
use crate::image::Image;

/// `(width, height)` of every level, full resolution first, halving until
/// the level fits in one `tile` x `tile` tile.
pub(crate) fn level_sizes(width: u32, height: u32, tile: u32) -> Vec<(u32, u32)> {
    let mut sizes = vec![(width, height)];
    while let Some(&(w, h)) = sizes.last()
        && (w > tile || h > tile)
    {
        sizes.push((w.div_ceil(2), h.div_ceil(2)));
    }
    sizes
}

/// One output row of the 2 x 2 reduction from two input rows (`bottom`
/// absent for an odd last row).
fn reduce_row_pair(
    top: (&[f32], &[bool]),
    bottom: Option<(&[f32], &[bool])>,
    out: &mut [f32],
    out_covered: &mut [bool],
    fill: f32,
) {
    let width = top.0.len();
    for (x, (value, covered)) in out.iter_mut().zip(out_covered.iter_mut()).enumerate() {
        let mut sum = 0f32;
        let mut count = 0u32;
        for sx in [2 * x, 2 * x + 1] {
            if sx >= width {
                continue;
            }
            for row in std::iter::once(top).chain(bottom) {
                if row.1[sx] {
                    sum += row.0[sx];
                    count += 1;
                }
            }
        }
        if count > 0 {
            *value = sum / count as f32;
            *covered = true;
        } else {
            *value = fill;
            *covered = false;
        }
    }
}

/// The 2 x 2 reduction of a band (whose first row is even).
fn reduce_band(band: &Band, fill: f32) -> Band {
    let width = band.width as usize;
    let out_width = band.width.div_ceil(2) as usize;
    let out_rows = band.rows.div_ceil(2) as usize;
    let mut values = vec![fill; out_width * out_rows];
    let mut covered = vec![false; out_width * out_rows];
    values
        .par_chunks_mut(out_width)
        .zip(covered.par_chunks_mut(out_width))
        .enumerate()
        .for_each(|(r, (out, out_covered))| {
            let row = |i: usize| {
                (
                    &band.values[i * width..(i + 1) * width],
                    &band.covered[i * width..(i + 1) * width],
                )
            };
            let bottom = (2 * r + 1 < band.rows as usize).then(|| row(2 * r + 1));
            reduce_row_pair(row(2 * r), bottom, out, out_covered, fill);
        });
    Band {
        y0: band.y0 / 2,
        width: out_width as u32,
        rows: out_rows as u32,
        values,
        covered,
    }
}

/// The 2 x 2 reduction of a whole in-memory mosaic: what the writer's
/// reduced levels hold, sample for sample.
pub fn downsample_2x2(mosaic: &AssembledMosaic, fill: f32) -> AssembledMosaic {
    let (w, h) = mosaic.image.size();
    let band = Band {
        y0: 0,
        width: w,
        rows: h,
        values: mosaic.image.pixels().to_vec(),
        covered: mosaic.covered.clone(),
    };
    let half = reduce_band(&band, fill);
    AssembledMosaic {
        image: Image::new(half.width, half.rows, half.values).expect("sizes agree"),
        covered: half.covered,
        origin_px: mosaic.origin_px,
    }
}

/// Where finished bands go: `(level, band)`, each level's bands top to
/// bottom, a level's band before the reduced band made from it.
pub(crate) type BandSink<'s> = dyn FnMut(usize, &Band) -> Result<()> + 's;

/// Folds full-resolution bands into every reduced level.
pub(crate) struct PyramidReducer {
    sizes: Vec<(u32, u32)>,
    band_rows: u32,
    fill: f32,
    /// Rows of each level waiting to make up a band.
    pending: Vec<Option<Band>>,
    /// Rows of each level handed to the sink.
    emitted: Vec<u32>,
}

impl PyramidReducer {
    /// `band_rows` must be even (it is the TIFF tile size, a multiple of 16).
    pub(crate) fn new(sizes: Vec<(u32, u32)>, band_rows: u32, fill: f32) -> Self {
        debug_assert!(band_rows.is_multiple_of(2));
        let n = sizes.len();
        Self {
            sizes,
            band_rows,
            fill,
            pending: vec![None; n],
            emitted: vec![0; n],
        }
    }

    /// Hand a finished band of `level` to `sink`, then fold it into the
    /// next level, handing on every band that completes.
    pub(crate) fn push(&mut self, level: usize, band: Band, sink: &mut BandSink<'_>) -> Result<()> {
        if band.y0 != self.emitted[level] || band.width != self.sizes[level].0 {
            return Err(MosaicError::internal(format!(
                "level {level}: band at row {} (width {}) after {} rows of width {}",
                band.y0, band.width, self.emitted[level], self.sizes[level].0
            )));
        }
        sink(level, &band)?;
        self.emitted[level] += band.rows;
        let next = level + 1;
        if next >= self.sizes.len() {
            return Ok(());
        }
        let half = reduce_band(&band, self.fill);
        let pending = match self.pending[next].take() {
            None => half,
            Some(mut p) => {
                p.rows += half.rows;
                p.values.extend_from_slice(&half.values);
                p.covered.extend_from_slice(&half.covered);
                p
            }
        };
        if pending.rows >= self.band_rows || pending.y0 + pending.rows >= self.sizes[next].1 {
            self.push(next, pending, sink)
        } else {
            self.pending[next] = Some(pending);
            Ok(())
        }
    }

    /// Check that every level was produced completely.
    pub(crate) fn finish(&mut self) -> Result<()> {
        for (level, (&(_, h), &done)) in self.sizes.iter().zip(&self.emitted).enumerate() {
            if done != h || self.pending[level].is_some() {
                return Err(MosaicError::internal(format!(
                    "level {level} has {done} of {h} rows"
                )));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_halve_until_one_tile() {
        assert_eq!(level_sizes(100, 50, 512), vec![(100, 50)]);
        assert_eq!(
            level_sizes(1100, 600, 512),
            vec![(1100, 600), (550, 300), (275, 150)]
        );
        assert_eq!(level_sizes(513, 1, 512), vec![(513, 1), (257, 1)]);
    }

    fn mosaic(w: u32, h: u32, covered: impl Fn(u32, u32) -> bool) -> AssembledMosaic {
        let values = (0..w * h).map(|i| i as f32).collect();
        AssembledMosaic {
            image: Image::new(w, h, values).unwrap(),
            covered: (0..w * h).map(|i| covered(i % w, i / w)).collect(),
            origin_px: [0.0, 0.0],
        }
    }

    #[test]
    fn reduction_averages_covered_samples() {
        let m = mosaic(3, 3, |x, y| !(x == 1 && y == 0));
        let r = downsample_2x2(&m, -1.0);
        assert_eq!(r.image.size(), (2, 2));
        // Top-left block: 0, (1 uncovered), 3, 4.
        assert!((r.image.get(0, 0) - 7.0 / 3.0).abs() < 1e-6);
        // Right column: 2, 5 (odd width).
        assert_eq!(r.image.get(1, 0), 3.5);
        // Bottom row: 6, 7 (odd height); corner: 8.
        assert_eq!(r.image.get(0, 1), 6.5);
        assert_eq!(r.image.get(1, 1), 8.0);
        let none = downsample_2x2(&mosaic(2, 2, |_, _| false), -1.0);
        assert_eq!(none.image.get(0, 0), -1.0);
        assert!(!none.covered[0]);
    }

    #[test]
    fn streaming_matches_whole_image_reduction() {
        let (w, h, tile) = (37u32, 45u32, 8u32);
        let full = mosaic(w, h, |x, y| (x * 7 + y * 3) % 11 != 0);
        let sizes = level_sizes(w, h, tile);
        assert_eq!(sizes.len(), 4);
        let mut reducer = PyramidReducer::new(sizes.clone(), tile, 0.0);
        let mut levels: Vec<Vec<f32>> = vec![Vec::new(); sizes.len()];
        let mut sink = |level: usize, band: &Band| {
            levels[level].extend_from_slice(&band.values);
            Ok(())
        };
        for y0 in (0..h).step_by(tile as usize) {
            let rows = tile.min(h - y0);
            let range = (y0 * w) as usize..((y0 + rows) * w) as usize;
            let band = Band {
                y0,
                width: w,
                rows,
                values: full.image.pixels()[range.clone()].to_vec(),
                covered: full.covered[range].to_vec(),
            };
            reducer.push(0, band, &mut sink).unwrap();
        }
        reducer.finish().unwrap();
        let mut expected = full;
        for (level, &(lw, lh)) in sizes.iter().enumerate() {
            assert_eq!(expected.image.size(), (lw, lh));
            assert_eq!(levels[level], expected.image.pixels(), "level {level}");
            expected = downsample_2x2(&expected, 0.0);
        }
    }
}
