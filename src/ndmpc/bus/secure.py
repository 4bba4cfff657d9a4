"""Who may speak: Zenoh configs for a flight across hosts with TLS, user/password
authentication and access control (``ndmpc secure-config``).

One call writes, for one scenario and run id, into a folder:

===================  ==========================================================================
file                 what it is
===================  ==========================================================================
``ca.pem``           the flight's own certificate authority (every process trusts only it)
``ca.key``           its private key: keep it off the vehicles; it signs nothing else later
``router.pem/.key``  the router's TLS certificate (for the host names and addresses given)
``users.txt``        user:password of every role (the router's dictionary); secret
``router.json5``     the router: TLS, the dictionary, access control (deny by default)
``<role>.json5``     one client config per process: ``supervisor``, ``leader``, ``agent<id>``,
                     each with its own user and password and the CA to trust
``<role>.key``       one key file per process (``--key-file``): its own Ed25519 private key and
                     every process's public key; it signs what it sends and checks what it
                     receives (:mod:`ndmpc.bus.auth`): one process cannot speak for another
===================  ==========================================================================

Access control at the router, per user: agent i may only publish its state
(``ndmpc/<run>/vehicle/<i>/state/*``) and its beats, subscribe to its own tick, the stop
message, the supervisor's beats to it and the states it may hear, answer for its own history
and hello, ask any vehicle's history, declare its own liveliness token and watch the
supervisor's; the leader likewise with id 0; the
supervisor may do anything under ``ndmpc/<run>/``. A process without the right password
cannot connect; a vehicle cannot publish as another, nor send ticks or stop the flight. The
supervisor's own checks (run id, sender id against the key) stay in force behind this.

What any one session may push is bounded at the router too (:func:`session_limits`): a
message over the flight's largest message size (:func:`message_size_limit`) is dropped, and
of a session's states and beats the router forwards at most ``2 x max_sample_hz`` states of each vehicle
and ``5 x`` the beat rate a second (zenoh's downsampling: per session and rule, a message that
follows the previous one sooner is dropped). A member that floods its own keys costs the others
at most that.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import secrets
from pathlib import Path

import numpy as np

from ndmpc.bus import keys
from ndmpc.bus.auth import Keys, new_session_id, write_key_file
from ndmpc.bus.endpoint import BEAT_S
from ndmpc.bus.messages import DIGEST_BYTES, StateMessage, encode_state, encode_tick
from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.defaults import MAX_SAMPLE_HZ
from ndmpc.errors import UserError
from ndmpc.formation.information import Broadcast

ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]


def _certificates(out: Path, hosts: list[str]) -> None:
    """A self-signed CA and a router certificate for ``hosts`` (names or IP addresses)."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID
    except ImportError:
        raise UserError("ndmpc secure-config needs the 'cryptography' package: pip install 'ndmpc[secure]'") from None

    now = datetime.datetime.now(datetime.UTC)
    valid = {
        "not_valid_before": now - datetime.timedelta(minutes=5),
        "not_valid_after": now + datetime.timedelta(days=365),
    }

    def pem_key(key, path: Path) -> None:
        path.write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            )
        )
        path.chmod(0o600)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "ndmpc flight CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid["not_valid_before"])
        .not_valid_after(valid["not_valid_after"])
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, hosts[0])]))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid["not_valid_before"])
        .not_valid_after(valid["not_valid_after"])
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    pem_key(ca_key, out / "ca.key")
    (out / "router.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    pem_key(key, out / "router.key")


def _vehicle_rules(run: str, role: str, vid: int) -> list[dict]:
    """What the process of vehicle ``vid`` (agent or leader) may send and receive.

    It publishes only its own state (in whichever cell it is) and answers queries only for its
    own history; it may listen to any vehicle's state and ask any vehicle's history (SPEC 8:
    which cells and ancestors it needs changes as the formation moves, so the rule names every
    vehicle's state keys, and nothing else of the flight's but its own tick and the stop)."""
    user = f"{role}{vid}" if role == "agent" else role
    supervisor_alive = keys.alive(run, "supervisor", 0)
    every_state, every_history = keys.state(run, "*", "*"), keys.history(run, "*")
    own_state, own_history = keys.state(run, vid, "*"), keys.history(run, vid)
    own_hello, every_hello = keys.hello(run, vid), keys.hello(run, "*")  # the supervisor's challenge
    own_beat, every_beat = keys.beat(run, vid), keys.beat(run, "*")  # it is alive, to the supervisor
    from_supervisor = [keys.tick(run, vid), keys.stop(run, vid), keys.supervisor_beat(run, vid)]
    return [
        {
            "id": f"{user}-in",
            "flows": ["ingress"],
            "permission": "allow",
            "messages": ["put"],
            "key_exprs": [own_state, own_beat],
        },
        {
            "id": f"{user}-subscribe",
            "flows": ["ingress"],
            "permission": "allow",
            "messages": ["declare_subscriber"],
            "key_exprs": [*from_supervisor, every_state],
        },
        {
            "id": f"{user}-history",
            "flows": ["ingress"],
            "permission": "allow",
            "messages": ["declare_queryable", "reply"],
            "key_exprs": [own_history, own_hello],
        },
        {
            "id": f"{user}-ask",
            "flows": ["ingress"],
            "permission": "allow",
            "messages": ["query"],
            "key_exprs": [every_history],
        },
        {
            "id": f"{user}-alive",
            "flows": ["ingress"],
            "permission": "allow",
            "messages": ["liveliness_token"],
            "key_exprs": [keys.alive(run, role, vid)],
        },
        {
            "id": f"{user}-watch",
            "flows": ["ingress"],
            "permission": "allow",
            "messages": ["declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": [supervisor_alive],
        },
        {
            "id": f"{user}-out",
            "flows": ["egress"],
            "permission": "allow",
            "messages": ["put"],
            "key_exprs": [*from_supervisor, every_state],
        },
        # the others' subscriptions to its states (and the supervisor's to its beats) must reach
        # the process, or its publisher never sends (zenoh filters at the writer); a rule
        # matches only key expressions it includes, so the rule names the wildcards
        {
            "id": f"{user}-out-interest",
            "flows": ["egress"],
            "permission": "allow",
            "messages": ["declare_subscriber"],
            "key_exprs": [every_state, every_beat],
        },
        {
            "id": f"{user}-out-history",
            "flows": ["egress"],
            "permission": "allow",
            "messages": ["query"],
            "key_exprs": [own_history, own_hello],
        },
        {
            "id": f"{user}-out-answers",
            "flows": ["egress"],
            "permission": "allow",
            "messages": ["reply", "declare_queryable"],
            "key_exprs": [every_history, every_hello],
        },
        {
            "id": f"{user}-out-alive",
            "flows": ["egress"],
            "permission": "allow",
            "messages": ["liveliness_token", "reply"],
            "key_exprs": [supervisor_alive],
        },
    ]


def message_size_limit(scenario: Scenario) -> int:
    """The largest message a flight of ``scenario`` may carry [bytes]: twice the larger of a
    state (its plan of ``horizon`` samples, with a drift) and a tick naming, for every sender,
    as many samples as its links may deliver at once (the worst delay, a rejoin's catch-up),
    plus 1 KiB, rounded up to a KiB; at least 4 KiB. A message above it is no flight's."""
    vid = scenario.ids[-1]
    signing = signing_key_set(["supervisor", f"agent{vid}"])
    sid = new_session_id()
    plan = np.full((scenario.horizon, 4), -1e6)
    state = StateMessage(Broadcast(vid, 10**9, np.full(4, -1e6), plan, np.full(4, -1e6)))
    state_bytes = len(encode_state("r" * 64, state, keys=signing[f"agent{vid}"], sid=sid))
    per_sender = scenario.worst_delay + 3
    named = [(s, 10**9, bytes(DIGEST_BYTES)) for s in scenario.senders for _ in range(per_sender)]
    four = np.full(4, -1e6)
    tick = encode_tick("r" * 64, vid, 10**9, four, four, named, keys=signing["supervisor"], sid=sid, to=sid)
    largest = max(state_bytes, len(tick))
    return max(4096, -(-(2 * largest + 1024) // 1024) * 1024)


def session_limits(scenario: Scenario, run: str, max_sample_hz: float = MAX_SAMPLE_HZ) -> dict:
    """The router's bounds on what one session pushes (zenoh config sections
    ``low_pass_filter`` and ``downsampling``, applied to every session as it enters the router):
    nothing of the run above :func:`message_size_limit`; a session's states of one vehicle at
    most ``2 x max_sample_hz`` a second (a vehicle sends one a sample; twice, so that the jitter of
    a flight at its fastest drops none), its beats at most 5 per beat period."""
    if not max_sample_hz > 0:
        raise UserError(f"max sample rate {max_sample_hz!r}: expected a positive number of samples a second")
    return {
        "low_pass_filter": [
            {
                "id": "flight-message-size",
                "flows": ["ingress"],
                "messages": ["put", "delete", "query", "reply"],
                "key_exprs": [f"{keys.PREFIX}/{run}/**"],
                "size_limit": message_size_limit(scenario),
            }
        ],
        "downsampling": [
            {
                "id": "flight-rates",
                "flows": ["ingress"],
                "messages": ["put"],
                # a rule's clock is per session and rule: one per sender, since the supervisor's
                # session publishes every moving obstacle's states
                "rules": [{"key_expr": keys.state(run, s, "*"), "freq": 2.0 * max_sample_hz} for s in scenario.senders]
                + [{"key_expr": keys.beat(run, "*"), "freq": 5.0 / BEAT_S}],
            }
        ],
    }


def signing_keys(out: Path, users: list[str]) -> list[Path]:
    """An Ed25519 key pair per process; each one's key file holds its private key and every
    process's public key (:func:`ndmpc.bus.auth.write_key_file`)."""
    return [write_key_file(out / f"{u}.key", keys) for u, keys in signing_key_set(users).items()]


def signing_key_set(users: list[str]) -> dict[str, Keys]:
    """An Ed25519 key pair per process, in memory, by role name: each one's keys hold its private
    key and every process's public key."""
    try:
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    except ImportError:
        raise UserError("ndmpc secure-config needs the 'cryptography' package: pip install 'ndmpc[secure]'") from None
    raw = serialization.Encoding.Raw
    private = {u: Ed25519PrivateKey.generate() for u in users}
    public = {u: k.public_key().public_bytes(raw, serialization.PublicFormat.Raw) for u, k in private.items()}
    return {
        u: Keys(
            "ed25519",
            private=k.private_bytes(raw, serialization.PrivateFormat.Raw, serialization.NoEncryption()),
            public=public,
        )
        for u, k in private.items()
    }


def _listen_address(router_host: str, listen_host: str | None) -> str:
    """Where the router listens: ``listen_host`` if given, else the router host when it is an IP
    address (a name cannot be bound: then every interface, 0.0.0.0, said in the output)."""
    if listen_host:
        return listen_host
    try:
        ipaddress.ip_address(router_host)
        return router_host
    except ValueError:
        return "0.0.0.0"


def write_secure_configs(
    scenario: Scenario,
    out: Path,
    *,
    run_id: str,
    router_host: str,
    port: int = 7447,
    hosts: list[str] | None = None,
    install_dir: Path | None = None,
    listen_host: str | None = None,
    max_sample_hz: float = MAX_SAMPLE_HZ,
) -> list[Path]:
    """Write the files of the module docstring into ``out``; returns the paths written.

    Parameters
    ----------
    router_host : the name or address the clients connect to (it must be in the certificate).
    hosts : every name and address of the router host for its certificate (default: the
        router host, ``localhost`` and ``127.0.0.1``).
    install_dir : where the folder will be on the hosts (the configs name their files by
        absolute path); default: ``out`` here.
    max_sample_hz : the fastest the flight may fly [samples/s] (:func:`session_limits`).
    """
    keys.check_run_id(run_id)
    out.mkdir(parents=True, exist_ok=True)
    cert_hosts = list(dict.fromkeys([router_host, *(hosts or ["localhost", "127.0.0.1"])]))
    _certificates(out, cert_hosts)
    roles = [("supervisor", "supervisor", VIRTUAL_LEADER_ID), ("leader", "leader", VIRTUAL_LEADER_ID)]
    roles += [(f"agent{v}", "agent", v) for v in scenario.ids]
    passwords = {user: secrets.token_urlsafe(18) for user, _, _ in roles}
    users = out / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    users.chmod(0o600)
    rules = [
        {
            "id": "supervisor-all",
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "messages": ALL_MESSAGES,
            "key_exprs": [f"{keys.PREFIX}/{run_id}/**"],
        }
    ]
    policies = [{"id": "supervisor", "subjects": ["supervisor"], "rules": ["supervisor-all"]}]
    subjects = [{"id": user, "usernames": [user]} for user, _, _ in roles]
    for user, role, vid in roles[1:]:
        r = _vehicle_rules(run_id, role, vid)
        rules += r
        policies.append({"id": user, "subjects": [user], "rules": [x["id"] for x in r]})
    tls_dir = (install_dir or out).resolve()
    router = {
        "mode": "router",
        "listen": {"endpoints": [f"tls/{_listen_address(router_host, listen_host)}:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "listen_private_key": str(tls_dir / "router.key"),
                    "listen_certificate": str(tls_dir / "router.pem"),
                }
            },
            "auth": {"usrpwd": {"dictionary_file": str(tls_dir / "users.txt")}},
        },
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        },
        **session_limits(scenario, run_id, max_sample_hz),
    }
    written = [out / "ca.pem", out / "ca.key", out / "router.pem", out / "router.key", users]
    path = out / "router.json5"
    path.write_text(json.dumps(router, indent=2) + "\n")
    written.append(path)
    for user, _, _ in roles:
        client = {
            "mode": "client",
            "connect": {"endpoints": [f"tls/{router_host}:{port}"], "timeout_ms": 10000},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {
                "link": {"tls": {"root_ca_certificate": str(tls_dir / "ca.pem")}},
                "auth": {"usrpwd": {"user": user, "password": passwords[user]}},
            },
        }
        path = out / f"{user}.json5"
        path.write_text(json.dumps(client, indent=2) + "\n")
        path.chmod(0o600)
        written.append(path)
    written += signing_keys(out, [user for user, _, _ in roles])
    return written
