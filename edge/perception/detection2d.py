"""Model-independent parts of 2D detection: boxes, letterbox, NMS and YOLO output decoders.

Coordinates are continuous pixel coordinates (x right, y down) of the original image; a box
covering pixel columns 10..19 spans x0 = 10, x1 = 20. Decoders work in letterboxed input
pixels; :func:`unletterbox` maps them back. Layouts (see shared/reference/perception-anchors.md):

* ``yolov8``: Ultralytics ``[1, 4 + nc, N]``: cx, cy, w, h, then sigmoid class scores.
* ``yolov8_nms``: Ultralytics ``nms=True`` ``[1, K, 6]``: x0, y0, x1, y1, score, class.
* ``yolov7_e2e``: YOLOv7 ``--end2end`` on ORT ``[N, 7]``: batch, x0, y0, x1, y1, class, score.
* ``yolov7_raw``: YOLOv7 ``--grid`` ``[1, N, 5 + nc]``: cx, cy, w, h, objectness, class scores.
* ``efficient_nms``: TensorRT EfficientNMS: num_dets, det_boxes (xyxy), det_scores, det_classes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

# the camera detector trained on simulated renders by `edge train-detector` (YOLOv8 layout)
DEFAULT_DETECTOR_MODEL = Path(__file__).resolve().parent / "models" / "camera_yolo.onnx"
# the early strategy's: the same network on paper 003's composite (edge train-detector --input early)
DEFAULT_EARLY_MODEL = DEFAULT_DETECTOR_MODEL.with_name("camera_yolo_early.onnx")
LAYOUTS = ("yolov8", "yolov8_nms", "yolov7_e2e", "yolov7_raw", "efficient_nms")
PAD_VALUE = 114
MAX_WH = 7680.0  # class offset for class-aware NMS (Ultralytics' max_wh)


@dataclass(frozen=True)
class Box2D:
    """One detection in original-image pixels."""

    x0: float
    y0: float
    x1: float
    y1: float
    score: float
    class_id: int
    class_name: str

    @property
    def width(self) -> float:
        return self.x1 - self.x0

    @property
    def height(self) -> float:
        return self.y1 - self.y0


class Detector2D(Protocol):
    def detect(self, image: np.ndarray) -> list[Box2D]: ...


@dataclass(frozen=True)
class Letterbox:
    """How an image was fitted into the network input: ``x_in = x * scale + pad_x``."""

    scale: float
    pad_x: int
    pad_y: int
    src_shape: tuple[int, int]  # (h, w) of the original image
    dst_shape: tuple[int, int]  # (h, w) of the network input


def letterbox(image: np.ndarray, size: int | tuple[int, int],
              color: int = PAD_VALUE) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio and pad centred with ``color`` (Ultralytics LetterBox)."""
    dh_, dw_ = (size, size) if isinstance(size, int) else size
    h, w = image.shape[:2]
    r = min(dh_ / h, dw_ / w)
    new_w, new_h = int(round(w * r)), int(round(h * r))
    if (new_w, new_h) != (w, h):
        image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    dw, dh = (dw_ - new_w) / 2.0, (dh_ - new_h) / 2.0
    top, bottom = int(round(dh - 0.1)), int(round(dh + 0.1))
    left, right = int(round(dw - 0.1)), int(round(dw + 0.1))
    value = (color,) * (image.shape[2] if image.ndim == 3 else 1)
    out = cv2.copyMakeBorder(image, top, bottom, left, right, cv2.BORDER_CONSTANT, value=value)
    return out, Letterbox(r, left, top, (h, w), (dh_, dw_))


def to_blob(canvas: np.ndarray) -> np.ndarray:
    """BGR uint8 HWC -> RGB float32 NCHW in [0, 1]."""
    rgb = canvas[:, :, ::-1].transpose(2, 0, 1)
    return (np.ascontiguousarray(rgb, dtype=np.float32) * (1.0 / 255.0))[None]


