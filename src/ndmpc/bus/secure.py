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
(``ndmpc/<run>/vehicle/<i>/state``), subscribe to its own tick and the stop message, declare
its own liveliness token and watch the supervisor's; the leader likewise with id 0; the
supervisor may do anything under ``ndmpc/<run>/``. A process without the right password
cannot connect; a vehicle cannot publish as another, nor send ticks or stop the flight. The
supervisor's own checks (run id, sender id against the key) stay in force behind this.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import secrets
from pathlib import Path

from ndmpc.bus import keys
from ndmpc.bus.auth import Keys, write_key_file
from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.errors import UserError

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
    return [
        {
            "id": f"{user}-in",
            "flows": ["ingress"],
            "permission": "allow",
            "messages": ["put"],
            "key_exprs": [own_state],
        },
        {
            "id": f"{user}-subscribe",
            "flows": ["ingress"],
            "permission": "allow",
            "messages": ["declare_subscriber"],
            "key_exprs": [keys.tick(run, vid), keys.stop(run, vid), every_state],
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
            "key_exprs": [keys.tick(run, vid), keys.stop(run, vid), every_state],
        },
        # the others' subscriptions to its states must reach the process, or its publisher
        # never sends (zenoh filters at the writer); a rule matches only key expressions it
        # includes, so the rule names the wildcard
        {
            "id": f"{user}-out-interest",
            "flows": ["egress"],
            "permission": "allow",
            "messages": ["declare_subscriber"],
            "key_exprs": [every_state],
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
) -> list[Path]:
    """Write the files of the module docstring into ``out``; returns the paths written.

    Parameters
    ----------
    router_host : the name or address the clients connect to (it must be in the certificate).
    hosts : every name and address of the router host for its certificate (default: the
        router host, ``localhost`` and ``127.0.0.1``).
    install_dir : where the folder will be on the hosts (the configs name their files by
        absolute path); default: ``out`` here.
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
