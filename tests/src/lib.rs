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

pub mod netns;
pub mod wan;

use grl_client::grpc::GrpcClient;
use grl_client::zenoh::ZenohClient;
use grl_client::{ClientError, ClientResult, GrlClient, StatusCode};
use grl_proto::v1 as pb;
use std::ffi::OsString;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a server may take to print its listening lines.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a server may take to exit after SIGTERM (it drains, checkpoints and finishes the
/// recording), or a short-lived process to run.
pub const EXIT_TIMEOUT: Duration = Duration::from_secs(30);
/// How long the helpers retry a call that may not be possible yet (UNAVAILABLE while every
/// candidate is in flight, a client connecting).
pub const RETRY_TIMEOUT: Duration = Duration::from_secs(30);

// ---------------------------------------------------------------------------------------------
// Finding the binary

/// The `grl-server` binary of this build (see the crate docs); built on first use if missing.
///
/// # Panics
///
/// If the binary is missing and cannot be built.
pub fn server_binary() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        if let Some(bin) = std::env::var_os("GRL_SERVER_BIN") {
            let bin = PathBuf::from(bin);
            assert!(bin.is_file(), "GRL_SERVER_BIN={} is not a file", bin.display());
            return bin;
        }
        locate_or_build("grl-server", "grl-server")
    })
    .clone()
}

/// The `grl-client` binary of this build (the experiments' command line: `load`, `run`, …;
/// found or built as [`server_binary`]).
pub fn client_binary() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| locate_or_build("grl-experiments", "grl-client")).clone()
}

/// The `tm-emulator` binary of this build (found or built as [`server_binary`]).
pub fn emulator_binary() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| locate_or_build("grl-robot-bridge", "tm-emulator")).clone()
}

/// The `grl-robot-bridge` binary of this build (found or built as [`server_binary`]).
pub fn bridge_binary() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| locate_or_build("grl-robot-bridge", "grl-robot-bridge")).clone()
}

/// Binary `name` of workspace package `package`, next to the test executable, built with
/// cargo when it is missing.
fn locate_or_build(package: &str, name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test executable's path");
    let mut dir = exe.parent().expect("the test executable's directory").to_path_buf();
    if dir.ends_with("deps") {
        dir.pop();
    }
    let bin = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    if bin.is_file() {
        return bin;
    }
    // `target/debug` holds the dev and test profiles (`cargo test` uses test), `target/release`
    // release and bench, and a custom profile has its own directory.
    let profile = match dir.file_name().and_then(|n| n.to_str()) {
        Some("debug") | None => "test",
        Some(other) => other,
    };
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| OsString::from(env!("CARGO")));
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let build = format!("cargo build -p {package} --bin {name} --profile {profile}");
    eprintln!("grl-tests: {} is missing; running `{build}`", bin.display());
    // The target dir of this executable (`CARGO_TARGET_DIR` when set), so that the binary lands
    // where it is looked for.
    let target_dir = dir.parent().unwrap_or(&dir);
    let status = Command::new(&cargo)
        .args(["build", "-p", package, "--bin", name, "--profile", profile, "--target-dir"])
        .arg(target_dir)
        .current_dir(&workspace)
        .status()
        .unwrap_or_else(|e| panic!("cannot run `{build}` ({}): {e}", Path::new(&cargo).display()));
    assert!(
        status.success() && bin.is_file(),
        "the {name} binary is missing at {} and `{build}` did not make it ({status}); run \
         `cargo build -p {package} --bin {name}` (or `cargo test --workspace`) first",
        bin.display()
    );
    bin
}

// ---------------------------------------------------------------------------------------------
// Running processes

/// Text collected from a child's pipe by a reader thread.
#[derive(Clone, Default)]
struct Collected(Arc<Mutex<String>>);

impl Collected {
    fn push_line(&self, line: &str) {
        let mut s = self.0.lock().unwrap_or_else(PoisonError::into_inner);
        s.push_str(line);
        s.push('\n');
    }

    fn text(&self) -> String {
        self.0.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }
}

/// Reads `pipe` line by line into `into` (and sends each line to `tx`, if given) until EOF.
fn collect(pipe: impl Read + Send + 'static, into: Collected, tx: Option<mpsc::Sender<String>>) -> JoinHandle<()> {
    std::thread::spawn(move || {
        let echo = std::env::var_os("GRL_E2E_ECHO").is_some();
        for line in BufReader::new(pipe).lines() {
            let Ok(line) = line else { break };
            if echo {
                eprintln!("[grl-server] {line}");
            }
            into.push_line(&line);
            if let Some(tx) = &tx {
                let _ = tx.send(line);
            }
        }
    })
}

