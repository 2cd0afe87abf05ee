//! The written OME-TIFF, decoded with the `tiff` crate: structure (one IFD
//! in the main chain, SubIFDs largest to smallest with NewSubfileType 1,
//! tiles, compression, sample format, OME-XML) and every level's pixels
//! against the in-memory assembly.

use std::io::Cursor;

use lamina_mosaic::{
    AssembledMosaic, MosaicOutputs, RegistrationParams, WriteOptions, assemble_in_memory,
    downsample_2x2, register, write_mosaic,
};
use tiff::decoder::{Decoder, DecodingResult};
use tiff::tags::Tag;

use crate::{standard_scan, stitch_standard_scan};

/// One decoded IFD.
pub struct Level {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<f32>,
    pub new_subfile_type: u32,
    pub tile: (u32, u32),
    pub compression: u32,
    pub sample_format: u32,
    pub bits_per_sample: u32,
}

fn decode_current(dec: &mut Decoder<Cursor<Vec<u8>>>) -> Level {
    let (width, height) = dec.dimensions().unwrap();
    let level = Level {
        width,
        height,
        pixels: Vec::new(),
        new_subfile_type: dec.get_tag_u32(Tag::NewSubfileType).unwrap(),
        tile: (
            dec.get_tag_u32(Tag::TileWidth).unwrap(),
            dec.get_tag_u32(Tag::TileLength).unwrap(),
        ),
        compression: dec.get_tag_u32(Tag::Compression).unwrap(),
        sample_format: dec.get_tag_u32(Tag::SampleFormat).unwrap(),
        bits_per_sample: dec.get_tag_u32(Tag::BitsPerSample).unwrap(),
    };
    let DecodingResult::F32(pixels) = dec.read_image().unwrap() else {
        panic!("not float32");
    };
    Level { pixels, ..level }
}

/// The file's main IFD, the OME-XML, and each SubIFD decoded by pointing a
/// copy of the BigTIFF header at it (the `tiff` crate decodes only the main
/// chain, and every reduced level is off it).
pub fn decode_all_levels(bytes: &[u8]) -> (Vec<Level>, String, bool) {
    assert_eq!(&bytes[..4], b"II\x2b\x00", "little-endian BigTIFF");
    let mut dec = Decoder::new(Cursor::new(bytes.to_vec())).unwrap();
    let description = dec.get_tag_ascii_string(Tag::ImageDescription).unwrap();
    let sub_ifds = dec
        .find_tag_unsigned_vec::<u64>(Tag::SubIfd)
        .unwrap()
        .unwrap_or_default();
    let main = decode_current(&mut dec);
    let more_in_main_chain = dec.more_images();
    let mut levels = vec![main];
    for pointer in sub_ifds {
        let mut patched = bytes.to_vec();
        patched[8..16].copy_from_slice(&pointer.to_le_bytes());
        let mut dec = Decoder::new(Cursor::new(patched)).unwrap();
        assert!(dec.find_tag(Tag::ImageDescription).unwrap().is_none());
        levels.push(decode_current(&mut dec));
    }
    (levels, description, more_in_main_chain)
}

/// Every level the writer should have written, from the in-memory assembly.
pub fn expected_levels(full: AssembledMosaic, tile: u32, fill: f32) -> Vec<AssembledMosaic> {
    let mut levels = vec![full];
    while let Some(last) = levels.last()
        && last.image.width().max(last.image.height()) > tile
    {
        let next = downsample_2x2(last, fill);
        levels.push(next);
    }
    levels
}

