//! The real driver, opened by path through the factory, against the
//! simulated GRBL on a pseudo-terminal pair: the bytes cross a real tty,
//! and every fault is the simulator's, at a move the test names.

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use lamina_driver_grbl::{
    Fault, GrblError, GrblSimulator, GrblStageFactory, JOG_CANCEL, Settings, SimConfig, SimState,
    Untrusted, grbl_error,
};
use lamina_drivers::{DriverError, Stage, StageFactory, StageState};

/// A 300 × 200 mm stage (no Z) that moves at 100 mm/s with 500 mm/s²,
/// homes at 50 mm/s; 250 steps/mm; simulated 100 times faster than real.
fn fast(faults: Vec<Fault>) -> SimConfig {
    let mut s = Settings::scanner_defaults();
    for (n, v) in [
        (110, 6000.0),
        (111, 6000.0),
        (120, 500.0),
        (121, 500.0),
        (130, 300.0),
        (131, 200.0),
        (132, 0.0),
        (24, 600.0),
        (25, 3000.0),
        (26, 10.0),
    ] {
        s.set(n, v);
    }
    SimConfig {
        settings: s,
        time_scale: 0.01,
        faults,
        carriage_mm: [-120.0, -80.0, 0.0],
        ..SimConfig::default()
    }
}

fn spawn(config: SimConfig) -> GrblSimulator {
    GrblSimulator::spawn(config).unwrap()
}

fn open(sim: &GrblSimulator) -> Box<dyn Stage> {
    GrblStageFactory::new()
        .open(&sim.selector().parse().unwrap())
        .unwrap()
}

fn open_homed(sim: &GrblSimulator) -> Box<dyn Stage> {
    let mut stage = open(sim);
    let p = stage.home().unwrap();
    assert!(p.homed);
    stage
}

fn code(e: &DriverError) -> &'static str {
    e.code()
}

fn jogs(sim: &GrblSimulator) -> Vec<String> {
    sim.received_lines()
        .into_iter()
        .filter(|l| l.starts_with("$J="))
        .collect()
}

#[test]
fn opening_waits_for_the_welcome_reads_the_settings_and_finds_alarm() {
    let sim = spawn(SimConfig {
        boot_delay: Duration::from_millis(300),
        ..fast(vec![])
    });
    // Listing does not open the port (opening would reset the board).
    GrblStageFactory::new().list().unwrap();
    assert_eq!(sim.opens(), 0);

    let started = Instant::now();
    let mut stage = open(&sim);
    // The welcome came after the boot delay, not before.
    assert!(started.elapsed() >= Duration::from_millis(300));
    let info = stage.info();
    assert_eq!(info.backend, "grbl");
    assert_eq!(info.id, sim.path().display().to_string());
    assert_eq!(info.model.as_deref(), Some("Grbl 1.1h"));
    assert_eq!(sim.opens(), 1);
    assert_eq!(sim.received_lines(), ["$$"]);
    let limits = stage.limits().unwrap();
    assert_eq!(limits.range_mm, [[0.0, 299.0], [0.0, 199.0]]);
    assert_eq!(limits.max_speed_mm_s, [100.0, 100.0]);

    let status = stage.status().unwrap();
    assert_eq!(status.state, StageState::Alarm);
    assert!(!status.position.homed);
    let e = stage.move_to([10.0, 10.0]).unwrap_err();
    assert_eq!(code(&e), "stage_not_homed");
    assert!(jogs(&sim).is_empty(), "nothing moved blind");

    // Reopening resets the board again (DTR), like an Arduino.
    drop(stage);
    let _stage = open(&sim);
    assert_eq!(sim.opens(), 2);
    assert_eq!(sim.snapshot().resets, 2);
}

