//! The terminal's side of [`lts_core::Progress`]: one bar on stderr, restyled for each phase
//! (hidden with `--quiet` or when stderr is not a terminal), and lines printed above it.

use std::sync::Mutex;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use lts_core::{Progress, Unit};

/// A progress bar on stderr for whatever phase the work is in.
pub struct Bar {
    bar: Mutex<ProgressBar>,
    quiet: bool,
}

fn new_bar(quiet: bool) -> ProgressBar {
    let bar = ProgressBar::new(0);
    if quiet {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    } else {
        bar.set_draw_target(ProgressDrawTarget::stderr());
    }
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}

fn style(total: Option<u64>, unit: Unit) -> ProgressStyle {
    let template = match (total, unit) {
        (None, _) => "{spinner} [{elapsed_precise}] {prefix} {msg}",
        (Some(_), Unit::Items) => {
            "{spinner} [{elapsed_precise}] {prefix} {bar:30} {pos}/{len} ({eta} left) {msg}"
        }
        (Some(_), Unit::Bytes) => {
            "{spinner} [{elapsed_precise}] {prefix} {bar:30} {bytes}/{total_bytes} ({bytes_per_sec}) {msg}"
        }
    };
    ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar())
}

impl Bar {
    /// A bar that draws to stderr unless `quiet`; lines go to the log when `quiet`.
    pub fn new(quiet: bool) -> Self {
        Bar {
            bar: Mutex::new(new_bar(quiet)),
            quiet,
        }
    }

    fn with<R>(&self, f: impl FnOnce(&ProgressBar) -> R) -> R {
        let bar = self.bar.lock().unwrap_or_else(|e| e.into_inner());
        f(&bar)
    }
}

impl Progress for Bar {
    fn phase(&self, name: &str, total: Option<u64>, unit: Unit) {
        let mut bar = self.bar.lock().unwrap_or_else(|e| e.into_inner());
        if bar.is_finished() {
            *bar = new_bar(self.quiet);
        }
        bar.set_style(style(total, unit));
        bar.set_prefix(name.to_owned());
        bar.set_length(total.unwrap_or(0));
        bar.set_position(0);
        bar.set_message("");
    }

    fn position(&self, done: u64) {
        self.with(|b| b.set_position(done));
    }

    fn inc(&self, n: u64) {
        self.with(|b| b.inc(n));
    }

    fn status(&self, text: &str) {
        self.with(|b| b.set_message(text.to_owned()));
    }

    fn line(&self, text: &str) {
        if self.quiet {
            tracing::info!("{text}");
        } else {
            self.with(|b| {
                if b.is_hidden() {
                    eprintln!("{text}");
                } else {
                    b.println(text);
                }
            });
        }
    }

    fn finish(&self) {
        self.with(|b| b.finish_and_clear());
    }
}

impl Drop for Bar {
    fn drop(&mut self) {
        self.finish();
    }
}
