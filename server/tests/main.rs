//! Integration tests of `grl-server`: the library, its transports and the clients against it.
//!
//! One test binary for the crate (every binary links the whole dependency tree); each module
//! is one topic:
//! - `app`
//! - `client_steps`: `RecordSteps` (client-mapped steps): validation, idempotence, back-pressure
//! - `dashboard`
//! - `durability`: the return journal, the checkpoint writer, a full disk
//! - `engine`
//! - `fuzz`: property tests as a fuzzer (dispatch of every op, corrupted checkpoints, configs)
//! - `grl_vs_gpp`
//! - `grpc`
//! - `learners`
//! - `metrics`: the `/metrics` endpoint scraped while clients call the server
//! - `parameterization`
//! - `policy`
//! - `record`
//! - `security`: TLS, tokens and roles on both transports
//! - `transports`
//! - `zenoh`
//! - `support`: what the engine and transport tests share

mod app;
mod client_steps;
mod dashboard;
mod durability;
mod engine;
mod fuzz;
mod grl_vs_gpp;
mod grpc;
mod learners;
mod metrics;
mod parameterization;
mod policy;
mod record;
mod security;
mod transports;
mod zenoh;

mod support;
