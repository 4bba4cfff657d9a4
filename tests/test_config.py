"""Config refusals: each names the key and the problem."""

from __future__ import annotations

import copy
import random

import pytest

from ndmpc.cli import main
from ndmpc.config import ConfigError, load_scenario, parse_scenario

from .helpers import CONFIGS, scenario_dict


def refuse(data: dict, *fragments: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_scenario(data)
    for frag in fragments:
        assert frag in str(err.value), str(err.value)


def base() -> dict:
    return copy.deepcopy(scenario_dict("paper"))


def test_repository_configs_are_valid() -> None:
    for path in CONFIGS.glob("*.yaml"):
        load_scenario(path)


def test_typo_key() -> None:
    d = base()
    d["weights"]["nuu"] = d["weights"].pop("nu")
    refuse(d, "weights.nuu", "unknown key", "weights.nu", "Field required")


def test_missing_key() -> None:
    d = base()
    del d["sample_time_s"]
    refuse(d, "sample_time_s", "Field required")


def test_wrong_type() -> None:
    d = base()
    d["horizon"] = "three"
    refuse(d, "horizon", "integer")
    d = base()
    d["limits"]["v_max"] = [1, 2, 3]
    refuse(d, "limits.v_max", "4")


def test_leader_cycle() -> None:
    d = base()
    d["vehicles"][0]["leader"] = 5  # 1 -> 5 -> 4 -> 3 -> 2 -> 1
    refuse(d, "leader cycle", "tree rooted at V0")


def test_missing_leader() -> None:
    d = base()
    d["vehicles"][2]["leader"] = 9
    refuse(d, "vehicle 3 follows 9, which does not exist")


def test_duplicate_id() -> None:
    d = base()
    d["vehicles"][3]["id"] = 2
    refuse(d, "duplicate id 2")


def test_starts_inside_collision_radius() -> None:
    d = base()
    d["vehicles"][1]["start"] = [-3.0, 9.0, 4.0, 0.0]  # 7 m from vehicle 1
    refuse(d, "start of 1 and 2", "inside the collision radius 7.821 m")


def test_not_a_mapping_and_bad_yaml(tmp_path) -> None:
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        parse_scenario([1, 2])
    bad = tmp_path / "bad.yaml"
    bad.write_text("steps: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_scenario(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(tmp_path / "missing.yaml")


def test_cli_reports_config_error_without_traceback(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nsteps: 3\n")
    assert main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "sample_time_s: Field required" in err and "Traceback" not in err


def test_fuzzed_configs_never_raise_anything_but_config_errors() -> None:
    rng = random.Random(11)
    base = scenario_dict("paper")
    values = [None, -1, 0, 1e9, "x", [], {}, [1, 2], True, float("nan"), {"a": 1}, [0, 0, 0, 0]]
    refused = 0
    for _ in range(400):
        data = copy.deepcopy(base)
        for _ in range(rng.randrange(1, 4)):
            node, path = data, []
            while isinstance(node, dict | list) and node and rng.random() < 0.7:
                key = rng.choice(list(node)) if isinstance(node, dict) else rng.randrange(len(node))
                if not isinstance(node[key], dict | list):
                    break
                path.append(key)
                node = node[key]
            if isinstance(node, dict) and node:
                key = rng.choice(list(node))
                if rng.random() < 0.3:
                    del node[key]
                else:
                    node[key] = rng.choice(values)
            elif isinstance(node, list) and node:
                node[rng.randrange(len(node))] = rng.choice(values)
        try:
            parse_scenario(data)
        except ConfigError as err:
            refused += 1
            assert str(err).strip() and "Traceback" not in str(err)  # noqa: PT017 (a fuzz loop: most inputs are refused)
    assert refused > 300


def write(tmp_path, text: str | bytes, name: str = "c.yaml"):
    path = tmp_path / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def test_configs_that_used_to_crash_or_mislead_are_refused_by_name(tmp_path) -> None:
    """Each passed ``ndmpc check`` once and then crashed or misled (integrity issue, item 7)."""
    text = (CONFIGS / "pair.yaml").read_text()
    cases = [
        (bytes(range(256)) * 4, "not a text file"),
        (text + "steps: 90\n", "the key 'steps' is given twice"),
        (text.replace("steps: 80", "steps: true"), "steps: Input should be a valid integer"),
        (text.replace("a_max: [0.25, 0.25, 0.25, 0.005]", "a_max: [.nan, 0.25, 0.25, 0.005]"), "finite number"),
        (text.replace("rho: [10, 10, 10, 200]", "rho: [.inf, 10, 10, 200]"), "finite number"),
        (
            text.replace("start: [-2.0, 1.0, 9.0, 0.0]", "start: [1.0e+308, 1.0, 9.0, 0.0]"),
            "less than or equal to 1000000",
        ),
        (text.replace("{id: 2, leader: 1", "{id: 100000000000000000000, leader: 1"), "id: Input should be less than"),
        (text.replace("horizon: 3", "horizon: 50"), "horizon: at most 20: the generated solver grows"),
    ]
    for n, (content, fragment) in enumerate(cases):
        path = write(tmp_path, content, f"bad{n}.yaml")
        with pytest.raises(ConfigError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
            load_scenario(path)
        assert main(["check", str(path)]) == 2


def test_metrics_are_strict_json(tmp_path) -> None:
    import json

    from ndmpc.output.metrics import strict_json, write_metrics

    write_metrics({"a": float("nan"), "b": [float("inf"), 1.0], "c": {"d": -float("inf")}}, tmp_path / "m.json")
    assert json.loads((tmp_path / "m.json").read_text()) == {"a": None, "b": [None, 1.0], "c": {"d": None}}
    assert strict_json({"x": 2}) == {"x": 2}


def test_pace_must_be_a_finite_number_at_least_zero(capsys) -> None:
    with pytest.raises(SystemExit) as err:
        main(["fly", "pair", "--out", "/tmp/never", "--pace-ms", "-5"])
    assert err.value.code == 2 and "finite number >= 0" in capsys.readouterr().err


def test_derived_figures_are_computed_once_and_never_carried_to_a_changed_copy() -> None:
    """A scenario's derived figures (listen radius, collision reach, top speed, worst delay) are
    cached on the frozen instance; a copy that changes what they derive from (``model_copy``
    with ``update``, as the suite's perturbations and the CLI's overrides make) computes its own,
    equal to a freshly parsed scenario's."""
    data = base()
    sc = parse_scenario(data)
    figures = ("speed_xy", "worst_delay", "collision_radius_m", "collision_reach_m", "listen_radius_m", "v_bar")
    before = {name: getattr(sc, name) for name in figures}
    assert all(name in sc.__dict__ for name in figures)  # cached
    faster = sc.model_copy(update={"limits": sc.limits.model_copy(update={"v_max": [4.0, 4.0, 1.0, 1.0]})})
    later = sc.model_copy(update={"network": sc.network.model_copy(update={"tau": 3})})
    for copy_, changed in ((faster, {"limits": {"v_max": [4.0, 4.0, 1.0, 1.0]}}), (later, {"network": {"tau": 3}})):
        fresh = parse_scenario({**data, **{key: {**data.get(key, {}), **v} for key, v in changed.items()}})
        for name in figures:
            assert getattr(copy_, name) == getattr(fresh, name), name
    assert faster.speed_xy > sc.speed_xy and later.worst_delay == 3 > sc.worst_delay
    assert {name: getattr(sc, name) for name in figures} == before
