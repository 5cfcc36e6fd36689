"""Clustering benchmark in the layout of paper 000's Tables 2 and 3, plus segmentation quality.

Frames: the bow XT32 of ``simulators/scenarios/harbour.yaml`` and of
``tests/scenarios/four_targets.yaml``, several revolutions each, decoded from the simulated
packets (as ``tests/test_clustering.py`` does), with the simulator's label per point. Each
frame goes once through the pipeline's filters (range, hull box, water, spray) and 0.2 m
voxels; every method then clusters the same voxels, so "time per frame" is the clustering
alone. Every method's clusters go through the same size rule (``keep_large``: at least
51 raw points; ``grid`` keeps its own 5-point rule), are measured by ``detections_from``,
and scored:

- Table 2: silhouette (Euclidean, a 3000-point sample), Davies-Bouldin, Calinski-Harabasz
  (``sklearn.metrics``) on the clustered points (label >= 0), and clustering time per frame.
- Table 3: each detection's horizontal range (box centre) against the range of the nearest
  truth target centre (waterline centre in the body frame at mid-revolution); RMSE, MAE,
  R^2 pooled over all frames. Detections further than 15 m or one target length from every
  truth centre are clutter: counted, not scored.
- Segmentation, against the per-point truth (raw points, i.e. voxel counts as weights):
  adjusted Rand index on the object points (truth >= 0; noise is one more label);
  *found*: a truth object whose majority cluster holds > 50 % of its points; *split*: a
  truth object with more than one cluster each holding > 20 % of it; *merged*: a cluster
  holding > 20 % of each of two or more truth objects.

Agglomerative is single linkage with a 1 m distance threshold (ward needs the O(N^2)
distance matrix and a threshold in variance units). Spectral (nearest-neighbour affinity)
and the Gaussian mixture are given the true object count, as in the paper.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from edge.config import ClusterConfig, Mount
from edge.perception.cluster import Cluster
from edge.perception.clustering import cluster, keep_large, pca_kmeans_clusters
from edge.perception.filters import box_mask, range_mask, spray_mask, water_mask
from edge.perception.lidar_pipeline import detections_from
from edge.perception.voxel import voxel_downsample

if TYPE_CHECKING:
    from simulators.world import World

ROOT = Path(__file__).resolve().parents[3]
SCENARIOS = (ROOT / "simulators/scenarios/harbour.yaml", ROOT / "tests/scenarios/four_targets.yaml")
MIN_POINTS = 51
SIL_SAMPLE = 3000


# --- frames ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SimFrame:
    """One revolution after the filters and the voxel grid, with its truth."""

    name: str
    xyz: np.ndarray  # (M, 3) float32 voxel centroids, body frame
    intensity: np.ndarray  # (M,)
    count: np.ndarray  # (M,) raw points per voxel
    truth: np.ndarray  # (M,) simulator label of the voxel (target index, < 0 background)
    centres: np.ndarray  # (T, 3) truth waterline centres in the body frame
    ids: list[str]
    lengths: np.ndarray  # (T,) truth target lengths
    raw_xyz: np.ndarray  # (N, 3) every decoded point, for plots


def render_xt32(scenario: Path, rev: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                    np.ndarray, World]:
    """The scenario's bow XT32, one revolution: body-frame points, reflectivity decoded from
    the packets, the label per point, and the truth target centres in the body frame."""
    from simulators.clock import NS, SimClock
    from simulators.device import SimDeviceSpec
    from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
    from simulators.runner import parse_scenario
    from simulators.world import World, attitude_matrix

    data = yaml.safe_load(scenario.read_text())
    dev = next(d for d in data.pop("devices") if d["name"] == "lidar_bow")
    clock = SimClock(1_750_000_000 * NS, speed=0)
    mount = Mount(**dev["mount"])
    opts = Xt32SimOptions(rpm=dev.get("rpm", 600), return_mode="last")
    world = World(parse_scenario(data), clock.start_ns)
    sim = HesaiXt32Sim(SimDeviceSpec("lidar_bow", "hesai_xt32", mount, None, opts), world, clock)
    xyz, refl, label = sim.labelled_points(sim.render_frame(rev))
    t_mid = sim.rev_start_ns(rev) + int(30e9 / opts.rpm)
    st = world.own_state(t_mid)
    rot = attitude_matrix(st["heading"], st["pitch"], st["roll"])  # body -> NED
    tgt = world.target_ned(t_mid).reshape(-1, 2)
    rel = np.c_[tgt - st["ned"][:2], np.full(len(tgt), -st["ned"][2])]
    centres = rel @ rot  # R^T (ned - own): NED -> body
    return xyz, refl, label, centres, world


def sim_frame(scenario: Path, rev: int) -> SimFrame:
    """``render_xt32`` through the pipeline's filters and 0.2 m voxels."""
    xyz, inten, label, centres, world = render_xt32(scenario, rev)
    keep = range_mask(xyz, 3.0, 200.0) & ~box_mask(xyz, (-6, -2, -4), (3, 2, 0.5))
    keep &= ~water_mask(xyz, inten, 0.0, 0.6, 10.0, 1.0)
    keep &= ~spray_mask(xyz, inten, 10.0, 10.0)
    v = voxel_downsample(xyz[keep], inten[keep], 0.2)
    truth = np.empty(len(v.xyz), np.int64)
    truth[v.inverse] = label[keep]  # a voxel takes the label of (one of) its points
    return SimFrame(f"{scenario.stem}#{rev}", v.xyz, v.intensity, v.count, truth, centres,
                    [t.id for t in world.targets],
                    np.array([t.dims()[0] for t in world.targets]), xyz)