#[test]
fn home_move_and_read_back_the_position_grbl_counted() {
    let sim = spawn(fast(vec![]));
    let mut stage = open(&sim);
    let home = stage.home().unwrap();
    assert_eq!(home.xy_mm, [299.0, 199.0]);
    assert_eq!(sim.snapshot().reported_mm, [-1.0, -1.0, 0.0]);

    let p = stage.move_to([120.5, 30.25]).unwrap();
    assert!(p.homed);
    assert_eq!(jogs(&sim), ["$J=G53 G90 X-179.500 Y-169.750 F6000"]);
    let snapshot = sim.snapshot();
    assert_eq!(snapshot.state, SimState::Idle);
    // GRBL moves whole steps (250/mm): -169.75 mm is -42437.5 steps, which
    // it rounds to -42438; the driver reports what GRBL counted.
    assert_eq!(snapshot.reported_mm, [-179.5, -169.752, 0.0]);
    assert_eq!(p.xy_mm[0], 120.5);
    assert!((p.xy_mm[1] - 30.248).abs() < 1e-9, "{p:?}");

    let q = stage.position().unwrap();
    assert_eq!(q, p);
    // Polled, not slept: a `?` per wait, no more than 5 a second.
    assert!(sim.realtime_count(b'?') >= 3);
}

#[test]
fn a_jog_beyond_the_travel_is_refused_by_grbl_as_a_soft_limit() {
    let sim = spawn(fast(vec![]));
    let mut stage = open_homed(&sim);
    let e = stage.move_to([-10.0, 50.0]).unwrap_err();
    assert_eq!(code(&e), "stage_soft_limit");
    assert!(e.to_string().contains("GRBL answered error:15"), "{e}");
    assert_eq!(jogs(&sim), ["$J=G53 G90 X-310.000 Y-150.000 F6000"]);
    assert_eq!(sim.snapshot().moves, 0, "GRBL ignored it");
    // Still homed: the next move goes.
    assert_eq!(stage.move_to([10.0, 50.0]).unwrap().xy_mm, [10.0, 50.0]);
}

#[test]
fn a_hard_limit_is_stage_alarm_with_its_meaning_and_homing_recovers() {
    let sim = spawn(fast(vec![Fault::HardLimitAtMove(2)]));
    let mut stage = open_homed(&sim);
    stage.move_to([100.0, 100.0]).unwrap();
    let e = stage.move_to([200.0, 150.0]).unwrap_err();
    assert_eq!(code(&e), "stage_alarm");
    assert!(
        e.to_string()
            .contains("ALARM:1 (hard limit: a limit switch closed during motion"),
        "{e}"
    );
    assert!(e.help().contains("limit switch wiring"), "{}", e.help());
    let Some(GrblError::Alarm { alarm, during }) = grbl_error(&e) else {
        panic!("{e:?}")
    };
    assert_eq!((alarm.number, *during), (1, "move"));
    let s = sim.snapshot();
    assert!(s.critical, "GRBL waits for a reset");
    // Stopped dead halfway.
    assert!((s.reported_mm[0] + 150.0).abs() < 1.0, "{s:?}");

    let e = stage.move_to([10.0, 10.0]).unwrap_err();
    assert_eq!(code(&e), "stage_not_homed");
    assert!(e.to_string().contains("ALARM:1"), "{e}");

    // home() resets the controller out of the critical alarm, then homes.
    assert!(stage.home().unwrap().homed);
    assert!(sim.realtime_count(0x18) >= 1);
    assert_eq!(sim.snapshot().homed, 2);
    assert_eq!(stage.move_to([10.0, 10.0]).unwrap().xy_mm, [10.0, 10.0]);
}

#[test]
fn a_silent_reset_mid_scan_untrusts_the_position_until_homed() {
    let sim = spawn(fast(vec![Fault::SilentResetAtMove(2)]));
    let mut stage = open_homed(&sim);
    stage.move_to([50.0, 50.0]).unwrap();
    let e = stage.move_to([250.0, 150.0]).unwrap_err();
    assert_eq!(code(&e), "stage_reset");
    assert!(e.to_string().contains("Grbl 1.1h"), "{e}");
    // The carriage stopped somewhere; GRBL now counts from 0 there.
    assert_eq!(sim.snapshot().reported_mm, [0.0, 0.0, 0.0]);

    let e = stage.move_to([50.0, 50.0]).unwrap_err();
    assert_eq!(code(&e), "stage_not_homed");
    assert!(matches!(
        grbl_error(&e),
        Some(GrblError::NotHomed {
            why: Untrusted::Reset { .. }
        })
    ));
    assert_eq!(jogs(&sim).len(), 2, "the refused move was not sent");
    assert!(stage.home().unwrap().homed);
    assert_eq!(stage.move_to([50.0, 50.0]).unwrap().xy_mm, [50.0, 50.0]);

    // A reset between two moves: seen before the next move is sent if its
    // welcome line has crossed the pty (`stage_not_homed`), else while
    // waiting for the jog's answer (`stage_reset`; GRBL, locked in Alarm,
    // refused the jog). Either way nothing moves.
    let moves = sim.snapshot().moves;
    sim.silent_reset().unwrap();
    let e = stage.move_to([60.0, 60.0]).unwrap_err();
    assert!(
        ["stage_not_homed", "stage_reset"].contains(&code(&e)),
        "{e}"
    );
    let s = sim.snapshot();
    assert_eq!((s.moves, s.reported_mm), (moves, [0.0; 3]));
    let e = stage.move_to([60.0, 60.0]).unwrap_err();
    assert_eq!(code(&e), "stage_not_homed");
}

