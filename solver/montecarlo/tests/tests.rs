//! The integration tests of the Monte Carlo physics, in one test binary (`autotests = false`
//! and one `[[test]]` in Cargo.toml): each file is a module of it.

mod render;
mod transport;
