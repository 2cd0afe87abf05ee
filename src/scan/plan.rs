//! A scan request (the body of `POST /api/v1/scans`), its validation, and
//! the tile plan it compiles to: a grid of overlapping fields of view over
//! the region, in serpentine order (each row the other way from the last,
//! so the stage never flies back across the painting).
//!
//! Geometry. The painting frame is the stage's, in millimetres, `x` to the
//! right and `y` down as the camera sees it; a tile's position is where the
//! stage puts the top-left corner of the projector's field of view. The
//! field of view is the projector grid times `[scan] mm_per_px`. Along each
//! axis a region of width `W` gets `n = ⌈(W − F) / (F·(1 − overlap))⌉ + 1`
//! tiles of width `F` (one if `W ≤ F`), spread evenly from the region's
//! start to its end, so the overlap is at least the one asked for and the
//! last tile ends exactly at the region's edge.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::sequencer::plan::{CaptureRequest, SolveRequest};

/// The default share of a field of view that neighbouring tiles overlap.
pub const DEFAULT_OVERLAP: f64 = 0.15;
/// The largest overlap accepted: beyond it a scan takes ten times the tiles
/// for nothing.
pub const MAX_OVERLAP: f64 = 0.9;

/// A rectangle of the painting, mm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// `[x0, x1]`: the region spans x0 to x1, two different coordinates in
    /// either order.
    pub x: [f64; 2],
    /// `[y0, y1]`, as `x`.
    pub y: [f64; 2],
}

/// `POST /api/v1/scans`. Unknown fields are refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ScanRequest {
    /// The region to cover, mm in the stage's frame.
    pub region_mm: Region,
    /// Share of a field of view neighbouring tiles overlap, in [0, 0.9]
    /// (default 0.15). Registration needs some: 0.1 or more is advised.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub overlap: Option<f64>,
    /// Free text shown in listings (≤ 200 characters).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
    /// Each tile's capture: the fields of `POST /api/v1/captures` but
    /// `label` and `solve` (the scan has its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capture: Option<CaptureRequest>,
    /// How every tile is solved. Depths absent (or `"auto"`): selected once
    /// on sample tiles, then the same for every tile, so that slice *i* is
    /// one depth across the mosaic.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub solve: Option<SolveRequest>,
    /// Tiles the depths are selected on when not given (default 1: the
    /// first tile), spread evenly over the acquisition order and taken
    /// first; the depths found on at least half of them are the scan's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub select_tiles: Option<u32>,
    /// Also stitch the relative thickness map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thickness: Option<bool>,
}

/// What a scan is planned against: the rig and the `[scan]` settings.
#[derive(Clone, Debug, PartialEq)]
pub struct Geometry {
    /// The projector grid, px (the slices' size).
    pub grid_px: (u32, u32),
    /// mm of painting per projector pixel.
    pub mm_per_px: f64,
    /// The positions the stage reaches, `[[x_min, x_max], [y_min, y_max]]`
    /// mm, when it reports them.
    pub travel_mm: Option<[[f64; 2]; 2]>,
    /// The most tiles a scan may have (`[scan] max_tiles`).
    pub max_tiles: u32,
}

/// One tile of a plan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PlannedTile {
    /// Acquisition order, from 0.
    pub index: u32,
    /// `[column, row]` in the grid.
    pub grid: [u32; 2],
    /// Where the stage goes (the field of view's top-left corner), mm.
    pub planned_mm: [f64; 2],
}

/// A scan compiled against the rig: what is stored before anything moves,
/// and never changed after.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ScanPlan {
    /// The region asked for, mm.
    pub region_mm: Region,
    /// The overlap asked for.
    pub overlap: f64,
    /// Tiles per row and per column.
    pub grid: [u32; 2],
    /// A tile's field of view `[width, height]`, mm.
    pub tile_mm: [f64; 2],
    /// The projector grid a tile is solved on, px.
    pub tile_px: [u32; 2],
    /// Distance between neighbouring tiles `[x, y]`, mm (0 along an axis
    /// with one tile).
    pub step_mm: [f64; 2],
    /// mm per projector pixel.
    pub mm_per_px: f64,
    /// The tiles, in acquisition (serpentine) order.
    pub tiles: Vec<PlannedTile>,
}

