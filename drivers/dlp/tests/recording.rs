//! The capture reader against synthetic pcapng files written with the
//! `pcap-file` crate: the transfers read back are the ones written, in order,
//! IN traffic and enumeration are left out, and damaged files give one-line
//! errors.

use lamina_driver_dlp::recording::synth::pcapng;
use lamina_driver_dlp::recording::{
    OutTransfer, RecordedDevice, RecordingError, TransferKind, parse_pcapng, synth,
};
use pcap_file::DataLink;

fn device_descriptor() -> Vec<u8> {
    // bLength 18, DEVICE, bcdUSB 2.00, …, idVendor 0x0451, idProduct 0x1234.
    vec![
        18, 1, 0x00, 0x02, 0, 0, 0, 64, 0x51, 0x04, 0x34, 0x12, 0, 1, 1, 2, 0, 1,
    ]
}

#[test]
fn usbpcap_capture_yields_the_out_transfers_in_order() {
    let vendor_setup = [0x40, 0x05, 0x34, 0x12, 0x01, 0x00, 0x03, 0x00];
    let packets = vec![
        // GET_DESCRIPTOR(device): setup (IN), then its completion with data.
        synth::usbpcap(1, false, 7, 0x80, 2, Some(0), &[0x80, 6, 0, 1, 0, 0, 18, 0]),
        synth::usbpcap(1, true, 7, 0x80, 2, Some(3), &device_descriptor()),
        // SET_CONFIGURATION 1: standard OUT request without data.
        synth::usbpcap(2, false, 7, 0x00, 2, Some(0), &[0x00, 9, 1, 0, 0, 0, 0, 0]),
        // Vendor OUT request with 3 data bytes in a separate data stage.
        synth::usbpcap(3, false, 7, 0x00, 2, Some(0), &vendor_setup),
        synth::usbpcap(3, false, 7, 0x00, 2, Some(1), &[0xAA, 0xBB, 0xCC]),
        synth::usbpcap(3, true, 7, 0x00, 2, Some(3), &[]),
        // Interrupt OUT to endpoint 1, and its completion (no data).
        synth::usbpcap(4, false, 7, 0x01, 1, None, &[1, 2, 3, 4]),
        synth::usbpcap(4, true, 7, 0x01, 1, None, &[]),
        // An interrupt IN completion carrying data: device→host, not replayed.
        synth::usbpcap(5, true, 7, 0x81, 1, None, &[9, 9, 9]),
        // Bulk OUT to endpoint 2.
        synth::usbpcap(6, false, 7, 0x02, 3, None, &[0x55; 70]),
    ];
    let rec = parse_pcapng(&pcapng(DataLink::USBPCAP, &packets)).unwrap();
    let expected = vec![
        OutTransfer {
            bus: 1,
            address: 7,
            kind: TransferKind::Control {
                request_type: 0x00,
                request: 9,
                value: 1,
                index: 0,
            },
            data: vec![],
        },
        OutTransfer {
            bus: 1,
            address: 7,
            kind: TransferKind::Control {
                request_type: 0x40,
                request: 0x05,
                value: 0x1234,
                index: 0x0001,
            },
            data: vec![0xAA, 0xBB, 0xCC],
        },
        OutTransfer {
            bus: 1,
            address: 7,
            kind: TransferKind::Interrupt { endpoint: 0x01 },
            data: vec![1, 2, 3, 4],
        },
        OutTransfer {
            bus: 1,
            address: 7,
            kind: TransferKind::Bulk { endpoint: 0x02 },
            data: vec![0x55; 70],
        },
    ];
    assert_eq!(rec.transfers, expected);
    assert!(rec.transfers[0].is_standard_request());
    assert!(!rec.transfers[1].is_standard_request());
    assert_eq!(
        rec.devices,
        vec![RecordedDevice {
            bus: 1,
            address: 7,
            vendor_id: 0x0451,
            product_id: 0x1234,
        }]
    );
    assert_eq!(rec.targets(), vec![(1, 7)]);
    assert_eq!(
        rec.transfers[2].describe(),
        "interrupt OUT ep 0x01 len 4: 01 02 03 04"
    );
}

#[test]
fn usbpcap_setup_with_inline_out_data_is_one_transfer() {
    let mut setup_and_data = vec![0x21, 0x09, 0x00, 0x02, 0x00, 0x00, 0x02, 0x00];
    setup_and_data.extend_from_slice(&[0x10, 0x20]);
    let rec = parse_pcapng(&pcapng(
        DataLink::USBPCAP,
        &[synth::usbpcap(
            9,
            false,
            3,
            0x00,
            2,
            Some(0),
            &setup_and_data,
        )],
    ))
    .unwrap();
    assert_eq!(rec.transfers.len(), 1);
    assert_eq!(rec.transfers[0].data, vec![0x10, 0x20]);
}

#[test]
fn usbmon_capture_yields_the_out_transfers_in_order() {
    let packets = vec![
        synth::usbmon(b'S', 2, 0x80, 4, Some([0x80, 6, 0, 1, 0, 0, 18, 0]), &[]),
        synth::usbmon(b'C', 2, 0x80, 4, None, &device_descriptor()),
        synth::usbmon(b'S', 2, 0x00, 4, Some([0x41, 1, 2, 0, 3, 0, 2, 0]), &[7, 8]),
        synth::usbmon(b'S', 1, 0x01, 4, None, &[0xC0, 0, 2, 0]),
        synth::usbmon(b'C', 1, 0x81, 4, None, &[0xC0, 0, 1, 0, 3]),
        synth::usbmon(b'S', 3, 0x02, 4, None, &[1]),
    ];
    let rec = parse_pcapng(&pcapng(DataLink::USB_LINUX_MMAPPED, &packets)).unwrap();
    let kinds: Vec<TransferKind> = rec.transfers.iter().map(|t| t.kind).collect();
    assert_eq!(
        kinds,
        vec![
            TransferKind::Control {
                request_type: 0x41,
                request: 1,
                value: 2,
                index: 3
            },
            TransferKind::Interrupt { endpoint: 1 },
            TransferKind::Bulk { endpoint: 2 },
        ]
    );
    assert_eq!(rec.transfers[0].data, vec![7, 8]);
    assert_eq!(rec.transfers[1].data, vec![0xC0, 0, 2, 0]);
    assert_eq!(rec.devices[0].product_id, 0x1234);
}

#[test]
fn damaged_or_foreign_captures_give_one_line_errors() {
    let good = pcapng(
        DataLink::USBPCAP,
        &[synth::usbpcap(1, false, 7, 0x01, 1, None, &[1, 2, 3])],
    );
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (
            b"this is not a capture at all".to_vec(),
            "not a readable pcapng capture",
        ),
        (
            good[..good.len() - 7].to_vec(),
            "not a readable pcapng capture",
        ),
        (
            pcapng(DataLink::ETHERNET, &[vec![0; 60]]),
            "not USBPcap (249) or usbmon",
        ),
        (
            pcapng(DataLink::USBPCAP, &[vec![27, 0, 1, 2]]),
            "packet 1 is truncated",
        ),
    ];
    for (bytes, want) in cases {
        let e: RecordingError = parse_pcapng(&bytes).unwrap_err();
        let text = e.to_string();
        assert!(text.contains(want), "{text}");
        assert!(!text.contains('\n'), "{text:?}");
    }
}
