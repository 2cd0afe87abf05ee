//! The driver against a scripted controller: every byte on the wire.

use lamina_drivers::{DeviceRole, Stage, StageState};

use super::*;
use crate::error::grbl_error;
use crate::script::{ScriptedPort, Wire};

const WELCOME: &str = "Grbl 1.1h ['$' for help]";

fn info() -> DeviceInfo {
    DeviceInfo {
        role: DeviceRole::Stage,
        backend: "grbl".into(),
        id: "/dev/ttyUSB0".into(),
        vendor: None,
        model: None,
        serial: None,
    }
}

/// A 300 × 200 mm stage: 100 steps/mm, 3000 mm/min, 100 mm/s², homing
/// with 1 mm pull-off, soft and hard limits.
fn listing(soft_limits: bool) -> Vec<String> {
    let mut s = Settings::scanner_defaults();
    for (n, v) in [
        (100, 100.0),
        (101, 100.0),
        (110, 3000.0),
        (111, 3000.0),
        (120, 100.0),
        (121, 100.0),
        (130, 300.0),
        (131, 200.0),
        (132, 0.0),
        (24, 100.0),
        (25, 1000.0),
        (20, if soft_limits { 1.0 } else { 0.0 }),
    ] {
        s.set(n, v);
    }
    s.listing()
}

fn recv(line: &str) -> Wire {
    Wire::recv(line)
}
fn line(l: &str) -> Wire {
    Wire::line(l)
}
fn poll() -> Wire {
    Wire::byte(b'?')
}

fn opening(listing: Vec<String>) -> Vec<Wire> {
    let mut steps = vec![
        recv(""),
        recv(WELCOME),
        line("$$"),
        recv("[MSG:'$H'|'$X' to unlock]"),
    ];
    steps.extend(listing.iter().map(|l| recv(l)));
    steps.extend([
        recv("ok"),
        poll(),
        recv("<Alarm|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>"),
    ]);
    steps
}

fn homing() -> Vec<Wire> {
    vec![
        line("$H"),
        recv("ok"),
        poll(),
        recv("<Idle|MPos:-1.000,-1.000,0.000|FS:0,0>"),
    ]
}

fn stage(rest: Vec<Wire>) -> GrblStage<ScriptedPort> {
    stage_with(listing(true), rest)
}

fn stage_with(listing: Vec<String>, rest: Vec<Wire>) -> GrblStage<ScriptedPort> {
    let mut steps = opening(listing);
    steps.extend(rest);
    GrblStage::connect(ScriptedPort::new(steps), info(), GrblOptions::default()).unwrap()
}

fn done(s: &GrblStage<ScriptedPort>) {
    let port = s.transport();
    assert_eq!(port.mismatch(), None);
    assert!(port.remaining().is_empty(), "{:?}", port.remaining());
}

fn code(e: &DriverError) -> &'static str {
    e.code()
}

#[test]
fn opening_reads_the_welcome_settings_and_status_and_trusts_nothing() {
    let mut s = stage(vec![]);
    assert_eq!(s.welcome().firmware, Firmware::Grbl);
    assert_eq!(s.info().model.as_deref(), Some("Grbl 1.1h"));
    assert_eq!(s.config().max_travel_mm, [300.0, 200.0, 0.0]);
    assert_eq!(s.transport().wire_text(), "$$\n?");
    assert_eq!(s.untrusted(), Some(&Untrusted::NeverHomed));
    let limits = s.limits().unwrap();
    assert_eq!(limits.range_mm, [[0.0, 299.0], [0.0, 199.0]]);
    assert_eq!(limits.max_speed_mm_s, [50.0, 50.0]);
    assert_eq!(s.feed_mm_min(), 3000.0);
    // Never a blind move: refused before anything is sent.
    let e = s.move_to([10.0, 10.0]).unwrap_err();
    assert_eq!(code(&e), "stage_not_homed");
    assert!(
        e.to_string()
            .contains("not been homed since the port was opened"),
        "{e}"
    );
    assert_eq!(s.transport().wire_text(), "$$\n?");
    done(&s);
}