#[test]
fn every_level_reads_back_with_the_tiff_crate() {
    let dir = tempfile::tempdir().unwrap();
    let (scan, stitched) = stitch_standard_scan(dir.path());
    let bytes = std::fs::read(dir.path().join("mosaic.ome.tif")).unwrap();
    assert_eq!(bytes.len() as u64, stitched.mosaic.file_bytes);
    let (levels, xml, more) = decode_all_levels(&bytes);
    assert!(
        !more,
        "the main IFD chain holds the full-resolution plane only"
    );

    let full = assemble_in_memory(
        &scan.layout,
        &stitched.registration.placement,
        &scan.tiles,
        0.0,
    )
    .unwrap();
    let expected = expected_levels(full, 64, 0.0);
    assert_eq!(expected.len(), 4, "420 -> 210 -> 105 -> 53 px");
    assert_eq!(levels.len(), expected.len());
    let summary = &stitched.mosaic;
    for (k, (got, want)) in levels.iter().zip(&expected).enumerate() {
        assert_eq!((got.width, got.height), want.image.size(), "level {k}");
        assert_eq!((got.width, got.height), summary.levels[k], "level {k}");
        assert_eq!(got.pixels, want.image.pixels(), "level {k} pixels");
        assert_eq!(got.new_subfile_type, u32::from(k > 0), "level {k}");
        assert_eq!(got.tile, (64, 64));
        assert_eq!(got.compression, 8, "Adobe deflate");
        assert_eq!(got.sample_format, 3, "IEEE float");
        assert_eq!(got.bits_per_sample, 32);
    }
    // Largest to smallest.
    assert!(
        levels
            .windows(2)
            .all(|w| w[0].width > w[1].width && w[0].height > w[1].height)
    );

    assert!(xml.starts_with("<?xml"));
    for needle in [
        format!(r#"SizeX="{}""#, summary.width),
        format!(r#"SizeY="{}""#, summary.height),
        r#"SizeZ="1" SizeC="1" SizeT="1""#.to_string(),
        r#"Type="float""#.to_string(),
        r#"PhysicalSizeX="0.025" PhysicalSizeXUnit="mm""#.to_string(),
        r#"<TiffData IFD="0" PlaneCount="1""#.to_string(),
        r#"Name="test scan""#.to_string(),
    ] {
        assert!(xml.contains(&needle), "missing {needle}");
    }
}

#[test]
fn single_level_mosaic_has_no_sub_ifds() {
    let scan = standard_scan();
    let reg = register(&scan.layout, &scan.tiles, &RegistrationParams::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let outputs = MosaicOutputs {
        ome_tiff: dir.path().join("one.ome.tif"),
        preview_png: None,
    };
    // The default 512-px tile holds the whole 420-px mosaic.
    let summary = write_mosaic(
        &scan.layout,
        &reg.placement,
        &scan.tiles,
        &outputs,
        &WriteOptions::default(),
    )
    .unwrap();
    assert_eq!(summary.levels.len(), 1);
    let bytes = std::fs::read(&outputs.ome_tiff).unwrap();
    let mut dec = Decoder::new(Cursor::new(bytes.clone())).unwrap();
    assert!(dec.find_tag(Tag::SubIfd).unwrap().is_none());
    let (levels, _, _) = decode_all_levels(&bytes);
    let full = assemble_in_memory(&scan.layout, &reg.placement, &scan.tiles, 0.0).unwrap();
    assert_eq!(levels[0].pixels, full.image.pixels());
    assert_eq!(levels[0].tile, (512, 512));
}

#[test]
fn preview_and_report_are_written() {
    let dir = tempfile::tempdir().unwrap();
    let (_scan, stitched) = stitch_standard_scan(dir.path());
    let preview = stitched.mosaic.preview.as_ref().unwrap();
    // 128 px at most: level 2 (105 px) of 420 px.
    assert_eq!(preview.downsampling, 4);
    let png = image::open(dir.path().join("mosaic.png")).unwrap();
    assert_eq!((png.width(), png.height()), (preview.width, preview.height));
    assert_eq!((preview.width, preview.height), stitched.mosaic.levels[2]);
    let gray = png.into_luma8().into_raw();
    let black = gray.iter().filter(|&&v| v == 0).count() as f64 / gray.len() as f64;
    let white = gray.iter().filter(|&&v| v == 255).count() as f64 / gray.len() as f64;
    assert!(
        black < 0.05 && white < 0.02,
        "stretch clips too much: {black} black, {white} white"
    );
    let distinct: std::collections::BTreeSet<u8> = gray.iter().copied().collect();
    assert!(distinct.len() > 100, "only {} grey levels", distinct.len());
    let [lo, hi] = preview.range.unwrap();
    assert!(
        lo < 0.5 && hi > 0.5,
        "range {lo}..{hi} around the scene's mean 0.5"
    );

    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("registration.json")).unwrap())
            .unwrap();
    assert_eq!(
        json,
        serde_json::to_value(&stitched.registration.report).unwrap()
    );
    let mut names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names, ["mosaic.ome.tif", "mosaic.png", "registration.json"]);
}

#[test]
fn the_pyramid_reader_gives_every_level_tile_by_tile_as_the_tiff_crate_decodes_it() {
    let dir = tempfile::tempdir().unwrap();
    let _ = stitch_standard_scan(dir.path());
    let path = dir.path().join("mosaic.ome.tif");
    let (levels, _, _) = decode_all_levels(&std::fs::read(&path).unwrap());
    let reader = lamina_mosaic::PyramidReader::open(&path).unwrap();
    assert_eq!(reader.tile_px(), 64);
    assert_eq!(reader.levels().len(), levels.len());
    for (k, (got, want)) in reader.levels().iter().zip(&levels).enumerate() {
        assert_eq!(
            (got.width, got.height),
            (want.width, want.height),
            "level {k}"
        );
        assert_eq!(got.columns, want.width.div_ceil(64), "level {k}");
        let mut pixels = vec![f32::NAN; (want.width * want.height) as usize];
        for row in 0..got.rows {
            for col in 0..got.columns {
                let (w, h, tile) = reader.read_tile(k, col, row).unwrap();
                assert_eq!(
                    w,
                    64.min(want.width - col * 64),
                    "level {k} tile {col},{row}"
                );
                assert_eq!(
                    h,
                    64.min(want.height - row * 64),
                    "level {k} tile {col},{row}"
                );
                for y in 0..h {
                    for x in 0..w {
                        let at = ((row * 64 + y) * want.width + col * 64 + x) as usize;
                        pixels[at] = tile[(y * w + x) as usize];
                    }
                }
            }
        }
        assert_eq!(pixels, want.pixels, "level {k} reassembled from its tiles");
    }
    let last = reader.levels().len() - 1;
    assert!(reader.read_tile(last + 1, 0, 0).is_err());
    assert!(reader.read_tile(0, reader.levels()[0].columns, 0).is_err());
    let range = reader.range().expect("a covered mosaic has a range");
    assert!(range[0] < range[1], "{range:?}");
    let png = reader.tile_png(0, 0, 0).unwrap();
    let gray = image::load_from_memory(&png).unwrap().into_luma8();
    assert_eq!(gray.dimensions(), (64, 64));
}
