"""Separate hosts: each process in its own network namespace with its own address, reaching
the others only through the router across veth links. Needs root (skipped without it), and
iproute2's ``ip`` and iputils' ``ping`` (a failure, not a skip, when they are missing)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from ndmpc.config import load_scenario
from ndmpc.flight.local import simulate
from ndmpc.output.record import FlightRecord

from ..helpers import CONFIGS, ROOT, assert_same_flight, make_scenario, require_program
from .procs import TEST_KEY_FILE, pair_config, processes, rrd_verify, wait_for_line

pytestmark = [
    pytest.mark.netns,
    pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root"),
]


@pytest.fixture(autouse=True)
def _programs() -> None:
    require_program("ip")
    require_program("ping")


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, timeout=30)


@contextmanager
def star_network(tag: str, hosts: list[str]) -> Iterator[dict[str, tuple[str, str]]]:
    """A router namespace joined by one veth link to each host namespace.

    Yields ``{host: (namespace, router address as seen from that host)}``; the router's
    namespace is ``hosts``' key ``"router"``. Link i uses 10.199.i.0/24 (a test-only range,
    in namespaces this test makes and deletes).
    """
    router_ns = f"{tag}-router"
    made = [router_ns]
    out: dict[str, tuple[str, str]] = {"router": (router_ns, "")}
    try:
        sh("ip", "netns", "add", router_ns)
        sh("ip", "-n", router_ns, "link", "set", "lo", "up")
        for i, host in enumerate(hosts, start=1):
            ns = f"{tag}-{host}"
            sh("ip", "netns", "add", ns)
            made.append(ns)
            a, b = f"{tag[-6:]}r{i}", f"{tag[-6:]}h{i}"
            sh("ip", "link", "add", a, "type", "veth", "peer", "name", b)
            sh("ip", "link", "set", a, "netns", router_ns)
            sh("ip", "link", "set", b, "netns", ns)
            sh("ip", "-n", router_ns, "addr", "add", f"10.199.{i}.1/24", "dev", a)
            sh("ip", "-n", ns, "addr", "add", f"10.199.{i}.2/24", "dev", b)
            sh("ip", "-n", router_ns, "link", "set", a, "up")
            sh("ip", "-n", ns, "link", "set", b, "up")
            sh("ip", "-n", ns, "link", "set", "lo", "up")
            out[host] = (ns, f"10.199.{i}.1")
        yield out
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def in_ns(net: dict[str, tuple[str, str]], host: str) -> list[str]:
    """The command prefix that runs a process on ``host`` (in its namespace)."""
    return ["ip", "netns", "exec", net[host][0]]


LOSS = 0.03  # of the packets each end of a link sends and receives


def impair(ns: str, dev: str) -> str:
    """Delay and lose packets on ``dev`` in namespace ``ns``: ``tc netem delay 20ms 10ms loss
    3%`` where the kernel has netem; where it has not (CONFIG_NET_SCH_NETEM unset, as on this
    project's CI machines: "Specified qdisc kind is unknown"), a token bucket of 200 kbit/s
    (packets queue behind the flight's bursts) and iptables' ``statistic`` match dropping 3 %
    of what comes in and goes out. Returns which was used."""
    netem = subprocess.run(
        [
            "ip",
            "netns",
            "exec",
            ns,
            "tc",
            "qdisc",
            "add",
            "dev",
            dev,
            "root",
            "netem",
            "delay",
            "20ms",
            "10ms",
            "loss",
            f"{LOSS * 100:g}%",
        ],
        capture_output=True,
        text=True,
    )
    if netem.returncode == 0:
        return "netem"
    assert "unknown" in netem.stderr, netem.stderr
    sh(
        "ip",
        "netns",
        "exec",
        ns,
        "tc",
        "qdisc",
        "add",
        "dev",
        dev,
        "root",
        "tbf",
        "rate",
        "200kbit",
        "burst",
        "3000",
        "latency",
        "500ms",
    )
    for chain, side in (("INPUT", "-i"), ("OUTPUT", "-o")):
        sh(
            "ip",
            "netns",
            "exec",
            ns,
            "iptables",
            "-A",
            chain,
            side,
            dev,
            "-m",
            "statistic",
            "--mode",
            "random",
            "--probability",
            f"{LOSS}",
            "-j",
            "DROP",
        )
    return "tbf+iptables"


def spawn_namespaced_flight(
    procs,
    net: dict[str, tuple[str, str]],
    run: str,
    cfg: str,
    out: Path,
    ids: list[int],
    *supervisor_args: str,
    secure: Path | None = None,
):
    """Router, V0 (host ``leader``), one agent per id (host ``a<id>``) and the supervisor (host
    ``sup``), each in its own namespace, reaching the router across its veth; with ``secure``
    (a folder of ``ndmpc secure-config``'s, for a router listening on every interface) over TLS
    with each process's own credentials and key file. Returns the supervisor's process."""

    def flags(host: str, role: str) -> list[str]:
        own = ["--key-file", str(TEST_KEY_FILE)]
        if secure:
            own = ["--zenoh-config", str(secure / f"{role}.json5"), "--key-file", str(secure / f"{role}.key")]
        proto = "tls" if secure else "tcp"
        return [
            "--mode",
            "client",
            "--connect",
            f"{proto}/{net[host][1]}:7447",
            "--no-multicast-scouting",
            "--run-id",
            run,
            *own,
        ]

    routing = ["--zenoh-config", str(secure / "router.json5")] if secure else ["--listen", "tcp/0.0.0.0:7447"]
    procs.spawn("router", "router", *routing, "--no-multicast-scouting", "--run-id", run, prefix=in_ns(net, "router"))
    procs.spawn("leader", "leader", "--config", cfg, *flags("leader", "leader"), prefix=in_ns(net, "leader"))
    for v in ids:
        argv = ["agent", "--config", cfg, "--id", str(v), *flags(f"a{v}", f"agent{v}")]
        procs.spawn(f"agent{v}", *argv, prefix=in_ns(net, f"a{v}"))
    return procs.spawn(
        "supervisor",
        "supervisor",
        "--config",
        cfg,
        "--out",
        str(out),
        *flags("sup", "supervisor"),
        *supervisor_args,
        prefix=in_ns(net, "sup"),
    )


@pytest.mark.slow
def test_paper_flight_across_namespaces(tmp_path: Path) -> None:
    sc = make_scenario("paper")
    cfg = str(CONFIGS / "paper.yaml")
    tag = f"nd{os.getpid() % 100000}"
    run = f"t-ns-{os.getpid()}"
    hosts = ["leader", *[f"a{v}" for v in sc.ids], "sup"]
    out = tmp_path / "out"
    with star_network(tag, hosts) as net, processes(tmp_path) as procs:
        spawn_namespaced_flight(procs, net, run, cfg, out, sc.ids)
        assert procs.wait("supervisor", 600) == 0, procs.log("supervisor")
        for v in sc.ids:
            assert procs.wait(f"agent{v}", 30) == 0
        # the hosts really are apart: a host has no route to another host's address (ping is
        # there: the fixture requires it, and the probe of the router below answers)
        a2_address = net["a2"][1].rsplit(".", 1)[0] + ".2"
        probe = subprocess.run(
            [*in_ns(net, "a1"), "ping", "-c", "1", "-W", "1", a2_address], capture_output=True, text=True
        )
        assert probe.returncode != 0 and "Network is unreachable" in probe.stderr, probe
        router_probe = subprocess.run(
            [*in_ns(net, "a1"), "ping", "-c", "1", "-W", "2", net["a1"][1]], capture_output=True
        )
        assert router_probe.returncode == 0, router_probe
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(sc))
    check = rrd_verify(out / "flight.rrd")
    assert check.returncode == 0, check.stdout + check.stderr


@pytest.mark.slow
def test_agent_host_cut_off_for_twenty_samples(tmp_path: Path) -> None:
    """Agent 3's host loses its link to the router (the veth is set down) for about 20
    samples: its vehicle flies out its last plan and hovers (deadline misses), V4 sees V3's
    data age and re-parents to V2; when the link is back, agent 3 catches up on the newest
    tick, everyone returns to nominal, and nothing collides or violates a limit."""
    import json
    import time

    import yaml

    data = yaml.safe_load((CONFIGS / "paper.yaml").read_text())
    data["solver"]["deadline_ms"] = 100  # a sample without agent 3 lasts 0.1 s, not Ts
    cfg = tmp_path / "paper_cut.yaml"
    cfg.write_text(yaml.safe_dump(data))
    tag = f"nc{os.getpid() % 100000}"
    run = f"t-nscut-{os.getpid()}"
    hosts = ["leader", *[f"a{v}" for v in (1, 2, 3, 4, 5)], "sup"]
    out = tmp_path / "out"
    with star_network(tag, hosts) as net, processes(tmp_path) as procs:
        sup = spawn_namespaced_flight(procs, net, run, str(cfg), out, [1, 2, 3, 4, 5], "--pace-ms", "50")
        wait_for_line(tmp_path / "supervisor.log", "sample 100/", proc=sup)
        link = f"{tag[-6:]}r{hosts.index('a3') + 1}"  # the router's end of a3's veth
        sh("ip", "-n", net["router"][0], "link", "set", link, "down")
        time.sleep(2.0)  # about 20 samples of 0.1 s
        sh("ip", "-n", net["router"][0], "link", "set", link, "up")
        # finished, but agent 3 was silent longer than SILENCE_S while cut off: lost, exit 7
        assert procs.wait("supervisor", 300) == 7, procs.log("supervisor")[-3000:]
        assert procs.wait("agent3", 30) == 0
        agent3 = json.loads(procs.log("agent3").strip().splitlines()[-1])
    m = json.loads((out / "metrics.json").read_text())
    rec = FlightRecord.load(out / "trajectories.npz")
    misses, lost = rec.deadline_miss[:, 2], rec.lost[:, 2]
    assert not rec.deadline_miss[:, [0, 1, 3, 4]].any() and not rec.lost[:, [0, 1, 3, 4]].any()
    # its deadlines missed for the first 0.5 s of silence (0.1 s each), then lost (its token,
    # whose zenoh lease is 10 s, still up: it is the silence that tells), and back when the link is
    assert misses.sum() >= 2 and lost.sum() >= 5 and int(np.argmax(misses)) < int(np.argmax(lost))
    events = [e for e in m["distributed"]["peer_events"] if e["who"] == "agent 3"]
    assert [e["event"] for e in events] == ["lost", "rejoined"] and "silent" in events[0]["detail"], events
    v4 = m["faults"]["agents"]["4"]
    assert v4["switches"] >= 2 and v4["samples_in_mode"]["reparent"] > 0 and 2 in v4["followed"], v4
    assert rec.mode[-1].tolist() == [0] * 5 and rec.followed[-1, 3] == 3
    assert agent3["skipped_ticks"] + m["distributed"]["late_messages"] >= 1, agent3
    assert agent3["rescue_preloaded"], agent3  # deadline_ms 100: its rescue built before the flight
    assert m["min_separation_m"] >= 0.75 and m["violations"] == {"box": 0, "rate": 0}
    assert m["distributed"]["stop_reason"] == "done"
    assert m["distributed"]["verdict"]["worst"] == "lost", m["distributed"]["verdict"]
    assert m["distributed"]["verdict"]["findings"]["deadline"] == int(misses.sum())


@pytest.mark.slow
def test_real_network_over_lossy_delaying_links_stays_safe_and_converges(tmp_path: Path) -> None:
    """``network: real`` (SPEC 8): no emulation, every agent uses the freshest state that has
    arrived by its tick, over veths that delay and lose packets on both ends of every link
    (:func:`impair`). The record keeps the ages really seen; the flight stays safe (no pair
    within d_safe, no limit violated) and converges."""
    import json

    import yaml

    require_program("tc")
    require_program("iptables")
    data = yaml.safe_load((ROOT / "configs" / "suite" / "tau1.yaml").read_text())
    data["network"] = {"mode": "real", "tau": 1, "jitter": 1}
    data["solver"] = {**data.get("solver", {}), "deadline_ms": 400}
    cfg = tmp_path / "real.yaml"
    cfg.write_text(yaml.safe_dump(data))
    sc = load_scenario(cfg)
    tag = f"nr{os.getpid() % 100000}"
    run = f"t-nsreal-{os.getpid()}"
    hosts = ["leader", *[f"a{v}" for v in sc.ids], "sup"]
    out = tmp_path / "out"
    with star_network(tag, hosts) as net, processes(tmp_path) as procs:
        how = {
            impair(ns, dev)
            for i, host in enumerate(hosts, start=1)
            for ns, dev in ((net["router"][0], f"{tag[-6:]}r{i}"), (net[host][0], f"{tag[-6:]}h{i}"))
        }
        if how != {"netem"}:  # a fallback, reported: this kernel cannot delay packets one by one
            warnings.warn(f"the kernel has no netem: links impaired by {', '.join(sorted(how))} instead", stacklevel=1)
        probe = subprocess.run(
            [*in_ns(net, "a1"), "ping", "-c", "200", "-i", "0.01", "-s", "1000", "-W", "1", net["a1"][1]],
            capture_output=True,
            text=True,
        )
        # the link really loses packets, and really delays them (netem: 20 +- 10 ms at each end;
        # the token bucket: a 1 kB packet takes 41 ms at 200 kbit/s, and they queue)
        assert " 0% packet loss" not in probe.stdout, probe.stdout
        rtt = re.search(r"rtt min/avg/max/mdev = [\d.]+/[\d.]+/([\d.]+)/", probe.stdout)
        assert rtt and float(rtt.group(1)) >= 20.0, probe.stdout
        spawn_namespaced_flight(procs, net, run, str(cfg), out, sc.ids, "--pace-ms", "150", "--no-rerun")
        rc = procs.wait("supervisor", 400)
    m = json.loads((out / "metrics.json").read_text())
    # links this slow may make a state miss its 0.4 s deadline: then exit 6, and the verdict says so
    # links this slow and lossy may make a state miss its 0.4 s deadline (exit 6), or silence a
    # process beyond 0.5 s (lost, exit 7): the exit code is the verdict's, which says which
    verdict = m["distributed"]["verdict"]
    assert rc == verdict["exit_code"] and rc in (0, 6, 7), (rc, verdict, procs.log("supervisor")[-3000:])
    assert verdict["findings"]["deadline"] == m["solver"]["deadline_misses"] and verdict["findings"]["forged"] == 0
    assert m["network"]["mode"] == "real" and m["network"]["sent"] == 0  # nothing emulated
    ages = m["network"]["leader_age"]
    assert ages["max"] >= 1 and sum(ages["samples_by_age"].values()) > 0, ages
    assert m["min_separation_m"] >= sc.safety.d_safe_m and m["violations"] == {"box": 0, "rate": 0}
    # converged: each follower's error at the end of the flight (its last 20 samples; the
    # metrics' max over the last 100 also holds a real network's transients: one CI run saw
    # 1.0000000171 m there, its yaw error 2e-9)
    rec = FlightRecord.load(out / "trajectories.npz")
    err = rec.d[-20:] - rec.d_des[None]
    assert np.hypot.reduce(err[..., :3], axis=-1).max() < 1.0, m["final_error"]
    assert np.abs(err[..., 3]).max() < 0.1, m["final_error"]
    assert m["distributed"]["stop_reason"] == "done"
    d = m["distributed"]  # what the slow links cost a sample (paced at 150 ms: the wait is what is left)
    print(
        f"impaired by {how}; leader ages seen {ages}; sample p50 {d['sample_ms_p50']:.0f} ms, "
        f"max {d['sample_ms_max']:.0f} ms, deadline misses {m['solver']['deadline_misses']}"
    )


FLOODER = """
import json, os, sys, time, zenoh
endpoint, run, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
config = sys.argv[4] if len(sys.argv) > 4 else None
junk = os.urandom(1024)
keys = [f"ndmpc/{run}/supervisor/tick/{v}" for v in (0, 1, 2)]
keys += [f"ndmpc/{run}/vehicle/{v}/state/c0_0" for v in (0, 1, 2)]
counts = {"attempts": 0, "refused": 0, "connected": 0, "sent": 0}
t0 = time.monotonic()
print("flooding", flush=True)
while time.monotonic() - t0 < seconds:
    cfg = zenoh.Config.from_file(config) if config else zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("connect/timeout_ms", "500")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    counts["attempts"] += 1
    try:
        s = zenoh.open(cfg)
    except zenoh.ZError:
        counts["refused"] += 1
        continue
    counts["connected"] += 1
    while time.monotonic() - t0 < seconds:  # in: every key of the flight's, at full speed
        for k in keys:
            s.put(k, junk)
        counts["sent"] += len(keys)
    s.close()
print(json.dumps(counts), flush=True)
"""


def fly_flooded(tmp_path: Path, *, secure: bool, steps: int = 20, pace_ms: int = 1000) -> tuple[int, dict, list]:
    """The pair flight in real time across namespaces, two keyless flooders on hosts of their
    own (``f1``, ``f2``, at the lowest CPU priority: a host elsewhere spends its own CPU) that
    connect to the router as they can and push 1 KiB junk on every tick and state key of the
    flight at full speed, for the whole flight; with ``secure``, over ``secure-config``'s TLS,
    passwords and access rules (one flooder with the public CA and no password, one with a
    guessed password). Returns the supervisor's exit code, the metrics and the flooders' counts."""
    import json

    from ndmpc.bus.secure import write_secure_configs

    cfg = pair_config(tmp_path, steps)
    sc = load_scenario(cfg)
    tag = f"nf{os.getpid() % 100000}"
    run = f"t-nsflood-{os.getpid()}"
    hosts = ["leader", "a1", "a2", "sup", "f1", "f2"]
    out, sec = tmp_path / "out", tmp_path / "secure"
    with star_network(tag, hosts) as net, processes(tmp_path) as procs:
        routers = [net[h][1] for h in hosts]
        if secure:
            write_secure_configs(sc, sec, run_id=run, router_host=routers[0], hosts=routers, listen_host="0.0.0.0")
            guessed = json.loads((sec / "agent1.json5").read_text())
            guessed["transport"]["auth"]["usrpwd"]["password"] = "guess"
            (tmp_path / "guessed.json5").write_text(json.dumps(guessed))
            stranger = {"transport": {"link": {"tls": {"root_ca_certificate": str(sec / "ca.pem")}}}}
            (tmp_path / "stranger.json5").write_text(json.dumps(stranger))
        sup = spawn_namespaced_flight(
            procs, net, run, cfg, out, sc.ids, "--pace-ms", str(pace_ms), secure=sec if secure else None
        )
        wait_for_line(tmp_path / "supervisor.log", "flying", proc=sup)
        proto = "tls" if secure else "tcp"
        flooders = []
        for host, config in (("f1", "stranger.json5"), ("f2", "guessed.json5")):
            argv = [f"{proto}/{net[host][1]}:7447", run, str(steps * pace_ms / 1e3)]
            argv += [str(tmp_path / config)] if secure else []
            flooders.append(
                subprocess.Popen(
                    [*in_ns(net, host), "nice", "-n", "19", sys.executable, "-c", FLOODER, *argv],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )
            )
        rc = procs.wait("supervisor", steps * pace_ms / 1e3 + 120)
        counts = []
        for f in flooders:
            stdout, stderr = f.communicate(timeout=60)
            assert f.returncode == 0, stderr[-2000:]
            counts.append(json.loads(stdout.strip().splitlines()[-1]))
        for name in ("leader", "agent1", "agent2"):
            assert procs.wait(name, 30) == 0, procs.log(name)[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    if rc == 0:  # a clean verdict is the clean flight
        assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(sc))
    return rc, m, counts


@pytest.mark.slow
def test_keyless_flooders_on_other_hosts_cannot_reach_a_secure_flight(tmp_path: Path) -> None:
    """Two keyless flooders on hosts of their own, for the whole of a real-time flight over
    ``secure-config``'s router: neither gets a session (every attempt refused), and the flight is
    the clean one: exit 0, no deadline missed, no agent lost, equal to ``simulate``."""
    rc, m, counts = fly_flooded(tmp_path, secure=True)
    print(f"flooders {counts}; verdict {m['distributed']['verdict']}")
    for c in counts:
        assert c["attempts"] >= 3 and c["refused"] == c["attempts"] and c["connected"] == 0, c
    assert rc == 0, m["distributed"]["verdict"]
    assert m["solver"]["deadline_misses"] == 0 and m["distributed"]["bad_messages"] == 0
    assert not m["distributed"]["peer_events"] or all(e["event"] == "joined" for e in m["distributed"]["peer_events"])


@pytest.mark.slow
def test_keyless_flooders_on_an_open_router_end_the_flight_with_an_exit_that_names_them(tmp_path: Path) -> None:
    """The same flooders against a router without access control (plain TCP, as a network of
    the flight's own would have): they connect and push some 10^5 messages a second, which
    every process refuses before checking a tag, but receiving them costs this 2-core machine
    the flight's deadlines. Whatever it costs, the exit code is the verdict's, and a harmed
    flight's verdict names the flood beside the harm (what was refused meanwhile, and why)."""
    rc, m, counts = fly_flooded(tmp_path, secure=False)
    verdict = m["distributed"]["verdict"]
    print(f"flooders {counts}; verdict {verdict}")
    assert all(c["connected"] == 1 and c["sent"] >= 10_000 for c in counts), counts
    assert rc == verdict["exit_code"] and rc in (0, 6, 7), verdict
    assert verdict["findings"]["forged"] == 0 and verdict["refused"] > 0
    assert set(m["distributed"]["bad_reasons"]) <= {"state: not a member", "tick: not a member"}, m["distributed"]
    if rc != 0:
        assert "messages refused, most as" in verdict["says"] and "not a member" in verdict["says"], verdict
