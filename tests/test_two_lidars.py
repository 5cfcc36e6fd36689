"""Two LiDARs (bow and mast) in one bundle: each cloud goes through its own mount into the
body frame, and the merged cloud gives one obstacle where both see it."""

from __future__ import annotations

import numpy as np

from edge.config import Mount, PerceptionConfig, StrategySpec, VesselConfig
from edge.messages import Bundle, PointCloud
from edge.strategy import StageClock
from plugins.strategies.lidar import LidarStrategy, LidarStrategyOptions

RNG = np.random.default_rng(5)
BOW = Mount(x=4.0, y=0.0, z=-2.0, yaw=0.0)
MAST = Mount(x=-1.0, y=0.5, z=-6.0, yaw=90.0, pitch=-5.0)  # looks to starboard, tilted


def box_points_body(centre, size, n):
    lo = np.asarray(centre) - np.asarray(size) / 2
    pts = lo + RNG.uniform(0, 1, (n, 3)) * np.asarray(size)
    face = RNG.integers(0, 2, n)
    pts[face == 0, 0] = lo[0]  # near face (towards the bow sensor)
    pts[face == 1, 1] = lo[1]  # port face (towards the mast sensor)
    return pts


def to_sensor(body_pts, mount: Mount) -> np.ndarray:
    return ((body_pts - mount.translation()) @ mount.rotation()).astype(np.float32)


def cloud(name, xyz):
    n = len(xyz)
    return PointCloud(name, 0, xyz, np.zeros(n, np.int64), np.full(n, 60, np.float32),
                      np.zeros(n, np.uint16), np.zeros(n, np.uint8))


def test_bow_and_mast_merge_into_one_obstacle_in_the_body_frame():
    body = box_points_body((30.0, 12.0, -1.0), (6.0, 2.5, 2.0), 1200)
    a, b = body[:700], body[700:]
    spec = StrategySpec("lidar", LidarStrategyOptions(), PerceptionConfig(), VesselConfig(),
                        {"bow": BOW, "mast": MAST})
    strategy = LidarStrategy(spec)
    bundle = Bundle(0, {"bow": cloud("bow", to_sensor(a, BOW)),
                        "mast": cloud("mast", to_sensor(b, MAST))}, None)
    dets = strategy.process(bundle, 0, StageClock())
    assert len(dets) == 1
    det = dets[0]
    np.testing.assert_allclose(det.position[:2], [30.0, 12.0], atol=0.3)
    assert det.n_points == 1200
    assert det.sensor == "bow+mast"


def test_a_wrong_mount_splits_the_obstacle():
    body = box_points_body((30.0, 12.0, -1.0), (6.0, 2.5, 2.0), 1200)
    a, b = body[:700], body[700:]
    wrong = {"bow": BOW, "mast": Mount(x=-1.0, y=0.5, z=-6.0, yaw=0.0)}  # yaw forgotten
    spec = StrategySpec("lidar", LidarStrategyOptions(), PerceptionConfig(), VesselConfig(),
                        wrong)
    bundle = Bundle(0, {"bow": cloud("bow", to_sensor(a, BOW)),
                        "mast": cloud("mast", to_sensor(b, MAST))}, None)
    assert len(LidarStrategy(spec).process(bundle, 0, StageClock())) == 2
