//! The mosaics of a finished scan (issue 18, point 8): every tile's slice
//! *i* (Eq. 17's radiance at the scan's depth *i*) stitched into one
//! pyramidal OME-TIFF and a PNG preview, plus the thickness map when asked.
//!
//! Tiles are placed by the stage positions read back when each was
//! captured, refined once by phase correlation of the overlaps of the
//! shallowest slice (the one with the most texture) and a global
//! least-squares fit (`lamina-mosaic`, ASHLAR's approach), and that one
//! placement is used for every slice, so all slices of a tile share their
//! geometry. Tiles are read from their capture directories one at a time
//! (`results/slice_<i>.tiff`), never all at once.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use lamina_mosaic::{
    Image, MosaicOutputs, RegistrationParams, TileFn, TileGeometry, TileLayout, WriteOptions,
};
use serde::Serialize;

/// One tile of a finished scan.
#[derive(Debug, Clone)]
pub struct TileResults {
    /// Its capture directory (with `results/`).
    pub capture_dir: PathBuf,
    /// Where the stage said it was, mm.
    pub measured_mm: [f64; 2],
}

/// One mosaic written.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct MosaicFile {
    /// Its index in the scan's list (`GET …/mosaics/{index}.ome.tiff`).
    pub index: usize,
    /// `slice_<i>` or `thickness`.
    pub name: String,
    /// The optical depth of a slice.
    pub depth_t: Option<f64>,
    /// The OME-TIFF, relative to the scan's directory.
    pub ome_tiff: String,
    /// The PNG preview, relative to the scan's directory.
    pub png: String,
    /// Full-resolution size, px.
    pub size_px: [u32; 2],
    /// Stage position of its pixel (0, 0), mm.
    pub origin_mm: [f64; 2],
    /// Pyramid levels (full resolution first).
    pub levels: usize,
    /// Share of the mosaic's pixels some tile covers.
    pub covered_fraction: f64,
}

/// What stitching a scan produced.
#[derive(Debug, Clone, Serialize)]
pub struct Stitched {
    /// The mosaics, slices shallow to deep, then the thickness map.
    pub mosaics: Vec<MosaicFile>,
    /// The registration report (per overlap: shift found against the
    /// stage's, correlation, accepted), relative to the scan's directory.
    pub report: String,
    /// Overlaps accepted, and found.
    pub overlaps_accepted: usize,
    /// Overlaps between neighbours.
    pub overlaps: usize,
    /// Largest residual of the fit, px (none without an accepted overlap).
    pub max_residual_px: Option<f64>,
}

/// The file of slice `i` (or the thickness map) of a tile.
fn result_file(tile: &TileResults, name: &str) -> PathBuf {
    tile.capture_dir
        .join("results")
        .join(format!("{name}.tiff"))
}

fn tile_source<'a>(
    tiles: &'a [TileResults],
    name: &'a str,
    size: [u32; 2],
) -> TileFn<impl Fn(usize) -> std::result::Result<Image, lamina_mosaic::TileSourceError> + 'a> {
    TileFn(move |index: usize| {
        let tile = tiles.get(index).ok_or_else(|| format!("no tile {index}"))?;
        let path = result_file(tile, name);
        let plane = lamina_capture::read_plane(&path).map_err(|e| e.to_string())?;
        if [plane.width, plane.height] != [size[0] as usize, size[1] as usize] {
            return Err(format!(
                "{} is {}x{}, the scan's tiles are {}x{}",
                path.display(),
                plane.width,
                plane.height,
                size[0],
                size[1]
            )
            .into());
        }
        Ok(Image::new(size[0], size[1], plane.data)?)
    })
}

/// Stitches `depths.len()` slices (and the thickness map if `thickness`) of
/// `tiles`, each `size` px at `mm_per_px`, into `dir/mosaics/` as
/// pyramidal OME-TIFFs tiled `tile_px`; `name` names the images (the scan's
/// id).
#[allow(clippy::too_many_arguments)]
pub fn stitch(
    tiles: &[TileResults],
    size: [u32; 2],
    mm_per_px: f64,
    depths: &[f64],
    thickness: bool,
    tile_px: u32,
    dir: &Path,
    name: &str,
) -> Result<Stitched> {
    let out = dir.join("mosaics");
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let layout = TileLayout::new(
        tiles
            .iter()
            .map(|t| TileGeometry {
                width: size[0],
                height: size[1],
                stage_x_mm: t.measured_mm[0],
                stage_y_mm: t.measured_mm[1],
            })
            .collect(),
        mm_per_px,
    )
    .map_err(|e| anyhow::anyhow!("{e} ({})", e.code()))?;
    let registration = lamina_mosaic::register(
        &layout,
        &tile_source(tiles, "slice_0", size),
        &RegistrationParams::default(),
    )
    .map_err(|e| anyhow::anyhow!("registering the tiles: {e} ({})", e.code()))?;
    let report_path = out.join("registration.json");
    registration
        .report
        .write_json(&report_path)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut names: Vec<(String, Option<f64>)> = depths
        .iter()
        .enumerate()
        .map(|(i, d)| (format!("slice_{i}"), Some(*d)))
        .collect();
    if thickness {
        names.push(("thickness".into(), None));
    }
    let mut mosaics = Vec::new();
    for (index, (file, depth)) in names.iter().enumerate() {
        let outputs = MosaicOutputs {
            ome_tiff: out.join(format!("{file}.ome.tif")),
            preview_png: Some(out.join(format!("{file}.png"))),
        };
        let options = WriteOptions {
            name: format!("{name} {file}"),
            description: Some(match depth {
                Some(d) => format!("lamina scan {name}: radiance slice at optical depth {d}"),
                None => format!("lamina scan {name}: relative thickness"),
            }),
            channel_name: Some(match depth {
                Some(d) => format!("T={d}"),
                None => "thickness".into(),
            }),
            tile_size: tile_px,
            ..WriteOptions::default()
        };
        let summary = lamina_mosaic::write_mosaic(
            &layout,
            &registration.placement,
            &tile_source(tiles, file, size),
            &outputs,
            &options,
        )
        .map_err(|e| anyhow::anyhow!("writing the {file} mosaic: {e} ({})", e.code()))?;
        mosaics.push(MosaicFile {
            index,
            name: file.clone(),
            depth_t: *depth,
            ome_tiff: format!("mosaics/{file}.ome.tif"),
            png: format!("mosaics/{file}.png"),
            size_px: [summary.width, summary.height],
            origin_mm: summary.origin_mm,
            levels: summary.levels.len(),
            covered_fraction: summary.covered_fraction,
        });
    }
    let report = &registration.report;
    Ok(Stitched {
        mosaics,
        report: "mosaics/registration.json".into(),
        overlaps_accepted: report.accepted,
        overlaps: report.overlaps.len(),
        max_residual_px: report.max_residual_px,
    })
}
