"""Point-cloud clustering behind one interface: ``cluster(xyz, cfg, weights) -> labels``.

Labels are 0..K-1 per point, -1 for noise and for clusters under the size limit. Sizes are
counted in raw points (``weights``: voxel counts), so limits keep their meaning after the
voxel grid. Methods, by ``ClusterConfig.method``:

- ``grid``: 8-connected cells in the horizontal plane (the first pipeline's method).
- ``dbscan``: scikit-learn DBSCAN, paper 001's baseline: eps 1 m, 5 points, clusters of more
  than 50 points kept.
- ``voxel_cc``: the fast default candidate. DBSCAN's own rule (core points, eps links,
  border points), but the eps-neighbour pairs come from hashing the points into voxels of
  edge eps and looking up each occupied voxel's 26 neighbours in the sorted voxel keys,
  and the clusters from ``scipy.sparse.csgraph.connected_components``: no tree, no
  per-point Python, one sort. It reproduces scikit-learn's labels (up to DBSCAN's own
  ambiguity for border points reached by two clusters). Plain voxel connectivity without
  the exact distance and core tests (0.5 m voxels) was tried first and agreed with DBSCAN
  only at adjusted Rand 0.70-0.87 on the simulated harbour frames.

  ``grid`` stays the default: with paper 001's parameters (eps 1 m, more than 50 points)
  any DBSCAN-equivalent drops distant targets seen by a 32-beam LiDAR, whose rings are
  1 degree apart (1.6 m at 90 m): on the simulated XT32 harbour frames it keeps the buoys
  and the quay but loses the motor boat at 60 m and the sailing boat at 90 m and breaks the
  ship at 140 m into ring strips (adjusted Rand against the simulator's labels 0.3-0.4,
  grid 0.92-0.98).
- ``pca_kmeans``: paper 000's Algorithm 1. The paper runs it on object-centric crops (one
  per 2D detection); for a whole LiDAR frame the crops are the ``voxel_cc`` objects, and
  each object gets its K-Means centroids and its principal-axis extremity
  (:func:`pca_kmeans_clusters`). Its labels are the objects'.
- ``range_image``: one spinning LiDAR's frame in its own layout
  (:mod:`edge.perception.range_image`), :func:`range_image_labels`: adjacent pixels
  (up/down, left/right with the azimuth wrapping around) join when depth_clustering's angle
  criterion holds (Bogoslavskyi and Stachniss 2016) and they are close enough; connected
  components of those edges. O(N): a gather per neighbour, no tree, no sort. It needs the
  image, so ``cluster()`` does not offer it: ``lidar_pipeline.segment`` runs it when it has
  one and falls back to ``grid`` on merged multi-sensor clouds.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from edge.config import ClusterConfig
from edge.perception.grid_clusters import grid_labels
from edge.perception.range_image import RangeImage

# the 13 offsets (di, dj, dk) > (0, 0, 0): each 26-neighbour pair is visited once
_FORWARD = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) > (0, 0, 0)], dtype=np.int64)


def _weights(n: int, weights: np.ndarray | None) -> np.ndarray:
    return np.ones(n, np.int64) if weights is None else np.asarray(weights).astype(np.int64)


def keep_large(labels: np.ndarray, weights: np.ndarray | None, min_points: int) -> np.ndarray:
    """Relabel 0..K-1 in label order; -1 for noise (-1 in) and clusters under ``min_points``."""
    labels = np.asarray(labels, np.int64)
    if labels.size == 0:
        return labels
    k = int(labels.max()) + 1
    if k <= 0:
        return np.full(labels.shape, -1, np.int64)
    w = _weights(labels.size, weights)
    valid = labels >= 0
    sizes = np.bincount(labels[valid], weights=w[valid], minlength=k)
    keep = sizes >= min_points
    remap = np.full(k + 1, -1, np.int64)  # the last slot catches -1
    remap[:k][keep] = np.arange(int(keep.sum()))
    return remap[labels]


def dbscan_labels(xyz: np.ndarray, eps_m: float = 1.0, min_samples: int = 5,
                  weights: np.ndarray | None = None, min_points: int = 51) -> np.ndarray:
    """scikit-learn DBSCAN; ``weights`` count towards ``min_samples`` (``sample_weight``)."""
    if xyz.shape[0] == 0:
        return np.empty(0, np.int64)
    from sklearn.cluster import DBSCAN  # heavy import, only when the method is used

    w = None if weights is None else np.asarray(weights, np.float64)
    raw = DBSCAN(eps=eps_m, min_samples=min_samples, n_jobs=1).fit_predict(
        np.asarray(xyz, np.float64), sample_weight=w)
    return keep_large(raw, weights, min_points)


def neighbour_pairs(xyz: np.ndarray, eps_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Every pair of points (i, j), i != j, at most ``eps_m`` apart, each pair once.

    Points are hashed into voxels of edge ``eps_m``: any two points that close lie in the
    same or 26-adjacent voxels. Occupied voxel keys are sorted once; each voxel finds its 13
    forward neighbours by binary search, and the point pairs of every voxel pair are
    enumerated with repeat/cumsum arithmetic and kept when their distance is within eps.
    """
    n = xyz.shape[0]
    p = np.asarray(xyz, np.float64)
    ijk = np.floor(p / eps_m).astype(np.int64)
    ijk -= ijk.min(axis=0) - 1  # one empty voxel of margin: neighbour keys never wrap
    dims = ijk.max(axis=0) + 2
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(key, kind="stable")
    sk = key[order]
    starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    ukey, cnt = sk[starts], np.diff(np.r_[starts, n])
    m = ukey.size
    step = (_FORWARD[:, 0] * dims[1] + _FORWARD[:, 1]) * dims[2] + _FORWARD[:, 2]
    nkey = (ukey[:, None] + step[None, :]).ravel()
    pos = np.minimum(np.searchsorted(ukey, nkey), m - 1)
    hit = ukey[pos] == nkey
    va = np.r_[np.arange(m), np.repeat(np.arange(m), step.size)[hit]]
    vb = np.r_[np.arange(m), pos[hit]]
    na, nb = cnt[va], cnt[vb]
    tot = na * nb
    pid = np.repeat(np.arange(va.size), tot)
    off = np.arange(int(tot.sum())) - np.repeat(np.cumsum(tot) - tot, tot)
    ra, rb = off // nb[pid], off % nb[pid]
    pair_ok = (va[pid] != vb[pid]) | (ra < rb)  # inside one voxel: each pair once, no self
    i = order[starts[va[pid]] + ra][pair_ok]
    j = order[starts[vb[pid]] + rb][pair_ok]
    close = ((p[i] - p[j]) ** 2).sum(axis=1) <= eps_m * eps_m
    return i[close], j[close]


