//! Failover: a standby server takes over a primary's sessions when the primary is gone, and the
//! primary, if it is in fact still running, stops serving them (fencing) — no split brain.
//!
//! # Pieces
//!
//! * **Names and liveliness.** A server with `[failover] name = "A"` declares the Zenoh liveliness
//!   token `grl/v1/servers/A` while it serves. Zenoh withdraws the token when the server stops,
//!   crashes, or loses its links for longer than its lease (`zenoh.lease_ms`).
//! * **The owner file** `<checkpoint>.owner` on the storage the servers share (a shared volume; a
//!   directory in the tests): `{"owner":"A","epoch":3,"since_unix_ms":…}`, replaced atomically
//!   (write, fsync, rename, fsync the directory). The server named there, at that epoch, is the
//!   only one allowed to serve the checkpoint's sessions, append to their return journal and
//!   write the checkpoint.
//! * **A primary** (a name, no `standby_for`) claims the file at start (epoch + 1) when it is
//!   absent or names itself. If it names another server, that server took over while this one
//!   was away: this one starts as *its* standby instead (so a primary that comes back never
//!   serves sessions the standby owns).
//! * **A standby** (`standby_for = "A"`) opens Zenoh, serves nothing, and watches A's token (a
//!   liveliness query every `check_interval_ms`). When
//!   the token, once seen, disappears and stays gone for `takeover_grace_ms` (a router restart
//!   or a short link loss brings it back within that time), and this server still reaches some
//!   other Zenoh node (a standby that is itself cut off must not take over), it claims the owner
//!   file (epoch + 1), waits `takeover_grace_ms` again so that a primary that is still running
//!   sees the claim (below) and stops, checks that its claim still stands (two standbys: the
//!   later rename wins, the other goes back to watching), and then resumes the sessions from the
//!   checkpoint and its return journal — exactly as `--resume` does — and serves them.
//! * **Fencing.** The server that holds a claim re-reads the owner file before every journal
//!   append (one `stat` when the file did not change) and every checkpoint write, and every
//!   `check_interval_ms` in the background. Once the file names someone else the server is
//!   *fenced*: returns and checkpoints are refused, every session call answers `NOT_FOUND`
//!   ("served by B now", so Zenoh clients take the new owner's reply), and the process stops
//!   without a final checkpoint (exit status 3) — restarted, it comes back as the new owner's
//!   standby.
//!
//! # What is guaranteed, and what is assumed
//!
//! No acknowledged return is lost: a return is acknowledged only after its journal line is
//! written, and the journal line only after the owner file was seen to name the writer; the new
//! owner reads the journal `takeover_grace_ms` after its claim. The assumption is the usual one
//! of lease-based fencing: no server stalls between its owner check and its append for longer
//! than `takeover_grace_ms` (the check and the append are microseconds apart, under the
//! journal's lock). The storage must make a rename visible to the other servers at once (a local
//! or a POSIX-consistent shared filesystem; NFS with attribute caching needs `actimeo=0`).
//!
//! Workers fail over by retrying: during the takeover a session call gets no reply (a transport
//! error) and `grl_client::retry::Retrying` tries again with backoff until the new owner answers.
//! gRPC clients are connected to one address and must be pointed at the standby's.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

/// The key prefix of the servers' liveliness tokens.
pub const TOKEN_PREFIX: &str = "grl/v1/servers";

/// The liveliness token of the server named `name`: `grl/v1/servers/<name>`.
#[must_use]
pub fn token_key(name: &str) -> String {
    format!("{TOKEN_PREFIX}/{name}")
}

/// `[failover]`: the server's name and whom it stands by for.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FailoverConfig {
    /// This server's name in its failover group (`--name`); none = no failover (no token, no
    /// owner file, no fencing).
    pub name: Option<String>,
    /// The server this one stands by for (`--standby-for`): serve nothing until its token is
    /// gone, then take over its sessions from the shared checkpoint.
    pub standby_for: Option<String>,
    /// How often a serving server re-reads the owner file in the background, in milliseconds.
    pub check_interval_ms: u64,
    /// How long a lost token must stay lost before a standby claims, and how long it then waits
    /// before it resumes, in milliseconds (at least twice `check_interval_ms`).
    pub takeover_grace_ms: u64,
}

