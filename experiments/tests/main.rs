//! Integration tests of `grl-experiments`: connecting, tasks, runner, reproduction and report.
//!
//! One test binary for the crate (every binary links the whole dependency tree); each module
//! is one topic:
//! - `ball`: `grl ball-in-a-hole`'s arguments (camera presets, σ₀ per method, ball start)
//! - `connect`
//! - `docs_links`
//! - `report`
//! - `routing`: owner-routed sessions with several real engines behind one Zenoh router
//! - `runner`
//! - `tasks`
//! - `verdicts`
//! - `waiting`: `Act` starts that wait for a candidate (`wait_ms`) on an embedded server, over the
//!   three transports

mod ball;
mod connect;
mod docs_links;
mod report;
mod routing;
mod runner;
mod tasks;
mod verdicts;
mod waiting;
