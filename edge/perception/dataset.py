"""The labelled cluster set the classifier is trained on, built from simulated scenarios.

Paper 001 trains its Random Forest "from labelled clusters". Here the labels come from the
simulator's ground truth: every return carries the index of the target it hit, so grouping a
frame's points by that index is a perfect segmentation, and each group's class is the class
of the scenario target behind it. Many random scenarios (each class in varied sizes, at
15..150 m, from every aspect, with the own ship rolling in varied seas) give a set in which
each class is seen the way the sensor would see it, including partly occluded and, at long
range, barely resolved.

This module holds no simulator code (``edge`` never imports ``simulators``): the scenarios
are plain dicts in the simulator's scenario schema, and the rendering is a callable passed in
(``plugins.tools.train_classifier.render_xt32`` ray-casts them with the Hesai XT32 simulator).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from edge.perception.voxel import voxel_downsample
from edge.progress import Progress

_LOG = logging.getLogger(__name__)

CLASSES: tuple[str, ...] = ("quay", "motor_boat", "sailing_boat", "ship", "buoy")

# (length, width, height) ranges in metres per class; width and height are drawn as ratios
# where the class's proportions matter more than its absolute size.
_SIZES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "motor_boat": ((5.0, 16.0), (0.28, 0.42), (1.8, 4.5)),     # W/L, H (m)
    "sailing_boat": ((6.0, 20.0), (0.25, 0.38), (1.1, 1.6)),   # W/L, H/L (mast)
    "ship": ((30.0, 140.0), (0.13, 0.2), (10.0, 35.0)),        # W/L, H (m)
    "buoy": ((0.6, 3.0), (1.0, 1.0), (1.0, 4.5)),              # W = L, H (m)
    "quay": ((20.0, 160.0), (4.0, 20.0), (0.8, 3.0)),          # W (m), H (m)
}
# The simulator's class defaults (simulators.world.DEFAULT_REFLECTIVITY, which ``edge`` cannot
# import; a test keeps the two equal): % of a Lambertian target, above 100 retro-reflective.
_REFLECTIVITY = {"motor_boat": 70.0, "sailing_boat": 70.0, "ship": 15.0, "buoy": 150.0,
                 "quay": 30.0}
# Around each class default by a factor 0.5..2, except ships: bare dark steel (the default,
# 15 %) to white-painted coasters and ferries (~80 %), so a ship's brightness does not give
# its class away and a white one is not taken for a boat.
_REFLECTIVITY_FACTOR = {"ship": (0.5, 6.0)}
# Hull finishes the simulator models (simulators.lidar_physics.SURFACES) and how often a hull
# of the set wears each; quays and buoys stay matte.
_HULL_SURFACES = ("matte", "dark", "wet")
_HULL_SURFACE_P = (0.7, 0.15, 0.15)
_HULLS = ("motor_boat", "sailing_boat", "ship")
FOG_SHARE = 0.15  # scenarios in fog (LiDAR extinction), visibility log-uniform in FOG_VIS_M
FOG_VIS_M = (300.0, 3000.0)


@dataclass(frozen=True)
class LabelledFrame:
    """One rendered frame in the body frame: every return with its ground-truth target index
    (< 0: water, spray, nothing) and the class of each target index."""

    xyz: np.ndarray  # (N, 3) float32
    intensity: np.ndarray  # (N,) float32
    label: np.ndarray  # (N,) int
    classes: tuple[str, ...]


@dataclass
class ClusterSet:
    """Features, class names, the scenario each cluster came from (for grouped CV), its point
    count and its range (for reporting)."""

    X: np.ndarray  # (M, n_features) float32
    y: np.ndarray  # (M,) str
    groups: np.ndarray  # (M,) int
    n_points: np.ndarray  # (M,) int
    range_m: np.ndarray  # (M,) float
    params: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.y)

    def counts(self) -> dict[str, int]:
        names, n = np.unique(self.y, return_counts=True)
        return {str(a): int(b) for a, b in zip(names, n, strict=True)}


Renderer = Callable[[dict[str, Any], int], list[LabelledFrame]]
Featurizer = Callable[[list[tuple[np.ndarray, np.ndarray]]], np.ndarray]  # -> (M, n_features)


def random_size(cls: str, rng: np.random.Generator) -> dict[str, float]:
    """A plausible random hull size of class ``cls`` (scenario `size` block, metres)."""
    (l0, l1), (a0, a1), (b0, b1) = _SIZES[cls]
    length = float(np.exp(rng.uniform(math.log(l0), math.log(l1))))
    if cls == "buoy":
        width, height = length, rng.uniform(b0, b1)
    elif cls == "quay":
        width, height = rng.uniform(a0, a1), rng.uniform(b0, b1)
    elif cls == "sailing_boat":
        width, height = length * rng.uniform(a0, a1), length * rng.uniform(b0, b1)
    else:
        width, height = length * rng.uniform(a0, a1), rng.uniform(b0, b1)
        if cls == "ship":
            height = min(height, 0.35 * length)
    return {"length": round(length, 2), "width": round(float(width), 2),
            "height": round(float(height), 2)}


def random_scenario(rng: np.random.Generator, n_targets: tuple[int, int] = (2, 5),
                    range_m: tuple[float, float] = (15.0, 150.0),
                    classes: Sequence[str] = CLASSES) -> dict[str, Any]:
    """A random scenario dict (the simulator's scenario schema).

    Targets sit at spread-out bearings (less mutual occlusion), at ranges drawn uniformly
    within ``range_m`` but never so close that a long hull reaches the own ship, with random
    course (hence aspect), speed, reflectivity (a factor 0.5..2 of the simulator's class
    default, 0.5..6 for ships, so intensity alone does not give the class away), hull
    finish (matte, dark or wet) and size. The sea state, own-ship motion, sensor height, spray and fog vary too;
    one ``hesai_xt32`` device block holds the mount.
    """
    n = int(rng.integers(n_targets[0], n_targets[1] + 1))
    slot = 360.0 / n
    first = rng.uniform(0.0, 360.0)
    targets = []
    for i in range(n):
        cls = str(rng.choice(list(classes)))
        size = random_size(cls, rng)
        r_min = max(range_m[0], 0.55 * size["length"] + 6.0)
        r = rng.uniform(min(r_min, range_m[1] - 1.0), range_m[1])
        bearing = (first + i * slot + rng.uniform(-0.3, 0.3) * slot) % 360.0
        speed = 0.0 if cls in ("quay", "buoy") else float(rng.uniform(0.0, 8.0))
        lo, hi = _REFLECTIVITY_FACTOR.get(cls, (0.5, 2.0))
        refl = _REFLECTIVITY[cls] * float(np.exp(rng.uniform(math.log(lo), math.log(hi))))
        surface = (str(rng.choice(_HULL_SURFACES, p=_HULL_SURFACE_P)) if cls in _HULLS
                   else "matte")
        targets.append({
            "id": f"t{i}", "class": cls,
            "position": {"range": round(float(r), 2), "bearing_deg": round(float(bearing), 2)},
            "course_deg": round(float(rng.uniform(0.0, 360.0)), 1), "speed_mps": round(speed, 2),
            "size": size, "reflectivity": round(float(np.clip(refl, 1.0, 255.0)), 1),
            "surface": surface})
    sea = float(rng.uniform(0.0, 1.0))  # 0 calm .. 1 rough
    fog = rng.uniform() < FOG_SHARE
    visibility = float(np.exp(rng.uniform(*np.log(FOG_VIS_M))))
    return {
        "seed": int(rng.integers(0, 2**31 - 1)),
        "origin": {"lat": 63.44, "lon": 10.4},
        "own_ship": {
            "heading_deg": round(float(rng.uniform(0.0, 360.0)), 1),
            "speed_mps": round(float(rng.uniform(0.0, 5.0)), 2),
            "waves": {"roll_amp_deg": round(6.0 * sea * float(rng.uniform(0.3, 1.0)), 2),
                      "pitch_amp_deg": round(3.0 * sea * float(rng.uniform(0.3, 1.0)), 2),
                      "heave_amp_m": round(0.5 * sea, 2),
                      "period_s": round(float(rng.uniform(4.0, 9.0)), 2)}},
        "targets": targets,
        "water": {"wave_height_m": round(0.1 + 1.2 * sea, 2),
                  "wave_direction_deg": round(float(rng.uniform(0.0, 360.0)), 1)},
        "spray": {"points_per_frame": int(rng.integers(0, 80))},
        "visibility_m": round(visibility) if fog else None,
        "devices": [{"sim": "hesai_xt32", "gps_target": None, "ptc_listen": None,
                     "mount": {"x": round(float(rng.uniform(0.0, 3.0)), 2),
                               "z": round(float(rng.uniform(-4.0, -1.5)), 2)}}],
    }


def split_clusters(frame: LabelledFrame, min_points: int = 20, voxel_m: float = 0.0
                   ) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """Ground-truth segmentation: one (xyz, intensity, class) per target with enough returns.

    ``voxel_m`` > 0 downsamples each cluster the way the pipeline does before clustering;
    ``min_points`` applies after it.
    """
    keep = frame.label >= 0
    lab = frame.label[keep]
    if lab.size == 0:
        return []
    xyz, inten = frame.xyz[keep], frame.intensity[keep]
    order = np.argsort(lab, kind="stable")
    sl = lab[order]
    out = []
    for idx in np.split(order, np.flatnonzero(np.diff(sl)) + 1):
        c_xyz, c_int = xyz[idx], inten[idx]
        if voxel_m > 0:
            v = voxel_downsample(c_xyz, c_int, voxel_m)
            c_xyz, c_int = v.xyz, v.intensity
        if len(c_xyz) >= min_points:
            out.append((c_xyz.astype(np.float32), c_int.astype(np.float32),
                        frame.classes[int(lab[idx[0]])]))
    return out


def default_featurizer(clusters: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Paper 001's 19 features, exactly as ``ClusterClassifier`` computes them at run time."""
    from edge.perception.features import batch_features

    return np.asarray(batch_features(clusters), dtype=np.float32)


def scenario_clusters(scenario: dict[str, Any], frames: int, render: Renderer,
                      featurize: Featurizer, min_points: int, voxel_m: float
                      ) -> tuple[list[np.ndarray], list[str], list[int], list[float]]:
    """Render one scenario and featurize its clusters: (features, classes, sizes, ranges)."""
    clusters, ys, ns, rs = [], [], [], []
    for frame in render(scenario, frames):
        for xyz, inten, cls in split_clusters(frame, min_points, voxel_m):
            clusters.append((xyz, inten))
            ys.append(cls)
            ns.append(len(xyz))
            rs.append(float(np.linalg.norm(xyz[:, :2].mean(axis=0))))
    feats = list(featurize(clusters)) if clusters else []
    return feats, ys, ns, rs


def build_dataset(n_scenarios: int, frames_per_scenario: int, seed: int, render: Renderer,
                  featurize: Featurizer = default_featurizer, jobs: int = 1,
                  min_points: int = 20, voxel_m: float = 0.2,
                  progress: Callable[[int, int, float, str], None] | None | bool = True,
                  scenarios: Sequence[dict[str, Any]] | None = None) -> ClusterSet:
    """Render ``n_scenarios`` random scenarios (from ``seed``) and featurize every target
    cluster with at least ``min_points`` points. ``groups`` is the scenario index, so grouped
    cross-validation never sees one scenario on both sides. ``scenarios`` replaces the
    random ones (tests). ``render`` and ``featurize`` must be picklable for ``jobs`` > 1.
    """
    if scenarios is None:
        rng = np.random.default_rng(seed)
        scenarios = [random_scenario(rng) for _ in range(n_scenarios)]
    total = len(scenarios)
    if progress is True:
        progress = Progress("scenarios")
    job = partial(scenario_clusters, frames=frames_per_scenario, render=render,
                  featurize=featurize, min_points=min_points, voxel_m=voxel_m)
    X: list[np.ndarray] = []
    y: list[str] = []
    g: list[int] = []
    n_pts: list[int] = []
    rngs: list[float] = []
    t0 = time.monotonic()

    def take(i: int, res: tuple[list[np.ndarray], list[str], list[int], list[float]]) -> None:
        X.extend(res[0])
        y.extend(res[1])
        g.extend([i] * len(res[1]))
        n_pts.extend(res[2])
        rngs.extend(res[3])
        if callable(progress):
            progress(i + 1, total, t0, f"clusters {len(y)}  ")

    if jobs > 1 and total > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for i, res in enumerate(pool.map(job, scenarios, chunksize=4)):
                take(i, res)
    else:
        for i, sc in enumerate(scenarios):
            take(i, job(sc))
    width = X[0].shape[0] if X else 0
    return ClusterSet(np.asarray(X, np.float32).reshape(len(y), width), np.asarray(y, dtype=str),
                      np.asarray(g, np.int64), np.asarray(n_pts, np.int64),
                      np.asarray(rngs, np.float64),
                      {"scenarios": total, "frames_per_scenario": frames_per_scenario,
                       "seed": seed, "min_points": min_points, "voxel_m": voxel_m})
