"""One segmented obstacle: its points, what they weigh, and the method's own summary."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Cluster:
    """The points of one cluster in the body frame (FRD), as the segmentation left them.

    ``weights`` is how many raw points each point stands for (voxel counts; ones without
    downsampling). ``extremity`` and ``centroids`` are filled by ``pca_kmeans`` only: the
    point furthest along the first principal axis at the end nearest the vessel, and the
    K-Means centroids (k, 3), both in the body frame.
    """

    xyz: np.ndarray  # (N, 3) float32
    intensity: np.ndarray  # (N,) float32
    weights: np.ndarray  # (N,) int64
    extremity: np.ndarray | None = None  # (3,) float64
    centroids: np.ndarray | None = None  # (k, 3) float64

    @property
    def n_points(self) -> int:
        """Raw points behind the cluster."""
        return int(self.weights.sum())
