"""The simulated camera's lens: pinhole intrinsics with OpenCV plumb-bob distortion.

Camera coordinates here are the camera's FRD frame (x along the optical axis, y right, z down);
the normalised image point is (y / x, z / x), distorted as OpenCV does
(``k1, k2, p1, p2, k3``), so ``cv2.projectPoints`` with the same K and coefficients agrees
with :func:`project`. A distorted view is rendered on an ideal pinhole canvas that covers the
distorted field of view, then resampled with the tables of :func:`ideal_canvas`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

Dist = tuple[float, float, float, float, float]


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: Dist = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1, k2, p1, p2, k3 (OpenCV order)

    def __post_init__(self) -> None:
        d = tuple(float(c) for c in self.dist)  # a list would not hash (views are cached)
        if len(d) != 5:
            raise ValueError(f"dist must be (k1, k2, p1, p2, k3), got {self.dist!r}")
        object.__setattr__(self, "dist", d)

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        return any(c != 0.0 for c in self.dist)


def distort(x: np.ndarray, y: np.ndarray, dist: Dist) -> tuple[np.ndarray, np.ndarray]:
    """Plumb-bob distortion of normalised image coordinates."""
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def project(points_ned: np.ndarray, centre: np.ndarray, rot: np.ndarray,
            k: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixel coordinates (with ``k``'s distortion) and (N,) z-depth of NED points."""
    p = (np.asarray(points_ned, dtype=np.float64) - centre) @ rot  # camera FRD
    z = p[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = p[:, 1] / z, p[:, 2] / z
    if k.distorted:
        x, y = distort(x, y, k.dist)
    return np.stack([k.cx + k.fx * x, k.cy + k.fy * y], axis=-1), z


@functools.lru_cache(maxsize=16)
def pixel_grid(k: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Of an ideal view: (u - cx) / fx per column (W,), (v - cy) / fy per row (H,), both
    float32, and the flat (H*W,) length of the camera ray (1, those two), which no rotation
    changes: metres of path per metre of z-depth."""
    u = (np.arange(k.width, dtype=np.float32) - np.float32(k.cx)) / np.float32(k.fx)
    v = (np.arange(k.height, dtype=np.float32) - np.float32(k.cy)) / np.float32(k.fy)
    norm = np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2).ravel()
    for a in (u, v, norm):
        a.flags.writeable = False
    return u, v, norm


_LAST_RAYS: list[tuple[Intrinsics, bytes, np.ndarray]] = []


def ned_rays(k: Intrinsics, rot: np.ndarray) -> np.ndarray:
    """(3, H*W) float32 planar N, E, D components of every pixel's ray, scaled to unit
    z-depth: ``rot @ (1, u', v')`` without a matrix product over all pixels. Read-only; the
    last few are kept, so a stereo pair's second eye (the same lens and orientation) reuses
    the first eye's."""
    r = np.asarray(rot, np.float32)
    key = r.tobytes()
    for kk, rk, rays in _LAST_RAYS:
        if kk == k and rk == key:
            return rays
    u, v, _ = pixel_grid(k)
    out = np.empty((3, k.height, k.width), np.float32)
    for i in range(3):
        np.add(r[i, 0] + r[i, 1] * u[None, :], r[i, 2] * v[:, None], out=out[i])
    out.flags.writeable = False
    _LAST_RAYS[:] = [(k, key, out.reshape(3, -1)), *_LAST_RAYS[:3]]
    return _LAST_RAYS[0][2]


@dataclass(frozen=True, eq=False)
class Canvas:
    """An ideal view covering a distorted one: ``ideal`` intrinsics and, per distorted pixel,
    the canvas coordinates to sample (``map_x``/``map_y`` float32 for cv2.remap; ``nearest``
    flat canvas indices, -1 where the lens sees nothing of the canvas)."""

    ideal: Intrinsics
    map_x: np.ndarray
    map_y: np.ndarray
    nearest: np.ndarray


@functools.lru_cache(maxsize=8)
def ideal_canvas(k: Intrinsics, max_scale: float = 2.0) -> Canvas:
    """Undistort every pixel of ``k`` (fixed-point iteration, as cv2.undistortPoints does, with
    a convergence check) and size a pinhole canvas around the result, at most ``max_scale``
    times the image in each direction."""
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64),
                       np.arange(k.height, dtype=np.float64))
    xd, yd = (u - k.cx) / k.fx, (v - k.cy) / k.fy
    k1, k2, p1, p2, k3 = k.dist
    x, y = xd.copy(), yd.copy()
    with np.errstate(all="ignore"):
        for _ in range(40):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x, y = (xd - dx) / radial, (yd - dy) / radial
        rx, ry = distort(x, y, k.dist)
        ok = (np.hypot((rx - xd) * k.fx, (ry - yd) * k.fy) < 0.01) & (radial > 0)
    ui, vi = k.fx * x + k.cx, k.fy * y + k.cy
    lim_u = (k.width * (1 - max_scale) / 2, k.width * (1 + max_scale) / 2)
    lim_v = (k.height * (1 - max_scale) / 2, k.height * (1 + max_scale) / 2)
    ok &= (ui > lim_u[0]) & (ui < lim_u[1]) & (vi > lim_v[0]) & (vi < lim_v[1])
    if not ok.any():
        raise ValueError(f"distortion {k.dist} maps no pixel to a sane ray")
    u0, v0 = math.floor(ui[ok].min()) - 2, math.floor(vi[ok].min()) - 2
    u1, v1 = math.ceil(ui[ok].max()) + 3, math.ceil(vi[ok].max()) + 3
    ideal = Intrinsics(k.fx, k.fy, k.cx - u0, k.cy - v0, u1 - u0, v1 - v0)
    mx = np.where(ok, ui - u0, -10.0).astype(np.float32)
    my = np.where(ok, vi - v0, -10.0).astype(np.float32)
    near = np.where(ok, np.rint(my).astype(np.int64) * ideal.width + np.rint(mx).astype(np.int64),
                    -1).ravel()
    for a in (mx, my, near):
        a.flags.writeable = False
    return Canvas(ideal, mx, my, near)
