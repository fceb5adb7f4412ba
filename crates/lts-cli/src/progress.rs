//! Progress bars (hidden with `--quiet` or when stderr is not a terminal).

use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A progress bar over bytes, with a scan counter in the message.
pub struct IngestBar {
    bar: ProgressBar,
    scans: std::sync::atomic::AtomicU64,
    total_scans: std::sync::atomic::AtomicU64,
}

/// A bar that draws to stderr unless `quiet`.
pub fn new_bar(quiet: bool) -> ProgressBar {
    let bar = ProgressBar::new(0);
    if quiet {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    } else {
        bar.set_draw_target(ProgressDrawTarget::stderr());
    }
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}

impl IngestBar {
    /// A bar for one ingest.
    pub fn new(quiet: bool) -> Self {
        let bar = new_bar(quiet);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {bytes}/{total_bytes} ({bytes_per_sec}) {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        Self {
            bar,
            scans: 0.into(),
            total_scans: 0.into(),
        }
    }

    /// Removes the bar from the terminal.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

impl lts_ingest::IngestProgress for IngestBar {
    fn start(&self, total_bytes: u64, total_scans: Option<u64>) {
        self.bar.set_length(total_bytes);
        self.total_scans.store(
            total_scans.unwrap_or(0),
            std::sync::atomic::Ordering::Relaxed,
        );
    }

    fn scan(&self, bytes: u64, _points: u64) {
        let n = self
            .scans
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed)
            + 1;
        let total = self.total_scans.load(std::sync::atomic::Ordering::Relaxed);
        self.bar.inc(bytes);
        if total > 0 {
            self.bar.set_message(format!("scan {n}/{total}"));
        } else {
            self.bar.set_message(format!("scan {n}"));
        }
    }

    fn phase(&self, name: &str) {
        self.bar.set_position(self.bar.length().unwrap_or(0));
        self.bar.set_message(name.to_owned());
    }
}
