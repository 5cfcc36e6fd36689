"""The 19 cluster features of paper 001 (hybrid learning), vectorised.

Order and definitions follow the paper's Table 3 and Eqs. (1)-(9):

- ``lambda1..3``: eigenvalues of the points' covariance (explained variance, Eq. 3,
  ``s_i^2 / (n - 1)``), largest first.
- ``e12, e13, e23``: ellipticities ``e_ij = 1 - lambda_j / lambda_i`` (Eq. 4).
- ``skew1..3``, ``kurt1..3``: skewness and kurtosis of the coordinates along each principal
  axis, exactly as Eqs. (5) and (6) are written: ``gamma = sum(z^3) / ((n - 1) sigma^3)`` and
  ``k = (sum(z^4) / n) / sigma^4`` with ``sigma^2 = lambda_i`` (the sample variance, n - 1).
  So kurtosis is *not* the excess kurtosis (a normal gives about 3), and both differ from
  ``scipy.stats`` biased estimates by the factors ``sqrt((n-1)/n)`` and ``((n-1)/n)^2``.
  The sign of a principal axis is arbitrary; it is fixed as scikit-learn's PCA fixes it (the
  largest-magnitude component of each eigenvector is positive), so skewness has a sign.
- ``intensity_mean, intensity_std, intensity_skew, intensity_kurt``: the same moments of the
  intensity (std with n - 1; skew and kurtosis by Eqs. 5 and 6).
- ``entropy``: Shannon entropy in bits (Eq. 7) of the intensity histogram, ``p_i`` the share
  of points with intensity value ``i``. The paper's intensities are integers in [0, 255];
  voxel averaging makes them fractional, so values are rounded to the nearest integer and
  clipped to [0, 255]: 256 unit-wide bins. A cluster of one value has H = 0; the maximum is
  ``log2(min(n, 256))``.
- ``moran_i, geary_c``: spatial autocorrelation of intensity (Eqs. 8 and 9) with a k-nearest-
  neighbour weight matrix: ``w_ij = 1`` when j is one of the k points nearest i (self
  excluded, ``k = min(k, n - 1)``), else 0. The paper's weights are "based on the normalised
  Euclidean distance" over all pairs, which is O(n^2); k-NN keeps it O(n k) through a k-d
  tree. Every row has exactly k neighbours, so binary and row-standardised weights give the
  same I and C (the scale of W cancels through S0). W need not be symmetric.

Degenerate clusters give finite values, never NaN or an exception:

- a variance at or below ``VAR_FLOOR`` counts as zero: that axis (or the intensity) has
  skewness 0 and kurtosis 0 (0, not 3: out of the range of any real distribution, whose
  kurtosis is at least 1, so a model can tell "no spread" apart);
- ``e_ij = 0`` when ``lambda_i`` is zero (no extent in that plane: nothing to be elongated);
- with fewer than 2 points, or constant intensity, Moran's I = 0 and Geary's C = 1 (their
  values under no autocorrelation);
- an empty cluster gives all zeros (and C = 1); non-finite points are dropped first.

With ``spatial=False`` Moran's I and Geary's C are not computed and are NaN, on purpose:
they are the costly pair (the paper drops them for real time), and a neutral filler could
be mistaken for a measurement by a model trained with them. A classifier without them
selects the other columns by name (``FEATURE_NAMES``, ``SPATIAL_FEATURES``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

FEATURE_NAMES: tuple[str, ...] = (
    "lambda1", "lambda2", "lambda3",
    "e12", "e13", "e23",
    "skew1", "skew2", "skew3",
    "kurt1", "kurt2", "kurt3",
    "intensity_mean", "intensity_std", "intensity_skew", "intensity_kurt",
    "entropy",
    "moran_i", "geary_c",
)
SPATIAL_FEATURES: tuple[str, ...] = ("moran_i", "geary_c")
N_FEATURES = len(FEATURE_NAMES)
# Paper 001's elimination study here (``edge bench rfe``): without Moran's I and Geary's C
# the forest is as accurate, and extraction 13x cheaper (they need a k-d tree per cluster)
LIGHT_FEATURES: tuple[str, ...] = tuple(n for n in FEATURE_NAMES if n not in SPATIAL_FEATURES)

# Variances (m^2 for coordinates, intensity units^2) at or below this count as zero: far
# below what a LiDAR resolves, above float32 rounding of coordinates out to about 1 km.
VAR_FLOOR = 1e-9
N_INTENSITY_BINS = 256

_PAIRS = ((0, 1), (0, 2), (1, 2))  # the ellipticities' (i, j)
_COV_A = np.array([0, 0, 0, 1, 1, 2])  # the covariance's upper triangle, row by row
_COV_B = np.array([0, 1, 2, 1, 2, 2])


def cluster_features(xyz: np.ndarray, intensity: np.ndarray, k: int = 8,
                     spatial: bool = True) -> np.ndarray:
    """The 19 features of one cluster, (19,) float64 in ``FEATURE_NAMES`` order."""
    return batch_features([(xyz, intensity)], k=k, spatial=spatial)[0]


def batch_features(clusters: Sequence[tuple[np.ndarray, np.ndarray]], k: int = 8,
                   spatial: bool = True) -> np.ndarray:
    """The features of many clusters at once, (M, 19) float64.

    All clusters' points are processed together (segment sums, a stacked 3x3
    eigen-decomposition), so the cost per cluster stays low when clusters are small.
    """
    m = len(clusters)
    out = np.zeros((m, N_FEATURES))
    out[:, 18] = 1.0  # Geary's C when there is nothing to correlate
    parts = [_finite(xyz, t) for xyz, t in clusters]
    counts = np.array([len(t) for _, t in parts], dtype=np.intp)
    live = np.flatnonzero(counts > 0)
    if live.size:
        out[live, :17] = _moments([parts[i] for i in live], counts[live])
    if spatial:
        for i, (xyz, t) in enumerate(parts):
            out[i, 17:] = spatial_autocorrelation(xyz, t, k)
    else:
        out[:, 17:] = np.nan
    return out


def spatial_autocorrelation(xyz: np.ndarray, intensity: np.ndarray, k: int = 8
                            ) -> tuple[float, float]:
    """Moran's I and Geary's C of intensity over binary k-nearest-neighbour weights."""
    pts, t = _finite(xyz, intensity)
    n = t.shape[0]
    if n < 2 or k < 1:
        return 0.0, 1.0
    t = t.astype(np.float64)
    tc = t - t.mean()
    denom = float(tc @ tc)
    if denom <= VAR_FLOOR * (n - 1):
        return 0.0, 1.0
    kk = min(int(k), n - 1)
    _, idx = cKDTree(pts).query(pts, k=kk + 1)
    idx = idx.reshape(n, kk + 1)
    # Drop each point itself; with duplicate points it may not come first, and when it is
    # missing altogether (more than k duplicates) the furthest neighbour goes instead.
    self_hit = idx == np.arange(n)[:, None]
    self_hit[~self_hit.any(axis=1), -1] = True
    nb = idx[~self_hit].reshape(n, kk)
    s0 = float(n * kk)
    moran = n / s0 * float(tc @ tc[nb].sum(axis=1)) / denom
    geary = (n - 1) / (2.0 * s0) * float(((t[:, None] - t[nb]) ** 2).sum()) / denom
    return moran, geary


def _finite(xyz: np.ndarray, intensity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(xyz)
    t = np.asarray(intensity)
    if p.dtype.kind != "f":
        p = p.astype(np.float64)
    if t.dtype.kind != "f":
        t = t.astype(np.float64)
    p = p.reshape(-1, 3)
    t = t.reshape(-1)
    if p.shape[0] != t.shape[0]:
        raise ValueError(f"{p.shape[0]} points but {t.shape[0]} intensities")
    ok = np.isfinite(p).all(axis=1) & np.isfinite(t)
    if not ok.all():
        p, t = p[ok], t[ok]
    return p, t


def _moments(parts: list[tuple[np.ndarray, np.ndarray]], counts: np.ndarray) -> np.ndarray:
    """Features 0..16 of non-empty clusters, computed on all their points together.

    Rows of ``a`` (4, N) are x, y, z, intensity, so every pass runs along contiguous memory;
    cluster sums are ``np.add.reduceat`` over the clusters' column ranges.
    """
    m = counts.shape[0]
    starts = np.zeros(m, dtype=np.intp)
    np.cumsum(counts[:-1], out=starts[1:])
    ends = starts + counts
    n = counts.astype(np.float64)
    dof = np.maximum(n - 1.0, 1.0)
    a = np.empty((4, int(counts.sum())))
    for (p, t), s, e in zip(parts, starts, ends, strict=True):
        a[:3, s:e] = p.T
        a[3, s:e] = t
    t_raw = a[3].copy()

    def seg_sum(x: np.ndarray) -> np.ndarray:
        return x.sum(axis=1)[None, :] if m == 1 else np.add.reduceat(x, starts, axis=1).T

    # Centre (per cluster), covariance, eigen-decomposition, largest eigenvalue first.
    mean = seg_sum(a) / n[:, None]  # (m, 4)
    if m == 1:
        a -= mean[0][:, None]
        cov = (a[:3] @ a[:3].T)[None] / dof[0]
    else:
        a -= np.repeat(mean.T, counts, axis=1)
        cov6 = seg_sum(a[_COV_A] * a[_COV_B]) / dof[:, None]
        cov = cov6[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(m, 3, 3)
    lam, vec = np.linalg.eigh(cov)
    lam = np.maximum(lam[:, ::-1], 0.0)
    vec = vec[:, :, ::-1]
    # scikit-learn's sign rule: each axis's largest-magnitude component is positive.
    big = np.take_along_axis(vec, np.abs(vec).argmax(axis=1)[:, None, :], axis=1)
    vec = vec * np.where(big < 0.0, -1.0, 1.0)
    # Project onto the principal axes (Eq. 2, Z = Xc V); row 3 stays the centred intensity.
    for c, (s, e) in enumerate(zip(starts, ends, strict=True)):
        a[:3, s:e] = vec[c].T @ a[:3, s:e]
    a2 = a * a
    s2 = seg_sum(a2)
    s3 = seg_sum(a2 * a)
    s4 = seg_sum(a2 * a2)
    var = np.concatenate([lam, (s2[:, 3] / dof)[:, None]], axis=1)  # (m, 4)
    spread = var > VAR_FLOOR
    safe = np.where(spread, var, 1.0)
    skew = np.where(spread, s3 / (dof[:, None] * safe ** 1.5), 0.0)
    kurt = np.where(spread, s4 / (n[:, None] * safe * safe), 0.0)

    out = np.empty((m, 17))
    out[:, 0:3] = lam
    for col, (i, j) in enumerate(_PAIRS, start=3):
        ok = spread[:, i]
        out[:, col] = np.where(ok, 1.0 - lam[:, j] / np.where(ok, lam[:, i], 1.0), 0.0)
    out[:, 6:9] = skew[:, :3]
    out[:, 9:12] = kurt[:, :3]
    out[:, 12] = mean[:, 3]
    out[:, 13] = np.sqrt(var[:, 3]) * spread[:, 3]
    out[:, 14] = skew[:, 3]
    out[:, 15] = kurt[:, 3]
    out[:, 16] = _entropy(t_raw, counts, n)
    return out


def _entropy(t: np.ndarray, counts: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Shannon entropy (bits) of each cluster's intensity over 256 unit bins."""
    m = counts.shape[0]
    bins = np.clip(np.rint(t), 0, N_INTENSITY_BINS - 1).astype(np.intp)
    if m > 1:
        bins += np.repeat(np.arange(m) * N_INTENSITY_BINS, counts)
    hist = np.bincount(bins, minlength=m * N_INTENSITY_BINS)
    full = np.flatnonzero(hist)  # occupied bins only: no log of zero
    prob = hist[full] / n[full // N_INTENSITY_BINS]
    h = np.bincount(full // N_INTENSITY_BINS, weights=prob * np.log2(prob), minlength=m)
    return np.abs(h)  # H = -sum(p log2 p) >= 0, written without a -0.0
