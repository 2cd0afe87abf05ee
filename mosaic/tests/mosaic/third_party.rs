//! Third-party readers: Python tifffile (what napari reads OME-TIFF with)
//! opens the pyramid, and the OME-XML validates against the OME 2016-06
//! schema with Python xmlschema.
//!
//! Debian packages: `python3-tifffile` (brings `python3-numpy`) and
//! `python3-xmlschema`. Without them the tests print a loud SKIPPED line
//! and pass, unless `LAMINA_REQUIRE_TEST_TOOLS` is set (`scripts/test` sets
//! it): then they fail. The interpreter is the first of `python3` on the
//! PATH and `/usr/bin/python3` (Debian's, where apt installs the modules)
//! that imports them.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::process::Command;

use lamina_mosaic::assemble_in_memory;
use tiff::decoder::Decoder;
use tiff::tags::Tag;

use crate::readback::expected_levels;
use crate::stitch_standard_scan;

/// A Python interpreter that imports every module in `modules`, or `None`
/// after printing why the test is skipped (panicking instead when
/// `LAMINA_REQUIRE_TEST_TOOLS` is set).
fn python_with(test: &str, modules: &str, packages: &str) -> Option<PathBuf> {
    for candidate in ["python3", "/usr/bin/python3"] {
        let ok = Command::new(candidate)
            .args(["-c", &format!("import {modules}")])
            .output()
            .is_ok_and(|o| o.status.success());
        if ok {
            return Some(PathBuf::from(candidate));
        }
    }
    assert!(
        std::env::var_os("LAMINA_REQUIRE_TEST_TOOLS").is_none(),
        "no python3 imports {modules}, and LAMINA_REQUIRE_TEST_TOOLS (set by scripts/test) says \
         the tests need it (apt-get install {packages})"
    );
    eprintln!(
        "\n*** SKIPPED {test}: no python3 imports {modules} (apt-get install {packages}) ***\n"
    );
    None
}

