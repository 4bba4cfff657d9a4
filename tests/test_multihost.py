"""Separate hosts: each process in its own network namespace with its own address, reaching
the others only through the router across veth links. Needs root and iproute2."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from ndmpc.record import FlightRecord
from ndmpc.simulate import simulate

from .conftest import CONFIGS, make_scenario
from .procs import processes, rrd_verify
from .test_distributed import assert_same_flight

pytestmark = [
    pytest.mark.netns,
    pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and ip netns"),
]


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


@pytest.mark.slow
def test_paper_flight_across_namespaces(tmp_path: Path) -> None:
    sc = make_scenario("paper")
    cfg = str(CONFIGS / "paper.yaml")
    tag = f"nd{os.getpid() % 100000}"
    run = f"t-ns-{os.getpid()}"
    hosts = ["leader", *[f"a{v}" for v in sc.ids], "sup"]
    out = tmp_path / "out"
    with star_network(tag, hosts) as net, processes(tmp_path) as procs:
        def flags(host: str) -> list[str]:
            return ["--mode", "client", "--connect", f"tcp/{net[host][1]}:7447", "--no-multicast-scouting",
                    "--run-id", run]

        def in_ns(host: str) -> list[str]:
            return ["ip", "netns", "exec", net[host][0]]

        procs.spawn("router", "router", "--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting",
                    prefix=in_ns("router"))
        procs.spawn("leader", "leader", "--config", cfg, *flags("leader"), prefix=in_ns("leader"))
        for v in sc.ids:
            procs.spawn(f"agent{v}", "agent", "--config", cfg, "--id", str(v), *flags(f"a{v}"), prefix=in_ns(f"a{v}"))
        procs.spawn("supervisor", "supervisor", "--config", cfg, "--out", str(out), *flags("sup"),
                    prefix=in_ns("sup"))
        assert procs.wait("supervisor", 600) == 0, procs.log("supervisor")
        for v in sc.ids:
            assert procs.wait(f"agent{v}", 30) == 0
        # the hosts really are apart: a host cannot reach another host's address directly
        a2_address = net["a2"][1].rsplit(".", 1)[0] + ".2"
        probe = subprocess.run([*in_ns("a1"), "ping", "-c", "1", "-W", "1", a2_address], capture_output=True)
        assert probe.returncode != 0
        router_probe = subprocess.run([*in_ns("a1"), "ping", "-c", "1", "-W", "2", net["a1"][1]], capture_output=True)
        assert router_probe.returncode == 0
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(sc))
    check = rrd_verify(out / "flight.rrd")
    assert check.returncode == 0, check.stdout + check.stderr