#[test]
fn home_then_move_is_one_jog_and_polls_until_idle() {
    let mut steps = homing();
    steps.extend([
        line("$J=G53 G90 X-290.000 Y-180.000 F3000"),
        recv("ok"),
        poll(),
        recv("<Jog|MPos:-150.000,-100.000,0.000|FS:3000,0>"),
        poll(),
        recv("<Jog|MPos:-280.000,-175.000,0.000|FS:900,0>"),
        poll(),
        recv("<Idle|MPos:-290.000,-180.000,0.000|FS:0,0>"),
    ]);
    let mut s = stage(steps);
    let home = s.home().unwrap();
    assert_eq!(home.xy_mm, [299.0, 199.0]);
    assert!(home.homed);
    let p = s.move_to([10.0, 20.0]).unwrap();
    assert_eq!(p.xy_mm, [10.0, 20.0]);
    assert!(p.homed);
    assert_eq!(
        s.transport().wire_text(),
        "$$\n?$H\n?$J=G53 G90 X-290.000 Y-180.000 F3000\n???"
    );
    done(&s);
}

#[test]
fn the_reported_position_is_returned_and_must_be_within_one_step() {
    let mut steps = homing();
    steps.extend([
        line("$J=G53 G90 X-290.000 Y-180.000 F3000"),
        recv("ok"),
        poll(),
        // 0.01 mm (one step) off: accepted, and reported as it is.
        recv("<Idle|MPos:-289.990,-180.000,0.000|FS:0,0>"),
        line("$J=G53 G90 X-200.000 Y-100.000 F3000"),
        recv("ok"),
        poll(),
        recv("<Idle|MPos:-150.000,-100.000,0.000|FS:0,0>"),
    ]);
    let mut s = stage(steps);
    s.home().unwrap();
    let p = s.move_to([10.0, 20.0]).unwrap();
    assert!((p.xy_mm[0] - 10.01).abs() < 1e-9, "{p:?}");
    let e = s.move_to([100.0, 100.0]).unwrap_err();
    assert_eq!(code(&e), "stage_position_mismatch");
    assert!(
        e.to_string()
            .contains("stopped at (150.000, 100.000) mm, not at the target (100.000, 100.000)"),
        "{e}"
    );
    // The count is still GRBL's: the stage stays homed.
    assert!(s.untrusted().is_none());
    done(&s);
}

#[test]
fn a_target_beyond_the_travel_is_grbl_error_15_a_soft_limit() {
    let mut steps = homing();
    steps.extend([
        line("$J=G53 G90 X-305.000 Y-190.000 F3000"),
        recv("error:15"),
    ]);
    let mut s = stage(steps);
    s.home().unwrap();
    let e = s.move_to([-5.0, 10.0]).unwrap_err();
    assert_eq!(code(&e), "stage_soft_limit");
    assert!(e.to_string().contains("GRBL answered error:15"), "{e}");
    assert!(matches!(
        grbl_error(&e),
        Some(GrblError::SoftLimit {
            refused_by: RefusedBy::Firmware,
            ..
        })
    ));
    // Within the travel but on the home switch: refused here, not sent.
    let e = s.move_to([299.5, 10.0]).unwrap_err();
    assert_eq!(code(&e), "stage_soft_limit");
    assert!(e.to_string().contains("not sent"), "{e}");
    let e = s.move_to([f64::NAN, 10.0]).unwrap_err();
    assert_eq!(e.code(), "device_invalid_setting");
    done(&s);
}

#[test]
fn without_grbl_soft_limits_lamina_checks_the_travel_itself() {
    let mut s = stage_with(listing(false), homing());
    s.home().unwrap();
    let before = s.transport().wire();
    let e = s.move_to([-5.0, 10.0]).unwrap_err();
    assert_eq!(code(&e), "stage_soft_limit");
    assert!(matches!(
        grbl_error(&e),
        Some(GrblError::SoftLimit { refused_by: RefusedBy::Lamina, reachable_mm, .. })
            if *reachable_mm == [[0.0, 299.0], [0.0, 199.0]]
    ));
    assert_eq!(s.transport().wire(), before);
    done(&s);
}

