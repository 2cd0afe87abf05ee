//! The rusb transport on the real libusb path, against a DLPC350 simulated by
//! umockdev (`umockdev-run --device … --ioctl …`): the bytes lamina writes
//! must be exactly the scripted ones, and scripted replies — good, NACK,
//! wrong sequence — come back through libusb.
//!
//! Each test re-executes this test binary under `umockdev-run`, running only
//! itself (marked by an environment variable). Without `umockdev-run` the
//! tests print a loud SKIPPED line and pass, unless `LAMINA_REQUIRE_TEST_TOOLS`
//! is set (`scripts/test` sets it, and installs umockdev): then they fail.
#![cfg(feature = "usb")]

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use lamina_driver_dlp::Controller;
use lamina_driver_dlp::recording::{OutTransfer, TransferKind};
use lamina_driver_dlp::usb::{DlpFactory, UsbReplayer};
use lamina_drivers::{ProjectorFactory, Selector};

const CHILD: &str = "LAMINA_DLP_UMOCKDEV_CHILD";
const CHILD_DEADLINE: Duration = Duration::from_secs(60);

fn data(name: &str) -> String {
    format!("{}/tests/data/{name}", env!("CARGO_MANIFEST_DIR"))
}

fn find_in_path(program: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|p| p.join(program))
            .find(|p| p.is_file())
    })
}

/// `test` as libtest names it in this binary: its module path, without the
/// crate, then the function (the tests of a crate are one binary, each file a
/// module of it).
fn listed_name(test: &str) -> String {
    match module_path!().split_once("::") {
        Some((_, module)) => format!("{module}::{test}"),
        None => test.to_string(),
    }
}

/// True in the child (run the test body); in the parent runs the child
/// under umockdev, asserts it passed, and returns false.
fn under_umockdev(test: &str, ioctl: &str) -> bool {
    if std::env::var(CHILD).as_deref() == Ok(test) {
        return true;
    }
    let Some(run) = find_in_path("umockdev-run") else {
        assert!(
            std::env::var_os("LAMINA_REQUIRE_TEST_TOOLS").is_none(),
            "umockdev-run is not installed, and LAMINA_REQUIRE_TEST_TOOLS (set by scripts/test) says the tests need it"
        );
        eprintln!(
            "\n*** SKIPPED {test}: umockdev-run is not installed (apt-get install umockdev; scripts/test installs it) ***\n"
        );
        return false;
    };
    let exe = std::env::current_exe().unwrap();
    let mut child = Command::new(run)
        .arg("--device")
        .arg(data("dlpc350.umockdev"))
        .arg("--ioctl")
        .arg(format!("/dev/bus/usb/001/002={}", data(ioctl)))
        .arg("--")
        .arg(exe)
        .args([
            &listed_name(test),
            "--exact",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CHILD, test)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    // Bounded wait for the child: every transfer in it has a timeout, this
    // is the backstop.
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > CHILD_DEADLINE {
            child.kill().unwrap();
            panic!("{test} under umockdev did not finish in {CHILD_DEADLINE:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && stdout.contains("1 passed"),
        "{test} under umockdev failed:\n{stdout}\n{stderr}"
    );
    false
}

fn factory() -> DlpFactory {
    DlpFactory::new(Controller::Dlpc350)
}

#[test]
fn status_and_start_over_libusb() {
    if !under_umockdev("status_and_start_over_libusb", "dlpc350-status.ioctl") {
        return;
    }
    let f = factory();
    let listed = f.list().unwrap();
    assert_eq!(listed.len(), 1);
    assert_eq!(listed[0].id, "001-002");
    let found = f.discover();
    assert_eq!(found.devices.len(), 1, "{found:?}");
    let mut dlpc = f
        .open_session(&"dlpc350:id=001-002".parse().unwrap())
        .unwrap();
    let s = dlpc.status().unwrap();
    assert_eq!((s.hardware, s.system, s.main), (0x01, 0x01, 0x02));
    assert!(s.initialised() && s.sequencer_running());
    dlpc.start().unwrap();
    // A selector naming another device finds nothing.
    let e = f
        .open_session(&"dlpc350:id=001-009".parse::<Selector>().unwrap())
        .unwrap_err();
    assert_eq!(e.code(), "device_not_found");
}

#[test]
fn a_nack_over_libusb_names_the_command() {
    if !under_umockdev("a_nack_over_libusb_names_the_command", "dlpc350-nack.ioctl") {
        return;
    }
    let mut dlpc = factory()
        .open_session(&Selector::backend("dlpc350"))
        .unwrap();
    let e = dlpc.start().unwrap_err();
    assert_eq!(e.code(), "device_protocol");
    let text = e.to_string();
    assert!(
        text.contains("PAT_START_STOP") && text.contains("error flag"),
        "{text}"
    );
    assert!(text.contains("dlpc350:001-002"), "{text}");
}

#[test]
fn a_wrong_sequence_over_libusb_is_a_protocol_error() {
    if !under_umockdev(
        "a_wrong_sequence_over_libusb_is_a_protocol_error",
        "dlpc350-wrong-seq.ioctl",
    ) {
        return;
    }
    let mut dlpc = factory()
        .open_session(&Selector::backend("dlpc350"))
        .unwrap();
    let e = dlpc.status().unwrap_err();
    assert_eq!(e.code(), "device_protocol");
    assert!(
        e.to_string()
            .contains("STATUS_HW: reply has sequence 0x05, expected 0x00"),
        "{e}"
    );
}

#[test]
fn replay_resends_interrupt_transfers_over_libusb() {
    if !under_umockdev(
        "replay_resends_interrupt_transfers_over_libusb",
        "replay.ioctl",
    ) {
        return;
    }
    let report = |bytes: &[u8]| {
        let mut r = bytes.to_vec();
        r.resize(64, 0);
        OutTransfer {
            bus: 1,
            address: 9,
            kind: TransferKind::Interrupt { endpoint: 0x01 },
            data: r,
        }
    };
    let mut replayer = UsbReplayer::open(0x0451, 0x6401, None).unwrap();
    for t in [
        report(&[0x40, 0, 3, 0, 0x24, 0x1A, 0x00]),
        report(&[0x40, 1, 3, 0, 0x1B, 0x1A, 0x01]),
    ] {
        replayer.send(&t, Duration::from_millis(500)).unwrap();
    }
    // A transfer the device was not scripted to receive fails, it does not hang.
    let e = replayer
        .send(&report(&[0xFF; 4]), Duration::from_millis(200))
        .unwrap_err();
    assert!(e.to_string().contains("interrupt transfer"), "{e}");
}
