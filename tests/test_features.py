"""The 19 cluster features of paper 001 against a slow reference written from its equations.

``ref_features`` below is the reference: plain loops over points, the SVD of Eq. (1)-(3),
Eqs. (4)-(9) term by term and a dense n x n weight matrix built by sorting every distance.
It shares no code with edge.perception.features; the fast version must agree to 1e-9.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.perception.features import (
    FEATURE_NAMES,
    SPATIAL_FEATURES,
    batch_features,
    cluster_features,
    spatial_autocorrelation,
)

RTOL = 1e-9
FLOOR = 1e-9  # the documented variance floor


def ref_moments(z: list[float]) -> tuple[float, float]:
    """Eq. (5) and Eq. (6) with sigma the sample standard deviation (n - 1)."""
    n = len(z)
    zbar = sum(z) / n
    var = sum((v - zbar) ** 2 for v in z) / (n - 1)
    if var <= FLOOR:
        return 0.0, 0.0
    sigma = math.sqrt(var)
    gamma = sum((v - zbar) ** 3 for v in z) / ((n - 1) * sigma ** 3)
    kurt = (sum((v - zbar) ** 4 for v in z) / n) / sigma ** 4
    return gamma, kurt


def ref_weights(xyz: np.ndarray, k: int) -> np.ndarray:
    """Binary k-nearest-neighbour weights, zero diagonal, by sorting all distances."""
    n = len(xyz)
    w = np.zeros((n, n))
    for i in range(n):
        dist = []
        for j in range(n):
            if j != i:
                d = math.sqrt(sum((float(xyz[i][c]) - float(xyz[j][c])) ** 2 for c in range(3)))
                dist.append((d, j))
        dist.sort()
        for _, j in dist[:min(k, n - 1)]:
            w[i, j] = 1.0
    return w


def ref_moran_geary(xyz: np.ndarray, t: np.ndarray, k: int) -> tuple[float, float]:
    """Eqs. (8) and (9), double sums written out."""
    n = len(t)
    w = ref_weights(xyz, k)
    tbar = sum(float(v) for v in t) / n
    s0 = sum(w[i, j] for i in range(n) for j in range(n))
    dev2 = sum((float(v) - tbar) ** 2 for v in t)
    num_i = sum(w[i, j] * (t[i] - tbar) * (t[j] - tbar) for i in range(n) for j in range(n))
    num_c = sum(w[i, j] * (float(t[i]) - float(t[j])) ** 2 for i in range(n) for j in range(n))
    return n / s0 * num_i / dev2, (n - 1) / (2 * s0) * num_c / dev2


def ref_features(xyz: np.ndarray, intensity: np.ndarray, k: int = 8) -> np.ndarray:
    x = np.asarray(xyz, dtype=np.float64)
    t = np.asarray(intensity, dtype=np.float64)
    n = len(x)
    xc = x - x.mean(axis=0)
    _, s, vt = np.linalg.svd(xc, full_matrices=False)  # Eq. (1)
    v = vt.T.copy()
    for j in range(3):  # scikit-learn's sign: largest-magnitude component positive
        if v[np.argmax(np.abs(v[:, j])), j] < 0:
            v[:, j] = -v[:, j]
    z = xc @ v  # Eq. (2)
    lam = s ** 2 / (n - 1)  # Eq. (3), already in descending order
    ell = [1 - lam[j] / lam[i] for i, j in ((0, 1), (0, 2), (1, 2))]  # Eq. (4)
    geo = [ref_moments(list(z[:, c])) for c in range(3)]
    tv = [float(v) for v in t]
    mu = sum(tv) / n
    sd = math.sqrt(sum((v - mu) ** 2 for v in tv) / (n - 1))
    ig, ik = ref_moments(tv)
    counts = Counter(min(max(int(round(v)), 0), 255) for v in tv)
    h = -sum(c / n * math.log2(c / n) for c in counts.values())  # Eq. (7)
    moran, geary = ref_moran_geary(x, t, k)
    return np.array([*lam, *ell, *(g for g, _ in geo), *(kk for _, kk in geo),
                     mu, sd, ig, ik, h, moran, geary])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def boat_like(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """An anisotropic, skewed cloud far from the origin with skewed integer intensities."""
    p = rng.normal(size=(n, 3)) * [4.0, 1.5, 0.6]
    p[:, 0] += rng.exponential(2.0, n)  # skew along the long axis
    p = p @ random_rotation(rng).T + rng.uniform(-80, 80, 3)
    t = np.minimum(rng.exponential(40.0, n).round(), 255)
    return p.astype(np.float32), t.astype(np.float32)


def assert_close(fast: np.ndarray, ref: np.ndarray) -> None:
    np.testing.assert_allclose(fast, ref, rtol=RTOL, atol=1e-12)


# -- against the reference -------------------------------------------------------------

@pytest.mark.parametrize(("seed", "n", "k"), [(0, 40, 8), (1, 60, 8), (2, 90, 5), (3, 25, 12),
                                      (4, 12, 20)])
def test_matches_reference(seed: int, n: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    xyz, t = boat_like(rng, n)
    assert_close(cluster_features(xyz, t, k=k), ref_features(xyz, t, k=k))


def test_matches_reference_fractional_intensity() -> None:
    rng = np.random.default_rng(7)
    xyz, _ = boat_like(rng, 50)
    t = rng.uniform(0.0, 30.0, 50) ** 1.5  # voxel averages: fractional, skewed, some > 255
    assert_close(cluster_features(xyz, t), ref_features(xyz, t))


def test_batch_matches_reference_and_single() -> None:
    rng = np.random.default_rng(11)
    clusters = [boat_like(rng, n) for n in (30, 55, 41, 70)]
    batch = batch_features(clusters)
    assert batch.shape == (4, 19)
    for row, (xyz, t) in zip(batch, clusters, strict=True):
        assert_close(row, ref_features(xyz, t))
        assert_close(row, cluster_features(xyz, t))


def test_reference_agrees_with_numpy_and_scipy() -> None:
    """The reference itself, against library estimators (the paper's estimators differ from
    scipy's biased ones by known factors)."""
    rng = np.random.default_rng(5)
    xyz, t = boat_like(rng, 80)
    ref = ref_features(xyz, t)
    n = 80
    x = xyz.astype(np.float64)
    lam = np.linalg.eigvalsh(np.cov(x.T))[::-1]
    np.testing.assert_allclose(ref[0:3], lam, rtol=1e-10)
    tt = t.astype(np.float64)
    np.testing.assert_allclose(ref[12:14], [tt.mean(), tt.std(ddof=1)], rtol=1e-12)
    c = np.sqrt((n - 1) / n)
    np.testing.assert_allclose(ref[14], scipy.stats.skew(tt) * c, rtol=1e-10)
    np.testing.assert_allclose(ref[15], scipy.stats.kurtosis(tt, fisher=False) * c ** 4,
                               rtol=1e-10)
    # Along the principal axes the moments are orientation-free up to the axis sign.
    z = (x - x.mean(axis=0)) @ np.linalg.eigh(np.cov(x.T))[1][:, ::-1]
    np.testing.assert_allclose(np.abs(ref[6:9]), np.abs(scipy.stats.skew(z) * c), rtol=1e-8)
    np.testing.assert_allclose(ref[9:12], scipy.stats.kurtosis(z, fisher=False) * c ** 4,
                               rtol=1e-8)
    _, counts = np.unique(np.clip(np.rint(tt), 0, 255), return_counts=True)
    np.testing.assert_allclose(ref[16], scipy.stats.entropy(counts, base=2), rtol=1e-12)


# -- known answers -----------------------------------------------------------------------

def test_box_lattice_eigenvalues_exact() -> None:
    """A cell-centred lattice of m points a side, spacing h: variance h^2 (m^2 - 1) / 12
    (side L = m h gives (L^2 - h^2) / 12) over the N points, N / (N - 1) times that with
    the paper's n - 1 (Eq. 3), whatever the lattice's orientation and position."""
    h, m = 0.5, np.array([16, 8, 4])
    axes = [(np.arange(c) + 0.5) * h for c in m]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    rng = np.random.default_rng(3)
    p = grid @ random_rotation(rng).T + [30.0, -12.0, 2.0]
    f = cluster_features(p, np.full(len(p), 40.0), spatial=False)
    lam = h ** 2 * (m ** 2 - 1) / 12 * len(p) / (len(p) - 1)
    np.testing.assert_allclose(f[0:3], lam, rtol=1e-9)
    np.testing.assert_allclose(f[3:6], [1 - lam[1] / lam[0], 1 - lam[2] / lam[0],
                                        1 - lam[2] / lam[1]], rtol=1e-9)
    np.testing.assert_allclose(f[6:9], 0.0, atol=1e-9)  # symmetric along every axis


def test_uniform_box_eigenvalues_are_side_squared_over_12() -> None:
    rng = np.random.default_rng(4)
    sides = np.array([8.0, 4.0, 2.0])
    p = rng.uniform(0, 1, (20000, 3)) * sides
    f = cluster_features(p.astype(np.float32), rng.integers(0, 256, 20000), spatial=False)
    np.testing.assert_allclose(f[0:3], sides ** 2 / 12, rtol=0.03)
    np.testing.assert_allclose(f[9:12], 1.8, atol=0.05)  # uniform: kurtosis 9/5
    np.testing.assert_allclose(f[6:9], 0.0, atol=0.05)
    assert 7.9 < f[16] <= 8.0  # 256 equally likely values: 8 bits


def test_constant_intensity() -> None:
    rng = np.random.default_rng(6)
    xyz, _ = boat_like(rng, 200)
    f = cluster_features(xyz, np.full(200, 77.0, np.float32))
    assert f[12] == pytest.approx(77.0)
    assert f[13] == 0.0
    assert f[14] == 0.0
    assert f[15] == 0.0
    assert f[16] == 0.0
    assert (f[17], f[18]) == (0.0, 1.0)


def test_moran_geary_gradient_is_positive_autocorrelation() -> None:
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (800, 3)) * [10.0, 2.0, 1.0]
    moran, geary = spatial_autocorrelation(x, 20.0 * x[:, 0])
    assert moran > 0.95
    assert geary < 0.05