#[test]
fn a_hard_limit_mid_move_is_stage_alarm_and_home_resets_first() {
    let mut steps = homing();
    steps.extend([
        line("$J=G53 G90 X-290.000 Y-180.000 F3000"),
        recv("ok"),
        poll(),
        recv("<Jog|MPos:-150.000,-100.000,0.000|FS:3000,0>"),
        poll(),
        recv("ALARM:1"),
        recv("[MSG:Reset to continue]"),
        // home(): a soft reset first, the welcome, then $H.
        Wire::byte(0x18),
        recv(""),
        recv(WELCOME),
        line("$H"),
        recv("[MSG:'$H'|'$X' to unlock]"),
        recv("ok"),
        poll(),
        recv("<Idle|MPos:-1.000,-1.000,0.000|FS:0,0>"),
    ]);
    let mut s = stage(steps);
    s.home().unwrap();
    let e = s.move_to([10.0, 20.0]).unwrap_err();
    assert_eq!(code(&e), "stage_alarm");
    assert!(e.to_string().contains("ALARM:1 (hard limit"), "{e}");
    assert!(e.help().contains("home the stage"), "{}", e.help());
    // Deaf until reset: no `?` is sent, the last position is reported.
    let p = s.position().unwrap();
    assert!(!p.homed);
    assert_eq!(p.xy_mm, [150.0, 100.0]);
    let status = s.status().unwrap();
    assert_eq!(status.state, StageState::Alarm);
    assert!(status.alarm.unwrap().starts_with("ALARM:1"));
    let e = s.move_to([10.0, 20.0]).unwrap_err();
    assert_eq!(code(&e), "stage_not_homed");
    assert!(e.to_string().contains("ALARM:1"), "{e}");
    let p = s.home().unwrap();
    assert!(p.homed);
    assert!(s.untrusted().is_none());
    assert!(
        s.transport().wire_text().ends_with("??\\x18$H\n?"),
        "{}",
        s.transport().wire_text()
    );
    done(&s);
}

#[test]
fn a_welcome_mid_move_is_a_reset_and_the_next_move_is_refused() {
    let mut steps = homing();
    steps.extend([
        line("$J=G53 G90 X-290.000 Y-180.000 F3000"),
        recv("ok"),
        poll(),
        recv("<Jog|MPos:-150.000,-100.000,0.000|FS:3000,0>"),
        poll(),
        recv(""),
        recv(WELCOME),
        recv("[MSG:'$H'|'$X' to unlock]"),
    ]);
    let mut s = stage(steps);
    s.home().unwrap();
    let e = s.move_to([10.0, 20.0]).unwrap_err();
    assert_eq!(code(&e), "stage_reset");
    assert!(e.to_string().contains("reset during move"), "{e}");
    let e = s.move_to([10.0, 20.0]).unwrap_err();
    assert_eq!(code(&e), "stage_not_homed");
    assert!(e.to_string().contains("reset unasked"), "{e}");
    done(&s);
}

#[test]
fn a_reset_between_moves_is_seen_before_the_next_move_is_sent() {
    let mut steps = homing();
    steps.extend([recv(""), recv(WELCOME)]);
    let mut s = stage(steps);
    s.home().unwrap();
    let before = s.transport().wire();
    let e = s.move_to([10.0, 20.0]).unwrap_err();
    assert_eq!(code(&e), "stage_not_homed");
    assert_eq!(s.transport().wire(), before);
    done(&s);
}

#[test]
fn a_path_is_streamed_by_character_counting() {
    let targets = [
        [10.0, 20.0],
        [20.0, 20.0],
        [30.0, 20.0],
        [40.0, 20.0],
        [50.0, 20.0],
    ];
    let lines: Vec<String> = targets
        .iter()
        .map(|t| jog_line([t[0] - 300.0, t[1] - 200.0], 3000.0))
        .collect();
    assert!(lines.iter().all(|l| l.len() + 1 == 37));
    // 3 × 37 = 111 bytes fit GRBL's buffer (127), a fourth does not: each
    // further line waits for an `ok`.
    let mut steps = homing();
    steps.extend([
        line(&lines[0]),
        line(&lines[1]),
        line(&lines[2]),
        recv("ok"),
        line(&lines[3]),
        recv("ok"),
        line(&lines[4]),
        recv("ok"),
        recv("ok"),
        recv("ok"),
        poll(),
        recv("<Idle|MPos:-250.000,-180.000,0.000|FS:0,0>"),
    ]);
    let mut s = stage(steps);
    s.home().unwrap();
    let p = s.move_path(&targets).unwrap();
    assert_eq!(p.xy_mm, [50.0, 20.0]);
    done(&s);
}

