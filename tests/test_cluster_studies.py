"""The clustering benchmark's metrics on hand-made scenes, and both studies end to end."""

from __future__ import annotations

import argparse
import json
import struct
from pathlib import Path

import numpy as np
import pytest

from edge.messages import Detection
from plugins.tools.studies import clustering, plan_view
from plugins.tools.studies.clustering import range_errors, rmse_mae_r2, segmentation
from tests.conftest import RECORDINGS


def test_segmentation_counts_one_split_and_one_merge():
    # truth: A (100 points), B (50), C (50), background (20)
    truth = np.r_[np.zeros(100), np.ones(50), np.full(50, 2), np.full(20, -1)].astype(int)
    # A split 60/40 over clusters 0 and 1; B and C merged into cluster 2; background noise
    labels = np.r_[np.zeros(60), np.ones(40), np.full(100, 2), np.full(20, -1)].astype(int)
    s = segmentation(truth, labels)
    assert s["objects"] == 3
    assert s["split"] == 1  # A
    assert s["merged"] == 1  # cluster 2
    assert s["found"] == 3  # A's majority cluster holds 60 %; B and C each all in cluster 2
    assert 0 < s["ari"] < 1
    perfect = segmentation(truth, np.r_[truth[:200], np.full(20, -1)])
    assert perfect == {"objects": 3, "found": 3, "split": 0, "merged": 0, "ari": 1.0}


def test_segmentation_weights_are_raw_points():
    truth = np.array([0, 0, 0, 0])
    labels = np.array([0, 0, 1, -1])
    assert segmentation(truth, labels)["found"] == 0  # 50 % is not a majority
    assert segmentation(truth, labels, np.array([3, 1, 1, 1]))["found"] == 1  # 4 of 6
    s = segmentation(truth, labels, np.array([1, 1, 1, 5]))  # mostly noise: lost
    assert (s["found"], s["split"]) == (0, 0)


def test_range_errors_match_nearest_centre_and_gate_clutter():
    centres = np.array([[30.0, 0.0, 0.0], [0.0, 50.0, 0.0]])
    def det(x, y):
        z = np.zeros(3)
        return Detection(0, "s", np.array([x, y, 0.0]), z, z, z, 10)
    pairs, clutter = range_errors([det(32, 0), det(0, 47), det(-80, -80)], centres,
                                  np.array([5.0, 5.0]))
    assert pairs == [(32.0, 30.0), (47.0, 50.0)]
    assert clutter == 1
    m = rmse_mae_r2(pairs)
    assert m["rmse_m"] == pytest.approx(np.sqrt((4 + 9) / 2))
    assert m["mae_m"] == pytest.approx(2.5)
    assert m["r2"] == pytest.approx(1 - 13 / 200)
    assert rmse_mae_r2([])["rmse_m"] is None


def test_quality_scores_two_separated_blobs():
    rng = np.random.default_rng(0)
    xyz = np.r_[rng.normal(0, 0.3, (200, 3)), rng.normal(20, 0.3, (200, 3))]
    labels = np.r_[np.zeros(200, int), np.ones(200, int)]
    q = clustering.quality(xyz, labels)
    assert q["silhouette"] > 0.9
    assert q["davies_bouldin"] < 0.1
    assert clustering.quality(xyz, np.zeros(400, int))["silhouette"] is None


def test_clustering_quick_runs_on_one_frame(tmp_path):
    assert clustering.main(argparse.Namespace(out=tmp_path, quick=True)) == 0
    doc = json.loads((tmp_path / "clustering.json").read_text())
    assert len(doc["frames"]) == 1
    res = {r["method"]: r for r in doc["results"]}
    assert set(res) == set(clustering.METHODS)
    grid = res["grid (default)"]
    # six targets, five seen: the dark steel ship at 140 m is past the XT32's reach at 15 %
    # reflectivity (simulators/lidar_physics.py)
    assert grid["objects"] == 5
    assert grid["found"] >= 4
    assert grid["ari"] > 0.9
    assert grid["rmse_m"] is not None
    assert grid["matched"] >= 4
    assert (tmp_path / "clustering.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plan_view_on_a_small_recording(tmp_path):
    from edge.config import LidarPerceptionConfig
    from edge.perception.classifier import ClusterClassifier

    name, pcap, meta = next(r for r in plan_view.recordings(RECORDINGS) if r[0] == "OS-1-64")
    r = plan_view.run_recording(name, pcap, meta, tmp_path, ClusterClassifier(),
                                LidarPerceptionConfig())
    assert r["frames"]
    assert r["frames"][0]["points"] > 10000
    assert r["frames"][0]["clusters"] >= 1
    png = Path(r["png"]).read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", png[16:24])
    assert w >= 600
    assert h >= 600