# --- methods -----------------------------------------------------------------------------------
def _agglomerative(f: SimFrame, n_true: int) -> np.ndarray:
    from sklearn.cluster import AgglomerativeClustering

    raw = AgglomerativeClustering(n_clusters=None, distance_threshold=1.0,
                                  linkage="single").fit_predict(f.xyz)
    return keep_large(raw, f.count, MIN_POINTS)


def _spectral(f: SimFrame, n_true: int) -> np.ndarray:
    from sklearn.cluster import SpectralClustering

    n = max(1, min(n_true, len(f.xyz) - 1))
    with warnings.catch_warnings():  # the kNN graph of separate objects is disconnected
        warnings.simplefilter("ignore", UserWarning)
        raw = SpectralClustering(n_clusters=n, affinity="nearest_neighbors", n_neighbors=10,
                                 assign_labels="cluster_qr", random_state=0).fit_predict(f.xyz)
    return keep_large(raw, f.count, MIN_POINTS)


def _gmm(f: SimFrame, n_true: int) -> np.ndarray:
    from sklearn.mixture import GaussianMixture

    n = max(1, min(n_true, len(f.xyz)))
    raw = GaussianMixture(n_components=n, covariance_type="full",
                          random_state=0).fit_predict(f.xyz)
    return keep_large(raw, f.count, MIN_POINTS)


def _ours(method: str) -> Callable[[SimFrame, int], np.ndarray]:
    cfg = ClusterConfig(method=method)  # type: ignore[arg-type]
    return lambda f, n_true: cluster(f.xyz, cfg, f.count)


METHODS: dict[str, Callable[[SimFrame, int], np.ndarray]] = {
    "PCA-K-Means": _ours("pca_kmeans"),
    "DBSCAN (eps 1, 5)": _ours("dbscan"),
    "Agglomerative (single, 1 m)": _agglomerative,
    "Spectral (k = truth)": _spectral,
    "Gaussian mixture (k = truth)": _gmm,
    "voxel_cc (fast default)": _ours("voxel_cc"),
    "grid (default)": _ours("grid"),
}


def clusters_of(f: SimFrame, labels: np.ndarray, pca: bool = False) -> list[Cluster]:
    """Labels to :class:`Cluster` objects in label order (``pca``: with extremities)."""
    order = np.argsort(labels, kind="stable")
    order = order[labels[order] >= 0]
    groups = np.split(order, np.flatnonzero(np.diff(labels[order])) + 1) if order.size else []
    ext = pca_kmeans_clusters(f.xyz, ClusterConfig(method="pca_kmeans"), f.count) if pca else None
    return [Cluster(f.xyz[g], f.intensity[g], f.count[g],
                    None if ext is None else ext.extremities[i],
                    None if ext is None else ext.centroids[i]) for i, g in enumerate(groups)]


# --- metrics -----------------------------------------------------------------------------------
def quality(xyz: np.ndarray, labels: np.ndarray) -> dict[str, float | None]:
    """Silhouette, Davies-Bouldin, Calinski-Harabasz on the clustered points (None: < 2)."""
    from sklearn.metrics import (
        calinski_harabasz_score,
        davies_bouldin_score,
        silhouette_score,
    )

    m = labels >= 0
    x, lab = np.asarray(xyz[m], np.float64), labels[m]
    k = np.unique(lab).size
    if k < 2 or k >= len(lab):
        return {"silhouette": None, "davies_bouldin": None, "calinski_harabasz": None}
    n = min(SIL_SAMPLE, len(lab))
    return {"silhouette": float(silhouette_score(x, lab, sample_size=n, random_state=0)),
            "davies_bouldin": float(davies_bouldin_score(x, lab)),
            "calinski_harabasz": float(calinski_harabasz_score(x, lab))}


