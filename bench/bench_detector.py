"""Benchmark: the shipped camera detector per 640x480 frame on onnxruntime's CPU provider.

One pinned core and one onnxruntime thread (the issue's goal is per core): the plugin's
letterbox and blob (pre), the session run (infer), decode, NMS and the mapping back (post),
and the whole ``OnnxDetector.detect``, on simulated renders with their targets, against the
25 ms goal. Medians in ms. Writes bench/out/detector.json.
Run: ``PYTHONPATH=. python bench/bench_detector.py``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
from functools import partial
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import onnxruntime as ort  # noqa: E402

from bench.common import cpu_model, measure, pin_one_core  # noqa: E402
from edge.perception.detection2d import (  # noqa: E402
    DEFAULT_DETECTOR_MODEL,
    decode,
    letterbox,
    to_blob,
    to_boxes,
)
from plugins.detectors.onnx_detector import make_detector  # noqa: E402
from plugins.tools.detector_dataset import random_specs, render_frame  # noqa: E402

GOAL_MS = 25.0


def med(times: list[float]) -> float:
    return round(statistics.median(times) * 1e3, 2)


def table(rows: list[dict[str, object]]) -> str:
    keys = list(rows[0])
    out = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    out += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(out)


def bench(model: Path, seconds: float, frames: int) -> list[dict[str, object]]:
    det = make_detector({"model": model, "providers": ["CPUExecutionProvider"],
                         "intra_op_threads": 1})
    specs = [s for s in random_specs(40, 424_242, fog_probability=0.0)
             if s["camera"]["width"] == 640][:frames]
    rows: list[dict[str, object]] = []
    o = det.options
    for i, spec in enumerate(specs):
        image = render_frame(spec).image
        canvas, lb = letterbox(image, det.input_size)
        blob = to_blob(canvas)
        feed = {det.input_name: blob}
        outs = det.session.run(det.output_names, feed)
        named = dict(zip(det.output_names, outs, strict=True))

        def pre(image: np.ndarray = image) -> None:
            c, _ = letterbox(image, det.input_size)
            to_blob(c)

        def post(named: dict[str, np.ndarray] = named, lb: object = lb) -> None:
            to_boxes(decode(det.layout, named, o.score_threshold, o.iou_threshold, o.max_det),
                     lb, det.class_names)  # type: ignore[arg-type]

        rows.append({
            "frame": i, "boxes": len(det.detect(image)),
            "pre_ms": med(measure(pre, seconds / 4)),
            "infer_ms": med(measure(partial(det.session.run, det.output_names, feed), seconds)),
            "post_ms": med(measure(post, seconds / 4)),
            "detect_ms": med(measure(partial(det.detect, image), seconds)),
        })
    total = statistics.median(float(r["detect_ms"]) for r in rows)  # type: ignore[arg-type]
    rows.append({"frame": "median", "boxes": "",
                 **{k: round(statistics.median(float(r[k]) for r in rows), 2)  # type: ignore
                    for k in ("pre_ms", "infer_ms", "post_ms", "detect_ms")}})
    rows[-1]["goal_ratio"] = round(total / GOAL_MS, 2)
    for r in rows[:-1]:
        r["goal_ratio"] = round(float(r["detect_ms"]) / GOAL_MS, 2)  # type: ignore[arg-type]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_DETECTOR_MODEL)
    ap.add_argument("--seconds", type=float, default=2.0, help="timing budget per measurement")
    ap.add_argument("--frames", type=int, default=4, help="rendered frames to time")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "detector.json")
    args = ap.parse_args()
    core = pin_one_core()
    rows = bench(args.model, args.seconds, args.frames)
    result = {"cpu": cpu_model(), "core": core, "python": platform.python_version(),
              "onnxruntime": ort.__version__, "numpy": np.__version__,
              "model": str(args.model), "model_bytes": args.model.stat().st_size,
              "intra_op_threads": 1, "goal_ms": GOAL_MS, "rows": rows}
    print(f"\n## shipped detector, 640x480 frames, CPU provider, 1 thread, core {core}\n")
    print(table(rows))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
