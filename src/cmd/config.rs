//! `lamina config check FILE` and `lamina config example`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;

/// What `lamina config` does.
#[derive(Debug, Subcommand)]
pub enum Action {
    /// Validate a configuration file; exits non-zero with the first problem.
    Check {
        /// The file.
        file: PathBuf,
    },
    /// Print a commented example configuration with every key and its default.
    Example,
}

/// Run `lamina config`.
pub fn run(action: Action) -> Result<()> {
    match action {
        Action::Check { file } => {
            let c = crate::config::Config::load(&file)?;
            println!(
                "{}: ok ({} rig, listening on {})",
                file.display(),
                if c.rig.mock { "simulated" } else { "real" },
                c.server.listen
            );
            Ok(())
        }
        Action::Example => {
            print!("{}", crate::config::EXAMPLE);
            Ok(())
        }
    }
}