def segmentation(truth: np.ndarray, labels: np.ndarray, weights: np.ndarray | None = None
                 ) -> dict[str, Any]:
    """Found / split / merged objects and adjusted Rand against per-point truth labels.

    ``truth`` >= 0 are objects, < 0 background; ``labels`` >= 0 clusters, -1 noise; shares
    are of raw points (``weights``). See the module docstring for the definitions.
    """
    from sklearn.metrics import adjusted_rand_score

    w = np.ones(len(truth)) if weights is None else np.asarray(weights, np.float64)
    objs = np.unique(truth[truth >= 0])
    clus = np.unique(labels[labels >= 0])
    if objs.size == 0:
        return {"objects": 0, "found": 0, "split": 0, "merged": 0, "ari": None}
    ti = np.searchsorted(objs, truth)
    ci = np.searchsorted(clus, labels)
    m = (truth >= 0) & (labels >= 0)
    table = np.zeros((objs.size, max(clus.size, 1)))  # raw points of object i in cluster j
    np.add.at(table, (ti[m], ci[m]), w[m])
    size = np.bincount(ti[truth >= 0], weights=w[truth >= 0], minlength=objs.size)
    share = table / size[:, None]
    found = share.max(axis=1) > 0.5
    split = (share > 0.2).sum(axis=1) > 1
    merged = (share > 0.2).sum(axis=0) > 1
    o = truth >= 0
    return {"objects": int(objs.size), "found": int(found.sum()), "split": int(split.sum()),
            "merged": int(merged.sum()),
            "ari": float(adjusted_rand_score(truth[o], labels[o]))}


def range_errors(dets: list[Any], centres: np.ndarray, lengths: np.ndarray | None = None
                 ) -> tuple[list[tuple[float, float]], int]:
    """(measured, true) horizontal ranges of the detections matched to their nearest truth
    centre, and how many detections were too far from every centre (clutter)."""
    pairs, clutter = [], 0
    for d in dets:
        p = np.asarray(d.position[:2], np.float64)
        dist = np.hypot(*(centres[:, :2] - p).T)
        j = int(np.argmin(dist))
        gate = max(15.0, float(lengths[j]) if lengths is not None else 0.0)
        if dist[j] > gate:
            clutter += 1
            continue
        pairs.append((float(np.hypot(*p)), float(np.hypot(*centres[j, :2]))))
    return pairs, clutter


def rmse_mae_r2(pairs: list[tuple[float, float]]) -> dict[str, float | None]:
    if not pairs:
        return {"rmse_m": None, "mae_m": None, "r2": None}
    a = np.asarray(pairs)
    err = a[:, 0] - a[:, 1]
    ss_tot = float(((a[:, 1] - a[:, 1].mean()) ** 2).sum())
    return {"rmse_m": float(np.sqrt((err ** 2).mean())), "mae_m": float(np.abs(err).mean()),
            "r2": float(1 - (err ** 2).sum() / ss_tot) if ss_tot > 0 else None}


# --- the study ---------------------------------------------------------------------------------
def frames(quick: bool) -> list[SimFrame]:
    """The benchmark frames: one harbour revolution (quick), else eight revolutions of each
    scenario, 1.5 s apart so the targets move between them."""
    if quick:
        return [sim_frame(SCENARIOS[0], 0)]
    return [sim_frame(s, rev) for s in SCENARIOS for rev in range(0, 120, 15)]


def run_method(name: str, fn: Callable[[SimFrame, int], np.ndarray], fs: list[SimFrame]
               ) -> dict[str, Any]:
    rows, pairs, clutter, times = [], [], 0, []
    for f in fs:
        n_true = int(np.unique(f.truth[f.truth >= 0]).size)
        t0 = time.perf_counter()
        labels = fn(f, n_true)
        times.append(time.perf_counter() - t0)
        dets = detections_from(clusters_of(f, labels, pca=name.startswith("PCA")), 0, "sim")
        p, c = range_errors(dets, f.centres, f.lengths)
        pairs += p
        clutter += c
        rows.append({**quality(f.xyz, labels), **segmentation(f.truth, labels, f.count),
                     "clusters": int(labels.max()) + 1 if labels.size else 0})

    def mean(key: str) -> float | None:
        vals = [r[key] for r in rows if r[key] is not None]
        return float(np.mean(vals)) if vals else None

    return {"method": name, "frames": len(fs),
            "silhouette": mean("silhouette"), "davies_bouldin": mean("davies_bouldin"),
            "calinski_harabasz": mean("calinski_harabasz"),
            "time_s_median": float(np.median(times)), "time_s_mean": float(np.mean(times)),
            **rmse_mae_r2(pairs), "matched": len(pairs), "clutter": clutter,
            "ari": mean("ari"), "clusters": sum(r["clusters"] for r in rows),
            **{k: sum(r[k] for r in rows) for k in ("objects", "found", "split", "merged")}}


