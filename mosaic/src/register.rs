//! Registration: from the stage's nominal positions to measured ones.
//!
//! 1. Every pair of tiles whose nominal rectangles overlap is listed
//!    (corner-only contacts too, marked [`OverlapStatus::TooSmall`] when
//!    below [`RegistrationParams::min_overlap_px`] or
//!    [`RegistrationParams::min_overlap_fraction`]).
//! 2. For each usable pair the two tiles are cropped to their nominal
//!    overlap and phase-correlated (module `phase`): the residual shift
//!    between what the stage says and what the pixels say. A shift is
//!    rejected if either crop is featureless, if it is longer than
//!    [`RegistrationParams::max_shift_mm`] (the stage cannot be that far
//!    off), or if the overlap's zero-mean normalised cross-correlation after
//!    the shift is below [`RegistrationParams::min_correlation`].
//! 3. The accepted offsets go into the global least-squares fit
//!    (module `fit`) with one tile anchored at its stage position.
//!
//! The result is a [`Placement`] for assembly and a [`RegistrationReport`]
//! that says, per overlap, what the stage implied, what was found, how well
//! it correlated, whether it was used and how far the final placement is
//! from it. Register once, on the most textured image of a tile (e.g. the
//! direct component or the shallowest slice), and assemble every depth
//! slice with the same placement: slices of one tile share its geometry.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::atomic::write_bytes_atomically;
use crate::error::{MosaicError, Result};
use crate::fit::{Edge, StageModel, TilePlacedBy, fit_positions, residual};
use crate::image::Image;
use crate::layout::{Placement, TileLayout};
use crate::phase::PhaseCorrelator;
use crate::source::{TileCache, TileSource};

/// The report's `format` value.
pub const REPORT_FORMAT: &str = "lamina.mosaic-registration/1";

/// What registration accepts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistrationParams {
    /// Largest believable difference between the stage-implied and the
    /// true offset of two neighbours, in mm (ASHLAR's `max_shift`). A
    /// larger shift is taken for a false match. Default 0.2 mm.
    pub max_shift_mm: f64,
    /// Smallest zero-mean normalised cross-correlation of the overlap after
    /// the shift for it to count, in [-1, 1]. Default 0.3.
    pub min_correlation: f64,
    /// Overlaps narrower than this many pixels (in x or y) are not
    /// registered. Default 16.
    pub min_overlap_px: u32,
    /// Overlaps smaller than this fraction of the smaller tile's area are not
    /// registered (keeps corner contacts of a grid out). Default 0.05.
    pub min_overlap_fraction: f64,
    /// An accepted overlap whose offset disagrees with the fitted positions
    /// by more than this many pixels is dropped and the fit repeated.
    /// Default 1.5 px.
    pub max_residual_px: f64,
    /// The tile kept at its stage position; `None` picks the most central
    /// tile of the largest connected group.
    pub anchor: Option<usize>,
}

impl Default for RegistrationParams {
    fn default() -> Self {
        Self {
            max_shift_mm: 0.2,
            min_correlation: 0.3,
            min_overlap_px: 16,
            min_overlap_fraction: 0.05,
            max_residual_px: 1.5,
            anchor: None,
        }
    }
}

impl RegistrationParams {
    fn validate(&self, layout: &TileLayout) -> Result<()> {
        if !(self.max_shift_mm >= 0.0) || !self.max_shift_mm.is_finite() {
            return Err(MosaicError::parameter(
                "max_shift_mm",
                "must be a finite number >= 0",
            ));
        }
        if !(-1.0..=1.0).contains(&self.min_correlation) {
            return Err(MosaicError::parameter(
                "min_correlation",
                "must be in [-1, 1]",
            ));
        }
        if !(0.0..=1.0).contains(&self.min_overlap_fraction) {
            return Err(MosaicError::parameter(
                "min_overlap_fraction",
                "must be in [0, 1]",
            ));
        }
        if !(self.max_residual_px > 0.0) {
            return Err(MosaicError::parameter("max_residual_px", "must be > 0"));
        }
        if let Some(a) = self.anchor
            && a >= layout.len()
        {
            return Err(MosaicError::parameter(
                "anchor",
                format!("tile {a} does not exist: the layout has {}", layout.len()),
            ));
        }
        Ok(())
    }
}

