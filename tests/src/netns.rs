//! Test hosts on real network namespaces, for multi-host tests on one machine.
//!
//! A [`Lab`] is a set of hosts, each its own network namespace with one interface `eth0`
//! (a veth) at `198.18.0.<i>/24` — the range reserved for network benchmarking (RFC 2544), never
//! routed — whose other end sits on a Linux bridge in a private "switch" namespace. Nothing is
//! created in the machine's own namespace: every link is made inside the lab's namespaces, and
//! the machine's interfaces, routes and addresses are never touched.
//!
//! Programs run on a host through `ip netns exec` ([`Lab::command`]); a host can be cut off
//! ([`Lab::set_link`]: its switch port down = a partition) and killed ([`Lab::kill_host`]: every
//! process in its namespace, SIGKILL). Dropping the lab kills what still runs in it and deletes
//! every namespace, also when the test failed (a panic unwinds through the drop); namespaces of
//! an earlier run whose process is gone are removed when the next lab is created.
//!
//! Needs root (or CAP_SYS_ADMIN + CAP_NET_ADMIN) and `ip` from iproute2; [`Lab::create`] says
//! why when it cannot, and tests skip with that message. The kernel here has no `netem` qdisc, so
//! delay and loss come from a user-space link between two groups of hosts
//! ([`crate::wan::WanLink`]), not from `tc`.

use std::net::Ipv4Addr;
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The prefix of every namespace a lab creates (`grl-lab-<pid>-<lab>-<host>`).
const PREFIX: &str = "grl-lab-";

/// Why a lab cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum LabError {
    /// `ip` is missing or namespaces cannot be created (not root, no CAP_SYS_ADMIN, a sandbox).
    #[error("network namespaces are not available here: {0}")]
    Unavailable(String),
    /// A setup command failed.
    #[error("`{command}` failed: {stderr}")]
    Command {
        /// The command line.
        command: String,
        /// What it printed on stderr.
        stderr: String,
    },
    /// A host name given twice, or too many hosts for the /24.
    #[error("bad lab layout: {0}")]
    Layout(String),
}

/// One host of a lab.
#[derive(Debug, Clone)]
pub struct Host {
    /// The name the test gave it.
    pub name: String,
    /// Its network namespace.
    pub namespace: String,
    /// Its address on the lab's network.
    pub addr: Ipv4Addr,
    /// Its port on the switch (in the switch namespace).
    port: String,
}

/// Hosts on one switched network; see the module docs.
#[derive(Debug)]
pub struct Lab {
    switch: String,
    hosts: Vec<Host>,
}

/// Runs `ip` with `args`, failing with its stderr.
pub(crate) fn ip(args: &[&str]) -> Result<Output, LabError> {
    let output =
        Command::new("ip").args(args).output().map_err(|e| LabError::Unavailable(format!("cannot run `ip`: {e}")))?;
    if output.status.success() {
        Ok(output)
    } else {
        Err(LabError::Command {
            command: format!("ip {}", args.join(" ")),
            stderr: String::from_utf8_lossy(&output.stderr).trim().to_string(),
        })
    }
}

/// Deletes the namespaces of earlier runs whose process no longer exists.
fn remove_stale_namespaces() {
    let Ok(list) = ip(&["netns", "list"]) else { return };
    for line in String::from_utf8_lossy(&list.stdout).lines() {
        let Some(name) = line.split_whitespace().next() else { continue };
        let Some(rest) = name.strip_prefix(PREFIX) else { continue };
        let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else { continue };
        if !std::path::Path::new(&format!("/proc/{pid}")).exists() {
            kill_namespace_processes(name);
            let _ = ip(&["netns", "del", name]);
        }
    }
}

/// SIGKILLs every process in namespace `ns`.
fn kill_namespace_processes(ns: &str) {
    let Ok(pids) = ip(&["netns", "pids", ns]) else { return };
    for pid in String::from_utf8_lossy(&pids.stdout).split_whitespace() {
        let _ = Command::new("kill").args(["-9", pid]).output();
    }
}

