//! Streaming assembly: the full-resolution mosaic, one band of rows at a
//! time, from the tiles that intersect the band.
//!
//! Each mosaic pixel is the feather blend of every tile covering it: the
//! tile's value, bilinearly interpolated at the tile's fractional position,
//! weighted by the product of its distances (in pixels, plus one) to the
//! tile's nearer left/right and nearer top/bottom edge (linear blending, as
//! Fiji Stitching's default). Seams fade across the whole overlap and a
//! tile's border pixels count least. Pixels no tile
//! covers take the fill value and are marked uncovered.
//!
//! A tile is read when the first band that needs it starts and dropped when
//! the last one ends, so every tile is read exactly once and only the tiles
//! of about two scan rows are held, whatever the mosaic's size.

use rayon::prelude::*;

use crate::error::Result;
use crate::image::Image;
use crate::layout::{AxisSpan, MosaicGeometry, TileLayout};
use crate::source::{TileCache, TileSource};

/// A horizontal strip of one mosaic level: `rows` rows from `y0`, full width.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Band {
    pub y0: u32,
    pub width: u32,
    pub rows: u32,
    /// `rows * width` samples, row-major.
    pub values: Vec<f32>,
    /// Whether any tile covers each sample.
    pub covered: Vec<bool>,
}

/// Produces the mosaic's bands top to bottom.
pub(crate) struct BandAssembler<'a> {
    geometry: &'a MosaicGeometry,
    cache: TileCache<'a>,
    band_rows: u32,
    next_y: u32,
    fill: f32,
}

impl<'a> BandAssembler<'a> {
    pub(crate) fn new(
        geometry: &'a MosaicGeometry,
        layout: &'a TileLayout,
        source: &'a dyn TileSource,
        band_rows: u32,
        fill: f32,
    ) -> Self {
        let band_rows = band_rows.max(1);
        let uses = (0..layout.len())
            .map(|i| {
                let rows = geometry.rows(i);
                let cols = geometry.columns(i);
                if rows.last < rows.first || cols.last < cols.first {
                    return 0;
                }
                let first_band = rows.first / i64::from(band_rows);
                let last_band = rows.last / i64::from(band_rows);
                (last_band - first_band + 1) as u32
            })
            .collect();
        Self {
            geometry,
            cache: TileCache::new(source, layout, uses),
            band_rows,
            next_y: 0,
            fill,
        }
    }

    /// Tiles read from the source so far.
    pub(crate) fn reads(&self) -> usize {
        self.cache.reads()
    }

    /// The most tiles held at once so far.
    pub(crate) fn peak_tiles_held(&self) -> usize {
        self.cache.peak_loaded()
    }

    /// The next band, or `None` after the last.
    pub(crate) fn next_band(&mut self) -> Result<Option<Band>> {
        let g = self.geometry;
        if self.next_y >= g.height {
            return Ok(None);
        }
        let y0 = self.next_y;
        let rows = self.band_rows.min(g.height - y0);
        let y1 = i64::from(y0 + rows) - 1;
        let mut tiles = Vec::new();
        for i in 0..g.tile_origins.len() {
            let (r, c) = (g.rows(i), g.columns(i));
            if r.first <= y1 && r.last >= i64::from(y0) && c.first <= c.last && r.first <= r.last {
                tiles.push(PlacedTile {
                    image: self.cache.get(i)?,
                    rows: r,
                    columns: c,
                });
            }
        }
        let width = g.width as usize;
        let mut values = vec![self.fill; width * rows as usize];
        let mut covered = vec![false; width * rows as usize];
        values
            .par_chunks_mut(width)
            .zip(covered.par_chunks_mut(width))
            .enumerate()
            .for_each(|(r, (value_row, covered_row))| {
                blend_row(i64::from(y0) + r as i64, &tiles, value_row, covered_row);
            });
        for i in 0..g.tile_origins.len() {
            let (r, c) = (g.rows(i), g.columns(i));
            if r.first <= y1 && r.last >= i64::from(y0) && c.first <= c.last && r.first <= r.last {
                self.cache.release(i);
            }
        }
        self.next_y += rows;
        Ok(Some(Band {
            y0,
            width: g.width,
            rows,
            values,
            covered,
        }))
    }
}