def test_moran_geary_checkerboard_is_negative() -> None:
    """k = 4 on a square lattice: the four nearest are the four of the other colour. (With
    k = 8 the four diagonal neighbours share the colour and the two cancel.)"""
    rng = np.random.default_rng(2)
    i, j = np.meshgrid(np.arange(20), np.arange(20))
    p = np.c_[i.ravel(), j.ravel(), np.zeros(400)] + rng.normal(0, 1e-3, (400, 3))
    t = 50.0 + 100.0 * ((i + j).ravel() % 2)
    moran, geary = spatial_autocorrelation(p, t, k=4)
    assert moran < -0.85
    assert geary > 1.8
    line = np.c_[np.arange(100.0), np.zeros(100), np.zeros(100)]
    moran, geary = spatial_autocorrelation(line, 10.0 * (np.arange(100) % 2), k=2)
    assert moran < -0.95
    assert geary > 1.9


def test_moran_geary_random_intensity_near_null() -> None:
    rng = np.random.default_rng(8)
    x = rng.uniform(0, 10, (2000, 3))
    moran, geary = spatial_autocorrelation(x, rng.uniform(0, 255, 2000))
    assert abs(moran) < 0.05
    assert abs(geary - 1.0) < 0.05


def test_entropy_bins() -> None:
    xyz = np.random.default_rng(9).normal(size=(8, 3))
    f = cluster_features(xyz, np.arange(8.0) * 10, spatial=False)
    assert f[16] == pytest.approx(3.0)  # 8 equally likely values
    # 10.4 -> 10, 10.6 -> 11, and everything above 255 in the top bin, below 0 in the bottom.
    f = cluster_features(xyz, np.array([10.4, 10.0, 10.6, 11.0, 300, 255, -3, 0]),
                         spatial=False)
    assert f[16] == pytest.approx(2.0)


