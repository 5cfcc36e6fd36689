"""The ``early`` strategy (paper 003) end to end through the real drivers on loopback: the
harbour's LiDAR, GNSS, autopilot, bow camera and thermal camera simulated in this process,
the daemon (``edge run``) in its own (tests/test_fusion_integration.py's ``Boat``), its NMEA
feed scored both ways in time against the simulator's truth.

With every sensor up the ticks run ``early`` (LiDAR depth, thermal and visual in one
composite) and the feed carries the harbour's targets without phantoms; each camera powered
down in turn blanks its channel (``early_no_thermal``, ``early_no_visual``) while the targets
go on, and powered up restores ``early``; the daemon never restarts its pipeline.
"""

from __future__ import annotations

import time
from collections import Counter

import pytest
import yaml

from edge.perception.detection2d import DEFAULT_EARLY_MODEL
from tests.test_fusion_integration import Boat

pytestmark = pytest.mark.integration


@pytest.fixture
def boat(tmp_path):
    assert DEFAULT_EARLY_MODEL.exists(), (
        f"{DEFAULT_EARLY_MODEL} is missing: the early strategy's detector ships trained "
        "(edge train-detector --input early)")
    b = Boat(tmp_path, "early")
    # the harness's 2 s backoff cap reads a camera back soon; a camera down for two of this
    # test's phases then restarts more than the default 10 times a minute, which escalates
    # (the default 30 s cap never does)
    cfg = yaml.safe_load(b.config.read_text())
    cfg["supervisor"]["max_restarts"] = 40
    b.config.write_text(yaml.safe_dump(cfg))
    b.start()
    yield b
    b.close()


def _targets(st: dict) -> bool:
    return bool(st.get("targets"))


def _assert_feed(boat: Boat, t0: int, t1: int) -> None:
    """The feed of ``t0``..``t1`` (host ns) scored both ways: most target-seconds within
    100 m found, every target within 80 m found (the XT32's range at 10 % reflectivity: a
    buoy further out may have too few returns for a cluster), no phantom tracks."""
    # 5 m, as test_fusion_integration: hulls to 140 m, a camera-placed one's error grows
    s = boat.score(t0, t1, match_m=5.0)
    # target-seconds with a report: an early tick costs 0.3 s on a free 2-core box and near
    # a second on a loaded one, so a second may pass without one (0.70 for every target
    # alike on one core); who is missed is the per-target check below
    assert s.recall >= 0.6, s.table()
    assert s.phantom_tracks <= 1, (s.table(), s.phantoms)
    near = boat.score(t0, t1, match_m=5.0, recall_range_m=80.0)
    seen = {tid: v["recall"] for tid, v in near.per_target.items() if v["samples"]}
    assert seen, near.table()
    # (the sailing boat passes in front of the ship from ~20 s on: a box over both must
    # not merge them into one detection between the two)
    assert min(seen.values()) > 0.0, near.table()


def test_early_reaches_the_plotter_with_each_camera_lost_in_turn(boat):
    boat.run_until(lambda st: _targets(st) and Boat.level(st) == "early", timeout=60)
    t0 = time.time_ns()
    boat.run_until(lambda st: True, timeout=30, at_least=10.0)
    t1 = time.time_ns()
    _assert_feed(boat, t0, t1)
    ran = Counter(lv for t, lv in boat.levels if t >= t0)
    assert ran.most_common(1)[0][0] == "early", ran

    for camera, level in (("thermal_bow", "early_no_thermal"), ("camera_bow", "early_no_visual")):
        dev = boat.sim.device(camera)
        boat.on_sim(dev.close)  # the camera's HTTP server gone: its stream ends
        boat.run_until(lambda st, level=level: Boat.level(st) == level, timeout=15)
        t0 = time.time_ns()
        # 8 s: an early tick costs ~0.3 s on a loaded 2-core box, so a window's first and
        # last second may find no report of their own inside it
        boat.run_until(lambda st: True, timeout=25, at_least=8.0)
        t1 = time.time_ns()
        _assert_feed(boat, t0, t1)  # the LiDAR and the other camera go on
        ran = Counter(lv for t, lv in boat.levels if t0 <= t <= t1)
        assert ran.most_common(1)[0][0] == level, (camera, ran)
        boat.on_sim(dev.serve)  # back on the same address
        boat.run_until(lambda st: Boat.level(st) == "early", timeout=25)
    boat.assert_no_restart()
    # the cameras' sensor noise: no stream was ever judged frozen (a still harbour rendered
    # without it repeats bit for bit)
    assert boat.status()["pipeline"]["strategy"]["freezes"] == {}