/// Polls `child` until it exits or `timeout` passes.
fn wait_child(child: &mut Child, timeout: Duration) -> Option<ExitStatus> {
    let deadline = Instant::now() + timeout;
    loop {
        match child.try_wait() {
            Ok(Some(status)) => return Some(status),
            Ok(None) if Instant::now() >= deadline => return None,
            Ok(None) => std::thread::sleep(Duration::from_millis(10)),
            Err(e) => panic!("waiting for process {}: {e}", child.id()),
        }
    }
}

/// What a process that ran to its end printed.
#[derive(Debug)]
pub struct Finished {
    /// How it exited.
    pub status: ExitStatus,
    /// Everything on stdout.
    pub stdout: String,
    /// Everything on stderr.
    pub stderr: String,
}

/// Runs `cmd` (stdin closed) to its end, at most `timeout`; a process still running then is
/// killed and the call panics with what it printed.
pub fn run_with_timeout(mut cmd: Command, timeout: Duration) -> Finished {
    let what = format!("{cmd:?}");
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
    let (out, err) = (Collected::default(), Collected::default());
    let readers = [
        collect(child.stdout.take().expect("piped stdout"), out.clone(), None),
        collect(child.stderr.take().expect("piped stderr"), err.clone(), None),
    ];
    let Some(status) = wait_child(&mut child, timeout) else {
        let _ = child.kill();
        let _ = child.wait();
        panic!("{what} did not exit within {timeout:?}\nstdout:\n{}\nstderr:\n{}", out.text(), err.text());
    };
    for r in readers {
        let _ = r.join();
    }
    Finished { status, stdout: out.text(), stderr: err.text() }
}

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

/// Awaits `fut`, at most `timeout`; panics naming `what` if it takes longer.
pub async fn bounded<F: Future>(what: &str, timeout: Duration, fut: F) -> F::Output {
    match tokio::time::timeout(timeout, fut).await {
        Ok(out) => out,
        Err(_) => panic!("{what} did not finish within {timeout:?}"),
    }
}

// ---------------------------------------------------------------------------------------------
// The training problem

/// The number of target orientations (discrete states, steps per episode).
pub const TARGETS: usize = 4;

/// The target quaternions `(w, x, y, z)`: rotations by 0.5 + 0.4·k rad about fixed, distinct axes.
#[must_use]
pub fn targets() -> [[f64; 4]; TARGETS] {
    let axes: [[f64; 3]; TARGETS] = [[1.0, 0.0, 0.0], [0.0, 1.0, 1.0], [1.0, -2.0, 0.5], [-0.3, 0.2, 1.0]];
    std::array::from_fn(|k| {
        let a = axes[k];
        let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        let half = 0.5 * (0.5 + 0.4 * k as f64);
        let s = half.sin() / n;
        [half.cos(), s * a[0], s * a[1], s * a[2]]
    })
}

pub use grl_client::spec::sphere3;

/// The session: one S³ component with G-RL at a fixed base (the identity, given explicitly), a
/// `one_hot` policy over [`TARGETS`] states, CMA-ES with σ₀ = 0.3 and the default λ, `seed`.
#[must_use]
pub fn wahba_cmaes_spec(name: &str, seed: u64) -> pb::SessionSpec {
    let identity = pb::ManifoldPoint {
        point: Some(pb::manifold_point::Point::Quaternion(pb::Quaternion { w: 1.0, x: 0.0, y: 0.0, z: 0.0 })),
    };
    let grl = pb::Grl {
        base: Some(identity),
        local: Some(pb::LocalBase { kind: Some(pb::local_base::Kind::Fixed(pb::FixedBase {})) }),
    };
    pb::SessionSpec {
        name: name.into(),
        action_space: vec![pb::ComponentSpec {
            manifold: Some(sphere3()),
            parameterization: Some(pb::Parameterization { kind: Some(pb::parameterization::Kind::Grl(grl)) }),
        }],
        policy: Some(pb::PolicySpec {
            features: Some(pb::policy_spec::Features::OneHot(pb::OneHot { n: TARGETS as u32 })),
        }),
        learner: Some(pb::LearnerSpec {
            kind: Some(pb::learner_spec::Kind::Cmaes(pb::CmaesSpec { sigma0: 0.3, population: 0, mean0: vec![] })),
        }),
        seed,
        horizon: TARGETS as u32,
    }
}

