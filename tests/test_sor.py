"""Statistical outlier removal against a brute-force reference written from paper 000's
Eqs. 6-7, and on clouds with known outliers."""

from __future__ import annotations

import numpy as np

from edge.config import LidarPerceptionConfig, VesselConfig
from edge.perception.lidar_pipeline import segment
from edge.perception.sor import mean_neighbour_distance, sor_mask
from edge.strategy import StageClock

RNG = np.random.default_rng(3)


def reference_mask(xyz: np.ndarray, k: int, std_ratio: float) -> np.ndarray:
    """O(N^2): every distance, the k smallest non-self ones averaged, mu + ratio * sigma."""
    d = np.sqrt(((xyz[:, None, :].astype(np.float64) - xyz[None, :, :]) ** 2).sum(axis=2))
    np.fill_diagonal(d, np.inf)
    mean_k = np.sort(d, axis=1)[:, :k].mean(axis=1)
    mu = mean_k.mean()
    sigma = np.sqrt(((mean_k - mu) ** 2).mean())
    return mean_k <= mu + std_ratio * sigma


def test_matches_brute_force_reference():
    xyz = np.concatenate([RNG.normal(0, 1, (300, 3)),
                          RNG.uniform(-15, 15, (20, 3))]).astype(np.float32)
    for k in (1, 5, 20):
        np.testing.assert_array_equal(sor_mask(xyz, k, 1.5), reference_mask(xyz, k, 1.5))


def test_mean_neighbour_distance_on_a_line():
    xyz = np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)].astype(np.float32)
    d = mean_neighbour_distance(xyz, 2)
    assert d[0] == 1.5  # neighbours at 1 and 2
    assert d[5] == 1.0  # neighbours at 1 either side


def test_spray_outliers_removed_and_surface_kept():
    hull = np.c_[RNG.uniform(20, 26, 2000), RNG.uniform(-1, 1, 2000),
                 RNG.uniform(-2, 0, 2000)].astype(np.float32)
    spray = np.array([[5, 3, -1], [10, -6, -0.5], [40, 12, -1.5], [23, 15, -1]], np.float32)
    keep = sor_mask(np.concatenate([hull, spray]), 20, 1.5)
    assert not keep[-4:].any()
    assert keep[:-4].mean() > 0.97


def test_two_sided_band_also_drops_a_dense_clump():
    sparse = RNG.uniform(0, 10, (400, 3)).astype(np.float32)
    clump = (np.array([5, 5, 5]) + RNG.normal(0, 0.01, (30, 3))).astype(np.float32)
    xyz = np.concatenate([sparse, clump])
    assert sor_mask(xyz, 10, 1.5)[-30:].all()
    assert not sor_mask(xyz, 10, 1.5, two_sided=True)[-30:].any()


def test_tiny_clouds_are_kept():
    assert sor_mask(np.zeros((0, 3), np.float32)).shape == (0,)
    assert sor_mask(np.array([[0, 0, 0], [100, 0, 0]], np.float32)).all()
    # k larger than the cloud: every other point is a neighbour
    xyz = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [50, 50, 0]], np.float32)
    assert sor_mask(xyz, 20, 1.0).tolist() == [True, True, True, False]


def test_pipeline_runs_sor_when_enabled():
    boat = np.c_[RNG.uniform(30, 36, 3000), RNG.uniform(-1, 1, 3000),
                 RNG.uniform(-2, 0, 3000)].astype(np.float32)
    stray = np.array([[33, 6, -1]] * 3, np.float32) + RNG.normal(0, 0.05, (3, 3)).astype(
        np.float32)  # three close points: a cluster of their own for the grid
    xyz = np.concatenate([boat, stray])
    inten = np.full(len(xyz), 60, np.float32)
    vessel = VesselConfig()
    base = LidarPerceptionConfig(cluster={"min_points": 3})
    off = segment(xyz, inten, base, vessel, None, StageClock())
    clock = StageClock()
    on = segment(xyz, inten, base.model_copy(update={"sor": True}), vessel, None, clock)
    assert len(off) == 2
    assert len(on) == 1
    assert "sor" in clock.costs