def voxel_cc_labels(xyz: np.ndarray, eps_m: float = 1.0, min_samples: int = 5,
                    weights: np.ndarray | None = None, min_points: int = 51) -> np.ndarray:
    """DBSCAN's segmentation from voxel-hashed neighbour pairs and connected components.

    Core points have at least ``min_samples`` (weighted, self included) within ``eps_m``;
    core points within eps of each other are connected (``csgraph.connected_components``);
    a non-core point within eps of a core point joins that core's cluster (DBSCAN's border
    points; where several clusters reach it, which one wins is arbitrary in both); the rest
    is noise. Clusters under ``min_points`` raw points become -1.
    """
    n = xyz.shape[0]
    if n == 0:
        return np.empty(0, np.int64)
    w = _weights(n, weights).astype(np.float64)
    i, j = neighbour_pairs(xyz, eps_m)
    mass = w + np.bincount(i, weights=w[j], minlength=n) + np.bincount(j, weights=w[i],
                                                                        minlength=n)
    core = mass >= min_samples
    cc = core[i] & core[j]
    graph = coo_matrix((np.ones(int(cc.sum()), np.int8), (i[cc], j[cc])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    labels = np.where(core, comp, -1).astype(np.int64)
    border_j = core[i] & ~core[j]
    border_i = core[j] & ~core[i]
    labels[j[border_j]] = comp[i[border_j]]
    labels[i[border_i]] = comp[j[border_i]]
    return keep_large(labels, weights, min_points)


# --- PCA-K-Means (paper 000, Algorithm 1) -------------------------------------------------------
@dataclass(frozen=True)
class PcaKMeans:
    """Algorithm 1 on one object-centric cloud; everything in the input (body) frame."""

    centroids: np.ndarray  # (k, 3) K-Means centroids, transformed back
    extremity: np.ndarray  # (3,) the PC1 end nearest the vessel
    labels: np.ndarray  # (N,) K-Means assignment 0..k-1
    mean: np.ndarray  # (3,) mu, Eq. 13
    eigenvalues: np.ndarray  # (3,) descending, Eq. 15
    axes: np.ndarray  # (3, 3) columns: eigenvectors sorted by descending eigenvalue


def choose_k(pc1_variance: float, segment_m: float = 10.0, max_k: int = 8) -> int:
    """Centroids for an object from the variance on its first principal component.

    The paper lets k follow "the variance captured by the first principal component" so that
    large or elongated vessels get several centroids, without giving the rule. Points spread
    evenly over a length L have variance L^2 / 12, so sqrt(12 var) estimates the object's
    length along PC1; we give it one centroid per ``segment_m`` of that length (rounded, at
    least one).
    """
    length = float(np.sqrt(12.0 * max(pc1_variance, 0.0)))
    return int(np.clip(np.floor(length / segment_m + 0.5), 1, max_k))


def kmeans(x: np.ndarray, k: int, weights: np.ndarray | None = None, iters: int = 100,
           tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Lloyd iterations (Eq. 16); returns (centroids (k, d), labels (N,)).

    Initial centroids are the points at the k quantiles of the first coordinate, which in the
    PCA frame spreads them along the object's long axis: deterministic, and the start
    k-means++ would approach for an elongated hull.
    """
    n = x.shape[0]
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    k = max(1, min(k, n))
    order = np.argsort(x[:, 0], kind="stable")
    cw = np.cumsum(w[order])
    picks = np.searchsorted(cw, (np.arange(k) + 0.5) / k * cw[-1])
    c = x[order[np.minimum(picks, n - 1)]].copy()
    labels = np.zeros(n, np.int64)
    for _ in range(iters):
        d2 = ((x[:, None, :] - c[None, :, :]) ** 2).sum(axis=2)
        labels = np.argmin(d2, axis=1)
        mass = np.bincount(labels, weights=w, minlength=k)
        sums = np.stack([np.bincount(labels, weights=w * x[:, j], minlength=k)
                         for j in range(x.shape[1])], axis=1)
        new = np.where(mass[:, None] > 0, sums / np.maximum(mass, 1e-300)[:, None], c)
        shift = float(np.abs(new - c).max())
        c = new
        if shift <= tol:
            break
    return c, labels


def pca_kmeans(xyz: np.ndarray, weights: np.ndarray | None = None, k: int | None = None,
               segment_m: float = 10.0, max_k: int = 8,
               origin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> PcaKMeans:
    """Paper 000's Algorithm 1 on one object's points.

    1-4: mu, centred P_c, Sigma = P_c^T P_c / (N - 1), eigen-decomposition, eigenvectors
    sorted by descending eigenvalue, P_PCA = P_c V. 5-9: K-Means in the PCA frame, k from
    the PC1 variance (:func:`choose_k`) unless given. 10: the extremity, the point furthest
    along PC1: of the two ends of the PC1 axis, the one horizontally nearest ``origin`` (the
    vessel), since that is the end that matters for collision avoidance. 11: centroids and
    extremity back in the input frame (P = P_PCA V^T + mu).
    """
    p = np.asarray(xyz, np.float64)
    n = p.shape[0]
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    wsum = w.sum()
    mu = (p * w[:, None]).sum(axis=0) / wsum
    pc = p - mu
    cov = (pc * w[:, None]).T @ pc / max(wsum - 1.0, 1.0)
    lam, vec = np.linalg.eigh(cov)
    order = np.argsort(lam)[::-1]
    lam, vec = np.maximum(lam[order], 0.0), vec[:, order]
    p_pca = pc @ vec
    if k is None:
        k = choose_k(float(lam[0]), segment_m, max_k)
    c_pca, labels = kmeans(p_pca, k, w)
    ends = np.array([np.argmin(p_pca[:, 0]), np.argmax(p_pca[:, 0])])
    o = np.asarray(origin, np.float64)
    e = int(ends[np.argmin(((p[ends, :2] - o[:2]) ** 2).sum(axis=1))])
    return PcaKMeans(c_pca @ vec.T + mu, p_pca[e] @ vec.T + mu, labels, mu, lam, vec)


@dataclass(frozen=True)
class PcaKMeansFrame:
    """:func:`pca_kmeans_clusters` on a whole frame."""

    labels: np.ndarray  # (N,) object per point, -1 noise/too small
    centroids: list[np.ndarray]  # per object: (k, 3) K-Means centroids
    extremities: np.ndarray  # (K, 3) per object: the PC1 end nearest the vessel
    sub_labels: np.ndarray  # (N,) K-Means cluster per point over the frame, -1 noise


def pca_kmeans_clusters(xyz: np.ndarray, cfg: ClusterConfig,
                        weights: np.ndarray | None = None) -> PcaKMeansFrame:
    """Objects by ``voxel_cc``, then Algorithm 1 on each object's points."""
    labels = voxel_cc_labels(xyz, cfg.eps_m, cfg.min_samples, weights,
                             cfg.min_cluster_points)
    w = _weights(xyz.shape[0], weights)
    sub = np.full(labels.shape, -1, np.int64)
    centroids: list[np.ndarray] = []
    extremities = np.empty((0, 3))
    if labels.size and labels.max() >= 0:
        order = np.argsort(labels, kind="stable")
        order = order[labels[order] >= 0]
        groups = np.split(order, np.flatnonzero(np.diff(labels[order])) + 1)
        ext, base = [], 0
        for idx in groups:
            r = pca_kmeans(xyz[idx], w[idx], segment_m=cfg.pca_segment_m, max_k=cfg.pca_max_k)
            centroids.append(r.centroids)
            ext.append(r.extremity)
            sub[idx] = r.labels + base
            base += len(r.centroids)
        extremities = np.array(ext)
    return PcaKMeansFrame(labels, centroids, extremities, sub)


def cluster(xyz: np.ndarray, cfg: ClusterConfig, weights: np.ndarray | None = None
            ) -> np.ndarray:
    """Cluster label per point (N,) int64, -1 for noise and clusters too small to keep."""
    if cfg.method == "grid":
        return grid_labels(xyz[:, :2], cfg.cell_m, weights, cfg.min_points)
    if cfg.method == "dbscan":
        return dbscan_labels(xyz, cfg.eps_m, cfg.min_samples, weights, cfg.min_cluster_points)
    if cfg.method == "voxel_cc":
        return voxel_cc_labels(xyz, cfg.eps_m, cfg.min_samples, weights,
                               cfg.min_cluster_points)
    if cfg.method == "pca_kmeans":
        return pca_kmeans_clusters(xyz, cfg, weights).labels
    raise ValueError(f"unknown clustering method {cfg.method!r}")


# --- range image (depth_clustering's angle criterion) ------------------------------------------
class _Scratch(threading.local):
    """Work arrays of one image shape, kept between frames (per thread): whole-image
    temporaries are large enough that fresh ones cost page faults every frame."""

    shape: tuple[int, int] = (0, 0)
    bufs: list[np.ndarray]
    mask: list[np.ndarray]

    def get(self, rows: int, cols: int, pad: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        if self.shape != (rows, cols + pad):
            self.shape = (rows, cols + pad)
            self.bufs = [np.empty(rows * (cols + pad), np.float32) for _ in range(6)]
            self.mask = [np.empty(rows * cols, bool) for _ in range(4)]
        return self.bufs, self.mask


_SCRATCH = _Scratch()


def joins(near: np.ndarray, far: np.ndarray, cos_a: np.ndarray | float,
          sin_a: np.ndarray | float, angle_rad: float, max_gap_m: float, gap_beams: float,
          out: np.ndarray, work: list[np.ndarray]) -> np.ndarray:
    """Which pairs of ranges, their rays ``alpha`` apart, lie on one surface (into ``out``;
    ``work``: five float32 arrays of its size or larger).

    depth_clustering's test (Bogoslavskyi and Stachniss 2016): with ``d1`` the longer and
    ``d2`` the shorter range, ``beta = atan2(d2 sin(alpha), d1 - d2 cos(alpha))`` is the
    angle at the far point between its ray and the line to the near point: near 90 deg on a
    surface facing the sensor, near 0 across a depth jump; a pair with ``beta > angle_rad``
    joins (tested as a cross product, no atan2). The angle alone joins anything far enough
    away (at 150 m two hulls 2 m apart in depth make beta 25 deg), so the pair must also be
    within ``max_gap_m`` of each other, or within ``gap_beams`` ray spacings (``d2
    sin(alpha)``) where the rays are that far apart (a far hull between sparse beams).
    Empty pixels are range 0 and never join.
    """
    shape = near.shape
    d1, d2, y, x, t = (w[: near.size].reshape(shape) for w in work[:5])
    np.maximum(near, far, out=d1)
    np.minimum(near, far, out=d2)
    np.multiply(d2, sin_a, out=y)
    np.multiply(d2, cos_a, out=x)
    np.subtract(d1, x, out=x)
    np.greater(d2, 0, out=out)
    np.multiply(y, np.float32(np.cos(angle_rad)), out=d1)
    np.multiply(x, np.float32(np.sin(angle_rad)), out=t)
    out &= d1 > t  # beta > angle
    np.multiply(y, np.float32(gap_beams), out=d1)
    np.maximum(d1, np.float32(max_gap_m), out=d1)
    d1 *= d1  # reach^2
    np.multiply(x, x, out=t)
    y *= y
    t += y  # |a - b|^2
    out &= t <= d1
    return out


def image_edges(rng: np.ndarray, row_elevation: np.ndarray, cfg: ClusterConfig
                ) -> tuple[np.ndarray, np.ndarray]:
    """Pixel pairs (p, q) of a (rows, cols) range image (0: empty) that join
    (:func:`joins`): each pixel and its right neighbour (the azimuth wraps around) and its
    lower one. Where that neighbour is empty (a missed return, a removed point) the pixel
    looks up to ``cfg.bridge_px`` pixels further, so a single dropout does not split a
    hull. Whole-image array arithmetic in reused buffers: no gathers, O(rows x cols)."""
    rows, cols = rng.shape
    reach = cfg.bridge_px + 1
    bufs, masks = _SCRATCH.get(rows, cols, reach)
    wrap = bufs[5].reshape(rows, cols + reach)  # the image, its first columns again after it
    wrap[:, :cols] = rng
    wrap[:, cols:] = rng[:, :reach]
    ok_buf, open_h, open_v, empty = masks
    angle, gap, beams = np.radians(cfg.angle_deg), cfg.max_gap_m, cfg.gap_beams
    src, dst = [], []
    open_h.fill(True)  # still looking right: every pixel before it was empty
    open_v.fill(True)
    for step in range(1, reach + 1):
        alpha = step * 2.0 * np.pi / cols
        right = wrap[:, step:step + cols]
        ok = joins(rng, right, np.float32(np.cos(alpha)), np.float32(np.sin(alpha)),
                   angle, gap, beams, ok_buf.reshape(rows, cols), bufs)
        ok &= open_h.reshape(rows, cols)
        p = np.flatnonzero(ok)
        src.append(p)
        col = p % cols
        dst.append(p - col + (col + step) % cols)
        np.less_equal(right, 0, out=empty.reshape(rows, cols))
        open_h &= empty
        if step < rows:
            m = (rows - step) * cols
            a_v = (row_elevation[:-step] - row_elevation[step:]).astype(np.float32)[:, None]
            below = rng[step:]
            ok = joins(rng[:-step], below, np.cos(a_v), np.sin(a_v), angle, gap, beams,
                       ok_buf[:m].reshape(rows - step, cols), bufs)
            ok &= open_v[:m].reshape(rows - step, cols)
            p = np.flatnonzero(ok)  # row-major over rows - step rows: the same pixel numbers
            src.append(p)
            dst.append(p + step * cols)
            np.less_equal(below, 0, out=empty[:m].reshape(rows - step, cols))
            open_v[:m] &= empty[:m]
    return np.concatenate(src), np.concatenate(dst)


def range_image_labels(image: RangeImage, cfg: ClusterConfig,
                       keep: np.ndarray | None = None) -> np.ndarray:
    """Cluster label per point of the image (N,), -1 for removed points, noise and
    clusters under ``cfg.min_points`` (raw points, as ``grid``).

    ``keep`` is the obstacle mask: removed points leave their pixels empty, so they break
    adjacency. Points that share a pixel with the image's point (dual returns, see
    :mod:`edge.perception.range_image`) take its label when their ranges agree within
    ``cfg.max_gap_m``, else they are noise.
    """
    n = len(image)
    if n == 0:
        return np.empty(0, np.int64)
    index = image.index(keep)
    flat = index.reshape(-1)
    placed = flat >= 0
    rng = np.zeros(flat.shape, np.float32)
    rng[placed] = image.range[flat[placed]]
    p, q = image_edges(rng.reshape(index.shape), image.row_elevation, cfg)
    graph = coo_matrix((np.ones(p.size, np.int8), (p, q)), shape=(flat.size, flat.size))
    _, comp = connected_components(graph, directed=False)
    labels = np.full(n, -1, np.int64)
    labels[flat[placed]] = comp[placed]
    extra = image.extras(index, keep)
    if extra.size:
        host = flat[image.pixel[extra]]
        near = host >= 0
        near[near] = np.abs(image.range[extra[near]] - image.range[host[near]]) <= cfg.max_gap_m
        labels[extra[near]] = labels[host[near]]
    return keep_large(labels, None, cfg.min_points)
