"""Training of the cluster classifier: paper 001's Random Forest, grouped 5-fold CV, ONNX export.

Training-only: needs scikit-learn, skl2onnx and onnx (the ``train`` extra); the appliance
only runs the exported file (``edge.perception.classifier``).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.perception.classifier import (
    FEATURE_K,
    META_CLASSES,
    META_FEATURES,
    META_SCHEMA,
    META_TRAINING,
    feature_schema,
)
from edge.perception.dataset import CLASSES, ClusterSet
from edge.perception.features import FEATURE_NAMES

# Paper 001, section on the classifier: 128 trees, depth 10, sqrt features, leaf 2, split 5.
PAPER_RF: dict[str, Any] = {"n_estimators": 128, "max_depth": 10, "max_features": "sqrt",
                            "min_samples_leaf": 2, "min_samples_split": 5}


# Edges of the held-out report's range bins (m): a cluster's range is its centroid's, level.
RANGE_BINS_M: tuple[float, ...] = (50.0, 100.0)


def range_bin_names(edges: tuple[float, ...] = RANGE_BINS_M) -> list[str]:
    lo = (0.0, *edges[:-1])
    return [f"{a:.0f}-{b:.0f}" for a, b in zip(lo, edges, strict=True)] + [f">{edges[-1]:.0f}"]


def holdout_table(truth: np.ndarray, pred: np.ndarray, range_m: np.ndarray,
                  edges: tuple[float, ...] = RANGE_BINS_M) -> dict[str, Any]:
    """Accuracy of class names ``pred`` against ``truth``: overall, per true class, per
    range bin and per class within each bin (``None`` where a cell is empty), with counts."""
    truth, pred = np.asarray(truth, dtype=str), np.asarray(pred, dtype=str)
    ok = truth == pred
    which = np.digitize(np.asarray(range_m, dtype=np.float64), edges)
    bins = range_bin_names(edges)

    def cell(mask: np.ndarray) -> dict[str, Any]:
        n = int(mask.sum())
        return {"accuracy": round(float(ok[mask].mean()), 4) if n else None, "n": n}

    classes = class_order(truth)
    return {"all": cell(np.ones(len(ok), bool)),
            "per_class": {c: cell(truth == c) for c in classes},
            "per_range": {b: cell(which == i) for i, b in enumerate(bins)},
            "per_class_range": {c: {b: cell((truth == c) & (which == i))
                                    for i, b in enumerate(bins)} for c in classes}}


def format_holdout(tables: dict[str, dict[str, Any]]) -> str:
    """Held-out accuracy side by side, one column per model (e.g. ``previous``, ``new``):
    overall, per class, per range bin, then class x range."""
    names = list(tables)
    first = tables[names[0]]

    def row(label: str, cells: list[dict[str, Any]]) -> str:
        vals = "".join("        -" if c["accuracy"] is None else f"{c['accuracy']:>9.3f}"
                       for c in cells)
        return f"  {label:<26}{vals}   n={cells[0]['n']}"

    lines = [f"  {'held-out accuracy':<26}" + "".join(f"{n:>9}" for n in names)]
    lines.append(row("all", [t["all"] for t in tables.values()]))
    for c in first["per_class"]:
        lines.append(row(c, [t["per_class"][c] for t in tables.values()]))
    for b in first["per_range"]:
        lines.append(row(f"range {b} m", [t["per_range"][b] for t in tables.values()]))
    for c, by in first["per_class_range"].items():
        for b in by:
            if by[b]["n"]:
                lines.append(row(f"{c} {b} m", [t["per_class_range"][c][b]
                                                for t in tables.values()]))
    return "\n".join(lines)


def make_forest(seed: int = 0, jobs: int = 1) -> Any:
    from sklearn.ensemble import RandomForestClassifier

    return RandomForestClassifier(**PAPER_RF, random_state=seed, n_jobs=jobs)


def class_order(y: np.ndarray) -> list[str]:
    """The known classes present in ``y`` in ``CLASSES`` order, then any others sorted."""
    present = set(np.unique(y).tolist())
    return [c for c in CLASSES if c in present] + sorted(present - set(CLASSES))


def cross_validate(data: ClusterSet, folds: int = 5, seed: int = 0, jobs: int = 1,
                   verbose: bool = True) -> dict[str, Any]:
    """Grouped stratified k-fold (no scenario on both sides): accuracy per fold, and the
    out-of-fold predictions' classification report and confusion matrix."""
    from sklearn.metrics import classification_report, confusion_matrix
    from sklearn.model_selection import StratifiedGroupKFold

    classes = class_order(data.y)
    y = np.array([classes.index(c) for c in data.y])
    oof = np.full(len(y), -1)
    accs = []
    cv = StratifiedGroupKFold(n_splits=folds, shuffle=True, random_state=seed)
    for i, (tr, te) in enumerate(cv.split(data.X, y, data.groups)):
        t0 = time.monotonic()
        rf = make_forest(seed, jobs).fit(data.X[tr], y[tr])
        oof[te] = rf.predict(data.X[te])
        accs.append(float(np.mean(oof[te] == y[te])))
        if verbose:
            sys.stderr.write(f"fold {i + 1}/{folds}: accuracy {accs[-1]:.4f} "
                             f"({len(tr)} train / {len(te)} test, "
                             f"{time.monotonic() - t0:.1f} s)\n")
            sys.stderr.flush()
    report = classification_report(y, oof, labels=range(len(classes)), target_names=classes,
                                   digits=3, output_dict=True, zero_division=0)
    text = classification_report(y, oof, labels=range(len(classes)), target_names=classes,
                                 digits=3, zero_division=0)
    return {"folds": folds, "fold_accuracy": accs, "accuracy_mean": float(np.mean(accs)),
            "accuracy_std": float(np.std(accs)), "report": report, "report_text": text,
            "confusion": confusion_matrix(y, oof, labels=range(len(classes))).tolist(),
            "classes": classes}


