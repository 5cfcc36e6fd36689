"""Obstacle clustering by connected components of an occupancy grid in the horizontal plane.

Points are binned into square cells; 8-connected occupied cells form one obstacle. It is
O(N) plus the grid labelling (scipy.ndimage.label, C), which is why it is the first
pipeline's default: on a sea with a few hundred to a few thousand obstacle points it runs
in about a millisecond. Obstacles closer than about one cell merge; the papers' DBSCAN and
PCA-K-Means arrive with the perception issue behind the same ``labels`` contract.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

_EIGHT = np.ones((3, 3), dtype=bool)


def grid_labels(xy: np.ndarray, cell_m: float, weights: np.ndarray | None = None,
                min_points: int = 1) -> np.ndarray:
    """Cluster label per point (0..K-1), -1 for points in clusters under ``min_points``.

    ``weights`` counts how many raw points each input point stands for (voxel counts), so
    ``min_points`` keeps its meaning after downsampling.
    """
    n = xy.shape[0]
    if n == 0:
        return np.empty(0, np.int64)
    ij = np.floor(xy / np.float32(cell_m)).astype(np.int64)
    ij -= ij.min(axis=0) - 1  # one empty cell of margin on each side
    shape = tuple(int(v) for v in ij.max(axis=0) + 2)
    grid = np.zeros(shape, dtype=bool)
    grid[ij[:, 0], ij[:, 1]] = True
    cell_label, k = ndimage.label(grid, structure=_EIGHT)
    labels = cell_label[ij[:, 0], ij[:, 1]].astype(np.int64) - 1
    w = np.ones(n, np.int64) if weights is None else weights.astype(np.int64)
    sizes = np.bincount(labels, weights=w, minlength=k)
    keep = sizes >= min_points
    remap = np.full(k, -1, np.int64)
    remap[keep] = np.arange(int(keep.sum()))
    return remap[labels]
