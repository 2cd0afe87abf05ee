//! The integration tests of the V4L2 camera driver, in one test binary (`autotests = false`
//! and one `[[test]]` in Cargo.toml): each file is a module of it.

mod fake;
mod shim;