def export_onnx(forest: Any, classes: list[str], path: str | Path,
                summary: dict[str, Any], features: Sequence[str] = FEATURE_NAMES) -> Path:
    """Write the forest as ONNX (float features in, int64 label and (M, C) probabilities out,
    no ZipMap) with class names, feature names, schema id and training summary as metadata."""
    import onnx
    from skl2onnx import convert_sklearn
    from skl2onnx.common.data_types import FloatTensorType

    model = convert_sklearn(
        forest, initial_types=[("features", FloatTensorType([None, len(features)]))],
        options={id(forest): {"zipmap": False}}, target_opset={"": 17, "ai.onnx.ml": 3})
    model.doc_string = "edge LiDAR cluster classifier (paper 001 Random Forest)"
    meta = {META_CLASSES: json.dumps(classes), META_FEATURES: json.dumps(list(features)),
            META_SCHEMA: feature_schema(features), META_TRAINING: json.dumps(summary)}
    del model.metadata_props[:]
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_bytes(model.SerializeToString())
    tmp.replace(out)
    return out


def feature_columns(data: ClusterSet, features: Sequence[str]) -> ClusterSet:
    """``data`` with only the columns of ``features`` (its X holds all of FEATURE_NAMES)."""
    unknown = [n for n in features if n not in FEATURE_NAMES]
    if unknown:
        raise ValueError(f"unknown features {unknown}; known: {list(FEATURE_NAMES)}")
    return dataclasses.replace(data, X=data.X[:, [FEATURE_NAMES.index(n) for n in features]])


def train_and_export(data: ClusterSet, path: str | Path, folds: int = 5, seed: int = 0,
                     jobs: int = 1, verbose: bool = True,
                     holdout: ClusterSet | None = None,
                     features: Sequence[str] = FEATURE_NAMES) -> dict[str, Any]:
    """Cross-validate, fit on everything, score the ``holdout`` set (scenarios of another
    seed, never trained on: :func:`holdout_table`), export; returns the summary stored in
    the model. ``data`` and ``holdout`` hold every feature; the model uses ``features``."""
    t0 = time.monotonic()
    data = feature_columns(data, features)
    holdout = feature_columns(holdout, features) if holdout is not None else None
    cv = cross_validate(data, folds, seed, jobs, verbose) if folds > 1 else None
    classes = cv["classes"] if cv else class_order(data.y)
    y = np.array([classes.index(c) for c in data.y])
    if verbose:
        sys.stderr.write(f"fitting the final forest on {len(y)} clusters\n")
    forest = make_forest(seed, jobs).fit(data.X, y)
    summary: dict[str, Any] = {
        "hyperparameters": PAPER_RF, "clusters": len(y), "class_counts": data.counts(),
        "dataset": data.params, "feature_k": FEATURE_K, "features": list(features),
        "median_points": float(np.median(data.n_points)) if len(data) else 0.0,
        "train_s": round(time.monotonic() - t0, 1)}
    if cv:
        summary.update(cv_folds=folds, cv_accuracy_mean=round(cv["accuracy_mean"], 4),
                       cv_accuracy_std=round(cv["accuracy_std"], 4),
                       cv_fold_accuracy=[round(a, 4) for a in cv["fold_accuracy"]],
                       cv_per_class={c: {k: round(float(v), 4) for k, v in cv["report"][c].items()}
                                     for c in classes},
                       cv_confusion=cv["confusion"])
    if holdout is not None and len(holdout):
        pred = np.asarray(classes)[forest.predict(holdout.X)]
        summary["holdout"] = {"dataset": holdout.params,
                              **holdout_table(holdout.y, pred, holdout.range_m)}
    export_onnx(forest, classes, path, summary, features)
    summary["report_text"] = cv["report_text"] if cv else ""
    summary["classes"] = classes
    return summary


def format_report(summary: dict[str, Any]) -> str:
    lines = [f"training set: {summary['clusters']} clusters "
             f"{json.dumps(summary['class_counts'])}, median {summary['median_points']:.0f} "
             "points per cluster"]
    if "cv_accuracy_mean" in summary:
        lines.append(f"{summary['cv_folds']}-fold accuracy (grouped by scenario): "
                     f"{summary['cv_accuracy_mean']:.4f} +- {summary['cv_accuracy_std']:.4f} "
                     f"(folds {summary['cv_fold_accuracy']})")
        lines.append(summary["report_text"].rstrip())
        classes = summary["classes"]
        lines.append("confusion (rows true, columns predicted): " + " ".join(classes))
        for c, row in zip(classes, summary["cv_confusion"], strict=True):
            lines.append(f"  {c:<13}" + " ".join(f"{v:>6d}" for v in row))
    return "\n".join(lines)