def unletterbox(xyxy: np.ndarray, lb: Letterbox) -> np.ndarray:
    """Map ``[K, 4]`` boxes from network-input pixels back to the original image, clipped."""
    out = (xyxy.astype(np.float64) - [lb.pad_x, lb.pad_y, lb.pad_x, lb.pad_y]) / lb.scale
    h, w = lb.src_shape
    np.clip(out[:, 0::2], 0.0, w, out=out[:, 0::2])
    np.clip(out[:, 1::2], 0.0, h, out=out[:, 1::2])
    return out


def xywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    half = b[:, 2:4] * 0.5
    return np.concatenate([b[:, :2] - half, b[:, :2] + half], axis=1)


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box in ``a`` ``[N, 4]`` with every box in ``b`` ``[M, 4]`` (xyxy)."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0.0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0.0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0.0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def nms(xyxy: np.ndarray, scores: np.ndarray, iou_threshold: float,
        class_ids: np.ndarray | None = None, max_det: int = 300) -> np.ndarray:
    """Greedy NMS; indices kept, best score first. Class-aware when ``class_ids`` is given.

    Classes are separated by offsetting each box by ``class_id * MAX_WH`` so one pass handles
    all of them. Each step suppresses against one kept box with a vectorised IoU row, so the
    Python loop runs once per kept box (at most ``max_det``), not once per pair.
    """
    if len(scores) == 0:
        return np.zeros(0, dtype=np.int64)
    boxes = xyxy.astype(np.float64)
    if class_ids is not None:
        boxes = boxes + (class_ids.astype(np.float64) * MAX_WH)[:, None]
    order = np.argsort(-scores, kind="stable")
    x0, y0, x1, y1 = (np.ascontiguousarray(boxes[order, k]) for k in range(4))
    area = np.clip(x1 - x0, 0.0, None) * np.clip(y1 - y0, 0.0, None)
    n = len(order)
    suppressed = np.zeros(n, dtype=bool)
    keep: list[int] = []
    i = 0
    while i < n and len(keep) < max_det:
        keep.append(int(order[i]))
        j = i + 1  # compare with every later box through views: no gathers per step
        iw = np.minimum(x1[j:], x1[i]) - np.maximum(x0[j:], x0[i])
        ih = np.minimum(y1[j:], y1[i]) - np.maximum(y0[j:], y0[i])
        inter = np.clip(iw, 0.0, None) * np.clip(ih, 0.0, None)
        union = area[j:] + area[i] - inter
        # IoU > t  <=>  inter > t * union (union > 0); degenerate pairs never suppress
        suppressed[j:] |= (inter > iou_threshold * union) & (union > 0)
        nxt = np.flatnonzero(~suppressed[j:])
        if not nxt.size:
            break
        i = j + int(nxt[0])
    return np.asarray(keep, dtype=np.int64)


@dataclass(frozen=True)
class Decoded:
    """Detections in network-input pixels: ``xyxy [K, 4]``, ``scores [K]``, ``class_ids [K]``."""

    xyxy: np.ndarray
    scores: np.ndarray
    class_ids: np.ndarray

    @staticmethod
    def empty() -> Decoded:
        return Decoded(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=np.int64))

    def select(self, idx: np.ndarray) -> Decoded:
        return Decoded(self.xyxy[idx], self.scores[idx], self.class_ids[idx])


def detect_layout(shapes: Mapping[str, Sequence[int | str | None]],
                  metadata: Mapping[str, str] | None = None) -> str:
    """Guess the output layout from output names and shapes (dims may be symbolic).

    ``[1, K, 6]`` is ambiguous between Ultralytics ``nms=True`` and a one-class YOLOv7 raw
    head; the Ultralytics ``end2end`` metadata decides, else K <= 1000 means NMS output (raw
    heads have thousands of anchors at any useful input size).
    """
    names = set(shapes)
    if {"det_boxes", "det_scores", "det_classes"} <= names:
        return "efficient_nms"
    if len(shapes) != 1:
        raise ValueError(f"cannot tell the output layout from {len(shapes)} outputs "
                         f"{sorted(names)}; set the layout explicitly")
    (shape,) = shapes.values()
    dims = [d if isinstance(d, int) else None for d in shape]
    if len(dims) == 2 and dims[1] == 7:
        return "yolov7_e2e"
    if len(dims) == 3:
        a, b = dims[1], dims[2]
        e2e = str((metadata or {}).get("end2end", "")).lower() == "true"
        if b == 6 and (e2e or (a is not None and a <= 1000)):
            return "yolov8_nms"
        if a is not None and b is not None:
            return "yolov8" if a < b else "yolov7_raw"
    raise ValueError(f"unrecognised detector output shape {shape}; set the layout explicitly")


