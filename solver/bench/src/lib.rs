//! # lamina-solver-bench
//!
//! The solver's criterion benchmarks (`benches/`): lasso throughput, the
//! forward model, and the stages of a solve. A crate of its own so the test
//! build never compiles criterion; run `cargo bench -p lamina-solver-bench`.
