"""Motion compensation against a synthetic trajectory (constant turn, roll, heave).

Static world points are "seen" by a sensor on the moving vessel: each point's sensor-frame
coordinates are computed exactly from the pose at its own time. Compensated to the
reference time they must equal the exact body-frame points of that instant; left alone they
smear a wall by the motion of the frame.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.config import Mount, PerceptionConfig, StrategySpec, VesselConfig
from edge.messages import Bundle, PointCloud
from edge.perception.camera_model import CameraModel
from edge.perception.motion import deskew, merge_to_body_at, relative_motion, to_time
from edge.perception.projection import project_points, project_points_at
from edge.strategy import StageClock
from plugins.strategies.lidar import LidarStrategy, LidarStrategyOptions

T0 = 1_750_000_000 * 1_000_000_000 + 123_456  # not on a whole millisecond
MS = 1_000_000
SPEED, TURN = 8.0, math.radians(6.0)  # 8 m/s turning 6 deg/s to starboard
ROLL, ROLL_HZ, HEAVE = math.radians(8.0), 0.15, 0.4
MOUNT = Mount(x=2.0, y=0.3, z=-2.5, yaw=5.0, pitch=-2.0, roll=1.0)


def _rot(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll) from the elementary rotations, (K, 3, 3)."""
    def elem(a: np.ndarray, i: int, j: int) -> np.ndarray:
        m = np.tile(np.eye(3), (len(a), 1, 1))
        m[:, i, i], m[:, j, j] = np.cos(a), np.cos(a)
        m[:, i, j], m[:, j, i] = -np.sin(a), np.sin(a)
        return m
    return elem(yaw, 0, 1) @ elem(pitch, 2, 0) @ elem(roll, 1, 2)


