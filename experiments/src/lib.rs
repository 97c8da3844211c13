//! # grl-experiments: the paper's simulated experiments, run through a G-RL server
//!
//! Everything here is a *user* of the server: rollout workers that talk to it only through a
//! [`grl_client::GrlClient`], over gRPC, Zenoh or an embedded in-process server — every command
//! reaches its server through [`connect`] (a [`Target`]: embedded through
//! `grl_server::app::start`, or at an address).
//!
//! - [`tasks`]: the simulated problems of the paper's section V — Wahba on S³ and SPD(3),
//!   orientation tracking and TM5-900 manipulability tracking — with their rewards `exp(−d)`;
//! - [`runner`]: runs one experiment (task × method × learner × seeds) with parallel workers,
//!   deterministic for any worker count, and evaluates the greedy mean policy;
//! - [`reproduce`]: the paper's PoWER and CMA-ES comparison, every experiment × 5 seeds;
//! - [`report`]: figures (PNG), CSVs and the markdown results table with Welch tests;
//! - [`bench`]: `Act` round-trip and throughput against the empty `Echo` RPC;
//! - [`load`]: a load generator (many concurrent workers) that checks the returns the server
//!   counted and its recording against what the workers were told;
//! - [`probe`]: a hostile client pushing every limit of a server, over gRPC and Zenoh;
//! - [`cli`]: the `grl` command (`run`, `reproduce`, `load`; `bench` in the binary) and the
//!   typed `--transport` flags;
//! - [`target`]: [`connect`], the one way a command reaches its server.
#![deny(missing_docs)]

pub mod ball;
pub mod bench;
pub mod cli;
pub mod load;
pub mod probe;
pub mod report;
pub mod reproduce;
pub mod routing;
pub mod runner;
pub mod study;
pub mod target;
pub mod tasks;

pub use target::{ConnectError, Connection, Target, connect};