/// What became of one overlap.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OverlapStatus {
    /// Registered and used in the global fit.
    Accepted,
    /// Too narrow or too small to register (e.g. a grid's corner contact).
    TooSmall,
    /// One of the crops has no texture to correlate.
    Featureless,
    /// The shift found is longer than `max_shift_mm`.
    ShiftBeyondLimit,
    /// The overlap correlates less than `min_correlation` after the shift.
    LowCorrelation,
    /// Accepted at first, then dropped: it disagreed with the other
    /// overlaps by more than `max_residual_px`.
    ResidualTooLarge,
}

/// One pair of overlapping tiles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OverlapReport {
    /// The first tile (the smaller index).
    pub tile_a: usize,
    /// The second tile.
    pub tile_b: usize,
    /// `[width, height]` of the nominal overlap, pixels.
    pub overlap_px: [u32; 2],
    /// Position of `tile_b` minus position of `tile_a` from the stage, pixels.
    pub stage_offset_px: [f64; 2],
    /// The residual shift found by phase correlation (true offset minus the
    /// stage's), pixels; `None` if not registered.
    pub shift_px: Option<[f64; 2]>,
    /// Zero-mean normalised cross-correlation of the overlap after the shift.
    pub correlation: Option<f64>,
    /// Height of the phase-correlation peak (1 = identical content).
    pub peak: Option<f64>,
    /// Whether the shift was used, or why not.
    pub status: OverlapStatus,
    /// Position of `tile_b` minus position of `tile_a` after the global fit.
    pub final_offset_px: [f64; 2],
    /// `|final offset - (stage offset + shift)|`, pixels, for every overlap
    /// with a shift: how far the mosaic is from what this overlap measured.
    pub residual_px: Option<f64>,
}

/// Where one tile ended up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TileReport {
    /// The tile's index.
    pub index: usize,
    /// Position from the stage, in the stage pixel frame.
    pub stage_position_px: [f64; 2],
    /// Position after registration, same frame.
    pub final_position_px: [f64; 2],
    /// `final - stage`, pixels.
    pub correction_px: [f64; 2],
    /// How the final position was decided.
    pub placed_by: TilePlacedBy,
    /// Connected group of accepted overlaps (0 = the anchor's).
    pub group: usize,
}

/// Everything registration decided, for the operator and the QC view
/// (ASHLAR users ask for exactly this: ashlar#218).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegistrationReport {
    /// Always [`REPORT_FORMAT`].
    pub format: String,
    /// The layout's pixel size, mm.
    pub pixel_size_mm: f64,
    /// The parameters used.
    pub params: RegistrationParams,
    /// `max_shift_mm` in pixels.
    pub max_shift_px: f64,
    /// The tile kept at its stage position.
    pub anchor: usize,
    /// Every pair of tiles whose nominal rectangles overlap.
    pub overlaps: Vec<OverlapReport>,
    /// Every tile.
    pub tiles: Vec<TileReport>,
    /// The stage-to-fitted map used for tiles without accepted overlaps.
    pub stage_model: StageModel,
    /// Overlaps used in the final fit.
    pub accepted: usize,
    /// Overlaps registered but not used.
    pub rejected: usize,
    /// Root-mean-square residual of the accepted overlaps, pixels.
    pub rms_residual_px: Option<f64>,
    /// Largest residual of an accepted overlap, pixels.
    pub max_residual_px: Option<f64>,
}

impl RegistrationReport {
    /// The report as pretty-printed JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("the report serialises")
    }

    /// Write the report as JSON, atomically.
    pub fn write_json(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_vec_pretty(self).map_err(|source| MosaicError::Report {
            path: path.to_path_buf(),
            source,
        })?;
        write_bytes_atomically(path, &json)
    }
}

/// The outcome of [`register`].
#[derive(Debug, Clone, PartialEq)]
pub struct Registration {
    /// Registered tile positions, ready for assembly.
    pub placement: Placement,
    /// What was found and decided.
    pub report: RegistrationReport,
}

/// A candidate pair, in nominal geometry.
struct Candidate {
    a: usize,
    b: usize,
    overlap: [u32; 2],
    stage_offset: [f64; 2],
    usable: bool,
}

