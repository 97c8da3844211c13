//! The `grl-server` binary as a child process: started on ephemeral loopback ports, its real
//! ports read from its stdout, clients connected to it, stopped by SIGTERM or SIGKILL.

use crate::process::{ChildProcess, Finished, run_with_timeout};
use crate::{EXIT_TIMEOUT, RETRY_TIMEOUT, STARTUP_TIMEOUT, server_binary};
use grl_client::grpc::GrpcClient;
use grl_client::zenoh::ZenohClient;
use grl_client::{ClientResult, GrlClient};
use grl_proto::v1 as pb;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Runs the server binary with exactly `args` (in a fresh temporary working directory, no
/// `GRL_SERVER_CONFIG`) until it exits, at most `timeout`: for invocations that must fail.
pub fn run_server_to_exit(args: &[&str], timeout: Duration) -> Finished {
    let dir = tempfile::Builder::new().prefix("grl-e2e-").tempdir().expect("a temporary directory");
    let mut cmd = Command::new(server_binary());
    cmd.args(args).current_dir(dir.path()).env_remove("GRL_SERVER_CONFIG");
    run_with_timeout(cmd, timeout)
}

const GRPC_LINE: &str = "grl-server: gRPC listening on ";
const ZENOH_LINE: &str = "grl-server: zenoh listening on ";

/// A running `grl-server` child process with its own temporary directory; killed on drop.
pub struct ServerProcess {
    process: ChildProcess,
    dir: tempfile::TempDir,
    grpc_addr: Option<String>,
    zenoh_endpoints: Vec<String>,
}

impl std::fmt::Debug for ServerProcess {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerProcess")
            .field("pid", &self.process.child.id())
            .field("dir", &self.dir.path())
            .field("grpc_addr", &self.grpc_addr)
            .field("zenoh_endpoints", &self.zenoh_endpoints)
            .field("status", &self.process.status)
            .finish_non_exhaustive()
    }
}

impl ServerProcess {
    /// Starts `grl-server` with `args` in a fresh temporary directory (also its working
    /// directory) and waits (at most [`STARTUP_TIMEOUT`]) until it prints its listening lines.
    ///
    /// Unless `args` say otherwise, it listens on `127.0.0.1:0` (gRPC) and `tcp/127.0.0.1:0`
    /// (Zenoh), records to [`ServerProcess::record_dir`] and checkpoints to
    /// [`ServerProcess::default_checkpoint`]: a default is left out when `args` hold its flag
    /// (`--grpc-listen`/`--no-grpc`, `--zenoh-listen`/`--no-zenoh`, `--record-dir`/`--no-record`,
    /// `--checkpoint`).
    ///
    /// # Panics
    ///
    /// If the binary cannot be started, exits early, prints a zenoh port 0, or does not listen in
    /// time (with its stdout and stderr in the message).
    pub fn spawn(args: &[&str]) -> ServerProcess {
        ServerProcess::spawn_command(Command::new(server_binary()), args)
    }

    /// As [`ServerProcess::spawn`], with `program`: a command that runs the binary (e.g.
    /// [`netns::Lab::command`] on a lab host), to which the arguments are added.
    ///
    /// # Panics
    ///
    /// As [`ServerProcess::spawn`].
    pub fn spawn_command(program: Command, args: &[&str]) -> ServerProcess {
        let dir = tempfile::Builder::new().prefix("grl-e2e-").tempdir().expect("a temporary directory");
        let has = |flag: &str| args.iter().any(|a| *a == flag || a.starts_with(&format!("{flag}=")));
        let mut full: Vec<OsString> = Vec::new();
        if !has("--grpc-listen") && !has("--no-grpc") {
            full.extend(["--grpc-listen".into(), "127.0.0.1:0".into()]);
        }
        if !has("--zenoh-listen") && !has("--no-zenoh") {
            full.extend(["--zenoh-listen".into(), "tcp/127.0.0.1:0".into()]);
        }
        if !has("--record-dir") && !has("--no-record") {
            full.extend(["--record-dir".into(), dir.path().join("recordings").into_os_string()]);
        }
        if !has("--checkpoint") {
            full.extend(["--checkpoint".into(), dir.path().join("checkpoint.json").into_os_string()]);
        }
        full.extend(args.iter().map(OsString::from));
        let (want_grpc, want_zenoh) = (!has("--no-grpc"), !has("--no-zenoh"));

        let mut cmd = program;
        cmd.args(&full).current_dir(dir.path()).env_remove("GRL_SERVER_CONFIG");
        let (tx, rx) = mpsc::channel();
        let process = ChildProcess::start(cmd, Some(tx));
        let mut server = ServerProcess { process, dir, grpc_addr: None, zenoh_endpoints: Vec::new() };

        let deadline = Instant::now() + STARTUP_TIMEOUT;
        while (want_grpc && server.grpc_addr.is_none()) || (want_zenoh && server.zenoh_endpoints.is_empty()) {
            match rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(line) => {
                    if let Some(addr) = line.strip_prefix(GRPC_LINE) {
                        server.grpc_addr = Some(addr.trim().to_string());
                    } else if let Some(endpoint) = line.strip_prefix(ZENOH_LINE) {
                        let endpoint = endpoint.trim().to_string();
                        assert!(
                            !endpoint.ends_with(":0"),
                            "grl-server printed the zenoh endpoint {endpoint} with port 0, not the bound port"
                        );
                        server.zenoh_endpoints.push(endpoint);
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    server.kill_hard();
                    panic!(
                        "grl-server {full:?} did not print its listening lines within {STARTUP_TIMEOUT:?}\n{}",
                        server.output()
                    );
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    let status = server.wait_timeout(EXIT_TIMEOUT);
                    panic!("grl-server {full:?} exited ({status:?}) before listening\n{}", server.output());
                }
            }
        }
        server
    }