struct PlacedTile {
    image: std::sync::Arc<Image>,
    rows: AxisSpan,
    columns: AxisSpan,
}

/// Feather-blend mosaic row `y` from `tiles` into `out` (left at the fill
/// value where nothing covers it).
fn blend_row(y: i64, tiles: &[PlacedTile], out: &mut [f32], covered: &mut [bool]) {
    let mut sum = vec![0f32; out.len()];
    let mut weight = vec![0f32; out.len()];
    for t in tiles
        .iter()
        .filter(|t| t.rows.first <= y && y <= t.rows.last)
    {
        let (tw, th) = t.image.size();
        let v0 = (y - t.rows.first) as usize;
        let b = t.rows.frac as f32;
        let v1 = (v0 + 1).min(th as usize - 1);
        let v = v0 as f32 + b;
        let weight_y = v.min(th as f32 - 1.0 - v) + 1.0;
        let upper = t.image.row(v0 as u32);
        let lower = t.image.row(v1 as u32);
        let a = t.columns.frac as f32;
        let last_sample = tw as usize - 1;
        let first_x = t.columns.first.max(0) as usize;
        let last_x = (t.columns.last as usize).min(out.len() - 1);
        for x in first_x..=last_x {
            let u0 = x - t.columns.first as usize;
            let u1 = (u0 + 1).min(last_sample);
            let value = if a == 0.0 && b == 0.0 {
                upper[u0]
            } else {
                (1.0 - b) * ((1.0 - a) * upper[u0] + a * upper[u1])
                    + b * ((1.0 - a) * lower[u0] + a * lower[u1])
            };
            let u = u0 as f32 + a;
            let w = (u.min(last_sample as f32 - u) + 1.0) * weight_y;
            sum[x] += w * value;
            weight[x] += w;
        }
    }
    for x in 0..out.len() {
        if weight[x] > 0.0 {
            out[x] = sum[x] / weight[x];
            covered[x] = true;
        }
    }
}

/// A whole mosaic level held in memory with its coverage mask: what
/// [`assemble_in_memory`] returns (for small mosaics and tests; the writer
/// never builds one).
#[derive(Debug, Clone, PartialEq)]
pub struct AssembledMosaic {
    /// The blended mosaic.
    pub image: Image,
    /// `true` where at least one tile covers the pixel, row-major.
    pub covered: Vec<bool>,
    /// Stage pixel frame coordinates of pixel (0, 0).
    pub origin_px: [f64; 2],
}

