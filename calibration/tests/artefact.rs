//! Artefacts: written atomically, read back equal, and rejected with a clear
//! error when corrupt (bad JSON, unknown format, checksum) or made on
//! another rig or at other resolutions.

use lamina_calibration::artefact::{AlignmentRecord, MAP_FILE, list};
use lamina_calibration::{
    AlignmentFit, Artefact, ArtefactKind, CodeOptions, DecodeStats, FitOptions, Interpolation,
    ProjectorMap, ResidualStats, RigIdentity,
};

fn rig() -> RigIdentity {
    RigIdentity {
        kind: "mock".into(),
        devices: vec!["mock:projector".into(), "mock:camera".into()],
        camera: [40, 30],
        projector: [32, 24],
    }
}

fn save(root: &std::path::Path, created: &str) -> (Artefact, ProjectorMap) {
    let fit = AlignmentFit::nominal((40, 30), (32, 24));
    let map = ProjectorMap::from_fit(&fit, None);
    let mut a = Artefact::new(ArtefactKind::Align, created, "lamina test", rig());
    a.alignment = Some(AlignmentRecord {
        code: CodeOptions::default(),
        fit_options: FitOptions::default(),
        fit,
        residuals: ResidualStats::default(),
        decode: DecodeStats::default(),
        projector_pixels_valid: map.valid_count(),
        interpolation: Interpolation::Inverse,
    });
    a.save(root, &[(MAP_FILE, &map.to_bytes())]).unwrap();
    (a, map)
}

#[test]
fn round_trip_and_listing() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, map) = save(tmp.path(), "2026-03-01T14:05:09.042Z");
    assert!(a.id.starts_with("align-20260301T140509Z-"), "{}", a.id);
    let dir = tmp.path().join(&a.id);
    let back = Artefact::load(&dir).unwrap();
    assert_eq!(back, a);
    back.check_rig(&rig()).unwrap();
    assert_eq!(back.projector_map(&dir).unwrap().coords, map.coords);
    let (b, _) = save(tmp.path(), "2026-03-02T08:00:00.000Z");
    let ids: Vec<String> = list(tmp.path())
        .into_iter()
        .map(|(_, r)| r.unwrap().id)
        .collect();
    assert_eq!(ids, [b.id, a.id], "newest first");
    assert!(
        !tmp.path().read_dir().unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with(".tmp"))
    );
}

#[test]
fn corrupt_and_mismatched_artefacts_are_rejected_clearly() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, _) = save(tmp.path(), "2026-03-01T14:05:09.042Z");
    let dir = tmp.path().join(&a.id);
    // Another camera resolution, another device.
    let other = RigIdentity {
        camera: [1280, 1024],
        ..rig()
    };
    let e = a.check_rig(&other).unwrap_err();
    assert_eq!(e.code(), "calibration_mismatch");
    assert!(
        e.to_string().contains("40x30") && e.to_string().contains("1280x1024"),
        "{e}"
    );
    let other = RigIdentity {
        devices: vec!["mock:projector".into(), "aravis:cam-7".into()],
        ..rig()
    };
    assert!(
        a.check_rig(&other)
            .unwrap_err()
            .to_string()
            .contains("aravis:cam-7")
    );
    // A flipped byte in the map.
    let map = dir.join(MAP_FILE);
    let mut bytes = std::fs::read(&map).unwrap();
    bytes[10] ^= 1;
    std::fs::write(&map, &bytes).unwrap();
    let e = Artefact::load(&dir).unwrap_err();
    assert_eq!(e.code(), "calibration_corrupt");
    assert!(e.to_string().contains("SHA-256"), "{e}");
    bytes[10] ^= 1;
    std::fs::write(&map, &bytes).unwrap();
    Artefact::load(&dir).unwrap();
    // Another format version; then not JSON at all.
    let json = dir.join("calibration.json");
    let text = std::fs::read_to_string(&json).unwrap();
    std::fs::write(
        &json,
        text.replace("lamina.calibration/1", "lamina.calibration/9"),
    )
    .unwrap();
    let e = Artefact::load(&dir).unwrap_err();
    assert!(e.to_string().contains("lamina.calibration/9"), "{e}");
    std::fs::write(&json, "{ not json").unwrap();
    assert_eq!(
        Artefact::load(&dir).unwrap_err().code(),
        "calibration_corrupt"
    );
    assert!(!e.help().is_empty());
}
