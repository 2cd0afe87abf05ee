//! Each injected fault does what its documentation says.

use crate::common;

use std::time::Duration;

use common::*;
use lamina_drivers::{CameraConfig, TriggerMode};

/// The noiseless counts the camera gives for `pattern` at 1 ms.
fn expected(rig: &lamina_mock_hw::MockRig, pattern: &lamina_drivers::Pattern) -> Vec<u16> {
    adu(&rig.render(pattern).unwrap(), 1_000, 1.0)
}

#[test]
fn drop_loses_the_frame_and_leaves_a_counter_gap() {
    let rig = rig(false, "drop@2");
    let (mut p, mut c) = open(&rig, 1_000);
    for i in 0..2 {
        assert_eq!(
            shot(p.as_mut(), c.as_mut(), &checker(3, i)).frame_id,
            i as u64
        );
    }
    p.show(&checker(4, 0), T).unwrap();
    c.trigger().unwrap();
    assert_eq!(c.grab(T).unwrap_err().code(), "device_timeout");
    let f = shot(p.as_mut(), c.as_mut(), &checker(5, 0));
    assert_eq!(f.frame_id, 3, "a gap of one");
    assert_eq!(f.pixels, expected(&rig, &checker(5, 0)));
    // Fires once.
    assert_eq!(shot(p.as_mut(), c.as_mut(), &checker(6, 0)).frame_id, 4);
}

#[test]
fn stale_delivers_the_previous_pattern() {
    let rig = rig(false, "stale@2");
    let (mut p, mut c) = open(&rig, 1_000);
    let patterns: Vec<_> = (0..4).map(|i| checker(3 + i, 0)).collect();
    let frames: Vec<_> = patterns
        .iter()
        .map(|pat| shot(p.as_mut(), c.as_mut(), pat))
        .collect();
    let ids: Vec<u64> = frames.iter().map(|f| f.frame_id).collect();
    assert_eq!(ids, [0, 1, 2, 3], "normal counter");
    assert_eq!(frames[1].pixels, expected(&rig, &patterns[1]));
    assert_eq!(frames[2].pixels, expected(&rig, &patterns[1]), "lagged");
    assert_ne!(frames[2].pixels, expected(&rig, &patterns[2]));
    assert_eq!(frames[3].pixels, expected(&rig, &patterns[3]));
}

#[test]
fn timeout_holds_the_frame_back_until_the_next_trigger() {
    let rig = rig(false, "timeout@1");
    let (mut p, mut c) = open(&rig, 1_000);
    let (a, b, d) = (checker(3, 0), checker(4, 0), checker(5, 0));
    assert_eq!(shot(p.as_mut(), c.as_mut(), &a).frame_id, 0);
    p.show(&b, T).unwrap();
    c.trigger().unwrap();
    // Late: not there within the timeout, however long it is.
    assert_eq!(c.grab(T).unwrap_err().code(), "device_timeout");
    assert_eq!(
        c.grab(Duration::from_secs(3600)).unwrap_err().code(),
        "device_timeout"
    );
    p.show(&d, T).unwrap();
    c.trigger().unwrap();
    let late = c.grab(T).unwrap();
    assert_eq!(late.frame_id, 1);
    assert_eq!(late.pixels, expected(&rig, &b), "the old frame");
    let now = c.grab(T).unwrap();
    assert_eq!(now.frame_id, 2);
    assert_eq!(now.pixels, expected(&rig, &d));
    assert!(now.timestamp_ns > late.timestamp_ns);
}

#[test]
fn disconnect_persists_for_every_camera_call() {
    let rig = rig(false, "disconnect@2");
    let (mut p, mut c) = open(&rig, 1_000);
    for _ in 0..2 {
        shot(p.as_mut(), c.as_mut(), &checker(3, 0));
    }
    assert_eq!(c.trigger().unwrap_err().code(), "device_disconnected");
    assert_eq!(c.grab(T).unwrap_err().code(), "device_disconnected");
    assert_eq!(
        c.configure(&CameraConfig::default()).unwrap_err().code(),
        "device_disconnected"
    );
    assert_eq!(
        c.start(TriggerMode::Software).unwrap_err().code(),
        "device_disconnected"
    );
    assert_eq!(c.stop().unwrap_err().code(), "device_disconnected");
    let mut again = rig.camera();
    assert_eq!(
        again.start(TriggerMode::Software).unwrap_err().code(),
        "device_disconnected"
    );
    // The other devices are fine.
    p.show(&checker(3, 0), T).unwrap();
}

