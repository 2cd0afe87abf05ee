//! Where tiles are: [`TileLayout`] (each tile's size and stage position in
//! mm, and the pixel size), [`Placement`] (each tile's position in pixels,
//! nominal or registered) and [`MosaicGeometry`] (the mosaic's pixel grid
//! that a placement spans).
//!
//! # Frames
//!
//! The *stage pixel frame* is the stage frame scaled by the pixel size:
//! a tile at stage `(x_mm, y_mm)` has its pixel `(0, 0)` at
//! `(x_mm / pixel_size_mm, y_mm / pixel_size_mm)`. Image `x` runs along stage
//! `x` and image `y` (rows, downwards) along stage `y`; a rig whose axes are
//! mirrored or swapped relative to the camera converts its positions before
//! building the layout. The *mosaic frame* is the stage pixel frame shifted by
//! [`MosaicGeometry::origin_px`], so that the mosaic's pixel `(0, 0)` is the
//! top-left corner of the union of all tiles.

use serde::{Deserialize, Serialize};

use crate::error::{MosaicError, Result};

/// The largest mosaic side this crate writes, in pixels.
///
/// 2^24 px (16.7 M): at 5 µm per pixel that is 84 m, well past any
/// painting, and it keeps every per-row index of the streaming assembly
/// far from `u32` overflow.
pub const MAX_MOSAIC_SIDE: u32 = 1 << 24;

/// One tile of a scan: its size in pixels and where the stage put it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TileGeometry {
    /// Width of the tile image in pixels.
    pub width: u32,
    /// Height of the tile image in pixels.
    pub height: u32,
    /// Stage x of the tile's pixel (0, 0), in mm (as read back from the stage).
    pub stage_x_mm: f64,
    /// Stage y of the tile's pixel (0, 0), in mm.
    pub stage_y_mm: f64,
}

/// The tiles of one scan and the pixel size that maps pixels to mm.
#[derive(Debug, Clone, PartialEq)]
pub struct TileLayout {
    tiles: Vec<TileGeometry>,
    pixel_size_mm: f64,
}

impl TileLayout {
    /// A layout; fails if there are no tiles, a tile has no pixels, a
    /// position is not finite or the pixel size is not a positive number.
    pub fn new(tiles: Vec<TileGeometry>, pixel_size_mm: f64) -> Result<Self> {
        if tiles.is_empty() {
            return Err(MosaicError::layout("no tiles"));
        }
        if !(pixel_size_mm > 0.0) || !pixel_size_mm.is_finite() {
            return Err(MosaicError::layout(format!(
                "pixel size {pixel_size_mm} mm is not a positive number"
            )));
        }
        for (i, t) in tiles.iter().enumerate() {
            if t.width == 0 || t.height == 0 {
                return Err(MosaicError::layout(format!(
                    "tile {i} is {}x{}",
                    t.width, t.height
                )));
            }
            if !t.stage_x_mm.is_finite() || !t.stage_y_mm.is_finite() {
                return Err(MosaicError::layout(format!(
                    "tile {i} has a non-finite stage position ({}, {})",
                    t.stage_x_mm, t.stage_y_mm
                )));
            }
        }
        Ok(Self {
            tiles,
            pixel_size_mm,
        })
    }

    /// The tiles, in the order a [`TileSource`](crate::TileSource) indexes them.
    pub fn tiles(&self) -> &[TileGeometry] {
        &self.tiles
    }

    /// Number of tiles (never zero).
    pub fn len(&self) -> usize {
        self.tiles.len()
    }

    /// Always false: a layout has at least one tile.
    pub fn is_empty(&self) -> bool {
        self.tiles.is_empty()
    }

    /// Edge length of one pixel, in mm (square pixels).
    pub fn pixel_size_mm(&self) -> f64 {
        self.pixel_size_mm
    }

    /// Where the stage says each tile is, in the stage pixel frame.
    pub fn nominal_placement(&self) -> Placement {
        Placement {
            positions_px: self
                .tiles
                .iter()
                .map(|t| {
                    [
                        t.stage_x_mm / self.pixel_size_mm,
                        t.stage_y_mm / self.pixel_size_mm,
                    ]
                })
                .collect(),
        }
    }
}

