//! lamina-mosaic end to end: a synthetic scan registered, stitched, written
//! and read back (with the `tiff` crate and with Python tifffile), and the
//! atomicity of the writes. One test binary; each file is a module.

mod atomic_write;
mod readback;
mod scene;
mod stitching;
mod third_party;

use std::path::Path;

use lamina_mosaic::{
    MosaicOutputs, RegistrationParams, StitchOutputs, Stitched, WriteOptions, stitch,
};

/// The standard test scan: 3 x 3 tiles of 160 px, 128 px apart (32 px
/// overlap), the stage off by up to ±3 px.
pub fn standard_scan() -> scene::Scan {
    scene::scan(3, 3, 160, 128, 3.0, 7)
}

/// Write options with small tiles, so that the test mosaic (about 420 px)
/// has four pyramid levels and partial edge tiles.
pub fn small_tile_options() -> WriteOptions {
    WriteOptions {
        name: "test scan".into(),
        channel_name: Some("slice 0".into()),
        tile_size: 64,
        preview_max_side: 128,
        ..Default::default()
    }
}

pub fn outputs_in(dir: &Path) -> StitchOutputs {
    StitchOutputs {
        mosaic: MosaicOutputs {
            ome_tiff: dir.join("mosaic.ome.tif"),
            preview_png: Some(dir.join("mosaic.png")),
        },
        report_json: Some(dir.join("registration.json")),
    }
}

/// Register and stitch the standard scan into `dir`.
pub fn stitch_standard_scan(dir: &Path) -> (scene::Scan, Stitched) {
    let scan = standard_scan();
    let stitched = stitch(
        &scan.layout,
        &scan.tiles,
        &RegistrationParams::default(),
        &outputs_in(dir),
        &small_tile_options(),
    )
    .expect("stitch");
    (scan, stitched)
}
