//! CaptureWriter → CaptureDir round trips and the errors of broken captures.

use std::path::Path;

use lamina_capture::{
    CaptureDir, CaptureError, CaptureWriter, FORMAT, FrameEntry, FrameFormat, FrameKind,
    MANIFEST_FILE, Manifest,
};
use lamina_solver::pattern::{CheckerPattern, PhaseScheme};
use lamina_solver::{Medium, Plane};

const W: u32 = 12;
const H: u32 = 9;

fn frame(k: usize) -> Plane {
    // Counts with a fractional part, some out of the 16-bit range.
    Plane::from_fn(W as usize, H as usize, |x, y| {
        (k * 1000 + x * 37 + y * 401) as f32 + 0.3 - if x == 0 { 5000.0 } else { 0.0 }
    })
}

fn write_capture(dir: &Path, format: FrameFormat) -> (Vec<CheckerPattern>, Manifest) {
    let plan = PhaseScheme::Diagonal3.plan(&[3, 4]);
    let mut w = CaptureWriter::create(dir, W, H, format).unwrap();
    for (k, p) in plan.iter().enumerate() {
        w.add_frame(*p, &frame(k)).unwrap();
    }
    w.add_truth(5.0, &Plane::filled(W as usize, H as usize, 0.25))
        .unwrap();
    w.set_medium(Medium::new(0.85, 3.0));
    w.set_metadata(serde_json::json!({"simulated": true}));
    (plan, w.finish().unwrap())
}

fn quantized(v: f32) -> f32 {
    v.round().clamp(0.0, 65535.0)
}

#[test]
fn every_frame_format_round_trips() {
    for format in [
        FrameFormat::Tiff32Float,
        FrameFormat::Tiff16,
        FrameFormat::Png16,
    ] {
        let dir = tempfile::tempdir().unwrap();
        let (plan, written) = write_capture(dir.path(), format);
        let cap = CaptureDir::open(dir.path()).unwrap();
        assert_eq!(cap.manifest, written);
        assert_eq!(cap.manifest.format, FORMAT);
        assert_eq!(cap.manifest.medium, Some(Medium::new(0.85, 3.0)));
        assert_eq!(
            cap.manifest.frames[0].file,
            format!("frames/p03_s0_0.{}", format.extension())
        );
        let mut n = 0;
        for (k, item) in cap.frames().enumerate() {
            let (pattern, plane) = item.unwrap();
            assert_eq!(pattern, plan[k]);
            let expect = frame(k);
            let expect: Vec<f32> = match format {
                FrameFormat::Tiff32Float => expect.data,
                _ => expect.data.iter().map(|&v| quantized(v)).collect(),
            };
            assert_eq!(plane.data, expect, "{format} frame {k}");
            n += 1;
        }
        assert_eq!(n, plan.len());
        let truth = cap.read_truth().unwrap();
        assert_eq!(truth.len(), 1);
        assert_eq!(truth[0].0, 5.0);
        assert!(truth[0].1.data.iter().all(|&v| v == 0.25));
    }
}

#[test]
fn acquisition_fields_round_trip_and_dark_frames_are_not_patterns() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = CaptureWriter::create(dir.path(), W, H, FrameFormat::Tiff16).unwrap();
    let p = CheckerPattern {
        pitch_px: 5,
        shift_px: [2, 2],
    };
    let dark = FrameEntry {
        frame_id: Some(0),
        timestamp_ns: Some(1_700_000_000_000_000_001),
        exposure_us: Some(8000.25),
        kind: FrameKind::Dark,
        ..FrameEntry::new(
            CheckerPattern {
                pitch_px: 0,
                shift_px: [0, 0],
            },
            "",
        )
    };
    w.add_frame_entry(dark.clone(), &Plane::filled(W as usize, H as usize, 3.0))
        .unwrap();
    let pat = FrameEntry {
        frame_id: Some(1),
        timestamp_ns: Some(1_700_000_000_000_000_002),
        exposure_us: Some(0.1),
        ..FrameEntry::new(p, "frames/custom_name.tiff")
    };
    w.add_frame_entry(pat.clone(), &frame(0)).unwrap();
    let m = w.finish().unwrap();
    let cap = CaptureDir::open(dir.path()).unwrap();
    assert_eq!(cap.manifest, m);
    assert_eq!(cap.manifest.frames[0].kind, FrameKind::Dark);
    assert_eq!(cap.manifest.frames[0].exposure_us, Some(8000.25));
    assert_eq!(cap.manifest.frames[0].file, "frames/dark.tiff");
    assert_eq!(cap.manifest.frames[1], pat);
    // frames() yields only the pattern frame; read_frame reaches the dark one.
    let got: Vec<_> = cap.frames().map(|r| r.unwrap().0).collect();
    assert_eq!(got, vec![p]);
    assert_eq!(cap.read_frame(0).unwrap().data[0], 3.0);
    assert_eq!(
        cap.read_frame(2).unwrap_err().code(),
        "capture_no_such_frame"
    );
}

