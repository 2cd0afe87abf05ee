//! Registration and assembly of the synthetic scan against its ground truth.

use lamina_mosaic::{
    Image, InMemoryTiles, MosaicOutputs, OverlapStatus, RegistrationParams, TileFn, TilePlacedBy,
    TileSourceError, assemble_in_memory, register, write_mosaic,
};

use crate::scene::{self, zncc};
use crate::{small_tile_options, standard_scan};

/// Largest error, over all tiles, of the registered position relative to
/// the anchor against the true relative position.
fn worst_relative_error(scan: &scene::Scan, positions: &[[f64; 2]], anchor: usize) -> f64 {
    (0..positions.len())
        .map(|i| {
            let dx = (positions[i][0] - positions[anchor][0])
                - (scan.truth[i][0] - scan.truth[anchor][0]) as f64;
            let dy = (positions[i][1] - positions[anchor][1])
                - (scan.truth[i][1] - scan.truth[anchor][1]) as f64;
            dx.hypot(dy)
        })
        .fold(0.0, f64::max)
}

#[test]
fn registration_recovers_true_offsets_within_half_a_pixel() {
    let scan = standard_scan();
    let nominal = scan.layout.nominal_placement();
    let before = worst_relative_error(&scan, nominal.positions_px(), 4);
    assert!(before > 2.0, "the stage error should be visible: {before}");
    let reg = register(&scan.layout, &scan.tiles, &RegistrationParams::default()).unwrap();
    let after = worst_relative_error(&scan, reg.placement.positions_px(), reg.report.anchor);
    assert!(after < 0.5, "worst error {after} px (stage: {before} px)");
    // Every pairwise offset too, not only relative to the anchor.
    for o in &reg.report.overlaps {
        let want = [
            (scan.truth[o.tile_b][0] - scan.truth[o.tile_a][0]) as f64,
            (scan.truth[o.tile_b][1] - scan.truth[o.tile_a][1]) as f64,
        ];
        let err = (o.final_offset_px[0] - want[0]).hypot(o.final_offset_px[1] - want[1]);
        assert!(err < 0.5, "{}-{}: {err} px", o.tile_a, o.tile_b);
    }
    assert_eq!(reg.report.anchor, 4, "the centre tile anchors by default");
    assert_eq!(reg.report.tiles[4].placed_by, TilePlacedBy::Anchor);
    assert_eq!(reg.report.tiles[4].correction_px, [0.0, 0.0]);
    assert!(reg.report.tiles.iter().all(|t| t.group == 0));
    assert!(reg.report.rms_residual_px.unwrap() < 0.3);
}

#[test]
fn registration_does_not_depend_on_tile_order() {
    // The same scan, tiles listed bottom-right first: every pair's second
    // tile now lies left of or above its first.
    let scan = standard_scan();
    let order: Vec<usize> = (0..9).rev().collect();
    let layout = lamina_mosaic::TileLayout::new(
        order.iter().map(|&i| scan.layout.tiles()[i]).collect(),
        scene::PIXEL_SIZE_MM,
    )
    .unwrap();
    let tiles = InMemoryTiles::new(order.iter().map(|&i| scan.images[i].clone()).collect());
    let reg = register(&layout, &tiles, &RegistrationParams::default()).unwrap();
    assert_eq!(reg.report.accepted, 12);
    let p = reg.placement.positions_px();
    for (k, &i) in order.iter().enumerate() {
        let dx = (p[k][0] - p[0][0]) - (scan.truth[i][0] - scan.truth[8][0]) as f64;
        let dy = (p[k][1] - p[0][1]) - (scan.truth[i][1] - scan.truth[8][1]) as f64;
        assert!(dx.hypot(dy) < 0.5, "tile {i}: {dx}, {dy}");
    }
}

