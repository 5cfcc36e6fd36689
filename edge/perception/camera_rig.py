"""A camera as a fusion strategy sees it: the geometry of the images the driver delivers.

A camera driver knows its calibration and what it does to the frames (a stereo pair is
rectified, a mono camera maybe undistorted). The strategy needs exactly that: the intrinsics
of the images as they arrive and the pose of that image's optical frame in the body frame.
:class:`CameraRig` holds it, built once at start-up from the driver's options (see
``docs/writing-a-driver.md``: a camera driver's options implement ``camera_facts()`` and
``camera_rig(name, mount)``), so no strategy reads a calibration file.

For a rectified stereo pair the left image follows ``P1`` with no distortion, in the
rectified left frame, which ``stereoRectify`` turned by ``R1`` from the physical left camera:
:attr:`CameraRig.pose` folds that turn into the mount, so :func:`project_points` with
``rig.pose`` lands on the rectified pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from edge.config import Mount
from edge.perception.camera_model import CameraModel, StereoCamera

CameraKind = Literal["visual", "thermal"]

# p_optical = FRD_TO_OPTICAL @ p_frd (x right, y down, z forward from x forward, y right, z down)
_F = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class CameraFacts:
    """What ``edge check-config`` can know of a camera without reading its files."""

    stereo: bool  # two eyes: streams ``<name>/left`` and ``<name>/right``
    kind: CameraKind  # visual (bgr8/mono8) or thermal
    calibrated: bool  # a calibration is configured (a fusion strategy needs one)


@dataclass(frozen=True)
class CameraRig:
    """One configured camera: its image geometry as delivered, its mount, its streams.

    ``model`` describes the images the strategy receives: for a stereo pair the rectified
    left image (``K`` from ``P1``, no distortion), for an undistorted mono camera the new
    camera matrix with no distortion, else the calibration's ``K`` and ``D``. ``stereo`` is
    the calibrated pair (``None`` for a mono camera); ``rectify_r`` the rotation from the
    physical left camera's optical frame to the rectified one (identity for mono).
    """

    name: str
    mount: Mount
    model: CameraModel
    kind: CameraKind = "visual"
    stereo: StereoCamera | None = None
    rectify_r: np.ndarray | None = None

    @property
    def is_stereo(self) -> bool:
        return self.stereo is not None

    @property
    def streams(self) -> tuple[str, ...]:
        """The bundle's image keys for this camera."""
        return (f"{self.name}/left", f"{self.name}/right") if self.is_stereo else (self.name,)

    @property
    def image_stream(self) -> str:
        """The stream whose images the 2D detector sees (the left eye of a pair)."""
        return self.streams[0]

    @property
    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R_cam_to_body, t_cam_in_body)`` of the delivered image's own FRD frame: the
        mount, turned by the rectification for a stereo pair. Pass it to
        :func:`edge.perception.projection.project_points` as its ``mount``."""
        r_cb, t_cb = self.mount.rotation(), self.mount.translation()
        if self.rectify_r is not None:
            # optical_rect = R1 @ optical = R1 F r_cb^T (p - t): as an FRD mount,
            # r_cb' = r_cb F^T R1^T F
            r_cb = r_cb @ _F.T @ np.asarray(self.rectify_r).T @ _F
        return r_cb, t_cb

    @property
    def focal_px(self) -> float:
        return self.model.fx

    @property
    def baseline_m(self) -> float:
        """Rectified baseline of a stereo pair (0 for a mono camera)."""
        return self.stereo.rectified_baseline_m if self.stereo is not None else 0.0

    def size_problem(self, width: int, height: int) -> str | None:
        """Why an image of this size cannot be used with this calibration, or None."""
        if (width, height) == self.model.size:
            return None
        return (f"camera {self.name}: images are {width}x{height} but its calibration is for "
                f"{self.model.width}x{self.model.height}")


def mono_rig(name: str, mount: Mount, model: CameraModel, kind: CameraKind = "visual",
             undistorted: bool = False) -> CameraRig:
    """The rig of a mono camera; ``undistorted`` when the driver undistorts its frames."""
    if undistorted:
        K = model.P[:, :3].copy() if model.P is not None else model.K.copy()
        model = CameraModel(K, np.zeros(5), model.width, model.height, model.name)
    return CameraRig(name, mount, model, kind)


def stereo_rig(name: str, mount: Mount, pair: StereoCamera, kind: CameraKind = "visual"
               ) -> CameraRig:
    """The rig of a rectified stereo pair (its left eye's mount is the camera's mount)."""
    P1 = pair.P1
    left = CameraModel(P1[:, :3].copy(), np.zeros(5), pair.left.width, pair.left.height,
                       f"{name}/left")
    return CameraRig(name, mount, left, kind, stereo=pair,
                     rectify_r=np.asarray(pair._rectify()["R1"], dtype=np.float64))