#[test]
fn a_refused_waypoint_stops_the_path() {
    let lines: Vec<String> = [[10.0, 20.0], [-5.0, 20.0]]
        .iter()
        .map(|t| jog_line([t[0] - 300.0, t[1] - 200.0], 3000.0))
        .collect();
    let mut steps = homing();
    steps.extend([
        line(&lines[0]),
        line(&lines[1]),
        recv("ok"),
        recv("error:15"),
        // The first jog is moving: cancelled, then Idle.
        Wire::byte(0x85),
        poll(),
        recv("<Idle|MPos:-200.000,-190.000,0.000|FS:0,0>"),
    ]);
    let mut s = stage(steps);
    s.home().unwrap();
    let e = s.move_path(&[[10.0, 20.0], [-5.0, 20.0]]).unwrap_err();
    assert_eq!(code(&e), "stage_soft_limit");
    assert!(e.to_string().contains("(-5.000, 20.000)"), "{e}");
    done(&s);
}

#[test]
fn a_controller_that_stops_answering_times_out_and_jogs_are_cancelled() {
    let mut steps = homing();
    steps.extend([
        line("$J=G53 G90 X-290.000 Y-180.000 F3000"),
        recv("ok"),
        poll(),
        poll(),
        poll(),
        poll(),
        poll(),
        Wire::byte(0x85),
    ]);
    let mut s = stage(steps);
    s.home().unwrap();
    let e = s.move_to([10.0, 20.0]).unwrap_err();
    assert_eq!(e.code(), "device_timeout");
    assert!(
        e.to_string().contains("status report timed out after 1s"),
        "{e}"
    );
    done(&s);
}

#[test]
fn a_closed_port_is_disconnected() {
    let mut steps = homing();
    steps.extend([line("$J=G53 G90 X-290.000 Y-180.000 F3000"), Wire::HangUp]);
    let mut s = stage(steps);
    s.home().unwrap();
    let e = s.move_to([10.0, 20.0]).unwrap_err();
    assert_eq!(e.code(), "device_disconnected");
    assert_eq!(s.position().unwrap_err().code(), "device_disconnected");
}

#[test]
fn a_failed_homing_cycle_is_an_alarm_with_its_meaning() {
    let steps = vec![
        line("$H"),
        recv("ALARM:9"),
        recv("ok"),
        recv(""),
        recv(WELCOME),
        recv("[MSG:'$H'|'$X' to unlock]"),
        line("$H"),
        recv("error:5"),
    ];
    let mut s = stage(steps);
    let e = s.home().unwrap_err();
    assert_eq!(code(&e), "stage_alarm");
    assert!(
        e.to_string().contains(
            "ALARM:9 (homing fail: no limit switch found within the search distance) during homing"
        ),
        "{e}"
    );
    assert!(e.help().contains("$130"), "{}", e.help());
    // GRBL's own reset after the failure is expected, not a silent reset.
    let e = s.move_to([1.0, 1.0]).unwrap_err();
    assert!(e.to_string().contains("ALARM:9"), "{e}");
    let e = s.home().unwrap_err();
    assert_eq!(code(&e), "stage_homing_disabled");
    assert!(e.help().contains("$22=1"));
    done(&s);
}

