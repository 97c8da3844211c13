"""Token authentication of Zenoh queries and replies, byte for byte as the Rust
``grl_proto::auth`` (see docs/security.md): the token never travels; the query's attachment
carries the token's id, a fresh nonce, the time and an HMAC-SHA256 of the query, and the server
signs its replies with the same token and nonce. A client with a token accepts only signed
replies, so a rogue queryable that does not know the token cannot answer in the server's name.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import time

SCHEME = "grl-auth1"
NONCE_BYTES = 16
MAC_BYTES = 32
_ERROR_MAC_TAG = (15 << 3) | 2


def token_id(token: str) -> str:
    """The public id of ``token``: hex of the first 8 bytes of SHA-256("grl-auth1 token-id\\n" + token)."""
    return hashlib.sha256(b"grl-auth1 token-id\n" + token.encode()).digest()[:8].hex()


def sign_request(token: str, key: str, payload: bytes, nonce: bytes | None = None, unix_ms: int | None = None) -> tuple[str, bytes]:
    """The attachment of a query on ``key`` with ``payload``, and its nonce."""
    nonce = os.urandom(NONCE_BYTES) if nonce is None else nonce
    unix_ms = int(time.time() * 1000) if unix_ms is None else unix_ms
    ident = token_id(token)
    head = f"{SCHEME} request\n{ident}\n{nonce.hex()}\n{unix_ms}\n{key}\n".encode()
    mac = hmac.new(token.encode(), head + payload, hashlib.sha256).hexdigest()
    return f"{SCHEME} {ident} {nonce.hex()} {unix_ms} {mac}", nonce


def reply_mac(token: str, ok: bool, nonce: bytes, key: str, body: bytes) -> bytes:
    """The MAC of a success (``ok``) or error reply to the query with ``nonce`` on ``key``."""
    kind = "reply-ok" if ok else "reply-err"
    head = f"{SCHEME} {kind}\n{nonce.hex()}\n{key}\n".encode()
    return hmac.new(token.encode(), head + body, hashlib.sha256).digest()


def verify_reply(token: str, ok: bool, nonce: bytes, key: str, body: bytes, mac: bytes | None) -> bool:
    """Whether ``mac`` is the reply MAC (constant-time comparison)."""
    return mac is not None and hmac.compare_digest(reply_mac(token, ok, nonce, key, body), mac)


def parse_reply_attachment(attachment: bytes | None) -> bytes | None:
    """The MAC of a success reply's attachment ``grl-auth1 <hex>``, else ``None``."""
    if not attachment:
        return None
    try:
        scheme, mac = attachment.decode().split(" ", 1)
        raw = bytes.fromhex(mac)
    except (UnicodeDecodeError, ValueError):
        return None
    return raw if scheme == SCHEME and len(raw) == MAC_BYTES else None


def split_error_mac(payload: bytes) -> tuple[bytes, bytes] | None:
    """An error reply split into the encoded ``grl.v1.Error`` and the MAC appended as field 15."""
    if len(payload) < MAC_BYTES + 2:
        return None
    body, tail = payload[: -(MAC_BYTES + 2)], payload[-(MAC_BYTES + 2) :]
    if tail[0] != _ERROR_MAC_TAG or tail[1] != MAC_BYTES:
        return None
    return body, tail[2:]


def resolve_token(token: str | None = None, token_file: str | os.PathLike | None = None) -> str | None:
    """``token``, else the first non-empty line of ``token_file``, else ``$GRL_TOKEN``, else None."""
    if token:
        return token.strip()
    if token_file:
        with open(token_file) as f:
            for line in f:
                if line.strip():
                    return line.strip()
        raise ValueError(f"the token file {token_file} is empty")
    env = os.environ.get("GRL_TOKEN", "").strip()
    return env or None
