"""The first LiDAR pipeline's stages on hand-made clouds with known answers."""

from __future__ import annotations

import numpy as np

from edge.config import LidarPerceptionConfig, VesselConfig
from edge.perception.filters import box_mask, range_mask, water_mask
from edge.perception.grid_clusters import grid_labels
from edge.perception.lidar_pipeline import detect_obstacles
from edge.perception.obstacles import measure_cluster
from edge.perception.voxel import voxel_downsample
from edge.strategy import StageClock

RNG = np.random.default_rng(7)


def box_surface(centre, size, n=2000, yaw=0.0):
    """Points on the vertical faces of a box, FRD, centre (x, y, z)."""
    lx, ly, lz = size
    u = RNG.uniform(-0.5, 0.5, (n, 3)) * np.array(size)
    face = RNG.integers(0, 4, n)
    u[face == 0, 0] = lx / 2
    u[face == 1, 0] = -lx / 2
    u[face == 2, 1] = ly / 2
    u[face == 3, 1] = -ly / 2
    c, s = np.cos(yaw), np.sin(yaw)
    xy = u[:, :2] @ np.array([[c, s], [-s, c]])
    return (np.c_[xy, u[:, 2]] + np.asarray(centre)).astype(np.float32)


def test_voxel_centroids_and_counts():
    xyz = np.array([[0.01, 0.01, 0.01], [0.03, 0.05, 0.07], [1.05, 0, 0]], np.float32)
    v = voxel_downsample(xyz, np.array([10, 20, 30], np.float32), 0.2)
    order = np.argsort(v.xyz[:, 0])
    assert v.count[order].tolist() == [2, 1]
    np.testing.assert_allclose(v.xyz[order][0], [0.02, 0.03, 0.04], atol=1e-6)
    np.testing.assert_allclose(v.intensity[order], [15, 30])
    assert v.inverse[0] == v.inverse[1] != v.inverse[2]


def test_voxel_size_zero_is_identity():
    xyz = RNG.normal(size=(50, 3)).astype(np.float32)
    v = voxel_downsample(xyz, np.ones(50, np.float32), 0.0)
    assert v.xyz.shape == (50, 3)
    assert (v.count == 1).all()


def test_two_boxes_three_metres_apart_give_two_clusters():
    a = box_surface((20, 0, -1), (4, 2, 2))
    b = box_surface((20, 5 + 2, -1), (4, 2, 2))  # 3 m gap between the faces
    xyz = np.concatenate([a, b])
    labels = grid_labels(xyz[:, :2], 1.0, min_points=5)
    assert labels.max() == 1
    assert len(set(labels[: len(a)])) == 1
    assert len(set(labels[len(a):])) == 1
    assert labels[0] != labels[-1]


def test_small_clusters_are_dropped_by_weighted_count():
    xy = np.array([[0, 0], [0.2, 0.1], [50, 50]], np.float32)
    labels = grid_labels(xy, 1.0, weights=np.array([3, 3, 5]), min_points=5)
    assert labels.tolist() == [0, 0, 1]
    labels = grid_labels(xy, 1.0, weights=np.array([1, 1, 4]), min_points=5)
    assert labels.tolist() == [-1, -1, -1]


def test_box_measurement_recovers_centre_and_extent_from_l_shaped_view():
    yaw = np.radians(30)
    pts = box_surface((40, 10, -1.5), (8, 3, 3), n=4000, yaw=yaw)
    # keep only the faces seen from the origin (an L-shaped view)
    c, s = np.cos(yaw), np.sin(yaw)
    local = (pts[:, :2] - [40, 10]) @ np.array([[c, -s], [s, c]])
    seen = (local[:, 0] < -3.99) | (local[:, 1] < -1.49)
    shape = measure_cluster(pts[seen])
    np.testing.assert_allclose(shape.centre[:2], [40, 10], atol=0.3)
    np.testing.assert_allclose(shape.extent, [8, 3, 3], atol=0.3)
    assert abs(np.degrees(shape.heading_rad) - 30.0) < 1.5  # the long axis, to starboard
    assert np.linalg.norm(shape.centroid[:2] - [40, 10]) > 0.5  # the centroid is biased
    assert np.hypot(*shape.nearest[:2]) <= np.hypot(*pts[seen][:, :2].T).min() + 1e-6


