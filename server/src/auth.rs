//! Token authentication and roles (docs/security.md).
//!
//! Tokens come from a TOML file (`[auth] tokens = "tokens.toml"`):
//!
//! ```toml
//! [[token]]
//! name = "robot-1"          # the identity: logged, and the owner of the sessions it creates
//! role = "worker"           # worker | admin
//! token = "…"               # ≥ 16 printable ASCII characters, no spaces; `grl-server token` makes one
//! ```
//!
//! A file that other users can read (mode `o+r`, or any `o` bit) is refused
//! ([`AuthError::Permissions`]); one the group can read gets a warning.
//!
//! Every RPC needs a role ([`required_role`]); `admin` may do everything a `worker` may. gRPC
//! carries the token as `authorization: Bearer <token>`; Zenoh carries a MAC made with it
//! ([`grl_proto::auth`]) and the server MACs its replies. No or an unknown token is
//! `UNAUTHENTICATED`, a role that may not call the RPC `PERMISSION_DENIED`.

use crate::service::{ServiceError, ServiceResult, StatusCode};
use grl_proto::auth::{self as wire, RequestAuth};
use grl_proto::keys::Op;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// How far a Zenoh request's clock may be from the server's, in milliseconds.
pub const CLOCK_WINDOW_MS: u64 = 60_000;
/// Shortest accepted token, in characters.
pub const MIN_TOKEN_CHARS: usize = 16;

/// What an identity may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// A rollout worker: acts and reports on sessions it knows the id of, reads one session's
    /// info, and echoes.
    Worker,
    /// An operator: everything, including creating, listing and closing sessions and writing
    /// checkpoints.
    Admin,
}

impl Role {
    /// `worker` or `admin`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Role::Worker => "worker",
            Role::Admin => "admin",
        }
    }
}

/// The role an RPC needs: its `(grl.v1.rpc).role` in the proto ([`Op::min_role`]).
#[must_use]
pub fn required_role(op: Op) -> Role {
    match op.min_role() {
        grl_proto::v1::Role::Worker => Role::Worker,
        // Admin, and (never generated: the build refuses it) unspecified.
        _ => Role::Admin,
    }
}

/// Who made a call, as authenticated.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    /// The token's name.
    pub name: String,
    /// The token's role.
    pub role: Role,
}

/// Why a token file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    /// The file could not be read.
    #[error("cannot read the token file {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Other users may read the file.
    #[error(
        "the token file {} can be read by other users (mode {mode:o}); run `chmod 600 {}`",
        path.display(),
        path.display()
    )]
    Permissions {
        /// The file.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
    /// The file is not valid TOML of the documented shape, or an entry is invalid.
    #[error("token file {}: {message}", path.display())]
    Invalid {
        /// The file (`<tokens>` for text).
        path: PathBuf,
        /// What is wrong, naming the entry.
        message: String,
    },
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TokenFile {
    #[serde(default)]
    token: Vec<TokenEntry>,
}

#[derive(Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TokenEntry {
    name: String,
    role: Role,
    token: String,
}

/// Recently seen Zenoh request nonces (replay protection within [`CLOCK_WINDOW_MS`]).
#[derive(Default)]
struct SeenNonces {
    expires: HashMap<[u8; wire::NONCE_BYTES], u64>,
}

impl SeenNonces {
    /// Records `nonce` (valid until `expiry`), false if it was seen already.
    fn insert(&mut self, nonce: [u8; wire::NONCE_BYTES], now: u64, expiry: u64) -> bool {
        if self.expires.len() >= 4096 && self.expires.len().is_power_of_two() {
            self.expires.retain(|_, until| *until > now);
        }
        match self.expires.get(&nonce) {
            Some(until) if *until > now => false,
            _ => {
                self.expires.insert(nonce, expiry);
                true
            }
        }
    }
}