impl Default for FailoverConfig {
    fn default() -> Self {
        FailoverConfig { name: None, standby_for: None, check_interval_ms: 500, takeover_grace_ms: 2000 }
    }
}

/// Why failover cannot be set up or carried out.
#[derive(Debug, thiserror::Error)]
pub enum FailoverError {
    /// The `[failover]` settings are unusable (the message names the key).
    #[error("[failover] {0}")]
    Config(String),
    /// The owner file cannot be read or written.
    #[error("owner file {}: {source}", .path.display())]
    Io {
        /// The owner file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The owner file is not an owner record.
    #[error("owner file {} is not valid: {message}", .path.display())]
    Corrupt {
        /// The owner file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Zenoh failed while watching the primary (the session closed, a declaration failed).
    #[error("watching the primary over zenoh: {0}")]
    Zenoh(String),
}

impl FailoverConfig {
    /// Checks the names (a single key chunk: letters, digits, `-`, `_`, at most 64 bytes) and
    /// the intervals; `checkpoints` says whether the server writes checkpoints (failover needs
    /// them: the checkpoint is what a standby resumes).
    ///
    /// # Errors
    ///
    /// [`FailoverError::Config`] naming the key.
    pub fn validate(&self, checkpoints: bool, zenoh: bool) -> Result<(), FailoverError> {
        let bad = |m: String| Err(FailoverError::Config(m));
        for (key, value) in [("name", &self.name), ("standby_for", &self.standby_for)] {
            if let Some(v) = value
                && (v.is_empty()
                    || v.len() > 64
                    || !v.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_'))
            {
                return bad(format!("{key} = {v:?}: expected 1 to 64 letters, digits, '-' or '_'"));
            }
        }
        if self.name.is_none() {
            return match &self.standby_for {
                Some(_) => {
                    bad("standby_for needs name (--name): the standby claims the sessions under its own name".into())
                }
                None => Ok(()),
            };
        }
        if self.standby_for.is_some() && self.standby_for == self.name {
            return bad("standby_for names this server itself".into());
        }
        if !checkpoints {
            return bad("name needs checkpoints: the checkpoint and its journal are what a standby resumes".into());
        }
        if !zenoh {
            return bad(
                "name needs the Zenoh transport (zenoh.enabled): liveliness tokens tell a standby the primary is gone"
                    .into(),
            );
        }
        if self.check_interval_ms == 0 {
            return bad("check_interval_ms must be > 0".into());
        }
        if self.takeover_grace_ms < 2 * self.check_interval_ms {
            return bad(format!(
                "takeover_grace_ms = {} must be at least 2 × check_interval_ms = {}",
                self.takeover_grace_ms,
                2 * self.check_interval_ms
            ));
        }
        Ok(())
    }

    /// `check_interval_ms` as a duration.
    #[must_use]
    pub fn check_interval(&self) -> Duration {
        Duration::from_millis(self.check_interval_ms)
    }

    /// `takeover_grace_ms` as a duration.
    #[must_use]
    pub fn takeover_grace(&self) -> Duration {
        Duration::from_millis(self.takeover_grace_ms)
    }
}

/// The contents of the owner file: who may serve the checkpoint's sessions.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Owner {
    /// The owning server's name.
    pub owner: String,
    /// Increases with every claim.
    pub epoch: u64,
    /// When the claim was made (Unix time, milliseconds), for people.
    pub since_unix_ms: u64,
}

impl std::fmt::Display for Owner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} (epoch {})", self.owner, self.epoch)
    }
}

/// The owner file beside a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OwnerFile {
    path: PathBuf,
}

/// Largest owner file read (a real one is under 100 bytes).
const MAX_OWNER_BYTES: u64 = 4096;

