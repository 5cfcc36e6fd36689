"""``edge train-detector``: render labelled camera frames, train the small YOLO-style detector
on the CPU, export it in the YOLOv8 ONNX layout and report mAP@0.5 on held-out renders.

Training frames are letterboxed to the network input and kept as JPEG (random quality 70-95,
so the network also sees the artefacts a network camera's MJPEG stream has); batches get
horizontal flips, brightness, contrast, colour-balance and noise jitter. The held-out set is
rendered from a different seed, in clear weather (no fog), and is run through the "onnx"
detector plugin exactly as on the boat: the exported file, letterbox, decode and NMS.
torch is imported inside the command only (the ``train`` extra); the appliance never needs it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.hookspecs import hookimpl
from edge.perception.detection2d import DEFAULT_DETECTOR_MODEL, letterbox
from edge.perception.detection_metrics import DetectionReport, FrameDetections, FrameTruth, evaluate
from edge.progress import Progress
from plugins.tools.detector_dataset import (
    CLASSES,
    MIN_PIXELS,
    DetFrame,
    random_specs,
    render_set,
)

REPORT_DIR = Path(__file__).resolve().parents[2] / "bench" / "out"
INPUT_HW = (480, 640)
EVAL_SCORE_THRESHOLD = 0.01  # low, so the ranking (hence AP) covers the whole PR curve


@hookimpl
def edge_register_commands(catalog: Any) -> None:
    catalog.add("train-detector", add_train_command,
                summary="train the camera detector on simulated renders (YOLOv8-layout ONNX)")


@dataclass(frozen=True)
class Sample:
    """A training frame: JPEG of the letterboxed image, boxes in input pixels."""

    jpeg: bytes
    boxes: np.ndarray  # (M, 4) float32
    classes: np.ndarray  # (M,) int64
    ignore: np.ndarray  # (K, 4) float32 boxes that are neither object nor background


def to_sample(frame: DetFrame, input_hw: tuple[int, int] = INPUT_HW) -> Sample:
    canvas, lb = letterbox(frame.image, input_hw)
    quality = 70 + int(frame.spec.get("seed", 0)) % 26
    ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    xyxy = frame.boxes * lb.scale + np.array([lb.pad_x, lb.pad_y] * 2, np.float32)
    return Sample(buf.tobytes(), xyxy[~frame.ignore].astype(np.float32),
                  frame.classes[~frame.ignore], xyxy[frame.ignore].astype(np.float32))


def frame_truth(frame: DetFrame) -> FrameTruth:
    """Evaluation truth: ignored rows are VOC "difficult" boxes."""
    return FrameTruth(frame.boxes, frame.classes, frame.ignore)


def _pad(rows: Sequence[np.ndarray], width: int) -> tuple[np.ndarray, np.ndarray]:
    m = max((len(r) for r in rows), default=0)
    out = np.zeros((len(rows), m, width), np.float32)
    valid = np.zeros((len(rows), m), bool)
    for i, r in enumerate(rows):
        out[i, :len(r)] = np.asarray(r).reshape(-1, width)
        valid[i, :len(r)] = True
    return out, valid


_NOISE: dict[int, np.ndarray] = {}


def _noise_bank(h: int, w: int) -> np.ndarray:
    """A fixed field of unit Gaussian noise (int8, x16) larger than a frame: batches add a
    randomly placed crop of it, which costs a copy instead of drawing 1M normals per image."""
    key = h * 100_000 + w
    if key not in _NOISE:
        rng = np.random.default_rng(12345)
        _NOISE[key] = np.clip(rng.normal(0.0, 16.0, (h + 64, w + 64, 3)), -127, 127).astype(
            np.int8)
    return _NOISE[key]


def _jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast and colour balance through one lookup table, then noise."""
    mean = float(img[::8, ::8].mean())
    v = np.arange(256, dtype=np.float32)[:, None]
    gain = rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, 3).astype(np.float32)
    lut = np.clip((v - mean) * gain + mean + rng.uniform(-25, 25), 0, 255).astype(np.uint8)
    img = cv2.LUT(img, lut.reshape(256, 1, 3))
    sigma = rng.uniform(0.0, 5.0)
    if sigma > 0.5:
        h, w = img.shape[:2]
        bank = _noise_bank(h, w)
        oy, ox = int(rng.integers(0, 64)), int(rng.integers(0, 64))
        noisy = img.astype(np.float32) + bank[oy:oy + h, ox:ox + w] * np.float32(sigma / 16)
        img = np.clip(noisy, 0, 255).astype(np.uint8)
    return img


