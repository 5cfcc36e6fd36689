"""Rectification (stereo) and undistortion (mono) inside the camera driver.

The calibration is read once when the driver is built; the remap tables are built once
(``cv2.initUndistortRectifyMap``, through :class:`StereoCamera` for a pair) and every frame is
one ``cv2.remap`` per eye. Formats: an OpenCV FileStorage YAML/XML (a stereo pair: ``K1`` ``D1``
``K2`` ``D2`` ``R`` ``T``; one camera: ``camera_matrix``), one ROS camera_info YAML (one
camera), or two ROS camera_info YAMLs (``calibration_left`` / ``calibration_right``).

Rectified left/right frames follow ``Rectifier.P1`` / ``P2`` (zero distortion, rows aligned,
``Q`` for reprojection); undistorted mono frames follow ``Rectifier.camera_matrix`` with zero
distortion.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from drivers.camera.options import CameraOptions
from edge.perception.camera_model import (
    CalibrationError,
    CameraModel,
    StereoCamera,
    load_opencv_calibration,
    load_ros_camera_info,
    stereo_from_ros,
)


def _is_ros_camera_info(path: Path) -> bool:
    """A ROS camera_info YAML (plain YAML, ``camera_matrix: {rows, cols, data}``), as opposed
    to OpenCV's FileStorage (``%YAML:1.0`` header, ``!!opencv-matrix`` nodes)."""
    if path.suffix.lower() in (".xml", ".json"):
        return False
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return False
    if text.lstrip().startswith("%YAML"):
        return False
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError:
        return False
    return isinstance(doc, dict) and isinstance(doc.get("camera_matrix"), dict) \
        and "data" in doc["camera_matrix"]


def load_calibration(path: str | os.PathLike[str]) -> CameraModel | StereoCamera:
    """One calibration file, its format told by its content."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{p}: no such calibration file")
    if _is_ros_camera_info(p):
        return load_ros_camera_info(p)
    return load_opencv_calibration(p)


@dataclass
class Rectifier:
    """Remaps frames with tables built once: a stereo pair (``stereo``) or one camera."""

    stereo: StereoCamera | None = None
    mono: CameraModel | None = None
    source: str = ""  # the calibration file(s), for messages

    def __post_init__(self) -> None:
        if (self.stereo is None) == (self.mono is None):
            raise ValueError("a Rectifier needs exactly one of stereo and mono")
        if self.mono is not None:
            m = self.mono
            self.camera_matrix = m.P[:, :3].copy() if m.P is not None else m.K.copy()
            self._maps = cv2.initUndistortRectifyMap(m.K, m.D, None, self.camera_matrix,
                                                     m.size, cv2.CV_16SC2)
        else:
            assert self.stereo is not None
            self.stereo.P1  # noqa: B018 - builds the rectification and its maps now, once

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of one eye, as calibrated."""
        cam = self.mono if self.mono is not None else self.stereo.left  # type: ignore[union-attr]
        return cam.size

    def rectify_pair(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        assert self.stereo is not None
        return self.stereo.rectify_pair(left, right)

    def undistort(self, image: np.ndarray) -> np.ndarray:
        out: np.ndarray = cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_LINEAR)
        return out

    def describe(self) -> dict[str, Any]:
        """What the rectified (or undistorted) frames follow, for the driver's status."""
        if self.stereo is not None:
            st = self.stereo
            return {"calibration": self.source, "rectified": True, "size": list(self.size),
                    "focal_px": round(st.rectified_focal_px, 3),
                    "baseline_m": round(st.rectified_baseline_m, 6),
                    "P1": st.P1.tolist(), "P2": st.P2.tolist()}
        return {"calibration": self.source, "undistorted": True, "size": list(self.size),
                "camera_matrix": self.camera_matrix.tolist()}


def rectifier_for(name: str, o: CameraOptions) -> Rectifier | None:
    """The rectifier the options ask for (None without one); CalibrationError names the key."""
    if o.calibration_left is not None and o.calibration_right is not None:
        left = load_ros_camera_info(o.calibration_left)
        right = load_ros_camera_info(o.calibration_right)
        try:
            st = stereo_from_ros(left, right)
        except ValueError as err:  # the two files disagree on the image size
            raise CalibrationError(f"{name}: calibration_left/calibration_right: {err}") from err
        st.alpha = o.rectify_alpha
        rect = Rectifier(stereo=st, source=f"{o.calibration_left} + {o.calibration_right}")
    elif o.calibration is not None:
        cal = load_calibration(o.calibration)
        if isinstance(cal, StereoCamera):
            if not o.stereo:
                raise CalibrationError(f"{name}: calibration: {o.calibration} is a stereo pair "
                                       "but the camera is mono (set 'right' or 'side_by_side')")
            cal.alpha = o.rectify_alpha
            rect = Rectifier(stereo=cal, source=o.calibration)
        else:
            if o.stereo:
                raise CalibrationError(f"{name}: calibration: {o.calibration} holds one camera; "
                                       "a stereo pair needs K1 D1 K2 D2 R T (or "
                                       "calibration_left/calibration_right)")
            if not o.undistort:
                return None  # a mono calibration that nothing applies
            rect = Rectifier(mono=cal, source=o.calibration)
    else:
        return None
    for key, src in (("width/height", o), ("right.width/height", o.right_source())):
        want = None if src is None else src.size
        if want is None:
            continue
        eye = (want[0] // 2, want[1]) if o.side_by_side else want
        if eye != rect.size:
            raise CalibrationError(
                f"{name}: calibration {rect.source} is for {rect.size[0]}x{rect.size[1]} "
                f"images but {key} give {eye[0]}x{eye[1]} per camera")
    return rect