#[test]
fn an_unplugged_controller_is_disconnected_within_the_poll_bound() {
    let sim = spawn(fast(vec![Fault::UnplugAtMove(1)]));
    let mut stage = open_homed(&sim);
    let started = Instant::now();
    let e = stage.move_to([10.0, 10.0]).unwrap_err();
    assert_eq!(e.code(), "device_disconnected", "{e}");
    assert!(
        started.elapsed() < Duration::from_secs(3),
        "{:?}",
        started.elapsed()
    );
    assert!(sim.finished());
    assert_eq!(stage.position().unwrap_err().code(), "device_disconnected");
    assert_eq!(stage.home().unwrap_err().code(), "device_disconnected");
}

#[test]
fn a_hung_controller_times_out_after_five_unanswered_polls() {
    let sim = spawn(fast(vec![Fault::MuteAtMove(1)]));
    let mut stage = open_homed(&sim);
    let polls = sim.realtime_count(b'?');
    let started = Instant::now();
    let e = stage.move_to([150.0, 100.0]).unwrap_err();
    let waited = started.elapsed();
    assert_eq!(e.code(), "device_timeout", "{e}");
    assert!(e.to_string().contains("status report timed out"), "{e}");
    assert!(
        (Duration::from_millis(800)..Duration::from_secs(4)).contains(&waited),
        "{waited:?}"
    );
    // It took the jog, then hung: no poll or cancel was heard after it.
    assert_eq!(jogs(&sim).len(), 1);
    assert_eq!(sim.realtime_count(b'?'), polls);
    assert_eq!(sim.realtime_count(JOG_CANCEL), 0);
}

#[test]
fn a_long_path_is_streamed_without_overflowing_grbl_s_buffer() {
    let sim = spawn(fast(vec![]));
    let selector = format!("{},feed=3000", sim.selector()).parse().unwrap();
    let mut stage = GrblStageFactory::new().open_grbl(&selector).unwrap();
    stage.home().unwrap();
    // 24 waypoints, more than GRBL's 15 planner blocks: a serpentine.
    let path: Vec<[f64; 2]> = (0..24)
        .map(|i| {
            [
                10.0 + 10.0 * f64::from(i),
                if i % 2 == 0 { 10.0 } else { 20.0 },
            ]
        })
        .collect();
    let p = stage.move_path(&path).unwrap();
    assert_eq!(p.xy_mm, [240.0, 20.0]);
    let sent = jogs(&sim);
    assert_eq!(sent.len(), 24);
    assert_eq!(sent[0], "$J=G53 G90 X-290.000 Y-190.000 F3000");
    let s = sim.snapshot();
    assert_eq!((s.moves, s.dropped), (24, 0));
    assert_eq!(s.reported_mm, [-60.0, -180.0, 0.0]);
}

#[test]
fn a_hold_button_stops_a_jog_short_and_the_position_check_catches_it() {
    let sim = spawn(fast(vec![Fault::HoldButtonAtMove(1)]));
    let mut stage = open_homed(&sim);
    let e = stage.move_to([10.0, 10.0]).unwrap_err();
    assert_eq!(code(&e), "stage_position_mismatch");
    let Some(GrblError::PositionMismatch {
        reached_mm,
        target_mm,
        ..
    }) = grbl_error(&e)
    else {
        panic!("{e:?}")
    };
    assert_eq!(*target_mm, [10.0, 10.0]);
    let reported = sim.snapshot().reported_mm;
    assert_eq!(*reached_mm, [reported[0] + 300.0, reported[1] + 200.0]);
    assert!(reached_mm[0] > 100.0, "{reached_mm:?}");
    // GRBL counted every step: the stage is still homed and moves on.
    assert_eq!(stage.move_to([10.0, 10.0]).unwrap().xy_mm, [10.0, 10.0]);
}

