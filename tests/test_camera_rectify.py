"""Rectification and undistortion inside the camera driver, from OpenCV and ROS files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from drivers.camera.decoder import CameraDecoder
from drivers.camera.options import CameraOptions
from drivers.camera.rectify import Rectifier, load_calibration, rectifier_for
from edge.perception.camera_model import CalibrationError, CameraModel, StereoCamera
from tests.camera_stream import jpeg, png

W, H = 320, 240
K1 = np.array([[300.0, 0, 161.0], [0, 301.0, 119.0], [0, 0, 1]])
K2 = np.array([[298.0, 0, 158.0], [0, 299.0, 121.0], [0, 0, 1]])
D1 = np.array([[-0.25, 0.07, 0.001, -0.0005, 0.0]])
D2 = np.array([[-0.22, 0.05, -0.0008, 0.0002, 0.0]])
R = cv2.Rodrigues(np.array([0.003, -0.012, 0.002]))[0]
T = np.array([[-0.25], [0.001], [0.002]])


def write_fs(path: Path, **items: object) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in items.items():
        fs.write(k, v)
    fs.release()
    return path


def stereo_yaml(tmp: Path, w: int = W, h: int = H) -> Path:
    return write_fs(tmp / "stereo.yaml", image_width=w, image_height=h, K1=K1, D1=D1, K2=K2,
                    D2=D2, R=R, T=T)


def ros_yaml(path: Path, K: np.ndarray, D: np.ndarray, Rr: np.ndarray | None = None,
             P: np.ndarray | None = None) -> Path:
    doc = {"image_width": W, "image_height": H, "camera_name": path.stem,
           "distortion_model": "plumb_bob",
           "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()},
           "distortion_coefficients": {"rows": 1, "cols": 5, "data": D.ravel().tolist()}}
    if Rr is not None and P is not None:
        doc["rectification_matrix"] = {"rows": 3, "cols": 3, "data": Rr.ravel().tolist()}
        doc["projection_matrix"] = {"rows": 3, "cols": 4, "data": P.ravel().tolist()}
    path.write_text(yaml.safe_dump(doc))
    return path


def texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (H // 8, W // 8, 3), dtype=np.uint8)
    return cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)


def distort(ideal: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """What a lens with ``D`` makes of the ideal (pinhole ``K``) image."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, K, D, P=K).reshape(H, W, 2)
    return cv2.remap(ideal, und[..., 0], und[..., 1], cv2.INTER_LINEAR)


def test_format_is_told_by_content(tmp_path: Path) -> None:
    st = load_calibration(stereo_yaml(tmp_path))
    assert isinstance(st, StereoCamera)
    mono = load_calibration(ros_yaml(tmp_path / "cam.yaml", K1, D1))
    assert isinstance(mono, CameraModel)
    np.testing.assert_allclose(mono.K, K1)
    with pytest.raises(CalibrationError, match="no such calibration file"):
        load_calibration(tmp_path / "nope.yaml")


def test_side_by_side_frames_are_rectified_with_maps_built_once(tmp_path: Path) -> None:
    o = CameraOptions(url="http://127.0.0.1:1/", side_by_side=True,
                      calibration=str(stereo_yaml(tmp_path)))
    rect = rectifier_for("stereo", o)
    assert rect is not None
    assert rect.stereo is not None
    maps = rect.stereo._rect["map1"]
    left, right = texture(1), texture(2)
    dec = CameraDecoder("stereo", o, rect)
    msgs = dec.feed("frames", png(np.concatenate([left, right], 1)), 123)
    assert [m.sensor for m in msgs] == ["stereo/left", "stereo/right"]  # type: ignore[union-attr]
    want_l, want_r = rect.stereo.rectify_pair(left, right)
    np.testing.assert_array_equal(msgs[0].image, want_l)  # type: ignore[union-attr]
    np.testing.assert_array_equal(msgs[1].image, want_r)  # type: ignore[union-attr]
    assert not np.array_equal(msgs[0].image, left)  # type: ignore[union-attr]
    assert rect.stereo._rect["map1"] is maps
    d = rect.describe()
    assert d["rectified"]
    assert d["baseline_m"] == pytest.approx(0.25, rel=0.01)


