"""Camera rigs: a body point projected through ``rig.pose`` and ``rig.model`` lands on the pixel
of the image the driver delivers (rectified for a pair, undistorted or raw for mono)."""

from __future__ import annotations

import cv2
import numpy as np

from drivers.camera.options import CameraOptions
from edge.config import Mount
from edge.perception.camera_model import CameraModel, StereoCamera
from edge.perception.camera_rig import mono_rig, stereo_rig
from edge.perception.projection import FRD_TO_OPTICAL, project_points

K = np.array([[700.0, 0, 330], [0, 705.0, 236], [0, 0, 1]])
D = np.array([-0.12, 0.05, 0.001, -0.0005, 0.0])
MOUNT = Mount(x=2.0, y=0.3, z=-3.0, roll=1.0, pitch=-2.0, yaw=4.0)
POINTS = np.array([[40.0, -5.0, 1.0], [80.0, 12.0, 2.5], [25.0, 3.0, -1.0]])


def physical_pixels(points_body: np.ndarray, mount: Mount, k: np.ndarray, d: np.ndarray,
                    r_lr: np.ndarray | None = None, t_lr: np.ndarray | None = None) -> np.ndarray:
    """What the physical (left, or right with x_r = R x_l + T) camera sees, distorted."""
    r_cb, t_cb = mount.rotation(), mount.translation()
    opt = (FRD_TO_OPTICAL @ r_cb.T @ (points_body - t_cb).T).T
    if r_lr is not None:
        opt = (r_lr @ opt.T).T + t_lr
    uv, _ = cv2.projectPoints(opt, np.zeros(3), np.zeros(3), k, d)
    return uv.reshape(-1, 2)


def test_a_stereo_rig_projects_onto_the_rectified_left_image() -> None:
    r_lr = cv2.Rodrigues(np.array([0.004, -0.01, 0.003]))[0]
    t_lr = np.array([-0.6, 0.01, 0.004])
    pair = StereoCamera(CameraModel(K, D, 640, 480), CameraModel(K * [[1.01], [1], [1]], D,
                                                                 640, 480), R=r_lr, T=t_lr)
    rig = stereo_rig("st", MOUNT, pair)
    got = project_points(POINTS, rig.model, rig.pose)
    assert got.mask.all()
    # the rectified pixel of what the physical left camera sees: undistort with R1, P1
    raw = physical_pixels(POINTS, MOUNT, K, D)
    r = pair._rectify()
    want = cv2.undistortPoints(raw.reshape(-1, 1, 2), K, D, R=r["R1"], P=r["P1"]).reshape(-1, 2)
    np.testing.assert_allclose(got.uv, want, atol=0.05)
    # and the right image of a rectified pair sees it on the same row, shifted by f B / Z
    raw_r = physical_pixels(POINTS, MOUNT, pair.right.K, D, r_lr, t_lr)
    want_r = cv2.undistortPoints(raw_r.reshape(-1, 1, 2), pair.right.K, D, R=r["R2"],
                                 P=r["P2"]).reshape(-1, 2)
    np.testing.assert_allclose(want_r[:, 1], got.uv[:, 1], atol=0.05)
    disparity = got.uv[:, 0] - want_r[:, 0]
    np.testing.assert_allclose(disparity, rig.focal_px * rig.baseline_m / got.depth, rtol=2e-3)
    assert rig.streams == ("st/left", "st/right")


def test_mono_rigs_raw_and_undistorted() -> None:
    model = CameraModel(K, D, 640, 480)
    raw = mono_rig("eo", MOUNT, model)
    np.testing.assert_allclose(project_points(POINTS, raw.model, raw.pose).uv,
                               physical_pixels(POINTS, MOUNT, K, D), atol=0.01)
    und = mono_rig("eo", MOUNT, model, undistorted=True)
    assert not np.any(und.model.D)
    want = cv2.undistortPoints(physical_pixels(POINTS, MOUNT, K, D).reshape(-1, 1, 2), K, D,
                               P=K).reshape(-1, 2)
    np.testing.assert_allclose(project_points(POINTS, und.model, und.pose).uv, want, atol=0.05)


def test_the_camera_driver_builds_its_rig_from_its_calibration(tmp_path) -> None:
    path = tmp_path / "pair.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, val in (("K1", K), ("D1", D), ("K2", K), ("D2", D), ("R", np.eye(3)),
                     ("T", np.array([[-0.6], [0.0], [0.0]]))):
        fs.write(key, val)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.release()
    opts = CameraOptions(url="http://127.0.0.1:1/s", side_by_side=True, calibration=str(path),
                         width=1280, height=480)
    facts = opts.camera_facts()
    assert facts.stereo
    assert facts.calibrated
    assert facts.kind == "visual"
    rig = opts.camera_rig("stereo_bow", MOUNT)
    assert rig.is_stereo
    assert rig.model.size == (640, 480)
    np.testing.assert_allclose(rig.baseline_m, 0.6, rtol=1e-6)
    thermal = CameraOptions(url="http://127.0.0.1:1/t", mode="thermal16").camera_facts()
    assert thermal.kind == "thermal"
    assert not thermal.calibrated
    assert not thermal.stereo
