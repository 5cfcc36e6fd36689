"""The depth table's arithmetic (plugins/tools/fusion_depth.py): each source over its own
objects, the same-objects comparison the goal's ratio needs, and the LiDAR split by the
pixels its depth rests on, on hand-made rows."""

from __future__ import annotations

import math

import pytest

from plugins.tools.fusion_depth import LIDAR_SUPPORT, DepthTable

NAN = float("nan")


def _table(rows: list[tuple[float, ...]]) -> dict:
    t = DepthTable(None)  # no configuration: the arithmetic only
    t.rows = rows
    return t.table()


def test_same_objects_compare_the_sources_on_one_set() -> None:
    # truth, lidar, stereo, fused, fused_eq8, LiDAR pixels; all in the 50-100 m bin
    rows = [(60.0, 60.1, 64.0, 60.1, 63.0, 40.0),
            (70.0, 70.3, 66.0, 70.2, 67.0, 30.0),
            (80.0, NAN, 90.0, 90.0, 90.0, 0.0)]  # no LiDAR: stereo's far error
    t = _table(rows)
    b = "50-100"
    assert t["objects"][b] == 3
    assert t["same_objects"][b] == 2
    # per source: the stereo over all three, the LiDAR over its two
    assert t["stereo"][b] == pytest.approx(math.sqrt((16 + 16 + 100) / 3))
    assert t["lidar"][b] == pytest.approx(math.sqrt((0.01 + 0.09) / 2))
    assert t["lidar_coverage"][b] == pytest.approx(2 / 3)
    # the same two objects for every source
    assert t["same_lidar"][b] == pytest.approx(math.sqrt((0.01 + 0.09) / 2))
    assert t["same_fused"][b] == pytest.approx(math.sqrt((0.01 + 0.04) / 2))
    assert t["same_stereo"][b] == pytest.approx(4.0)
    assert t["same_fused_eq8"][b] == pytest.approx(3.0)
    assert t["same_ratio"][b] == pytest.approx(math.sqrt(0.05 / 0.1), abs=1e-3)
    assert t["same_objects"]["0-25"] == 0
    assert t["same_ratio"]["0-25"] is None


def test_lidar_split_by_its_support() -> None:
    many, few = f"lidar_{LIDAR_SUPPORT}plus", f"lidar_under{LIDAR_SUPPORT}"
    rows = [(120.0, 120.05, NAN, 120.05, 120.05, 30.0),
            (125.0, 80.0, 130.0, 130.0, 80.0, 2.0)]  # two returns of a boat in front
    t = _table(rows)
    assert t[many]["100-150"] == pytest.approx(0.05)
    assert t[few]["100-150"] == pytest.approx(45.0)
    assert t["same_objects"]["100-150"] == 1
    assert t["same_ratio"]["100-150"] == pytest.approx(5.0 / 45.0, abs=1e-3)


def test_empty_table_has_every_key() -> None:
    t = _table([])
    assert {"lidar", "stereo", "fused", "fused_eq8", "same_lidar", "same_fused",
            "same_ratio", "same_objects"} <= set(t)
