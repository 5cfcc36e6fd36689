"""Voxel-grid downsampling: one point per occupied voxel, at the centroid of its points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Voxels:
    xyz: np.ndarray  # (M, 3) float32 centroids
    intensity: np.ndarray  # (M,) float32 mean intensity
    count: np.ndarray  # (M,) int64 points per voxel
    inverse: np.ndarray  # (N,) voxel index of every input point


def voxel_downsample(xyz: np.ndarray, intensity: np.ndarray, size: float) -> Voxels:
    """Centroid per voxel of edge ``size`` metres (sort-based, no Python loop)."""
    n = xyz.shape[0]
    if n == 0 or size <= 0:
        return Voxels(xyz.astype(np.float32), intensity.astype(np.float32),
                      np.ones(n, np.int64), np.arange(n))
    ijk = np.floor(xyz / np.float32(size)).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(key, kind="stable")
    sk = key[order]
    starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    count = np.diff(np.r_[starts, n])
    sums = np.add.reduceat(xyz[order].astype(np.float64), starts, axis=0)
    isum = np.add.reduceat(intensity[order].astype(np.float64), starts)
    inverse = np.empty(n, np.int64)
    inverse[order] = np.repeat(np.arange(starts.size), count)
    return Voxels((sums / count[:, None]).astype(np.float32),
                  (isum / count).astype(np.float32), count, inverse)