/// The tokens a server accepts.
pub struct TokenStore {
    entries: Vec<TokenEntry>,
    by_id: HashMap<String, usize>,
    seen: Mutex<SeenNonces>,
}

impl std::fmt::Debug for TokenStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the tokens themselves.
        let names: Vec<(&str, &str)> = self.entries.iter().map(|e| (e.name.as_str(), e.role.name())).collect();
        f.debug_struct("TokenStore").field("identities", &names).finish_non_exhaustive()
    }
}

fn check_entry(e: &TokenEntry) -> Result<(), String> {
    if e.name.is_empty() || e.name.chars().any(|c| c.is_control()) {
        return Err("a token's name must be non-empty text".into());
    }
    let n = e.token.chars().count();
    if n < MIN_TOKEN_CHARS {
        return Err(format!("token '{}' has {n} characters; at least {MIN_TOKEN_CHARS} are needed", e.name));
    }
    if !e.token.chars().all(|c| c.is_ascii_graphic()) {
        return Err(format!("token '{}' must be printable ASCII without spaces", e.name));
    }
    Ok(())
}

impl TokenStore {
    /// The tokens of a file (see the module docs), refusing one that other users can read.
    ///
    /// # Errors
    ///
    /// [`AuthError::Read`], [`AuthError::Permissions`] or [`AuthError::Invalid`].
    pub fn load(path: &Path) -> Result<TokenStore, AuthError> {
        let read = |source| AuthError::Read { path: path.to_path_buf(), source };
        let meta = std::fs::metadata(path).map_err(read)?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            let mode = meta.permissions().mode() & 0o777;
            if mode & 0o007 != 0 {
                return Err(AuthError::Permissions { path: path.to_path_buf(), mode });
            }
            if mode & 0o070 != 0 {
                tracing::warn!(path = %path.display(), mode = format!("{mode:o}"), "the token file is readable by its group");
            }
        }
        #[cfg(not(unix))]
        let _ = meta;
        let text = std::fs::read_to_string(path).map_err(read)?;
        Self::parse(&text).map_err(|e| match e {
            AuthError::Invalid { message, .. } => AuthError::Invalid { path: path.to_path_buf(), message },
            other => other,
        })
    }

    /// The tokens of TOML text (errors name the file as `<tokens>`).
    ///
    /// # Errors
    ///
    /// [`AuthError::Invalid`] for bad TOML, an unknown key or role, a short token, or a name or
    /// token given twice.
    pub fn parse(text: &str) -> Result<TokenStore, AuthError> {
        let invalid = |message: String| AuthError::Invalid { path: PathBuf::from("<tokens>"), message };
        let file: TokenFile = toml::from_str(text).map_err(|e| invalid(e.message().trim().to_string()))?;
        let entries: Vec<(String, Role, String)> = file.token.into_iter().map(|e| (e.name, e.role, e.token)).collect();
        Self::from_entries(entries).map_err(invalid)
    }

    /// A store of `(name, role, token)` entries.
    ///
    /// # Errors
    ///
    /// What is wrong: no entry, a short or non-ASCII token, a name or token given twice.
    pub fn from_entries(entries: Vec<(String, Role, String)>) -> Result<TokenStore, String> {
        if entries.is_empty() {
            return Err("no [[token]] entries: authentication would refuse every call".into());
        }
        let entries: Vec<TokenEntry> =
            entries.into_iter().map(|(name, role, token)| TokenEntry { name, role, token }).collect();
        let mut by_id = HashMap::new();
        for (i, e) in entries.iter().enumerate() {
            check_entry(e)?;
            if entries[..i].iter().any(|o| o.name == e.name) {
                return Err(format!("the name '{}' is given twice", e.name));
            }
            if by_id.insert(wire::token_id(&e.token), i).is_some() {
                return Err(format!("token '{}' is the same as an earlier one", e.name));
            }
        }
        Ok(TokenStore { entries, by_id, seen: Mutex::new(SeenNonces::default()) })
    }

    /// The identities, `(name, role)`, in file order.
    #[must_use]
    pub fn identities(&self) -> Vec<(String, Role)> {
        self.entries.iter().map(|e| (e.name.clone(), e.role)).collect()
    }

    /// The identity of `token`, comparing it with every known token in constant time.
    #[must_use]
    pub fn identify(&self, token: &str) -> Option<Identity> {
        let mut found = None;
        for e in &self.entries {
            if wire::ct_eq(e.token.as_bytes(), token.as_bytes()) {
                found = Some(Identity { name: e.name.clone(), role: e.role });
            }
        }
        found
    }

    /// The identity of a gRPC `authorization` header value (`Bearer <token>`).
    ///
    /// # Errors
    ///
    /// `UNAUTHENTICATED` for no header, another scheme or an unknown token.
    pub fn authenticate_bearer(&self, header: Option<&str>) -> ServiceResult<Identity> {
        let header = header.ok_or_else(|| {
            unauthenticated("authentication is on: send the metadata `authorization: Bearer <token>`")
        })?;
        let token = header
            .strip_prefix("Bearer ")
            .or_else(|| header.strip_prefix("bearer "))
            .ok_or_else(|| unauthenticated("the authorization metadata must be `Bearer <token>`"))?;
        self.identify(token.trim()).ok_or_else(|| unauthenticated("unknown token"))
    }

    /// Authenticates a Zenoh query (its attachment, key and payload) at `now_ms`: the token
    /// named by the attachment's id, the request MAC, the clock window and the nonce not seen
    /// before. Returns the identity and the token (to MAC the reply with).
    ///
    /// # Errors
    ///
    /// `UNAUTHENTICATED` naming what failed.
    pub fn authenticate_zenoh(
        &self,
        auth: Option<&RequestAuth>,
        key: &str,
        payload: &[u8],
        now_ms: u64,
    ) -> ServiceResult<(Identity, &str)> {
        let auth = auth.ok_or_else(|| {
            unauthenticated("authentication is on: the query needs a grl-auth1 attachment made with a token")
        })?;
        let entry = self
            .by_id
            .get(&auth.token_id)
            .map(|&i| &self.entries[i])
            .ok_or_else(|| unauthenticated("unknown token"))?;
        if !auth.verify(&entry.token, key, payload) {
            return Err(unauthenticated("the request MAC does not verify (wrong token, or the query was altered)"));
        }
        if auth.unix_ms.abs_diff(now_ms) > CLOCK_WINDOW_MS {
            return Err(unauthenticated(format!(
                "the request's clock is {} ms from the server's (at most {CLOCK_WINDOW_MS} ms): synchronise the clocks",
                i128::from(auth.unix_ms) - i128::from(now_ms)
            )));
        }
        let fresh = self.seen.lock().unwrap_or_else(std::sync::PoisonError::into_inner).insert(
            auth.nonce,
            now_ms,
            now_ms + 2 * CLOCK_WINDOW_MS,
        );
        if !fresh {
            return Err(unauthenticated("a replayed request (its nonce was seen already)"));
        }
        Ok((Identity { name: entry.name.clone(), role: entry.role }, entry.token.as_str()))
    }
}

