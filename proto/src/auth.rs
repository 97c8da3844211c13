//! Token authentication of Zenoh queries and replies (feature `auth`), shared by the server and
//! the clients so both sides compute exactly the same bytes.
//!
//! Over Zenoh a query reaches every queryable declared on its key, so a token sent in the clear
//! would be handed to any rogue queryable. The token therefore never travels: the client proves
//! it knows the token, and the server proves it knows it too.
//!
//! **Request** (the query's attachment, ASCII, fields separated by one space):
//!
//! ```text
//! grl-auth1 <token id> <nonce> <unix ms> <request mac>
//! ```
//!
//! - `token id` = hex of the first 8 bytes of `SHA-256("grl-auth1 token-id\n" ‖ token)`: lets the
//!   server find the token without trying them all, and reveals nothing about it;
//! - `nonce` = 16 fresh random bytes, hex; `unix ms` = the client's clock, decimal;
//! - `request mac` = hex of `HMAC-SHA256(token, "grl-auth1 request\n" ‖ id ‖ "\n" ‖ nonce ‖ "\n"
//!   ‖ unix ms ‖ "\n" ‖ key ‖ "\n" ‖ payload)`, with `key` the query's key expression and
//!   `payload` the query's payload bytes (empty when there is none).
//!
//! **Reply**: `reply mac` = `HMAC-SHA256(token, "grl-auth1 reply-ok\n" ‖ nonce ‖ "\n" ‖ key ‖ "\n"
//! ‖ body)` for a success (body = the encoded response; the MAC travels in the reply's attachment
//! as `grl-auth1 <mac hex>`), and the same with `reply-err` for an error reply (body = the encoded
//! `grl.v1.Error`; zenoh error replies have no attachment, so the 32 MAC bytes are appended to the
//! payload as protobuf field 15 (`0x7a 0x20 <32 bytes>`), which decoders of `grl.v1.Error` skip).
//!
//! A client with a token accepts only replies whose MAC verifies with its token and its nonce, so
//! a queryable that does not know the token cannot answer in the server's name, and an old reply
//! cannot be replayed for a new query. MACs are compared in constant time ([`hmac`]'s
//! `verify_slice`), tokens too ([`ct_eq`]).

use hmac::{Hmac, Mac};
use sha2::{Digest, Sha256};

/// The scheme tag that starts every attachment.
pub const SCHEME: &str = "grl-auth1";
/// Bytes of a request nonce.
pub const NONCE_BYTES: usize = 16;
/// Bytes of a MAC (HMAC-SHA256).
pub const MAC_BYTES: usize = 32;
/// The protobuf tag byte of the MAC appended to an error reply: field 15, length-delimited.
const ERROR_MAC_TAG: u8 = (15 << 3) | 2;

type HmacSha256 = Hmac<Sha256>;

/// Why an attachment could not be read or a nonce made.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AuthError {
    /// The attachment is not `grl-auth1 …` with well-formed fields; says which part.
    Malformed(&'static str),
    /// The operating system's random source failed.
    Random(String),
}

impl std::fmt::Display for AuthError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            AuthError::Malformed(what) => write!(f, "malformed {SCHEME} attachment: {what}"),
            AuthError::Random(e) => write!(f, "no random bytes for a nonce: {e}"),
        }
    }
}

impl std::error::Error for AuthError {}

/// Lower-case hex of `bytes`.
#[must_use]
pub fn hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut out = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        out.push(char::from(DIGITS[usize::from(b >> 4)]));
        out.push(char::from(DIGITS[usize::from(b & 15)]));
    }
    out
}

/// The bytes of hex text of exactly `N` bytes (either case), `None` otherwise.
fn unhex<const N: usize>(text: &str) -> Option<[u8; N]> {
    let digits = text.as_bytes();
    if digits.len() != 2 * N {
        return None;
    }
    let value = |d: u8| char::from(d).to_digit(16).and_then(|v| u8::try_from(v).ok());
    let mut out = [0u8; N];
    for (i, pair) in digits.chunks_exact(2).enumerate() {
        out[i] = (value(pair[0])? << 4) | value(pair[1])?;
    }
    Some(out)
}

/// Whether `a` and `b` are equal, in time that depends only on their lengths.
#[must_use]
pub fn ct_eq(a: &[u8], b: &[u8]) -> bool {
    use subtle::ConstantTimeEq;
    a.len() == b.len() && bool::from(a.ct_eq(b))
}

/// The public id of `token` (16 hex digits; see the module docs).
#[must_use]
pub fn token_id(token: &str) -> String {
    let digest = Sha256::new().chain_update(b"grl-auth1 token-id\n").chain_update(token.as_bytes()).finalize();
    hex(&digest[..8])
}

/// 16 fresh random bytes.
///
/// # Errors
///
/// [`AuthError::Random`] when the operating system's random source fails.
pub fn new_nonce() -> Result<[u8; NONCE_BYTES], AuthError> {
    let mut nonce = [0u8; NONCE_BYTES];
    getrandom::fill(&mut nonce).map_err(|e| AuthError::Random(e.to_string()))?;
    Ok(nonce)
}

