//! Progress on long work: a bar with ETA on a terminal, plain log lines otherwise.

use std::io::IsTerminal as _;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// Reports `done / total` with a message.
pub struct Progress {
    bar: Option<ProgressBar>,
    /// Last plain line (rate-limited to one per second).
    last: Mutex<Option<Instant>>,
    what: &'static str,
}

impl Progress {
    /// A bar on stderr when it is a terminal, log lines otherwise.
    pub fn new(what: &'static str, total: u64) -> Progress {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::new(total);
            bar.set_style(
                ProgressStyle::with_template(
                    "{prefix} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {msg}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            bar.set_prefix(what);
            bar.enable_steady_tick(Duration::from_millis(250));
            bar
        });
        Progress {
            bar,
            last: Mutex::new(None),
            what,
        }
    }

    /// Updates position, length and message.
    pub fn update(&self, done: u64, total: u64, message: &str, eta_s: Option<f64>) {
        match &self.bar {
            Some(bar) => {
                bar.set_length(total);
                bar.set_position(done);
                bar.set_message(message.to_string());
            }
            None => {
                let mut last = self.last.lock().unwrap_or_else(|e| e.into_inner());
                let due = last.is_none_or(|t| t.elapsed() >= Duration::from_secs(1));
                if due || done == total {
                    *last = Some(Instant::now());
                    let eta = eta_s.map(|s| format!(", eta {s:.0} s")).unwrap_or_default();
                    tracing::info!("{}: {done}/{total} {message}{eta}", self.what);
                }
            }
        }
    }

    /// Removes the bar.
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
