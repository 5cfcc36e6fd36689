"""LiDAR points (body frame) into a camera image, the sparse depth image, paper 003's 8-bit
depth channel, and the points that fall inside a detection box (paper 002's late fusion).

Frames: the body frame is FRD (x forward, y starboard, z down); a camera's ``Mount`` is the
pose of its own FRD frame in the body frame; its OpenCV optical frame is x right, y down,
z forward, so optical = ``FRD_TO_OPTICAL @ frd`` (a fixed axis permutation).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from edge.config import Mount
from edge.messages import PoseFn
from edge.perception.camera_model import CameraModel
from edge.perception.motion import to_time

FRD_TO_OPTICAL = np.array([[0.0, 1.0, 0.0],
                           [0.0, 0.0, 1.0],
                           [1.0, 0.0, 0.0]])


def body_to_optical(mount: Mount | tuple[npt.ArrayLike, npt.ArrayLike]
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` with ``p_optical = R @ p_body + t`` for a camera mounted at ``mount``.

    ``mount`` is an ``edge.config.Mount`` or ``(R_cam_to_body, t_cam_in_body)``.
    """
    if isinstance(mount, Mount):
        r_cb, t_cb = mount.rotation(), mount.translation()
    else:
        r_cb = np.asarray(mount[0], dtype=np.float64).reshape(3, 3)
        t_cb = np.asarray(mount[1], dtype=np.float64).reshape(3)
    R = FRD_TO_OPTICAL @ r_cb.T
    return R, -R @ t_cb


@dataclass
class Projection:
    uv: np.ndarray  # (N, 2) float32 pixel coordinates (distorted image); garbage where ~mask
    depth: np.ndarray  # (N,) float32 optical-axis depth z (m)
    mask: np.ndarray  # (N,) bool: in front of the camera and inside the image
    width: int
    height: int


def max_normalised_radius(camera: CameraModel) -> float:
    """Largest undistorted radius ``|(x/z, y/z)|`` seen by the image, with a 20 % margin.

    Distortion polynomials fold back far outside the field of view, which would put points
    from behind the lens' edge into the image; anything beyond this radius is masked.
    Computed once per lens (every projection of every tick asks for it).
    """
    return _radius(camera.K.astype(np.float64).tobytes(),
                   camera.D.astype(np.float64).tobytes(), camera.width, camera.height)


@functools.lru_cache(maxsize=64)
def _radius(k: bytes, d: bytes, w: int, h: int) -> float:
    K = np.frombuffer(k, np.float64).reshape(3, 3)
    D = np.frombuffer(d, np.float64)
    xs, ys = np.linspace(0, w - 1, 17), np.linspace(0, h - 1, 13)
    border = np.concatenate([np.stack([xs, np.zeros_like(xs)], 1),
                             np.stack([xs, np.full_like(xs, h - 1)], 1),
                             np.stack([np.zeros_like(ys), ys], 1),
                             np.stack([np.full_like(ys, w - 1), ys], 1)])
    n: np.ndarray
    if not np.any(D):
        n = (border - [K[0, 2], K[1, 2]]) / [K[0, 0], K[1, 1]]
    else:
        n = cv2.undistortPoints(border.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    return float(np.max(np.hypot(n[:, 0], n[:, 1])) * 1.2)


def project_points(points_body: npt.ArrayLike, camera: CameraModel,
                   mount: Mount | tuple[npt.ArrayLike, npt.ArrayLike],
                   min_depth_m: float = 0.1) -> Projection:
    """Project body-frame points (N, 3) through the camera's intrinsics and distortion."""
    pts = np.asarray(points_body, dtype=np.float32).reshape(-1, 3)
    R, t = body_to_optical(mount)
    p = pts @ R.T.astype(np.float32) + t.astype(np.float32)
    z = p[:, 2]
    front = z > min_depth_m
    uv = np.zeros((len(pts), 2), dtype=np.float32)
    idx = np.flatnonzero(front)
    if idx.size:
        n = p[idx, :2] / z[idx, None]
        ok = np.hypot(n[:, 0], n[:, 1]) <= max_normalised_radius(camera)
        front[idx[~ok]] = False
        idx, n = idx[ok], n[ok]
    if idx.size:
        if np.any(camera.D):
            nh = np.concatenate([n, np.ones((len(n), 1), np.float32)], 1).astype(np.float64)
            img, _ = cv2.projectPoints(nh, np.zeros(3), np.zeros(3), camera.K, camera.D)
            uv[idx] = img.reshape(-1, 2)
        else:
            uv[idx, 0] = camera.fx * n[:, 0] + camera.cx
            uv[idx, 1] = camera.fy * n[:, 1] + camera.cy
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) \
        & (uv[:, 1] < camera.height)
    return Projection(uv=uv, depth=z.astype(np.float32), mask=inside, width=camera.width,
                      height=camera.height)


