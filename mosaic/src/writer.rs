//! [`write_mosaic`]: one mosaic plane from tiles and a placement, streamed
//! into a pyramidal OME-TIFF and an 8-bit PNG preview; and [`stitch`],
//! registration plus mosaic plus report in one call.
//!
//! The pipeline, per band of `tile_size` rows: the [`BandAssembler`] blends
//! the band from the tiles that touch it, the [`PyramidReducer`] hands it to
//! the TIFF writer and folds it into every reduced level (handing those on as
//! they complete), and the preview keeps the one small level it will show.
//! Peak memory is about three full-width bands plus the tiles of two scan
//! rows plus the preview level, whatever the mosaic's size.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::assemble::{AssembledMosaic, Band, BandAssembler};
use crate::error::{MosaicError, Result};
use crate::image::Image;
use crate::layout::{MosaicGeometry, Placement, TileLayout};
use crate::ome_tiff::{Deflate, OmeXmlFields, ome_xml, write_pyramidal_ome_tiff};
use crate::preview::{percentile_range, stretch_to_u8, write_png};
use crate::pyramid::{PyramidReducer, downsample_2x2, level_sizes};
use crate::register::{Registration, RegistrationParams, register};
use crate::source::TileSource;

/// How a mosaic is written.
#[derive(Debug, Clone, PartialEq)]
pub struct WriteOptions {
    /// The OME `Image` name (e.g. the scan id and slice).
    pub name: String,
    /// An OME `Description` (free text), if any.
    pub description: Option<String>,
    /// The OME `Channel` name (e.g. the slice's depth), if any.
    pub channel_name: Option<String>,
    /// Value of pixels no tile covers. Default 0.
    pub fill_value: f32,
    /// TIFF tile edge in pixels, a multiple of 16 (TIFF requires it), at
    /// least 16. Default 512.
    pub tile_size: u32,
    /// Deflate effort. Default [`Deflate::Fast`].
    pub deflate: Deflate,
    /// The preview is the first pyramid level whose longer side is at most
    /// this many pixels (further halved in memory if none is). Default 1024.
    pub preview_max_side: u32,
    /// Percentiles (0-100) of the covered samples mapped to black and
    /// white in the preview. Default `[0.5, 99.5]`.
    pub preview_percentiles: [f64; 2],
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self {
            name: "lamina mosaic".into(),
            description: None,
            channel_name: None,
            fill_value: 0.0,
            tile_size: 512,
            deflate: Deflate::default(),
            preview_max_side: 1024,
            preview_percentiles: [0.5, 99.5],
        }
    }
}

impl WriteOptions {
    fn validate(&self) -> Result<()> {
        if self.tile_size < 16 || !self.tile_size.is_multiple_of(16) || self.tile_size > 8192 {
            return Err(MosaicError::parameter(
                "tile_size",
                format!("{} is not a multiple of 16 in 16..=8192", self.tile_size),
            ));
        }
        if self.preview_max_side == 0 {
            return Err(MosaicError::parameter("preview_max_side", "must be > 0"));
        }
        let [lo, hi] = self.preview_percentiles;
        if !(0.0 <= lo && lo < hi && hi <= 100.0) {
            return Err(MosaicError::parameter(
                "preview_percentiles",
                format!("[{lo}, {hi}] must satisfy 0 <= low < high <= 100"),
            ));
        }
        Ok(())
    }
}

/// Where a mosaic goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MosaicOutputs {
    /// The pyramidal OME-TIFF (by convention `*.ome.tif`).
    pub ome_tiff: PathBuf,
    /// The 8-bit PNG preview, if wanted.
    pub preview_png: Option<PathBuf>,
}

/// The preview that was written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreviewSummary {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Full-resolution pixels per preview pixel, per side.
    pub downsampling: u32,
    /// The sample values mapped to 0 and 255 (`None` if nothing is covered).
    pub range: Option<[f32; 2]>,
}

/// What [`write_mosaic`] wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MosaicSummary {
    /// Full-resolution width in pixels.
    pub width: u32,
    /// Full-resolution height in pixels.
    pub height: u32,
    /// `(width, height)` of every pyramid level, full resolution first.
    pub levels: Vec<(u32, u32)>,
    /// TIFF tile edge, pixels.
    pub tile_size: u32,
    /// Pixel size, mm.
    pub pixel_size_mm: f64,
    /// Stage position (mm) of the mosaic's pixel (0, 0).
    pub origin_mm: [f64; 2],
    /// Fraction of full-resolution pixels covered by a tile.
    pub covered_fraction: f64,
    /// Tiles read from the source (each tile once).
    pub tiles_read: usize,
    /// The most tiles held in memory at once.
    pub peak_tiles_held: usize,
    /// Size of the OME-TIFF in bytes.
    pub file_bytes: u64,
    /// The preview, if one was written.
    pub preview: Option<PreviewSummary>,
}