#[test]
fn report_lists_every_overlap() {
    let scan = standard_scan();
    let reg = register(&scan.layout, &scan.tiles, &RegistrationParams::default()).unwrap();
    let report = &reg.report;
    // Every pair whose stage rectangles intersect, computed independently.
    let nominal = scan.layout.nominal_placement();
    let p = nominal.positions_px();
    let mut expected = Vec::new();
    for a in 0..9 {
        for b in a + 1..9 {
            let ow = 160.0 - (p[b][0] - p[a][0]).abs();
            let oh = 160.0 - (p[b][1] - p[a][1]).abs();
            if ow >= 1.0 && oh >= 1.0 {
                expected.push((a, b));
            }
        }
    }
    let listed: Vec<_> = report
        .overlaps
        .iter()
        .map(|o| (o.tile_a, o.tile_b))
        .collect();
    assert_eq!(listed, expected);
    assert_eq!(listed.len(), 20, "12 edges and 8 corner contacts");
    // The 12 edge overlaps (same row or column) are all accepted.
    for o in &report.overlaps {
        let (ra, ca) = (o.tile_a / 3, o.tile_a % 3);
        let (rb, cb) = (o.tile_b / 3, o.tile_b % 3);
        let edge = (ra == rb && cb == ca + 1) || (ca == cb && rb == ra + 1);
        if edge {
            assert_eq!(o.status, OverlapStatus::Accepted, "{o:?}");
            let shift = o.shift_px.unwrap();
            assert!(shift[0].hypot(shift[1]) <= report.max_shift_px);
            assert!(o.correlation.unwrap() > 0.9, "{o:?}");
            assert!(o.residual_px.unwrap() < 0.5, "{o:?}");
            assert!(o.overlap_px[0] >= 16 && o.overlap_px[1] >= 16);
        } else {
            assert!(
                matches!(o.status, OverlapStatus::TooSmall | OverlapStatus::Accepted),
                "{o:?}"
            );
        }
        // The stage offset is what the layout says.
        assert!((o.stage_offset_px[0] - (p[o.tile_b][0] - p[o.tile_a][0])).abs() < 1e-9);
    }
    assert_eq!(
        report.accepted,
        report
            .overlaps
            .iter()
            .filter(|o| o.status == OverlapStatus::Accepted)
            .count()
    );
    assert_eq!(report.rejected, 0);
    // The JSON form has the same overlaps.
    let json: serde_json::Value = serde_json::from_str(&report.to_json()).unwrap();
    assert_eq!(json["format"], "lamina.mosaic-registration/1");
    assert_eq!(json["overlaps"].as_array().unwrap().len(), 20);
    assert_eq!(json["overlaps"][0]["status"], "accepted");
}

#[test]
fn stitched_mosaic_matches_the_scene() {
    let scan = standard_scan();
    let reg = register(&scan.layout, &scan.tiles, &RegistrationParams::default()).unwrap();
    let mosaic = assemble_in_memory(&scan.layout, &reg.placement, &scan.tiles, 0.0).unwrap();
    // Registered positions sit at true + (anchor's stage error): mosaic
    // pixel X is scene position X + origin - (f_anchor - t_anchor).
    let a = reg.report.anchor;
    let f = reg.placement.positions_px()[a];
    let shift = [
        mosaic.origin_px[0] - (f[0] - scan.truth[a][0] as f64),
        mosaic.origin_px[1] - (f[1] - scan.truth[a][1] as f64),
    ];
    let (w, h) = mosaic.image.size();
    let (mut ours, mut truth) = (Vec::new(), Vec::new());
    for y in 0..h {
        for x in 0..w {
            if !mosaic.covered[(y * w + x) as usize] {
                continue;
            }
            if let Some(v) = scan
                .scene
                .sample(f64::from(x) + shift[0], f64::from(y) + shift[1])
            {
                ours.push(f64::from(mosaic.image.get(x, y)));
                truth.push(v);
            }
        }
    }
    let covered = mosaic.covered.iter().filter(|&&c| c).count();
    assert!(ours.len() as f64 > 0.99 * covered as f64);
    assert!(
        covered as f64 > 0.97 * f64::from(w * h),
        "covered {covered} of {}",
        w * h
    );
    let r = zncc(&ours, &truth);
    assert!(r >= 0.99, "ZNCC {r}");
    // With the stage's positions the seams are visibly off.
    let naive = assemble_in_memory(
        &scan.layout,
        &scan.layout.nominal_placement(),
        &scan.tiles,
        0.0,
    )
    .unwrap();
    let (mut naive_ours, mut naive_truth) = (Vec::new(), Vec::new());
    let shift_naive = [
        naive.origin_px[0]
            - (scan.layout.nominal_placement().positions_px()[a][0] - scan.truth[a][0] as f64),
        naive.origin_px[1]
            - (scan.layout.nominal_placement().positions_px()[a][1] - scan.truth[a][1] as f64),
    ];
    let (nw, nh) = naive.image.size();
    for y in 0..nh {
        for x in 0..nw {
            if naive.covered[(y * nw + x) as usize]
                && let Some(v) = scan
                    .scene
                    .sample(f64::from(x) + shift_naive[0], f64::from(y) + shift_naive[1])
            {
                naive_ours.push(f64::from(naive.image.get(x, y)));
                naive_truth.push(v);
            }
        }
    }
    let r_naive = zncc(&naive_ours, &naive_truth);
    assert!(
        r_naive < r,
        "registration should beat the stage: {r_naive} vs {r}"
    );
}

