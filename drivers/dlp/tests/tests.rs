//! The integration tests of the DLP projector driver, in one test binary (`autotests = false`
//! and one `[[test]]` in Cargo.toml): each file is a module of it.

mod recording;
mod udev_rule;
#[cfg(feature = "usb")]
mod umockdev;
