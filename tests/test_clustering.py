"""Clustering behind one interface, on hand-made clouds with known answers and on a frame
rendered by the simulated XT32; PCA-K-Means as paper 000's Algorithm 1; the segmentation
and detection halves of the pipeline."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from pydantic import ValidationError
from sklearn.metrics import adjusted_rand_score

from edge.config import ClusterConfig, LidarPerceptionConfig, Mount, VesselConfig
from edge.perception.cluster import Cluster
from edge.perception.clustering import (
    choose_k,
    cluster,
    keep_large,
    neighbour_pairs,
    pca_kmeans,
    pca_kmeans_clusters,
    voxel_cc_labels,
)
from edge.perception.filters import box_mask, range_mask, spray_mask, water_mask
from edge.perception.lidar_pipeline import detect_obstacles, detections_from, segment
from edge.perception.voxel import voxel_downsample
from edge.strategy import StageClock
from simulators.clock import NS, SimClock
from simulators.device import SimDeviceSpec
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
from simulators.raycast import WATER
from simulators.runner import parse_scenario, resolve_scenario
from simulators.world import World
from tests.test_perception import box_surface

RNG = np.random.default_rng(11)
METHODS = ("grid", "dbscan", "voxel_cc", "pca_kmeans")


def cfg(method: str, **kw) -> ClusterConfig:
    return ClusterConfig(method=method, **kw)


@pytest.mark.parametrize("method", METHODS)
def test_a_box_is_one_cluster(method):
    xyz = box_surface((30, -5, -1), (6, 2.5, 2), n=2000)
    labels = cluster(xyz, cfg(method))
    assert labels.dtype == np.int64
    assert labels.shape == (2000,)
    assert set(labels.tolist()) == {0}


@pytest.mark.parametrize("method", METHODS)
def test_two_boxes_three_metres_apart_are_two_clusters(method):
    a = box_surface((20, 0, -1), (4, 2, 2))
    b = box_surface((20, 5, -1), (4, 2, 2))  # faces at y = 1 and y = 4
    labels = cluster(np.concatenate([a, b]), cfg(method))
    assert set(labels.tolist()) == {0, 1}
    assert len(set(labels[:len(a)])) == 1
    assert len(set(labels[len(a):])) == 1
    assert labels[0] != labels[-1]


@pytest.mark.parametrize("method", ["dbscan", "voxel_cc"])
def test_scattered_noise_is_minus_one(method):
    boat = box_surface((40, 10, -1), (8, 3, 3), n=1500)
    noise = np.c_[RNG.uniform(0, 100, 60), RNG.uniform(-50, 50, 60),
                  RNG.uniform(-3, 0, 60)].astype(np.float32)
    labels = cluster(np.concatenate([boat, noise]), cfg(method))
    assert (labels[:1500] == 0).all()
    assert (labels[1500:] == -1).all()


def test_cluster_size_limit_counts_raw_points_through_weights():
    xyz = box_surface((20, 0, -1), (2, 2, 2), n=30)
    w = np.full(30, 2)  # 60 raw points behind 30 voxels
    for method in ("dbscan", "voxel_cc", "pca_kmeans"):
        assert (cluster(xyz, cfg(method)) == -1).all()  # 30 < 51
        assert (cluster(xyz, cfg(method), w) == 0).all()
    assert keep_large(np.array([2, 2, -1, 0, 5]), np.array([3, 3, 9, 1, 7]), 5).tolist() == \
        [0, 0, -1, -1, 1]


def test_empty_cloud_for_every_method():
    for method in METHODS:
        assert cluster(np.empty((0, 3), np.float32), cfg(method)).shape == (0,)


def test_neighbour_pairs_match_brute_force():
    xyz = RNG.uniform(0, 6, (400, 3)).astype(np.float32)
    i, j = neighbour_pairs(xyz, 1.0)
    got = {(min(a, b), max(a, b)) for a, b in zip(i.tolist(), j.tolist(), strict=True)}
    assert len(got) == len(i)  # each pair once
    d = np.sqrt(((xyz[:, None].astype(np.float64) - xyz[None]) ** 2).sum(axis=2))
    a, b = np.nonzero(np.triu(d <= 1.0, 1))
    assert got == set(zip(a.tolist(), b.tolist(), strict=True))


def test_voxel_cc_reproduces_dbscan_on_random_scenes():
    for seed in range(4):
        rng = np.random.default_rng(seed)
        parts = [box_surface(tuple(rng.uniform([5, -40, -2], [80, 40, 0])),
                             tuple(rng.uniform([1, 1, 1], [10, 4, 4])), n=int(rng.integers(40, 600)))
                 for _ in range(8)]
        noise = rng.uniform([0, -50, -3], [90, 50, 0], (80, 3)).astype(np.float32)
        xyz = np.concatenate(parts + [noise])
        w = rng.integers(1, 4, len(xyz))
        db = cluster(xyz, cfg("dbscan"), w)
        vc = cluster(xyz, cfg("voxel_cc"), w)
        assert (db == -1).sum() == (vc == -1).sum()
        assert adjusted_rand_score(db, vc) > 0.99


# --- a frame from the simulated XT32 ---------------------------------------------------------
def xt32_frame(rev: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The harbour scenario's bow LiDAR, one revolution: body-frame points, reflectivity
    decoded from the packets (Hesai block layout), and the simulator's label per point."""
    data = yaml.safe_load(resolve_scenario("harbour").read_text())
    dev = next(d for d in data.pop("devices") if d["name"] == "lidar_bow")
    clock = SimClock(1_750_000_000 * NS, speed=0)
    mount = Mount(**dev["mount"])
    opts = Xt32SimOptions(rpm=dev["rpm"], return_mode="last")
    sim = HesaiXt32Sim(SimDeviceSpec("lidar_bow", "hesai_xt32", mount, None, opts),
                       World(parse_scenario(data), clock.start_ns), clock)
    return sim.labelled_points(sim.render_frame(rev))


