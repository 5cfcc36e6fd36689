"""`edge bench fusion`: the scorer on constructed truth and report streams, the dead-sensor
cases, and a tiny end-to-end run through every registered strategy of lidar/late/mid."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np
import pytest

from edge.plugins import build_registry
from plugins.tools import bench_fusion as bf
from plugins.tools import fusion_scenes as fs
from plugins.tools.fusion_score import Reported, Samples, TickReport, footprint

NS = 1_000_000_000


def truth(t_ns: int) -> fs.TickTruth:
    """Three static targets north of an own ship at the origin: 40 m, 90 m and 150 m."""
    return fs.TickTruth(t_ns, np.zeros(2), np.array([[40.0, 0.0], [0.0, 90.0], [150.0, 10.0]]),
                        np.radians([0.0, 90.0, 45.0]), np.array([8.0, 60.0, 10.0]),
                        np.array([3.0, 12.0, 3.0]), ("motor_boat", "ship", "sailing_boat"),
                        ("boat", "ship", "yacht"))


def perfect(t_ns: int, skip: tuple[int, ...] = ()) -> TickReport:
    tt = truth(t_ns)
    return TickReport(t_ns, tuple(Reported(i + 1, tuple(tt.ne[i]), tt.classes[i])  # type: ignore[arg-type]
                                  for i in range(3) if i not in skip), 5.0, "late")


def run(reports: list[TickReport]) -> dict:
    s = Samples()
    s.add_run([truth(r.t_ns) for r in reports], reports)
    return s.summary()


TIMES = [k * NS // 10 for k in range(600)]  # one minute at 10 Hz


def test_a_perfect_feed_scores_recall_and_precision_one_and_no_false_targets():
    out = run([perfect(t) for t in TIMES])
    assert out["recall_50"] == out["recall_100"] == out["recall_200"] == 1.0
    assert out["precision"] == 1.0
    assert out["false_tracks"] == 0
    assert out["false_per_min"] == 0.0
    assert out["position_p95_m"] == 0.0
    assert out["bearing_p95_deg"] == pytest.approx(0.0)
    assert out["class_accuracy"] == 1.0
    assert out["class_accuracy_past_100"] == 1.0
    assert out["duration_s"] == pytest.approx(60.0)


def test_a_phantom_track_counts_against_precision_and_as_a_false_target():
    reports = []
    for t in TIMES:
        r = perfect(t)
        reports.append(TickReport(t, r.tracks + (Reported(99, (-70.0, -70.0), "buoy"),),
                                  r.tick_ms, r.level))
    out = run(reports)
    assert out["recall_200"] == 1.0
    assert out["precision"] == pytest.approx(3 / 4)
    assert out["false_tracks"] == 1
    assert out["false_per_min"] == pytest.approx(1.0)


def test_a_missed_target_drops_recall_in_its_range_bin_only():
    out = run([perfect(t, skip=(2,)) for t in TIMES])  # the yacht at 150 m never reported
    assert out["recall_50"] == 1.0
    assert out["recall_100"] == 1.0
    assert out["recall_200"] == pytest.approx(2 / 3)
    assert out["precision"] == 1.0
    half = run([perfect(t, skip=(0,) if k % 2 else ()) for k, t in enumerate(TIMES)])
    assert half["recall_50"] == pytest.approx(0.5)  # the 40 m boat every other tick
    assert half["recall_100"] == pytest.approx(0.75)


def test_errors_are_taken_to_the_footprint_and_a_wrong_class_counts():
    tt = truth(0)
    # the 60 m ship lies east-west at 90 m east: its bow end 30 m east of its centre is on
    # the hull; 2 m beyond its beam (6 m half width) is 2 m off; bearing to the hull's edge
    dist, near = footprint(tt, np.array([[0.0, 120.0], [8.0, 90.0]]))
    assert dist[0, 1] == pytest.approx(0.0)
    assert dist[1, 1] == pytest.approx(2.0)
    np.testing.assert_allclose(near[1, 1], [6.0, 90.0])
    reports = [TickReport(t, (Reported(1, (8.0, 90.0), "motor_boat"),), 1.0) for t in TIMES]
    out = run(reports)
    assert out["position_p95_m"] == pytest.approx(2.0)
    assert out["position_p95_pct"] == pytest.approx(200 / 90)
    assert out["bearing_p95_deg"] == pytest.approx(
        math.degrees(math.atan2(8.0, 90.0) - math.atan2(6.0, 90.0)), abs=1e-9)
    assert out["class_accuracy"] == 0.0
    assert out["matched_lidar"] == len(TIMES)
    assert out["position_p95_pct_lidar"] == pytest.approx(200 / 90)
    assert out["position_p95_pct_fused"] is None
    assert out["recall_100"] == pytest.approx(1 / 2)  # the ship found, the boat not


def test_a_report_past_the_gate_is_a_miss():
    far = [TickReport(t, (Reported(1, (40.0, 6.0), "motor_boat"),), 1.0) for t in TIMES]
    out = run(far)  # 4.5 m beside a boat at 40 m: past 3 m and 5 % of 40 m
    assert out["recall_50"] == 0.0
    assert out["precision"] == 0.0
    assert out["false_tracks"] == 1


@pytest.fixture(scope="module")
def registry():
    return build_registry()


@pytest.fixture(scope="module")
def scene(registry, tmp_path_factory):
    cal = fs.write_calibrations(tmp_path_factory.mktemp("cal"))
    spec = fs.random_scenarios(1, seed=5)[0]
    return fs.render(spec, 2, cal, registry)


def test_scenarios_are_seeded_and_valid_for_the_simulator():
    from simulators.runner import parse_scenario

    a, b = fs.random_scenarios(8, 3), fs.random_scenarios(8, 3)
    assert a == b
    assert a != fs.random_scenarios(8, 4)
    kinds = {s["name"].split("_", 1)[1] for s in a}
    for kind in fs.KINDS:
        for cond in fs.CONDITIONS:
            assert any(k.startswith(kind) and k.endswith(cond) for k in kinds), (kind, cond)
    for s in a:
        sc = parse_scenario({k: v for k, v in s.items() if k != "name"})
        assert 2.0 <= sc.own_ship.speed_mps <= 6.0
        ranges = [t.position.range for t in sc.targets]  # type: ignore[union-attr]
        assert ranges
        assert min(ranges) >= 10.0
        assert max(ranges) <= 300.0


def test_rendered_ticks_come_through_the_decoders(scene):
    tick = scene.ticks[0]
    assert tick.cloud is not None
    assert len(tick.cloud) > 100
    assert set(tick.images) == {fs.CAMERA, f"{fs.STEREO}/left", f"{fs.STEREO}/right",
                                fs.THERMAL}
    assert all(f.t_ns == tick.images[fs.CAMERA].t_ns for f in tick.images.values())
    assert tick.images[fs.CAMERA].image.shape == (480, 640, 3)
    ir = tick.images[fs.THERMAL]  # radiometric: 0.01 K counts, the water near 10-20 C
    assert ir.image.shape == (512, 640)
    assert ir.image.dtype == np.uint16
    assert ir.radiometric == (0.01, 0.0)
    assert 270.0 < float(np.median(ir.kelvin())) < 300.0
    boxes, classes, ignore = tick.camera_boxes
    assert len(boxes) == len(classes) == len(ignore) > 0
    assert abs(tick.t_ns - tick.images[fs.CAMERA].t_ns) < 1_000_000
    R, ned = scene.poses(np.array([tick.t_ns]))
    assert R.shape == (1, 3, 3)
    assert ned.shape == (1, 3)


def test_each_case_kills_one_sensor(scene):
    tick = scene.ticks[0]
    streams = (fs.CAMERA,)
    full = bf.case_bundle(scene, tick, "all", streams)
    assert full is not None
    assert fs.LIDAR in full.clouds
    assert not full.missing
    dead = bf.case_bundle(scene, tick, "no_lidar", streams)
    assert dead is not None
    assert dead.clouds == {}
    assert dead.missing == (fs.LIDAR,)
    assert dead.t_ns == tick.images[fs.CAMERA].t_ns
    assert bf.case_bundle(scene, tick, "no_lidar", ()) is None  # no camera ticks: no tick
    cam = bf.case_bundle(scene, tick, "no_camera", streams)
    assert cam is not None
    assert fs.CAMERA not in cam.images
    assert cam.missing == (fs.CAMERA,)
    st = bf.case_bundle(scene, tick, "no_stereo", streams)
    assert st is not None
    assert set(st.images) == {fs.CAMERA, fs.THERMAL}
    assert st.missing == (fs.STEREO,)
    vis = bf.case_bundle(scene, tick, "no_visual", streams)
    assert vis is not None
    assert set(vis.images) == {fs.THERMAL}
    assert vis.missing == tuple(sorted((fs.CAMERA, fs.STEREO)))
    th = bf.case_bundle(scene, tick, "no_thermal", streams)
    assert th is not None
    assert fs.THERMAL not in th.images
    assert th.missing == (fs.THERMAL,)


def test_a_tiny_run_writes_every_key_for_every_registered_strategy(tmp_path, registry):
    args = argparse.Namespace(quick=True, out=tmp_path, scenarios=1, frames_per_scenario=5,
                              seed=2)
    assert bf.main(args) == 0
    report = json.loads((tmp_path / "fusion.json").read_text())
    for name in bf.STRATEGIES:
        got = report["strategies"][name]
        if name not in registry.strategies:
            assert "skipped" in got
            continue
        assert set(got) == set(bf.CASES), name
        for case in bf.CASES:
            missing = [k for k in bf.KEYS if k not in got[case]]
            assert not missing, (name, case, missing)
    lidar = report["strategies"]["lidar"]
    assert lidar["all"]["reports"] > 0
    assert lidar["all"]["precision"] >= 0.5
    assert lidar["no_lidar"]["reports"] == 0  # the LiDAR strategy never ticks without it
    assert set(report["depth_rmse"]) >= {"lidar", "stereo", "fused"}
    assert (tmp_path / "fusion_error_vs_range.png").stat().st_size > 1000
    assert (tmp_path / "fusion_recall.png").stat().st_size > 1000


def viewed(t_ns: int) -> fs.TickTruth:
    """:func:`truth` with the 90 m ship out of every camera's view."""
    return dataclasses.replace(truth(t_ns), in_view=np.array([True, False, True]))


