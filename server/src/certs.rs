//! `grl-server certs`: a small private certificate authority for a lab and for tests — a CA, a
//! server certificate for the given host names and addresses, and a client certificate (for
//! mutual TLS), as PEM files. Keys are ECDSA P-256 (rcgen with ring).
//!
//! Files written to the output directory (private keys with mode 0600):
//!
//! | file | what |
//! |---|---|
//! | `ca.pem` | the CA certificate: what clients trust (`--tls-ca`) and what the server checks client certificates against (`client_ca`) |
//! | `ca.key` | the CA's private key (keep it offline; only needed to issue more certificates) |
//! | `server.pem`, `server.key` | the server's certificate (subject alternative names = the hosts) and key |
//! | `client.pem`, `client.key` | a client certificate and key (`--tls-cert`, `--tls-key`) |

use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair,
    KeyUsagePurpose,
};
use std::path::{Path, PathBuf};

/// The default host names of the server certificate.
pub const DEFAULT_HOSTS: [&str; 3] = ["localhost", "127.0.0.1", "::1"];

/// Why certificates could not be made or written.
#[derive(Debug, thiserror::Error)]
pub enum CertsError {
    /// rcgen refused a parameter (e.g. a host name that is not a DNS name or an IP address).
    #[error("cannot make the {what} certificate: {message}")]
    Generate {
        /// Which certificate.
        what: &'static str,
        /// rcgen's reason.
        message: String,
    },
    /// A file could not be written.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file exists already (certificates are never overwritten).
    #[error("{} exists; choose another --out directory or remove it", path.display())]
    Exists {
        /// The file.
        path: PathBuf,
    },
}

/// PEM text of a generated set.
#[derive(Debug, Clone)]
pub struct CertSet {
    /// CA certificate.
    pub ca_cert: String,
    /// CA private key.
    pub ca_key: String,
    /// Server certificate.
    pub server_cert: String,
    /// Server private key.
    pub server_key: String,
    /// Client certificate.
    pub client_cert: String,
    /// Client private key.
    pub client_key: String,
}

fn generate_err(what: &'static str) -> impl Fn(rcgen::Error) -> CertsError {
    move |e| CertsError::Generate { what, message: e.to_string() }
}

/// A CA named `ca_name`, a server certificate for `hosts` (DNS names or IP addresses) and a
/// client certificate with common name `client_name`.
///
/// # Errors
///
/// [`CertsError::Generate`] for a host that is neither a DNS name nor an IP address.
pub fn generate(ca_name: &str, hosts: &[String], client_name: &str) -> Result<CertSet, CertsError> {
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).map_err(generate_err("CA"))?;
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca_params.distinguished_name.push(DnType::CommonName, ca_name);
    ca_params.key_usages =
        vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    let ca_key = KeyPair::generate().map_err(generate_err("CA"))?;
    let ca_key_pem = ca_key.serialize_pem();
    let ca = CertifiedIssuer::self_signed(ca_params, ca_key).map_err(generate_err("CA"))?;

    let leaf = |what: &'static str, sans: Vec<String>, cn: &str, usage: ExtendedKeyUsagePurpose| {
        let mut params = CertificateParams::new(sans).map_err(generate_err(what))?;
        params.distinguished_name.push(DnType::CommonName, cn);
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        params.extended_key_usages = vec![usage];
        let key = KeyPair::generate().map_err(generate_err(what))?;
        let cert = params.signed_by(&key, &ca).map_err(generate_err(what))?;
        Ok::<_, CertsError>((cert.pem(), key.serialize_pem()))
    };
    let server_cn = hosts.first().map_or("grl-server", String::as_str);
    let (server_cert, server_key) = leaf("server", hosts.to_vec(), server_cn, ExtendedKeyUsagePurpose::ServerAuth)?;
    let (client_cert, client_key) = leaf("client", Vec::new(), client_name, ExtendedKeyUsagePurpose::ClientAuth)?;
    Ok(CertSet { ca_cert: ca.pem(), ca_key: ca_key_pem, server_cert, server_key, client_cert, client_key })
}

fn write(path: &Path, text: &str, private: bool) -> Result<(), CertsError> {
    use std::io::Write as _;
    let err = |source| CertsError::Write { path: path.to_path_buf(), source };
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt as _;
        options.mode(if private { 0o600 } else { 0o644 });
    }
    #[cfg(not(unix))]
    let _ = private;
    let mut file = options.open(path).map_err(err)?;
    file.write_all(text.as_bytes()).map_err(err)?;
    file.sync_all().map_err(err)
}

/// The files of [`generate`] in `dir` (created if missing; existing files are never overwritten).
/// Returns the paths written.
///
/// # Errors
///
/// [`CertsError::Exists`] if a file is already there, [`CertsError::Write`] for I/O errors, and
/// [`generate`]'s errors.
pub fn write_set(dir: &Path, hosts: &[String]) -> Result<Vec<PathBuf>, CertsError> {
    std::fs::create_dir_all(dir).map_err(|source| CertsError::Write { path: dir.to_path_buf(), source })?;
    let set = generate("grl lab CA", hosts, "grl-client")?;
    let files = [
        ("ca.pem", &set.ca_cert, false),
        ("ca.key", &set.ca_key, true),
        ("server.pem", &set.server_cert, false),
        ("server.key", &set.server_key, true),
        ("client.pem", &set.client_cert, false),
        ("client.key", &set.client_key, true),
    ];
    for (name, _, _) in &files {
        let path = dir.join(name);
        if path.exists() {
            return Err(CertsError::Exists { path });
        }
    }
    let mut written = Vec::new();
    for (name, text, private) in files {
        let path = dir.join(name);
        write(&path, text, private)?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_set_is_written_once_with_private_keys_private() {
        let dir = tempfile::tempdir().unwrap();
        let hosts: Vec<String> = DEFAULT_HOSTS.iter().map(|h| (*h).to_string()).collect();
        let written = write_set(dir.path(), &hosts).unwrap();
        assert_eq!(written.len(), 6);
        let ca = std::fs::read_to_string(dir.path().join("ca.pem")).unwrap();
        assert!(ca.starts_with("-----BEGIN CERTIFICATE-----"), "{ca}");
        let key = std::fs::read_to_string(dir.path().join("server.key")).unwrap();
        assert!(key.contains("PRIVATE KEY"), "{key}");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            let mode = std::fs::metadata(dir.path().join("client.key")).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600);
        }
        assert!(matches!(write_set(dir.path(), &hosts), Err(CertsError::Exists { .. })));
        assert!(matches!(generate("ca", &["h\u{f4}st".into()], "c"), Err(CertsError::Generate { .. })));
    }
}