/// The quaternion of a one-component action.
///
/// # Panics
///
/// If the action is not a single quaternion.
#[must_use]
pub fn action_quat(action: &[pb::ManifoldPoint]) -> [f64; 4] {
    match action {
        [pb::ManifoldPoint { point: Some(pb::manifold_point::Point::Quaternion(q)) }] => [q.w, q.x, q.y, q.z],
        other => panic!("expected one quaternion, got {other:?}"),
    }
}

/// The rotation-insensitive-to-sign angle between unit quaternions `q` and `t`:
/// `atan2(‖t − (q·t) q‖, |q·t|)`.
#[must_use]
pub fn antipodal_dist(q: [f64; 4], t: [f64; 4]) -> f64 {
    let c: f64 = q.iter().zip(&t).map(|(a, b)| a * b).sum();
    let s = t.iter().zip(&q).map(|(ti, qi)| (ti - c * qi).powi(2)).sum::<f64>().sqrt();
    s.atan2(c.abs())
}

/// The reward of step `k`: `exp(−d(a_k, t_k))`.
#[must_use]
pub fn step_reward(k: usize, action: &[pb::ManifoldPoint]) -> f64 {
    (-antipodal_dist(action_quat(action), targets()[k])).exp()
}

/// One rolled-out episode (all [`TARGETS`] steps, not yet reported).
#[derive(Debug, Clone)]
pub struct Rollout {
    /// The response to each step, in order.
    pub steps: Vec<pb::ActResponse>,
    /// The episode's return.
    pub episode_return: f64,
    /// Act calls made, including retries answered `UNAVAILABLE`.
    pub act_calls: usize,
}

impl Rollout {
    /// The episode id.
    #[must_use]
    pub fn episode_id(&self) -> &str {
        &self.steps[0].episode_id
    }

    /// The generation it rolled out.
    #[must_use]
    pub fn generation(&self) -> u64 {
        self.steps[0].generation
    }

    /// The candidate it rolled out.
    #[must_use]
    pub fn candidate(&self) -> u32 {
        self.steps[0].candidate
    }
}

/// `CreateSession`.
///
/// # Panics
///
/// If the call fails.
pub async fn create_session<C: GrlClient>(c: &C, spec: pb::SessionSpec) -> pb::SessionInfo {
    c.create_session(pb::CreateSessionRequest { spec: Some(spec) })
        .await
        .expect("CreateSession")
        .session
        .expect("CreateSession answers with the session")
}

/// `GetSession`.
///
/// # Panics
///
/// If the call fails.
pub async fn get_session<C: GrlClient>(c: &C, id: &str) -> pb::SessionInfo {
    c.get_session(pb::GetSessionRequest { session_id: id.into() })
        .await
        .expect("GetSession")
        .session
        .expect("GetSession answers with the session")
}

/// Starts an episode (Act at step 0 with an empty episode id), retrying while the server
/// answers `UNAVAILABLE` (every candidate in flight), for up to [`RETRY_TIMEOUT`]. Returns the
/// response and the number of Act calls made, or the first other error.
pub async fn start_episode<C: GrlClient>(c: &C, session_id: &str) -> ClientResult<(pb::ActResponse, usize)> {
    let deadline = Instant::now() + RETRY_TIMEOUT;
    let mut calls = 0;
    loop {
        calls += 1;
        match c.act(pb::ActRequest { session_id: session_id.into(), ..Default::default() }).await {
            Ok(r) => return Ok((r, calls)),
            Err(e) if e.code() == Some(StatusCode::Unavailable) && Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
            Err(e) => return Err(e),
        }
    }
}

/// Rolls out the rest of the episode that `first` started (steps 1.. with the same episode id)
/// and computes its return.
///
/// # Panics
///
/// If a step fails or is bound to another generation or candidate.
pub async fn finish_rollout<C: GrlClient>(
    c: &C,
    session_id: &str,
    first: pb::ActResponse,
    act_calls: usize,
) -> Rollout {
    let mut rollout = Rollout { episode_return: step_reward(0, &first.action), steps: vec![first], act_calls };
    for k in 1..TARGETS {
        let r = c
            .act(pb::ActRequest {
                session_id: session_id.into(),
                episode_id: rollout.episode_id().into(),
                step: k as u32,
                ..Default::default()
            })
            .await
            .unwrap_or_else(|e| panic!("Act step {k} of {}: {e}", rollout.episode_id()));
        rollout.act_calls += 1;
        assert_eq!((r.episode_id.as_str(), r.step), (rollout.episode_id(), k as u32));
        assert_eq!(
            (r.generation, r.candidate),
            (rollout.generation(), rollout.candidate()),
            "one candidate per episode"
        );
        rollout.episode_return += step_reward(k, &r.action);
        rollout.steps.push(r);
    }
    rollout
}