impl ScanPlan {
    /// The journal rows of its tiles, as the store takes them before
    /// anything moves.
    pub fn journal(&self) -> Vec<crate::store::NewTile> {
        self.tiles
            .iter()
            .map(|t| crate::store::NewTile {
                index: t.index,
                grid: t.grid,
                planned_mm: t.planned_mm,
            })
            .collect()
    }
}

/// A field of a scan request that is out of range, or a plan the rig
/// cannot carry out.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlanError {
    /// Stable code (`invalid_request`, `scan_outside_travel`,
    /// `scan_too_many_tiles`).
    pub code: &'static str,
    /// What is wrong, with the accepted range.
    pub message: String,
}

fn invalid(message: impl Into<String>) -> PlanError {
    PlanError {
        code: "invalid_request",
        message: message.into(),
    }
}

/// Tiles along one axis, and the step between them: `n` fields of `field`
/// from `start` to `end`, overlapping by at least `overlap`.
fn axis(start: f64, end: f64, field: f64, overlap: f64) -> (u32, f64) {
    let width = end - start;
    if width <= field {
        return (1, 0.0);
    }
    let max_step = field * (1.0 - overlap);
    // A hair of tolerance so that a region of exactly k steps is k + 1
    // tiles, not k + 2.
    // Saturating: a region of astronomical size (or one whose width
    // overflows to infinity) plans u32::MAX tiles along the axis, which the
    // tile limit then refuses, instead of overflowing.
    let steps = ((width - field) / max_step - 1e-9).ceil().max(1.0);
    let n = if steps.is_finite() && steps < f64::from(u32::MAX - 1) {
        steps as u32 + 1
    } else {
        u32::MAX
    };
    (n, (width - field) / f64::from(n - 1))
}

impl ScanRequest {
    /// The overlap asked for, or the default.
    pub fn overlap(&self) -> f64 {
        self.overlap.unwrap_or(DEFAULT_OVERLAP)
    }

