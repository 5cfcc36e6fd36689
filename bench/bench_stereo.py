"""Benchmark: stereo depth (SGBM per profile, the LR check) and LiDAR projection, on the CPU.

Synthetic rectified pairs with exact ground truth (a textured plane at 20 m, f = 800 px,
B = 0.3 m, so d = 12 px, and a textured box at d = 40 px), at 640x480 and 1280x720. For each
profile: the left SGBM pass, the right pass (flip trick), the numpy LR check, and the whole
``StereoMatcher.compute``, plus the valid fraction and bad>1px against ground truth. Then the
projection of a 65,536-point cloud into a 640x480 camera (no distortion and plumb-bob), the
sparse depth image and paper 003's dilated 8-bit channel. Runs with OpenCV's threads as
installed and again pinned to one core with ``cv2.setNumThreads(1)``. Medians in ms.
Writes bench/out/stereo.json. Run: ``PYTHONPATH=. python bench/bench_stereo.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
from functools import partial
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from bench.common import cpu_model, measure  # noqa: E402
from edge.config import Mount  # noqa: E402
from edge.perception.camera_model import CameraModel  # noqa: E402
from edge.perception.projection import (  # noqa: E402
    depth_channel_u8,
    project_points,
    sparse_depth_image,
)
from edge.perception.stereo import StereoMatcher, lr_inconsistent, profile  # noqa: E402

SIZES = ((640, 480), (1280, 720))
PROFILES = ("jetson_fast", "balanced", "quality")
D_BG, D_FG = 12, 40


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    t = rng.integers(0, 256, size=(h, w)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(t, (0, 0), 0.8) * 1.5 - 64, 0, 255).astype(np.uint8)


def render(w: int, h: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    bg = _texture(rng, h, w + 64)
    left, right = bg[:, :w].copy(), bg[:, D_BG:D_BG + w].copy()
    gt = np.full((h, w), float(D_BG), np.float32)
    x0, x1, y0, y1 = w // 2, w // 2 + w // 5, h // 3, h // 3 + h // 4
    fg = _texture(rng, y1 - y0, x1 - x0)
    left[y0:y1, x0:x1] = fg
    right[y0:y1, x0 - D_FG:x1 - D_FG] = fg
    gt[y0:y1, x0:x1] = D_FG
    gt[y0:y1, x0 - (D_FG - D_BG):x0] = 0  # occluded in the right view
    return left, right, gt


def med(times: list[float]) -> float:
    return round(statistics.median(times) * 1e3, 2)


def bench_stereo(seconds: float) -> list[dict[str, object]]:
    rows: list[dict[str, object]] = []
    for w, h in SIZES:
        left, right, gt = render(w, h)
        for name in PROFILES:
            m = StereoMatcher(name, focal_px=800.0, baseline_m=0.3)
            dl = m.disparity_left(left, right)
            dr = m.disparity_right(left, right)
            res = m.compute(left, right)
            ok = res.valid & (gt > 0)
            rows.append({
                "size": f"{w}x{h}", "profile": name,
                "num_disparities": profile(name).num_disparities,
                "left_ms": med(measure(partial(m.disparity_left, left, right), seconds)),
                "right_ms": med(measure(partial(m.disparity_right, left, right), seconds)),
                "lr_check_ms": med(measure(partial(lr_inconsistent, dl, dr), seconds)),
                "compute_ms": med(measure(partial(m.compute, left, right), seconds)),
                "valid_frac": round(float(res.valid.mean()), 3),
                "bad1px": round(float(np.mean(np.abs(res.disparity[ok] - gt[ok]) > 1)), 4),
            })
    return rows


def bench_projection(seconds: float) -> list[dict[str, object]]:
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(-80, 80, 65536), rng.uniform(-80, 80, 65536),
                    rng.uniform(-10, 3, 65536)], 1).astype(np.float32)
    K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
    mount = Mount(x=1.0, z=-2.0)
    rows: list[dict[str, object]] = []
    for label, D in (("pinhole", np.zeros(5)), ("plumb_bob", np.array([-0.2, 0.05, 0, 0, 0]))):
        cam = CameraModel(K, D, 640, 480)
        p = project_points(pts, cam, mount)
        img = sparse_depth_image(p)
        rows.append({
            "camera": label, "points": len(pts), "in_image": int(p.mask.sum()),
            "project_ms": med(measure(partial(project_points, pts, cam, mount), seconds)),
            "sparse_depth_ms": med(measure(partial(sparse_depth_image, p), seconds)),
            "depth_u8_30px_ms": med(measure(partial(depth_channel_u8, img, 120.0), seconds)),
        })
    return rows


def table(rows: list[dict[str, object]]) -> str:
    keys = list(rows[0])
    out = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    out += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="timing budget per measurement")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "stereo.json")
    args = ap.parse_args()
    result: dict[str, object] = {"cpu": cpu_model(), "python": platform.python_version(),
                                 "opencv": cv2.__version__, "numpy": np.__version__}
    threads = cv2.getNumThreads()
    runs = [(f"threads_{threads}", threads)]
    if threads > 1:
        runs.append(("one_core", 1))
    for label, n in runs:
        if n == 1 and hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        cv2.setNumThreads(n)
        st, pr = bench_stereo(args.seconds), bench_projection(args.seconds)
        result[label] = {"stereo": st, "projection": pr}
        print(f"\n## {label} (cv2 threads {cv2.getNumThreads()})\n")
        print(table(st) + "\n\n" + table(pr))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