impl OwnerFile {
    /// `<checkpoint>.owner`.
    #[must_use]
    pub fn beside(checkpoint: &Path) -> OwnerFile {
        let name = checkpoint.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        OwnerFile { path: checkpoint.with_file_name(format!("{name}.owner")) }
    }

    /// The file's path.
    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The current owner (`None`: nobody claimed yet).
    ///
    /// # Errors
    ///
    /// [`FailoverError::Io`] when it cannot be read, [`FailoverError::Corrupt`] when it is not an
    /// owner record (or larger than 4 KiB).
    pub fn read(&self) -> Result<Option<Owner>, FailoverError> {
        let io = |source| FailoverError::Io { path: self.path.clone(), source };
        let file = match std::fs::File::open(&self.path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io(e)),
        };
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut std::io::Read::take(file, MAX_OWNER_BYTES + 1), &mut bytes).map_err(io)?;
        if bytes.len() as u64 > MAX_OWNER_BYTES {
            return Err(FailoverError::Corrupt { path: self.path.clone(), message: "larger than 4 KiB".into() });
        }
        serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| FailoverError::Corrupt { path: self.path.clone(), message: e.to_string() })
    }

    /// Makes `name` the owner at the epoch after `previous`'s (1 when there was none), replacing
    /// the file atomically.
    ///
    /// # Errors
    ///
    /// [`FailoverError::Io`] when it cannot be written.
    pub fn claim(&self, name: &str, previous: Option<&Owner>) -> Result<Owner, FailoverError> {
        let since_unix_ms =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64);
        let owner = Owner { owner: name.to_string(), epoch: previous.map_or(1, |p| p.epoch + 1), since_unix_ms };
        let text = serde_json::to_vec(&owner)
            .map_err(|e| FailoverError::Io { path: self.path.clone(), source: std::io::Error::other(e) })?;
        crate::engine::write_atomically(&self.path, &text)
            .map_err(|source| FailoverError::Io { path: self.path.clone(), source })?;
        Ok(owner)
    }
}

/// What the owner file looked like when it was last read: a replaced file (a rename) has a new
/// inode; the modification time and size catch the rest.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Stamp {
    dev: u64,
    ino: u64,
    modified: Option<std::time::SystemTime>,
    len: u64,
}

fn stamp(path: &Path) -> std::io::Result<Stamp> {
    let m = std::fs::metadata(path)?;
    #[cfg(unix)]
    let (dev, ino) = {
        use std::os::unix::fs::MetadataExt;
        (m.dev(), m.ino())
    };
    #[cfg(not(unix))]
    let (dev, ino) = (0, 0);
    Ok(Stamp { dev, ino, modified: m.modified().ok(), len: m.len() })
}

/// A claim this server holds, and whether it still holds it (see the module docs, "Fencing").
#[derive(Debug)]
pub struct Fence {
    file: OwnerFile,
    claim: Owner,
    /// The stamp of the file when it last named this claim.
    seen: Mutex<Option<Stamp>>,
    /// Set once, when the file named someone else (or could not be read: fail closed).
    lost: OnceLock<String>,
}

impl Fence {
    /// The fence of `claim`, just written to `file`.
    #[must_use]
    pub fn new(file: OwnerFile, claim: Owner) -> Fence {
        let seen = stamp(file.path()).ok();
        Fence { file, claim, seen: Mutex::new(seen), lost: OnceLock::new() }
    }

    /// The claim this server holds.
    #[must_use]
    pub fn claim(&self) -> &Owner {
        &self.claim
    }

    /// Why this server is fenced (`None` while its claim stands). Reads no file.
    #[must_use]
    pub fn lost(&self) -> Option<&str> {
        self.lost.get().map(String::as_str)
    }

