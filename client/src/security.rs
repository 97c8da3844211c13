//! TLS and token settings of a client connection ([`ClientSecurity`]), shared by the gRPC and
//! Zenoh transports (docs/security.md).
//!
//! TLS needs the crate's `tls` feature (rustls with ring); so does a token over Zenoh (its MACs
//! use HMAC-SHA256). A token over gRPC is only a metadata entry, so it works without the feature,
//! but is then sent in the clear unless the connection uses TLS.

use crate::{ClientError, ClientResult};
use std::path::{Path, PathBuf};

/// The environment variable a token is read from when no token or token file is given.
pub const TOKEN_ENV: &str = "GRL_TOKEN";

/// How a client authenticates the server and itself. Built with the `with_*` methods:
///
/// ```
/// use grl_client::security::ClientSecurity;
/// let security = ClientSecurity::default().with_ca("certs/ca.pem").with_token("0123456789abcdef0123");
/// assert!(security.uses_tls());
/// ```
#[derive(Clone, Default, PartialEq, Eq)]
pub struct ClientSecurity {
    /// The CA that the server's certificate must be signed by (PEM); set, the connection uses TLS.
    pub ca: Option<PathBuf>,
    /// This client's certificate (PEM), for servers that require client certificates.
    pub cert: Option<PathBuf>,
    /// The private key of `cert` (PEM).
    pub key: Option<PathBuf>,
    /// The name the server's certificate must carry (default: the host of the address).
    pub domain: Option<String>,
    /// The token (gRPC: `authorization: Bearer <token>`; Zenoh: request and reply MACs).
    pub token: Option<String>,
}

impl std::fmt::Debug for ClientSecurity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientSecurity")
            .field("ca", &self.ca)
            .field("cert", &self.cert)
            .field("key", &self.key)
            .field("domain", &self.domain)
            .field("token", &self.token.as_ref().map(|_| "<hidden>"))
            .finish()
    }
}

impl ClientSecurity {
    /// Trust the server certificates signed by the CA in `path` (turns TLS on).
    #[must_use]
    pub fn with_ca(mut self, path: impl Into<PathBuf>) -> Self {
        self.ca = Some(path.into());
        self
    }

    /// Present this certificate and key (mutual TLS).
    #[must_use]
    pub fn with_identity(mut self, cert: impl Into<PathBuf>, key: impl Into<PathBuf>) -> Self {
        self.cert = Some(cert.into());
        self.key = Some(key.into());
        self
    }

    /// Expect this name in the server's certificate instead of the address's host.
    #[must_use]
    pub fn with_domain(mut self, domain: impl Into<String>) -> Self {
        self.domain = Some(domain.into());
        self
    }

    /// Authenticate with `token`.
    #[must_use]
    pub fn with_token(mut self, token: impl Into<String>) -> Self {
        self.token = Some(token.into());
        self
    }

    /// Whether the connection uses TLS.
    #[must_use]
    pub fn uses_tls(&self) -> bool {
        self.ca.is_some()
    }

    /// Checks the combination: `cert` and `key` together, and only with a CA.
    ///
    /// # Errors
    ///
    /// [`ClientError::Transport`] saying what is wrong.
    pub fn check(&self) -> ClientResult<()> {
        if self.cert.is_some() != self.key.is_some() {
            return Err(ClientError::Transport(
                "a TLS client certificate needs its key, and a key its certificate".into(),
            ));
        }
        if self.cert.is_some() && self.ca.is_none() {
            return Err(ClientError::Transport(
                "a TLS client certificate needs the CA of the server (--tls-ca)".into(),
            ));
        }
        if self.uses_tls() && !cfg!(feature = "tls") {
            return Err(ClientError::Transport("TLS needs grl-client's `tls` feature, which this build lacks".into()));
        }
        if let Some(t) = &self.token
            && (t.is_empty() || !t.chars().all(|c| c.is_ascii_graphic()))
        {
            return Err(ClientError::Transport("the token must be printable ASCII without spaces".into()));
        }
        Ok(())
    }
}

/// Reads a PEM file named by a setting.
#[cfg(feature = "tls")]
pub(crate) fn read_pem(what: &str, path: &Path) -> ClientResult<Vec<u8>> {
    std::fs::read(path)
        .map_err(|e| ClientError::Transport(format!("cannot read the TLS {what} {}: {e}", path.display())))
}

/// The token of a command line: `token` if given, else the first line of `token_file`, else the
/// `GRL_TOKEN` environment variable, else none.
///
/// # Errors
///
/// [`ClientError::Transport`] when the token file cannot be read or is empty.
pub fn resolve_token(token: Option<&str>, token_file: Option<&Path>) -> ClientResult<Option<String>> {
    if let Some(t) = token {
        return Ok(Some(t.trim().to_string()));
    }
    if let Some(path) = token_file {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ClientError::Transport(format!("cannot read the token file {}: {e}", path.display())))?;
        let token = text.lines().map(str::trim).find(|l| !l.is_empty()).unwrap_or_default();
        if token.is_empty() {
            return Err(ClientError::Transport(format!("the token file {} is empty", path.display())));
        }
        return Ok(Some(token.to_string()));
    }
    Ok(std::env::var(TOKEN_ENV).ok().map(|t| t.trim().to_string()).filter(|t| !t.is_empty()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn combinations_are_checked_and_tokens_hidden() {
        assert!(ClientSecurity::default().check().is_ok());
        assert!(ClientSecurity::default().with_identity("c", "k").check().is_err(), "a certificate without a CA");
        let half = ClientSecurity { cert: Some("c".into()), ca: Some("a".into()), ..ClientSecurity::default() };
        assert!(half.check().is_err(), "a certificate without its key");
        assert!(ClientSecurity::default().with_token("has space").check().is_err());
        let s = ClientSecurity::default().with_token("secret-token-value");
        assert!(!format!("{s:?}").contains("secret"), "{s:?}");
    }

    #[test]
    fn tokens_come_from_the_flag_then_the_file() {
        let dir = std::env::temp_dir().join(format!("grl-token-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("token");
        std::fs::write(&file, "\n  file-token-0123456789 \n").unwrap();
        assert_eq!(resolve_token(Some("flag"), Some(&file)).unwrap().as_deref(), Some("flag"));
        assert_eq!(resolve_token(None, Some(&file)).unwrap().as_deref(), Some("file-token-0123456789"));
        std::fs::write(&file, "\n").unwrap();
        assert!(resolve_token(None, Some(&file)).is_err(), "an empty file");
        assert!(resolve_token(None, Some(&dir.join("missing"))).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