impl Lab {
    /// Creates hosts `names` (in this order at 198.18.0.1, .2, …) on one switch.
    ///
    /// # Errors
    ///
    /// [`LabError::Unavailable`] when namespaces cannot be created here (the caller skips);
    /// [`LabError::Command`] when a later setup step fails (whatever was made is removed).
    pub fn create(names: &[&str]) -> Result<Lab, LabError> {
        static LABS: AtomicUsize = AtomicUsize::new(0);
        if names.is_empty() || names.len() > 250 {
            return Err(LabError::Layout(format!("{} hosts (1 to 250)", names.len())));
        }
        for (i, name) in names.iter().enumerate() {
            if names[..i].contains(name) || name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric()) {
                return Err(LabError::Layout(format!("host name '{name}' (unique, ASCII letters and digits)")));
            }
        }
        remove_stale_namespaces();
        let base = format!("{PREFIX}{}-{}", std::process::id(), LABS.fetch_add(1, Ordering::Relaxed));
        let switch = format!("{base}-switch");
        ip(&["netns", "add", &switch]).map_err(|e| LabError::Unavailable(e.to_string()))?;
        // From here on, dropping `lab` removes what was made.
        let mut lab = Lab { switch, hosts: Vec::new() };
        ip(&["-n", &lab.switch, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &lab.switch, "link", "set", "br0", "up"])?;
        for (i, name) in names.iter().enumerate() {
            let namespace = format!("{base}-{name}");
            ip(&["netns", "add", &namespace])?;
            let addr = Ipv4Addr::new(198, 18, 0, u8::try_from(i + 1).unwrap_or(u8::MAX));
            let port = format!("p{i}");
            lab.hosts.push(Host { name: (*name).to_string(), namespace: namespace.clone(), addr, port: port.clone() });
            ip(&[
                "-n",
                &lab.switch,
                "link",
                "add",
                &port,
                "type",
                "veth",
                "peer",
                "name",
                "eth0",
                "netns",
                &namespace,
            ])?;
            ip(&["-n", &lab.switch, "link", "set", &port, "master", "br0", "up"])?;
            ip(&["-n", &namespace, "addr", "add", &format!("{addr}/24"), "dev", "eth0"])?;
            ip(&["-n", &namespace, "link", "set", "eth0", "up"])?;
            ip(&["-n", &namespace, "link", "set", "lo", "up"])?;
        }
        Ok(lab)
    }

    /// The host named `name`.
    ///
    /// # Panics
    ///
    /// When the lab has no such host (a test bug).
    #[must_use]
    pub fn host(&self, name: &str) -> &Host {
        self.hosts.iter().find(|h| h.name == name).unwrap_or_else(|| panic!("the lab has no host '{name}'"))
    }

    /// The hosts, in creation order.
    #[must_use]
    pub fn hosts(&self) -> &[Host] {
        &self.hosts
    }

    /// The switch's namespace (its bridge `br0` joins the hosts' ports).
    pub(crate) fn switch_namespace(&self) -> &str {
        &self.switch
    }

    /// Host `name`'s port on the switch (in [`Lab::switch_namespace`]).
    pub(crate) fn switch_port(&self, name: &str) -> &str {
        &self.host(name).port
    }

    /// `program` to run on host `name` (`ip netns exec <ns> program`); add arguments and spawn.
    #[must_use]
    pub fn command(&self, name: &str, program: &std::path::Path) -> Command {
        let mut cmd = Command::new("ip");
        cmd.arg("netns").arg("exec").arg(&self.host(name).namespace).arg(program);
        cmd
    }

    /// Connects (`up`) or cuts off (`!up`) host `name`: its switch port goes up or down, so
    /// nothing passes in either direction while its processes keep running.
    ///
    /// # Errors
    ///
    /// When `ip` fails.
    pub fn set_link(&self, name: &str, up: bool) -> Result<(), LabError> {
        let port = &self.host(name).port;
        ip(&["-n", &self.switch, "link", "set", port, if up { "up" } else { "down" }]).map(drop)
    }

    /// SIGKILLs every process on host `name` (a machine that dies), and cuts its link.
    ///
    /// # Errors
    ///
    /// When `ip` fails.
    pub fn kill_host(&self, name: &str) -> Result<(), LabError> {
        kill_namespace_processes(&self.host(name).namespace);
        self.set_link(name, false)
    }
}

impl Drop for Lab {
    fn drop(&mut self) {
        for host in &self.hosts {
            kill_namespace_processes(&host.namespace);
            if let Err(e) = ip(&["netns", "del", &host.namespace]) {
                eprintln!("lab teardown: {e}");
            }
        }
        if let Err(e) = ip(&["netns", "del", &self.switch]) {
            eprintln!("lab teardown: {e}");
        }
    }
}
