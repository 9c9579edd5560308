//! Progress on long work: a bar with ETA on a terminal, plain log lines otherwise. While the
//! amount of work is unknown (a capture opening and homing the rig) a spinner with the message
//! shows instead of a bar, which would read "0/0" at 100%.

use std::io::IsTerminal as _;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// Reports `done / total` with a message.
pub struct Progress {
    bar: Option<ProgressBar>,
    /// Whether the bar shows the bar style (a known total) rather than the spinner.
    counting: Mutex<bool>,
    /// Last plain line (rate-limited to one per second).
    last: Mutex<Option<Instant>>,
    what: &'static str,
}

fn bar_style() -> ProgressStyle {
    ProgressStyle::with_template(
        "{prefix} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {msg}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar())
    .progress_chars("=> ")
}

fn spinner_style() -> ProgressStyle {
    ProgressStyle::with_template("{prefix} {spinner} {elapsed_precise} {msg}")
        .unwrap_or_else(|_| ProgressStyle::default_spinner())
}

/// The line printed instead of a bar off a terminal.
pub fn plain_line(what: &str, done: u64, total: u64, message: &str, eta_s: Option<f64>) -> String {
    let eta = eta_s.map(|s| format!(", eta {s:.0} s")).unwrap_or_default();
    if total == 0 {
        format!("{what}: {message}")
    } else {
        format!("{what}: {done}/{total} {message}{eta}")
    }
}

impl Progress {
    /// A bar (a spinner while `total` is 0) on stderr when it is a terminal, log lines
    /// otherwise.
    pub fn new(what: &'static str, total: u64) -> Progress {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::new(total);
            bar.set_style(if total == 0 {
                spinner_style()
            } else {
                bar_style()
            });
            bar.set_prefix(what);
            bar.enable_steady_tick(Duration::from_millis(250));
            bar
        });
        Progress {
            bar,
            counting: Mutex::new(total > 0),
            last: Mutex::new(None),
            what,
        }
    }

    /// Updates position, length and message.
    pub fn update(&self, done: u64, total: u64, message: &str, eta_s: Option<f64>) {
        match &self.bar {
            Some(bar) => {
                let mut counting = self.counting.lock().unwrap_or_else(|e| e.into_inner());
                if *counting != (total > 0) {
                    *counting = total > 0;
                    bar.set_style(if *counting {
                        bar_style()
                    } else {
                        spinner_style()
                    });
                }
                bar.set_length(total);
                bar.set_position(done);
                bar.set_message(message.to_string());
            }
            None => {
                let mut last = self.last.lock().unwrap_or_else(|e| e.into_inner());
                let due = last.is_none_or(|t| t.elapsed() >= Duration::from_secs(1));
                if due || done == total {
                    *last = Some(Instant::now());
                    tracing::info!("{}", plain_line(self.what, done, total, message, eta_s));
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

#[cfg(test)]
mod tests {
    use super::plain_line;

    #[test]
    fn no_count_while_the_total_is_unknown() {
        assert_eq!(
            plain_line("capture", 0, 0, "opening the rig on sim", None),
            "capture: opening the rig on sim"
        );
        assert_eq!(
            plain_line("capture", 3, 18, "frame 0002", Some(4.2)),
            "capture: 3/18 frame 0002, eta 4 s"
        );
    }
}
