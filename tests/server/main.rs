//! Integration tests of `btfrig serve` on a real socket on 127.0.0.1: the API flow, auth, bad
//! bodies, path traversal, cancel and emergency stop, operator safety (no token for the stop,
//! the token for the reset and for reads, no secret in any artefact), a restart of the real
//! binary in the middle of a scan, a bounded load test and the dashboard in headless Chromium.
//!
//! The tests assert on states, files and status codes, never on fit numbers, so they hold for
//! any `Pipeline` (`server::pipeline::default_pipeline`).

mod api;
mod common;
mod dashboard;
mod fit_cancel;
mod listing;
mod load;
mod openapi;
mod restart;
mod safety;
mod scheduling;
mod store_outage;
