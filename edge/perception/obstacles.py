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


def measure_cluster(xyz: np.ndarray, weights: np.ndarray | None = None) -> ClusterShape:
    """The cluster's oriented box comes from PCA of its horizontal spread.

    The centre of that box is a better estimate of where the obstacle is than the centroid
    of its points: a LiDAR sees only the near faces, which pull the centroid towards us,
    while an L-shaped view of two faces still spans the whole hull.
    """
    p = xyz.astype(np.float64)
    w = np.ones(len(p)) if weights is None else weights.astype(np.float64)
    centroid = (p * w[:, None]).sum(axis=0) / w.sum()
    nearest = p[np.argmin(p[:, 0] ** 2 + p[:, 1] ** 2)]
    xy = p[:, :2] - centroid[:2]
    if len(p) >= 3:
        cov = (xy * w[:, None]).T @ xy / w.sum()
        _, vecs = np.linalg.eigh(cov)
        axis = vecs[:, 1]  # largest eigenvalue: the long axis
    else:
        axis = np.array([1.0, 0.0])
    perp = np.array([-axis[1], axis[0]])
    u, v = xy @ axis, xy @ perp
    u0, u1, v0, v1 = u.min(), u.max(), v.min(), v.max()
    centre_xy = centroid[:2] + axis * (u0 + u1) / 2 + perp * (v0 + v1) / 2
    z0, z1 = p[:, 2].min(), p[:, 2].max()
    centre = np.array([centre_xy[0], centre_xy[1], (z0 + z1) / 2])
    extent = np.array([u1 - u0, v1 - v0, z1 - z0])
    return ClusterShape(centroid, nearest, centre, extent,
                        float(np.arctan2(axis[1], axis[0])), int(w.sum()))