    /// Checks the request and compiles its tile plan against `geometry`.
    pub fn plan(&self, geometry: &Geometry) -> Result<ScanPlan, PlanError> {
        // A region is the span between two different coordinates on each
        // axis, in either order (the document says so with `uniqueItems`;
        // "start < end" is not something JSON Schema can state).
        let ordered = |[a, b]: [f64; 2]| [a.min(b), a.max(b)];
        let region = Region {
            x: ordered(self.region_mm.x),
            y: ordered(self.region_mm.y),
        };
        let Region { x, y } = &region;
        for (name, [a, b]) in [("x", x), ("y", y)] {
            if !a.is_finite() || !b.is_finite() {
                return Err(invalid(format!("region_mm.{name}: not a number")));
            }
            if a == b {
                return Err(invalid(format!(
                    "region_mm.{name} = [{a}, {b}]: the region must have a size (two different coordinates)"
                )));
            }
        }
        let overlap = self.overlap();
        if !(0.0..=MAX_OVERLAP).contains(&overlap) {
            return Err(invalid(format!(
                "overlap = {overlap}: must be in [0, {MAX_OVERLAP}] (0.15 by default)"
            )));
        }
        if let Some(label) = &self.label
            && !crate::sequencer::plan::label_ok(label)
        {
            return Err(invalid(format!(
                "label: at most {} characters, without control characters",
                crate::sequencer::plan::MAX_LABEL_CHARS
            )));
        }
        if let Some(c) = &self.capture {
            if c.solve.is_some() {
                return Err(invalid(
                    "capture.solve: give the scan's solve options at its top level (\"solve\")",
                ));
            }
            if c.label.is_some() {
                return Err(invalid(
                    "capture.label: the scan's label is at its top level; tiles are labelled by the scan",
                ));
            }
        }
        if let Some(k) = self.select_tiles
            && !(1..=geometry.max_tiles).contains(&k)
        {
            return Err(invalid(format!(
                "select_tiles: {k} is out of range: 1 to [scan] max_tiles = {} (the tiles the depths are selected on)",
                geometry.max_tiles
            )));
        }
        if !(geometry.mm_per_px.is_finite() && geometry.mm_per_px > 0.0) {
            return Err(PlanError {
                code: "scan_not_calibrated",
                message:
                    "the rig has no scale: set [scan] mm_per_px (measure it, e.g. by imaging a ruler)"
                        .into(),
            });
        }
        let (w_px, h_px) = geometry.grid_px;
        let tile_mm = [
            f64::from(w_px) * geometry.mm_per_px,
            f64::from(h_px) * geometry.mm_per_px,
        ];
        let (nx, step_x) = axis(x[0], x[1], tile_mm[0], overlap);
        let (ny, step_y) = axis(y[0], y[1], tile_mm[1], overlap);
        // Where the stage goes: from the region's start to one field of
        // view before its end.
        let last = [
            x[0] + f64::from(nx - 1) * step_x,
            y[0] + f64::from(ny - 1) * step_y,
        ];
        if let Some(travel) = geometry.travel_mm {
            for (axis_name, k, start, end) in [("x", 0, x[0], last[0]), ("y", 1, y[0], last[1])] {
                let [min, max] = travel[k];
                if start < min - 1e-9 || end > max + 1e-9 {
                    return Err(PlanError {
                        code: "scan_outside_travel",
                        message: format!(
                            "region_mm.{axis_name}: the stage would go from {start:.3} to {end:.3} mm, outside its travel [{min:.3}, {max:.3}] mm (a tile's field of view is {:.3} mm)",
                            tile_mm[k]
                        ),
                    });
                }
            }
        }
        let total = u64::from(nx) * u64::from(ny);
        if total > u64::from(geometry.max_tiles) {
            return Err(PlanError {
                code: "scan_too_many_tiles",
                message: format!(
                    "the region needs {nx} × {ny} = {total} tiles of {:.2} × {:.2} mm at overlap {overlap}, more than [scan] max_tiles = {}: scan a smaller region, lower the overlap, or raise max_tiles",
                    tile_mm[0], tile_mm[1], geometry.max_tiles
                ),
            });
        }
        let mut tiles = Vec::with_capacity(total as usize);
        for row in 0..ny {
            for k in 0..nx {
                // Serpentine: odd rows right to left.
                let col = if row % 2 == 0 { k } else { nx - 1 - k };
                tiles.push(PlannedTile {
                    index: tiles.len() as u32,
                    grid: [col, row],
                    planned_mm: [
                        x[0] + f64::from(col) * step_x,
                        y[0] + f64::from(row) * step_y,
                    ],
                });
            }
        }
        Ok(ScanPlan {
            region_mm: region.clone(),
            overlap,
            grid: [nx, ny],
            tile_mm,
            tile_px: [w_px, h_px],
            step_mm: [step_x, step_y],
            mm_per_px: geometry.mm_per_px,
            tiles,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_astronomical_region_is_too_many_tiles_not_an_overflow() {
        for x in [
            [-1.7976931348623157e308, 1.7976931348623157e308],
            [-2.1e194, 1.0],
        ] {
            let req = ScanRequest {
                region_mm: Region { x, y: [0.0, 1.0] },
                overlap: None,
                label: None,
                capture: None,
                solve: None,
                select_tiles: None,
                thickness: None,
            };
            let unbounded = Geometry {
                travel_mm: None,
                ..geometry()
            };
            let e = req.plan(&unbounded).unwrap_err();
            assert_eq!(e.code, "scan_too_many_tiles", "{e:?}");
        }
    }

    fn geometry() -> Geometry {
        // 100 × 80 px at 0.1 mm/px: a 10 × 8 mm field of view.
        Geometry {
            grid_px: (100, 80),
            mm_per_px: 0.1,
            travel_mm: Some([[0.0, 200.0], [0.0, 150.0]]),
            max_tiles: 400,
        }
    }

    fn request(body: &str) -> ScanRequest {
        serde_json::from_str(body).unwrap()
    }

    #[test]
    fn a_region_is_covered_by_evenly_spread_tiles_overlapping_at_least_as_asked() {
        // 30 × 20 mm at overlap 0.15: steps of at most 8.5 × 6.8 mm.
        let plan = request(r#"{"region_mm": {"x": [10, 40], "y": [5, 25]}}"#)
            .plan(&geometry())
            .unwrap();
        // x: (30 − 10) / 8.5 = 2.35 → 3 steps, 4 tiles; y: (20 − 8) / 6.8
        // = 1.76 → 2 steps, 3 tiles.
        assert_eq!(plan.grid, [4, 3]);
        assert_eq!(plan.tiles.len(), 12);
        assert!((plan.step_mm[0] - 20.0 / 3.0).abs() < 1e-12);
        assert!((plan.step_mm[1] - 6.0).abs() < 1e-12);
        for (k, step) in plan.step_mm.iter().enumerate() {
            let overlap = 1.0 - step / plan.tile_mm[k];
            assert!(overlap >= 0.15 - 1e-12, "axis {k}: overlap {overlap}");
        }
        // The first tile starts at the region's corner, the last ends at
        // its far edges.
        let xs: Vec<f64> = plan.tiles.iter().map(|t| t.planned_mm[0]).collect();
        let ys: Vec<f64> = plan.tiles.iter().map(|t| t.planned_mm[1]).collect();
        assert_eq!(plan.tiles[0].planned_mm, [10.0, 5.0]);
        let max_x = xs.iter().cloned().fold(f64::MIN, f64::max);
        let max_y = ys.iter().cloned().fold(f64::MIN, f64::max);
        assert!((max_x + 10.0 - 40.0).abs() < 1e-9);
        assert!((max_y + 8.0 - 25.0).abs() < 1e-9);
    }

    #[test]
    fn tiles_go_in_serpentine_order() {
        let plan = request(r#"{"region_mm": {"x": [0, 30], "y": [0, 20]}}"#)
            .plan(&geometry())
            .unwrap();
        let order: Vec<[u32; 2]> = plan.tiles.iter().map(|t| t.grid).collect();
        assert_eq!(
            order,
            vec![
                [0, 0],
                [1, 0],
                [2, 0],
                [3, 0],
                [3, 1],
                [2, 1],
                [1, 1],
                [0, 1],
                [0, 2],
                [1, 2],
                [2, 2],
                [3, 2],
            ]
        );
        // Neighbours in acquisition order are one step apart: the stage
        // never crosses the region between two tiles.
        for w in plan.tiles.windows(2) {
            let dx = (w[1].planned_mm[0] - w[0].planned_mm[0]).abs();
            let dy = (w[1].planned_mm[1] - w[0].planned_mm[1]).abs();
            assert!(dx <= plan.step_mm[0] + 1e-9 && dy <= plan.step_mm[1] + 1e-9);
        }
        assert!(
            plan.tiles
                .iter()
                .enumerate()
                .all(|(k, t)| t.index == k as u32)
        );
    }

    #[test]
    fn a_region_of_exact_steps_and_one_smaller_than_a_field() {
        // (27 − 10) / 8.5 = 2 exactly: 3 tiles, not 4.
        let plan = request(r#"{"region_mm": {"x": [0, 27], "y": [0, 8]}}"#)
            .plan(&geometry())
            .unwrap();
        assert_eq!(plan.grid, [3, 1]);
        assert_eq!(plan.step_mm[1], 0.0);
        let plan = request(r#"{"region_mm": {"x": [3, 4], "y": [3, 4]}}"#)
            .plan(&geometry())
            .unwrap();
        assert_eq!(plan.grid, [1, 1]);
        assert_eq!(plan.tiles[0].planned_mm, [3.0, 3.0]);
        // No overlap at all: fields edge to edge.
        let plan = request(r#"{"region_mm": {"x": [0, 30], "y": [0, 8]}, "overlap": 0}"#)
            .plan(&geometry())
            .unwrap();
        assert_eq!(plan.grid, [3, 1]);
        assert!((plan.step_mm[0] - 10.0).abs() < 1e-12);
    }

    #[test]
    fn a_region_is_a_span_in_either_order_but_never_of_zero_size() {
        let g = geometry();
        let forward = request(r#"{"region_mm": {"x": [0, 30], "y": [0, 8]}}"#)
            .plan(&g)
            .unwrap();
        let reversed = request(r#"{"region_mm": {"x": [30, 0], "y": [8, 0]}}"#)
            .plan(&g)
            .unwrap();
        assert_eq!(forward, reversed);
        let e = request(r#"{"region_mm": {"x": [12, 12], "y": [7, 9]}}"#)
            .plan(&g)
            .unwrap_err();
        assert_eq!(e.code, "invalid_request");
        assert!(e.message.contains("must have a size"), "{}", e.message);
    }

    #[test]
    fn bad_requests_are_refused_with_the_reason() {
        let g = geometry();
        for (body, code, says) in [
            (
                r#"{"region_mm": {"x": [0, 5], "y": [0, 5]}, "overlap": 0.95}"#,
                "invalid_request",
                "[0, 0.9]",
            ),
            (
                r#"{"region_mm": {"x": [0, 5], "y": [0, 5]}, "overlap": -0.1}"#,
                "invalid_request",
                "[0, 0.9]",
            ),
            (
                r#"{"region_mm": {"x": [201, 205], "y": [0, 5]}}"#,
                "scan_outside_travel",
                "travel [0.000, 200.000]",
            ),
            (
                r#"{"region_mm": {"x": [0, 5], "y": [100, 170]}}"#,
                "scan_outside_travel",
                "to 162.000",
            ),
            (
                r#"{"region_mm": {"x": [-1, 5], "y": [0, 5]}}"#,
                "scan_outside_travel",
                "outside",
            ),
            (
                r#"{"region_mm": {"x": [0, 190], "y": [0, 140]}, "overlap": 0.5}"#,
                "scan_too_many_tiles",
                "max_tiles = 400",
            ),
            (
                r#"{"region_mm": {"x": [0, 5], "y": [0, 5]}, "capture": {"solve": {}}}"#,
                "invalid_request",
                "top level",
            ),
            (
                r#"{"region_mm": {"x": [0, 5], "y": [0, 5]}, "select_tiles": 0}"#,
                "invalid_request",
                "select_tiles",
            ),
        ] {
            let e = request(body).plan(&g).unwrap_err();
            assert_eq!(e.code, code, "{body}: {}", e.message);
            assert!(e.message.contains(says), "{body}: {}", e.message);
        }
        for body in [
            r#"{"region_mm": {"x": [0, 5], "y": [0, 5]}, "speed": 3}"#,
            r#"{"region_mm": {"x": [0, 5], "y": [0, 5], "z": [0, 1]}}"#,
            r#"{"region_mm": {"x": [0, 5]}}"#,
        ] {
            assert!(serde_json::from_str::<ScanRequest>(body).is_err(), "{body}");
        }
        let mut uncalibrated = geometry();
        uncalibrated.mm_per_px = 0.0;
        let e = request(r#"{"region_mm": {"x": [0, 5], "y": [0, 5]}}"#)
            .plan(&uncalibrated)
            .unwrap_err();
        assert_eq!(e.code, "scan_not_calibrated");
    }
}