#[test]
fn repeated_patterns_get_distinct_files() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = CaptureWriter::create(dir.path(), W, H, FrameFormat::Png16).unwrap();
    let p = CheckerPattern {
        pitch_px: 3,
        shift_px: [-1, 0],
    };
    w.add_frame(p, &frame(0)).unwrap();
    w.add_frame(p, &frame(1)).unwrap();
    let m = w.finish().unwrap();
    assert_eq!(m.frames[0].file, "frames/p03_s-1_0.png");
    assert_eq!(m.frames[1].file, "frames/p03_s-1_0_2.png");
    let cap = CaptureDir::open(dir.path()).unwrap();
    let planes: Vec<_> = cap.frames().map(|r| r.unwrap().1).collect();
    assert_ne!(planes[0], planes[1]);
}

#[test]
fn dropped_writer_leaves_no_manifest_and_no_temp_files() {
    let dir = tempfile::tempdir().unwrap();
    {
        let mut w = CaptureWriter::create(dir.path(), W, H, FrameFormat::Tiff32Float).unwrap();
        w.add_frame(
            CheckerPattern {
                pitch_px: 3,
                shift_px: [0, 0],
            },
            &frame(0),
        )
        .unwrap();
        // Dropped without finish().
    }
    assert!(!dir.path().join(MANIFEST_FILE).exists());
    assert!(dir.path().join("frames/p03_s0_0.tiff").exists());
    let e = CaptureDir::open(dir.path()).unwrap_err();
    assert_eq!(e.code(), "capture_missing_file");
    assert!(e.to_string().contains("manifest.json"), "{e}");
    // No temp files anywhere.
    for sub in ["", "frames"] {
        for entry in std::fs::read_dir(dir.path().join(sub)).unwrap() {
            let name = entry.unwrap().file_name().into_string().unwrap();
            assert!(!name.contains(".tmp"), "{name}");
        }
    }
}

#[test]
fn writer_refuses_an_existing_capture_and_wrong_sizes() {
    let dir = tempfile::tempdir().unwrap();
    write_capture(dir.path(), FrameFormat::Tiff16);
    let e = CaptureWriter::create(dir.path(), W, H, FrameFormat::Tiff16).unwrap_err();
    assert_eq!(e.code(), "capture_already_exists");

    let dir = tempfile::tempdir().unwrap();
    let mut w = CaptureWriter::create(dir.path(), W, H, FrameFormat::Tiff16).unwrap();
    let e = w
        .add_frame(
            CheckerPattern {
                pitch_px: 3,
                shift_px: [0, 0],
            },
            &Plane::zeros(3, 3),
        )
        .unwrap_err();
    assert_eq!(e.code(), "capture_wrong_size");
    let e = w
        .add_frame_entry(
            FrameEntry::new(
                CheckerPattern {
                    pitch_px: 3,
                    shift_px: [0, 0],
                },
                "../escape.tiff",
            ),
            &frame(0),
        )
        .unwrap_err();
    assert_eq!(e.code(), "capture_invalid_input");
    assert!(!dir.path().parent().unwrap().join("escape.tiff").exists());
}

/// A capture whose manifest is edited by `edit` after writing.
fn edited(edit: impl FnOnce(&mut serde_json::Value)) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    write_capture(dir.path(), FrameFormat::Tiff32Float);
    let path = dir.path().join(MANIFEST_FILE);
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    dir
}

fn open_err(dir: &tempfile::TempDir) -> CaptureError {
    CaptureDir::open(dir.path()).unwrap_err()
}

fn first_read_err(dir: &tempfile::TempDir) -> CaptureError {
    let cap = CaptureDir::open(dir.path()).unwrap();
    cap.frames().find_map(|r| r.err()).expect("a frame fails")
}

#[test]
fn unknown_format_version_is_refused() {
    let dir = edited(|v| v["format"] = "lamina.capture/3".into());
    let e = open_err(&dir);
    assert_eq!(e.code(), "capture_unsupported_format");
    assert_eq!(
        e.to_string(),
        "unsupported capture format 'lamina.capture/3': this lamina reads lamina.capture/1 and lamina.capture/2"
    );
    assert!(!e.help().is_empty());
}

