from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.perception.camera_model import (
    CalibrationError,
    CameraModel,
    StereoCamera,
    load_opencv_calibration,
    load_ros_camera_info,
    stereo_from_ros,
)

K1 = np.array([[810.0, 0, 322.5], [0, 805.0, 241.0], [0, 0, 1]])
K2 = np.array([[800.0, 0, 318.0], [0, 801.0, 238.5], [0, 0, 1]])
D1 = np.array([[-0.21, 0.05, 0.001, -0.0005, 0.0]])
D2 = np.array([[-0.19, 0.04, -0.0008, 0.0002, 0.0]])
R = cv2.Rodrigues(np.array([0.002, -0.01, 0.003]))[0]
T = np.array([[-0.30], [0.002], [0.001]])


def _write_fs(path: Path, **items: object) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in items.items():
        fs.write(k, v)
    fs.release()


def test_opencv_single_camera(tmp_path: Path) -> None:
    f = tmp_path / "cam.yaml"
    _write_fs(f, image_width=640, image_height=480, camera_matrix=K1, distortion_coefficients=D1)
    cam = load_opencv_calibration(f)
    assert isinstance(cam, CameraModel)
    np.testing.assert_allclose(cam.K, K1)
    np.testing.assert_allclose(cam.D, D1.ravel())
    assert cam.size == (640, 480)
    assert cam.fx == 810.0
    assert cam.cy == 241.0


def test_opencv_stereo_pair_and_rectification(tmp_path: Path) -> None:
    f = tmp_path / "stereo.yaml"
    _write_fs(f, image_width=640, image_height=480, K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T)
    st = load_opencv_calibration(f)
    assert isinstance(st, StereoCamera)
    np.testing.assert_allclose(st.R, R)
    np.testing.assert_allclose(st.T, T.ravel())
    assert st.baseline_m == pytest.approx(np.linalg.norm(T))
    assert st.rectified_baseline_m == pytest.approx(np.linalg.norm(T), rel=1e-6)
    assert st.P1[0, 0] == st.P2[0, 0] == st.rectified_focal_px
    # A world point seen by both cameras lands on the same row after rectification.
    X = np.array([[1.0, 0.5, 20.0], [-3.0, -1.0, 12.0]])
    uv_l, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K1, D1)
    uv_r, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, K2, D2)
    r = st._rectify()
    rl = cv2.undistortPoints(uv_l, K1, D1, R=r["R1"], P=r["P1"]).reshape(-1, 2)
    rr = cv2.undistortPoints(uv_r, K2, D2, R=r["R2"], P=r["P2"]).reshape(-1, 2)
    np.testing.assert_allclose(rl[:, 1], rr[:, 1], atol=1e-3)
    # and their disparity gives the depth back: Z = f B / d (in the rectified frame).
    z = st.rectified_focal_px * st.rectified_baseline_m / (rl[:, 0] - rr[:, 0])
    np.testing.assert_allclose(z, [20.0, 12.0], rtol=0.01)
    left = np.random.default_rng(0).integers(0, 255, (480, 640), dtype=np.uint8)
    lo, ro = st.rectify_pair(left, left)
    assert lo.shape == left.shape
    assert ro.dtype == np.uint8


def test_opencv_stereo_calib_sample_keys_and_size_argument(tmp_path: Path) -> None:
    f = tmp_path / "intrinsics_extrinsics.yml"
    _write_fs(f, M1=K1, D1=D1, M2=K2, D2=D2, R=cv2.Rodrigues(R)[0], T=T)
    with pytest.raises(CalibrationError, match=r"intrinsics_extrinsics\.yml.*image_width"):
        load_opencv_calibration(f)
    st = load_opencv_calibration(f, size=(640, 480))
    assert isinstance(st, StereoCamera)
    np.testing.assert_allclose(st.R, R, atol=1e-9)  # a Rodrigues vector is accepted
    np.testing.assert_allclose(st.left.K, K1)