@pytest.fixture(scope="module")
def harbour_voxels():
    """The harbour frame through the pipeline's filters and 0.2 m voxels."""
    out = []
    for rev in (0, 7):
        xyz, inten, label = xt32_frame(rev)
        keep = range_mask(xyz, 3.0, 200.0) & ~box_mask(xyz, (-6, -2, -4), (3, 2, 0.5))
        keep &= ~water_mask(xyz, inten, 0.0, 0.6, 10.0, 1.0)
        keep &= ~spray_mask(xyz, inten, 10.0, 10.0)
        assert (label[keep] == WATER).mean() < 0.1  # the water filter did its job
        v = voxel_downsample(xyz[keep], inten[keep], 0.2)
        vlabel = np.empty(len(v.xyz), np.int64)
        vlabel[v.inverse] = label[keep]
        out.append((v, vlabel))
    return out


def test_voxel_cc_agrees_with_dbscan_on_a_simulated_harbour_frame(harbour_voxels):
    for v, truth in harbour_voxels:
        db = cluster(v.xyz, cfg("dbscan"), v.count)
        vc = cluster(v.xyz, cfg("voxel_cc"), v.count)
        assert db.max() >= 2  # a real scene: several obstacles kept (the dark ship at 140 m
        # is past the XT32's reach for 15 % reflectivity: simulators/lidar_physics.py)
        assert adjusted_rand_score(db, vc) >= 0.95
        # object by object, the same points are kept as obstacle (not noise)
        for t in set(truth[truth >= 0].tolist()):
            m = truth == t
            assert ((db[m] >= 0) == (vc[m] >= 0)).mean() >= 0.95