def _f(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def tables(results: list[dict[str, Any]]) -> str:
    """Paper 000's Tables 2 and 3, then the segmentation table, as tab-separated text."""
    out = ["Table 2: Clustering Performance and Computation Time Benchmark.", "",
           "Algorithm\tSilhouette Score\tDavies-Bouldin Index\tCalinski-Harabasz Index\t"
           "Computation Time (s)"]
    out += [f"{r['method']}\t{_f(r['silhouette'], '.2f')}\t{_f(r['davies_bouldin'], '.2f')}\t"
            f"{_f(r['calinski_harabasz'], '.0f')}\t{_f(r['time_s_median'], '.4f')}"
            for r in results]
    out += ["", "Table 3: Distance Estimation Accuracy By Clustering Algorithm.", "",
            "Algorithm\tRMSE (m)\tMAE (m)\tR^2\tmatched\tclutter"]
    out += [f"{r['method']}\t{_f(r['rmse_m'], '.2f')}\t{_f(r['mae_m'], '.2f')}\t"
            f"{_f(r['r2'], '.3f')}\t{r['matched']}\t{r['clutter']}" for r in results]
    out += ["", "Segmentation against the simulator's per-point labels (sums over frames).", "",
            "Algorithm\tARI\tobjects\tfound\tsplit\tmerged\tclusters"]
    out += [f"{r['method']}\t{_f(r['ari'], '.3f')}\t{r['objects']}\t{r['found']}\t{r['split']}"
            f"\t{r['merged']}\t{r['clusters']}" for r in results]
    return "\n".join(out)


def plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("silhouette", "Silhouette (higher better)"),
              ("davies_bouldin", "Davies-Bouldin (lower better)"),
              ("calinski_harabasz", "Calinski-Harabasz (higher better)"),
              ("time_s_median", "Time per frame (s, log)"),
              ("rmse_m", "Range RMSE (m)"), ("mae_m", "Range MAE (m)"),
              ("ari", "Adjusted Rand vs truth"), ("found_frac", "Objects found (share)")]
    names = [r["method"] for r in results]
    fig, axes = plt.subplots(2, 4, figsize=(18, 8))
    for ax, (key, title) in zip(axes.ravel(), panels, strict=True):
        vals = [(r["found"] / r["objects"] if r["objects"] else 0.0) if key == "found_frac"
                else (r[key] if r[key] is not None else 0.0) for r in results]
        ax.barh(range(len(names)), vals, color=[f"C{i}" for i in range(len(names))])
        ax.set_yticks(range(len(names)), names if ax in axes[:, 0] else [""] * len(names),
                      fontsize=8)
        ax.invert_yaxis()
        ax.set_title(title, fontsize=10)
        if key == "time_s_median":
            ax.set_xscale("log")
    fig.suptitle("Clustering benchmark on simulated XT32 frames (harbour, four_targets)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    """``edge bench clustering``: the tables on stdout, clustering.json and clustering.png."""
    out = Path(getattr(args, "out", None) or "bench/out")
    out.mkdir(parents=True, exist_ok=True)
    fs = frames(bool(getattr(args, "quick", False)))
    results = []
    for name, fn in METHODS.items():
        print(f"clustering: {name} on {len(fs)} frames", flush=True)
        results.append(run_method(name, fn, fs))
    text = tables(results)
    print(text)
    doc = {"frames": [f.name for f in fs], "voxel_m": 0.2, "min_cluster_points": MIN_POINTS,
           "agglomerative_linkage": "single", "agglomerative_threshold_m": 1.0,
           "silhouette_sample": SIL_SAMPLE, "results": results}
    (out / "clustering.json").write_text(json.dumps(doc, indent=2))
    plot(results, out / "clustering.png")
    print(f"wrote {out / 'clustering.json'} and {out / 'clustering.png'}")
    return 0
