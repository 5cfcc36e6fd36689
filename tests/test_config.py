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
                          builtins=("plugins.strategies.lidar",))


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


# -- rules across blocks (edge.config_rules): real drivers and sinks, judged by their roles --

@pytest.fixture(scope="module")
def builtin():
    return build_registry(load_entry_points=False)


def boat() -> dict:
    """A boat that can work: a LiDAR master, a GNSS, a camera, a plotter, distinct ports."""
    return {
        "sensors": {
            "lidar_bow": {"driver": "hesai_xt32", "listen": "127.0.0.1:2368",
                          "gps_listen": "127.0.0.1:10112"},
            "gnss": {"driver": "nmea_gnss", "listen": "127.0.0.1:10111"},
            "camera_bow": {"driver": "camera", "url": "http://127.0.0.1:18080/stream"},
        },
        "fusion": {"strategy": "lidar", "master": "lidar_bow"},
        "outputs": [{"sink": "nmea_udp", "target": "127.0.0.1:10110"}],
    }


def warnings_of(data, registry) -> dict:
    return {w.path: w for w in validate_config(data, registry).warnings}


def test_a_boat_that_can_work_validates_without_warnings(builtin):
    cfg = validate_config(boat(), builtin)
    assert cfg.master == "lidar_bow"
    assert cfg.warnings == ()
    full = build_registry(load_entry_points=False)
    for path in (REPO / "systemd" / "config.example.yaml",
                 REPO / "simulators" / "scenarios" / "harbour.edge.yaml"):
        assert load_config(path, full).warnings == (), path


def test_a_disabled_master_is_refused(builtin):
    data = boat()
    data["sensors"]["lidar_bow"]["enabled"] = False
    p = problems(data, builtin)["fusion.master"]
    assert p.value == "lidar_bow"
    assert "enabled" in p.expected


@pytest.mark.parametrize(("master", "role"), [("gnss", "'gnss'"), ("camera_bow", "'camera'")])
def test_a_master_that_is_not_a_lidar_is_refused(builtin, master, role):
    data = boat()
    data["fusion"]["master"] = master
    p = problems(data, builtin)["fusion.master"]
    assert p.value == master
    assert "LiDAR" in p.expected
    assert role in p.expected
    assert "lidar_bow" in p.expected  # the LiDAR it could have named


def test_outputs_without_any_lidar_are_refused(builtin):
    data = boat()
    del data["sensors"]["lidar_bow"]
    del data["fusion"]["master"]
    p = problems(data, builtin)["fusion.master"]
    assert p.value is None
    assert "no enabled sensor is a LiDAR" in p.expected


def test_no_lidar_and_no_outputs_only_warns(builtin):
    """Recording a GNSS alone works; it makes no target reports, and says so."""
    data = {"sensors": {"gnss": {"driver": "nmea_gnss", "listen": "127.0.0.1:10111"}}}
    w = warnings_of(data, builtin)["fusion.master"]
    assert "no enabled sensor is a LiDAR" in w.expected


@pytest.mark.parametrize("gnss", ["absent", "disabled"])
def test_a_sink_needing_positions_without_a_position_source_is_refused(builtin, gnss):
    data = boat()
    if gnss == "absent":
        del data["sensors"]["gnss"]
    else:
        data["sensors"]["gnss"]["enabled"] = False
    p = problems(data, builtin)["outputs.0.sink"]
    assert p.value == "nmea_udp"
    assert "position source" in p.expected
    assert ("disabled: gnss" in p.expected) == (gnss == "disabled")


def test_no_position_source_without_such_a_sink_warns(builtin):
    """What `edge replay CAPTURE --driver hesai_xt32` validates: one LiDAR, no outputs."""
    cfg = validate_config({"sensors": {"hesai_xt32": {"driver": "hesai_xt32"}}}, builtin)
    assert cfg.master == "hesai_xt32"
    assert [w.path for w in cfg.warnings] == ["sensors"]
    assert "position source" in cfg.warnings[0].expected