struct Measurement {
    shift: Option<[f64; 2]>,
    correlation: Option<f64>,
    peak: Option<f64>,
    status: OverlapStatus,
}

/// Register the tiles of `layout` (pixels from `source`) and fit their
/// positions; see the module docs for the steps. Reads each tile that has
/// a usable overlap, holding at most the tiles of about two scan rows.
pub fn register(
    layout: &TileLayout,
    source: &dyn TileSource,
    params: &RegistrationParams,
) -> Result<Registration> {
    params.validate(layout)?;
    let nominal = layout.nominal_placement();
    let nominal = nominal.positions_px();
    let max_shift_px = params.max_shift_mm / layout.pixel_size_mm();
    let mut candidates = overlapping_pairs(layout, nominal, params);
    // Scan order: by the upper tile's row, then column, so the cache holds
    // only the tiles of the current and the next row.
    candidates.sort_by(|p, q| {
        let key = |c: &Candidate| {
            let (a, b) = (nominal[c.a], nominal[c.b]);
            (a[1].min(b[1]), a[0].min(b[0]))
        };
        let (kp, kq) = (key(p), key(q));
        kp.0.total_cmp(&kq.0)
            .then(kp.1.total_cmp(&kq.1))
            .then((p.a, p.b).cmp(&(q.a, q.b)))
    });
    let mut uses = vec![0u32; layout.len()];
    for c in candidates.iter().filter(|c| c.usable) {
        uses[c.a] += 1;
        uses[c.b] += 1;
    }
    let mut cache = TileCache::new(source, layout, uses);
    let mut correlator = PhaseCorrelator::new();
    let mut measurements = Vec::with_capacity(candidates.len());
    for c in &candidates {
        if !c.usable {
            measurements.push(Measurement {
                shift: None,
                correlation: None,
                peak: None,
                status: OverlapStatus::TooSmall,
            });
            continue;
        }
        let ta = cache.get(c.a)?;
        let tb = cache.get(c.b)?;
        measurements.push(measure(&mut correlator, &ta, &tb, c, max_shift_px, params));
        cache.release(c.a);
        cache.release(c.b);
    }

    let mut edges = Vec::new();
    let mut edge_of = vec![None; candidates.len()];
    for (i, (c, m)) in candidates.iter().zip(&measurements).enumerate() {
        if m.status == OverlapStatus::Accepted
            && let Some(s) = m.shift
        {
            edge_of[i] = Some(edges.len());
            edges.push(Edge {
                a: c.a,
                b: c.b,
                offset: [c.stage_offset[0] + s[0], c.stage_offset[1] + s[1]],
                weight: m.correlation.unwrap_or(0.0).clamp(0.05, 1.0),
            });
        }
    }
    let fit = fit_positions(nominal, &edges, params.anchor, params.max_residual_px);
    for &d in &fit.dropped {
        let i = edge_of
            .iter()
            .position(|e| *e == Some(d))
            .expect("edge from a candidate");
        measurements[i].status = OverlapStatus::ResidualTooLarge;
    }

    let mut overlaps = Vec::with_capacity(candidates.len());
    let mut accepted_residuals = Vec::new();
    for (c, m) in candidates.iter().zip(&measurements) {
        let (pa, pb) = (fit.positions[c.a], fit.positions[c.b]);
        let final_offset = [pb[0] - pa[0], pb[1] - pa[1]];
        let residual_px = m.shift.map(|s| {
            residual(
                &Edge {
                    a: c.a,
                    b: c.b,
                    offset: [c.stage_offset[0] + s[0], c.stage_offset[1] + s[1]],
                    weight: 1.0,
                },
                &fit.positions,
            )
        });
        if m.status == OverlapStatus::Accepted
            && let Some(r) = residual_px
        {
            accepted_residuals.push(r);
        }
        overlaps.push(OverlapReport {
            tile_a: c.a,
            tile_b: c.b,
            overlap_px: c.overlap,
            stage_offset_px: c.stage_offset,
            shift_px: m.shift,
            correlation: m.correlation,
            peak: m.peak,
            status: m.status,
            final_offset_px: final_offset,
            residual_px,
        });
    }
    overlaps.sort_by_key(|o| (o.tile_a, o.tile_b));
    let tiles = (0..layout.len())
        .map(|i| TileReport {
            index: i,
            stage_position_px: nominal[i],
            final_position_px: fit.positions[i],
            correction_px: [
                fit.positions[i][0] - nominal[i][0],
                fit.positions[i][1] - nominal[i][1],
            ],
            placed_by: fit.placed_by[i],
            group: fit.group[i],
        })
        .collect();
    let accepted = accepted_residuals.len();
    let rejected = overlaps
        .iter()
        .filter(|o| !matches!(o.status, OverlapStatus::Accepted | OverlapStatus::TooSmall))
        .count();
    let rms = (!accepted_residuals.is_empty())
        .then(|| (accepted_residuals.iter().map(|r| r * r).sum::<f64>() / accepted as f64).sqrt());
    let max = accepted_residuals.iter().copied().reduce(f64::max);
    let report = RegistrationReport {
        format: REPORT_FORMAT.into(),
        pixel_size_mm: layout.pixel_size_mm(),
        params: params.clone(),
        max_shift_px,
        anchor: fit.anchor,
        overlaps,
        tiles,
        stage_model: fit.model,
        accepted,
        rejected,
        rms_residual_px: rms,
        max_residual_px: max,
    };
    Ok(Registration {
        placement: Placement::new(fit.positions)?,
        report,
    })
}

