//! End-to-end tests of `ckm serve`: the real binary on a loopback port with a temporary data directory,
//! driven over HTTP with tiny simulated data; results compared row for row with `ckm localize`.
//!
//! The harness: [`server`] (the child process and client), [`fixtures`] (test data) and [`wire`]
//! (hand-written requests); one module of tests per area.

#[path = "../common/mod.rs"]
mod common;
mod fixtures;
mod server;
mod wire;

mod bad_input;
mod depthmaps;
mod design;
mod hostile_load;
mod import;
mod jobs_sessions;
mod load;
mod openapi;
mod operation;
