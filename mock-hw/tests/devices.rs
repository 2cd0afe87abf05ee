//! Stage limits and homing, the trigger board, and the factory's selectors.

use crate::common;

use common::*;
use lamina_drivers::{
    CameraFactory, DeviceRole, Pattern, ProjectorFactory, ReferenceFactory, Selector, StageFactory,
    TriggerFactory,
};
use lamina_mock_hw::{MockFactory, REFERENCE_ALBEDO, StageModel};

#[test]
fn the_stage_must_be_homed_and_stays_within_travel() {
    let rig = rig(false, "");
    let mut s = rig.stage();
    let p0 = s.position().unwrap();
    assert!(!p0.homed);
    assert_eq!(p0.xy_mm, StageModel::default().power_on_mm());
    assert_eq!(
        s.move_to([10.0, 10.0]).unwrap_err().code(),
        "device_invalid_state"
    );
    let t0 = rig.clock_ns();
    let h = s.home().unwrap();
    assert!(h.homed);
    assert_eq!(h.xy_mm, [0.0, 0.0]);
    // From the middle (150, 150) at 50 mm/s: 3 s.
    assert_eq!(rig.clock_ns() - t0, 3_000_000_000);
    let t1 = rig.clock_ns();
    let m = s.move_to([100.0, 25.0]).unwrap();
    assert_eq!(m.xy_mm, [100.0, 25.0]);
    assert_eq!(rig.clock_ns() - t1, 2_000_000_000);
    for bad in [
        [301.0, 0.0],
        [0.0, -0.1],
        [f64::NAN, 1.0],
        [1.0, f64::INFINITY],
    ] {
        assert_eq!(
            s.move_to(bad).unwrap_err().code(),
            "device_invalid_setting",
            "{bad:?}"
        );
    }
    assert_eq!(s.move_to([300.0, 300.0]).unwrap().xy_mm, [300.0, 300.0]);
    // Re-opened, it is where it was.
    assert_eq!(rig.stage().position().unwrap().xy_mm, [300.0, 300.0]);
}

#[test]
fn the_trigger_board_counts_pulses() {
    let rig = rig(false, "");
    let mut t = rig.trigger();
    assert_eq!(t.count().unwrap(), 0);
    assert_eq!(t.fire(T).unwrap(), 1);
    assert_eq!(t.fire(T).unwrap(), 2);
    assert_eq!(t.count().unwrap(), 2);
    assert!(t.configure(T, std::time::Duration::ZERO).is_err());
    assert!(t.configure(std::time::Duration::from_secs(11), T).is_err());
}

#[test]
fn the_factory_lists_and_opens_by_selector() {
    let f = MockFactory::new(rig(false, ""));
    for (role, list) in [
        (DeviceRole::Projector, ProjectorFactory::list(&f).unwrap()),
        (DeviceRole::Camera, CameraFactory::list(&f).unwrap()),
        (DeviceRole::Stage, StageFactory::list(&f).unwrap()),
        (DeviceRole::Trigger, TriggerFactory::list(&f).unwrap()),
        (DeviceRole::Reference, ReferenceFactory::list(&f).unwrap()),
    ] {
        assert_eq!(list.len(), 1);
        let i = &list[0];
        assert_eq!((i.role, i.backend.as_str()), (role, "mock"));
        assert_eq!(i.vendor.as_deref(), Some("lamina"));
        assert_eq!(
            i.model.as_deref(),
            Some(format!("mock {}", role.as_str()).as_str())
        );
    }
    assert_eq!(ProjectorFactory::backend(&f), "mock");
    let mock: Selector = "mock".parse().unwrap();
    let p = ProjectorFactory::open(&f, &mock).unwrap();
    assert_eq!(p.resolution(), (32, 24));
    assert_eq!(p.info().role, DeviceRole::Projector);
    let by_id: Selector = "mock:id=0".parse().unwrap();
    assert_eq!(
        CameraFactory::open(&f, &by_id).unwrap().info().role,
        DeviceRole::Camera
    );
    let by_model: Selector = "mock:model=mock stage".parse().unwrap();
    assert!(StageFactory::open(&f, &by_model).is_ok());
    assert!(TriggerFactory::open(&f, &mock).is_ok());
    assert!(ReferenceFactory::open(&f, &mock).is_ok());
    for (sel, code) in [
        ("mock:id=7", "device_not_found"),
        ("aravis", "device_not_found"),
        ("mock:model=mock camera", "device_not_found"),
        ("mock:ip=10.0.0.1", "device_bad_selector"),
    ] {
        let s: Selector = sel.parse().unwrap();
        let e = StageFactory::open(&f, &s).err().unwrap();
        assert_eq!(e.code(), code, "{sel}");
    }
    let s: Selector = "mock:id=7".parse().unwrap();
    let e = CameraFactory::open(&f, &s).err().unwrap();
    assert!(e.to_string().contains("camera") && e.to_string().contains("mock:id=7"));
}

#[test]
fn devices_are_send() {
    fn send<T: Send>(_: &T) {}
    let rig = rig(false, "");
    send(&rig.camera());
    send(&rig.projector());
    send(&rig.stage());
    send(&rig.trigger());
    send(&rig.reference());
    send(&rig);
}

#[test]
fn the_reference_target_covers_the_scene_and_hides_its_truth() {
    let rig = rig(false, "");
    let (mut p, mut c) = open(&rig, 10_000);
    // Looking at the scene, the camera reports its medium and layers.
    let known = c.known_scene().expect("the mock camera knows its scene");
    assert_eq!(known.medium.q, rig.scene().medium.q);
    assert_eq!(known.medium.sigma_per_px, rig.scene().medium.sigma_per_px);
    assert_eq!(known.medium.psf_radius_px, 8);
    assert_eq!(known.layers.len(), rig.truth().len());
    for (k, t) in known.layers.iter().zip(rig.truth()) {
        assert_eq!(k.depth_t, t.depth_t);
        assert_eq!((k.width, k.height), (32, 24));
        assert_eq!(k.radiance, t.radiance.data);
    }
    let scene_frame = shot(p.as_mut(), c.as_mut(), &Pattern::White);
    let mut reference = rig.reference();
    assert_eq!(reference.info().role, DeviceRole::Reference);
    reference.insert(T).unwrap();
    // Under full white the tile is flat: albedo × illumination, every pixel.
    let white = shot(p.as_mut(), c.as_mut(), &Pattern::White);
    let expected = adu(
        &lamina_solver::Plane::filled(32, 24, REFERENCE_ALBEDO),
        10_000,
        1.0,
    );
    assert_eq!(white.pixels, expected);
    assert_ne!(white.pixels, scene_frame.pixels);
    assert!(c.known_scene().is_none(), "no ground truth of a white tile");
    reference.retract(T).unwrap();
    assert_eq!(
        shot(p.as_mut(), c.as_mut(), &Pattern::White).pixels,
        scene_frame.pixels
    );
    assert!(c.known_scene().is_some());
}