    /// The process id.
    #[must_use]
    pub fn pid(&self) -> u32 {
        self.process.child.id()
    }

    /// The gRPC address it listens on (`127.0.0.1:PORT`).
    ///
    /// # Panics
    ///
    /// If it does not serve gRPC.
    #[must_use]
    pub fn grpc_addr(&self) -> &str {
        self.grpc_addr.as_deref().expect("this server does not serve gRPC")
    }

    /// The first Zenoh endpoint it listens on (`tcp/127.0.0.1:PORT`).
    ///
    /// # Panics
    ///
    /// If it does not listen on Zenoh.
    #[must_use]
    pub fn zenoh_endpoint(&self) -> &str {
        self.zenoh_endpoints.first().expect("this server does not listen on Zenoh")
    }

    /// Every Zenoh endpoint it printed.
    #[must_use]
    pub fn zenoh_endpoints(&self) -> &[String] {
        &self.zenoh_endpoints
    }

    /// Its temporary directory (removed when this value is dropped).
    #[must_use]
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// The default recording directory, `<dir>/recordings`.
    #[must_use]
    pub fn record_dir(&self) -> PathBuf {
        self.dir.path().join("recordings")
    }

    /// The default checkpoint file, `<dir>/checkpoint.json`.
    #[must_use]
    pub fn default_checkpoint(&self) -> PathBuf {
        self.dir.path().join("checkpoint.json")
    }

    /// The `.mcap` files in [`ServerProcess::record_dir`], sorted by name.
    #[must_use]
    pub fn recordings(&self) -> Vec<PathBuf> {
        let Ok(entries) = std::fs::read_dir(self.record_dir()) else { return Vec::new() };
        let mut files: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        files.sort();
        files
    }

    /// Everything it printed on stdout so far.
    #[must_use]
    pub fn stdout(&self) -> String {
        self.process.stdout()
    }

    /// Everything it printed on stderr so far.
    #[must_use]
    pub fn stderr(&self) -> String {
        self.process.stderr()
    }

    /// Stdout and stderr, for failure messages.
    #[must_use]
    pub fn output(&self) -> String {
        self.process.output()
    }

    /// A gRPC client of it (retrying the connection for up to [`RETRY_TIMEOUT`]).
    pub async fn grpc(&self) -> GrpcClient {
        let addr = self.grpc_addr().to_string();
        retry_connect("gRPC", || GrpcClient::connect(&addr), |_| async { Ok(()) }).await
    }

    /// A Zenoh client of it, once its queryables answer (an `Echo` goes through); retries for up
    /// to [`RETRY_TIMEOUT`].
    pub async fn zenoh(&self) -> ZenohClient {
        let endpoints = vec![self.zenoh_endpoint().to_string()];
        retry_connect(
            "Zenoh",
            || {
                let endpoints = endpoints.clone();
                async move { ZenohClient::connect(&endpoints).await.map(|c| c.with_timeout(Duration::from_secs(10))) }
            },
            |c: ZenohClient| async move { c.echo(pb::EchoRequest { payload: b"ping".to_vec() }).await.map(|_| ()) },
        )
        .await
    }

    /// Polls until the process exits or `timeout` passes.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        self.process.wait_timeout(timeout)
    }

    /// Kills it with SIGKILL (a crash: no final checkpoint, no recording footer) and waits.
    pub fn kill_hard(&mut self) -> ExitStatus {
        self.process.kill_hard()
    }

    /// Sends SIGTERM (a clean shutdown) and waits at most [`EXIT_TIMEOUT`] for the exit.
    ///
    /// # Panics
    ///
    /// If `kill -TERM` fails or the process does not exit in time (it is then killed).
    pub fn terminate(&mut self) -> ExitStatus {
        if let Some(status) = self.process.status {
            return status;
        }
        self.process.signal("TERM");
        match self.wait_timeout(EXIT_TIMEOUT) {
            Some(status) => status,
            None => {
                self.kill_hard();
                panic!("grl-server {} did not exit within {EXIT_TIMEOUT:?} of SIGTERM\n{}", self.pid(), self.output());
            }
        }
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        // The process itself is killed (and its output printed on a failing test) when
        // `process` drops, right after this.
        if std::thread::panicking() {
            eprintln!("grl-server {} ran in {}", self.pid(), self.dir.path().display());
        }
    }
}

/// Connects with `connect` and checks the client with `ready`, retrying both for up to
/// [`RETRY_TIMEOUT`].
async fn retry_connect<C, F, Fut, R, RFut>(what: &str, connect: F, ready: R) -> C
where
    C: Clone,
    F: Fn() -> Fut,
    Fut: Future<Output = ClientResult<C>>,
    R: Fn(C) -> RFut,
    RFut: Future<Output = ClientResult<()>>,
{
    let deadline = Instant::now() + RETRY_TIMEOUT;
    loop {
        let err = match connect().await {
            Ok(c) => match ready(c.clone()).await {
                Ok(()) => return c,
                Err(e) => e,
            },
            Err(e) => e,
        };
        assert!(Instant::now() < deadline, "{what} client not ready within {RETRY_TIMEOUT:?}: {err}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