#[test]
fn an_over_long_line_is_refused_before_sending() {
    let mut s = stage(vec![
        line("$1=255"),
        recv("ok"),
        line("$X"),
        recv("error:9"),
    ]);
    let long = format!("$J=G53 G90 X{}", "1".repeat(80));
    let e = s.send_command(&long).unwrap_err();
    assert_eq!(code(&e), "stage_command_rejected");
    assert!(e.to_string().contains("not sent"), "{e}");
    let e = s.send_command("G0 X1 ?").unwrap_err();
    assert_eq!(e.code(), "device_invalid_setting");
    s.send_command("$1=255").unwrap();
    let e = s.send_command("$X").unwrap_err();
    assert_eq!(code(&e), "stage_locked");
    assert!(
        e.to_string().contains("error:9 (G-code is locked out"),
        "{e}"
    );
    done(&s);
}

#[test]
fn no_welcome_after_opening_gets_a_soft_reset() {
    let mut steps = vec![
        Wire::byte(0x18),
        recv(""),
        recv("GrblHAL 1.1f ['$' or '$HELP' for help]"),
    ];
    steps.extend(opening(listing(true)).into_iter().skip(2));
    let s = GrblStage::connect(ScriptedPort::new(steps), info(), GrblOptions::default()).unwrap();
    assert_eq!(s.welcome().firmware, Firmware::GrblHal);
    assert_eq!(s.transport().wire_text(), "\\x18$$\n?");
    done(&s);

    let e = GrblStage::connect(
        ScriptedPort::new([recv("Grbl 0.9j ['$' for help]")]),
        info(),
        GrblOptions::default(),
    )
    .unwrap_err();
    assert_eq!(e.code(), "device_unsupported");
    assert!(e.to_string().contains("Grbl 0.9j"), "{e}");
}

#[test]
fn settings_lamina_cannot_use_are_refused_at_open() {
    let mut listing = listing(true);
    listing.retain(|l| !l.starts_with("$131="));
    let steps: Vec<Wire> = opening(listing)
        .into_iter()
        .take_while(|w| *w != poll())
        .collect();
    let e =
        GrblStage::connect(ScriptedPort::new(steps), info(), GrblOptions::default()).unwrap_err();
    assert_eq!(code(&e), "stage_settings");
    assert!(e.to_string().contains("lacks $131"), "{e}");
}

#[test]
fn work_positions_are_turned_into_machine_positions_with_the_offset() {
    let steps = vec![
        line("$H"),
        recv("ok"),
        poll(),
        recv("<Idle|WPos:9.000,9.000,0.000|FS:0,0|WCO:-10.000,-10.000,0.000>"),
        poll(),
        recv("<Idle|WPos:5.000,5.000,0.000|FS:0,0>"),
    ];
    let mut s = stage(steps);
    assert_eq!(s.home().unwrap().xy_mm, [299.0, 199.0]);
    assert_eq!(s.position().unwrap().xy_mm, [295.0, 195.0]);
    done(&s);
}

#[test]
fn stop_cancels_jogs_and_status_reports_switches() {
    let mut s = stage(vec![
        Wire::byte(0x85),
        poll(),
        recv("<Jog|MPos:-10.000,-10.000,0.000|FS:100,0>"),
        poll(),
        recv("<Idle|MPos:-10.500,-10.000,0.000|FS:0,0>"),
        poll(),
        recv("<Alarm|MPos:0.000,0.000,0.000|FS:0,0|Pn:XY>"),
    ]);
    s.stop().unwrap();
    let status = s.status().unwrap();
    assert_eq!(status.state, StageState::Alarm);
    assert_eq!(status.switches, ["X", "Y"]);
    assert!(!status.position.homed);
    done(&s);
}

#[test]
fn move_timeouts_follow_the_planned_motion() {
    let s = stage(vec![]);
    // From (0, 0) machine to (-290, -180): 341 mm at the feed, 50 mm/s
    // along the line, accelerating at 100 mm/s² / (290 / 341) on x.
    let t = s.move_timeout(&[[10.0, 20.0]]);
    let length = 290f64.hypot(180.0);
    let planned = length / 50.0 + 50.0 / (100.0 * length / 290.0);
    let want = planned * 1.5 + 2.0 + 0.4;
    assert!((t.as_secs_f64() - want).abs() < 0.01, "{t:?} vs {want}");
}
