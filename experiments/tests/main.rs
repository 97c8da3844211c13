//! Integration tests of `grl-experiments`: connecting, tasks, runner, reproduction and report.
//!
//! One test binary for the crate (every binary links the whole dependency tree); each module
//! is one topic:
//! - `connect`
//! - `report`
//! - `runner`
//! - `tasks`
//! - `verdicts`

mod connect;
mod report;
mod runner;
mod tasks;
mod verdicts;