#[test]
fn unknown_manifest_fields_are_refused() {
    let dir = edited(|v| v["frame"] = serde_json::json!([]));
    let e = open_err(&dir);
    assert_eq!(e.code(), "capture_bad_manifest");
    assert!(e.to_string().contains("unknown field `frame`"), "{e}");
    let dir = edited(|v| v["frames"][0]["exposure"] = 3.into());
    assert!(
        open_err(&dir)
            .to_string()
            .contains("unknown field `exposure`")
    );
    let dir = edited(|v| v["medium"]["sigma"] = 3.into());
    assert!(open_err(&dir).to_string().contains("unknown field `sigma`"));
}

#[test]
fn path_traversal_is_refused() {
    for bad in ["../x.tiff", "/tmp/x.tiff", "frames/../../x.tiff"] {
        let dir = edited(|v| v["frames"][1]["file"] = bad.into());
        let e = open_err(&dir);
        assert_eq!(e.code(), "capture_bad_manifest", "{bad}");
        assert!(e.to_string().contains(bad), "{e}");
        let dir = edited(|v| v["truth"][0]["file"] = bad.into());
        assert_eq!(open_err(&dir).code(), "capture_bad_manifest", "truth {bad}");
    }
}

#[test]
fn missing_frame_names_the_file() {
    let dir = tempfile::tempdir().unwrap();
    write_capture(dir.path(), FrameFormat::Tiff16);
    std::fs::remove_file(dir.path().join("frames/p04_s1_1.tiff")).unwrap();
    let cap = CaptureDir::open(dir.path()).unwrap();
    let results: Vec<_> = cap.frames().collect();
    // Streaming: the frames before the missing one were read fine.
    assert!(results[..4].iter().all(|r| r.is_ok()));
    let e = results[4].as_ref().unwrap_err();
    assert_eq!(e.code(), "capture_missing_file");
    assert!(e.to_string().contains("frames/p04_s1_1.tiff"), "{e}");
}

#[test]
fn wrong_size_frame_names_the_file_and_both_sizes() {
    let dir = tempfile::tempdir().unwrap();
    write_capture(dir.path(), FrameFormat::Png16);
    lamina_capture::write_png_u16(&dir.path().join("frames/p03_s1_1.png"), &Plane::zeros(7, 5))
        .unwrap();
    let e = first_read_err(&dir);
    assert_eq!(e.code(), "capture_wrong_size");
    let msg = e.to_string();
    assert!(msg.contains("frames/p03_s1_1.png"), "{msg}");
    assert!(msg.contains("7x5") && msg.contains("12x9"), "{msg}");
    match e {
        CaptureError::WrongSize { expected, got, .. } => {
            assert_eq!((expected, got), ((12, 9), (7, 5)));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn unreadable_frame_names_the_file() {
    let dir = tempfile::tempdir().unwrap();
    write_capture(dir.path(), FrameFormat::Tiff32Float);
    std::fs::write(dir.path().join("frames/p03_s0_0.tiff"), b"not an image").unwrap();
    let e = first_read_err(&dir);
    assert_eq!(e.code(), "capture_unreadable_frame");
    assert!(e.to_string().contains("frames/p03_s0_0.tiff"), "{e}");
}

#[test]
fn missing_directory_names_the_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let e = CaptureDir::open(&dir.path().join("nope")).unwrap_err();
    assert_eq!(e.code(), "capture_missing_file");
    assert!(e.to_string().contains("nope/manifest.json"), "{e}");
}

#[test]
fn hand_written_capture_with_8_bit_frames_opens() {
    // A capture made by another tool: 8-bit PNG and 8-bit TIFF frames.
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("f")).unwrap();
    let raw: Vec<u8> = (0..(W * H)).map(|i| (i % 251) as u8).collect();
    image::GrayImage::from_raw(W, H, raw.clone())
        .unwrap()
        .save(dir.path().join("f/a.png"))
        .unwrap();
    let mut f = std::fs::File::create(dir.path().join("f/b.tif")).unwrap();
    tiff::encoder::TiffEncoder::new(&mut f)
        .unwrap()
        .write_image::<tiff::encoder::colortype::Gray8>(W, H, &raw)
        .unwrap();
    drop(f);
    let manifest = format!(
        r#"{{"format": "lamina.capture/1", "width": {W}, "height": {H}, "frames": [
            {{"pitch_px": 3, "shift_px": [0, 0], "file": "f/a.png"}},
            {{"pitch_px": 3, "shift_px": [1, 1], "file": "./f/b.tif", "frame_id": 7}}]}}"#
    );
    std::fs::write(dir.path().join(MANIFEST_FILE), manifest).unwrap();
    let cap = CaptureDir::open(dir.path()).unwrap();
    let expect: Vec<f32> = raw.iter().map(|&b| b as f32).collect();
    for r in cap.frames() {
        assert_eq!(r.unwrap().1.data, expect);
    }
}