def test_translation_and_rotation_invariance() -> None:
    rng = np.random.default_rng(10)
    xyz, t = boat_like(rng, 300)
    p = xyz.astype(np.float64)
    base = cluster_features(p, t)
    moved = cluster_features(p + [100.0, -50.0, 3.0], t)
    np.testing.assert_allclose(moved, base, rtol=1e-8, atol=1e-10)
    turned = cluster_features(p @ random_rotation(rng).T, t)
    keep = [0, 1, 2, 3, 4, 5, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18]
    np.testing.assert_allclose(turned[keep], base[keep], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.abs(turned[6:9]), np.abs(base[6:9]), rtol=1e-8)


# -- degenerate clusters -----------------------------------------------------------------

def test_names() -> None:
    assert len(FEATURE_NAMES) == 19 == len(set(FEATURE_NAMES))
    assert FEATURE_NAMES[:3] == ("lambda1", "lambda2", "lambda3")
    assert FEATURE_NAMES[16:] == ("entropy", "moran_i", "geary_c")
    assert FEATURE_NAMES[17:] == SPATIAL_FEATURES


def test_empty_and_tiny_clusters() -> None:
    empty = cluster_features(np.empty((0, 3), np.float32), np.empty(0, np.float32))
    np.testing.assert_array_equal(empty, [0.0] * 18 + [1.0])
    one = cluster_features(np.array([[1.0, 2.0, 3.0]]), np.array([42.0]))
    np.testing.assert_array_equal(one, [0.0] * 12 + [42.0] + [0.0] * 5 + [1.0])
    two = cluster_features(np.array([[0.0, 0, 0], [2.0, 0, 0]]), np.array([10.0, 20.0]))
    assert two[0] == pytest.approx(2.0)
    assert two[1] == two[2] == 0.0
    assert two[3] == two[4] == 1.0
    assert two[5] == 0.0
    assert two[16] == pytest.approx(1.0)
    assert (two[17], two[18]) == (pytest.approx(-1.0), pytest.approx(1.0))
    three = cluster_features(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.ones(3))
    assert np.all(np.isfinite(three))
    assert three[2] == 0.0
    assert three[4] == three[5] == 1.0


