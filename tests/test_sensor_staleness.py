"""A LiDAR that stops is reported missing after its first missed frame, not after a second."""

from __future__ import annotations

import logging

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
                              builtins=("plugins.strategies.lidar",))
    cfg = validate_config({"sensors": {"a": {"driver": "fake_lidar"},
                                       "b": {"driver": "fake_lidar"}}}, registry)
    daemon = Daemon(cfg, registry)
    daemon.build()
    daemon.drivers["a"].expected_period_s = 0.1  # type: ignore[attr-defined]
    timeouts = daemon._timeouts()
    assert abs(timeouts["a"] - 0.15) < 1e-9
    assert timeouts["b"] == cfg.raw.status.sensor_timeout_s


def test_a_flapping_sensor_warns_once_a_minute_and_counts_its_dropouts(caplog):
    """A LiDAR that misses a frame every few hundred ms (a loaded sender) is one warning per
    minute, not one per dropout; the dropouts are counted for the status."""
    from edge.status import SensorHealth

    health = SensorHealth(["lidar"], timeout_s=0.15, started_mono=0.0)
    caplog.set_level(logging.INFO, logger="edge.status")
    for k in range(1250):  # a frame every 0.1 s for 125 s, and every 0.5 s one is late
        t = k / 10
        health.update({"lidar": t}, t + 0.05)
        health.update({"lidar": t}, t + 0.3 if k % 5 == 0 else t + 0.06)
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert health.dropouts["lidar"] == 250
    assert len(warnings) == 3  # at 0, 60 and 120 s
    assert "more dropouts" in warnings[1].getMessage()