#[test]
fn lost_steps_escape_the_driver_until_homing_realigns() {
    let sim = spawn(fast(vec![Fault::LostStepsAtMove(1, [0.5, -0.25])]));
    let mut stage = open_homed(&sim);
    // GRBL reports the target: the driver cannot know.
    assert_eq!(stage.move_to([100.0, 100.0]).unwrap().xy_mm, [100.0, 100.0]);
    let s = sim.snapshot();
    assert_eq!(s.reported_mm, [-200.0, -100.0, 0.0]);
    assert!((s.carriage_mm[0] - (-199.5)).abs() < 1e-6, "{s:?}");
    assert!((s.carriage_mm[1] - (-100.25)).abs() < 1e-6, "{s:?}");
    stage.home().unwrap();
    let s = sim.snapshot();
    assert_eq!(s.carriage_mm, s.reported_mm);
}

#[test]
fn homing_disabled_and_other_firmwares() {
    let mut config = fast(vec![]);
    config.settings.set(20, 0.0);
    config.settings.set(22, 0.0);
    config.welcome = "GrblHAL 1.1f ['$' or '$HELP' for help]".into();
    let sim = spawn(config);
    let mut stage = open(&sim);
    assert_eq!(stage.info().model.as_deref(), Some("grblHAL 1.1f"));
    // No alarm lock without homing, but lamina still will not move blind.
    assert_eq!(stage.status().unwrap().state, StageState::Idle);
    let e = stage.home().unwrap_err();
    assert_eq!(code(&e), "stage_homing_disabled");
    assert!(e.help().contains("$22=1"), "{}", e.help());
    assert_eq!(
        code(&stage.move_to([1.0, 1.0]).unwrap_err()),
        "stage_not_homed"
    );
    // `$X` on an unlocked controller is fine; positions stay untrusted.
    stage.unlock().unwrap();
    assert!(!stage.position().unwrap().homed);
}

#[test]
fn the_simulator_binary_serves_a_controller_and_its_faults() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_lamina-grbl-sim"))
        .args([
            "--boot-delay-ms",
            "50",
            "--time-scale",
            "0.01",
            "--set",
            "110=6000",
            "--set",
            "111=6000",
            "--set",
            "25=3000",
            "--fault",
            "hard-limit@1",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut selector = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut selector)
        .unwrap();
    assert!(selector.starts_with("grbl:path=/dev/pts/"), "{selector}");
    let mut stage = GrblStageFactory::new()
        .open(&selector.trim().parse().unwrap())
        .unwrap();
    stage.home().unwrap();
    let e = stage.move_to([100.0, 100.0]).unwrap_err();
    assert_eq!(code(&e), "stage_alarm");
    // Closing its standard input stops it.
    drop(stage);
    let mut stdin = child.stdin.take().unwrap();
    stdin.flush().unwrap();
    drop(stdin);
    assert!(child.wait().unwrap().success());

    let status = Command::new(env!("CARGO_BIN_EXE_lamina-grbl-sim"))
        .args(["--fault", "alarm@1"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert_eq!(status.code(), Some(2));
}

/// The daemon dies while the controller is hung mid-move (a crash at 3
/// a.m.): the next opening resets it, and the new daemon homes and moves
/// as if nothing happened.
#[test]
fn a_controller_hung_when_its_daemon_died_works_after_the_next_opening() {
    let sim = spawn(fast(vec![Fault::MuteAtMove(2)]));
    let mut stage = open_homed(&sim);
    stage.move_to([10.0, 10.0]).unwrap();
    let e = stage.move_to([20.0, 10.0]).unwrap_err();
    assert_eq!(e.code(), "device_timeout", "{e}");
    drop(stage);
    let mut stage = open_homed(&sim);
    for target in [[20.0, 10.0], [30.0, 10.0], [30.0, 20.0]] {
        let p = stage.move_to(target).unwrap();
        assert!(
            (p.xy_mm[0] - target[0]).abs() < 0.01 && (p.xy_mm[1] - target[1]).abs() < 0.01,
            "{p:?}"
        );
    }
}
