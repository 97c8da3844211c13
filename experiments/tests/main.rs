//! Integration tests of `grl-experiments`: tasks, runner, reproduction and report.
//!
//! One test binary for the crate (every binary links the whole dependency tree); each module
//! is one topic:
//! - `report`
//! - `runner`
//! - `tasks`

mod report;
mod runner;
mod tasks;
