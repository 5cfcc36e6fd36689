"""`edge demo` runs the built-in scenario, writes its ground truth, and a recording made
during it replays to targets where the truth says they are."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from edge.geo import range_bearing

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.integration


def _not_json(name: str) -> None:
    raise ValueError(f"{name} is not JSON")


def test_demo_recording_replays_to_the_truth(tmp_path):
    rec, truth, targets = tmp_path / "rec", tmp_path / "truth.jsonl", tmp_path / "t.jsonl"
    demo = subprocess.run([sys.executable, "-m", "edge.cli", "--log-level", "WARNING", "demo",
                           "--seconds", "6", "--quiet", "--record", str(rec),
                           "--truth", str(truth)], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert demo.returncode == 0, demo.stderr[-3000:]
    assert list(rec.glob("*.mcap"))
    replay = subprocess.run([sys.executable, "-m", "edge.cli", "--log-level", "WARNING",
                             "replay", str(rec), "--fast", "--no-outputs", "--targets",
                             str(targets)], cwd=REPO, capture_output=True, text=True,
                            timeout=120)
    assert replay.returncode == 0, replay.stderr[-3000:]

    tracks: dict[str, list[tuple[int, float, float]]] = defaultdict(list)
    for line in truth.read_text().splitlines():
        r = json.loads(line)
        tracks[r["id"]].append((r["t_ns"], r["lat"], r["lon"]))
    truth_at = {k: np.array(v) for k, v in tracks.items()}
    # strict JSON (jq reads it): no NaN for the fix fields a receiver left empty
    reports = [json.loads(line, parse_constant=_not_json) for line in
               targets.read_text().splitlines()]
    placed = [(rep["t_ns"], t) for rep in reports for t in rep["targets"]
              if t["status"] in ("T", "Q")]
    assert len(placed) > 20
    near = 0
    for t_ns, tgt in placed:
        d = min(range_bearing(float(np.interp(t_ns, a[:, 0], a[:, 1])),
                              float(np.interp(t_ns, a[:, 0], a[:, 2])),
                              tgt["lat_deg"], tgt["lon_deg"])[0] for a in truth_at.values())
        near += d < 5.0  # the long quay and ship fragment into several targets (issue 4)
    assert near / len(placed) > 0.6
    buoy = truth_at["buoy_red"]
    t0, t1 = placed[0][0], placed[-1][0]
    assert any(
        range_bearing(float(np.interp(t, buoy[:, 0], buoy[:, 1])),
                      float(np.interp(t, buoy[:, 0], buoy[:, 2])),
                      g["lat_deg"], g["lon_deg"])[0] < 2.0
        for t, g in placed if t0 <= t <= t1)


def test_demo_at_sea_state_4_shows_no_phantom_targets(tmp_path):
    """The short version of bench/bench_sea_clutter.py: the harbour at sea state 4 (2 m waves,
    +-10 deg roll), the demo's own NMEA feed captured and scored in time against its truth."""
    from plugins.tools.feed_score import score_files

    feed, truth = tmp_path / "feed.nmea", tmp_path / "truth.jsonl"
    demo = subprocess.run([sys.executable, "-m", "edge.cli", "--log-level", "ERROR", "demo",
                           "--seconds", "30", "--quiet", "--scenario", "harbour_sea4",
                           "--feed", str(feed), "--truth", str(truth)], cwd=REPO,
                          capture_output=True, text=True, timeout=150)
    assert demo.returncode == 0, demo.stderr[-3000:]
    s = score_files(feed, truth)
    assert s.duration_s > 20, s.table()
    assert s.phantom_tracks <= 1, (s.table(), s.phantoms)
    assert s.recall >= 0.9, s.table()


@pytest.mark.parametrize(("strategy", "cameras"), [("late", {"camera_bow"}),
                                                   ("mid", {"camera_bow", "stereo_bow"}),
                                                   ("early", {"camera_bow", "thermal_bow"})])
def test_demo_strategy_sets_the_fusion_block_and_its_cameras_calibrate_anywhere(
        tmp_path, monkeypatch, strategy, cameras):
    """`--strategy late|mid|early` names the harbour's cameras; their calibration files are
    found with the demo run from any directory (the camera driver reads paths from the cwd)."""
    from edge.config import read_yaml, validate_config
    from edge.equip import equip
    from edge.plugins import build_registry
    from simulators.demo import (
        DEMO_CONFIG,
        ROOT,
        absolute_calibrations,
        unread_cameras,
        with_strategy,
    )

    registry = build_registry(load_entry_points=False)
    data = read_yaml(DEMO_CONFIG)
    absolute_calibrations(data, ROOT)
    data = with_strategy(data, strategy, registry.strategies.names())
    assert data["fusion"]["strategy"] == strategy
    assert data["fusion"]["master"] == "lidar_bow"
    # the stereo pair and the thermal camera are simulated and read only when the strategy
    # names them; the visual bow camera always is
    assert set(unread_cameras(data)) == {"stereo_bow", "thermal_bow"} - cameras
    monkeypatch.chdir(tmp_path)
    spec = equip(validate_config(data, registry), registry)
    assert set(spec.cameras) == cameras
    if "stereo_bow" in cameras:
        assert spec.cameras["stereo_bow"].baseline_m == pytest.approx(0.75)
    if "thermal_bow" in cameras:
        rig = spec.cameras["thermal_bow"]
        assert rig.kind == "thermal"
        assert rig.model.size == (640, 512)