/// Every pair whose nominal rectangles overlap, marked usable if the
/// overlap is large enough to register.
fn overlapping_pairs(
    layout: &TileLayout,
    nominal: &[[f64; 2]],
    params: &RegistrationParams,
) -> Vec<Candidate> {
    let tiles = layout.tiles();
    let mut out = Vec::new();
    for a in 0..tiles.len() {
        for b in a + 1..tiles.len() {
            let (ta, tb) = (&tiles[a], &tiles[b]);
            let (pa, pb) = (nominal[a], nominal[b]);
            let ow =
                (pa[0] + f64::from(ta.width)).min(pb[0] + f64::from(tb.width)) - pa[0].max(pb[0]);
            let oh =
                (pa[1] + f64::from(ta.height)).min(pb[1] + f64::from(tb.height)) - pa[1].max(pb[1]);
            if !(ow >= 1.0 && oh >= 1.0) {
                continue;
            }
            let smaller_area = (f64::from(ta.width) * f64::from(ta.height))
                .min(f64::from(tb.width) * f64::from(tb.height));
            let usable = ow >= f64::from(params.min_overlap_px)
                && oh >= f64::from(params.min_overlap_px)
                && ow * oh >= params.min_overlap_fraction * smaller_area;
            out.push(Candidate {
                a,
                b,
                overlap: [ow.floor() as u32, oh.floor() as u32],
                stage_offset: [pb[0] - pa[0], pb[1] - pa[1]],
                usable,
            });
        }
    }
    out
}

/// Phase-correlate one pair in its nominal overlap.
fn measure(
    correlator: &mut PhaseCorrelator,
    a: &Image,
    b: &Image,
    c: &Candidate,
    max_shift_px: f64,
    params: &RegistrationParams,
) -> Measurement {
    let none = |status| Measurement {
        shift: None,
        correlation: None,
        peak: None,
        status,
    };
    // Integer part of the stage offset; the residual shift is measured
    // against it and the fractional part added back.
    let di = [
        c.stage_offset[0].round() as i64,
        c.stage_offset[1].round() as i64,
    ];
    let x0 = di[0].max(0);
    let x1 = (di[0] + i64::from(b.width())).min(i64::from(a.width()));
    let y0 = di[1].max(0);
    let y1 = (di[1] + i64::from(b.height())).min(i64::from(a.height()));
    if x1 - x0 < 4 || y1 - y0 < 4 {
        return none(OverlapStatus::TooSmall);
    }
    let (w, h) = ((x1 - x0) as usize, (y1 - y0) as usize);
    let crop = |img: &Image, ox: i64, oy: i64| -> Vec<f64> {
        let mut out = Vec::with_capacity(w * h);
        for y in 0..h {
            let row = img.row((oy + y as i64) as u32);
            out.extend(
                row[ox as usize..ox as usize + w]
                    .iter()
                    .map(|&v| f64::from(v)),
            );
        }
        out
    };
    let crop_a = crop(a, x0, y0);
    let crop_b = crop(b, x0 - di[0], y0 - di[1]);
    let Some(est) = correlator.estimate(&crop_a, &crop_b, w, h, max_shift_px) else {
        return none(OverlapStatus::Featureless);
    };
    // Relative to the exact stage offset, not its rounding.
    let shift = [
        est.shift[0] + di[0] as f64 - c.stage_offset[0],
        est.shift[1] + di[1] as f64 - c.stage_offset[1],
    ];
    let correlation = zncc_at_shift(&crop_a, &crop_b, w, h, est.shift);
    let status = if shift[0].hypot(shift[1]) > max_shift_px {
        OverlapStatus::ShiftBeyondLimit
    } else if correlation.is_none_or(|r| r < params.min_correlation) {
        OverlapStatus::LowCorrelation
    } else {
        OverlapStatus::Accepted
    };
    Measurement {
        shift: Some(shift),
        correlation,
        peak: Some(est.peak),
        status,
    }
}