/// Each tile's pixel (0, 0), in the stage pixel frame (`[x, y]`, pixels):
/// from the stage ([`TileLayout::nominal_placement`]) or from
/// [`register`](crate::register()).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Placement {
    positions_px: Vec<[f64; 2]>,
}

impl Placement {
    /// A placement from explicit positions, one per tile of the layout it is
    /// used with; fails on a non-finite position.
    pub fn new(positions_px: Vec<[f64; 2]>) -> Result<Self> {
        if let Some(i) = positions_px
            .iter()
            .position(|p| !p[0].is_finite() || !p[1].is_finite())
        {
            return Err(MosaicError::layout(format!(
                "placement of tile {i} is not finite"
            )));
        }
        Ok(Self { positions_px })
    }

    /// The positions, `[x, y]` in pixels, one per tile.
    pub fn positions_px(&self) -> &[[f64; 2]] {
        &self.positions_px
    }
}

/// The pixel grid of a mosaic: its size, where it sits in the stage pixel
/// frame, and where each tile lands on it.
#[derive(Debug, Clone, PartialEq)]
pub struct MosaicGeometry {
    /// Mosaic width in pixels.
    pub width: u32,
    /// Mosaic height in pixels.
    pub height: u32,
    /// Stage pixel frame coordinates of the mosaic's pixel (0, 0) (integers).
    pub origin_px: [f64; 2],
    /// Each tile's pixel (0, 0) in the mosaic frame (fractional in general).
    pub tile_origins: Vec<[f64; 2]>,
    /// Each tile's `(width, height)`.
    pub tile_sizes: Vec<(u32, u32)>,
}

/// Sub-pixel slack: a position within this of an integer is that integer
/// (so a registered 99.9999999 lands exactly on pixel 100).
pub(crate) const COVER_EPS: f64 = 1e-6;

/// How `len` samples starting at the fractional position `origin` map onto
/// integer pixels along one axis: pixels `first..=last` can be interpolated,
/// pixel `first + i` sits at sample `i + frac` (`frac` in `[0, 1)`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AxisSpan {
    pub first: i64,
    pub last: i64,
    pub frac: f64,
}

pub(crate) fn axis_span(origin: f64, len: u32) -> AxisSpan {
    let nearest = origin.round();
    if (origin - nearest).abs() < COVER_EPS {
        AxisSpan {
            first: nearest as i64,
            last: nearest as i64 + i64::from(len) - 1,
            frac: 0.0,
        }
    } else {
        let first = origin.ceil();
        AxisSpan {
            first: first as i64,
            last: first as i64 + i64::from(len) - 2,
            frac: first - origin,
        }
    }
}