#[test]
fn rejects_featureless_and_implausible_overlaps() {
    let mut scan = standard_scan();
    // Tile 2 (top right) shows nothing: a blank, evenly lit area.
    scan.images[2] = Image::filled(160, 160, 0.5).unwrap();
    // Tile 6 (bottom left): the stage reports it 20 px off, past the
    // default 0.2 mm = 8 px limit.
    let mut geometry = scan.layout.tiles().to_vec();
    geometry[6].stage_x_mm += 20.0 * scene::PIXEL_SIZE_MM;
    let layout = lamina_mosaic::TileLayout::new(geometry, scene::PIXEL_SIZE_MM).unwrap();
    let tiles = InMemoryTiles::new(scan.images.clone());
    let reg = register(&layout, &tiles, &RegistrationParams::default()).unwrap();
    let report = &reg.report;
    for o in &report.overlaps {
        if o.status == OverlapStatus::TooSmall {
            continue;
        }
        if o.tile_a == 2 || o.tile_b == 2 {
            assert_eq!(o.status, OverlapStatus::Featureless, "{o:?}");
        } else if o.tile_a == 6 || o.tile_b == 6 {
            assert!(
                matches!(
                    o.status,
                    OverlapStatus::ShiftBeyondLimit | OverlapStatus::LowCorrelation
                ),
                "{o:?}"
            );
        } else {
            assert_eq!(o.status, OverlapStatus::Accepted, "{o:?}");
        }
    }
    assert!(report.rejected >= 4);
    assert_eq!(report.tiles[2].placed_by, TilePlacedBy::StageModel);
    assert_eq!(report.tiles[6].placed_by, TilePlacedBy::StageModel);
    // The others are still registered exactly.
    let p = reg.placement.positions_px();
    for i in [0, 1, 3, 4, 5, 7, 8] {
        let dx = (p[i][0] - p[4][0]) - (scan.truth[i][0] - scan.truth[4][0]) as f64;
        let dy = (p[i][1] - p[4][1]) - (scan.truth[i][1] - scan.truth[4][1]) as f64;
        assert!(dx.hypot(dy) < 0.5, "tile {i}: {dx}, {dy}");
    }
}

#[test]
fn each_tile_is_read_once_while_writing() {
    let scan = standard_scan();
    let reads = std::sync::atomic::AtomicUsize::new(0);
    let source = TileFn(|i: usize| -> Result<Image, TileSourceError> {
        reads.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Ok(scan.images[i].clone())
    });
    let dir = tempfile::tempdir().unwrap();
    let outputs = MosaicOutputs {
        ome_tiff: dir.path().join("m.ome.tif"),
        preview_png: None,
    };
    let summary = write_mosaic(
        &scan.layout,
        &scan.layout.nominal_placement(),
        &source,
        &outputs,
        &small_tile_options(),
    )
    .unwrap();
    assert_eq!(reads.load(std::sync::atomic::Ordering::Relaxed), 9);
    assert_eq!(summary.tiles_read, 9);
    // Bands of 64 rows never touch more than two rows of tiles.
    assert!(
        summary.peak_tiles_held <= 6,
        "held {}",
        summary.peak_tiles_held
    );
    assert!(summary.preview.is_none());
    assert!(!dir.path().join("m.png").exists());
}