def test_grid_recovers_the_simulated_objects(harbour_voxels):
    """The default: each simulated target is one cluster, whatever its range, out to 100 m.
    Beyond, the quay's low face seen at grazing incidence returns only some of its beams (the
    LiDAR equation's cos(incidence)) and comes apart in some frames; the tracker's fragment
    rule joins such parts."""
    for v, truth in harbour_voxels:
        grid = cluster(v.xyz, cfg("grid", min_points=8), v.count)
        tgt = (truth >= 0) & (np.hypot(v.xyz[:, 0], v.xyz[:, 1]) <= 100.0)
        assert adjusted_rand_score(truth[tgt], grid[tgt]) > 0.9


# --- PCA-K-Means (paper 000, Algorithm 1) -----------------------------------------------------
def elongated(length: float, centre=(40.0, 20.0, -1.0), yaw_deg=30.0, n=3000) -> np.ndarray:
    u = np.c_[RNG.uniform(-length / 2, length / 2, n), RNG.uniform(-1, 1, n),
              RNG.uniform(-1.5, 1.5, n)]
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return (u @ rot.T + np.asarray(centre)).astype(np.float32)


def test_choose_k_from_pc1_variance():
    assert choose_k(40.0 ** 2 / 12) == 4  # a 40 m hull: one centroid per 10 m
    assert choose_k(6.0 ** 2 / 12) == 1
    assert choose_k(30.0 ** 2 / 12) == 3
    assert choose_k(400.0 ** 2 / 12, max_k=8) == 8
    assert choose_k(0.0) == 1


def test_pca_kmeans_on_an_elongated_cloud():
    xyz = elongated(40.0)
    r = pca_kmeans(xyz)
    axis = np.array([np.cos(np.radians(30)), np.sin(np.radians(30)), 0.0])
    assert r.eigenvalues[0] > r.eigenvalues[1] > r.eigenvalues[2]
    np.testing.assert_allclose(r.eigenvalues[0], 40.0 ** 2 / 12, rtol=0.1)
    assert abs(abs(r.axes[:, 0] @ axis) - 1) < 1e-3  # PC1 along the hull
    np.testing.assert_allclose(r.mean, [40, 20, -1], atol=0.5)
    assert len(r.centroids) == 4  # k from the PC1 variance
    along = np.sort((r.centroids - [40, 20, -1]) @ axis)
    np.testing.assert_allclose(along, [-15, -5, 5, 15], atol=1.0)
    np.testing.assert_allclose(np.abs((r.centroids - [40, 20, -1]) @ [0, 0, 1]), 0, atol=0.3)
    # the extremity: the cloud's point furthest along PC1, at the end nearest the vessel
    near_end = np.array([40, 20, -1]) - 20 * axis
    assert np.linalg.norm(r.extremity[:2] - near_end[:2]) < 1.2
    assert np.min(np.abs(xyz - r.extremity).sum(axis=1)) < 1e-4  # one of the points
    proj = (xyz - r.mean) @ r.axes[:, 0]
    assert abs((r.extremity - r.mean) @ r.axes[:, 0]) == pytest.approx(np.abs(proj).max(),
                                                                        rel=0.05)


def test_pca_kmeans_extremity_follows_the_vessel_side():
    xyz = elongated(30.0, centre=(-40.0, 0.0, -1.0), yaw_deg=0.0)  # astern, along x
    r = pca_kmeans(xyz)
    assert r.extremity[0] == pytest.approx(xyz[:, 0].max(), abs=0.05)  # the end nearer us
    r_far = pca_kmeans(xyz, origin=(-100.0, 0.0, 0.0))
    assert r_far.extremity[0] == pytest.approx(xyz[:, 0].min(), abs=0.05)


def test_pca_kmeans_given_k_and_a_small_object():
    xyz = elongated(4.0, n=500)
    r = pca_kmeans(xyz)
    assert len(r.centroids) == 1
    np.testing.assert_allclose(r.centroids[0], xyz.mean(axis=0), atol=1e-4)
    assert len(pca_kmeans(xyz, k=3).centroids) == 3
    assert set(pca_kmeans(xyz, k=3).labels.tolist()) == {0, 1, 2}


