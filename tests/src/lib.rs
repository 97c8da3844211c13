//! Helpers for the end-to-end tests: finding, starting and stopping the real `grl-server` binary,
//! and the small training problem the tests drive it with.
//!
//! The tests in `tests/tests/` treat the server as a black box, as a rollout worker would: they
//! start the binary as a child process ([`ServerProcess::spawn`]) on ephemeral loopback ports,
//! read the real ports from the lines it prints on stdout, and talk to it only through the real
//! clients ([`grl_client::grpc::GrpcClient`], [`grl_client::zenoh::ZenohClient`]) and through the
//! files it leaves behind (MCAP recordings, checkpoints). Stopping is explicit: SIGKILL
//! ([`ServerProcess::kill_hard`]) to simulate a crash, SIGTERM ([`ServerProcess::terminate`]) for
//! a clean shutdown; dropping a [`ServerProcess`] kills it, so a failing test never leaks a
//! server.
//!
//! Every wait is bounded ([`STARTUP_TIMEOUT`], [`EXIT_TIMEOUT`], [`bounded`]), so a hung binary
//! fails a test instead of hanging the run; on failure the server's stderr is printed.
//!
//! # The binary
//!
//! [`server_binary`] finds `grl-server` next to the test executable (`target/<profile>/deps/<test>`
//! → `target/<profile>/grl-server`): `cargo test --workspace` builds it there because the server
//! package has integration tests. When it is missing (e.g. `cargo test -p grl-tests` on a fresh
//! target dir), it is built once with `cargo build -p grl-server --bin grl-server --profile
//! <profile> --target-dir <the test's target dir>` (so into `CARGO_TARGET_DIR` when that is where
//! the tests were built). `GRL_SERVER_BIN` overrides the path. Note that an existing binary is used as it is, even if the server's
//! sources changed since it was built.
//!
//! # The training problem
//!
//! Wahba-like and deterministic: one S³ component with G-RL at a fixed base, a `one_hot` policy
//! over [`TARGETS`] fixed target quaternions (step `k` of an episode is discrete state `k`), and
//! the return `Σ_k exp(−d(a_k, t_k))` with the antipodal-aware angle `d` (at most [`TARGETS`]).
//! The same seed gives the same candidates and so, bit for bit, the same returns.
#![deny(missing_docs)]

mod binaries;
mod mcap;
pub mod netns;
mod problem;
mod process;
mod server;
pub mod wan;

pub use binaries::{bridge_binary, emulator_binary, grl_binary, server_binary};
pub use mcap::{check_mcap, python, topic_count};
pub use problem::{
    Rollout, TARGETS, action_quat, antipodal_dist, create_session, error_code, finish_rollout, get_session, report,
    report_id, run_episode, sphere3, start_episode, status_of, step_reward, targets, wahba_cmaes_spec,
};
pub use process::{ChildProcess, Finished, free_port, run_with_timeout};
pub use server::{ServerProcess, run_server_to_exit};

use std::time::Duration;

/// How long a server may take to print its listening lines.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a server may take to exit after SIGTERM (it drains, checkpoints and finishes the
/// recording), or a short-lived process to run.
pub const EXIT_TIMEOUT: Duration = Duration::from_secs(30);
/// How long the helpers retry a call that may not be possible yet (UNAVAILABLE while every
/// candidate is in flight, a client connecting).
pub const RETRY_TIMEOUT: Duration = Duration::from_secs(30);

/// Awaits `fut`, at most `timeout`; panics naming `what` if it takes longer.
pub async fn bounded<F: Future>(what: &str, timeout: Duration, fut: F) -> F::Output {
    match tokio::time::timeout(timeout, fut).await {
        Ok(out) => out,
        Err(_) => panic!("{what} did not finish within {timeout:?}"),
    }
}
