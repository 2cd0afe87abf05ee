//! Progress bars on a terminal (indicatif), silence elsewhere (pipes, CI), so the
//! one-screen summary on stdout stays clean.

use std::io::IsTerminal;
use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressStyle};
use lamina_solver::pipeline::Stage;

/// A bar that follows the solver's stages.
#[derive(Debug)]
pub struct StageBars {
    enabled: bool,
    current: Mutex<Option<(Stage, ProgressBar)>>,
}

impl StageBars {
    /// Bars when stderr is a terminal and `quiet` is not set.
    pub fn new(quiet: bool) -> Self {
        Self {
            enabled: !quiet && std::io::stderr().is_terminal(),
            current: Mutex::new(None),
        }
    }

    /// A plain bar for a counted loop (e.g. rendering frames).
    pub fn counter(&self, len: u64, message: &str) -> ProgressBar {
        if !self.enabled {
            return ProgressBar::hidden();
        }
        let bar = ProgressBar::new(len);
        bar.set_style(style());
        bar.set_message(message.to_string());
        bar
    }

    /// Report `(stage, done, total)`.
    pub fn update(&self, stage: Stage, done: u64, total: u64) {
        if !self.enabled {
            return;
        }
        let mut cur = self.current.lock().expect("progress lock");
        if cur.as_ref().is_none_or(|(s, _)| *s != stage) {
            if let Some((_, bar)) = cur.take() {
                bar.finish_and_clear();
            }
            let bar = ProgressBar::new(total.max(1));
            bar.set_style(style());
            bar.set_message(stage_name(stage));
            *cur = Some((stage, bar));
        }
        if let Some((_, bar)) = cur.as_ref() {
            bar.set_length(total.max(1));
            bar.set_position(done.min(total.max(1)));
        }
    }

    /// Clear whatever bar is showing.
    pub fn finish(&self) {
        if let Some((_, bar)) = self.current.lock().expect("progress lock").take() {
            bar.finish_and_clear();
        }
    }
}

/// A counted bar on a terminal, hidden elsewhere or when `quiet`.
pub fn counter_bar(quiet: bool, len: u64, message: &str) -> ProgressBar {
    StageBars::new(quiet).counter(len, message)
}

fn style() -> ProgressStyle {
    ProgressStyle::with_template("{msg:>24} [{bar:40}] {pos}/{len} ({eta})")
        .expect("valid template")
        .progress_chars("=> ")
}

fn stage_name(stage: Stage) -> &'static str {
    match stage {
        Stage::MediumFit => "fitting the medium",
        Stage::Ratio => "ratio matrix (Eq. 14)",
        Stage::Lasso => "lasso (Eq. 15)",
        Stage::Select => "depth selection",
        Stage::Recover => "slices (Eq. 17)",
        Stage::Model => "model inversion",
        Stage::Thickness => "thickness",
    }
}