#[test]
fn ignored_trigger_exposes_nothing() {
    let rig = rig(false, "ignore-trigger@1");
    let (mut p, mut c) = open(&rig, 1_000);
    assert_eq!(shot(p.as_mut(), c.as_mut(), &checker(3, 0)).frame_id, 0);
    p.show(&checker(4, 0), T).unwrap();
    c.trigger().unwrap();
    assert_eq!(c.grab(T).unwrap_err().code(), "device_timeout");
    let f = shot(p.as_mut(), c.as_mut(), &checker(5, 0));
    assert_eq!(
        f.frame_id, 1,
        "no counter increment for the ignored trigger"
    );
    assert_eq!(f.pixels, expected(&rig, &checker(5, 0)));
    assert_eq!(rig.exposure_requests(), 3);
}

#[test]
fn slow_makes_readout_twenty_times_longer_from_then_on() {
    let rig = rig(false, "slow@1");
    let (mut p, mut c) = open(&rig, 1_000);
    // Exposure 1 ms + readout 5 ms fits 50 ms; 1 ms + 100 ms does not.
    let short = Duration::from_millis(50);
    p.show(&checker(3, 0), T).unwrap();
    c.trigger().unwrap();
    let f0 = c.grab(short).unwrap();
    for id in 1..3 {
        p.show(&checker(3, 0), T).unwrap();
        let t0 = rig.clock_ns();
        c.trigger().unwrap();
        assert_eq!(c.grab(short).unwrap_err().code(), "device_timeout");
        let f = c.grab(T).unwrap();
        assert_eq!(f.frame_id, id);
        assert_eq!(f.timestamp_ns, t0);
        assert_eq!(rig.clock_ns(), t0 + 101_000_000);
    }
    assert_eq!(f0.frame_id, 0);
}

/// `counts` (a 32×24 frame) moved right by [`FaultKind::SHIFT_PX`]
/// columns, what it uncovers dark.
fn moved_right(counts: &[u16]) -> Vec<u16> {
    let s = lamina_mock_hw::FaultKind::SHIFT_PX as usize;
    (0..counts.len())
        .map(|i| {
            let x = i % 32;
            if x < s { 0 } else { counts[i - s] }
        })
        .collect()
}

#[test]
fn shift_moves_the_image_by_shift_px_columns_from_then_on() {
    let rig = rig(false, "shift@2");
    let (mut p, mut c) = open(&rig, 1_000);
    let patterns: Vec<_> = (0..4).map(|i| checker(3 + i, 0)).collect();
    let frames: Vec<_> = patterns
        .iter()
        .map(|pat| shot(p.as_mut(), c.as_mut(), pat))
        .collect();
    let ids: Vec<u64> = frames.iter().map(|f| f.frame_id).collect();
    assert_eq!(ids, [0, 1, 2, 3], "normal counter");
    for k in 0..2 {
        assert_eq!(frames[k].pixels, expected(&rig, &patterns[k]), "frame {k}");
    }
    // From exposure 2 on, every frame is the rendering moved 3 px right.
    for k in 2..4 {
        let want = expected(&rig, &patterns[k]);
        assert_ne!(frames[k].pixels, want, "frame {k}");
        assert_eq!(frames[k].pixels, moved_right(&want), "frame {k}");
    }
    // The same pattern before and after: the content moved by the shift.
    let after = shot(p.as_mut(), c.as_mut(), &patterns[0]);
    assert_eq!(after.pixels, moved_right(&frames[0].pixels));
    // It persists across re-opening the camera, and the ground truth
    // knows it.
    let (mut p, mut c) = open(&rig, 1_000);
    let again = shot(p.as_mut(), c.as_mut(), &patterns[1]);
    assert_eq!(again.pixels, moved_right(&frames[1].pixels));
    assert_eq!(rig.camera_moved(), [3.0, 0.0]);
    assert_eq!(rig.camera_to_projector(10.5, 4.5), [7.5, 4.5]);
}

#[test]
fn faults_count_rig_exposures_across_reopening() {
    let rig = rig(false, "drop@1");
    let (mut p, mut c) = open(&rig, 1_000);
    shot(p.as_mut(), c.as_mut(), &checker(3, 0));
    let (_, mut c2) = open(&rig, 1_000);
    c2.trigger().unwrap();
    assert_eq!(c2.grab(T).unwrap_err().code(), "device_timeout");
}