/// Assemble one mosaic plane of the tiles of `layout` (pixels from
/// `source`) at `placement` and write it as a pyramidal OME-TIFF, then the
/// PNG preview if asked. Each file is written atomically: a failure while
/// writing one (an unreadable tile, a full disk) leaves nothing at its
/// destination, or the previous file untouched, and no temporary file; the
/// preview is written only once the OME-TIFF is in place. Every tile is
/// read exactly once.
pub fn write_mosaic(
    layout: &TileLayout,
    placement: &Placement,
    source: &dyn TileSource,
    outputs: &MosaicOutputs,
    options: &WriteOptions,
) -> Result<MosaicSummary> {
    options.validate()?;
    let geometry = MosaicGeometry::new(layout, placement)?;
    let tile = options.tile_size;
    let sizes = level_sizes(geometry.width, geometry.height, tile);
    let preview_level = sizes
        .iter()
        .position(|&(w, h)| w.max(h) <= options.preview_max_side)
        .unwrap_or(sizes.len() - 1);
    let origin_mm = geometry.origin_mm(layout.pixel_size_mm());
    let xml = ome_xml(&OmeXmlFields {
        name: &options.name,
        description: options.description.as_deref(),
        channel_name: options.channel_name.as_deref(),
        width: geometry.width,
        height: geometry.height,
        pixel_size_mm: layout.pixel_size_mm(),
        origin_mm,
    });
    let fill = options.fill_value;
    let mut assembler = BandAssembler::new(&geometry, layout, source, tile, fill);
    let mut reducer = PyramidReducer::new(sizes.clone(), tile, fill);
    let want_preview = outputs.preview_png.is_some();
    let mut preview_values = Vec::new();
    let mut preview_covered = Vec::new();
    let mut covered_pixels = 0u64;
    let file_bytes = write_pyramidal_ome_tiff(
        &outputs.ome_tiff,
        &sizes,
        tile,
        &xml,
        layout.pixel_size_mm(),
        options.deflate,
        |write_band| {
            let mut sink = |level: usize, band: &Band| {
                if want_preview && level == preview_level {
                    preview_values.extend_from_slice(&band.values);
                    preview_covered.extend_from_slice(&band.covered);
                }
                write_band(level, band)
            };
            while let Some(band) = assembler.next_band()? {
                covered_pixels += band.covered.iter().filter(|&&c| c).count() as u64;
                reducer.push(0, band, &mut sink)?;
            }
            reducer.finish()
        },
    )?;

    let preview = match &outputs.preview_png {
        None => None,
        Some(path) => {
            let (w, h) = sizes[preview_level];
            let mut level = AssembledMosaic {
                image: Image::new(w, h, preview_values)?,
                covered: preview_covered,
                origin_px: geometry.origin_px,
            };
            let mut downsampling = 1u32 << preview_level;
            while level.image.width().max(level.image.height()) > options.preview_max_side
                && level.image.width().max(level.image.height()) > 1
            {
                level = downsample_2x2(&level, fill);
                downsampling *= 2;
            }
            let range = percentile_range(
                level.image.pixels(),
                &level.covered,
                options.preview_percentiles,
            );
            let gray = stretch_to_u8(
                level.image.pixels(),
                &level.covered,
                range.unwrap_or([0.0, 0.0]),
            );
            write_png(path, level.image.width(), level.image.height(), gray)?;
            Some(PreviewSummary {
                width: level.image.width(),
                height: level.image.height(),
                downsampling,
                range,
            })
        }
    };
    Ok(MosaicSummary {
        width: geometry.width,
        height: geometry.height,
        levels: sizes,
        tile_size: tile,
        pixel_size_mm: layout.pixel_size_mm(),
        origin_mm,
        covered_fraction: covered_pixels as f64
            / (f64::from(geometry.width) * f64::from(geometry.height)),
        tiles_read: assembler.reads(),
        peak_tiles_held: assembler.peak_tiles_held(),
        file_bytes,
        preview,
    })
}

/// Where [`stitch`] writes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StitchOutputs {
    /// The mosaic and its preview.
    pub mosaic: MosaicOutputs,
    /// The registration report (JSON), if wanted.
    pub report_json: Option<PathBuf>,
}

/// What [`stitch`] produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Stitched {
    /// The registration (placement and report).
    pub registration: Registration,
    /// The mosaic written.
    pub mosaic: MosaicSummary,
}

/// Register the tiles of `layout`, write the mosaic of the same tiles and
/// the registration report. For a scan of several depth slices, call
/// [`register`] once on one slice (or the direct component) and
/// [`write_mosaic`] for each slice with the same placement instead.
pub fn stitch(
    layout: &TileLayout,
    source: &dyn TileSource,
    params: &RegistrationParams,
    outputs: &StitchOutputs,
    options: &WriteOptions,
) -> Result<Stitched> {
    let registration = register(layout, source, params)?;
    let mosaic = write_mosaic(
        layout,
        &registration.placement,
        source,
        &outputs.mosaic,
        options,
    )?;
    if let Some(path) = &outputs.report_json {
        registration.report.write_json(path)?;
    }
    Ok(Stitched {
        registration,
        mosaic,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_are_checked() {
        for bad in [
            WriteOptions {
                tile_size: 100,
                ..Default::default()
            },
            WriteOptions {
                tile_size: 0,
                ..Default::default()
            },
            WriteOptions {
                preview_max_side: 0,
                ..Default::default()
            },
            WriteOptions {
                preview_percentiles: [50.0, 10.0],
                ..Default::default()
            },
        ] {
            assert_eq!(
                bad.validate().unwrap_err().code(),
                "mosaic_invalid_parameter"
            );
        }
        WriteOptions::default().validate().unwrap();
    }
}