/// Assemble the whole full-resolution mosaic in memory, with the same
/// blending as the streaming writer (bit-identical values).
pub fn assemble_in_memory(
    layout: &TileLayout,
    placement: &crate::layout::Placement,
    source: &dyn TileSource,
    fill: f32,
) -> Result<AssembledMosaic> {
    let geometry = MosaicGeometry::new(layout, placement)?;
    let mut assembler = BandAssembler::new(&geometry, layout, source, 256, fill);
    let mut values = Vec::with_capacity(geometry.width as usize * geometry.height as usize);
    let mut covered = Vec::with_capacity(values.capacity());
    while let Some(band) = assembler.next_band()? {
        values.extend_from_slice(&band.values);
        covered.extend_from_slice(&band.covered);
    }
    Ok(AssembledMosaic {
        image: Image::new(geometry.width, geometry.height, values)?,
        covered,
        origin_px: geometry.origin_px,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::{Placement, TileGeometry};
    use crate::source::{InMemoryTiles, TileFn};
    use std::cell::Cell;

    fn geometry(w: u32, h: u32, x: f64, y: f64) -> TileGeometry {
        TileGeometry {
            width: w,
            height: h,
            stage_x_mm: x,
            stage_y_mm: y,
        }
    }

    #[test]
    fn a_single_tile_is_copied_exactly() {
        let img = Image::new(3, 2, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        let layout = TileLayout::new(vec![geometry(3, 2, 7.0, 9.0)], 1.0).unwrap();
        let m = assemble_in_memory(
            &layout,
            &layout.nominal_placement(),
            &InMemoryTiles::new(vec![img.clone()]),
            0.0,
        )
        .unwrap();
        assert_eq!(m.image, img);
        assert!(m.covered.iter().all(|&c| c));
        assert_eq!(m.origin_px, [7.0, 9.0]);
    }

    #[test]
    fn overlaps_are_feathered_between_the_two_values() {
        // Two 10x4 tiles, the second 6 px to the right: columns 6..=9 overlap.
        let layout = TileLayout::new(
            vec![geometry(10, 4, 0.0, 0.0), geometry(10, 4, 6.0, 0.0)],
            1.0,
        )
        .unwrap();
        let tiles = vec![
            Image::filled(10, 4, 1.0).unwrap(),
            Image::filled(10, 4, 3.0).unwrap(),
        ];
        let m = assemble_in_memory(
            &layout,
            &layout.nominal_placement(),
            &InMemoryTiles::new(tiles),
            0.0,
        )
        .unwrap();
        assert_eq!(m.image.size(), (16, 4));
        let row = m.image.row(1);
        assert_eq!(row[..6], [1.0; 6]);
        assert_eq!(row[10..], [3.0; 6]);
        // Rising from 1 towards 3 across the overlap, strictly.
        for x in 6..10 {
            assert!(row[x] > row[x - 1] && row[x] < 3.0, "{row:?}");
        }
        // Symmetric: the middle of the overlap is the mean.
        assert!((row[7] + row[8] - 4.0).abs() < 1e-5, "{row:?}");
    }

    #[test]
    fn uncovered_pixels_take_the_fill_value() {
        let layout = TileLayout::new(
            vec![geometry(4, 4, 0.0, 0.0), geometry(4, 4, 6.0, 6.0)],
            1.0,
        )
        .unwrap();
        let tiles = vec![
            Image::filled(4, 4, 1.0).unwrap(),
            Image::filled(4, 4, 1.0).unwrap(),
        ];
        let m = assemble_in_memory(
            &layout,
            &layout.nominal_placement(),
            &InMemoryTiles::new(tiles),
            -7.0,
        )
        .unwrap();
        assert_eq!(m.image.size(), (10, 10));
        assert_eq!(m.image.get(9, 0), -7.0);
        assert!(!m.covered[9]);
        assert_eq!(m.image.get(9, 9), 1.0);
    }

    #[test]
    fn fractional_positions_interpolate() {
        // A ramp v = x placed at x = 0.5 reads x - 0.5 at mosaic pixel x.
        let ramp = Image::new(8, 2, (0..16).map(|i| (i % 8) as f32).collect()).unwrap();
        let layout = TileLayout::new(vec![geometry(8, 2, 0.0, 0.0)], 1.0).unwrap();
        let placement = Placement::new(vec![[0.5, 0.0]]).unwrap();
        let m =
            assemble_in_memory(&layout, &placement, &InMemoryTiles::new(vec![ramp]), 0.0).unwrap();
        for x in 1..8 {
            assert!((m.image.get(x, 0) - (x as f32 - 0.5)).abs() < 1e-6);
        }
        assert!(!m.covered[0]);
    }

    #[test]
    fn every_tile_is_read_once() {
        let reads = Cell::new(0);
        let src = TileFn(|_| {
            reads.set(reads.get() + 1);
            Ok(Image::filled(20, 20, 1.0).unwrap())
        });
        // 4 x 4 tiles of 20 px, step 15: bands of 8 rows cut every tile.
        let tiles = (0..16)
            .map(|i| geometry(20, 20, (i % 4) as f64 * 15.0, (i / 4) as f64 * 15.0))
            .collect();
        let layout = TileLayout::new(tiles, 1.0).unwrap();
        let g = MosaicGeometry::new(&layout, &layout.nominal_placement()).unwrap();
        let mut a = BandAssembler::new(&g, &layout, &src, 8, 0.0);
        let mut bands = 0;
        while let Some(b) = a.next_band().unwrap() {
            assert!(b.covered.iter().all(|&c| c));
            bands += 1;
        }
        assert_eq!(bands, 65usize.div_ceil(8));
        assert_eq!(reads.get(), 16);
        assert!(a.peak_tiles_held() <= 8, "held {}", a.peak_tiles_held());
    }
}
