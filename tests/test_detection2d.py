"""Letterbox, NMS and decoders against known answers."""

from __future__ import annotations

import numpy as np
import pytest

from edge.perception.detection2d import (
    Decoded,
    decode,
    detect_layout,
    iou_matrix,
    letterbox,
    nms,
    to_blob,
    to_boxes,
    unletterbox,
)


def test_letterbox_landscape_scales_and_pads_centred() -> None:
    img = np.full((960, 1280, 3), 7, np.uint8)
    out, lb = letterbox(img, 640)
    assert out.shape == (640, 640, 3)
    assert lb.scale == 0.5
    assert lb.pad_x == 0
    assert lb.pad_y == 80
    assert (out[:80] == 114).all()
    assert (out[560:] == 114).all()
    assert (out[80:560] == 7).all()


def test_letterbox_odd_padding_and_portrait() -> None:
    img = np.zeros((101, 50, 3), np.uint8)
    out, lb = letterbox(img, (64, 64))
    # r = 64/101, new size 32 x 64 (w x h), 32 columns of padding split 16 / 16
    assert out.shape == (64, 64, 3)
    assert lb.pad_y == 0
    assert lb.pad_x == 16
    assert (out[:, :16] == 114).all()
    assert (out[:, 48:] == 114).all()
    out2, lb2 = letterbox(np.zeros((10, 13, 3), np.uint8), 13)  # 3 rows of padding: 1 top, 2 bottom
    assert out2.shape == (13, 13, 3)
    assert lb2.pad_y == 1
    assert (out2[0] == 114).all()
    assert (out2[11:] == 114).all()
    assert (out2[1:11] == 0).all()


def test_unletterbox_inverts_letterbox() -> None:
    img = np.zeros((480, 640, 3), np.uint8)
    _, lb = letterbox(img, 320)  # scale 0.5, pad_y 40
    back = unletterbox(np.array([[50.0, 90.0, 150.0, 140.0], [-5.0, 0.0, 400.0, 400.0]]), lb)
    np.testing.assert_allclose(back[0], [100, 100, 300, 200])
    np.testing.assert_allclose(back[1], [0, 0, 640, 480])  # clipped to the image


def test_to_blob_is_rgb_nchw_unit_range() -> None:
    img = np.zeros((2, 3, 3), np.uint8)
    img[..., 0] = 255  # blue in BGR
    blob = to_blob(img)
    assert blob.shape == (1, 3, 2, 3)
    assert blob.dtype == np.float32
    assert (blob[0, 2] == 1.0).all()
    assert (blob[0, :2] == 0.0).all()


def test_iou_matrix_known_values() -> None:
    a = np.array([[0, 0, 10, 10], [0, 0, 2, 2]], float)
    b = np.array([[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]], float)
    np.testing.assert_allclose(iou_matrix(a, b), [[50 / 150, 0, 1], [0, 0, 4 / 100]])


def test_nms_greedy_and_class_aware() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30], [1, 1, 11, 11],
                      [0.5, 0, 10.5, 10]], float)
    scores = np.array([0.9, 0.8, 0.7, 0.85, 0.6])
    # IoU(0, 1) = 81 / 119 = 0.68 > 0.5: box 1 and 3 go with 0 when classes are ignored
    assert nms(boxes, scores, 0.5).tolist() == [0, 2]
    cls = np.array([0, 0, 0, 1, 1])
    # class 1: box 3 (0.85) suppresses box 4 (IoU 0.8); class 0 keeps 0 and 2
    assert nms(boxes, scores, 0.5, cls).tolist() == [0, 3, 2]
    # box 1 duplicates box 3 (IoU 1); box 4 overlaps box 0 by 95 / 105 = 0.905
    assert nms(boxes, scores, 0.9).tolist() == [0, 3, 2]
    assert nms(boxes, scores, 0.95).tolist() == [0, 3, 2, 4]
    assert nms(boxes, scores, 0.5, cls, max_det=2).tolist() == [0, 3]
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


def test_nms_matches_bruteforce_on_random_boxes() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 100, (200, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(5, 30, (200, 2))], 1)
    scores = rng.uniform(0, 1, 200)
    cls = rng.integers(0, 3, 200)
    ref: list[int] = []
    for i in np.argsort(-scores):
        if all(cls[j] != cls[i] or iou_matrix(boxes[[i]], boxes[[j]])[0, 0] <= 0.4 for j in ref):
            ref.append(int(i))
    assert nms(boxes, scores, 0.4, cls, max_det=1000).tolist() == ref


@pytest.mark.parametrize(("shapes", "meta", "layout"), [
    ({"output0": [1, 84, 8400]}, {}, "yolov8"),
    ({"output0": [1, 300, 6]}, {"end2end": "True"}, "yolov8_nms"),
    ({"output0": [1, 300, 6]}, {}, "yolov8_nms"),
    ({"output": ["num", 7]}, {}, "yolov7_e2e"),
    ({"output": [1, 25200, 85]}, {}, "yolov7_raw"),
    ({"output": [1, 25200, 6]}, {}, "yolov7_raw"),
    ({"num_dets": [1, 1], "det_boxes": [1, 100, 4], "det_scores": [1, 100],
      "det_classes": [1, 100]}, {}, "efficient_nms"),
])
def test_detect_layout(shapes: dict, meta: dict, layout: str) -> None:
    assert detect_layout(shapes, meta) == layout


def test_detect_layout_rejects_unknown() -> None:
    with pytest.raises(ValueError, match="unrecognised"):
        detect_layout({"x": [1, 3, 80, 80, 85]})
    with pytest.raises(ValueError, match="outputs"):
        detect_layout({"a": [1, 2], "b": [3]})


def test_decode_yolov8_thresholds_and_nms() -> None:
    anchors = np.array([  # cx, cy, w, h, score class 0, score class 1
        [50, 50, 20, 20, 0.9, 0.1],
        [52, 52, 20, 20, 0.2, 0.8],  # overlaps anchor 0, other class: kept
        [200, 10, 10, 10, 0.1, 0.1],  # below the score threshold
        [200, 10, 10, 10, 0.3, 0.0],
        [51, 50, 20, 20, 0.7, 0.0],  # overlaps anchor 0, same class: suppressed
    ], np.float32)
    d = decode("yolov8", [anchors.T[None]], 0.25, 0.45)
    np.testing.assert_allclose(d.xyxy, [[40, 40, 60, 60], [42, 42, 62, 62], [195, 5, 205, 15]])
    np.testing.assert_allclose(d.scores, [0.9, 0.8, 0.3], rtol=1e-6)
    assert d.class_ids.tolist() == [0, 1, 0]  # overlapping boxes of different classes both kept


def test_to_boxes_names_and_drops_empty() -> None:
    _, lb = letterbox(np.zeros((480, 640, 3), np.uint8), 640)
    d = Decoded(np.array([[0, 80, 64, 160], [0, 0, 10, 70]], float), np.array([0.5, 0.4]),
                np.array([1, 0]))
    boxes = to_boxes(d, lb, {1: "buoy"})
    assert len(boxes) == 1  # the second lies entirely in the padding
    b = boxes[0]
    assert (b.x0, b.y0, b.x1, b.y1, b.class_name) == (0, 0, 64, 80, "buoy")