def test_sensors_sharing_a_udp_port_warn(builtin):
    data = boat()
    data["sensors"]["stern"] = {"driver": "hesai_xt32", "listen": "127.0.0.1:2368",
                                "gps_listen": None}
    data["sensors"]["mast"] = {"driver": "hesai_xt32", "listen": "127.0.0.1:2370",
                               "gps_listen": "127.0.0.1:2370"}  # points port = GPS port
    data["sensors"]["aft"] = {"driver": "hesai_xt32", "listen": "0.0.0.0:10111",
                              "gps_listen": None}  # the wildcard takes in the GNSS's port
    found = warnings_of(data, builtin)
    assert set(found) == {"sensors.stern.listen", "sensors.mast.gps_listen",
                          "sensors.aft.listen"}
    assert found["sensors.stern.listen"].value == "127.0.0.1:2368"
    assert "sensors.lidar_bow.listen" in found["sensors.stern.listen"].expected
    assert "sensors.mast.listen" in found["sensors.mast.gps_listen"].expected
    assert "sensors.gnss.listen" in found["sensors.aft.listen"].expected


def test_an_output_sent_to_a_port_a_sensor_listens_on_warns(builtin):
    data = boat()
    data["sensors"]["lidar_bow"]["gps_listen"] = "0.0.0.0:10110"  # the XT32's default
    found = warnings_of(data, builtin)
    w = found["outputs.0.target"]
    assert w.value == "127.0.0.1:10110"
    assert "sensors.lidar_bow.gps_listen" in w.expected
    data["outputs"][0]["target"] = "localhost:10111"  # our own NMEA into the GNSS input
    assert "sensors.gnss.listen" in warnings_of(data, builtin)["outputs.0.target"].expected
    data["outputs"][0]["target"] = "127.0.0.1:10113"
    assert warnings_of(data, builtin) == {}


def test_check_config_cli_prints_warnings_and_refuses_a_gnss_master(tmp_path, capsys):
    from edge.cli import main

    data = boat()
    data["sensors"]["lidar_bow"]["gps_listen"] = "0.0.0.0:10110"
    f = tmp_path / "boat.yaml"
    f.write_text(yaml.safe_dump(data))
    assert main(["check-config", str(f)]) == 0
    out, err = capsys.readouterr()
    assert f"{f}: OK" in out
    assert f"{f}: warning: outputs.0.target: got '127.0.0.1:10110'" in err
    data["fusion"]["master"] = "gnss"
    f.write_text(yaml.safe_dump(data))
    assert main(["check-config", str(f)]) == 2
    assert "fusion.master: got 'gnss'" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["run", "record"])
def test_the_daemon_logs_the_warnings_once_at_start(tmp_path, monkeypatch, caplog, command):
    import edge.cli
    import edge.daemon

    data = boat()
    data["sensors"]["lidar_bow"]["gps_listen"] = "0.0.0.0:10110"
    f = tmp_path / "boat.yaml"
    f.write_text(yaml.safe_dump(data))
    started = []  # the daemon itself is not the subject: stop right where it would start
    monkeypatch.setattr(edge.daemon, "run_daemon", lambda cfg, reg: started.append(cfg) or 0)
    monkeypatch.setattr(edge.cli, "_daemon_main", lambda d, s=None: started.append(d) or 0)
    argv = ["run", "-c", str(f)] if command == "run" else [
        "record", "-c", str(f), "-o", str(tmp_path / "rec")]
    caplog.set_level("WARNING", logger="edge.config")
    assert edge.cli.main(argv) == 0
    assert len(started) == 1
    logged = [r.getMessage() for r in caplog.records if r.name == "edge.config"]
    assert len(logged) == 1
    assert "outputs.0.target" in logged[0]
    assert "sensors.lidar_bow.gps_listen" in logged[0]
