//! `systemd/70-lamina.rules` grants access to both controllers' USB device
//! nodes (what libusb opens) to group plugdev and the seat user.

use lamina_driver_dlp::Controller;

#[test]
fn the_udev_rule_covers_both_controllers() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../systemd/70-lamina.rules");
    let rules = std::fs::read_to_string(path).unwrap();
    for c in [Controller::Dlpc350, Controller::Dlpc900] {
        let pid = format!("{:04x}", c.product_id());
        let line = rules
            .lines()
            .find(|l| {
                l.starts_with("SUBSYSTEM==\"usb\"")
                    && l.contains(&format!(
                        "ATTR{{idVendor}}==\"{:04x}\"",
                        Controller::VENDOR_ID
                    ))
                    && l.contains(&format!("ATTR{{idProduct}}==\"{pid}\""))
            })
            .unwrap_or_else(|| panic!("no usb rule for {c} ({pid})"));
        assert!(line.contains("GROUP=\"plugdev\""), "{line}");
        assert!(line.contains("TAG+=\"uaccess\""), "{line}");
        assert!(line.contains("MODE=\"0660\""), "{line}");
    }
}