def _nms(xyxy: np.ndarray, scores: np.ndarray, cls: np.ndarray, iou_threshold: float,
         max_det: int) -> Decoded:
    d = Decoded(xyxy, scores, cls.astype(np.int64))
    return d.select(nms(d.xyxy, d.scores, iou_threshold, d.class_ids, max_det))


def _top(d: Decoded, score_threshold: float, max_det: int) -> Decoded:
    ok = np.flatnonzero(d.scores >= score_threshold)
    ok = ok[np.argsort(-d.scores[ok], kind="stable")][:max_det]
    return d.select(ok)


def decode(layout: str, outputs: Sequence[np.ndarray] | Mapping[str, np.ndarray],
           score_threshold: float = 0.25, iou_threshold: float = 0.45,
           max_det: int = 300) -> Decoded:
    """Decode one image's network outputs (batch 1) into boxes in network-input pixels."""
    if layout == "efficient_nms":
        if not isinstance(outputs, Mapping):
            raise ValueError("efficient_nms needs outputs by name")
        k = int(np.asarray(outputs["num_dets"]).reshape(-1)[0])
        d = Decoded(np.asarray(outputs["det_boxes"])[0, :k].reshape(-1, 4),
                    np.asarray(outputs["det_scores"])[0, :k].reshape(-1),
                    np.asarray(outputs["det_classes"])[0, :k].reshape(-1).astype(np.int64))
        return _top(d, score_threshold, max_det)
    out = np.asarray(list(outputs.values())[0] if isinstance(outputs, Mapping) else outputs[0])
    if layout == "yolov8":
        p = out[0].T  # [N, 4 + nc]
        cls_scores = p[:, 4:]
        if cls_scores.shape[1] == 0:
            return Decoded.empty()
        cls = cls_scores.argmax(axis=1)
        score = cls_scores[np.arange(len(p)), cls]
        ok = score >= score_threshold
        return _nms(xywh_to_xyxy(p[ok, :4]), score[ok], cls[ok], iou_threshold, max_det)
    if layout == "yolov7_raw":
        p = out[0]  # [N, 5 + nc]
        if p.shape[1] == 5:  # single-class export without class scores
            cls, score = np.zeros(len(p), dtype=np.int64), p[:, 4]
        else:
            cls = p[:, 5:].argmax(axis=1)
            score = p[:, 4] * p[np.arange(len(p)), 5 + cls]
        ok = score >= score_threshold
        return _nms(xywh_to_xyxy(p[ok, :4]), score[ok], cls[ok], iou_threshold, max_det)
    if layout == "yolov8_nms":
        p = out[0]  # [K, 6], zero-padded rows have score 0
        d = Decoded(p[:, :4], p[:, 4], p[:, 5].astype(np.int64))
        return _top(d, max(score_threshold, np.finfo(np.float32).tiny), max_det)
    if layout == "yolov7_e2e":
        p = out.reshape(-1, 7)
        p = p[p[:, 0] == 0]
        d = Decoded(p[:, 1:5], p[:, 6], p[:, 5].astype(np.int64))
        return _top(d, score_threshold, max_det)
    raise ValueError(f"unknown layout {layout!r} (known: {', '.join(LAYOUTS)})")


def to_boxes(d: Decoded, lb: Letterbox, class_names: Mapping[int, str]) -> list[Box2D]:
    """Decoded network-input boxes -> :class:`Box2D` in the original image; empty boxes dropped."""
    xyxy = unletterbox(d.xyxy, lb)
    ok = (xyxy[:, 2] > xyxy[:, 0]) & (xyxy[:, 3] > xyxy[:, 1])
    return [Box2D(float(b[0]), float(b[1]), float(b[2]), float(b[3]), float(s), int(c),
                  class_names.get(int(c), f"class_{int(c)}"))
            for b, s, c in zip(xyxy[ok], d.scores[ok], d.class_ids[ok], strict=True)]