def test_collinear_coplanar_and_coincident() -> None:
    rng = np.random.default_rng(12)
    s = rng.normal(size=100)
    t = rng.uniform(0, 255, 100)
    line = cluster_features(np.c_[s, 2 * s, -s] + 5.0, t)
    assert line[1] < FLOOR
    assert line[2] < FLOOR
    np.testing.assert_array_equal(line[[3, 4, 5]], [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(line[[7, 8, 10, 11]], 0.0)
    assert line[9] > 1.0  # the one real axis keeps its kurtosis
    plane = cluster_features(np.c_[s, rng.normal(size=100), np.zeros(100)], t)
    assert plane[2] < FLOOR
    assert plane[4] == plane[5] == 1.0
    assert plane[8] == plane[11] == 0
    same = cluster_features(np.tile([[3.0, 4.0, 5.0]], (50, 1)), t[:50])
    assert np.all(np.isfinite(same))
    np.testing.assert_array_equal(same[:12], 0.0)


def test_non_finite_points_are_dropped() -> None:
    rng = np.random.default_rng(13)
    xyz, t = boat_like(rng, 60)
    dirty_xyz = np.vstack([xyz, [[np.nan, 0, 0], [0, np.inf, 0], [1, 1, 1]]])
    dirty_t = np.concatenate([t, [5.0, 5.0, np.nan]])
    np.testing.assert_array_equal(cluster_features(dirty_xyz, dirty_t), cluster_features(xyz, t))


def test_spatial_false_leaves_moran_geary_nan() -> None:
    rng = np.random.default_rng(14)
    xyz, t = boat_like(rng, 100)
    with_sp = cluster_features(xyz, t)
    without = cluster_features(xyz, t, spatial=False)
    np.testing.assert_array_equal(without[:17], with_sp[:17])
    assert np.isnan(without[17:]).all()
    assert np.isnan(batch_features([(xyz, t)] * 3, spatial=False)[:, 17:]).all()


def test_batch_handles_degenerate_and_empty() -> None:
    rng = np.random.default_rng(15)
    clusters = [boat_like(rng, 80), (np.empty((0, 3)), np.empty(0)),
                (np.ones((2, 3)), np.array([1.0, 1.0])), boat_like(rng, 5)]
    batch = batch_features(clusters)
    assert batch.shape == (4, 19)
    assert np.all(np.isfinite(batch))
    for row, (xyz, t) in zip(batch, clusters, strict=True):
        np.testing.assert_allclose(row, cluster_features(xyz, t), rtol=1e-12, atol=1e-12)
    assert batch_features([]).shape == (0, 19)


def test_duplicate_points_and_large_k() -> None:
    t = np.arange(20.0)
    moran, geary = spatial_autocorrelation(np.zeros((20, 3)), t, k=8)  # all ties
    assert math.isfinite(moran)
    assert math.isfinite(geary)
    xyz = np.random.default_rng(16).normal(size=(6, 3))
    assert_close(cluster_features(xyz, t[:6], k=50), ref_features(xyz, t[:6], k=50))
    assert spatial_autocorrelation(xyz, t[:6], k=0) == (0.0, 1.0)


def test_mismatched_lengths_raise() -> None:
    with pytest.raises(ValueError, match="intensities"):
        cluster_features(np.zeros((5, 3)), np.zeros(4))


@settings(max_examples=80, deadline=None)
@given(n=st.integers(0, 12), dup=st.booleans(), scale=st.sampled_from([0.0, 1e-6, 1.0, 1e3]),
       seed=st.integers(0, 2 ** 31), const_t=st.booleans())
def test_always_finite(n: int, dup: bool, scale: float, seed: int, const_t: bool) -> None:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) * scale
    if dup and n > 1:
        xyz[n // 2:] = xyz[0]
    t = np.full(n, 9.0) if const_t else rng.uniform(0, 255, n)
    f = cluster_features(xyz.astype(np.float32), t.astype(np.float32), k=3)
    assert f.shape == (19,)
    assert f.dtype == np.float64
    assert np.all(np.isfinite(f))
