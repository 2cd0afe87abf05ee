//! `lamina bench`: speed and memory figures of the solver (not a test).

use anyhow::Result;

/// Arguments of `lamina bench`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Run `lamina bench`.
pub fn run(_args: Args) -> Result<()> {
    anyhow::bail!("lamina bench is not built yet")
}
