//! What stops a solve from outside: a cancel handle (Ctrl-C, a scan cancelled over HTTP, the
//! server shutting down) and a time limit. Both are checked between iterations and between the
//! trial evaluations of one iteration, and the evaluation passes check the handle between
//! chunks of pixels, so a raised flag stops a fit within about one chunk's work.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A cloneable cancel flag: every clone sees [`Cancel::cancel`] of any other.
#[derive(Debug, Clone, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    /// A flag that is not raised.
    pub fn new() -> Cancel {
        Cancel::default()
    }

    /// Raise the flag (idempotent).
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// Whether the flag is raised.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// Why a [`Control`] says stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    /// The cancel flag was raised.
    Cancelled,
    /// The time limit passed.
    TimeLimit,
}

/// The outside limits of one fit: its cancel flag and, optionally, a deadline.
#[derive(Debug, Clone)]
pub struct Control {
    cancel: Cancel,
    deadline: Option<Instant>,
}

impl Control {
    /// Limits with `cancel` and no deadline.
    pub fn new(cancel: Cancel) -> Control {
        Control {
            cancel,
            deadline: None,
        }
    }

    /// No limit at all (tests, benchmarks).
    pub fn unlimited() -> Control {
        Control::new(Cancel::new())
    }

    /// The same limits with a deadline `limit` from now (`None`: none).
    pub fn with_time_limit(mut self, limit: Option<Duration>) -> Control {
        self.deadline = limit.map(|d| Instant::now() + d);
        self
    }

    /// The cancel flag.
    pub fn cancel(&self) -> &Cancel {
        &self.cancel
    }

    /// Whether to stop now, and why (cancellation wins over the deadline).
    pub fn stop(&self) -> Option<Stop> {
        if self.cancel.is_cancelled() {
            Some(Stop::Cancelled)
        } else if self.deadline.is_some_and(|d| Instant::now() >= d) {
            Some(Stop::TimeLimit)
        } else {
            None
        }
    }

    /// Whether the cancel flag is raised (what the evaluation passes poll between chunks).
    pub fn is_cancelled(&self) -> bool {
        self.cancel.is_cancelled()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_the_flag_and_cancel_beats_the_deadline() {
        let c = Cancel::new();
        let control = Control::new(c.clone()).with_time_limit(Some(Duration::ZERO));
        assert_eq!(control.stop(), Some(Stop::TimeLimit));
        c.clone().cancel();
        assert!(c.is_cancelled());
        assert_eq!(control.stop(), Some(Stop::Cancelled));
        assert_eq!(Control::unlimited().stop(), None);
    }
}