/// `ReportReturn` of a rollout.
pub async fn report<C: GrlClient>(
    c: &C,
    session_id: &str,
    rollout: &Rollout,
) -> ClientResult<pb::ReportReturnResponse> {
    report_id(c, session_id, rollout.episode_id(), rollout.episode_return).await
}

/// `ReportReturn` of episode `episode_id` with `episode_return`.
pub async fn report_id<C: GrlClient>(
    c: &C,
    session_id: &str,
    episode_id: &str,
    episode_return: f64,
) -> ClientResult<pb::ReportReturnResponse> {
    c.report_return(pb::ReportReturnRequest {
        session_id: session_id.into(),
        episode_id: episode_id.into(),
        episode_return: Some(episode_return),
        rewards: vec![],
    })
    .await
}

/// One whole episode, reported.
///
/// # Panics
///
/// If a call fails.
pub async fn run_episode<C: GrlClient>(c: &C, session_id: &str) -> (Rollout, pb::ReportReturnResponse) {
    let (first, calls) = start_episode(c, session_id).await.expect("starting an episode");
    let rollout = finish_rollout(c, session_id, first, calls).await;
    let resp = report(c, session_id, &rollout).await.expect("ReportReturn");
    (rollout, resp)
}

/// The status in a `ReportReturn` response.
#[must_use]
pub fn status_of(resp: &pb::ReportReturnResponse) -> &pb::LearnerStatus {
    resp.status.as_ref().expect("ReportReturn answers with the status")
}

/// The error code of a failed call (panics on success or a transport failure).
pub fn error_code<T: std::fmt::Debug>(result: ClientResult<T>) -> StatusCode {
    match result {
        Err(ClientError::Status { code, .. }) => code,
        other => panic!("expected a server error status, got {other:?}"),
    }
}

// ---------------------------------------------------------------------------------------------
// Checking recordings with the Python reader

/// The Python interpreter for `scripts/check_mcap.py` and the `rerun` CLI: `$GRL_PYTHON`, else
/// the project's test venv that `scripts/test.sh` creates (`$GRL_VENV`, default
/// `~/.cache/grl-venv`) when it exists, else `python3`. So a plain `cargo test` after one
/// `scripts/test.sh` finds the Python packages without further set-up.
#[must_use]
pub fn python() -> OsString {
    if let Some(p) = std::env::var_os("GRL_PYTHON").filter(|p| !p.is_empty()) {
        return p;
    }
    let venv = std::env::var_os("GRL_VENV")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| Path::new(&h).join(".cache/grl-venv")));
    match venv.map(|v| v.join("bin/python")) {
        Some(p) if p.is_file() => p.into_os_string(),
        _ => "python3".into(),
    }
}

/// Runs `scripts/check_mcap.py` (with `--allow-truncated` when asked) on `files` and returns
/// its JSON report.
///
/// # Panics
///
/// If the script fails (its output is in the message) or prints no JSON.
#[must_use]
pub fn check_mcap(files: &[PathBuf], allow_truncated: bool) -> serde_json::Value {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/check_mcap.py");
    let mut cmd = Command::new(python());
    cmd.arg(script);
    if allow_truncated {
        cmd.arg("--allow-truncated");
    }
    cmd.args(files);
    let out = run_with_timeout(cmd, EXIT_TIMEOUT);
    let hint = if out.status.code() == Some(2) {
        " (the Python packages are missing: pip install -r scripts/requirements-test.txt, and set GRL_PYTHON)"
    } else {
        ""
    };
    assert!(
        out.status.success(),
        "check_mcap.py{} {files:?} failed ({}){hint}\nstdout:\n{}\nstderr:\n{}",
        if allow_truncated { " --allow-truncated" } else { "" },
        out.status,
        out.stdout,
        out.stderr
    );
    let json = out.stdout.lines().last().unwrap_or_default();
    serde_json::from_str(json).unwrap_or_else(|e| panic!("check_mcap.py printed no JSON ({e}):\n{}", out.stdout))
}

/// The count of `topic` in a [`check_mcap`] report (0 when absent).
#[must_use]
pub fn topic_count(report: &serde_json::Value, topic: &str) -> u64 {
    report["topics"][topic].as_u64().unwrap_or(0)
}

// ---------------------------------------------------------------------------------------------
// Other binaries (the robot bridge and the emulator)

