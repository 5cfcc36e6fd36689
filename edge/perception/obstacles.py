"""Measurements of one cluster: centroid, nearest point, oriented box and its centre."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ClusterShape:
    centroid: np.ndarray  # (3,) mean of the points
    nearest: np.ndarray  # (3,) the point nearest the body origin (horizontally)
    centre: np.ndarray  # (3,) centre of the oriented bounding box
    extent: np.ndarray  # (3,) length, width, height (m)
    heading_rad: float  # direction of the box's long axis in the body frame
    n_points: int


# Vessels are about a sixth as wide as they are long (beam/length 0.13-0.4 for ships to
# motor boats): the prior used for the hidden far side of a hull seen from one side only.
BEAM_RATIO = 0.15
MIN_PRIOR_LENGTH_M = 3.0
_ANGLES = np.radians(np.arange(0.0, 90.0, 1.0))
_DIRS = np.stack([np.cos(_ANGLES), np.sin(_ANGLES)])  # (2, K) candidate long axes
_DIRS32 = _DIRS.astype(np.float32)
_PERPS32 = np.stack([-_DIRS[1], _DIRS[0]]).astype(np.float32)  # (2, K) across each axis


def l_shape_heading(xy: np.ndarray, d0: float = 0.05) -> float:
    """Orientation of the rectangle that best explains the points as box edges.

    The closeness criterion of Zhang et al. (2017), "Efficient L-shape fitting for vehicle
    detection using laser scanners": for each candidate angle, every point scores by how
    near it lies to the nearest rectangle edge; one matrix product tries all 90 angles. The
    minimum-area rectangle would do for a complete outline, but a LiDAR sees an L (two faces)
    and the smallest rectangle around an L is often tilted off the hull.
    """
    p = np.asarray(xy, np.float32)  # float32 and in place: this runs on every cluster
    c1 = p @ _DIRS32  # (N, K) along the axis
    c2 = p @ _PERPS32  # (N, K) across it
    d1 = _edge_distance(c1)
    np.minimum(d1, _edge_distance(c2), out=d1)
    np.maximum(d1, np.float32(d0), out=d1)
    score = np.reciprocal(d1, out=d1).sum(axis=0, dtype=np.float64)
    return float(_ANGLES[int(np.argmax(score))])


def _edge_distance(c: np.ndarray) -> np.ndarray:
    """Per column, each coordinate's distance to the nearer end of its range (``c`` is
    overwritten)."""
    lo, hi = c.min(axis=0), c.max(axis=0)
    below = c - lo
    np.subtract(hi, c, out=c)
    np.minimum(below, c, out=below)
    return below


def measure_cluster(xyz: np.ndarray, weights: np.ndarray | None = None) -> ClusterShape:
    """Centroid, nearest point, and the box fitted to the cluster's horizontal footprint.

    The centre of that box is a better estimate of where the obstacle is than the centroid
    of its points: a LiDAR sees only the near faces, which pull the centroid towards us,
    while an L-shaped view of two faces still spans the whole hull.
    """
    p = xyz.astype(np.float64)
    w = np.ones(len(p)) if weights is None else weights.astype(np.float64)
    centroid = (p * w[:, None]).sum(axis=0) / w.sum()
    nearest = p[np.argmin(p[:, 0] ** 2 + p[:, 1] ** 2)]
    xy = p[:, :2] - centroid[:2]
    theta = l_shape_heading(xy) if len(p) >= 3 else 0.0
    axis = np.array([np.cos(theta), np.sin(theta)])
    perp = np.array([-axis[1], axis[0]])
    u, v = xy @ axis, xy @ perp
    u0, u1, v0, v1 = u.min(), u.max(), v.min(), v.max()
    centre_xy = centroid[:2] + axis * (u0 + u1) / 2 + perp * (v0 + v1) / 2
    length, width = u1 - u0, v1 - v0
    if width > length:
        length, width, theta = width, length, theta + np.pi / 2
        axis, perp = perp, -axis
    beam = BEAM_RATIO * length
    if length >= MIN_PRIOR_LENGTH_M and width < 0.25 * beam:
        # One face seen (a hull broadside on): the hull's far side is hidden, so the centre
        # lies about half a beam behind the face, away from the vessel.
        away = perp if float(np.dot(perp, centre_xy)) > 0 else -perp
        centre_xy = centre_xy + away * (beam - width) / 2
        width = beam
    z0, z1 = p[:, 2].min(), p[:, 2].max()
    centre = np.array([centre_xy[0], centre_xy[1], (z0 + z1) / 2])
    return ClusterShape(centroid, nearest, centre, np.array([length, width, z1 - z0]),
                        float((theta + np.pi / 2) % np.pi - np.pi / 2), int(w.sum()))
