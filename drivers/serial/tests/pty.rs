//! The real driver, opened by path through the factory, against the
//! simulated board on a pseudo-terminal pair: the bytes cross a real tty.

use std::time::{Duration, Instant};

use lamina_driver_serial::{Board, Fault, SerialTriggerFactory, SimulatedController};
use lamina_drivers::{TriggerController, TriggerFactory};

fn open(sim: &SimulatedController) -> Box<dyn TriggerController> {
    SerialTriggerFactory::new()
        .open(&sim.selector().parse().unwrap())
        .unwrap()
}

#[test]
fn configure_fire_and_count_round_trip_over_a_pty() {
    let sim = SimulatedController::spawn().unwrap();
    let mut t = open(&sim);
    assert_eq!(t.info().backend, "serial");
    assert_eq!(t.info().id, sim.path().display().to_string());
    t.configure(Duration::from_micros(2500), Duration::from_micros(150))
        .unwrap();
    for want in 1..=3 {
        assert_eq!(t.fire(Duration::from_secs(2)).unwrap(), want);
    }
    assert_eq!(t.count().unwrap(), 3);
    // Pulses fired by the latch input between calls show in the count.
    sim.latch(); // not armed: no pulse
    assert_eq!(t.count().unwrap(), 3);

    let status = sim.status();
    assert_eq!(
        (status.delay_us, status.width_us, status.count),
        (2500, 150, 3)
    );
    let received: Vec<String> = sim
        .received()
        .iter()
        .map(|l| String::from_utf8(l.clone()).unwrap())
        .collect();
    assert_eq!(
        received,
        [
            "HELLO 1",
            "DELAY 2500",
            "WIDTH 150",
            "FIRE",
            "FIRE",
            "FIRE",
            "STATUS",
            "STATUS"
        ]
    );
}

#[test]
fn a_silent_board_times_out_within_the_bound_and_recovers() {
    let sim = SimulatedController::spawn().unwrap();
    let mut t = open(&sim);
    sim.set_fault(Some(Fault::Silent));
    let started = Instant::now();
    let e = t.fire(Duration::from_millis(150)).unwrap_err();
    assert_eq!(e.code(), "device_timeout", "{e}");
    assert!(e.to_string().contains("fire timed out"), "{e}");
    // Bounded: not a hang (a generous ceiling, not a timing assertion).
    assert!(started.elapsed() < Duration::from_secs(10));
    sim.set_fault(None);
    // The FIRE that timed out was not counted by the silent board.
    assert_eq!(t.fire(Duration::from_secs(2)).unwrap(), 1);
}

#[test]
fn garbage_from_the_board_is_a_protocol_error_showing_the_bytes() {
    let sim = SimulatedController::spawn().unwrap();
    let mut t = open(&sim);
    sim.set_fault(Some(Fault::Garbage(b"\x00\xfe\xffOK FIRE\n".to_vec())));
    let e = t.fire(Duration::from_secs(2)).unwrap_err();
    assert_eq!(e.code(), "device_protocol", "{e}");
    assert!(
        e.to_string()
            .contains("sent `FIRE`, received `\\x00\\xfe\\xffOK FIRE`"),
        "{e}"
    );
    // Bytes with no line end at all: bounded by the line limit or timeout.
    sim.set_fault(Some(Fault::Garbage(vec![b'~'; 300])));
    let e = t.fire(Duration::from_secs(2)).unwrap_err();
    assert_eq!(e.code(), "device_protocol", "{e}");
    assert!(e.to_string().contains("no end of line"), "{e}");
    sim.set_fault(None);
    assert_eq!(t.count().unwrap(), 0);
}

#[test]
fn a_closed_pty_is_disconnected_not_a_hang() {
    let mut sim = SimulatedController::spawn().unwrap();
    let mut t = open(&sim);
    assert_eq!(t.fire(Duration::from_secs(2)).unwrap(), 1);
    sim.hang_up();
    let e = t.fire(Duration::from_secs(5)).unwrap_err();
    assert_eq!(e.code(), "device_disconnected", "{e}");
    let e = t.count().unwrap_err();
    assert_eq!(e.code(), "device_disconnected", "{e}");
}

#[test]
fn opening_checks_the_protocol_version_and_the_path() {
    let sim = SimulatedController::spawn_board(Board {
        protocol: 2,
        ..Board::default()
    })
    .unwrap();
    let e = SerialTriggerFactory::new()
        .open(&sim.selector().parse().unwrap())
        .err()
        .unwrap();
    assert_eq!(e.code(), "device_unsupported", "{e}");

    let e = SerialTriggerFactory::new()
        .open(&"serial:path=/dev/no-such-tty".parse().unwrap())
        .err()
        .unwrap();
    assert_eq!(e.code(), "device_not_found", "{e}");

    let silent = SimulatedController::spawn().unwrap();
    silent.set_fault(Some(Fault::Silent));
    let e = SerialTriggerFactory::new()
        .open(
            &format!("{},hello_ms=300", silent.selector())
                .parse()
                .unwrap(),
        )
        .err()
        .unwrap();
    assert_eq!(e.code(), "device_timeout", "{e}");
    // HELLO was resent while waiting.
    assert!(silent.received().len() >= 2, "{:?}", silent.received());
}

#[test]
fn a_second_opener_of_the_same_port_is_refused() {
    let sim = SimulatedController::spawn().unwrap();
    let _first = open(&sim);
    let e = SerialTriggerFactory::new()
        .open(&sim.selector().parse().unwrap())
        .err()
        .unwrap();
    assert!(["device_busy", "device_io"].contains(&e.code()), "{e}");
}
