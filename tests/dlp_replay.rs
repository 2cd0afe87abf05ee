//! `lamina dlp replay` end to end on synthetic captures: `--dry-run` prints
//! exactly the recorded host→device transfers in order (enumeration left
//! out, the target VID:PID taken from the recorded device descriptor), and a
//! damaged capture fails with a one-line error.
#![cfg(feature = "dlp-usb")]

use std::process::Command;

use lamina_driver_dlp::recording::DataLink;
use lamina_driver_dlp::recording::synth::{pcapng, usbpcap};

fn lamina(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_lamina"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn dry_run_prints_the_recorded_transfers_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("lightcommander.pcapng");
    let descriptor = [
        18, 1, 0x00, 0x02, 0, 0, 0, 64, 0x51, 0x04, 0xAB, 0xCD, 0, 1, 1, 2, 0, 1,
    ];
    let packets = vec![
        usbpcap(1, false, 5, 0x80, 2, Some(0), &[0x80, 6, 0, 1, 0, 0, 18, 0]),
        usbpcap(1, true, 5, 0x80, 2, Some(3), &descriptor),
        usbpcap(2, false, 5, 0x00, 2, Some(0), &[0x00, 9, 1, 0, 0, 0, 0, 0]),
        usbpcap(
            3,
            false,
            5,
            0x00,
            2,
            Some(0),
            &[0x40, 0x10, 0x01, 0x00, 0x00, 0x00, 0x02, 0x00],
        ),
        usbpcap(3, false, 5, 0x00, 2, Some(1), &[0xDE, 0xAD]),
        usbpcap(4, false, 5, 0x02, 3, None, &[1, 2, 3]),
        usbpcap(5, true, 5, 0x81, 3, None, &[7, 7]),
    ];
    std::fs::write(&file, pcapng(DataLink::USBPCAP, &packets)).unwrap();
    let out = lamina(&["dlp", "replay", file.to_str().unwrap(), "--dry-run"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().collect();
    assert!(
        lines[0].ends_with(
            "2 transfers to recorded device 1-5 (1 enumeration requests left out), target 0451:cdab"
        ),
        "{}",
        lines[0]
    );
    assert!(lines[1].contains("not a protocol implementation"));
    assert_eq!(
        &lines[2..],
        [
            "#1 control bmRequestType=0x40 bRequest=0x10 wValue=0x0001 wIndex=0x0000 len 2: de ad",
            "#2 bulk OUT ep 0x02 len 3: 01 02 03",
        ]
    );
}

#[test]
fn a_damaged_capture_is_a_one_line_error() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("broken.pcapng");
    std::fs::write(&file, b"\x0a\x0d\x0d\x0a garbage").unwrap();
    let out = lamina(&["dlp", "replay", file.to_str().unwrap(), "--dry-run"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(stderr.starts_with("error: "), "{stderr}");
    assert!(
        stderr.contains("broken.pcapng: not a readable pcapng capture"),
        "{stderr}"
    );
}