    /// Whether the claim still stands, reading the owner file when it changed since the last
    /// check (one `stat` otherwise). A file that names someone else, or cannot be read or
    /// parsed, fences this server for good (failing closed: two servers must never both serve).
    ///
    /// # Errors
    ///
    /// Why this server is fenced, for the caller's error message.
    pub fn check(&self) -> Result<(), String> {
        if let Some(why) = self.lost() {
            return Err(why.to_string());
        }
        let mut seen = self.seen.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let now = stamp(self.file.path());
        if let (Ok(now), Some(seen)) = (&now, seen.as_ref())
            && now == seen
        {
            return Ok(());
        }
        let verdict = match self.file.read() {
            Ok(Some(owner)) if owner == self.claim => {
                *seen = now.ok();
                return Ok(());
            }
            Ok(Some(owner)) => format!("server {owner} took over (this server held epoch {})", self.claim.epoch),
            Ok(None) => format!("the owner file {} was deleted", self.file.path().display()),
            Err(e) => format!("{e}"),
        };
        drop(seen);
        if self.lost.set(verdict.clone()).is_ok() {
            tracing::error!("FENCED: {verdict}; this server stops serving its sessions");
        }
        Err(self.lost().unwrap_or(&verdict).to_string())
    }
}

/// How a server with a failover name starts.
#[derive(Debug)]
pub enum Role {
    /// No failover name: no token, no owner file.
    Single,
    /// This server owns the checkpoint's sessions (its claim was just written).
    Primary(Fence),
    /// This server stands by for the named one.
    Standby {
        /// The server whose token it watches.
        of: String,
    },
}

impl Role {
    /// The role `config` asks for, given the owner file beside `checkpoint` (see the module
    /// docs): a primary claims the file unless another server owns it — then it stands by for
    /// that one. Blocking file I/O: call it at start-up, not on a transport thread.
    ///
    /// # Errors
    ///
    /// The owner file cannot be read or written.
    pub fn at_start(config: &FailoverConfig, checkpoint: &Path) -> Result<Role, FailoverError> {
        let Some(name) = &config.name else { return Ok(Role::Single) };
        if let Some(of) = &config.standby_for {
            return Ok(Role::Standby { of: of.clone() });
        }
        let file = OwnerFile::beside(checkpoint);
        let current = file.read()?;
        match current {
            Some(owner) if &owner.owner != name => {
                tracing::warn!(
                    "{} says server {owner} owns these sessions: starting as its standby, not as a primary",
                    file.path().display()
                );
                Ok(Role::Standby { of: owner.owner })
            }
            current => {
                let claim = file.claim(name, current.as_ref())?;
                tracing::info!(file = %file.path().display(), "server {claim} owns the sessions of this checkpoint");
                Ok(Role::Primary(Fence::new(file, claim)))
            }
        }
    }
}

#[cfg(feature = "zenoh")]
pub use watch::await_takeover;

#[cfg(feature = "zenoh")]
mod watch {
    use super::{FailoverConfig, FailoverError, Fence, OwnerFile, token_key};

    /// Whether the session reaches another Zenoh node (a router or a peer).
    async fn connected(session: &zenoh::Session) -> bool {
        let info = session.info();
        info.routers_zid().await.next().is_some() || info.peers_zid().await.next().is_some()
    }

    /// Whether a liveliness token on `key` is alive now (a liveliness query).
    async fn alive(session: &zenoh::Session, key: &str, timeout: std::time::Duration) -> Result<bool, FailoverError> {
        let replies =
            session.liveliness().get(key).timeout(timeout).await.map_err(|e| FailoverError::Zenoh(e.to_string()))?;
        while let Ok(reply) = replies.recv_async().await {
            if reply.result().is_ok() {
                return Ok(true);
            }
        }
        Ok(false)
    }