fn run_python(python: &Path, script: &str, args: &[&Path]) -> String {
    let out = Command::new(python)
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "python failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

const TIFFFILE_SCRIPT: &str = r#"
import json, sys
import xml.etree.ElementTree as ET
import numpy as np
import tifffile

path, expected_dir = sys.argv[1], sys.argv[2]
with tifffile.TiffFile(path) as tif:
    series = tif.series[0]
    out = {
        "is_ome": tif.is_ome,
        "is_bigtiff": tif.is_bigtiff,
        "series": len(tif.series),
        "main_chain_pages": len(tif.pages),
        "dtype": str(series.dtype),
        "axes": series.axes,
        "levels": [list(level.shape) for level in series.levels],
        "subfiletypes": [int(level.keyframe.subfiletype) for level in series.levels],
        "compression": [int(level.keyframe.compression) for level in series.levels],
        "tile": [list(level.keyframe.tile) for level in series.levels],
    }
    diffs = []
    for k, level in enumerate(series.levels):
        got = level.asarray()
        want = np.fromfile(f"{expected_dir}/level{k}.f32", dtype="<f4").reshape(got.shape)
        diffs.append(float(np.max(np.abs(got.astype(np.float64) - want))))
    out["max_abs_diff"] = diffs
    ns = {"ome": "http://www.openmicroscopy.org/Schemas/OME/2016-06"}
    root = ET.fromstring(tif.ome_metadata)
    out["pixels"] = dict(root.find("ome:Image/ome:Pixels", ns).attrib)
    out["plane"] = dict(root.find("ome:Image/ome:Pixels/ome:Plane", ns).attrib)
print(json.dumps(out))
"#;

#[test]
fn tifffile_reads_the_pyramid() {
    let Some(python) = python_with(
        "tifffile_reads_the_pyramid",
        "tifffile, numpy",
        "python3-tifffile",
    ) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (scan, stitched) = stitch_standard_scan(dir.path());
    let expected_dir = dir.path().join("expected");
    std::fs::create_dir(&expected_dir).unwrap();
    let full = assemble_in_memory(
        &scan.layout,
        &stitched.registration.placement,
        &scan.tiles,
        0.0,
    )
    .unwrap();
    let expected = expected_levels(full, 64, 0.0);
    for (k, level) in expected.iter().enumerate() {
        let bytes: Vec<u8> = level
            .image
            .pixels()
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        std::fs::write(expected_dir.join(format!("level{k}.f32")), bytes).unwrap();
    }
    let out = run_python(
        &python,
        TIFFFILE_SCRIPT,
        &[&dir.path().join("mosaic.ome.tif"), &expected_dir],
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let summary = &stitched.mosaic;
    assert_eq!(v["is_ome"], true, "{v}");
    assert_eq!(v["is_bigtiff"], true);
    assert_eq!(v["series"], 1, "{v}");
    assert_eq!(v["main_chain_pages"], 1, "{v}");
    assert_eq!(v["dtype"], "float32");
    assert_eq!(v["axes"], "YX");
    let levels: Vec<Vec<u32>> = serde_json::from_value(v["levels"].clone()).unwrap();
    let want: Vec<Vec<u32>> = summary.levels.iter().map(|&(w, h)| vec![h, w]).collect();
    assert_eq!(levels, want);
    assert_eq!(v["subfiletypes"], serde_json::json!([0, 1, 1, 1]));
    assert_eq!(v["compression"], serde_json::json!([8, 8, 8, 8]));
    assert_eq!(
        v["tile"],
        serde_json::json!([[64, 64], [64, 64], [64, 64], [64, 64]])
    );
    assert_eq!(
        v["max_abs_diff"],
        serde_json::json!([0.0, 0.0, 0.0, 0.0]),
        "{v}"
    );
    let pixels = &v["pixels"];
    assert_eq!(pixels["PhysicalSizeX"], "0.025");
    assert_eq!(pixels["PhysicalSizeXUnit"], "mm");
    assert_eq!(pixels["PhysicalSizeY"], "0.025");
    assert_eq!(pixels["PhysicalSizeYUnit"], "mm");
    assert_eq!(pixels["SizeX"], summary.width.to_string());
    assert_eq!(pixels["SizeY"], summary.height.to_string());
    assert_eq!(pixels["Type"], "float");
    assert_eq!(v["plane"]["PositionXUnit"], "mm");
    let x: f64 = v["plane"]["PositionX"].as_str().unwrap().parse().unwrap();
    assert!((x - summary.origin_mm[0]).abs() < 1e-9);
}

const XMLSCHEMA_SCRIPT: &str = r#"
import sys
import xmlschema
# "sandbox": no network; the schema's import of the xml namespace resolves
# to xmlschema's bundled copy.
schema = xmlschema.XMLSchema(sys.argv[1], allow="sandbox")
xml = open(sys.argv[2], encoding="ascii").read()
schema.validate(xml)
broken = xml.replace('SizeZ="1"', 'SizeZ="0"')
print("valid", schema.is_valid(broken))
"#;

#[test]
fn ome_xml_validates_against_the_2016_06_schema() {
    let Some(python) = python_with(
        "ome_xml_validates_against_the_2016_06_schema",
        "xmlschema",
        "python3-xmlschema",
    ) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    stitch_standard_scan(dir.path());
    let bytes = std::fs::read(dir.path().join("mosaic.ome.tif")).unwrap();
    let mut dec = Decoder::new(Cursor::new(bytes)).unwrap();
    let xml = dec.get_tag_ascii_string(Tag::ImageDescription).unwrap();
    let xml_path = dir.path().join("ome.xml");
    std::fs::write(&xml_path, &xml).unwrap();
    let xsd = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/ome-2016-06.xsd");
    let out = run_python(&python, XMLSCHEMA_SCRIPT, &[&xsd, &xml_path]);
    // Valid, and the schema is really checked: a broken copy is not.
    assert_eq!(out.trim(), "valid False");
}
