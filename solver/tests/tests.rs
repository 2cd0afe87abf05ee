//! The integration tests of the solver, in one test binary (`autotests = false`
//! and one `[[test]]` in Cargo.toml): each file is a module of it.

mod edge;
mod medium_fit;
mod paper;
mod photographs;
mod photos;
