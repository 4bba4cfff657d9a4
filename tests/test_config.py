"""Config refusals: each names the key and the problem."""

from __future__ import annotations

import copy

import pytest

from ndmpc.cli import main
from ndmpc.config import ConfigError, load_scenario, parse_scenario

from .conftest import CONFIGS, scenario_dict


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