/// Zero-mean normalised cross-correlation of `b(u)` against `a(u + shift)`
/// (shift rounded to whole pixels) over the pixels both cover; `None` if
/// fewer than 16 pixels overlap or either side is constant there.
fn zncc_at_shift(a: &[f64], b: &[f64], w: usize, h: usize, shift: [f64; 2]) -> Option<f64> {
    let (sx, sy) = (shift[0].round() as i64, shift[1].round() as i64);
    let (w_i, h_i) = (w as i64, h as i64);
    let (ux0, ux1) = ((-sx).max(0), (w_i - sx).min(w_i));
    let (uy0, uy1) = ((-sy).max(0), (h_i - sy).min(h_i));
    if ux1 - ux0 < 4 || uy1 - uy0 < 4 {
        return None;
    }
    let (mut n, mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for uy in uy0..uy1 {
        for ux in ux0..ux1 {
            let va = a[((uy + sy) * w_i + ux + sx) as usize];
            let vb = b[(uy * w_i + ux) as usize];
            n += 1.0;
            sa += va;
            sb += vb;
            saa += va * va;
            sbb += vb * vb;
            sab += va * vb;
        }
    }
    if n < 16.0 {
        return None;
    }
    let cov = sab / n - (sa / n) * (sb / n);
    let var_a = saa / n - (sa / n).powi(2);
    let var_b = sbb / n - (sb / n).powi(2);
    (var_a > 0.0 && var_b > 0.0).then(|| (cov / (var_a * var_b).sqrt()).clamp(-1.0, 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zncc_of_a_shifted_copy_is_one() {
        let (w, h) = (20, 10);
        let a: Vec<f64> = (0..w * h).map(|i| ((i * 7919) % 97) as f64).collect();
        // b(u) = a(u + (2, 1))
        let mut b = vec![0.0; w * h];
        for y in 0..h - 1 {
            for x in 0..w - 2 {
                b[y * w + x] = a[(y + 1) * w + x + 2];
            }
        }
        let r = zncc_at_shift(&a, &b, w, h, [2.0, 1.0]);
        // The last column and row of b are zeros, outside the compared area.
        assert!((r.unwrap() - 1.0).abs() < 1e-12);
        assert!(zncc_at_shift(&a, &b, w, h, [0.0, 0.0]).unwrap() < 0.5);
    }

    #[test]
    fn params_are_checked() {
        let layout = TileLayout::new(
            vec![crate::TileGeometry {
                width: 8,
                height: 8,
                stage_x_mm: 0.0,
                stage_y_mm: 0.0,
            }],
            1.0,
        )
        .unwrap();
        let bad = [
            RegistrationParams {
                max_shift_mm: -1.0,
                ..Default::default()
            },
            RegistrationParams {
                min_correlation: 2.0,
                ..Default::default()
            },
            RegistrationParams {
                anchor: Some(3),
                ..Default::default()
            },
            RegistrationParams {
                max_residual_px: 0.0,
                ..Default::default()
            },
        ];
        for p in bad {
            assert_eq!(
                p.validate(&layout).unwrap_err().code(),
                "mosaic_invalid_parameter"
            );
        }
    }
}
