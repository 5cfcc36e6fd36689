"""Progressive truncation test of paper 001 (Table 15): accuracy as clusters are cut along PC1.

Held-out clusters (scenarios drawn from another seed than the shipped model's training set,
voxelised as the pipeline does) are cut along their first principal axis so that a share of
their length (100 % down to 10 %) is kept, from one end: the part a partial acquisition, an
occlusion by another object or a clustering split would leave. The end is drawn per cluster
(seeded), since either end of a target can be the hidden one. The shipped ``ClusterClassifier``
then classifies every cut cluster, and the study reports:

- accuracy per truncation level, overall and per class (the curve of the PNG);
- as Table 15: per class, the mean truncation (share of the length removed) at which a
  cluster classified correctly when whole is first misclassified, and the class it is most
  often confused with at that point.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from edge.perception.classifier import FEATURE_K
from edge.perception.features import batch_features

LEVELS: tuple[float, ...] = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)  # kept share


class FeatureClassifier(Protocol):
    classes: list[str]

    def predict_features(self, X: np.ndarray) -> np.ndarray: ...


def truncate_pc1(xyz: np.ndarray, intensity: np.ndarray, keep: float, from_low: bool = True
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The points within the first ``keep`` share of the cluster's extent along PC1, counted
    from its low end (``from_low``) or its high end; ``keep >= 1`` returns the cluster whole."""
    xyz = np.asarray(xyz)
    if keep >= 1.0 or len(xyz) < 2:
        return xyz, np.asarray(intensity)
    c = xyz.astype(np.float64) - xyz.mean(axis=0)
    _, vec = np.linalg.eigh(c.T @ c)
    s = c @ vec[:, -1]
    lo, hi = float(s.min()), float(s.max())
    cut = keep * (hi - lo)
    mask = s <= lo + cut if from_low else s >= hi - cut
    return xyz[mask], np.asarray(intensity)[mask]


def truncation_study(clusters: Sequence[tuple[np.ndarray, np.ndarray, str]],
                     classifier: FeatureClassifier, levels: Sequence[float] = LEVELS,
                     seed: int = 0) -> dict[str, Any]:
    """Classify every cluster cut to every level; accuracies and the first-failure table."""
    rng = np.random.default_rng(seed)
    ends = rng.random(len(clusters)) < 0.5
    truth = np.array([c[2] for c in clusters], dtype=str)
    classes = [c for c in classifier.classes if c in set(truth.tolist())]
    classes += sorted(set(truth.tolist()) - set(classes))
    pred = np.empty((len(levels), len(clusters)), dtype=object)
    per_level = []
    for li, keep in enumerate(levels):
        cut = [truncate_pc1(x, t, keep, bool(e)) for (x, t, _), e in
               zip(clusters, ends, strict=True)]
        X = batch_features(cut, k=FEATURE_K)
        prob = classifier.predict_features(X)
        pred[li] = np.array(classifier.classes, dtype=object)[prob.argmax(axis=1)]
        ok = pred[li] == truth
        per_level.append({
            "kept_pct": round(keep * 100), "truncated_pct": round((1 - keep) * 100),
            "accuracy": float(ok.mean()) if len(ok) else 0.0,
            "median_points": float(np.median([len(c[0]) for c in cut])) if cut else 0.0,
            "per_class": {c: float(ok[truth == c].mean()) for c in classes
                          if np.any(truth == c)}})
    first: dict[str, dict[str, Any]] = {}
    for c in classes:
        idx = np.flatnonzero(truth == c)
        fails: list[float] = []
        confused: Counter[str] = Counter()
        never = wrong_whole = 0
        for i in idx:
            if pred[0, i] != c:
                wrong_whole += 1
                continue
            bad = [li for li in range(len(levels)) if pred[li, i] != c]
            if not bad:
                never += 1
                continue
            fails.append((1 - levels[bad[0]]) * 100)
            confused[str(pred[bad[0], i])] += 1
        first[c] = {"clusters": int(idx.size), "wrong_when_whole": wrong_whole,
                    "never_failed": never,
                    "mean_first_failure_pct": float(np.mean(fails)) if fails else None,
                    "confusion_class": confused.most_common(1)[0][0] if confused else None}
    return {"study": "truncation", "clusters": len(clusters), "levels": per_level,
            "first_failure": first, "classes": classes, "seed": seed}