def project_points_at(points_body: npt.ArrayLike, t_points_ns: int, camera: CameraModel,
                      mount: Mount | tuple[npt.ArrayLike, npt.ArrayLike], image_t_ns: int,
                      poses: PoseFn | None, min_depth_m: float = 0.1) -> Projection:
    """:func:`project_points` for an image taken at its own time ``image_t_ns``.

    The points are body-frame points of the instant ``t_points_ns`` (a bundle's LiDAR
    points, compensated to ``Bundle.t_ns``); they are first moved into the body frame at the
    image's time with the own ship's poses, so a camera exposed 30 ms off the LiDAR
    reference on a rolling boat still sees each point where it was. Without ``poses`` the
    points are projected as they are.
    """
    pts = points_body if poses is None else to_time(points_body, t_points_ns, image_t_ns,
                                                     poses)
    return project_points(pts, camera, mount, min_depth_m)


def sparse_depth_image(proj: Projection) -> np.ndarray:
    """(H, W) float32 depth at each pixel a point lands on (the nearest one); 0 elsewhere."""
    img = np.zeros((proj.height, proj.width), dtype=np.float32)
    m = proj.mask
    if not m.any():
        return img
    u = proj.uv[m, 0].astype(np.int64)
    v = proj.uv[m, 1].astype(np.int64)
    d = proj.depth[m]
    lin = v * proj.width + u
    order = np.lexsort((d, lin))  # by pixel, then nearest first
    lin_s = lin[order]
    first = np.ones(len(lin_s), dtype=bool)
    first[1:] = lin_s[1:] != lin_s[:-1]
    img.ravel()[lin_s[first]] = d[order][first]
    return img


def depth_channel_u8(depth_image: np.ndarray, d_max: float, kernel_px: int = 30,
                     pixels: np.ndarray | None = None) -> np.ndarray:
    """Paper 003's channel ``255 (1 - d / d_max)`` (uint8), dilated with a square kernel.

    Empty pixels (depth 0) and depths at or beyond ``d_max`` are 0. Grey dilation takes the
    maximum, so where spread points overlap the nearest one wins. ``kernel_px <= 1``: none.
    ``pixels``: the flat indices of the image's non-empty pixels when the caller knows them
    (a sparse image is then read there only, not over the whole frame).
    """
    if d_max <= 0:
        raise ValueError("d_max must be positive")
    d = depth_image.astype(np.float32, copy=False)
    c = np.zeros(d.shape, dtype=np.uint8)
    if pixels is None:
        have = (d > 0) & (d < d_max)
        c[have] = np.rint(255.0 * (1.0 - d[have] / np.float32(d_max))).astype(np.uint8)
    else:
        v = d.ravel()[pixels]
        ok = (v > 0) & (v < d_max)
        c.ravel()[pixels[ok]] = np.rint(255.0 * (1.0 - v[ok] / np.float32(d_max))).astype(
            np.uint8)
    if kernel_px > 1:
        c = np.asarray(cv2.dilate(c, np.ones((kernel_px, kernel_px), np.uint8)), np.uint8)
    return c


def box_point_indices(proj: Projection, box: npt.ArrayLike) -> np.ndarray:
    """Indices of the projected points inside a pixel box ``(x0, y0, x1, y1)`` (x1, y1 excl.)."""
    x0, y0, x1, y1 = (float(b) for b in np.asarray(box).ravel()[:4])
    u, v = proj.uv[:, 0], proj.uv[:, 1]
    sel = proj.mask & (u >= x0) & (u < x1) & (v >= y0) & (v < y1)
    out: np.ndarray = np.flatnonzero(sel)
    return out


@dataclass(frozen=True)
class BoxRange:
    n_points: int
    range_m: float  # mean horizontal range from the body origin (NaN when no points)
    azimuth_rad: float  # circular mean of atan2(y, x): 0 ahead, positive to starboard


def box_range_azimuth(points_body: npt.ArrayLike, indices: np.ndarray) -> BoxRange:
    """Paper 002's late fusion: the mean range and azimuth of a detection box's points."""
    pts = np.asarray(points_body, dtype=np.float64).reshape(-1, 3)[indices]
    if len(pts) == 0:
        return BoxRange(0, float("nan"), float("nan"))
    rng = np.hypot(pts[:, 0], pts[:, 1])
    az = np.arctan2(pts[:, 1], pts[:, 0])
    return BoxRange(len(pts), float(rng.mean()),
                    float(np.arctan2(np.sin(az).mean(), np.cos(az).mean())))
