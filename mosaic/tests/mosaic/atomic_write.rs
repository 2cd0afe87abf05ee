//! Atomic writes: a tile source that fails half-way through the mosaic
//! leaves nothing at the destination (or the old file untouched) and no
//! temporary file behind.

use std::path::Path;

use lamina_mosaic::{Image, MosaicOutputs, TileFn, TileSourceError, write_mosaic};

use crate::{small_tile_options, standard_scan};

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    v.sort();
    v
}

/// The standard scan's tiles, except that tile 7 (bottom row) cannot be read.
fn failing_write(dir: &Path) -> lamina_mosaic::MosaicError {
    let scan = standard_scan();
    let served = std::sync::atomic::AtomicUsize::new(0);
    let source = TileFn(|i: usize| -> Result<Image, TileSourceError> {
        if i == 7 {
            return Err(format!("slice file of tile {i} is truncated").into());
        }
        served.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Ok(scan.images[i].clone())
    });
    let outputs = MosaicOutputs {
        ome_tiff: dir.join("mosaic.ome.tif"),
        preview_png: Some(dir.join("mosaic.png")),
    };
    let err = write_mosaic(
        &scan.layout,
        &scan.layout.nominal_placement(),
        &source,
        &outputs,
        &small_tile_options(),
    )
    .unwrap_err();
    // It failed mid-write: the upper tiles were served and written first.
    assert!(served.load(std::sync::atomic::Ordering::Relaxed) >= 6);
    err
}

#[test]
fn failing_tile_source_leaves_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let err = failing_write(dir.path());
    assert_eq!(err.code(), "mosaic_tile_source");
    assert!(err.to_string().contains("tile 7"), "{err}");
    assert!(err.to_string().contains("truncated"), "{err}");
    assert!(
        names(dir.path()).is_empty(),
        "left behind: {:?}",
        names(dir.path())
    );
}

#[test]
fn failing_rewrite_keeps_the_old_file() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("mosaic.ome.tif"), b"the previous mosaic").unwrap();
    let err = failing_write(dir.path());
    assert_eq!(err.code(), "mosaic_tile_source");
    assert_eq!(names(dir.path()), ["mosaic.ome.tif"]);
    assert_eq!(
        std::fs::read(dir.path().join("mosaic.ome.tif")).unwrap(),
        b"the previous mosaic"
    );
}
