"""Configuration validation: every problem named by key path, value and expectation."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import tests.fake_plugin as fake
from edge.config import load_config, validate_config
from edge.errors import ConfigError
from edge.plugins import build_registry

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def registry():
    return build_registry(extra_plugins=[fake], load_entry_points=False,
                          builtins=("plugins.lidar_strategy",))


def good() -> dict:
    return {
        "sensors": {"lidar_bow": {"driver": "fake_lidar", "rate_hz": 5, "mount": {"x": 2.1}}},
        "fusion": {"strategy": "lidar"},
        "outputs": [{"sink": "list_sink", "label": "a"}],
    }


def problems(data, registry):
    with pytest.raises(ConfigError) as info:
        validate_config(data, registry)
    return {p.path: p for p in info.value.problems}


def test_valid_config_builds_specs(registry):
    cfg = validate_config(good(), registry)
    assert cfg.master == "lidar_bow"
    spec = cfg.sensors["lidar_bow"]
    assert spec.options.rate_hz == 5.0
    assert spec.mount.x == 2.1
    assert cfg.outputs[0].options.label == "a"
    assert cfg.strategy.mounts["lidar_bow"].x == 2.1


def test_bad_driver_option_names_key_value_and_expectation(registry):
    data = good()
    data["sensors"]["lidar_bow"]["rate_hz"] = "fast"
    p = problems(data, registry)["sensors.lidar_bow.rate_hz"]
    assert p.value == "fast"
    assert "number" in p.expected


def test_unknown_keys_are_errors_everywhere(registry):
    data = good()
    data["sensors"]["lidar_bow"]["lisen"] = "0.0.0.0:2368"
    data["perception"] = {"lidar": {"voxel": 0.2}}
    data["colour"] = "red"
    found = problems(data, registry)
    assert {"sensors.lidar_bow.lisen", "perception.lidar.voxel", "colour"} <= set(found)


def test_first_pass_errors_are_all_reported(registry):
    data = good()
    data["perception"] = {"lidar": {"voxel": 0.2, "max_range_m": -1}}
    data["colour"] = "red"
    found = problems(data, registry)
    assert {"perception.lidar.voxel", "perception.lidar.max_range_m", "colour"} <= set(found)


def test_unknown_driver_lists_known_ones(registry):
    data = good()
    data["sensors"]["lidar_bow"]["driver"] = "velodyne_vlp16"
    p = problems(data, registry)["sensors.lidar_bow.driver"]
    assert p.value == "velodyne_vlp16"
    assert "fake_lidar" in p.expected


def test_unknown_strategy_and_sink(registry):
    data = good()
    data["fusion"]["strategy"] = "magic"
    data["outputs"][0]["sink"] = "fax"
    found = problems(data, registry)
    assert "lidar" in found["fusion.strategy"].expected
    assert "list_sink" in found["outputs.0.sink"].expected


def test_master_must_be_a_sensor(registry):
    data = good()
    data["fusion"]["master"] = "radar"
    assert "lidar_bow" in problems(data, registry)["fusion.master"].expected


def test_mount_angles_are_checked(registry):
    data = good()
    data["sensors"]["lidar_bow"]["mount"] = {"pitch": 120}
    assert "sensors.lidar_bow.mount.pitch" in problems(data, registry)


def test_yaml_syntax_error_is_a_config_error(tmp_path, registry):
    f = tmp_path / "bad.yaml"
    f.write_text("sensors: {lidar: [\n")
    with pytest.raises(ConfigError) as info:
        load_config(f, registry)
    assert info.value.problems[0].path == "<yaml>"


def test_missing_file(tmp_path, registry):
    with pytest.raises(ConfigError):
        load_config(tmp_path / "nope.yaml", registry)


def test_check_config_cli_exit_codes(tmp_path):
    demo = REPO / "simulators" / "scenarios" / "harbour.edge.yaml"
    ok = subprocess.run([sys.executable, "-m", "edge.cli", "check-config", str(demo)],
                        cwd=REPO, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    bad = yaml.safe_load(demo.read_text())
    bad["sensors"]["lidar_bow"]["listen"] = "nowhere"
    bad["sensors"]["gnss"]["driver"] = "garmin_magic"
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(bad))
    res = subprocess.run([sys.executable, "-m", "edge.cli", "check-config", str(f)],
                         cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 2
    assert "sensors.lidar_bow.listen" in res.stderr
    assert "'nowhere'" in res.stderr
    assert "sensors.gnss.driver" in res.stderr
    assert "hesai_xt32" in res.stderr  # the known drivers are listed


def test_shipped_configurations_validate(registry):
    full = build_registry(load_entry_points=False)
    for path in (REPO / "systemd" / "config.example.yaml",
                 REPO / "simulators" / "scenarios" / "harbour.edge.yaml"):
        assert load_config(path, full).master == "lidar_bow"