impl MosaicGeometry {
    /// The smallest integer-aligned grid that holds every tile of `layout`
    /// at `placement`. A tile at a fractional position covers the mosaic
    /// pixels at which it can be interpolated (`x` in `[p, p + width - 1]`).
    pub fn new(layout: &TileLayout, placement: &Placement) -> Result<Self> {
        let positions = placement.positions_px();
        if positions.len() != layout.len() {
            return Err(MosaicError::layout(format!(
                "placement has {} positions for {} tiles",
                positions.len(),
                layout.len()
            )));
        }
        let min_x = positions.iter().map(|p| p[0]).fold(f64::INFINITY, f64::min);
        let min_y = positions.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min);
        let origin = [(min_x + COVER_EPS).floor(), (min_y + COVER_EPS).floor()];
        let mut end_x = 0i64;
        let mut end_y = 0i64;
        let mut tile_origins = Vec::with_capacity(positions.len());
        let mut tile_sizes = Vec::with_capacity(positions.len());
        for (p, t) in positions.iter().zip(layout.tiles()) {
            let o = [p[0] - origin[0], p[1] - origin[1]];
            end_x = end_x.max(axis_span(o[0], t.width).last + 1);
            end_y = end_y.max(axis_span(o[1], t.height).last + 1);
            tile_origins.push(o);
            tile_sizes.push((t.width, t.height));
        }
        let limit = i64::from(MAX_MOSAIC_SIDE);
        if end_x > limit || end_y > limit {
            return Err(MosaicError::TooLarge {
                width: end_x as u64,
                height: end_y as u64,
                reason: format!("each side must be at most {MAX_MOSAIC_SIDE} px"),
            });
        }
        Ok(Self {
            width: end_x.max(1) as u32,
            height: end_y.max(1) as u32,
            origin_px: origin,
            tile_origins,
            tile_sizes,
        })
    }

    /// Stage position (mm) of the mosaic's pixel (0, 0).
    pub fn origin_mm(&self, pixel_size_mm: f64) -> [f64; 2] {
        [
            self.origin_px[0] * pixel_size_mm,
            self.origin_px[1] * pixel_size_mm,
        ]
    }

    /// How tile `index` maps onto the mosaic's columns.
    pub(crate) fn columns(&self, index: usize) -> AxisSpan {
        axis_span(self.tile_origins[index][0], self.tile_sizes[index].0)
    }

    /// How tile `index` maps onto the mosaic's rows.
    pub(crate) fn rows(&self, index: usize) -> AxisSpan {
        axis_span(self.tile_origins[index][1], self.tile_sizes[index].1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tile(x: f64, y: f64) -> TileGeometry {
        TileGeometry {
            width: 100,
            height: 50,
            stage_x_mm: x,
            stage_y_mm: y,
        }
    }

    #[test]
    fn rejects_bad_layouts() {
        assert_eq!(
            TileLayout::new(vec![], 0.01).unwrap_err().code(),
            "mosaic_invalid_layout"
        );
        assert!(TileLayout::new(vec![tile(0.0, 0.0)], 0.0).is_err());
        assert!(TileLayout::new(vec![tile(0.0, 0.0)], f64::NAN).is_err());
        assert!(TileLayout::new(vec![tile(f64::INFINITY, 0.0)], 0.01).is_err());
        let mut t = tile(0.0, 0.0);
        t.width = 0;
        assert!(TileLayout::new(vec![t], 0.01).is_err());
    }

    #[test]
    fn nominal_placement_divides_by_the_pixel_size() {
        let layout = TileLayout::new(vec![tile(1.0, 2.0), tile(1.5, 2.0)], 0.01).unwrap();
        let p = layout.nominal_placement();
        assert!((p.positions_px()[0][0] - 100.0).abs() < 1e-9);
        assert!((p.positions_px()[0][1] - 200.0).abs() < 1e-9);
        assert!((p.positions_px()[1][0] - 150.0).abs() < 1e-9);
    }

    #[test]
    fn geometry_spans_all_tiles() {
        let layout = TileLayout::new(vec![tile(1.0, 2.0), tile(1.8, 2.3)], 0.01).unwrap();
        let g = MosaicGeometry::new(&layout, &layout.nominal_placement()).unwrap();
        assert_eq!(g.origin_px, [100.0, 200.0]);
        // Second tile at (80, 30) + 100x50: columns 0..=179, rows 0..=79.
        assert_eq!((g.width, g.height), (180, 80));
        assert_eq!((g.columns(1).first, g.columns(1).last), (80, 179));
        assert_eq!((g.rows(1).first, g.rows(1).last), (30, 79));
        assert!((g.origin_mm(0.01)[0] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn fractional_positions_cover_the_interpolable_pixels() {
        let layout = TileLayout::new(vec![tile(0.0, 0.0)], 1.0).unwrap();
        let placement = Placement::new(vec![[0.25, 0.0]]).unwrap();
        let g = MosaicGeometry::new(&layout, &placement).unwrap();
        // x in [0.25, 99.25]: pixels 1..=99, the grid starts at 0.
        let c = g.columns(0);
        assert_eq!((c.first, c.last), (1, 99));
        assert!((c.frac - 0.75).abs() < 1e-12);
        assert_eq!(g.width, 100);
    }

    #[test]
    fn placement_length_must_match() {
        let layout = TileLayout::new(vec![tile(0.0, 0.0)], 1.0).unwrap();
        let p = Placement::new(vec![[0.0, 0.0], [1.0, 1.0]]).unwrap();
        assert!(MosaicGeometry::new(&layout, &p).is_err());
        assert!(Placement::new(vec![[f64::NAN, 0.0]]).is_err());
    }
}
