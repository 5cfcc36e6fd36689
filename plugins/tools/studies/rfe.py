"""Recursive feature elimination of paper 001's 19 cluster features: features vs accuracy vs time.

Paper 001 (section 3.5 and Figs. 18-21) eliminates features one at a time by importance,
retrains the Random Forest on every remaining set, scores it with 5-fold cross-validation and
measures the feature extraction time T1 of each set. Here:

- the elimination order comes from scikit-learn's ``RFE`` (step 1) with the paper's forest,
  fitted on the whole labelled set: at each step the feature of lowest impurity importance
  (MDI, as in the paper) among those left is dropped, and the importances are recomputed;
- every kept set (19 down to 1 features) is scored by grouped stratified k-fold accuracy (no
  scenario on both sides), optionally for several forest sizes (the paper's 64..128 trees);
- T1 per cluster is the time of ``batch_features`` over a frame of real rendered clusters (the
  paper's 40-target scan), with ``spatial`` on only when Moran's I or Geary's C is kept: the
  other 17 come out of one vectorised pass, so T1 is a step, dominated by that pair.

The ranking is fitted on the same set the accuracies are measured on, as in the paper; the
accuracies of small sets are therefore slightly optimistic.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.perception.classifier import FEATURE_K
from edge.perception.dataset import ClusterSet
from edge.perception.features import FEATURE_NAMES, SPATIAL_FEATURES, batch_features
from edge.perception.training import PAPER_RF, class_order


def _forest(n_trees: int, seed: int, jobs: int) -> Any:
    from sklearn.ensemble import RandomForestClassifier

    return RandomForestClassifier(**{**PAPER_RF, "n_estimators": n_trees},
                                  random_state=seed, n_jobs=jobs)


def elimination_order(X: np.ndarray, y: np.ndarray, n_trees: int = 128, seed: int = 0,
                      jobs: int = 1) -> list[int]:
    """Feature columns in the order RFE eliminates them, first dropped first, last kept last."""
    from sklearn.feature_selection import RFE

    rfe = RFE(_forest(n_trees, seed, jobs), n_features_to_select=1, step=1).fit(X, y)
    # ranking_ is 1 for the survivor, 2 for the last one dropped, ..., n for the first.
    return [int(i) for i in np.argsort(-rfe.ranking_, kind="stable")]


def grouped_accuracy(X: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5,
                     n_trees: int = 128, seed: int = 0, jobs: int = 1) -> list[float]:
    """Accuracy of each fold of grouped stratified k-fold cross-validation."""
    from sklearn.model_selection import StratifiedGroupKFold

    cv = StratifiedGroupKFold(n_splits=folds, shuffle=True, random_state=seed)
    accs = []
    for tr, te in cv.split(X, y, groups):
        rf = _forest(n_trees, seed, jobs).fit(X[tr], y[tr])
        accs.append(float(np.mean(rf.predict(X[te]) == y[te])))
    return accs


def extraction_time(clusters: Sequence[tuple[np.ndarray, np.ndarray]], spatial: bool,
                    repeats: int = 20) -> dict[str, float]:
    """Per-cluster feature extraction time (s) of one ``batch_features`` call over all
    ``clusters``: median and std over ``repeats`` runs."""
    runs = []
    batch_features(clusters, k=FEATURE_K, spatial=spatial)  # warm-up
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        batch_features(clusters, k=FEATURE_K, spatial=spatial)
        runs.append((time.perf_counter() - t0) / max(1, len(clusters)))
    return {"median_s": float(np.median(runs)), "std_s": float(np.std(runs))}


def rfe_study(data: ClusterSet, timing_clusters: Sequence[tuple[np.ndarray, np.ndarray]],
              folds: int = 5, trees: Sequence[int] = (128,), seed: int = 0, jobs: int = 1,
              repeats: int = 20, names: Sequence[str] = FEATURE_NAMES,
              verbose: bool = True) -> dict[str, Any]:
    """The whole study on a labelled set; ``timing_clusters`` are raw (xyz, intensity) pairs."""
    classes = class_order(data.y)
    y = np.array([classes.index(c) for c in data.y])
    X = np.nan_to_num(np.asarray(data.X, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    t0 = time.monotonic()
    order = elimination_order(X, y, max(trees), seed, jobs)
    if verbose:
        print(f"elimination order ({time.monotonic() - t0:.1f} s): "
              + ", ".join(names[i] for i in order), file=sys.stderr, flush=True)
    times = {sp: extraction_time(timing_clusters, sp, repeats) for sp in (False, True)}
    rows = []
    n = len(order)
    for kept_n in range(n, 0, -1):
        kept = sorted(order[n - kept_n:])
        kept_names = [names[i] for i in kept]
        spatial = any(s in kept_names for s in SPATIAL_FEATURES)
        acc: dict[str, dict[str, Any]] = {}
        means = []
        for t in trees:
            folds_acc = grouped_accuracy(X[:, kept], y, data.groups, folds, t, seed, jobs)
            means.append(float(np.mean(folds_acc)))
            acc[str(t)] = {"mean": means[-1], "std": float(np.std(folds_acc)),
                           "folds": [round(a, 4) for a in folds_acc]}
        rows.append({"n_features": kept_n, "features": kept_names,
                     "dropped_next": names[order[n - kept_n]], "spatial": spatial,
                     "accuracy": acc, "extraction_ms_per_cluster": times[spatial]["median_s"] * 1e3,
                     "extraction_ms_std": times[spatial]["std_s"] * 1e3})
        if verbose:
            print(f"{kept_n:2d} features: accuracy {max(means):.4f}  "
                  f"(elapsed {time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)
    return {"study": "rfe", "folds": folds, "trees": list(trees), "seed": seed,
            "clusters": len(y), "class_counts": data.counts(), "dataset": data.params,
            "elimination_order": [names[i] for i in order],
            "timing": {"clusters": len(timing_clusters), "repeats": repeats,
                       "ms_per_cluster_without_spatial": times[False]["median_s"] * 1e3,
                       "ms_per_cluster_with_spatial": times[True]["median_s"] * 1e3},
            "rows": rows}


def format_table(result: dict[str, Any]) -> str:
    trees = [str(t) for t in result["trees"]]
    head = f"{'kept':>4} " + " ".join(f"{'acc@' + t:>9}" for t in trees)
    lines = [f"RFE on {result['clusters']} clusters {json.dumps(result['class_counts'])}, "
             f"{result['folds']}-fold grouped CV; T1 over {result['timing']['clusters']} "
             "clusters",
             head + f" {'T1 ms/cl':>9}  next dropped"]
    for r in result["rows"]:
        accs = " ".join(f"{r['accuracy'][t]['mean']:9.4f}" for t in trees)
        lines.append(f"{r['n_features']:>4} {accs} {r['extraction_ms_per_cluster']:9.4f}  "
                     f"{r['dropped_next']}")
    return "\n".join(lines)


def plot(result: dict[str, Any], path: Path) -> Path:
    """Accuracy and T1 against the number of features, the feature dropped at each step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    n = [r["n_features"] for r in rows]
    fig, ax = plt.subplots(figsize=(10, 5.5))
    for t in result["trees"]:
        ax.plot(n, [r["accuracy"][str(t)]["mean"] * 100 for r in rows], "o-",
                label=f"accuracy, {t} trees")
    ax.set_xlabel("features kept (label: the feature dropped next)")
    ax.set_ylabel(f"{result['folds']}-fold grouped accuracy (%)")
    ax.set_xticks(n)
    ax.set_xticklabels([f"{r['n_features']}\n{r['dropped_next']}" for r in rows],
                       rotation=70, fontsize=7)
    ax.invert_xaxis()
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.step(n, [r["extraction_ms_per_cluster"] for r in rows], "r-", where="mid",
             label="T1 feature extraction")
    ax2.set_yscale("log")
    ax2.set_ylabel("feature extraction T1 (ms per cluster)", color="r")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="lower left")
    ax.set_title(f"Recursive feature elimination ({result['clusters']} clusters)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def timing_frame(render: Any, seed: int, n_clusters: int = 40, voxel_m: float = 0.2,
                 min_points: int = 20) -> list[tuple[np.ndarray, np.ndarray]]:
    """About ``n_clusters`` rendered target clusters (the paper times T1 on a 40-target scan)."""
    from edge.perception.dataset import random_scenario, split_clusters

    rng = np.random.default_rng(seed)
    out: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(10 * n_clusters):
        for frame in render(random_scenario(rng), 1):
            out.extend((c[0], c[1]) for c in split_clusters(frame, min_points, voxel_m))
        if len(out) >= n_clusters:
            break
    return out[:n_clusters]


