//! The integration tests of the simulated rig, in one test binary (`autotests = false`
//! and one `[[test]]` in Cargo.toml): each file is a module of it.

mod common;

mod camera;
mod devices;
mod faults;
mod painting;
mod scene;
