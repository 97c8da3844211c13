//! Running child processes with bounded waits: to their end ([`run_with_timeout`]), or as a
//! [`ChildProcess`] killed on drop, their output collected.

use crate::EXIT_TIMEOUT;
use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Text collected from a child's pipe by a reader thread.
#[derive(Clone, Default)]
pub(crate) struct Collected(Arc<Mutex<String>>);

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
pub(crate) fn collect(
    pipe: impl Read + Send + 'static,
    into: Collected,
    tx: Option<mpsc::Sender<String>>,
) -> JoinHandle<()> {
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
pub(crate) fn wait_child(child: &mut Child, timeout: Duration) -> Option<ExitStatus> {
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

/// A running child process of any of the workspace's binaries, its output collected; killed on
/// drop (its output is printed when the test is failing).
pub struct ChildProcess {
    name: String,
    pub(crate) child: Child,
    stdout: Collected,
    stderr: Collected,
    readers: Vec<JoinHandle<()>>,
    pub(crate) status: Option<ExitStatus>,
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
