"""edge bench tracking: its scoring (swaps, errors after 20 s, both ways) and a short run."""

from __future__ import annotations

import math

import numpy as np

from edge.messages import NavState, Target
from plugins.tools import bench_tracking as bt
from plugins.tools import fusion_scenes as fs


class _Frame:
    """The scenario's tangent plane, flat here: lat/lon in the test are metres already."""

    @staticmethod
    def geodetic_to_ned(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
        return np.stack([lat, lon, np.zeros_like(lat)], axis=-1)


def _truth(t_ns: int, ne: list[tuple[float, float]]) -> fs.TickTruth:
    n = len(ne)
    return fs.TickTruth(t_ns, np.zeros(2), np.array(ne, float), np.full(n, math.pi / 2),
                        np.full(n, 6.0), np.full(n, 2.0), ("motor_boat",) * n,
                        tuple(f"t{i}" for i in range(n)))


def _report(track_id: int, n: float, e: float, speed: float) -> Target:
    return Target(track_id, track_id, 0, n, e, math.hypot(n, e), 0.0, course_rad=math.pi / 2,
                  speed_mps=speed)


def test_a_swap_is_a_new_track_holding_a_target_and_errors_count_after_20_s():
    own = NavState(0, 0.0, 0.0, 0.0, 0.0)
    ticks, truth, outputs = [], [], []
    for k in range(400):
        t = k * 100_000_000
        a, b = (50.0, -20.0 + 0.3 * k), (80.0, 20.0)
        ticks.append((t, own, []))
        truth.append(_truth(t, [a, b]))
        if k < 300:
            ids = (1, 2)
        elif k < 305:
            ids = (2, 1)  # a flicker: no swap
        else:
            ids = (3, 2)  # target 0 held by a new track from here: one swap
        outputs.append([_report(ids[0], *a, 3.2), _report(ids[1], *b, 0.0),
                        _report(9, 200.0, -100.0, 0.0)])  # one report near nothing
    stream = bt.DetectionStream("crossing_test", ticks, truth, np.array([3.0, 0.0]))
    score = bt.Score()
    bt.score_run(stream, _Frame(), outputs, score)
    assert score.swaps == 1
    assert score.traffic_swaps == 1  # a "crossing" scene
    # target 0 (3 m/s) tracked by track 1 from tick 0: errors from 20 s on (ticks 200-299),
    # 0.2 m/s each; target 1 is still (not counted); tracks 2 and 3 were never with target 0
    # for 20 s
    assert len(score.speed_err) == 100
    assert np.allclose(score.speed_err, 0.2)
    assert score.false_reports == 400
    assert score.recall_hits == score.recall_total == 800


def test_a_short_run_scores_both_trackers_on_the_same_detections(tmp_path):
    from edge.plugins import build_registry

    spec = bt.traffic_scenarios()[0]
    stream = bt.detect(spec, 30, build_registry())
    assert len(stream.ticks) >= 25
    assert sum(len(d) for _, _, d in stream.ticks) > 0
    from simulators.runner import parse_scenario
    from simulators.world import World

    frame = World(parse_scenario({k: v for k, v in spec.items() if k != "name"}),
                  fs.START_NS).frame
    results = bt.evaluate([stream], [frame])
    assert set(results) == {"kalman", "kalman cv", "alpha-beta (before)"}  # imm: the default
    assert results["kalman"]["recall_150m"] > 0.3
    assert "speed p95" in bt.format_table(results)


def test_manoeuvre_errors_are_scored_apart_with_the_instant_speed():
    """A target slowing from 4 to 2 m/s between 25 and 30 s: the errors while it slows and
    in the 20 s after go to their own columns, against the speed of each instant."""
    own = NavState(0, 0.0, 0.0, 0.0, 0.0)
    ticks, truth, outputs = [], [], []
    for k in range(600):
        t = k * 100_000_000
        s = k / 10.0
        speed = 4.0 if s < 25.0 else 2.0 if s > 30.0 else 4.0 - 0.4 * (s - 25.0)
        ticks.append((t, own, []))
        tt = _truth(t, [(60.0, 0.0)])
        truth.append(fs.TickTruth(*[getattr(tt, f) for f in (
            "t_ns", "own_ne", "ne", "course_rad", "length_m", "width_m", "classes", "ids")],
            speed_mps=np.array([speed])))
        outputs.append([_report(1, 60.0, 0.0, 4.0)])  # a filter that never saw it slow
    stream = bt.DetectionStream("manoeuvre_test", ticks, truth, np.array([4.0]),
                                manoeuvres=((0, 25 * bt.NS, 30 * bt.NS),))
    score = bt.Score()
    bt.score_run(stream, _Frame(), outputs, score)
    assert len(score.speed_err) == 250 - 200 + 600 - 501  # 20-25 s, and after 50 s
    assert np.allclose(score.speed_err, [0.0] * 50 + [2.0] * 99)
    assert len(score.manoeuvre_speed_err) == 51
    assert max(score.manoeuvre_speed_err) == 2.0
    assert len(score.after_speed_err) == 200
    assert np.allclose(score.after_speed_err, 2.0)
    summary = score.summary()
    assert summary["after_speed_p95_mps"] == 2.0
    assert "after speed p95" in bt.format_table({"kalman": summary})


def test_the_manoeuvre_scenes_turn_and_change_speed_and_run_55_s():
    from simulators.runner import parse_scenario

    scenes = bt.manoeuvre_scenarios()
    assert [s["name"] for s in scenes] == ["manoeuvre_turn", "manoeuvre_tack", "manoeuvre_slow"]
    assert [s["name"] for s in bt.all_scenarios(1, 11)][-3:] == [s["name"] for s in scenes]
    for s in scenes:
        sc = parse_scenario({k: v for k, v in s.items() if k != "name"})
        assert sum(len(t.manoeuvres) for t in sc.targets) >= 1
        assert bt.scene_ticks(s, 450) == 550
    assert bt.scene_ticks(bt.traffic_scenarios()[0], 450) == 450