fn keyed(token: &str) -> HmacSha256 {
    // HMAC takes keys of any length; this cannot fail.
    <HmacSha256 as Mac>::new_from_slice(token.as_bytes())
        .unwrap_or_else(|_| unreachable!("HMAC accepts any key length"))
}

/// The authentication of one query (its attachment).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RequestAuth {
    /// [`token_id`] of the client's token.
    pub token_id: String,
    /// The client's fresh nonce.
    pub nonce: [u8; NONCE_BYTES],
    /// The client's clock when it sent the query, in milliseconds since the Unix epoch.
    pub unix_ms: u64,
    /// The request MAC.
    pub mac: [u8; MAC_BYTES],
}

fn request_mac(token: &str, id: &str, nonce: &[u8], unix_ms: u64, key: &str, payload: &[u8]) -> HmacSha256 {
    let mut mac = keyed(token);
    mac.update(format!("{SCHEME} request\n{id}\n{}\n{unix_ms}\n{key}\n", hex(nonce)).as_bytes());
    mac.update(payload);
    mac
}

impl RequestAuth {
    /// Signs the query for `key` with `payload` (see the module docs).
    #[must_use]
    pub fn sign(token: &str, key: &str, payload: &[u8], nonce: [u8; NONCE_BYTES], unix_ms: u64) -> RequestAuth {
        let token_id = token_id(token);
        let mac = request_mac(token, &token_id, &nonce, unix_ms, key, payload).finalize().into_bytes().into();
        RequestAuth { token_id, nonce, unix_ms, mac }
    }

    /// The attachment text: `grl-auth1 <id> <nonce> <unix ms> <mac>`.
    #[must_use]
    pub fn encode(&self) -> String {
        format!("{SCHEME} {} {} {} {}", self.token_id, hex(&self.nonce), self.unix_ms, hex(&self.mac))
    }

    /// Reads an attachment made by [`RequestAuth::encode`].
    ///
    /// # Errors
    ///
    /// [`AuthError::Malformed`] naming the part that is wrong.
    pub fn parse(attachment: &[u8]) -> Result<RequestAuth, AuthError> {
        let text = std::str::from_utf8(attachment).map_err(|_| AuthError::Malformed("not UTF-8"))?;
        let mut parts = text.split(' ');
        if parts.next() != Some(SCHEME) {
            return Err(AuthError::Malformed("does not start with grl-auth1"));
        }
        let token_id = parts.next().filter(|id| unhex::<8>(id).is_some()).ok_or(AuthError::Malformed("token id"))?;
        let nonce = parts.next().and_then(unhex::<NONCE_BYTES>).ok_or(AuthError::Malformed("nonce"))?;
        let unix_ms = parts.next().and_then(|t| t.parse().ok()).ok_or(AuthError::Malformed("time"))?;
        let mac = parts.next().and_then(unhex::<MAC_BYTES>).ok_or(AuthError::Malformed("mac"))?;
        if parts.next().is_some() {
            return Err(AuthError::Malformed("extra fields"));
        }
        Ok(RequestAuth { token_id: token_id.to_ascii_lowercase(), nonce, unix_ms, mac })
    }

    /// Whether the MAC is that of `token` for `key` and `payload` (constant-time comparison).
    #[must_use]
    pub fn verify(&self, token: &str, key: &str, payload: &[u8]) -> bool {
        request_mac(token, &self.token_id, &self.nonce, self.unix_ms, key, payload).verify_slice(&self.mac).is_ok()
    }
}

fn reply_mac_state(token: &str, ok: bool, nonce: &[u8], key: &str, body: &[u8]) -> HmacSha256 {
    let mut mac = keyed(token);
    let kind = if ok { "reply-ok" } else { "reply-err" };
    mac.update(format!("{SCHEME} {kind}\n{}\n{key}\n", hex(nonce)).as_bytes());
    mac.update(body);
    mac
}

/// The MAC of a reply (`ok`: a success, else an error reply) to the query with `nonce` on `key`.
#[must_use]
pub fn reply_mac(token: &str, ok: bool, nonce: &[u8], key: &str, body: &[u8]) -> [u8; MAC_BYTES] {
    reply_mac_state(token, ok, nonce, key, body).finalize().into_bytes().into()
}

/// Whether `mac` is the reply MAC of `token` for this reply (constant-time comparison).
#[must_use]
pub fn verify_reply(token: &str, ok: bool, nonce: &[u8], key: &str, body: &[u8], mac: &[u8]) -> bool {
    reply_mac_state(token, ok, nonce, key, body).verify_slice(mac).is_ok()
}

/// The attachment of a successful reply: `grl-auth1 <mac hex>`.
#[must_use]
pub fn reply_attachment(mac: &[u8; MAC_BYTES]) -> String {
    format!("{SCHEME} {}", hex(mac))
}

