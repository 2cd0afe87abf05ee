//! The integration tests of the calibration procedures and artefacts, in one test binary (`autotests = false`
//! and one `[[test]]` in Cargo.toml): each file is a module of it.

mod artefact;
mod direct_rig;
mod mock_rig;
