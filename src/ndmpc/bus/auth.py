"""Every message of a flight authenticated, not only parsed: who may speak, and which session.

A flight has keys, given to each process like its config (``--key-file``: a key file, or the
folder of a flight's key files, where each process reads its own ``<role>.key``):

- **role keys** (the default: ``ndmpc fly`` makes them per flight, ``ndmpc make-key --out DIR``
  for a flight across hosts, compose's one-shot ``keys`` service for ``docker compose up``): a
  master key that only the supervisor holds, and for every other process its own key derived
  from it (HKDF-SHA256, RFC 5869, by role name: ``leader``, ``agent3``) and the members' key
  (derived too). Every message carries two HMAC-SHA256 tags: the **role tag**, with the key of
  the process the supervisor exchanges it with (a state: its sender's; a tick, a stop: its
  receiver's; a hello: its sender's), which only that process and the supervisor can make,
  and the **members' tag** over the body and the role tag, which every member checks first
  (a stranger's message stops at the door). So the supervisor believes a state only from its
  vehicle's own process, an agent believes a tick or a stop only from the supervisor, and an
  agent believes another vehicle's state only as the supervisor's tick names it (by the
  SHA-256 of its bytes, :func:`ndmpc.bus.messages.state_digest`): no member speaks for another.
- **a shared flight key** (``scheme: hmac``, files written by earlier versions): one
  HMAC-SHA256 tag with a key every process holds; it keeps strangers out, not members.
- **a key pair per process** (``ndmpc secure-config``, and ``fly`` with a real network, where
  no tick names the states): every message is signed with its sender's Ed25519 key and checked
  against the sender's public key, which every process's key file lists.

A message's body names its run, type, sender and sample, and the session of the process that
sent it (a random id made when the process starts, which it also puts in its liveliness
token's key). A liveliness token proves nothing (anyone on the router can declare one): the
supervisor takes a session for a vehicle only once that session has answered a fresh
challenge with its role's key (:func:`ndmpc.bus.messages.encode_hello`), and an agent takes
the supervisor's session only from its first authentic tick or stop.
"""

from __future__ import annotations

import contextlib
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
SCHEMES = ("roles", "hmac", "ed25519")
_HKDF_SALT = b"ndmpc role keys v1"
#: the derivation label of the members' key (never a role's name)
MEMBERS = "members"


class NotAuthentic(ValueError):
    """A message whose tag or signature does not verify; ``why`` names the check that failed
    (``not a member``, ``forged``: a member's tag over another role's, ``bad signature``,
    ``no key``: :data:`ndmpc.bus.refusals.WHY`), the text says more."""

    def __init__(self, why: str, detail: str) -> None:
        super().__init__(detail)
        self.why = why


def new_session_id() -> str:
    """A process's session id: 16 random bytes, hex (one key chunk)."""
    return secrets.token_hex(16)


def derive_key(master: bytes, label: str) -> bytes:
    """The 32-byte key of ``label`` (a role name, or :data:`MEMBERS`) from a flight's master key:
    HKDF-SHA256 (RFC 5869) with a fixed salt, ``label`` as the info, one block."""
    prk = hmac.digest(_HKDF_SALT, master, hashlib.sha256)
    return hmac.digest(prk, label.encode() + b"\x01", hashlib.sha256)


