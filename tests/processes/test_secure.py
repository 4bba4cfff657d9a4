"""Who may speak: a flight over TLS with passwords and access control (``ndmpc secure-config``),
with a stranger who cannot connect and an insider who cannot speak for others."""

from __future__ import annotations

import json
import os
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.messages import SCHEMA, encode_stop
from ndmpc.bus.router import READY
from ndmpc.bus.session import free_tcp_port
from ndmpc.config import load_scenario
from ndmpc.flight.local import simulate
from ndmpc.output.record import FlightRecord

from ..helpers import assert_same_flight
from .procs import pair_config, processes, wait_for_line

pytest.importorskip("cryptography")


def client(config: Path | None, endpoint: str) -> zenoh.Session:
    cfg = zenoh.Config.from_file(str(config)) if config else zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("connect/timeout_ms", "2000")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)


def test_secure_flight_refuses_strangers_and_impostors(tmp_path: Path) -> None:
    from ndmpc.bus.secure import write_secure_configs

    cfg = pair_config(tmp_path, 800)
    run, out, sec = f"t-sec-{os.getpid()}", tmp_path / "out", tmp_path / "secure"
    port = free_tcp_port()
    write_secure_configs(load_scenario(cfg), sec, run_id=run, router_host="127.0.0.1", port=port)
    endpoint = f"tls/127.0.0.1:{port}"
    assert oct((sec / "users.txt").stat().st_mode)[-3:] == "600"
    with processes(tmp_path) as procs:
        procs.spawn("router", "router", "--zenoh-config", str(sec / "router.json5"), "--run-id", run)
        wait_for_line(tmp_path / "router.log", READY)
        roles = {"leader": ["leader"], "agent1": ["agent", "--id", "1"], "agent2": ["agent", "--id", "2"],
                 "supervisor": ["supervisor", "--out", str(out)]}
        for name, argv in roles.items():
            procs.spawn(name, *argv, "--config", cfg, "--zenoh-config", str(sec / f"{name}.json5"), "--run-id", run)
        wait_for_line(tmp_path / "supervisor.log", "sample 50/")
        # a stranger: no password, or a wrong one, cannot even connect
        for bad in (None, sec / "agent1.json5"):
            if bad is not None:
                forged = json.loads(bad.read_text())
                forged["transport"]["auth"]["usrpwd"]["password"] = "guess"
                bad = tmp_path / "forged.json5"
                bad.write_text(json.dumps(forged))
            with pytest.raises(zenoh.ZError):
                client(bad, endpoint)
        # an insider (agent 1's credentials) tries to speak for agent 2 and for the supervisor
        with client(sec / "agent1.json5", endpoint) as insider:
            nan = np.full(12, np.nan).astype("<f8").tobytes()
            forged_state = msgpack.packb({"v": SCHEMA, "t": "state", "run": run, "id": 2, "k": 60,
                                          "q": np.zeros(4).tobytes(), "plan": nan})
            for _ in range(20):
                insider.put(keys.state(run, 2), forged_state)
                insider.put(keys.stop(run), encode_stop(run, "forged"))
                insider.put(keys.tick(run, 2), b"not msgpack")
        assert procs.wait("supervisor", 120) == 0, procs.log("supervisor")[-3000:]
        for name in ("agent1", "agent2", "leader"):
            assert procs.wait(name, 30) == 0
        agent2 = json.loads(procs.log("agent2").strip().splitlines()[-1])
    m = json.loads((out / "metrics.json").read_text())
    assert m["distributed"]["stop_reason"] == "done" and m["distributed"]["bad_messages"] == 0
    # the forged stop never reached agent 2, nor the forged tick: it flew every sample
    assert agent2["bad_messages"] == 0 and agent2["samples"] == 800
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(load_scenario(cfg)))