def test_water_plane_removed_and_low_buoy_kept():
    n = 3000
    water = np.c_[RNG.uniform(5, 80, n), RNG.uniform(-30, 30, n),
                  RNG.normal(0, 0.15, n)].astype(np.float32)
    water_i = RNG.uniform(0, 9, n).astype(np.float32)
    buoy = np.c_[RNG.normal(30, 0.3, 300), RNG.normal(5, 0.3, 300),
                 RNG.uniform(-1.2, 0.2, 300)].astype(np.float32)
    buoy_i = RNG.uniform(40, 90, 300).astype(np.float32)
    xyz, inten = np.concatenate([water, buoy]), np.concatenate([water_i, buoy_i])
    m = water_mask(xyz, inten, 0.0, 0.6, 10.0, 1.0)
    assert m[:n].mean() > 0.99
    assert not m[n:].any()


def test_water_filter_follows_roll():
    # With 10 degrees of roll the sea is not z = 0 in the body frame.
    roll = np.radians(10)
    y = np.linspace(-20, 20, 41)
    sea_level_body = np.c_[np.full_like(y, 10), y, -np.tan(roll) * y].astype(np.float32)
    weak = np.full(len(y), 2, np.float32)
    assert not water_mask(sea_level_body, weak, 0.0, 0.3, 10, 1.0).all()
    assert water_mask(sea_level_body, weak, 0.0, 0.3, 10, 1.0, roll_rad=roll).all()


def test_range_and_hull_masks():
    xyz = np.array([[0.5, 0, 0], [10, 0, 0], [300, 0, 0], [1, 0.5, -1]], np.float32)
    assert range_mask(xyz, 1.0, 200.0).tolist() == [False, True, False, True]
    assert box_mask(xyz, (-2, -1, -2), (2, 1, 0.5)).tolist() == [True, False, False, True]


def test_pipeline_finds_boxes_and_ignores_water_and_hull():
    boat = box_surface((40, -10, -1), (6, 2.5, 2))
    buoy = np.c_[RNG.normal(25, 0.3, 200), RNG.normal(8, 0.3, 200),
                 RNG.uniform(-1.5, 0.1, 200)]
    hull = RNG.uniform([-4, -1.5, -2], [2, 1.5, 0], (500, 3))
    water = np.c_[RNG.uniform(5, 80, 2000), RNG.uniform(-30, 30, 2000), RNG.normal(0, .1, 2000)]
    xyz = np.concatenate([boat, buoy, hull, water]).astype(np.float32)
    inten = np.r_[np.full(len(boat) + 200 + 500, 60.0), RNG.uniform(0, 8, 2000)].astype(np.float32)
    cfg = LidarPerceptionConfig(min_range_m=1.0)
    vessel = VesselConfig(hull_box={"min": (-5, -2, -3), "max": (3, 2, 0.5)})
    clock = StageClock()
    dets = detect_obstacles(xyz, inten, 0, "l", cfg, vessel, None, clock)
    pos = sorted((d.position[:2].tolist() for d in dets), key=lambda p: p[0])
    assert len(pos) == 2
    np.testing.assert_allclose(pos[0], [25, 8], atol=0.5)
    np.testing.assert_allclose(pos[1], [40, -10], atol=0.5)
    assert {"filter", "voxel", "cluster", "measure"} <= set(clock.costs)


def test_a_hull_seen_broadside_is_placed_half_a_beam_behind_its_face():
    # only the port face of a 30 m x 5 m hull centred 100 m to starboard is visible
    face = np.c_[RNG.uniform(-15, 15, 600), np.full(600, 100 - 2.5), RNG.uniform(-4, 0, 600)]
    shape = measure_cluster(face.astype(np.float32))
    assert abs(shape.extent[0] - 30) < 0.5
    np.testing.assert_allclose(shape.centre[:2], [0, 100 - 2.5 + 0.15 * 30 / 2], atol=0.3)