def make_batch(samples: Sequence[Sample], rng: np.random.Generator, augment: bool = True
               ) -> dict[str, Any]:
    """Decode, jitter and stack: ``images`` float32 (B, 3, H, W) RGB 0..1 (channels-last
    memory) and the targets padded to the batch's most boxes (``*_valid`` marks real rows)."""

    imgs, boxes, classes, ignores = [], [], [], []
    for s in samples:
        img = cv2.imdecode(np.frombuffer(s.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError("a training sample's JPEG does not decode")
        b, ig = s.boxes.copy(), s.ignore.copy()
        if augment:
            if rng.uniform() < 0.5:
                img = cv2.flip(img, 1)
                w = img.shape[1]
                b[:, [0, 2]] = w - b[:, [2, 0]]
                ig[:, [0, 2]] = w - ig[:, [2, 0]]
            img = _jitter(img, rng)
        imgs.append(img)
        boxes.append(b)
        classes.append(s.classes)
        ignores.append(ig)
    return stack_batch(imgs, boxes, classes, ignores)


def stack_batch(images_bgr: Sequence[np.ndarray], boxes: Sequence[np.ndarray],
                classes: Sequence[np.ndarray], ignores: Sequence[np.ndarray]) -> dict[str, Any]:
    """The batch dict of :func:`make_batch` from decoded, augmented BGR images and their
    targets: images RGB 0..1 (channels-last memory), targets padded to the most boxes."""
    import torch

    rgb = [cv2.cvtColor(i, cv2.COLOR_BGR2RGB) for i in images_bgr]
    x = torch.from_numpy(np.stack(rgb)).permute(0, 3, 1, 2)  # NHWC memory = channels-last
    gb, gv = _pad(boxes, 4)
    gc, _ = _pad([c.astype(np.float32)[:, None] for c in classes], 1)
    ib, iv = _pad(ignores, 4)
    return {"images": x.float().mul_(1.0 / 255.0), "gt_boxes": torch.from_numpy(gb),
            "gt_cls": torch.from_numpy(gc[..., 0]).long(), "gt_valid": torch.from_numpy(gv),
            "ignore_boxes": torch.from_numpy(ib), "ignore_valid": torch.from_numpy(iv)}


def bf16_supported() -> bool:
    """Whether this CPU runs bfloat16 matrix work natively (AMX or AVX-512 BF16)."""
    import torch

    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(torch.cpu, p, lambda: False)()) for p in probes)