def truth(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body -> NED rotations and body-origin NED positions (absolute) at ``t_ns``."""
    s = (np.asarray(t_ns, dtype=np.int64) - T0) / 1e9 + 2.0  # 2 s into the roll cycle
    psi = TURN * s
    phase = 2 * math.pi * ROLL_HZ * s
    ned = np.stack([SPEED / TURN * np.sin(psi), SPEED / TURN * (1 - np.cos(psi)),
                    -HEAVE * np.sin(phase + 1.0)], axis=-1)
    return _rot(psi, 0.02 * np.cos(phase), ROLL * np.sin(phase)), ned


def poses(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The PoseFn contract: positions about an origin of the call's own choosing (here the
    first instant asked), so nothing may depend on absolute positions."""
    rot, ned = truth(t_ns)
    return rot, ned - ned[0]


def seen_by_sensor(world: np.ndarray, t_ns: np.ndarray, mount: Mount = MOUNT) -> np.ndarray:
    """Sensor-frame coordinates of static world points, each at its own time (float32)."""
    rot, ned = truth(t_ns)
    body = np.einsum("nji,nj->ni", rot, world - ned)  # R(t)^T (P - p(t))
    return ((body - mount.translation()) @ mount.rotation()).astype(np.float32)


def body_at(world: np.ndarray, t_ref: int) -> np.ndarray:
    rot, ned = truth(np.array([t_ref]))
    return (world - ned[0]) @ rot[0]


def world_of(body: np.ndarray, t_ref: int) -> np.ndarray:
    """World (NED) points of points given in the body frame at ``t_ref``."""
    rot, ned = truth(np.array([t_ref]))
    return ned[0] + body @ rot[0].T


def wall(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A quay wall 30 m dead ahead at T0 (40 m wide, 5 m high) as a head spinning from the
    bow sees it: starboard half at the start of the frame, port half at its end, 100 ms
    later. (world points, times in scan order)."""
    y = rng.uniform(-20.0, 20.0, n)
    world = world_of(np.column_stack([np.full(n, 30.0), y, rng.uniform(-5.0, 0.0, n)]), T0)
    turn = np.mod(np.arctan2(y, 30.0), 2 * math.pi) / (2 * math.pi)
    t = T0 + (turn * 100 * MS).astype(np.int64)
    order = np.argsort(t, kind="stable")
    return world[order], t[order]


def test_compensated_points_equal_the_exact_transform_within_a_millimetre():
    rng = np.random.default_rng(1)
    n = 20_000
    world = world_of(rng.uniform([-50, -50, -8], [50, 50, 1], (n, 3)), T0)  # all around
    t = T0 + np.sort(rng.integers(0, 100 * MS, n))
    xyz = seen_by_sensor(world, t)
    for t_ref in (T0, T0 + 50 * MS, T0 + 130 * MS):  # first point, mid-frame, another LiDAR's
        got = deskew(xyz, t, t_ref, poses, MOUNT)
        assert got.dtype == np.float32
        assert got.shape == (n, 3)
        err = np.linalg.norm(got - body_at(world, t_ref), axis=1)
        assert err.max() < 1e-3, err.max()


def test_a_moving_platform_smears_a_wall_unless_compensated():
    world, t = wall(8000, np.random.default_rng(2))
    xyz = seen_by_sensor(world, t)

    def thickness(body: np.ndarray) -> float:  # RMS distance from the best-fit plane
        c = body - body.mean(axis=0)
        return float(np.linalg.svd(c, full_matrices=False)[1][-1] / math.sqrt(len(c)))

    mount_only = xyz @ MOUNT.rotation().T + MOUNT.translation()
    fixed = deskew(xyz, t, T0, poses, MOUNT)
    exact = body_at(world, T0)
    assert thickness(mount_only) > 0.15  # a step at the seam: 0.8 m run, 0.6 deg turned
    assert thickness(fixed) < 0.002  # a plane again, the truth's own
    assert np.abs(mount_only - exact).max() > 0.5
    assert np.abs(fixed - exact).max() < 1e-3


def test_the_order_of_the_points_does_not_matter():
    world, t = wall(6000, np.random.default_rng(3))
    xyz = seen_by_sensor(world, t)
    ref = deskew(xyz, t, T0, poses, MOUNT)
    # a dual-return stream interleaves blocks of equal time; a merged stream is any order
    perm = np.random.default_rng(4).permutation(len(t))
    # (points in time order take the knot path, any other order the bins: within 1 mm)
    np.testing.assert_allclose(deskew(xyz[perm], t[perm], T0, poses, MOUNT), ref[perm],
                               atol=1e-3)
    pairs = np.arange(len(t)).reshape(-1, 2)[:, ::-1].ravel()
    np.testing.assert_allclose(deskew(xyz[pairs], t[pairs], T0, poses, MOUNT), ref[pairs],
                               atol=1e-3)


def test_a_corrupt_point_time_is_clipped_and_the_rest_stay_right():
    world, t = wall(4000, np.random.default_rng(5))
    xyz = seen_by_sensor(world, t)
    t_bad = t.copy()
    t_bad[17] = 0  # 1970: a glitch in one packet
    t_bad[18] = np.iinfo(np.int64).max
    got = deskew(xyz, t_bad, T0, poses, MOUNT)
    assert np.isfinite(got).all()
    good = np.ones(len(t), bool)
    good[[17, 18]] = False
    err = np.linalg.norm(got[good] - body_at(world, T0)[good], axis=1)
    assert err.max() < 0.01  # coarser bins (2 s / 4096) for this frame, never a crash


def test_pose_answers_that_cannot_be_used_are_clear_errors():
    xyz = np.zeros((5, 3), np.float32)
    t = T0 + np.arange(5) * MS

    def wrong_shape(tt):
        return np.zeros((len(tt), 3)), np.zeros((len(tt), 3))

    def not_finite(tt):
        rot, ned = poses(tt)
        ned[1, 0] = np.nan
        return rot, ned

    def no_fix(tt):
        raise ValueError("no position fix yet")

    with pytest.raises(ValueError, match="shapes"):
        deskew(xyz, t, T0, wrong_shape)
    with pytest.raises(ValueError, match="non-finite"):
        deskew(xyz, t, T0, not_finite)
    with pytest.raises(ValueError, match="rotations, positions"):
        deskew(xyz, t, T0, lambda tt: None)
    with pytest.raises(ValueError, match="no position fix"):
        deskew(xyz, t, T0, no_fix)
    with pytest.raises(ValueError, match="5 points but 4 times"):
        deskew(xyz, t[:4], T0, poses)
    assert deskew(np.empty((0, 3), np.float32), np.empty(0, np.int64), T0, poses).shape \
        == (0, 3)


def test_relative_motion_is_the_identity_at_the_same_instant_and_inverts():
    a, c = relative_motion(poses, [T0 + 40 * MS], T0 + 40 * MS)
    np.testing.assert_allclose(a[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(c[0], 0.0, atol=1e-9)
    a1, c1 = relative_motion(poses, [T0], T0 + 90 * MS)
    a2, c2 = relative_motion(poses, [T0 + 90 * MS], T0)
    x = np.array([30.0, -4.0, 1.0])
    np.testing.assert_allclose(a2[0] @ (a1[0] @ x + c1[0]) + c2[0], x, atol=1e-9)
    pts = np.array([[10.0, 2.0, -1.0], [-3.0, 40.0, 0.5]], np.float32)
    at_ref = deskew(pts, np.full(2, T0 + 7 * MS), T0 + 7 * MS, poses, MOUNT)  # one bin
    np.testing.assert_allclose(at_ref, pts @ MOUNT.rotation().T + MOUNT.translation(),
                               atol=1e-5)


def cloud(name: str, xyz: np.ndarray, t: np.ndarray) -> PointCloud:
    n = len(xyz)
    return PointCloud(name, int(t.min()), xyz.astype(np.float32), t.astype(np.int64),
                      np.full(n, 60, np.float32), np.zeros(n, np.uint16),
                      np.zeros(n, np.uint8))


def test_two_lidars_are_brought_to_the_bundle_time_before_they_are_merged():
    rng = np.random.default_rng(6)
    mast = Mount(x=-1.0, y=0.5, z=-6.0, yaw=90.0, pitch=-5.0)
    world, t = wall(3000, rng)
    t_mast = t + 70 * MS  # the mast LiDAR's frame started 70 ms later
    clouds = [cloud("bow", seen_by_sensor(world, t), t),
              cloud("mast", seen_by_sensor(world, t_mast, mast), t_mast)]
    xyz, inten = merge_to_body_at(clouds, {"bow": MOUNT, "mast": mast}, T0, poses)
    exact = body_at(world, T0)
    assert len(xyz) == len(inten) == 6000
    assert np.abs(xyz[:3000] - exact).max() < 1e-3
    assert np.abs(xyz[3000:] - exact).max() < 1e-3  # one wall, not two 0.6 m apart


def static_box(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 6 x 3 x 2 m box 30 m off the starboard bow, points on every face, seen over 10 ms
    at 50 ms into the frame: (world points, times, centre in NED)."""
    centre = np.array([26.0, 15.0, -1.0])
    size = np.array([6.0, 3.0, 2.0])
    pts = rng.uniform(-0.5, 0.5, (3000, 3))
    axis = rng.integers(0, 3, 3000)
    pts[np.arange(3000), axis] = np.sign(pts[np.arange(3000), axis]) * 0.5
    t = T0 + 45 * MS + np.sort(rng.integers(0, 10 * MS, 3000))
    return world_of(centre + pts * size, T0), t, world_of(centre[None], T0)[0]


def strategy(**opts: object) -> LidarStrategy:
    spec = StrategySpec("lidar", LidarStrategyOptions(classify=False, **opts),
                        PerceptionConfig(), VesselConfig(), {"bow": MOUNT})
    return LidarStrategy(spec)


def test_the_lidar_strategy_deskews_when_the_bundle_has_poses():
    world, t, _ = static_box(np.random.default_rng(7))
    b = Bundle(T0, {"bow": cloud("bow", seen_by_sensor(world, t), t)}, None, poses=poses)
    # the same points as a snapshot at T0, the time the detection is for
    t_frozen = np.full_like(t, T0)
    frozen = Bundle(T0, {"bow": cloud("bow", seen_by_sensor(world, t_frozen), t_frozen)},
                    None)

    def run(s: LidarStrategy, bundle: Bundle) -> tuple[np.ndarray, set[str]]:
        clock = StageClock()
        dets = s.process(bundle, 0, clock)
        assert len(dets) == 1
        return dets[0].centroid, set(clock.costs)

    want, _ = run(strategy(), frozen)
    got, stages = run(strategy(), b)
    assert "deskew" in stages
    assert "to_body" not in stages
    assert np.linalg.norm(got - want) < 0.01
    off, stages = run(strategy(motion_compensation=False), b)
    assert "to_body" in stages
    assert "deskew" not in stages
    assert np.linalg.norm(off - want) > 0.25  # 0.4 m run and 0.3 deg turned in 50 ms
    no_nav = Bundle(T0, b.clouds, None)
    assert "to_body" in run(strategy(), no_nav)[1]


def test_the_lidar_strategy_falls_back_to_the_mounts_when_poses_fail():
    world, t, _ = static_box(np.random.default_rng(8))

    def no_fix(tt):
        raise ValueError("no position fix yet")

    s = strategy()
    b = Bundle(T0, {"bow": cloud("bow", seen_by_sensor(world, t), t)}, None, poses=no_fix)
    clock = StageClock()
    assert len(s.process(b, 0, clock)) == 1  # the frame is not lost
    assert "to_body" in clock.costs
    assert s.deskew_failures == 1


def test_camera_projection_uses_the_pose_at_the_image_time():
    cam = CameraModel(np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]]), np.zeros(5),
                      640, 480)
    cam_mount = Mount(x=2.4, z=-3.1)
    rng = np.random.default_rng(9)
    world = world_of(rng.uniform([25, -8, -4], [40, 8, 0], (500, 3)), T0)
    t_ref, t_img = T0, T0 + 40 * MS  # the camera fired 40 ms after the LiDAR reference
    at_ref = body_at(world, t_ref).astype(np.float32)
    want = project_points(body_at(world, t_img), cam, cam_mount)
    moved = to_time(at_ref, t_ref, t_img, poses)
    assert np.abs(moved - body_at(world, t_img)).max() < 1e-3
    got = project_points_at(at_ref, t_ref, cam, cam_mount, t_img, poses)
    both = got.mask & want.mask
    assert both.sum() > 400
    assert np.abs(got.uv[both] - want.uv[both]).max() < 0.05  # pixels
    stale = project_points_at(at_ref, t_ref, cam, cam_mount, t_img, None)  # no poses
    assert np.abs(stale.uv[both] - want.uv[both]).max() > 5.0  # 0.3 deg of roll alone is 4 px
