"""Pinhole cameras with OpenCV distortion, stereo rectification, and calibration file loaders.

Two calibration formats are read: OpenCV's ``cv2.FileStorage`` YAML (``camera_matrix`` /
``distortion_coefficients`` for one camera; ``K1``/``D1``/``K2``/``D2``/``R``/``T`` (or
``M1``/``M2``, as OpenCV's stereo_calib sample writes) for a pair) and ROS ``camera_info`` YAML.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import yaml

from edge.errors import EdgeError


class CalibrationError(EdgeError):
    """A calibration file that cannot be read or lacks a key; the message names both."""


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics ``K`` (3x3), distortion ``D`` (OpenCV order k1 k2 p1 p2 [k3 ...]), image size.

    ``R_rect`` and ``P`` are the ROS rectification and projection matrices when known.
    """

    K: np.ndarray
    D: np.ndarray
    width: int
    height: int
    name: str = "camera"
    R_rect: np.ndarray | None = None
    P: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "D", np.asarray(self.D, dtype=np.float64).ravel())
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera {self.name!r}: image size must be positive")

    @property
    def size(self) -> tuple[int, int]:
        """(width, height), as OpenCV wants it."""
        return (self.width, self.height)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def project(self, points_optical: npt.ArrayLike) -> np.ndarray:
        """Optical-frame points (N, 3), z > 0, to distorted pixel coordinates (N, 2)."""
        pts = np.asarray(points_optical, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros((0, 2))
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.D)
        out: np.ndarray = uv.reshape(-1, 2)
        return out

    def undistort_pixels(self, uv: npt.ArrayLike) -> np.ndarray:
        """Distorted pixels (N, 2) to ideal (undistorted) pixels with the same ``K``."""
        pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        out: np.ndarray = cv2.undistortPoints(pts, self.K, self.D, P=self.K).reshape(-1, 2)
        return out