def fit(samples: Sequence[Sample], epochs: int, batch: int = 16, lr: float = 2e-3,
        seed: int = 0, input_hw: tuple[int, int] = INPUT_HW, threads: int = 1,
        time_limit_s: float | None = None, bf16: bool | None = None,
        gains: tuple[float, float] = (5.0, 1.0),
        log: Callable[[str], None] = print,
        make: Callable[..., dict[str, Any]] | None = None, init: Path | None = None,
        grey_channel: int | None = None) -> tuple[Any, dict[str, Any]]:
    """Train from scratch (AdamW, warm-up then cosine, EMA); returns the EMA net and a log.

    ``bf16`` (default: when the CPU has native bfloat16) runs the convolutions under
    autocast; weights, loss and the exported model stay float32. The next batch is decoded
    in a thread while the current one trains; each batch has its own seeded generator, so
    the run is reproducible. ``make`` turns samples into a batch (default
    :func:`make_batch`; the early composites have their own). ``init``: an exported model to
    start from (:func:`plugins.tools.detector_net.load_onnx_weights`, ``grey_channel`` as
    there), its norms calibrated on the first batch.
    """
    from concurrent.futures import ThreadPoolExecutor

    import torch

    from plugins.tools.detector_net import (
        DetectionLoss,
        DetectorNet,
        ModelEma,
        calibrate_norms,
        load_onnx_weights,
    )

    torch.manual_seed(seed)
    torch.set_num_threads(max(1, threads))
    use_bf16 = bf16_supported() if bf16 is None else bf16
    net = DetectorNet(len(CLASSES))
    if init is not None:
        load_onnx_weights(net, init, grey_channel)
        first = (make or make_batch)(list(samples[:32]), np.random.default_rng([seed, 99]),
                                     augment=False)
        calibrate_norms(net, first["images"])
        log(f"started from {init} (its norms calibrated on 32 training frames)")
    net = net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    decay: list[torch.nn.Parameter] = []
    no_decay: list[torch.nn.Parameter] = []
    for p in net.parameters():
        (decay if p.ndim == 4 else no_decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 5e-4},
                             {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=(0.9, 0.99))
    loss_fn = DetectionLoss(len(CLASSES), input_hw, *gains)
    ema = ModelEma(net)
    steps_per_epoch = max(1, len(samples) // batch)
    total = steps_per_epoch * epochs
    warm = min(300, total // 5)
    orders = [np.random.default_rng([seed, e]).permutation(len(samples)) for e in range(epochs)]
    plan = [(e, i) for e in range(epochs) for i in range(steps_per_epoch)]

    def load(k: int) -> dict[str, Any]:
        e, i = plan[k]
        idx = orders[e][i * batch:(i + 1) * batch]
        return (make or make_batch)([samples[j] for j in idx],
                                    np.random.default_rng([seed, e, i, 7]))

    history: list[dict[str, float]] = []
    sums = {"loss": 0.0, "box": 0.0, "cls": 0.0}
    t0 = last_note = time.monotonic()
    stopped = False
    log(f"training {total} steps of {batch} ({len(samples)} frames x {epochs} epochs), "
        f"{torch.get_num_threads()} threads, {'bfloat16' if use_bf16 else 'float32'} convs")
    with ThreadPoolExecutor(1) as pool:
        nxt = pool.submit(load, 0)
        for step, (epoch, i) in enumerate(plan):
            b = nxt.result()
            if step + 1 < len(plan):
                nxt = pool.submit(load, step + 1)
            if i == 0:
                net.train()
                sums = dict.fromkeys(sums, 0.0)
            f = step / max(1, warm) if step < warm else \
                0.5 * (1 + math.cos(math.pi * (step - warm) / max(1, total - warm)))
            for g in opt.param_groups:
                g["lr"] = lr * max(f, 0.02)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
                raw = net(b["images"])
            loss, parts = loss_fn([r.float() for r in raw], b["gt_boxes"], b["gt_cls"],
                                  b["gt_valid"], b["ignore_boxes"], b["ignore_valid"])
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            ema.update(net)
            sums["loss"] += float(loss.detach())
            sums["box"] += parts["box"]
            sums["cls"] += parts["cls"]
            now = time.monotonic()
            if now - last_note > 60:
                last_note = now
                log(f"  epoch {epoch + 1} step {i + 1}/{steps_per_epoch}  loss "
                    f"{sums['loss'] / (i + 1):.3f}  {now - t0:.0f} s")
            stopped = time_limit_s is not None and now - t0 > time_limit_s
            if i + 1 == steps_per_epoch or stopped:
                n = i + 1
                row = {"epoch": epoch + 1, "loss": sums["loss"] / n, "box": sums["box"] / n,
                       "cls": sums["cls"] / n, "lr": opt.param_groups[0]["lr"],
                       "elapsed_s": round(now - t0, 1)}
                history.append(row)
                log(f"epoch {epoch + 1}/{epochs}  loss {row['loss']:.3f} (box {row['box']:.3f} "
                    f"cls {row['cls']:.3f})  lr {row['lr']:.2e}  {row['elapsed_s']:.0f} s")
            if stopped:
                log(f"time limit of {time_limit_s:.0f} s reached: training stopped")
                nxt.cancel()
                break
    ema.ema.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]
    return ema.ema, {"history": history, "steps": step + 1,
                     "train_s": round(time.monotonic() - t0, 1), "stopped_early": stopped,
                     "batch": batch, "lr": lr, "bf16": use_bf16}


def detect_all(model: Path, frames: Sequence[DetFrame], threads: int = 1,
               score_threshold: float = EVAL_SCORE_THRESHOLD) -> list[FrameDetections]:
    """Run the exported model through the "onnx" plugin on each frame's original image."""
    return detect_images(model, [f.image for f in frames], threads, score_threshold)


def detect_images(model: Path, images: Sequence[np.ndarray], threads: int = 1,
                  score_threshold: float = EVAL_SCORE_THRESHOLD) -> list[FrameDetections]:
    """The model through the "onnx" plugin on each image, as on the boat."""
    from plugins.detectors.onnx_detector import make_detector

    det = make_detector({"model": model, "providers": ["CPUExecutionProvider"],
                         "score_threshold": score_threshold, "max_det": 100,
                         "intra_op_threads": threads})
    out = []
    for image in images:
        boxes = det.detect(image)
        out.append(FrameDetections(np.array([[b.x0, b.y0, b.x1, b.y1] for b in boxes]).reshape(
            -1, 4), np.array([b.score for b in boxes]), np.array([b.class_id for b in boxes])))
    return out


def evaluate_model(model: Path, frames: Sequence[DetFrame], threads: int = 1
                   ) -> tuple[DetectionReport, list[FrameDetections]]:
    dets = detect_all(model, frames, threads)
    return evaluate(dets, [frame_truth(f) for f in frames], CLASSES), dets


def draw_examples(frames: Sequence[DetFrame], dets: Sequence[FrameDetections], path: Path,
                  n: int = 6, min_score: float = 0.25) -> Path:
    """A grid of held-out frames: true boxes green (ignored ones grey), detections red."""
    tiles = []
    for f, d in list(zip(frames, dets, strict=True))[:n]:
        img = cv2.resize(f.image, (640, 480)) if f.image.shape[:2] != (480, 640) else \
            f.image.copy()
        sx, sy = 640 / f.image.shape[1], 480 / f.image.shape[0]
        for b, ign in zip(f.boxes, f.ignore, strict=True):
            cv2.rectangle(img, (int(b[0] * sx), int(b[1] * sy)),
                          (int(b[2] * sx) - 1, int(b[3] * sy) - 1),
                          (160, 160, 160) if ign else (0, 220, 0), 1)
        for b, s, c in zip(d.boxes, d.scores, d.classes, strict=True):
            if s < min_score:
                continue
            p0 = (int(b[0] * sx), int(b[1] * sy))
            cv2.rectangle(img, p0, (int(b[2] * sx) - 1, int(b[3] * sy) - 1), (0, 0, 255), 1)
            cv2.putText(img, f"{CLASSES[int(c)]} {s:.2f}", (p0[0], max(10, p0[1] - 3)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 255), 1, cv2.LINE_AA)
        tiles.append(img)
    while len(tiles) % 3:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.concatenate([np.concatenate(tiles[i:i + 3], 1) for i in range(0, len(tiles), 3)])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), grid)
    return path