/// A running child process of any of the workspace's binaries, its output collected; killed on
/// drop (its output is printed when the test is failing).
pub struct ChildProcess {
    name: String,
    child: Child,
    stdout: Collected,
    stderr: Collected,
    readers: Vec<JoinHandle<()>>,
    status: Option<ExitStatus>,
}

impl std::fmt::Debug for ChildProcess {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChildProcess").field("name", &self.name).field("pid", &self.child.id()).finish_non_exhaustive()
    }
}

impl ChildProcess {
    /// Starts `bin` with `args` in `dir` (stdin closed).
    ///
    /// # Panics
    /// If it cannot be started.
    pub fn spawn(bin: &Path, args: &[String], dir: &Path) -> ChildProcess {
        let mut cmd = Command::new(bin);
        cmd.args(args)
            .current_dir(dir)
            .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "info,zenoh=warn".into()));
        ChildProcess::start(cmd, None)
    }

    /// Starts `cmd` (stdin closed, both pipes collected); each stdout line also goes to `lines`.
    ///
    /// # Panics
    /// If it cannot be started.
    pub fn start(mut cmd: Command, lines: Option<mpsc::Sender<String>>) -> ChildProcess {
        let name =
            Path::new(cmd.get_program()).file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", Path::new(cmd.get_program()).display()));
        let (stdout, stderr) = (Collected::default(), Collected::default());
        let readers = vec![
            collect(child.stdout.take().expect("piped stdout"), stdout.clone(), lines),
            collect(child.stderr.take().expect("piped stderr"), stderr.clone(), None),
        ];
        ChildProcess { name, child, stdout, stderr, readers, status: None }
    }

    /// Everything on stdout so far.
    #[must_use]
    pub fn stdout(&self) -> String {
        self.stdout.text()
    }

    /// Everything on stderr so far.
    #[must_use]
    pub fn stderr(&self) -> String {
        self.stderr.text()
    }

    /// Lines of stdout and stderr that contain `needle`.
    #[must_use]
    pub fn count(&self, needle: &str) -> usize {
        self.stdout().lines().chain(self.stderr().lines()).filter(|l| l.contains(needle)).count()
    }

    /// Waits (polling, at most `timeout`) until `count(needle) >= n`.
    ///
    /// # Panics
    /// When it does not happen in time or the process exits first (with its output).
    pub fn wait_count(&mut self, needle: &str, n: usize, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        while self.count(needle) < n {
            if let Ok(Some(status)) = self.child.try_wait() {
                std::thread::sleep(Duration::from_millis(100));
                panic!("{} exited ({status}) before printing '{needle}' {n} times\n{}", self.name, self.output());
            }
            assert!(
                Instant::now() < deadline,
                "{} did not print '{needle}' {n} times within {timeout:?}\n{}",
                self.name,
                self.output()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Both pipes, labelled.
    #[must_use]
    pub fn output(&self) -> String {
        format!("--- {} stdout:\n{}--- {} stderr:\n{}---", self.name, self.stdout(), self.name, self.stderr())
    }

    /// Polls until the process exits or `timeout` passes.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = wait_child(&mut self.child, timeout);
            if self.status.is_some() {
                for r in self.readers.drain(..) {
                    let _ = r.join();
                }
            }
        }
        self.status
    }

    /// Sends `signal` (e.g. `INT`, `TERM`, `KILL`) with `kill`.
    ///
    /// # Panics
    /// If `kill` fails.
    pub fn signal(&self, signal: &str) {
        let pid = self.child.id().to_string();
        let sent = Command::new("kill").args([format!("-{signal}"), pid.clone()]).status().expect("cannot run `kill`");
        assert!(sent.success(), "`kill -{signal} {pid}` failed: {sent}");
    }

    /// SIGKILL and wait.
    pub fn kill_hard(&mut self) -> ExitStatus {
        if let Some(status) = self.status {
            return status;
        }
        let _ = self.child.kill();
        self.wait_timeout(EXIT_TIMEOUT).unwrap_or_else(|| panic!("{} survived SIGKILL", self.name))
    }
}

impl Drop for ChildProcess {
    fn drop(&mut self) {
        if self.status.is_none() {
            let _ = self.child.kill();
            let _ = wait_child(&mut self.child, EXIT_TIMEOUT);
        }
        if std::thread::panicking() {
            eprintln!("{}", self.output());
        }
    }
}

/// A free loopback TCP port (bound and released: for a process that must be restarted on the
/// same port).
#[must_use]
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("a free port")
}
