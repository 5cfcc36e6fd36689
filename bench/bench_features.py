"""Benchmark: the 19 cluster features of paper 001, time per cluster, on one core.

Clusters of 50 to 5000 points shaped like what the LiDAR returns from a vessel (the two faces
it sees of a hull box plus a cabin, with range noise) and integer intensities. For each size:

- one: ``cluster_features`` on one cluster, without Moran/Geary (``spatial=False``) and with
  them (k = 8 nearest neighbours);
- batch: ``batch_features`` on 40 clusters of that size at once, time per cluster.

Then a frame like the paper's test scan: 40 targets of mixed sizes (50..2000 points). The
paper reports 3.5 ms per target without Moran/Geary and 120 ms with them (Python 3.12, a
laptop); the issue's goal is under 0.5 ms per cluster without them. Medians in ms. Writes
bench/out/features.json. Run: ``PYTHONPATH=. python bench/bench_features.py``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import scipy  # noqa: E402

from bench.common import cpu_model, measure, pin_one_core  # noqa: E402
from edge.perception.features import batch_features, cluster_features  # noqa: E402

SIZES = (50, 100, 200, 500, 1000, 2000, 5000)
GOAL_MS = 0.5


def vessel_cluster(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Points on the near two faces of a hull (L x B x D) and a cabin, 20-80 m away."""
    length, beam = rng.uniform(5, 30), rng.uniform(2, 8)
    depth = rng.uniform(1.0, 3.0)
    face = rng.integers(0, 3, n)  # 0: side, 1: stern, 2: cabin
    u, v = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    x = np.where(face == 0, u * length, np.where(face == 1, 0.0, u * length * 0.4))
    y = np.where(face == 0, 0.0, np.where(face == 1, u * beam, beam * 0.5))
    z = np.where(face == 2, -depth - v * depth, -v * depth)  # FRD: up is negative z
    p = np.c_[x, y, z] + rng.normal(0, 0.03, (n, 3))
    yaw = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    p = p @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    p[:, :2] += rng.uniform(20, 80) * np.array([np.cos(yaw / 2), np.sin(yaw / 2)])
    t = np.clip(np.where(face == 2, 120, 60) + rng.normal(0, 15, n), 0, 255).round()
    return p.astype(np.float32), t.astype(np.float32)


def median_ms(times: list[float], per: int = 1) -> float:
    return statistics.median(times) * 1e3 / per


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=0.4, help="time per case")
    ap.add_argument("--k", type=int, default=8, help="neighbours for Moran/Geary")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "features.json")
    args = ap.parse_args()
    core = pin_one_core()
    rng = np.random.default_rng(2024)
    rows = []
    print(f"{'points':>7} {'one, no M/G':>12} {'one, M/G':>10} {'batch40, no M/G':>16} "
          f"{'batch40, M/G':>13}   (ms per cluster, median)")
    for n in SIZES:
        one = vessel_cluster(rng, n)
        many = [vessel_cluster(rng, n) for _ in range(40)]
        sec = args.seconds
        row = {
            "points": n,
            "one_no_spatial_ms": median_ms(measure(
                lambda one=one: cluster_features(*one, spatial=False), sec)),
            "one_spatial_ms": median_ms(measure(
                lambda one=one: cluster_features(*one, k=args.k), sec)),
            "batch40_no_spatial_ms": median_ms(measure(
                lambda many=many: batch_features(many, spatial=False), sec), 40),
            "batch40_spatial_ms": median_ms(measure(
                lambda many=many: batch_features(many, k=args.k), sec, min_runs=3), 40),
        }
        rows.append(row)
        print(f"{n:>7} {row['one_no_spatial_ms']:>12.4f} {row['one_spatial_ms']:>10.4f} "
              f"{row['batch40_no_spatial_ms']:>16.4f} {row['batch40_spatial_ms']:>13.4f}")

    sizes = np.exp(rng.uniform(np.log(50), np.log(2000), 40)).astype(int)
    frame = [vessel_cluster(rng, int(n)) for n in sizes]
    scan = {
        "clusters": 40,
        "points": int(sizes.sum()),
        "loop_no_spatial_ms": median_ms(measure(
            lambda: [cluster_features(*c, spatial=False) for c in frame], args.seconds), 40),
        "loop_spatial_ms": median_ms(measure(
            lambda: [cluster_features(*c, k=args.k) for c in frame], args.seconds), 40),
        "batch_no_spatial_ms": median_ms(measure(
            lambda: batch_features(frame, spatial=False), args.seconds), 40),
        "batch_spatial_ms": median_ms(measure(
            lambda: batch_features(frame, k=args.k), args.seconds), 40),
        "paper_no_spatial_ms": 3.5,
        "paper_spatial_ms": 120.0,
    }
    print(f"\npaper-like scan: 40 clusters, {scan['points']} points, ms per cluster (median):")
    print(f"  one call each: {scan['loop_no_spatial_ms']:.4f} without Moran/Geary, "
          f"{scan['loop_spatial_ms']:.4f} with")
    print(f"  one batch:     {scan['batch_no_spatial_ms']:.4f} without, "
          f"{scan['batch_spatial_ms']:.4f} with")
    print(f"  paper 001:     {scan['paper_no_spatial_ms']} without, {scan['paper_spatial_ms']} with")
    worst = max(r["one_no_spatial_ms"] for r in rows)
    print(f"\ngoal < {GOAL_MS} ms per cluster without Moran/Geary: worst single call "
          f"{worst:.4f} ms ({'met' if worst < GOAL_MS else 'NOT met'})")

    result = {
        "bench": "cluster_features",
        "cpu": cpu_model(), "core": core, "python": platform.python_version(),
        "numpy": np.__version__, "scipy": scipy.__version__, "k": args.k,
        "goal_ms_per_cluster_no_spatial": GOAL_MS,
        "sizes": rows, "scan": scan,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
