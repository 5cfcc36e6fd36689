"""mAP@0.5 of 2D detections: greedy matching by score, all-point interpolated AP per class.

The conventions are PASCAL VOC 2010+ / COCO's:

* Within one image and one class, detections are taken best score first; each matches the
  unmatched ground-truth box it overlaps most if that IoU is at least the threshold (a true
  positive), else it is a false positive. A ground-truth box matches at most one detection,
  so duplicates are false positives.
* Ground truth marked *difficult* (VOC) / *ignore* (COCO crowd) neither counts as an object
  to find nor punishes a detection on it: a detection that only overlaps difficult boxes is
  left out of the ranking.
* AP is the area under the precision envelope (precision made monotone from the right),
  summed at every recall step: VOC's all-point interpolation, not the 11-point one.
* A class without ground truth in the set has AP ``nan`` and is left out of the mean.

Boxes are ``[x0, y0, x1, y1]`` in pixels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from edge.perception.detection2d import iou_matrix


@dataclass(frozen=True)
class FrameTruth:
    """The ground truth of one image: ``boxes [M, 4]``, ``classes [M]``, ``difficult [M]``."""

    boxes: np.ndarray
    classes: np.ndarray
    difficult: np.ndarray | None = None

    def difficult_mask(self) -> np.ndarray:
        n = len(self.classes)
        return np.zeros(n, bool) if self.difficult is None else np.asarray(self.difficult, bool)


@dataclass(frozen=True)
class FrameDetections:
    """The detections of one image: ``boxes [K, 4]``, ``scores [K]``, ``classes [K]``."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray


@dataclass(frozen=True)
class ClassAP:
    name: str
    ap: float  # nan without ground truth
    n_gt: int  # not counting difficult boxes
    n_det: int  # detections in the ranking (those on difficult boxes left out)
    n_tp: int
    precision: np.ndarray = field(repr=False)  # along the ranking
    recall: np.ndarray = field(repr=False)
    scores: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class DetectionReport:
    iou_threshold: float
    per_class: dict[int, ClassAP]

    @property
    def mean_ap(self) -> float:
        aps = [c.ap for c in self.per_class.values() if not np.isnan(c.ap)]
        return float(np.mean(aps)) if aps else float("nan")

    def table(self) -> str:
        """A fixed-width text table: class, ground truth, detections, true positives, AP."""
        lines = [f"{'class':<14}{'gt':>6}{'det':>7}{'tp':>6}{'AP@' + str(self.iou_threshold):>9}"]
        for c in self.per_class.values():
            ap = "   -" if np.isnan(c.ap) else f"{c.ap:.3f}"
            lines.append(f"{c.name:<14}{c.n_gt:>6}{c.n_det:>7}{c.n_tp:>6}{ap:>9}")
        lines.append(f"{'mAP':<33}{self.mean_ap:>9.3f}")
        return "\n".join(lines)

    def as_dict(self) -> dict[str, object]:
        return {"iou_threshold": self.iou_threshold, "mAP": round(self.mean_ap, 4),
                "per_class": {c.name: {"ap": None if np.isnan(c.ap) else round(c.ap, 4),
                                       "gt": c.n_gt, "det": c.n_det, "tp": c.n_tp}
                              for c in self.per_class.values()}}


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """All-point interpolated AP of a ranking's recall/precision (recall non-decreasing)."""
    r = np.concatenate([[0.0], np.asarray(recall, np.float64), [1.0]])
    p = np.concatenate([[0.0], np.asarray(precision, np.float64), [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]  # the envelope
    step = np.flatnonzero(r[1:] != r[:-1])
    return float(np.sum((r[step + 1] - r[step]) * p[step + 1]))


def match_frame(det: FrameDetections, truth: FrameTruth, iou_threshold: float = 0.5
                ) -> tuple[np.ndarray, np.ndarray]:
    """Greedy matching in one image: (true positive [K], left out [K]) per detection.

    The IoU of every pair is one matrix (pairs of different classes set to -1); the greedy
    pass then walks the detections once, best score first.
    """
    k = len(det.scores)
    tp = np.zeros(k, bool)
    skip = np.zeros(k, bool)
    if k == 0 or len(truth.classes) == 0:
        return tp, skip
    iou = iou_matrix(np.asarray(det.boxes, np.float64).reshape(-1, 4),
                     np.asarray(truth.boxes, np.float64).reshape(-1, 4))
    same = np.asarray(det.classes)[:, None] == np.asarray(truth.classes)[None, :]
    iou = np.where(same, iou, -1.0)
    hard = truth.difficult_mask()
    on_difficult = ((iou >= iou_threshold) & hard[None, :]).any(axis=1)
    iou_easy = np.where(hard[None, :], -1.0, iou)
    taken = np.zeros(len(hard), bool)
    for i in np.argsort(-np.asarray(det.scores), kind="stable"):
        row = np.where(taken, -1.0, iou_easy[i])
        j = int(np.argmax(row))
        if row[j] >= iou_threshold:
            tp[i] = True
            taken[j] = True
        elif on_difficult[i]:
            skip[i] = True
    return tp, skip


def evaluate(detections: Sequence[FrameDetections], truths: Sequence[FrameTruth],
             class_names: Sequence[str] | Mapping[int, str],
             iou_threshold: float = 0.5) -> DetectionReport:
    """Per-class AP and mAP over a set of images (``detections[i]`` belongs to ``truths[i]``)."""
    if len(detections) != len(truths):
        raise ValueError(f"{len(detections)} detection frames for {len(truths)} truth frames")
    names = dict(class_names) if isinstance(class_names, Mapping) else dict(enumerate(class_names))
    all_s, all_c, all_tp, n_gt = [], [], [], np.zeros(max(names, default=-1) + 1, np.int64)
    for det, truth in zip(detections, truths, strict=True):
        tp, skip = match_frame(det, truth, iou_threshold)
        keep = ~skip
        all_s.append(np.asarray(det.scores, np.float64)[keep])
        all_c.append(np.asarray(det.classes, np.int64)[keep])
        all_tp.append(tp[keep])
        cls = np.asarray(truth.classes, np.int64)[~truth.difficult_mask()]
        n_gt += np.bincount(cls[(cls >= 0) & (cls < len(n_gt))], minlength=len(n_gt))
    scores = np.concatenate(all_s) if all_s else np.zeros(0)
    classes = np.concatenate(all_c) if all_c else np.zeros(0, np.int64)
    hits = np.concatenate(all_tp) if all_tp else np.zeros(0, bool)
    per_class: dict[int, ClassAP] = {}
    for cid, name in sorted(names.items()):
        sel = np.flatnonzero(classes == cid)
        order = sel[np.argsort(-scores[sel], kind="stable")]
        ctp = np.cumsum(hits[order])
        cfp = np.cumsum(~hits[order])
        npos = int(n_gt[cid])
        recall = ctp / npos if npos else np.zeros(len(order))
        precision = ctp / np.maximum(ctp + cfp, 1)
        ap = average_precision(recall, precision) if npos else float("nan")
        per_class[cid] = ClassAP(name, ap, npos, len(order), int(ctp[-1]) if len(ctp) else 0,
                                 precision, recall, scores[order])
    return DetectionReport(iou_threshold, per_class)