/// `Ok` when `who` may call `op`, else `PERMISSION_DENIED` naming both.
///
/// # Errors
///
/// `PERMISSION_DENIED`.
pub fn authorize(who: &Identity, op: Op) -> ServiceResult<()> {
    let needed = required_role(op);
    if who.role >= needed {
        Ok(())
    } else {
        Err(ServiceError::new(
            StatusCode::PermissionDenied,
            format!(
                "{}: '{}' has the role {}; this call needs {}",
                op.grpc_name(),
                who.name,
                who.role.name(),
                needed.name()
            ),
        ))
    }
}

fn unauthenticated(message: impl Into<String>) -> ServiceError {
    ServiceError::new(StatusCode::Unauthenticated, message)
}

/// Milliseconds since the Unix epoch (0 if the clock is before it).
#[must_use]
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

/// A random token: 32 bytes of the operating system's random source, hex (64 characters).
///
/// # Errors
///
/// The random source's failure.
pub fn new_token() -> Result<String, String> {
    let mut bytes = [0u8; 32];
    getrandom_fill(&mut bytes)?;
    Ok(wire::hex(&bytes))
}

fn getrandom_fill(bytes: &mut [u8]) -> Result<(), String> {
    // Two nonces are 32 random bytes; grl-proto owns the random source.
    for chunk in bytes.chunks_mut(wire::NONCE_BYTES) {
        let nonce = wire::new_nonce().map_err(|e| e.to_string())?;
        chunk.copy_from_slice(&nonce[..chunk.len()]);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = r#"
[[token]]
name = "robot-1"
role = "worker"
token = "worker-token-0123456789"

[[token]]
name = "lab"
role = "admin"
token = "admin-token-0123456789"
"#;

    #[test]
    fn parses_and_identifies() {
        let store = TokenStore::parse(FILE).unwrap();
        assert_eq!(store.identities(), vec![("robot-1".into(), Role::Worker), ("lab".into(), Role::Admin)]);
        assert_eq!(store.identify("admin-token-0123456789").unwrap().name, "lab");
        assert_eq!(store.identify("admin-token-012345678"), None);
        let who = store.authenticate_bearer(Some("Bearer worker-token-0123456789")).unwrap();
        assert_eq!(who, Identity { name: "robot-1".into(), role: Role::Worker });
        for bad in [None, Some("worker-token-0123456789"), Some("Basic abc"), Some("Bearer nope")] {
            assert_eq!(store.authenticate_bearer(bad).unwrap_err().code, StatusCode::Unauthenticated, "{bad:?}");
        }
        assert!(!format!("{store:?}").contains("token-0123"), "Debug never shows tokens");
    }

    #[test]
    fn roles_per_rpc() {
        let worker = Identity { name: "w".into(), role: Role::Worker };
        let admin = Identity { name: "a".into(), role: Role::Admin };
        for op in Op::ALL {
            assert!(authorize(&admin, op).is_ok(), "{op:?}");
        }
        for op in [Op::Act, Op::ActBatch, Op::ReportReturn, Op::RecordSteps, Op::GetSession, Op::Echo] {
            assert!(authorize(&worker, op).is_ok(), "{op:?}");
        }
        for op in [Op::CreateSession, Op::CloseSession, Op::ListSessions, Op::Checkpoint] {
            let e = authorize(&worker, op).unwrap_err();
            assert_eq!(e.code, StatusCode::PermissionDenied);
            assert!(e.message.contains("needs admin"), "{}", e.message);
        }
    }

    /// docs/security.md's "Roles per RPC" table says what `required_role` does, for every RPC.
    #[test]
    fn the_documented_roles_are_the_code() {
        let doc = include_str!("../../docs/security.md");
        let table = doc.split("## Roles per RPC").nth(1).expect("the section");
        let rows: Vec<(String, String)> = table
            .lines()
            .skip_while(|l| !l.starts_with("| `"))
            .take_while(|l| l.starts_with("| `"))
            .map(|l| {
                let cells: Vec<&str> = l.split('|').map(str::trim).collect();
                (cells[1].trim_matches('`').to_string(), cells[2].to_string())
            })
            .collect();
        let mut documented: Vec<&str> = rows.iter().map(|(rpc, _)| rpc.as_str()).collect();
        documented.sort_unstable();
        let mut all: Vec<&str> = Op::ALL.iter().map(|op| op.grpc_name()).collect();
        all.sort_unstable();
        assert_eq!(documented, all, "one row per RPC");
        for (rpc, worker) in &rows {
            let op = Op::ALL.into_iter().find(|op| op.grpc_name() == rpc).expect("an RPC");
            let want = if required_role(op) == Role::Worker { "yes" } else { "no" };
            assert_eq!(worker, want, "{rpc}: the table says worker = {worker}");
        }
    }

    #[test]
    fn bad_files_are_named() {
        for (text, needle) in [
            ("", "no [[token]]"),
            ("[[token]]\nname = \"a\"\nrole = \"root\"\ntoken = \"0123456789abcdef\"\n", "root"),
            ("[[token]]\nname = \"a\"\nrole = \"worker\"\ntoken = \"short\"\n", "at least 16"),
            ("[[token]]\nname = \"a\"\nrole = \"worker\"\ntoken = \"0123456789 abcdef\"\n", "without spaces"),
            ("[[token]]\nname = \"a\"\nrole = \"worker\"\ntoken = \"0123456789abcdef\"\nextra = 1\n", "extra"),
            (
                "[[token]]\nname = \"a\"\nrole = \"worker\"\ntoken = \"0123456789abcdef\"\n[[token]]\nname = \"a\"\nrole = \"admin\"\ntoken = \"0123456789abcdeg\"\n",
                "twice",
            ),
            (
                "[[token]]\nname = \"a\"\nrole = \"worker\"\ntoken = \"0123456789abcdef\"\n[[token]]\nname = \"b\"\nrole = \"admin\"\ntoken = \"0123456789abcdef\"\n",
                "same as an earlier",
            ),
        ] {
            let shown = TokenStore::parse(text).unwrap_err().to_string();
            assert!(shown.contains(needle), "{text:?} -> {shown}");
        }
    }

    #[cfg(unix)]
    #[test]
    fn world_readable_files_are_refused() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokens.toml");
        std::fs::write(&path, FILE).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = TokenStore::load(&path).unwrap_err();
        assert!(matches!(e, AuthError::Permissions { mode: 0o644, .. }), "{e}");
        assert!(e.to_string().contains("chmod 600"), "{e}");
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(TokenStore::load(&path).unwrap().identities().len(), 2);
        assert!(matches!(TokenStore::load(&dir.path().join("nope")), Err(AuthError::Read { .. })));
    }

    #[test]
    fn zenoh_requests_are_checked() {
        let store = TokenStore::parse(FILE).unwrap();
        let now = 1_800_000_000_000;
        let token = "worker-token-0123456789";
        let sign = |nonce: u8, at: u64| RequestAuth::sign(token, "grl/v1/echo", b"x", [nonce; 16], at);
        let (who, t) = store.authenticate_zenoh(Some(&sign(1, now)), "grl/v1/echo", b"x", now).unwrap();
        assert_eq!((who.name.as_str(), t), ("robot-1", token));
        let fail = |auth: Option<&RequestAuth>, key: &str, payload: &[u8]| {
            let e = store.authenticate_zenoh(auth, key, payload, now).unwrap_err();
            assert_eq!(e.code, StatusCode::Unauthenticated);
            e.message
        };
        assert!(fail(None, "grl/v1/echo", b"x").contains("attachment"));
        assert!(fail(Some(&sign(1, now)), "grl/v1/echo", b"x").contains("replayed"));
        assert!(fail(Some(&sign(2, now)), "grl/v1/echo", b"y").contains("does not verify"));
        assert!(fail(Some(&sign(3, now)), "grl/v1/act", b"x").contains("does not verify"));
        assert!(fail(Some(&sign(4, now - 2 * CLOCK_WINDOW_MS)), "grl/v1/echo", b"x").contains("clock"));
        let stranger = RequestAuth::sign("stranger-token-0123456", "grl/v1/echo", b"x", [5; 16], now);
        assert!(fail(Some(&stranger), "grl/v1/echo", b"x").contains("unknown token"));
    }

    #[test]
    fn new_tokens_are_long_and_different() {
        let (a, b) = (new_token().unwrap(), new_token().unwrap());
        assert_eq!(a.len(), 64);
        assert_ne!(a, b);
    }
}
