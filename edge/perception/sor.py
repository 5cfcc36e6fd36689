"""Statistical outlier removal (SOR): drop points far from their neighbours.

Paper 000 (M-ACF Net, "LiDAR Point Cloud Preprocessing", Eqs. 6-7) applies SOR after the
0.2 m voxel grid to suppress sparse spray returns: for each point the mean distance d_i to
its neighbourhood is computed, then the mean mu and standard deviation sigma of those
distances over the cloud, and points outside mu +- k * sigma are discarded, with k = 1.5
found best by grid search. The paper says "neighbourhood distances within radius r" but
gives no radius and no neighbour count; we use the form every implementation ships (PCL
``StatisticalOutlierRemoval``, Open3D ``remove_statistical_outlier``): the mean distance to
the ``k`` nearest neighbours, ``k = 20`` by default (Open3D's and the anchors' setting). Only
the upper side of the band is applied by default: a point whose neighbours are unusually
*close* is dense surface, not noise, and PCL and Open3D keep it too; ``two_sided=True``
applies the paper's band literally.

Caution: the statistics are global, so a distant, sparse target (a buoy at 100 m) can look
like an outlier next to dense near-range hulls. That is why the pipeline leaves SOR off by
default (``LidarPerceptionConfig.sor``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def mean_neighbour_distance(xyz: np.ndarray, k: int = 20) -> np.ndarray:
    """Mean distance of every point to its ``k`` nearest other points (float64, (N,))."""
    n = xyz.shape[0]
    k = min(k, n - 1)
    if k < 1:
        return np.zeros(n)
    tree = cKDTree(np.asarray(xyz, np.float64))
    d, _ = tree.query(xyz, k=k + 1)  # the first neighbour is the point itself
    return np.asarray(d, np.float64)[:, 1:].mean(axis=1)


def sor_mask(xyz: np.ndarray, k: int = 20, std_ratio: float = 1.5,
             two_sided: bool = False) -> np.ndarray:
    """True for the points to keep: mean k-NN distance <= mu + std_ratio * sigma."""
    n = xyz.shape[0]
    if n < 3:
        return np.ones(n, dtype=bool)
    d = mean_neighbour_distance(xyz, k)
    mu = d.mean()
    sigma = d.std()  # population std, Eq. 7 divides by N
    keep = d <= mu + std_ratio * sigma
    if two_sided:
        keep &= d >= mu - std_ratio * sigma
    return keep