/// The MAC in a successful reply's attachment, `None` if it is not `grl-auth1 <mac hex>`.
#[must_use]
pub fn parse_reply_attachment(attachment: &[u8]) -> Option<[u8; MAC_BYTES]> {
    let text = std::str::from_utf8(attachment).ok()?;
    let (scheme, mac) = text.split_once(' ')?;
    (scheme == SCHEME).then(|| unhex::<MAC_BYTES>(mac)).flatten()
}

/// Appends `mac` to an encoded `grl.v1.Error` as field 15 (skipped by its decoders).
pub fn append_error_mac(error: &mut Vec<u8>, mac: &[u8; MAC_BYTES]) {
    error.push(ERROR_MAC_TAG);
    error.push(MAC_BYTES as u8);
    error.extend_from_slice(mac);
}

/// An error reply's payload split into the encoded `grl.v1.Error` and its appended MAC, `None`
/// if it does not end with one.
#[must_use]
pub fn split_error_mac(payload: &[u8]) -> Option<(&[u8], &[u8])> {
    let at = payload.len().checked_sub(MAC_BYTES + 2)?;
    let (body, tail) = payload.split_at(at);
    (tail[0] == ERROR_MAC_TAG && usize::from(tail[1]) == MAC_BYTES).then(|| (body, &tail[2..]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn requests_round_trip_and_verify() {
        let auth = RequestAuth::sign("s3cret-token-0123", "grl/v1/echo", b"abc", [7; 16], 1_700_000_000_123);
        let text = auth.encode();
        assert!(text.starts_with("grl-auth1 "), "{text}");
        let back = RequestAuth::parse(text.as_bytes()).unwrap();
        assert_eq!(back, auth);
        assert!(back.verify("s3cret-token-0123", "grl/v1/echo", b"abc"));
        assert!(!back.verify("s3cret-token-0124", "grl/v1/echo", b"abc"), "another token");
        assert!(!back.verify("s3cret-token-0123", "grl/v1/list_sessions", b"abc"), "another key");
        assert!(!back.verify("s3cret-token-0123", "grl/v1/echo", b"abd"), "another payload");
        assert_eq!(back.token_id, token_id("s3cret-token-0123"));
        assert_ne!(token_id("a"), token_id("b"));
    }

    #[test]
    fn malformed_attachments_are_named() {
        let good = RequestAuth::sign("t", "k", b"", [1; 16], 5).encode();
        for (bad, what) in [
            ("", "does not start"),
            ("grl-auth2 x", "does not start"),
            ("grl-auth1 zz", "token id"),
            (&good.replace(" 5 ", " -5 "), "time"),
            (&format!("{good} more"), "extra"),
            (&good[..good.len() - 2], "mac"),
        ] {
            match RequestAuth::parse(bad.as_bytes()) {
                Err(AuthError::Malformed(m)) => assert!(m.contains(what), "{bad:?}: {m}"),
                other => panic!("{bad:?}: {other:?}"),
            }
        }
        assert!(RequestAuth::parse(&[0xff, 0xfe]).is_err());
    }

    #[test]
    fn reply_macs_bind_kind_nonce_key_and_body() {
        let mac = reply_mac("tok", true, &[1; 16], "grl/v1/echo", b"body");
        assert!(verify_reply("tok", true, &[1; 16], "grl/v1/echo", b"body", &mac));
        assert!(!verify_reply("tok", false, &[1; 16], "grl/v1/echo", b"body", &mac));
        assert!(!verify_reply("tok", true, &[2; 16], "grl/v1/echo", b"body", &mac));
        assert!(!verify_reply("tok", true, &[1; 16], "grl/v1/act", b"body", &mac));
        assert!(!verify_reply("tok", true, &[1; 16], "grl/v1/echo", b"bodY", &mac));
        assert!(!verify_reply("other", true, &[1; 16], "grl/v1/echo", b"body", &mac));
        assert_eq!(parse_reply_attachment(reply_attachment(&mac).as_bytes()), Some(mac));
        assert_eq!(parse_reply_attachment(b"grl-auth1 00"), None);
    }

    #[test]
    fn error_macs_ride_in_a_skipped_field() {
        let error = crate::v1::Error {
            code: 16,
            message: "no token".into(),
            session_unknown: false,
            session_moved: false,
            detail: None,
        };
        let mut bytes = error.encode_to_vec();
        let mac = [9u8; MAC_BYTES];
        append_error_mac(&mut bytes, &mac);
        assert_eq!(crate::v1::Error::decode(&*bytes).unwrap(), error, "decoders skip field 15");
        let (body, got) = split_error_mac(&bytes).unwrap();
        assert_eq!(body, error.encode_to_vec());
        assert_eq!(got, mac);
        assert_eq!(split_error_mac(&error.encode_to_vec()), None);
    }

    #[test]
    fn constant_time_equality() {
        assert!(ct_eq(b"abc", b"abc"));
        assert!(!ct_eq(b"abc", b"abd"));
        assert!(!ct_eq(b"abc", b"abcd"));
        assert_ne!(new_nonce().unwrap(), new_nonce().unwrap());
        assert_eq!(hex(&[0, 255, 16]), "00ff10");
        assert_eq!(unhex::<3>("00FF10"), Some([0, 255, 16]));
    }
}