def test_recall_in_view_counts_only_the_targets_a_camera_could_see():
    s = Samples()
    reports = [perfect(t, skip=(1,)) for t in TIMES]  # the ship (out of view) never reported
    s.add_run([viewed(r.t_ns) for r in reports], reports)
    out = s.summary()
    assert out["recall_100"] == pytest.approx(1 / 2)
    assert out["recall_100_in_view"] == 1.0
    assert out["samples_100_in_view"] == len(TIMES)
    assert out["recall_200_in_view"] == 1.0
    s.add_run([viewed(r.t_ns) for r in reports], [perfect(r.t_ns, skip=(0, 1)) for r in reports])
    assert s.summary()["recall_100_in_view"] == pytest.approx(1 / 2)
    plain = run(reports)  # truth without the flag: no in-view recall, not a made-up one
    assert plain["recall_100_in_view"] is None
    assert plain["samples_100_in_view"] == 0


def bow_rig():
    from edge.config import Mount
    from edge.perception.camera_model import CameraModel
    from edge.perception.camera_rig import mono_rig

    k = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    return mono_rig("eo_bow", Mount(x=2.0, z=-3.0), CameraModel(k, np.zeros(5), 640, 480, "eo"))


def level_pose(heading_deg: float):
    from simulators.world import attitude_matrix

    def poses(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(np.asarray(t_ns).reshape(-1))
        r = attitude_matrix(math.radians(heading_deg), 0.0, 0.0)
        return np.repeat(np.asarray(r)[None], n, 0), np.zeros((n, 3))
    return poses


def test_in_view_is_the_camera_frustum_of_any_part_of_the_footprint():
    from plugins.tools.fusion_view import in_view

    # own ship heading east (90 deg): ahead 60 m east, 50 m north (40 deg off the bow: past
    # the 32.6 deg half view), astern, and a 200 m quay whose centre lies 60 deg off the
    # bow but whose near end reaches into the view
    tt = fs.TickTruth(0, np.zeros(2),
                      np.array([[0.0, 60.0], [50.0, 60.0], [0.0, -60.0], [-105.0, 60.0]]),
                      np.radians([0.0, 0.0, 0.0, 0.0]), np.array([8.0, 8.0, 8.0, 200.0]),
                      np.array([3.0, 3.0, 3.0, 10.0]), ("motor_boat",) * 3 + ("quay",),
                      ("ahead", "wide", "astern", "quay"))
    assert in_view(tt, [bow_rig()], level_pose(90.0)).tolist() == [True, False, False, True]
    # turned to 060: the 'wide' boat (bearing 50 deg) and the one east (30 deg off the bow)
    # are in view, the quay's near end (bearing 95 deg) is not; no camera sees nothing
    assert in_view(tt, [bow_rig()], level_pose(60.0)).tolist() == [True, True, False, False]
    assert not in_view(tt, [], level_pose(90.0)).any()


def test_a_part_of_the_matrix_runs_and_each_row_has_its_conditions(tmp_path, registry):
    args = argparse.Namespace(quick=True, out=tmp_path, scenarios=1, frames_per_scenario=3,
                              seed=2, strategies="lidar", cases="no_camera,all")
    assert bf.main(args) == 0
    report = json.loads((tmp_path / "fusion.json").read_text())
    assert set(report["strategies"]) == {"lidar"}
    assert list(report["strategies"]["lidar"]) == ["all", "no_camera"]
    row = report["strategies"]["lidar"]["all"]
    assert set(row["by_condition"]) == {"clear"}  # scenario 0 of random_scenarios is clear
    clear = row["by_condition"]["clear"]
    assert set(clear) == set(bf.CONDITION_KEYS)
    assert clear["recall_100"] == row["recall_100"]  # one scenario: the same samples
    assert row["samples_100_in_view"] <= row["samples_100"]
    assert "eo_bow" in report["in_view"]
    table = bf.format_table(report)
    assert "R100 view" in table
    assert "by condition" in table
    bad = argparse.Namespace(**{**vars(args), "cases": "no_radar"})
    assert bf.main(bad) == 2


def test_the_failure_table_has_every_failure_and_the_conditions(tmp_path, registry):
    args = argparse.Namespace(quick=True, out=tmp_path, scenarios=2, frames_per_scenario=3,
                              seed=2, strategies="lidar,early", failures=True)
    assert bf.main(args) == 0
    report = json.loads((tmp_path / "fusion.json").read_text())
    for name in ("lidar", "early"):
        rows = report["strategies"][name]
        # scenario 1 of random_scenarios is in fog: its condition row comes from "all"
        assert list(rows) == [*bf.FAILURE_CASES[:1], "fog", *bf.FAILURE_CASES[1:]], name
        assert rows["fog"]["condition"] == "fog"
        assert rows["fog"]["samples_100"] < rows["all"]["samples_100"]
        assert "detector_map50" in rows["all"]
    assert report["strategies"]["lidar"]["all"]["detector_map50"] is None  # no detector
    table = bf.failure_table(report)
    assert "no_thermal" in table
    assert "fog" in table
    assert (tmp_path / "fusion_failures.png").stat().st_size > 1000