def draw_pr(report: DetectionReport, path: Path) -> Path | None:
    """Precision-recall curves per class (matplotlib; skipped when it is not installed)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=110)
    for c in report.per_class.values():
        if not np.isnan(c.ap):
            ax.plot(c.recall, np.maximum.accumulate(c.precision[::-1])[::-1],
                    label=f"{c.name} AP {c.ap:.3f}")
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
           title=f"held-out renders, mAP@0.5 = {report.mean_ap:.3f}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def add_train_command(subparsers: Any) -> Callable[[argparse.Namespace], int]:
    cores = os.cpu_count() or 1
    p = subparsers.add_parser(
        "train-detector",
        help="render labelled camera frames from random scenarios, train the small YOLO-style "
             "detector on the CPU, export ONNX (YOLOv8 layout), report held-out mAP@0.5")
    p.add_argument("--input", choices=("visual", "early"), default="visual",
                   help="visual: the camera image (camera_yolo.onnx); early: paper 003's "
                        "composite of LiDAR depth, thermal and visual with sensor-failure "
                        "augmentation (camera_yolo_early.onnx, the early strategy's model)")
    p.add_argument("--frames", type=int, default=None,
                   help="training frames to render (default 5600; early 3000)")
    p.add_argument("--val-frames", type=int, default=None,
                   help="held-out frames (default 300 in clear weather; early 400 in all four "
                        "conditions)")
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=1, help="seed of the training frames")
    p.add_argument("--val-seed", type=int, default=1001, help="seed of the held-out frames")
    p.add_argument("--fog", type=float, default=0.25, help="share of training frames with fog")
    p.add_argument("--out", type=Path, default=None,
                   help="model file (default: the shipped one of the --input)")
    p.add_argument("--init", type=Path, default=None,
                   help="start from this exported model (e.g. the shipped visual detector: "
                        "for --input early its RGB weights go to the composite's visual grey)")
    p.add_argument("--blank-p", type=float, default=0.15,
                   help="early: probability that a training composite's channel is blanked")
    p.add_argument("--frozen-p", type=float, default=0.05,
                   help="early: probability that a channel is frozen (another frame's plane)")
    p.add_argument("--report-dir", type=Path, default=REPORT_DIR,
                   help="where the JSON report and the PNGs go")
    p.add_argument("--jobs", type=int, default=cores, help="rendering worker processes")
    p.add_argument("--threads", type=int, default=cores, help="torch threads for training")
    p.add_argument("--precision", choices=("auto", "bf16", "fp32"), default="auto",
                   help="convolutions in bfloat16 (auto: when the CPU has AMX or AVX-512 BF16, "
                        "about 3x faster there) or float32")
    p.add_argument("--time-limit-min", type=float, default=25.0,
                   help="stop training after this long (the schedule is cut short)")
    return run_train


def run_train(args: argparse.Namespace) -> int:
    if getattr(args, "input", "visual") == "early":
        from plugins.tools.train_early import run_train_early

        return run_train_early(args)
    args.frames = 5600 if args.frames is None else args.frames
    args.val_frames = 300 if args.val_frames is None else args.val_frames
    args.out = DEFAULT_DETECTOR_MODEL if args.out is None else args.out
    log = partial(print, flush=True)
    t_start = time.monotonic()
    log(f"rendering {args.frames} training frames (seed {args.seed}) and {args.val_frames} "
        f"held-out frames (seed {args.val_seed}, clear weather) with {args.jobs} jobs")
    specs = random_specs(args.frames, args.seed, args.fog)
    samples = render_set(specs, args.jobs, transform=to_sample, progress=Progress("train frames"))
    val = render_set(random_specs(args.val_frames, args.val_seed, 0.0), args.jobs,
                     progress=Progress("held-out frames"))
    n_boxes = sum(len(s.boxes) for s in samples)
    counts = np.bincount(np.concatenate([s.classes for s in samples] + [np.zeros(0, np.int64)]),
                         minlength=len(CLASSES))
    render_s = time.monotonic() - t_start
    log(f"{n_boxes} training boxes {dict(zip(CLASSES, counts.tolist(), strict=True))}, "
        f"rendered in {render_s:.0f} s")
    net, train_log = fit(samples, args.epochs, args.batch, args.lr, args.seed,
                         threads=args.threads, time_limit_s=args.time_limit_min * 60,
                         bf16=None if args.precision == "auto" else args.precision == "bf16",
                         log=log)
    summary: dict[str, Any] = {
        "classes": list(CLASSES), "input_hw": list(INPUT_HW), "frames": args.frames,
        "seed": args.seed, "fog_share": args.fog, "epochs": args.epochs, "boxes": n_boxes,
        "render_s": round(render_s, 1), **{k: v for k, v in train_log.items() if k != "history"}}
    out = Path(args.out)
    from plugins.tools.detector_net import export_onnx

    export_onnx(net, out, CLASSES, INPUT_HW, training=summary)
    report, dets = evaluate_model(out, val, threads=1)
    # the same detections with only the too-small boxes ignored (mostly clipped or hidden
    # ones must be found too)
    strict = evaluate(dets, [FrameTruth(f.boxes, f.classes, f.pixels < MIN_PIXELS) for f in val],
                      CLASSES)
    n_ignored = int(sum(f.ignore.sum() for f in val))
    log(f"held-out mAP@0.5 on {len(val)} clear-weather renders (seed {args.val_seed}; "
        f"{n_ignored} tiny, mostly clipped or mostly hidden boxes ignored):")
    log(report.table())
    log(f"counting the mostly clipped and mostly hidden ones too: mAP@0.5 {strict.mean_ap:.3f} "
        f"({', '.join(f'{c.name} {c.ap:.3f}' for c in strict.per_class.values())})")
    result = {**summary, "history": train_log["history"], "model": str(out),
              "model_bytes": out.stat().st_size, "val_frames": len(val), "val_seed": args.val_seed,
              "heldout": report.as_dict(), "heldout_strict": strict.as_dict(),
              "total_s": round(time.monotonic() - t_start, 1)}
    rd = Path(args.report_dir)
    rd.mkdir(parents=True, exist_ok=True)
    (rd / "train_detector.json").write_text(json.dumps(result, indent=2) + "\n")
    pngs = [draw_examples(val, dets, rd / "train_detector_examples.png")]
    pr = draw_pr(report, rd / "train_detector_pr.png")
    pngs += [pr] if pr else []
    log(f"model written to {out} ({out.stat().st_size / 1e6:.2f} MB); report "
        f"{rd / 'train_detector.json'}, {', '.join(str(p) for p in pngs)}; "
        f"total {result['total_s']:.0f} s")
    sys.stdout.flush()
    return 0
