"""A LiDAR that stops is reported missing after its first missed frame, not after a second."""

from __future__ import annotations

import tests.fake_plugin as fake
from edge.config import validate_config
from edge.daemon import Daemon
from edge.plugins import build_registry
from edge.status import SensorHealth, SensorState


def test_health_uses_each_sensors_own_timeout():
    h = SensorHealth(["lidar", "gnss"], timeout_s=1.0, started_mono=0.0)
    seen = {"lidar": 10.0, "gnss": 10.0}
    limits = {"lidar": 0.15}
    assert h.update(seen, 10.12, limits)["lidar"] is SensorState.OK
    states = h.update(seen, 10.16, limits)
    assert states["lidar"] is SensorState.MISSING  # 1.6 frame periods of silence
    assert states["gnss"] is SensorState.OK  # no period: the configured second applies
    assert h.update(seen, 11.1, limits)["gnss"] is SensorState.MISSING


def test_daemon_derives_the_timeout_from_the_frame_period():
    registry = build_registry(extra_plugins=[fake], load_entry_points=False,
                              builtins=("plugins.lidar_strategy",))
    cfg = validate_config({"sensors": {"a": {"driver": "fake_lidar"},
                                       "b": {"driver": "fake_lidar"}}}, registry)
    daemon = Daemon(cfg, registry)
    daemon.build()
    daemon.drivers["a"].expected_period_s = 0.1  # type: ignore[attr-defined]
    timeouts = daemon._timeouts()
    assert abs(timeouts["a"] - 0.15) < 1e-9
    assert timeouts["b"] == cfg.raw.status.sensor_timeout_s