def test_pca_kmeans_frame_gives_labels_centroids_and_extremities():
    a = elongated(30.0, centre=(40.0, -20.0, -1.0), yaw_deg=10.0)
    b = box_surface((25, 15, -1), (4, 2, 2), n=800)
    xyz = np.concatenate([a, b])
    res = pca_kmeans_clusters(xyz, cfg("pca_kmeans"))
    np.testing.assert_array_equal(res.labels, voxel_cc_labels(xyz))
    assert res.extremities.shape == (2, 3)
    assert len(res.centroids) == 2
    la = res.labels[0]
    assert len(res.centroids[la]) == 3
    assert len(res.centroids[1 - la]) == 1
    assert set(res.sub_labels.tolist()) == set(range(4))
    # each extremity is the PC1 end of its own object nearest the vessel
    assert np.hypot(*res.extremities[la][:2]) < np.hypot(40, -20) - 10


# --- the pipeline's two halves -----------------------------------------------------------------
class FakeClassifier:
    def __init__(self) -> None:
        self.seen: list[int] = []

    def predict(self, clusters):
        self.seen = [c.n_points for c in clusters]
        return (["buoy" if c.n_points < 500 else "motor_boat" for c in clusters],
                [0.5 + 0.1 * i for i in range(len(clusters))])


def scene() -> tuple[np.ndarray, np.ndarray]:
    boat = box_surface((40, -10, -1), (6, 2.5, 2))
    buoy = np.c_[RNG.normal(25, 0.3, 200), RNG.normal(8, 0.3, 200), RNG.uniform(-1.5, 0.1, 200)]
    water = np.c_[RNG.uniform(5, 80, 2000), RNG.uniform(-30, 30, 2000), RNG.normal(0, .1, 2000)]
    xyz = np.concatenate([boat, buoy, water]).astype(np.float32)
    inten = np.r_[np.full(len(boat) + 200, 60.0), RNG.uniform(0, 8, 2000)].astype(np.float32)
    return xyz, inten


@pytest.mark.parametrize("method", METHODS)
def test_segment_then_detections_with_a_classifier(method):
    xyz, inten = scene()
    lidar = LidarPerceptionConfig(cluster={"method": method})
    clusters = segment(xyz, inten, lidar, VesselConfig(), None, StageClock())
    assert len(clusters) == 2
    assert all(isinstance(c, Cluster) and c.xyz.dtype == np.float32 for c in clusters)
    assert sorted(c.n_points for c in clusters) == [200, 2000]
    clf = FakeClassifier()
    dets = detections_from(clusters, 5, "l", clf)
    assert clf.seen == [c.n_points for c in clusters]
    by_name = {d.class_name: d for d in dets}
    np.testing.assert_allclose(by_name["buoy"].position[:2], [25, 8], atol=0.5)
    np.testing.assert_allclose(by_name["motor_boat"].position[:2], [40, -10], atol=0.5)
    assert [d.class_prob for d in dets] == pytest.approx([0.5, 0.6])
    for c, d in zip(clusters, dets, strict=True):
        if method == "pca_kmeans":  # the detection carries the PCA-K-Means extremity
            assert c.extremity is not None
            assert c.centroids is not None
            np.testing.assert_allclose(d.extremity, c.extremity)
        else:
            assert c.extremity is None
            assert d.extremity is None
    assert all(d.class_name == "unknown" for d in detections_from(clusters, 5, "l"))


def test_detect_obstacles_drops_long_clusters_before_classifying():
    xyz, inten = scene()
    lidar = LidarPerceptionConfig(cluster={"max_extent_m": 4.0})
    clf = FakeClassifier()
    dets = detect_obstacles(xyz, inten, 0, "l", lidar, VesselConfig(), None, StageClock(),
                            classifier=clf)
    assert len(dets) == 1
    assert clf.seen == [200]


def test_cluster_method_is_validated():
    with pytest.raises(ValidationError):
        ClusterConfig(method="kmeans")
    assert ClusterConfig().method == "grid"
