from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from edge.config import Mount
from edge.perception.camera_model import CameraModel
from edge.perception.projection import (
    FRD_TO_OPTICAL,
    body_to_optical,
    box_point_indices,
    box_range_azimuth,
    depth_channel_u8,
    project_points,
    sparse_depth_image,
)

K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
CAM = CameraModel(K, np.zeros(5), 640, 480)
MOUNT = Mount(x=1.0, y=0.0, z=-2.0)  # 1 m forward, 2 m up, looking ahead


def test_known_point_lands_on_hand_computed_pixel() -> None:
    # Body (21, 3, -2) is 20 m ahead, 3 m to starboard, level with the camera:
    # optical (3, 0, 20) -> u = 320 + 800 * 3 / 20 = 440, v = 240.
    # Body (11, -1, -1.5): optical (-1, 0.5, 10) -> (240, 280).
    pts = np.array([[21.0, 3.0, -2.0], [11.0, -1.0, -1.5]], np.float32)
    p = project_points(pts, CAM, MOUNT)
    assert p.mask.all()
    np.testing.assert_allclose(p.uv, [[440, 240], [240, 280]], atol=1e-3)
    np.testing.assert_allclose(p.depth, [20, 10], atol=1e-5)


def test_yawed_camera_looks_to_starboard() -> None:
    mount = Mount(x=1.0, y=0.0, z=0.0, yaw=90.0)
    # Body (1, 10, 1): 10 m to starboard and 1 m below the camera -> optical (0, 1, 10).
    p = project_points([[1.0, 10.0, 1.0], [11.0, 0.0, 0.0]], CAM, mount)
    np.testing.assert_allclose(p.uv[0], [320, 320], atol=1e-3)
    assert p.mask.tolist() == [True, False]  # the second point is dead ahead: out of view
    R, t = body_to_optical(mount)
    np.testing.assert_allclose(R @ [1.0, 10.0, 1.0] + t, [0, 1, 10], atol=1e-9)
    np.testing.assert_allclose(body_to_optical((np.eye(3), [0, 0, 0]))[0], FRD_TO_OPTICAL)


def test_points_behind_or_outside_are_masked() -> None:
    # (-19, -3, -2) is the mirror of the 440-px point through the camera: same u/v without
    # the depth test.
    pts = np.array([[21, 3, -2], [-19, -3, -2], [1.05, 0, -2], [21, 300, -2]], np.float32)
    p = project_points(pts, CAM, MOUNT)
    assert p.mask.tolist() == [True, False, False, False]
    assert p.depth[1] < 0


def test_distortion_round_trips_with_undistort_points() -> None:
    D = np.array([-0.25, 0.08, 0.001, -0.0015, -0.01])
    cam = CameraModel(K, D, 640, 480)
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(5, 50, 500), rng.uniform(-10, 10, 500),
                    rng.uniform(-5, 5, 500)], 1).astype(np.float32)
    p = project_points(pts, cam, MOUNT)
    ideal = project_points(pts, CAM, MOUNT)
    m = p.mask & ideal.mask
    assert m.sum() > 100
    und = cv2.undistortPoints(p.uv[m].reshape(-1, 1, 2).astype(np.float64), K, D, P=K)
    np.testing.assert_allclose(und.reshape(-1, 2), ideal.uv[m], atol=0.05)
    assert np.abs(p.uv[m] - ideal.uv[m]).max() > 5  # the distortion did something
    # Agrees with cv2.projectPoints on optical-frame points, and with CameraModel.project.
    R, t = body_to_optical(MOUNT)
    opt = pts[m] @ R.T + t
    np.testing.assert_allclose(cam.project(opt), p.uv[m], atol=1e-2)
    np.testing.assert_allclose(cam.undistort_pixels(p.uv[m]), ideal.uv[m], atol=0.05)