def test_demo_refuses_an_unknown_strategy_naming_the_known_ones(tmp_path):
    res = subprocess.run([sys.executable, "-m", "edge.cli", "demo", "--strategy", "sideways",
                          "--seconds", "1", "--quiet"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "--strategy" in res.stderr
    assert "'sideways'" in res.stderr
    for known in ("lidar", "late", "mid", "early"):
        assert known in res.stderr


def test_demo_late_from_elsewhere_shows_the_level_and_feeds_targets(tmp_path):
    """`edge demo --strategy late` run outside the repository: the live table names the level
    of the latest report, and the plotter feed carries targets."""
    import yaml

    from edge.config import read_yaml
    from simulators.demo import DEMO_CONFIG, ROOT, absolute_calibrations

    feed = tmp_path / "feed.nmea"
    # the built-in configuration, with a budget a loaded 2-core box cannot step down from:
    # the level here is the sensors' doing (the budget's is tests/test_scheduler.py's)
    cfg = read_yaml(DEMO_CONFIG)
    absolute_calibrations(cfg, ROOT)
    cfg["fusion"]["budget_ms"] = 5000.0
    (tmp_path / "edge.yaml").write_text(yaml.safe_dump(cfg))
    demo = subprocess.run([sys.executable, "-m", "edge.cli", "--log-level", "ERROR", "demo",
                           "--strategy", "late", "--seconds", "6", "--feed", str(feed),
                           "--config", "edge.yaml"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=90)
    assert demo.returncode == 0, demo.stderr[-3000:]
    levels = [line.rsplit("level ", 1)[1] for line in demo.stdout.splitlines()
              if line.startswith("own ship") and "level " in line]
    assert levels, demo.stdout[-2000:]
    assert set(levels) <= {"late", "lidar", "camera"}, levels
    assert "late" in levels, levels  # the bow camera streams: its boxes fuse
    assert any(",T," in line and "TLL" in line for line in feed.read_text().splitlines())


def test_demo_night_writes_every_camera_at_night_with_lights_and_warm_hulls(tmp_path):
    """`--night`: the written scenario sets every camera simulator's night (the harness's:
    no sun, deck lights); the bow camera then sees dark water with the targets' navigation
    lights, the thermal camera the hulls above the sea as by day."""
    import cv2

    from edge.config import read_yaml
    from edge.plugins import build_registry
    from simulators.clock import SimClock
    from simulators.demo import DEMO_SCENARIO, NIGHT, scenario_for
    from simulators.runner import device_specs, parse_scenario
    from simulators.world import World

    assert scenario_for(DEMO_SCENARIO, tmp_path) == DEMO_SCENARIO  # nothing to rewrite
    written = scenario_for(DEMO_SCENARIO, tmp_path, ["stereo_bow"], night=True)
    assert written.parent == tmp_path
    scen = read_yaml(written)
    assert [d["name"] for d in scen["devices"]] == [
        d["name"] for d in read_yaml(DEMO_SCENARIO)["devices"] if d["name"] != "stereo_bow"]
    cams = [d for d in scen["devices"] if d["sim"] == "camera"]
    assert {d["name"] for d in cams} == {"camera_bow", "thermal_bow"}
    assert all(d.items() >= NIGHT.items() for d in cams)

    registry = build_registry(load_entry_points=False)
    views = {}
    for night in (False, True):
        sc = parse_scenario(read_yaml(scenario_for(DEMO_SCENARIO, tmp_path, night=night)))
        clock = SimClock(1_750_000_000 * 1_000_000_000)
        world = World(sc, clock.start_ns)
        views[night] = {s.name: registry.simulators.get(s.sim).factory(s, world, clock)
                        .render(clock.start_ns)[0]
                        for s in device_specs(sc, registry.simulators)
                        if s.name in ("camera_bow", "thermal_bow")}
    day, dark = views[False]["camera_bow"], views[True]["camera_bow"]
    assert dark.image.mean() < 0.25 * day.image.mean()
    lights = dark.image.max(axis=2) > 200  # the ship's and the sailing boat's lights
    n, _ = cv2.connectedComponents(lights.astype(np.uint8))
    assert n - 1 >= 2
    th = views[True]["thermal_bow"]
    low = slice(th.mask.shape[0] // 2, None)  # the sea below the horizon
    water = np.median(th.kelvin[low][th.mask[low] < 0])
    hulls = [np.median(th.kelvin[th.mask == t]) for t in np.unique(th.mask[th.mask >= 0])]
    assert hulls
    assert min(hulls) > water + 3.0  # above the composite's radiometric threshold


def test_demo_night_refuses_a_scenario_without_a_camera(tmp_path):
    res = subprocess.run([sys.executable, "-m", "edge.cli", "demo", "--night", "--scenario",
                          "harbour_ouster", "--seconds", "1", "--quiet"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "--night" in res.stderr
    assert "camera" in res.stderr