def test_mono_undistort_restores_the_pinhole_image(tmp_path: Path) -> None:
    ideal = texture(3)
    seen = distort(ideal, K1, D1)
    cal = write_fs(tmp_path / "mono.yaml", image_width=W, image_height=H, camera_matrix=K1,
                   distortion_coefficients=D1)
    o = CameraOptions(url="http://127.0.0.1:1/", calibration=str(cal), undistort=True)
    rect = rectifier_for("cam", o)
    assert rect is not None
    (frame,) = CameraDecoder("cam", o, rect).feed("frames", png(seen), 1)
    inner = (slice(40, H - 40), slice(50, W - 50))
    err_after = np.abs(frame.image[inner].astype(int) - ideal[inner]).mean()  # type: ignore[union-attr]
    err_before = np.abs(seen[inner].astype(int) - ideal[inner]).mean()
    assert err_after < 3.0
    assert err_before > 3 * err_after
    # without undistort the calibration is not applied
    assert rectifier_for("cam", CameraOptions(url="http://127.0.0.1:1/",
                                              calibration=str(cal))) is None


def test_two_ros_camera_infos_make_a_stereo_rectifier(tmp_path: Path) -> None:
    ref = StereoCamera(CameraModel(K1, D1, W, H), CameraModel(K2, D2, W, H), R=R, T=T)
    r = ref._rectify()
    lp = ros_yaml(tmp_path / "left.yaml", K1, D1, r["R1"], r["P1"])
    rp = ros_yaml(tmp_path / "right.yaml", K2, D2, r["R2"], r["P2"])
    o = CameraOptions(url="http://127.0.0.1:1/", right={"url": "http://127.0.0.1:2/"},
                      calibration_left=str(lp), calibration_right=str(rp))
    rect = rectifier_for("st", o)
    assert rect is not None
    assert rect.stereo is not None
    np.testing.assert_allclose(rect.stereo.R, R, atol=1e-6)
    np.testing.assert_allclose(rect.stereo.T, T.ravel(), atol=1e-6)
    assert rect.stereo.rectified_baseline_m == pytest.approx(ref.rectified_baseline_m, rel=1e-6)


def test_calibration_mismatches(tmp_path: Path) -> None:
    st = str(stereo_yaml(tmp_path))
    with pytest.raises(CalibrationError, match="stereo pair but the camera is mono"):
        rectifier_for("cam", CameraOptions(url="http://127.0.0.1:1/", calibration=st))
    mono = str(write_fs(tmp_path / "m.yaml", image_width=W, image_height=H, camera_matrix=K1,
                        distortion_coefficients=D1))
    with pytest.raises(CalibrationError, match="holds one camera"):
        rectifier_for("cam", CameraOptions(url="http://127.0.0.1:1/", side_by_side=True,
                                           calibration=mono))
    with pytest.raises(CalibrationError, match=r"320x240 images but width/height give 640x480"):
        rectifier_for("cam", CameraOptions(url="http://127.0.0.1:1/", side_by_side=True,
                                           width=1280, height=480, calibration=st))
    with pytest.raises(CalibrationError, match="right.width/height"):
        rectifier_for("cam", CameraOptions(url="http://127.0.0.1:1/", calibration=st,
                                           right={"url": "http://127.0.0.1:2/", "width": 640,
                                                  "height": 480}))


def test_frames_of_another_size_than_the_calibration_are_counted(tmp_path: Path) -> None:
    o = CameraOptions(url="http://127.0.0.1:1/", side_by_side=True,
                      calibration=str(stereo_yaml(tmp_path)))
    dec = CameraDecoder("st", o, rectifier_for("st", o))
    big = np.zeros((480, 1280, 3), np.uint8)
    assert dec.feed("frames", jpeg(big), 1) == []
    assert dec.feed("frames", jpeg(big), 2) == []
    assert dec.counters["calibration_size_mismatch"] == 2
    assert dec.problem is not None
    assert "320x240" in dec.problem
    assert "640x480" in dec.problem


def test_option_checks_for_calibration() -> None:
    with pytest.raises(ValueError, match="not both"):
        CameraOptions(url="http://127.0.0.1:1/", side_by_side=True, calibration="a",
                      calibration_left="b", calibration_right="c")
    with pytest.raises(ValueError, match="go together"):
        CameraOptions(url="http://127.0.0.1:1/", side_by_side=True, calibration_left="b")
    with pytest.raises(ValueError, match="for a stereo pair"):
        CameraOptions(url="http://127.0.0.1:1/", calibration_left="b", calibration_right="c")
    with pytest.raises(ValueError, match="'undistort' needs 'calibration'"):
        CameraOptions(url="http://127.0.0.1:1/", undistort=True)
    with pytest.raises(ValueError, match="is for a mono camera"):
        CameraOptions(url="http://127.0.0.1:1/", side_by_side=True, calibration="a",
                      undistort=True)
    with pytest.raises(ValueError, match="exactly one of"):
        Rectifier()