@dataclass
class Keys:
    """One process's keys.

    Attributes
    ----------
    scheme : ``roles`` (a key per role, derived from a master only the supervisor holds),
        ``hmac`` (one shared key) or ``ed25519`` (a key pair per process).
    shared : the members' key (roles; derived from ``master`` when it is given) or the flight
        key (hmac).
    private : this process's Ed25519 private key, raw 32 bytes (ed25519).
    public : every process's Ed25519 public key, raw 32 bytes, by role name (``supervisor``,
        ``leader``, ``agent3``) (ed25519).
    role : whose keys these are (roles: ``supervisor`` holds ``master``, any other its ``own``).
    own : this role's key (roles; derived from ``master`` when it is given).
    master : the flight's master key (roles: the supervisor's only).
    """

    # the secrets are left out of repr: a traceback that prints its locals must not print them
    scheme: str
    shared: bytes = field(default=b"", repr=False)
    private: bytes = field(default=b"", repr=False)
    public: dict[str, bytes] = field(default_factory=dict)
    role: str = ""
    own: bytes = field(default=b"", repr=False)
    master: bytes = field(default=b"", repr=False)

    def __post_init__(self) -> None:
        self._signer = self._verifiers = None
        self._derived: dict[str, bytes] = {}
        if self.scheme == "roles":
            if self.master:
                if len(self.master) < 16:
                    raise UserError("the master key is too short: 16 bytes at least (ndmpc make-key writes 32)")
                self.shared = derive_key(self.master, MEMBERS)
                self.own = derive_key(self.master, self.role or "supervisor")
            if not self.role or len(self.own) < 16 or len(self.shared) < 16:
                raise UserError("a role key file names its role and holds its key and the members' key")
        elif self.scheme == "hmac":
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
            raise UserError(f"key scheme {self.scheme!r}: use {', '.join(SCHEMES)}")

    @classmethod
    def new_flight(cls) -> Keys:
        """A fresh flight's supervisor keys (role keys under a new random master)."""
        return cls("roles", role="supervisor", master=secrets.token_bytes(KEY_BYTES))

    def for_role(self, role: str) -> Keys:
        """The keys of process ``role`` (``leader``, ``agent3``), derived from the master (the
        supervisor's keys only): its own key and the members', nothing else."""
        if self.scheme != "roles" or not self.master:
            raise UserError("only the flight's master key derives other processes' keys")
        if role == "supervisor":
            return self
        return Keys("roles", shared=self.shared, role=role, own=self.key_of(role))

    def key_of(self, role: str) -> bytes | None:
        """Role ``role``'s key, if this process holds it (its own; any, with the master)."""
        if role == self.role:
            return self.own
        if not self.master:
            return None
        if role not in self._derived:
            self._derived[role] = derive_key(self.master, role)
        return self._derived[role]

    @property
    def tag_bytes(self) -> int:
        return {"roles": 2 * HMAC_TAG, "hmac": HMAC_TAG}.get(self.scheme, SIGNATURE)

    def seal(self, body: bytes, party: str | None = None) -> bytes:
        """``body`` with its tags (roles: the role tag with ``party``'s key, this process's own
        when None, then the members' tag; hmac: one tag) or this process's signature appended."""
        if self.scheme == "roles":
            key = self.key_of(party or self.role)
            if key is None:
                raise UserError(f"{self.role} holds no key of {party}: it cannot speak to or for it")
            sealed = body + hmac.digest(key, body, hashlib.sha256)
            return sealed + hmac.digest(self.shared, sealed, hashlib.sha256)
        if self.scheme == "hmac":
            return body + hmac.digest(self.shared, body, hashlib.sha256)
        if self._signer is None:
            raise UserError("this key file holds no private key: it cannot sign")
        return body + self._signer.sign(body)

    def open(self, payload: bytes, sender: str, party: str | None = None) -> bytes:
        """The body of ``payload``, if its tags or signature verify; raises
        :class:`NotAuthentic` otherwise. ``sender`` is the role name it must come from
        (``agent3``: its signature); with role keys, ``party`` (default ``sender``) is the role
        whose key made its role tag, checked where this process holds that key (the members'
        tag alone otherwise: what such a message says is believed only as a tick names it)."""
        n = self.tag_bytes
        if len(payload) <= n:
            raise NotAuthentic("not a member", "too short to carry a tag")
        if self.scheme == "roles":
            sealed, members = payload[:-HMAC_TAG], payload[-HMAC_TAG:]
            if not hmac.compare_digest(members, hmac.digest(self.shared, sealed, hashlib.sha256)):
                raise NotAuthentic(
                    "not a member", "members' tag does not verify (not a member of this flight, or altered)"
                )
            body, tag = sealed[:-HMAC_TAG], sealed[-HMAC_TAG:]
            role = party or sender
            key = self.key_of(role)
            if key is not None and not hmac.compare_digest(tag, hmac.digest(key, body, hashlib.sha256)):
                raise NotAuthentic("forged", f"role tag does not verify as {role}'s")
            return body
        body, tag = payload[:-n], payload[-n:]
        if self.scheme == "hmac":
            if not hmac.compare_digest(tag, hmac.digest(self.shared, body, hashlib.sha256)):
                raise NotAuthentic("not a member", "tag does not verify (no flight key, or altered)")
            return body
        verifier = self._verifiers.get(sender)
        if verifier is None:
            raise NotAuthentic("no key", f"no public key for {sender}")
        from cryptography.exceptions import InvalidSignature

        try:
            verifier.verify(tag, body)
        except InvalidSignature:
            raise NotAuthentic("bad signature", f"signature does not verify as {sender}'s") from None
        return body


def role_name(role: str, vid: int) -> str:
    """The key file's name of a process: ``supervisor``, ``leader``, ``agent<id>``."""
    return f"agent{vid}" if role == "agent" else role


def make_shared_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def key_text(keys: Keys) -> str:
    """``keys`` as the text of a key file (JSON, hex)."""
    data: dict = {"scheme": keys.scheme}
    if keys.scheme == "roles":
        data["role"] = keys.role
        if keys.master:
            data["master"] = keys.master.hex()
        else:
            data["key"] = keys.own.hex()
            data["members"] = keys.shared.hex()
    elif keys.scheme == "hmac":
        data["key"] = keys.shared.hex()
    else:
        data["private"] = keys.private.hex()
        data["public"] = {role: k.hex() for role, k in keys.public.items()}
    return json.dumps(data, indent=2) + "\n"