def test_opencv_errors_name_file_and_key(tmp_path: Path) -> None:
    f = tmp_path / "half.yaml"
    _write_fs(f, image_width=640, image_height=480, K1=K1, D1=D1, K2=K2, D2=D2, R=R)
    with pytest.raises(CalibrationError, match=r"half\.yaml: missing key 'T'"):
        load_opencv_calibration(f)
    g = tmp_path / "nothing.yaml"
    _write_fs(g, image_width=640)
    with pytest.raises(CalibrationError, match=r"nothing\.yaml.*camera_matrix"):
        load_opencv_calibration(g)
    with pytest.raises(CalibrationError, match="no such calibration file"):
        load_opencv_calibration(tmp_path / "absent.yaml")
    bad = tmp_path / "garbage.yaml"
    bad.write_text("this: [is not: {opencv")
    with pytest.raises(CalibrationError, match=r"garbage\.yaml"):
        load_opencv_calibration(bad)


ROS_LEFT = """image_width: 640
image_height: 480
camera_name: left
camera_matrix:
  rows: 3
  cols: 3
  data: [{k}]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [{d}]
rectification_matrix:
  rows: 3
  cols: 3
  data: [{r}]
projection_matrix:
  rows: 3
  cols: 4
  data: [{p}]
"""


def _ros_text(k: np.ndarray, d: np.ndarray, r: np.ndarray, p: np.ndarray, name: str) -> str:
    def j(a: np.ndarray) -> str:
        return ", ".join(repr(float(x)) for x in np.asarray(a).ravel())

    return ROS_LEFT.format(k=j(k), d=j(d), r=j(r), p=j(p)).replace("left", name)


def test_ros_camera_info_and_stereo_recovery(tmp_path: Path) -> None:
    R1, R2, P1, P2, *_ = cv2.stereoRectify(K1, D1, K2, D2, (640, 480), R, T,
                                           flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    fl, fr = tmp_path / "left.yaml", tmp_path / "right.yaml"
    fl.write_text(_ros_text(K1, D1, R1, P1, "left"))
    fr.write_text(_ros_text(K2, D2, R2, P2, "right"))
    left, right = load_ros_camera_info(fl), load_ros_camera_info(fr)
    assert left.name == "left"
    assert right.size == (640, 480)
    np.testing.assert_allclose(left.K, K1)
    np.testing.assert_allclose(right.D, D2.ravel())
    assert right.P is not None
    assert right.P.shape == (3, 4)
    st = stereo_from_ros(left, right)
    np.testing.assert_allclose(st.R, R, atol=1e-9)
    np.testing.assert_allclose(st.T, T.ravel(), atol=1e-9)
    # Without rectification data, no stereo pair.
    mono = tmp_path / "mono.yaml"
    mono.write_text("\n".join(_ros_text(K1, D1, R1, P1, "mono").splitlines()[:12]) + "\n")
    with pytest.raises(CalibrationError, match="rectification_matrix"):
        stereo_from_ros(load_ros_camera_info(mono), right)


def test_ros_errors_name_file_and_key(tmp_path: Path) -> None:
    good = _ros_text(K1, D1, np.eye(3), np.hstack([K1, np.zeros((3, 1))]), "cam")
    f = tmp_path / "no_k.yaml"
    f.write_text(good.replace("camera_matrix:", "camera_matrx:"))
    with pytest.raises(CalibrationError, match=r"no_k\.yaml: missing key 'camera_matrix'"):
        load_ros_camera_info(f)
    g = tmp_path / "short_p.yaml"
    g.write_text(good.replace("cols: 4\n  data: [", "cols: 4\n  data: [1.0, "))
    with pytest.raises(CalibrationError, match=r"short_p\.yaml.*projection_matrix.*13"):
        load_ros_camera_info(g)
    h = tmp_path / "fisheye.yaml"
    h.write_text(good.replace("plumb_bob", "equidistant"))
    with pytest.raises(CalibrationError, match="equidistant"):
        load_ros_camera_info(h)
    with pytest.raises(CalibrationError, match="no such"):
        load_ros_camera_info(tmp_path / "absent.yaml")
    b = tmp_path / "bad.yaml"
    b.write_text("image_width: [unclosed")
    with pytest.raises(CalibrationError, match=r"bad\.yaml"):
        load_ros_camera_info(b)


def test_camera_model_validation() -> None:
    with pytest.raises(ValueError, match="positive"):
        CameraModel(K1, D1, 0, 480)
    cam = CameraModel(K1, D1, 640, 480)
    with pytest.raises(ValueError, match="image size"):
        StereoCamera(cam, CameraModel(K2, D2, 1280, 720), R=np.eye(3), T=[-0.3, 0, 0])