    async fn blocking_io<T: Send + 'static>(
        f: impl FnOnce() -> Result<T, FailoverError> + Send + 'static,
    ) -> Result<T, FailoverError> {
        tokio::task::spawn_blocking(f).await.map_err(|e| FailoverError::Zenoh(format!("owner file task: {e}")))?
    }

    /// Stands by for `of` (see the module docs) until this server owns the sessions of
    /// `checkpoint`; returns its claim. `primary_alive` follows whether the watched server's
    /// token is seen (the metrics' `grl_failover_primary_alive`). Cancel-safe (dropping the
    /// future stops watching).
    ///
    /// # Errors
    ///
    /// The Zenoh session fails, or the owner file cannot be read or written.
    pub async fn await_takeover(
        session: &zenoh::Session,
        config: &FailoverConfig,
        checkpoint: &std::path::Path,
        of: &str,
        primary_alive: &std::sync::atomic::AtomicBool,
    ) -> Result<Fence, FailoverError> {
        use std::sync::atomic::Ordering::Relaxed;
        let name = config.name.clone().unwrap_or_default();
        let file = OwnerFile::beside(checkpoint);
        let grace = config.takeover_grace();
        let mut of = of.to_string();
        loop {
            let key = token_key(&of);
            tracing::info!("standby for server {of}: watching {key}; serving nothing until it is gone");
            // Polled with liveliness queries, one per check interval (the caller watches on a
            // session in client mode: one in peer mode behind a router does not see the tokens
            // of other peers, zenoh 1.10).
            let poll = config.check_interval();
            let retarget = loop {
                while !alive(session, &key, poll).await? {
                    tokio::time::sleep(poll).await;
                }
                tracing::info!("server {of} is alive");
                primary_alive.store(true, Relaxed);
                loop {
                    tokio::time::sleep(poll).await;
                    if !alive(session, &key, poll).await? {
                        break;
                    }
                }
                tracing::warn!("server {of}'s token is gone; confirming for {grace:?}");
                primary_alive.store(false, Relaxed);
                tokio::time::sleep(grace).await;
                if alive(session, &key, grace).await? {
                    tracing::info!("server {of} is back (a reconnection); standing by");
                    continue;
                }
                if !connected(session).await {
                    tracing::warn!(
                        "this server reaches no other zenoh node: not taking over (it may be the one cut off)"
                    );
                    continue;
                }
                let (file_c, name_c, of_c) = (file.clone(), name.clone(), of.clone());
                let claimed = blocking_io(move || {
                    let current = file_c.read()?;
                    match &current {
                        Some(owner) if owner.owner != of_c && owner.owner != name_c => Ok(Err(owner.owner.clone())),
                        _ => file_c.claim(&name_c, current.as_ref()).map(Ok),
                    }
                })
                .await?;
                let claim = match claimed {
                    Ok(claim) => claim,
                    Err(new_owner) => break new_owner,
                };
                tracing::warn!("claimed the sessions as {claim}; waiting {grace:?} for the old owner to stop");
                tokio::time::sleep(grace).await;
                let file_c = file.clone();
                let now = blocking_io(move || file_c.read()).await?;
                match now {
                    Some(owner) if owner == claim => return Ok(Fence::new(file.clone(), claim)),
                    Some(owner) => {
                        tracing::warn!("server {owner} claimed after this one; standing by for it");
                        break owner.owner;
                    }
                    None => {
                        return Err(FailoverError::Corrupt {
                            path: file.path().to_path_buf(),
                            message: "deleted during the takeover".into(),
                        });
                    }
                }
            };
            of = retarget;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    #[test]
    fn claims_increase_the_epoch_and_round_trip() {
        let d = dir();
        let file = OwnerFile::beside(&d.path().join("checkpoint.json"));
        assert_eq!(file.path(), d.path().join("checkpoint.json.owner"));
        assert_eq!(file.read().unwrap(), None);
        let a = file.claim("A", None).unwrap();
        assert_eq!((a.owner.as_str(), a.epoch), ("A", 1));
        assert_eq!(file.read().unwrap(), Some(a.clone()));
        let b = file.claim("B", Some(&a)).unwrap();
        assert_eq!((b.owner.as_str(), b.epoch), ("B", 2));
        assert_eq!(file.read().unwrap(), Some(b));
    }

    #[test]
    fn a_garbage_or_huge_owner_file_is_corrupt_not_a_crash() {
        let d = dir();
        let file = OwnerFile::beside(&d.path().join("c.json"));
        std::fs::write(file.path(), b"\xff\x00 not json").unwrap();
        assert!(matches!(file.read(), Err(FailoverError::Corrupt { .. })));
        std::fs::write(file.path(), vec![b' '; 10_000]).unwrap();
        assert!(matches!(file.read(), Err(FailoverError::Corrupt { .. })));
    }

    #[test]
    fn a_fence_holds_until_someone_else_claims_and_then_for_good() {
        let d = dir();
        let file = OwnerFile::beside(&d.path().join("c.json"));
        let a = file.claim("A", None).unwrap();
        let fence = Fence::new(file.clone(), a.clone());
        assert_eq!(fence.check(), Ok(()));
        assert_eq!(fence.check(), Ok(()));
        assert_eq!(fence.lost(), None);
        let b = file.claim("B", Some(&a)).unwrap();
        let why = fence.check().unwrap_err();
        assert!(why.contains("B (epoch 2)"), "{why}");
        // Fenced for good, even if the file named A again.
        file.claim("A", Some(&b)).unwrap();
        assert!(fence.check().is_err());
        assert!(fence.lost().is_some());
    }

    #[test]
    fn a_deleted_or_unreadable_owner_file_fences() {
        let d = dir();
        let file = OwnerFile::beside(&d.path().join("c.json"));
        let fence = Fence::new(file.clone(), file.claim("A", None).unwrap());
        std::fs::remove_file(file.path()).unwrap();
        assert!(fence.check().unwrap_err().contains("deleted"));

        let fence = Fence::new(file.clone(), file.claim("A", None).unwrap());
        std::fs::write(file.path(), b"{").unwrap();
        assert!(fence.check().unwrap_err().contains("not valid"));
    }

    #[test]
    fn a_primary_that_finds_another_owner_stands_by_for_it() {
        let d = dir();
        let checkpoint = d.path().join("c.json");
        let config = FailoverConfig { name: Some("A".into()), ..FailoverConfig::default() };
        let Role::Primary(fence) = Role::at_start(&config, &checkpoint).unwrap() else { panic!("not primary") };
        assert_eq!(fence.claim().epoch, 1);
        // A restarted primary claims again.
        let Role::Primary(again) = Role::at_start(&config, &checkpoint).unwrap() else { panic!("not primary") };
        assert_eq!(again.claim().epoch, 2);
        assert!(fence.check().is_err(), "the first run's claim is gone");
        // B took over: A comes back as B's standby.
        OwnerFile::beside(&checkpoint).claim("B", Some(again.claim())).unwrap();
        match Role::at_start(&config, &checkpoint).unwrap() {
            Role::Standby { of } => assert_eq!(of, "B"),
            other => panic!("expected standby, got {other:?}"),
        }
        let single = FailoverConfig::default();
        assert!(matches!(Role::at_start(&single, &checkpoint).unwrap(), Role::Single));
    }

    #[test]
    fn settings_are_checked() {
        let ok = FailoverConfig { name: Some("lab-1_a".into()), ..FailoverConfig::default() };
        ok.validate(true, true).unwrap();
        FailoverConfig::default().validate(false, false).unwrap();
        let cases = [
            (FailoverConfig { name: Some("a/b".into()), ..ok.clone() }, true, true, "name"),
            (FailoverConfig { name: Some(String::new()), ..ok.clone() }, true, true, "name"),
            (FailoverConfig { name: None, standby_for: Some("A".into()), ..ok.clone() }, true, true, "needs name"),
            (FailoverConfig { standby_for: Some("lab-1_a".into()), ..ok.clone() }, true, true, "itself"),
            (ok.clone(), false, true, "checkpoints"),
            (ok.clone(), true, false, "Zenoh"),
            (FailoverConfig { check_interval_ms: 0, ..ok.clone() }, true, true, "check_interval_ms"),
            (FailoverConfig { takeover_grace_ms: 900, ..ok.clone() }, true, true, "takeover_grace_ms"),
        ];
        for (config, checkpoints, zenoh, says) in cases {
            let e = config.validate(checkpoints, zenoh).unwrap_err().to_string();
            assert!(e.contains(says), "{config:?}: {e}");
        }
    }
}