def write_key_file(path: Path, keys: Keys) -> Path:
    """Write ``keys`` as a key file (:func:`key_text`), readable by its owner only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key_text(keys))
    return path


def hand_over(keys: Keys) -> int:
    """A pipe holding ``keys`` (:func:`key_text`) for a child process: returns its read end, to
    pass to the child (``pass_fds``, ``--key-fd``) and close here after it started; the write
    end is written and closed at once, before any child reads (so the text must fit the pipe's
    buffer, 64 KiB on Linux: role keys take 0.2 kB, Ed25519 keys 0.1 kB more per process).
    Nothing touches the disk, nothing lands in an environment."""
    data = key_text(keys).encode()
    if len(data) > 65_536:
        raise UserError(f"a key file of {len(data)} bytes does not fit a pipe: give the processes --key-file")
    read, write = os.pipe()
    try:
        os.write(write, data)
    finally:
        os.close(write)
    return read


def read_key_fd(fd: int, *, role: str | None = None) -> Keys:
    """The keys a parent handed over on descriptor ``fd`` (:func:`hand_over`), read to its end and
    closed: it is gone from this process's descriptors once read."""
    chunks = []
    try:
        while chunk := os.read(fd, 65_536):
            chunks.append(chunk)
    except OSError as err:
        raise UserError(f"--key-fd {fd}: cannot read ({err.strerror}): give it only as ndmpc fly does") from None
    finally:
        with contextlib.suppress(OSError):  # already closed: nothing more to give back
            os.close(fd)
    try:
        keys = _parse_key_file(json.loads(b"".join(chunks)))
    except (ValueError, KeyError, TypeError) as err:
        raise UserError(f"--key-fd {fd}: not a flight key ({err})") from None
    return _for_role(keys, role, f"--key-fd {fd}")


def write_flight_keys(folder: Path, master: Keys, roles: list[str], *, split: bool = False) -> Path:
    """A flight's key files in ``folder``: ``supervisor.key`` (the master) and ``<role>.key``
    for each of ``roles`` (its own key and the members'), each owner-only: give each process
    only its own. ``split``: each in a folder of its own, ``<role>/<role>.key`` (one volume per
    role under compose; the folders must exist or be creatable)."""
    folder.mkdir(parents=True, exist_ok=True)
    for role in ["supervisor", *roles]:
        where = folder / role if split else folder
        where.mkdir(exist_ok=True)
        write_key_file(where / f"{role}.key", master.for_role(role))
    return folder


def _parse_key_file(data: dict) -> Keys:
    scheme = data["scheme"]
    if scheme == "roles":
        if "master" in data:
            return Keys("roles", role=data.get("role", "supervisor"), master=bytes.fromhex(data["master"]))
        return Keys("roles", role=data["role"], own=bytes.fromhex(data["key"]), shared=bytes.fromhex(data["members"]))
    if scheme == "hmac":
        return Keys("hmac", shared=bytes.fromhex(data["key"]))
    return Keys(
        scheme,
        private=bytes.fromhex(data.get("private", "")),
        public={role: bytes.fromhex(k) for role, k in data["public"].items()},
    )


def load_keys(path: str | Path | None = None, *, role: str | None = None, shared_hex: str | None = None) -> Keys:
    """Process ``role``'s keys (``supervisor``, ``leader``, ``agent3``; None: whatever the file
    holds): from a key file, from ``<role>.key`` in a folder of key files, or from a master key
    given in hex (the ``NDMPC_FLIGHT_KEY`` of a trusted host: every process derives its own);
    a master key file given to another role derives that role's keys. Refuses, by name, a
    flight without keys, a missing file, and a role's file given to another role."""
    if path is None and not shared_hex:
        raise UserError(
            "no flight key: give --key-file FILE or DIR (ndmpc make-key --out DIR writes one per process) or set "
            "NDMPC_FLIGHT_KEY; ndmpc fly makes its own"
        )
    if path is None:
        try:
            master = Keys("roles", role="supervisor", master=bytes.fromhex(shared_hex))
        except ValueError:
            raise UserError("NDMPC_FLIGHT_KEY: not a hex string (ndmpc make-key prints one)") from None
        return master.for_role(role) if role else master
    path = Path(path)
    if path.is_dir():
        if role is None:
            raise UserError(f"--key-file {path}: a folder of key files, but no role to pick one")
        file = path / f"{role}.key"
        if not file.exists():
            file = path / role / f"{role}.key"  # make-key --split's layout
        if not file.exists():
            raise UserError(f"--key-file {path}: no {role}.key (ndmpc make-key --out DIR writes one per process)")
        path = file
    try:
        keys = _parse_key_file(json.loads(path.read_text()))
    except OSError as err:
        raise UserError(f"--key-file {path}: cannot read ({err.strerror})") from None
    except (ValueError, KeyError, TypeError) as err:
        raise UserError(f"--key-file {path}: not a flight key file ({err})") from None
    return _for_role(keys, role, f"--key-file {path}")


def _for_role(keys: Keys, role: str | None, source: str) -> Keys:
    """``keys`` as process ``role``'s: its own, or derived from a master; refused by name when
    they are another role's."""
    if keys.scheme != "roles" or role is None or role == keys.role:
        return keys
    if keys.master:
        return keys.for_role(role)
    raise UserError(f"{source}: {keys.role}'s keys, not {role}'s (each process needs its own)")