def test_distortion_fold_back_is_masked() -> None:
    # With k1 = -0.45 a ray at normalised radius 1.5 maps almost onto the image centre.
    cam = CameraModel(K, [-0.45, 0, 0, 0, 0], 640, 480)
    pts = np.array([[11.0, 15.0, -2.0], [11.0, 1.0, -2.0]], np.float32)  # radius 1.5, 0.1
    raw, _ = cv2.projectPoints(np.array([[1.5, 0.0, 1.0]]), np.zeros(3), np.zeros(3), K,
                               cam.D)
    assert 0 <= raw[0, 0, 0] < 640  # the naive projection would be in the image
    assert project_points(pts, cam, MOUNT).mask.tolist() == [False, True]


def test_sparse_depth_keeps_nearest_and_depth_channel_values() -> None:
    # Three points on the optical axis (same pixel) and one 25 m ahead off-axis.
    pts = np.array([[31, 0, -2], [21, 0, -2], [51, 0, -2], [26, 2.5, -2]], np.float32)
    p = project_points(pts, CAM, MOUNT)
    img = sparse_depth_image(p)
    assert img[240, 320] == pytest.approx(20.0)
    assert img[240, 400] == pytest.approx(25.0)  # u = 320 + 800 * 2.5 / 25
    assert np.count_nonzero(img) == 2
    ch = depth_channel_u8(img, d_max=100.0, kernel_px=1)
    assert ch[240, 320] == 204
    assert ch[240, 400] == 191
    assert np.count_nonzero(ch) == 2
    far = np.zeros((4, 4), np.float32)
    far[1, 1], far[2, 2], far[0, 3] = 100.0, 150.0, 50.0
    c = depth_channel_u8(far, d_max=100.0, kernel_px=1)
    assert c[1, 1] == 0
    assert c[2, 2] == 0
    assert c[0, 3] == 128
    dil = depth_channel_u8(img, d_max=100.0, kernel_px=30)
    assert dil[240, 320] == 204
    assert dil[226, 306] == 204
    assert dil[240, 400] == 191
    assert dil[240, 360] == 0
    assert dil[200, 320] == 0
    with pytest.raises(ValueError, match="d_max"):
        depth_channel_u8(img, d_max=0)


def test_box_points_and_late_fusion_range_azimuth() -> None:
    rng = np.random.default_rng(1)
    target = np.stack([rng.uniform(29, 31, 200), rng.uniform(9, 11, 200),
                       rng.uniform(-3, -1, 200)], 1)
    clutter = np.stack([rng.uniform(5, 60, 300), rng.uniform(-20, 0, 300),
                        rng.uniform(-4, 0, 300)], 1)
    behind = target * [-1, 1, 1]
    pts = np.concatenate([target, clutter, behind]).astype(np.float32)
    p = project_points(pts, CAM, MOUNT)
    tp = p.uv[:200]
    box = (tp[:, 0].min() - 1, tp[:, 1].min() - 1, tp[:, 0].max() + 1, tp[:, 1].max() + 1)
    idx = box_point_indices(p, box)
    assert set(range(200)) <= set(idx.tolist())
    assert not (idx >= 500).any()  # nothing from behind the camera
    br = box_range_azimuth(pts, idx[idx < 200])
    assert br.n_points == 200
    assert br.range_m == pytest.approx(math.hypot(30, 10), rel=0.02)
    assert br.azimuth_rad == pytest.approx(math.atan2(10, 30), abs=0.01)
    empty = box_range_azimuth(pts, np.array([], dtype=np.int64))
    assert empty.n_points == 0
    assert math.isnan(empty.range_m)
    assert box_point_indices(p, (0, 0, 1, 1)).size == 0


def test_projects_65k_points_vectorised() -> None:
    rng = np.random.default_rng(2)
    pts = rng.uniform(-50, 50, (65536, 3)).astype(np.float32)
    p = project_points(pts, CameraModel(K, [-0.1, 0.01, 0, 0, 0], 640, 480), MOUNT)
    assert p.uv.shape == (65536, 2)
    assert p.uv.dtype == np.float32
    assert 0 < p.mask.sum() < 65536
    assert (p.depth[p.mask] > 0).all()