@dataclass
class StereoCamera:
    """A calibrated pair: ``x_right = R @ x_left + T`` (OpenCV stereoCalibrate convention)."""

    left: CameraModel
    right: CameraModel
    R: np.ndarray
    T: np.ndarray
    alpha: float = 0.0  # stereoRectify's free scaling: 0 = only valid pixels, 1 = all pixels
    _rect: dict[str, Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.T = np.asarray(self.T, dtype=np.float64).reshape(3)
        if self.left.size != self.right.size:
            raise ValueError("stereo cameras must share one image size")

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))

    def _rectify(self) -> dict[str, Any]:
        if not self._rect:
            R1, R2, P1, P2, Q, roi1, roi2 = cv2.stereoRectify(
                self.left.K, self.left.D, self.right.K, self.right.D, self.left.size,
                self.R, self.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=self.alpha)
            m1 = cv2.initUndistortRectifyMap(self.left.K, self.left.D, R1, P1,
                                             self.left.size, cv2.CV_16SC2)
            m2 = cv2.initUndistortRectifyMap(self.right.K, self.right.D, R2, P2,
                                             self.right.size, cv2.CV_16SC2)
            self._rect = {"R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q,
                          "roi1": roi1, "roi2": roi2, "map1": m1, "map2": m2}
        return self._rect

    @property
    def P1(self) -> np.ndarray:
        """Rectified left projection matrix (3x4)."""
        out: np.ndarray = self._rectify()["P1"]
        return out

    @property
    def P2(self) -> np.ndarray:
        out: np.ndarray = self._rectify()["P2"]
        return out

    @property
    def Q(self) -> np.ndarray:
        out: np.ndarray = self._rectify()["Q"]
        return out

    @property
    def rectified_focal_px(self) -> float:
        return float(self.P1[0, 0])

    @property
    def rectified_baseline_m(self) -> float:
        """B from the rectified projection: ``P2[0, 3] = -f B``."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    def rectify_pair(self, left_img: np.ndarray, right_img: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        r = self._rectify()
        lo = cv2.remap(left_img, r["map1"][0], r["map1"][1], cv2.INTER_LINEAR)
        ro = cv2.remap(right_img, r["map2"][0], r["map2"][1], cv2.INTER_LINEAR)
        return lo, ro


# --------------------------------------------------------------------------- loaders


def _fs_opt(fs: cv2.FileStorage, key: str, path: str) -> np.ndarray | None:
    node = fs.getNode(key)
    if node.empty() or node.isNone():
        return None
    if node.isInt() or node.isReal():
        return np.array([node.real()])
    m = node.mat()
    if m is None:
        raise CalibrationError(f"{path}: key {key!r} is not a matrix")
    return np.asarray(m, dtype=np.float64)


def _fs_mat(fs: cv2.FileStorage, key: str, path: str) -> np.ndarray:
    m = _fs_opt(fs, key, path)
    if m is None:
        raise CalibrationError(f"{path}: missing key {key!r}")
    return m


def _fs_size(fs: cv2.FileStorage, path: str, size: tuple[int, int] | None) -> tuple[int, int]:
    if size is not None:
        return size
    for wk, hk in (("image_width", "image_height"), ("width", "height")):
        w, h = fs.getNode(wk), fs.getNode(hk)
        if not w.empty() and not h.empty():
            return int(w.real()), int(h.real())
    node = fs.getNode("image_size")
    if not node.empty():
        if node.isSeq() and node.size() == 2:
            return int(node.at(0).real()), int(node.at(1).real())
        m = node.mat()
        if m is not None and m.size == 2:
            return int(m.ravel()[0]), int(m.ravel()[1])
    raise CalibrationError(f"{path}: missing key 'image_width'/'image_height' (or 'image_size');"
                           " pass size= to the loader")


def _open_fs(path: str | os.PathLike[str]) -> tuple[cv2.FileStorage, str]:
    p = str(path)
    if not Path(p).is_file():
        raise CalibrationError(f"{p}: no such calibration file")
    try:
        fs = cv2.FileStorage(p, cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # cv2 wraps parse errors in SystemError
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        raise CalibrationError(f"{p}: not an OpenCV FileStorage file ({str(cause).strip()})") from exc
    if not fs.isOpened():
        raise CalibrationError(f"{p}: not an OpenCV FileStorage file")
    return fs, p


def load_opencv_calibration(path: str | os.PathLike[str], size: tuple[int, int] | None = None
                            ) -> CameraModel | StereoCamera:
    """Read an OpenCV FileStorage YAML/XML: a single camera or a stereo pair, by its keys."""
    fs, p = _open_fs(path)
    try:
        if not fs.getNode("camera_matrix").empty():
            K = _fs_mat(fs, "camera_matrix", p)
            D = _fs_opt(fs, "distortion_coefficients", p)
            w, h = _fs_size(fs, p, size)
            return CameraModel(K=K, D=np.zeros(5) if D is None else D, width=w, height=h,
                               name=Path(p).stem)
        k1 = "K1" if not fs.getNode("K1").empty() else "M1"
        k2 = "K2" if not fs.getNode("K2").empty() else "M2"
        if fs.getNode(k1).empty():
            raise CalibrationError(f"{p}: missing key 'camera_matrix' (single camera) or"
                                   " 'K1' (stereo pair)")
        K1, K2 = _fs_mat(fs, k1, p), _fs_mat(fs, k2, p)
        D1, D2 = _fs_mat(fs, "D1", p), _fs_mat(fs, "D2", p)
        R, T = _fs_mat(fs, "R", p), _fs_mat(fs, "T", p)
        w, h = _fs_size(fs, p, size)
        if R.size == 3:  # a Rodrigues vector
            R = cv2.Rodrigues(R.reshape(3))[0]
        if R.size != 9 or T.size != 3:
            raise CalibrationError(f"{p}: 'R' must be 3x3 (or a 3-vector) and 'T' a 3-vector")
        return StereoCamera(CameraModel(K1, D1, w, h, "left"), CameraModel(K2, D2, w, h, "right"),
                            R=R, T=T)
    finally:
        fs.release()


def _ros_matrix(doc: dict[str, Any], key: str, path: str, shape: tuple[int, int] | None
                ) -> np.ndarray:
    if key not in doc:
        raise CalibrationError(f"{path}: missing key {key!r}")
    node = doc[key]
    data = node.get("data") if isinstance(node, dict) else node
    try:
        arr = np.asarray(data, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: key {key!r} has non-numeric data") from exc
    if shape is not None:
        if arr.size != shape[0] * shape[1]:
            raise CalibrationError(f"{path}: key {key!r} needs {shape[0]}x{shape[1]} values,"
                                   f" has {arr.size}")
        arr = arr.reshape(shape)
    return arr


def load_ros_camera_info(path: str | os.PathLike[str]) -> CameraModel:
    """Read a ROS camera_info YAML (camera_calibration_parsers layout)."""
    p = str(path)
    try:
        doc = yaml.safe_load(Path(p).read_text())
    except FileNotFoundError as exc:
        raise CalibrationError(f"{p}: no such calibration file") from exc
    except yaml.YAMLError as exc:
        raise CalibrationError(f"{p}: not valid YAML ({exc})") from exc
    if not isinstance(doc, dict):
        raise CalibrationError(f"{p}: not a camera_info mapping")
    for key in ("image_width", "image_height"):
        if key not in doc:
            raise CalibrationError(f"{p}: missing key {key!r}")
    model = str(doc.get("distortion_model", "plumb_bob"))
    if model not in ("plumb_bob", "rational_polynomial"):
        raise CalibrationError(f"{p}: distortion_model {model!r} is not supported"
                               " (plumb_bob, rational_polynomial)")
    K = _ros_matrix(doc, "camera_matrix", p, (3, 3))
    D = _ros_matrix(doc, "distortion_coefficients", p, None).ravel()
    R = _ros_matrix(doc, "rectification_matrix", p, (3, 3)) \
        if "rectification_matrix" in doc else None
    P = _ros_matrix(doc, "projection_matrix", p, (3, 4)) if "projection_matrix" in doc else None
    return CameraModel(K=K, D=D, width=int(doc["image_width"]), height=int(doc["image_height"]),
                       name=str(doc.get("camera_name", Path(p).stem)), R_rect=R, P=P)


def stereo_from_ros(left: CameraModel, right: CameraModel) -> StereoCamera:
    """Recover ``R``, ``T`` from two ROS camera_info files (their R_rect and P matrices).

    In the rectified frames the right camera sits at ``(-P2[0,3]/P2[0,0], 0, 0)`` behind the
    left one's x axis, so ``R = R2^T R1`` and ``T = R2^T (P2[0,3]/P2[0,0], 0, 0)``.
    """
    for cam in (left, right):
        if cam.R_rect is None or cam.P is None:
            raise CalibrationError(f"camera {cam.name!r}: rectification_matrix and"
                                   " projection_matrix are needed for a stereo pair")
    assert left.R_rect is not None
    assert right.R_rect is not None
    assert right.P is not None
    R = right.R_rect.T @ left.R_rect
    t_rect = np.array([right.P[0, 3] / right.P[0, 0], right.P[1, 3] / right.P[1, 1], 0.0])
    return StereoCamera(left, right, R=R, T=right.R_rect.T @ t_rect)
