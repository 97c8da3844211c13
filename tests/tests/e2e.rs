//! End-to-end tests: each starts the real `grl-server` binary (see `grl_tests::ServerProcess`) on
//! ephemeral loopback ports and drives it over gRPC and Zenoh with the real clients.
//!
//! - `training`: a CMA-ES session trained by concurrent workers to completion over each transport,
//!   and seen identically through the other transport.
//! - `resume`: SIGKILL mid-generation and `--resume` lose and double-count nothing (the final
//!   learner state equals an uninterrupted run's bit for bit).
//! - `recording`: the MCAP recording survives SIGKILL up to the last `Checkpoint` and is complete
//!   after SIGTERM (read by the server's reader and by Python's `mcap`).
//! - `dashboard`: `--dashboard save=FILE.rrd` writes a file that the `rerun` CLI of the matching
//!   version verifies and lists with every expected entity.
//! - `robot`: the robot bridge, the TM5 emulator and the server as real binaries; camera, server
//!   and robot lost and back mid-run; Ctrl-C.
//! - `faults`: `grl load` against the server with its invariants checked; load workers
//!   killed mid-episode (leases reissue their candidates); the server SIGKILLed under load and
//!   resumed (no generation repeated, θ continues; returns lost since the last checkpoint counted).
//! - `health`: `grpc.health.v1` reports the service SERVING; a bad config file fails the start.
//! - `multihost`: real binaries on several hosts made of network namespaces (root only): sharded
//!   sessions trained through a Zenoh router from other hosts; a worker host cut off and back.
//! - `failover`: a primary and a standby server sharing a checkpoint directory, workers on two
//!   other hosts through a router: the primary's host dies mid-run and the standby takes over
//!   (nothing acknowledged lost, nothing counted twice); the primary restarted stands by; a
//!   primary cut off from the network is fenced and exits.
//! - `wan`: hosts behind a user-space link with delay and loss (root only): the link's delay and
//!   loss measured; training across 100 ms / 1 % loss and through a Zenoh router that restarts,
//!   nothing acknowledged lost or counted twice; the 5 ms benchmark (ignored).
//! - `stops`: every order of clean stops, crashes, resumes and failover takeovers of servers
//!   sharing one checkpoint, and crashes at random moments of a new session's first second:
//!   every acknowledged return (and session) is counted after each; a second server on a
//!   checkpoint in use is refused.
//! - `probes`: every limit pushed once over gRPC and Zenoh (`grl probe`'s list): typed
//!   codes naming the limit, and the server serves afterwards; floods of idle connections lock no
//!   new Zenoh client out; at the open-file limit the gRPC accept loop waits instead of spinning
//!   and recovers; the binary raises its open-file limit to the hard one.

#[path = "e2e/dashboard.rs"]
mod dashboard;
#[path = "e2e/failover.rs"]
mod failover;
#[path = "e2e/faults.rs"]
mod faults;
#[path = "e2e/health.rs"]
mod health;
#[path = "e2e/multihost.rs"]
mod multihost;
#[path = "e2e/probes.rs"]
mod probes;
#[path = "e2e/recording.rs"]
mod recording;
#[path = "e2e/resume.rs"]
mod resume;
#[path = "e2e/robot.rs"]
mod robot;
#[path = "e2e/stops.rs"]
mod stops;
#[path = "e2e/training.rs"]
mod training;
#[path = "e2e/wan.rs"]
mod wan;
