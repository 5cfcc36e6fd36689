"""``edge train-detector --input early``: the detector on paper 003's composite.

Renders composites of random scenarios in clear, fog, night and glare
(:mod:`plugins.tools.early_dataset`), trains the same network as the visual detector with the
paper's sensor-failure augmentation, exports ``camera_yolo_early.onnx`` and reports held-out
mAP@0.5 per class, per condition and per failed channel (the held-out composites with that
channel blanked, as the strategy builds them when the sensor is dead), beside the visual
detector on the same frames' visual images (what ``late`` and ``mid`` see).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from edge.perception.detection2d import DEFAULT_DETECTOR_MODEL, DEFAULT_EARLY_MODEL
from edge.perception.detection_metrics import DetectionReport, FrameTruth, evaluate
from edge.progress import Progress
from plugins.tools.detector_dataset import CLASSES, render_set
from plugins.tools.early_dataset import (
    CONDITIONS,
    FAILED,
    EarlyFrame,
    blanked,
    make_early_batch,
    random_early_specs,
    render_early,
    to_early_sample,
)
from plugins.tools.train_detector import INPUT_HW, REPORT_DIR, detect_images, draw_pr, fit


def early_report(model: Path, val: list[EarlyFrame], visual_model: Path | None,
                 threads: int = 1) -> dict[str, Any]:
    """Held-out mAP@0.5 of ``model`` on the composites, per condition and per failed
    channel; the visual model's on the same frames' visual images (per condition)."""
    truths = [FrameTruth(v.frame.boxes, v.frame.classes, v.frame.ignore) for v in val]
    conds = np.array([v.condition for v in val])
    out: dict[str, Any] = {"frames": len(val),
                           "conditions": {c: int((conds == c).sum()) for c in CONDITIONS}}

    def by_condition(dets: list[Any]) -> dict[str, Any]:
        rows: dict[str, Any] = {}
        for c in CONDITIONS:
            idx = np.flatnonzero(conds == c)
            if len(idx):
                rep = evaluate([dets[i] for i in idx], [truths[i] for i in idx], CLASSES)
                rows[c] = round(float(rep.mean_ap), 4)
        return rows

    reports: dict[str, DetectionReport] = {}
    for failed in FAILED:
        dets = detect_images(model, [blanked(v.composite, failed) for v in val], threads)
        rep = evaluate(dets, truths, CLASSES)
        reports[failed] = rep
        out[f"failed_{failed}"] = {"map50": round(float(rep.mean_ap), 4),
                                   "per_class": {c.name: None if np.isnan(c.ap) else
                                                 round(float(c.ap), 4)
                                                 for c in rep.per_class.values()},
                                   "by_condition": by_condition(dets)}
    if visual_model is not None and visual_model.exists():
        dets = detect_images(visual_model, [v.frame.image for v in val], threads)
        rep = evaluate(dets, truths, CLASSES)
        out["visual_detector"] = {"model": visual_model.name, "map50": round(float(rep.mean_ap), 4),
                                  "by_condition": by_condition(dets)}
    out["_reports"] = reports
    return out


def format_early(rep: dict[str, Any]) -> str:
    """The held-out table: rows = the early model with each channel failed (and the visual
    detector), columns = all frames and each condition."""
    heads = ["all", *CONDITIONS]
    lines = [f"{'model / failed channel':<28}" + "".join(f"{h:>9}" for h in heads)]
    rows = [(f"early, {f if f != 'none' else 'all channels'}", rep[f"failed_{f}"])
            for f in FAILED]
    if "visual_detector" in rep:
        rows.append((f"visual ({rep['visual_detector']['model']})", rep["visual_detector"]))
    for name, row in rows:
        cells = [row["map50"], *(row["by_condition"].get(c) for c in CONDITIONS)]
        lines.append(f"{name:<28}" + "".join("-".rjust(9) if v is None else f"{v:>9.3f}"
                                             for v in cells))
    lines.append("per class, all channels: " + ", ".join(
        f"{k} {v:.3f}" for k, v in rep["failed_none"]["per_class"].items() if v is not None))
    return "\n".join(lines)


def run_train_early(args: argparse.Namespace) -> int:
    log = partial(print, flush=True)
    t_start = time.monotonic()
    n_train = 3000 if args.frames is None else args.frames
    n_val = 400 if args.val_frames is None else args.val_frames
    out = Path(DEFAULT_EARLY_MODEL if args.out is None else args.out)
    log(f"rendering {n_train} training composites (seed {args.seed}) and {n_val} held-out "
        f"(seed {args.val_seed}), clear/fog/night/glare, with {args.jobs} jobs")
    samples = render_set(random_early_specs(n_train, args.seed), args.jobs,
                         transform=to_early_sample, progress=Progress("train composites"),
                         render=render_early)
    val = render_set(random_early_specs(n_val, args.val_seed), args.jobs,
                     progress=Progress("held-out composites"), render=render_early)
    n_boxes = sum(len(s.boxes) for s in samples)
    render_s = time.monotonic() - t_start
    log(f"{n_boxes} training boxes, rendered in {render_s:.0f} s")
    make = partial(make_early_batch, blank_p=args.blank_p, frozen_p=args.frozen_p)
    init = getattr(args, "init", None)
    # the visual detector's weights see the composite's B plane (visual grey, RGB input
    # channel 2): LiDAR and thermal start at zero
    net, train_log = fit(samples, args.epochs, args.batch, args.lr, args.seed,
                         threads=args.threads, time_limit_s=args.time_limit_min * 60,
                         bf16=None if args.precision == "auto" else args.precision == "bf16",
                         log=log, make=make, init=init, grey_channel=2 if init else None)
    summary: dict[str, Any] = {
        "input": "early", "channels": "R LiDAR depth 255(1-d/200 m), G thermal binarised, "
                                      "B visual grey (paper 003)",
        "classes": list(CLASSES), "input_hw": list(INPUT_HW), "frames": n_train,
        "seed": args.seed, "epochs": args.epochs, "boxes": n_boxes,
        "blank_p": args.blank_p, "frozen_p": args.frozen_p, "render_s": round(render_s, 1),
        "init": None if init is None else Path(init).name,
        **{k: v for k, v in train_log.items() if k != "history"}}
    from plugins.tools.detector_net import export_onnx

    export_onnx(net, out, CLASSES, INPUT_HW, training=summary)
    rep = early_report(out, val, DEFAULT_DETECTOR_MODEL)
    reports = rep.pop("_reports")
    log(f"held-out mAP@0.5 on {n_val} composites (seed {args.val_seed}):")
    log(format_early(rep))
    result = {**summary, "history": train_log["history"], "model": str(out),
              "model_bytes": out.stat().st_size, "val_seed": args.val_seed, "heldout": rep,
              "total_s": round(time.monotonic() - t_start, 1)}
    rd = Path(args.report_dir)
    rd.mkdir(parents=True, exist_ok=True)
    (rd / "train_detector_early.json").write_text(json.dumps(result, indent=2) + "\n")
    pr = draw_pr(reports["none"], rd / "train_detector_early_pr.png")
    log(f"model written to {out} ({out.stat().st_size / 1e6:.2f} MB); report "
        f"{rd / 'train_detector_early.json'}{', ' + str(pr) if pr else ''}; "
        f"total {result['total_s']:.0f} s")
    sys.stdout.flush()
    return 0


__all__ = ["REPORT_DIR", "early_report", "format_early", "run_train_early"]
