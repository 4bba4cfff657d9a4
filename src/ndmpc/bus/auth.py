"""Every message of a flight authenticated, not only parsed: who may speak, and which session.

A flight has keys, given to each process like its config (a key file, ``--key-file``, or
``NDMPC_FLIGHT_KEY``):

- **a shared flight key** (``ndmpc fly`` makes one per flight; ``ndmpc make-key`` one for a
  flight across hosts): every message carries ``HMAC-SHA256(key, body)`` after its bytes. A
  process without the key can neither send a message that is believed nor alter one.
- **a key pair per process** (``ndmpc secure-config``): every message is signed with its
  sender's Ed25519 key and checked against the sender's public key, which every process's key
  file lists: one process cannot speak for another, even with the flight's network access.

A message's body names its run, type, sender and sample, and the session of the process that
sent it (a random id made when the process starts, which it also puts in its liveliness
token's key): a receiver believes a vehicle's messages only from the session that holds that
vehicle's token, so a second process with the same credentials, or a recording of an earlier
flight with the same run id, is refused.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from ndmpc.errors import UserError

HMAC_TAG = 32  # bytes of an HMAC-SHA256 tag
SIGNATURE = 64  # bytes of an Ed25519 signature
KEY_BYTES = 32


class NotAuthentic(ValueError):
    """A message whose tag or signature does not verify; the text says which check failed."""


def new_session_id() -> str:
    """A process's session id: 16 random bytes, hex (one key chunk)."""
    return secrets.token_hex(16)


@dataclass
class Keys:
    """One process's keys.

    Attributes
    ----------
    scheme : ``hmac`` (one shared key) or ``ed25519`` (a key pair per process).
    shared : the flight key (hmac).
    private : this process's Ed25519 private key, raw 32 bytes (ed25519).
    public : every process's Ed25519 public key, raw 32 bytes, by role name (``supervisor``,
        ``leader``, ``agent3``) (ed25519).
    """

    scheme: str
    shared: bytes = b""
    private: bytes = b""
    public: dict[str, bytes] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._signer = self._verifiers = None
        if self.scheme == "hmac":
            if len(self.shared) < 16:
                raise UserError("the flight key is too short: 16 bytes at least (ndmpc make-key writes 32)")
        elif self.scheme == "ed25519":
            try:
                from cryptography.hazmat.primitives.asymmetric.ed25519 import (
                    Ed25519PrivateKey,
                    Ed25519PublicKey,
                )
            except ImportError:
                raise UserError(
                    "per-process keys need the 'cryptography' package: pip install 'ndmpc[secure]'"
                ) from None
            self._signer = Ed25519PrivateKey.from_private_bytes(self.private) if self.private else None
            self._verifiers = {role: Ed25519PublicKey.from_public_bytes(k) for role, k in self.public.items()}
        else:
            raise UserError(f"key scheme {self.scheme!r}: use hmac or ed25519")

    @property
    def tag_bytes(self) -> int:
        return HMAC_TAG if self.scheme == "hmac" else SIGNATURE

    def seal(self, body: bytes) -> bytes:
        """``body`` with its tag (HMAC) or this process's signature appended."""
        if self.scheme == "hmac":
            return body + hmac.digest(self.shared, body, hashlib.sha256)
        if self._signer is None:
            raise UserError("this key file holds no private key: it cannot sign")
        return body + self._signer.sign(body)

    def open(self, payload: bytes, sender: str) -> bytes:
        """The body of ``payload``, if its tag or signature (by ``sender``, a role name such as
        ``agent3``) verifies; raises :class:`NotAuthentic` otherwise."""
        n = self.tag_bytes
        if len(payload) <= n:
            raise NotAuthentic("too short to carry a tag")
        body, tag = payload[:-n], payload[-n:]
        if self.scheme == "hmac":
            if not hmac.compare_digest(tag, hmac.digest(self.shared, body, hashlib.sha256)):
                raise NotAuthentic("tag does not verify (no flight key, or altered)")
            return body
        verifier = self._verifiers.get(sender)
        if verifier is None:
            raise NotAuthentic(f"no public key for {sender}")
        from cryptography.exceptions import InvalidSignature

        try:
            verifier.verify(tag, body)
        except InvalidSignature:
            raise NotAuthentic(f"signature does not verify as {sender}'s") from None
        return body


def role_name(role: str, vid: int) -> str:
    """The key file's name of a process: ``supervisor``, ``leader``, ``agent<id>``."""
    return f"agent{vid}" if role == "agent" else role


def make_shared_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def write_key_file(path: Path, keys: Keys) -> Path:
    """Write ``keys`` as a key file (JSON, hex), readable by its owner only."""
    data = {"scheme": keys.scheme}
    if keys.scheme == "hmac":
        data["key"] = keys.shared.hex()
    else:
        data["private"] = keys.private.hex()
        data["public"] = {role: k.hex() for role, k in keys.public.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(data, indent=2) + "\n")
    return path


def load_keys(path: str | Path | None = None, *, shared_hex: str | None = None) -> Keys:
    """A process's keys: from a key file, or a shared flight key given in hex (the
    ``NDMPC_FLIGHT_KEY`` of containers); refuse, by name, a flight without one."""
    if path is None and not shared_hex:
        raise UserError(
            "no flight key: give --key-file FILE (ndmpc make-key --out FILE writes one) or set "
            "NDMPC_FLIGHT_KEY; ndmpc fly makes its own"
        )
    if path is None:
        try:
            return Keys("hmac", shared=bytes.fromhex(shared_hex))
        except ValueError:
            raise UserError("NDMPC_FLIGHT_KEY: not a hex string (ndmpc make-key prints one)") from None
    try:
        data = json.loads(Path(path).read_text())
        if data["scheme"] == "hmac":
            return Keys("hmac", shared=bytes.fromhex(data["key"]))
        return Keys(
            data["scheme"],
            private=bytes.fromhex(data.get("private", "")),
            public={role: bytes.fromhex(k) for role, k in data["public"].items()},
        )
    except OSError as err:
        raise UserError(f"--key-file {path}: cannot read ({err.strerror})") from None
    except (ValueError, KeyError, TypeError) as err:
        raise UserError(f"--key-file {path}: not a flight key file ({err})") from None
