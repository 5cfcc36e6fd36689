"""edge score-feed: TLL reports matched in time against the truth, phantoms and recall."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from edge.geo import ned_to_geodetic
from edge.outputs.nmea import format_lat, format_lon, sentence, utc_hms
from plugins.tools.feed_score import score_files

NS = 1_000_000_000
T0 = 1_797_450_000 * NS  # 2026-12-16, whole second
LAT0, LON0 = 63.44, 10.40


def _ll(n: float, e: float) -> tuple[float, float]:
    la, lo, _ = ned_to_geodetic(np.array([[n, e, 0.0]]), LAT0, LON0, 0.0)
    return float(la[0]), float(lo[0])


def _truth(path: Path) -> None:
    """Own ship at the origin; a buoy 40 m north; a 20 m ship 80 m east steaming north."""
    rows = []
    for k in range(301):  # 30 s at 10 Hz
        t = T0 + k * NS // 10
        for tid, n, e, course, length, width in (
                ("buoy", 40.0, 0.0, 0.0, 1.6, 1.6),
                ("ship", 2.0 * k / 10, 80.0, 0.0, 20.0, 5.0)):
            lat, lon = _ll(n, e)
            rows.append({"id": tid, "t_ns": t, "lat": lat, "lon": lon, "north_m": n,
                         "east_m": e, "range_m": math.hypot(n, e), "course_deg": course,
                         "length_m": length, "width_m": width})
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")


def _tll(number: int, t_ns: int, n: float, e: float) -> str:
    lat, lon = _ll(n, e)
    la, ns = format_lat(lat)
    lo, ew = format_lon(lon)
    return f"{t_ns} " + sentence(f"RATLL,{number:02d},{la},{ns},{lo},{ew},T{number},"
                                 f"{utc_hms(t_ns)},T,")


def test_phantoms_recall_and_error_in_time(tmp_path: Path):
    _truth(tmp_path / "truth.jsonl")
    lines = ["garbage", "$RATLL,bad*00"]
    for s in range(2, 28):
        t = T0 + s * NS + 370_000_000  # reports wander against whole seconds
        lines.append(_tll(1, t, 40.4, 0.3))  # on the buoy
        if not 14 <= s < 17:  # the ship, seen at its bow (inside its footprint), lost 3 s
            lines.append(_tll(2, t, 2.0 * (s + 0.37) + 8.0, 80.5))
        if 10 <= s < 14:  # a phantom 15 m from the own ship
            lines.append(_tll(7, t, 10.0, -11.0))
    lines.append(_tll(3, T0 + 20 * NS, 40.0, 4.5))  # one report 3.7 m off the buoy: not one
    (tmp_path / "feed.txt").write_text("\n".join(lines) + "\n")
    s = score_files(tmp_path / "feed.txt", tmp_path / "truth.jsonl", recall_range_m=100.0)
    assert s.tracks == 4
    assert s.phantom_tracks == 2  # number 7, and number 3's single far report
    assert s.phantom_reports == 5
    assert s.bad_lines == 1  # the bad checksum (garbage is no sentence at all)
    assert s.per_target["buoy"]["recall"] == 1.0
    assert 0.8 < s.per_target["ship"]["recall"] < 1.0  # the lost seconds
    assert s.per_target["ship"]["error_p95_m"] < 0.01  # the bow is on the hull
    assert 7.0 < s.per_target["ship"]["centre_error_p95_m"] < 9.0
    assert 0.3 < s.per_target["buoy"]["centre_error_p95_m"] < 0.6
    assert s.phantoms_per_min == s.phantom_tracks / (s.duration_s / 60)


def test_a_turning_target_is_scored_against_its_hull_at_the_instant(tmp_path):
    """A 20 x 4 m boat heading north, then east: a report 8 m east of its centre is on the
    hull once it heads east, 6 m off it while it heads north."""
    from plugins.tools.feed_score import footprint_distance, load_truth

    path = tmp_path / "truth.jsonl"
    lat, lon = _ll(50.0, 0.0)
    rows = [{"id": "boat", "t_ns": T0 + k * NS, "lat": lat, "lon": lon, "range_m": 50.0,
             "course_deg": 0.0 if k < 5 else 90.0, "length_m": 20.0, "width_m": 4.0}
            for k in range(10)]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    truth = load_truth(path)
    rlat, rlon = _ll(50.0, 8.0)
    north = footprint_distance(truth, "boat", T0 + 2 * NS, rlat, rlon)
    east = footprint_distance(truth, "boat", T0 + 7 * NS, rlat, rlon)
    assert north is not None
    assert math.isclose(north[0], 6.0, abs_tol=0.01)
    assert east is not None
    assert east[0] == 0.0
