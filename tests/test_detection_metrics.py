"""mAP@0.5 against answers worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.perception.detection_metrics import (
    FrameDetections,
    FrameTruth,
    average_precision,
    evaluate,
    match_frame,
)

BOX_A = [10.0, 10.0, 50.0, 50.0]
BOX_B = [100.0, 100.0, 140.0, 180.0]
BOX_C = [200.0, 20.0, 260.0, 60.0]


def truth(boxes: list[list[float]], classes: list[int], difficult: list[bool] | None = None
          ) -> FrameTruth:
    return FrameTruth(np.array(boxes).reshape(-1, 4), np.array(classes),
                      None if difficult is None else np.array(difficult))


def dets(boxes: list[list[float]], scores: list[float], classes: list[int]) -> FrameDetections:
    return FrameDetections(np.array(boxes).reshape(-1, 4), np.array(scores), np.array(classes))


def shifted(box: list[float], dx: float) -> list[float]:
    return [box[0] + dx, box[1], box[2] + dx, box[3]]


def test_perfect_detections_give_ap_one() -> None:
    gt = [truth([BOX_A, BOX_B], [0, 0]), truth([BOX_C], [0])]
    det = [dets([BOX_A, BOX_B], [0.9, 0.8], [0, 0]), dets([BOX_C], [0.7], [0])]
    rep = evaluate(det, gt, ["boat"])
    assert rep.per_class[0].ap == pytest.approx(1.0)
    assert rep.mean_ap == pytest.approx(1.0)
    assert (rep.per_class[0].n_gt, rep.per_class[0].n_tp) == (3, 3)


def test_a_missed_object_halves_recall() -> None:
    rep = evaluate([dets([BOX_A], [0.9], [0])], [truth([BOX_A, BOX_B], [0, 0])], ["boat"])
    assert rep.per_class[0].ap == pytest.approx(0.5)


def test_a_false_positive_ranked_first() -> None:
    # ranking FP (0.9), TP (0.8): precision 0, 1/2 at recall 0, 1 -> AP = 1 * 1/2
    rep = evaluate([dets([BOX_C, BOX_A], [0.9, 0.8], [0, 0])], [truth([BOX_A], [0])], ["boat"])
    assert rep.per_class[0].ap == pytest.approx(0.5)
    # ranked last it costs nothing: the envelope is 1 up to recall 1
    rep = evaluate([dets([BOX_C, BOX_A], [0.1, 0.8], [0, 0])], [truth([BOX_A], [0])], ["boat"])
    assert rep.per_class[0].ap == pytest.approx(1.0)


def test_hand_computed_ranking() -> None:
    # 3 objects; ranking TP, FP, TP, FP: recall 1/3, 1/3, 2/3, 2/3; precision 1, 1/2, 2/3, 1/2
    # envelope: 1 up to recall 1/3, 2/3 up to 2/3 -> AP = 1/3 + 2/9 = 5/9
    gt = [truth([BOX_A, BOX_B, BOX_C], [0, 0, 0])]
    det = [dets([BOX_A, shifted(BOX_A, 300), BOX_B, shifted(BOX_B, 300)],
                [0.9, 0.8, 0.7, 0.6], [0, 0, 0, 0])]
    assert evaluate(det, gt, ["boat"]).per_class[0].ap == pytest.approx(5 / 9)


def test_two_classes_are_matched_and_averaged_separately() -> None:
    gt = [truth([BOX_A, BOX_B], [0, 1])]
    # class 0: perfect. class 1: a class-0 box on B does not count for class 1, and the
    # class-1 box on A is a false positive ranked above the true one
    det = [dets([BOX_A, BOX_A, BOX_B, BOX_B], [0.9, 0.95, 0.5, 0.6], [0, 1, 1, 0])]
    rep = evaluate(det, gt, {0: "boat", 1: "buoy"})
    assert rep.per_class[0].ap == pytest.approx(1.0)  # TP 0.9 above FP 0.6 (on B)
    assert rep.per_class[1].ap == pytest.approx(0.5)
    assert rep.mean_ap == pytest.approx(0.75)
    assert "buoy" in rep.table()


def test_iou_threshold_and_duplicates() -> None:
    gt = [truth([BOX_A], [0])]
    # IoU of A with A shifted by 10 px: 30 * 40 / (2 * 1600 - 1200) = 0.6
    tp, _ = match_frame(dets([shifted(BOX_A, 10)], [0.9], [0]), gt[0], 0.5)
    assert tp.tolist() == [True]
    tp, _ = match_frame(dets([shifted(BOX_A, 10)], [0.9], [0]), gt[0], 0.7)
    assert tp.tolist() == [False]
    # a duplicate is a false positive even with a higher IoU than the first-ranked match
    tp, _ = match_frame(dets([shifted(BOX_A, 10), BOX_A], [0.9, 0.8], [0, 0]), gt[0])
    assert tp.tolist() == [True, False]


def test_greedy_takes_the_best_free_box() -> None:
    # two neighbouring objects; the best detection overlaps both, more of the second
    left, right = [0.0, 0.0, 40.0, 40.0], [30.0, 0.0, 70.0, 40.0]
    det = dets([[25.0, 0.0, 65.0, 40.0], [0.0, 0.0, 40.0, 40.0]], [0.9, 0.8], [0, 0])
    tp, _ = match_frame(det, truth([left, right], [0, 0]))
    assert tp.tolist() == [True, True]


def test_difficult_boxes_neither_count_nor_punish() -> None:
    gt = [truth([BOX_A, BOX_B], [0, 0], [False, True])]
    rep = evaluate([dets([BOX_B, BOX_A], [0.9, 0.8], [0, 0])], gt, ["boat"])
    c = rep.per_class[0]
    assert (c.ap, c.n_gt, c.n_det) == (pytest.approx(1.0), 1, 1)
    # missing the difficult box costs nothing either
    rep = evaluate([dets([BOX_A], [0.8], [0])], gt, ["boat"])
    assert rep.per_class[0].ap == pytest.approx(1.0)


def test_absent_class_is_left_out_of_the_mean() -> None:
    rep = evaluate([dets([BOX_A, BOX_C], [0.9, 0.5], [0, 1])], [truth([BOX_A], [0])],
                   ["boat", "buoy"])
    assert math.isnan(rep.per_class[1].ap)
    assert rep.per_class[1].n_det == 1
    assert rep.mean_ap == pytest.approx(1.0)
    assert rep.as_dict()["per_class"]["buoy"]["ap"] is None  # type: ignore[index]


def test_no_detections_and_empty_frames() -> None:
    rep = evaluate([dets([], [], []), dets([], [], [])], [truth([BOX_A], [0]), truth([], [])],
                   ["boat"])
    assert rep.per_class[0].ap == 0.0
    with pytest.raises(ValueError, match="truth frames"):
        evaluate([dets([], [], [])], [], ["boat"])


def test_average_precision_envelope() -> None:
    assert average_precision(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])) == \
        pytest.approx(0.5 + 0.5 * 2 / 3)
    assert average_precision(np.zeros(0), np.zeros(0)) == 0.0