def opt(args: argparse.Namespace, name: str, default: Any) -> Any:
    """``args.name`` unless missing or None (the bench command's options are shared)."""
    value = getattr(args, name, None)
    return default if value is None else value


def main(args: argparse.Namespace) -> int:
    from edge.perception.dataset import build_dataset
    from plugins.tools.train_classifier import render_xt32

    quick = bool(getattr(args, "quick", False))
    out = Path(opt(args, "out", "bench/out"))
    n_sc = int(opt(args, "scenarios", 40 if quick else 400))
    frames = int(opt(args, "frames_per_scenario", 2))
    seed = int(opt(args, "seed", 1))
    jobs = int(opt(args, "jobs", 1))
    trees = list(opt(args, "trees", [64] if quick else [64, 128]))
    print(f"rfe: rendering {n_sc} scenarios x {frames} frames (seed {seed}, {jobs} jobs)",
          flush=True)
    data = build_dataset(n_sc, frames, seed, render_xt32, jobs=jobs)
    if len(data) == 0 or len(set(data.y.tolist())) < 2:
        print("rfe: too few clusters or classes to study")
        return 1
    clusters = timing_frame(render_xt32, seed + 1000)
    result = rfe_study(data, clusters, folds=5, trees=trees, seed=0, jobs=jobs,
                       repeats=5 if quick else 20)
    result["quick"] = quick
    out.mkdir(parents=True, exist_ok=True)
    (out / "rfe.json").write_text(json.dumps(result, indent=1))
    plot(result, out / "rfe.png")
    print(format_table(result))
    print(f"wrote {out / 'rfe.json'} and {out / 'rfe.png'}")
    return 0