def format_table(result: dict[str, Any]) -> str:
    classes = result["classes"]
    lines = [f"truncation along PC1, {result['clusters']} held-out clusters",
             f"{'kept %':>6} {'pts':>6} {'all':>7} " + " ".join(f"{c[:12]:>12}" for c in classes)]
    for lv in result["levels"]:
        cells = " ".join(f"{lv['per_class'].get(c, float('nan')):12.3f}" for c in classes)
        lines.append(f"{lv['kept_pct']:>6} {lv['median_points']:6.0f} {lv['accuracy']:7.3f} "
                     + cells)
    lines.append("first misclassification (as paper 001 Table 15): class, mean truncation %, "
                 "confused with, never failed / clusters")
    for c in classes:
        f = result["first_failure"][c]
        pct = "-" if f["mean_first_failure_pct"] is None else f"{f['mean_first_failure_pct']:.0f}%"
        lines.append(f"  {c:<13} {pct:>5}  {f['confusion_class'] or '-':<13} "
                     f"{f['never_failed']}/{f['clusters']} (wrong when whole: "
                     f"{f['wrong_when_whole']})")
    return "\n".join(lines)


def plot(result: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [lv["truncated_pct"] for lv in result["levels"]]
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.plot(x, [lv["accuracy"] * 100 for lv in result["levels"]], "k-o", lw=2.5, label="all")
    for c in result["classes"]:
        ax.plot(x, [lv["per_class"].get(c, np.nan) * 100 for lv in result["levels"]], "o--",
                label=c)
    ax.axvline(40, color="grey", ls=":", label="paper 001: unreliable past 40 %")
    ax.set_xlabel("share of the length removed along PC1 (%)")
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title(f"Truncation test, shipped model, {result['clusters']} held-out clusters")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def held_out_clusters(n_scenarios: int, frames: int, seed: int, render: Any,
                      min_points: int = 20, voxel_m: float = 0.2, progress: bool = True
                      ) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """Target clusters of scenarios drawn from ``seed``, cut as the pipeline would see them."""
    from edge.perception.dataset import random_scenario, split_clusters

    rng = np.random.default_rng(seed)
    out: list[tuple[np.ndarray, np.ndarray, str]] = []
    for i in range(n_scenarios):
        for frame in render(random_scenario(rng), frames):
            out.extend(split_clusters(frame, min_points, voxel_m))
        if progress and ((i + 1) % 50 == 0 or i + 1 == n_scenarios):
            print(f"scenarios {i + 1}/{n_scenarios}  clusters {len(out)}", file=sys.stderr,
                  flush=True)
    return out


def main(args: argparse.Namespace) -> int:
    from edge.perception.classifier import DEFAULT_MODEL, ClusterClassifier
    from plugins.tools.studies.rfe import opt
    from plugins.tools.train_classifier import render_xt32

    quick = bool(getattr(args, "quick", False))
    out = Path(opt(args, "out", "bench/out"))
    n_sc = int(opt(args, "scenarios", 30 if quick else 300))
    frames = int(opt(args, "frames_per_scenario", 1))
    # The shipped model is trained on seed 1's scenarios; seed + 1000 draws others.
    seed = int(opt(args, "seed", 1)) + 1000
    model = Path(opt(args, "model", DEFAULT_MODEL))
    clf = ClusterClassifier(model)
    print(f"truncation: rendering {n_sc} held-out scenarios x {frames} frames (seed {seed}), "
          f"model {model}", flush=True)
    clusters = held_out_clusters(n_sc, frames, seed, render_xt32)
    if not clusters:
        print("truncation: no clusters rendered")
        return 1
    result = truncation_study(clusters, clf, seed=seed)
    result.update(quick=quick, model=str(model), scenarios=n_sc, frames_per_scenario=frames)
    out.mkdir(parents=True, exist_ok=True)
    (out / "truncation.json").write_text(json.dumps(result, indent=1))
    plot(result, out / "truncation.png")
    print(format_table(result))
    print(f"wrote {out / 'truncation.json'} and {out / 'truncation.png'}")
    return 0
