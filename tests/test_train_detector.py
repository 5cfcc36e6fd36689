"""The detector trainer end to end on a tiny set: labels from the mask, the assigner, the
export in the YOLOv8 layout (equal to the torch graph), and the command's outputs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from plugins.detectors.onnx_detector import make_detector  # noqa: E402
from plugins.tools.detector_dataset import (  # noqa: E402
    CLASSES,
    MIN_PIXELS,
    mask_boxes,
    random_specs,
    render_frame,
)
from plugins.tools.detector_net import (  # noqa: E402
    DetectorNet,
    YoloV8Export,
    anchor_points,
    assign,
    export_onnx,
)
from plugins.tools.train_detector import INPUT_HW, make_batch, to_sample  # noqa: E402


def test_boxes_are_the_tight_boxes_of_the_mask() -> None:
    mask = np.full((20, 30), -1, np.int16)
    mask[2:5, 3:9] = 0
    mask[10:18, 20:22] = 2
    mask[4, 12] = 0  # a stray pixel widens box 0
    boxes, count = mask_boxes(mask, 3)
    np.testing.assert_array_equal(boxes, [[3, 2, 13, 5], [0, 0, 0, 0], [20, 10, 22, 18]])
    assert count.tolist() == [19, 0, 16]


def test_frames_are_deterministic_and_labelled_from_the_mask() -> None:
    spec = random_specs(3, seed=5)[1]
    a, b = render_frame(spec), render_frame(spec)
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.boxes, b.boxes)
    assert len(a.boxes) >= 1
    assert set(a.classes.tolist()) <= set(range(len(CLASSES)))
    assert np.all(a.ignore == ((a.pixels < MIN_PIXELS) | (a.truncated > 0.6)
                               | (a.occluded > 0.8)))
    h, w = a.image.shape[:2]
    assert np.all((a.boxes[:, 0] >= 0) & (a.boxes[:, 2] <= w) & (a.boxes[:, 3] <= h))
    assert random_specs(3, seed=5) == random_specs(3, seed=5) != random_specs(3, seed=6)


def hand_spec(targets: list[dict[str, object]]) -> dict[str, object]:
    return {"scenario": {"origin": {"lat": 63.4, "lon": 10.4}, "own_ship": {"heading_deg": 0.0},
                         "targets": targets},
            "mount": {"x": 0.0, "z": -2.5, "pitch": 0.0},
            "camera": {"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0, "width": 640,
                       "height": 480},
            "t_s": 0.0, "fog_m": None, "sun_az_deg": 120.0, "sun_el_deg": 30.0, "seed": 1}


def test_occlusion_is_the_hidden_share_of_the_silhouette() -> None:
    # a 3 m high quay at 60 m in front of a 6 m buoy at 120 m: the camera (2.5 m up) sees
    # over the quay only the buoy's top ~2.5 m
    quay = {"id": "q", "class": "quay", "position": {"range": 60.0, "bearing_deg": 0.0},
            "size": {"length": 30.0, "width": 5.0, "height": 3.0}}
    buoy = {"id": "b", "class": "buoy", "position": {"range": 120.0, "bearing_deg": 0.0},
            "size": {"length": 2.0, "width": 2.0, "height": 6.0}}
    f = render_frame(hand_spec([quay, buoy]))
    assert f.classes.tolist() == [CLASSES.index("quay"), CLASSES.index("buoy")]
    assert f.occluded[0] < 0.05  # nothing in front of the quay
    assert 0.5 < f.occluded[1] < 0.75  # geometry: 59 % hidden
    alone = render_frame(hand_spec([buoy]))
    assert alone.occluded[0] < 0.05
    assert alone.pixels[0] > f.pixels[1]
    assert np.all(f.truncated < 0.01)
    # a quay much wider than the view is mostly clipped: ignored
    wide = render_frame(hand_spec([{**quay, "size": {"length": 300.0, "width": 5.0,
                                                      "height": 3.0}, "course_deg": 90.0}]))
    assert wide.truncated[0] > 0.6
    assert wide.ignore[0]


def test_assigner_gives_a_tiny_object_a_positive_and_splits_claims() -> None:
    pts, st = anchor_points((64, 64))  # 8x8 + 4x4 + 2x2 cells
    n = len(pts)
    gt = torch.tensor([[[10.0, 11.0, 14.0, 16.0],  # 4 x 5 px: smaller than a cell
                        [0.0, 0.0, 40.0, 40.0], [24.0, 0.0, 64.0, 40.0]]])
    cls = torch.tensor([[1, 0, 2]])
    valid = torch.ones(1, 3, dtype=torch.bool)
    scores = torch.full((1, n, 3), 0.5)
    boxes = torch.cat([pts - 6.0, pts + 6.0], -1)[None]  # 12 px boxes round every anchor
    fg, tb, ts = assign(scores, boxes, pts, st, gt, cls, valid)
    assert fg.any()
    tiny = fg[0] & (tb[0] == gt[0, 0]).all(-1)
    assert tiny.any()  # the 4x5 box got at least one anchor
    assert torch.all(ts[0, tiny].argmax(-1) == 1)
    # every positive's target is at most its box's best IoU and of its box's class only
    assert float(ts.max()) <= 1.0
    assert torch.all((ts[0, fg[0]] > 0).sum(-1) <= 1)
    assert torch.all(ts[0, ~fg[0]] == 0)


def test_export_matches_torch_and_reads_as_yolov8(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = DetectorNet(len(CLASSES)).eval()
    path = export_onnx(net, tmp_path / "m.onnx", CLASSES, INPUT_HW, training={"note": "test"})
    model = onnx.load(str(path))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["names"] == ("{0: 'motor_boat', 1: 'sailing_boat', 2: 'ship', 3: 'buoy', "
                             "4: 'quay'}")
    assert (meta["stride"], meta["imgsz"], meta["task"]) == ("32", "[480, 640]", "detect")
    det = make_detector({"model": path, "providers": ["CPUExecutionProvider"]})
    assert det.layout == "yolov8"
    assert det.input_size == INPUT_HW
    assert det.class_names == dict(enumerate(CLASSES))
    n_anchors = sum((480 // s) * (640 // s) for s in (8, 16, 32))
    x = np.random.default_rng(1).random((1, 3, *INPUT_HW), dtype=np.float32)
    (out,) = det.session.run(None, {"images": x})
    assert out.shape == (1, 4 + len(CLASSES), n_anchors)
    with torch.no_grad():
        ref = YoloV8Export(net, INPUT_HW)(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(out, ref, rtol=1e-3, atol=1e-3)
    assert np.all(out[0, 2:4] > 0)
    assert np.all((out[0, 4:] >= 0) & (out[0, 4:] <= 1))


def test_batches_flip_boxes_with_the_image() -> None:
    frame = render_frame(random_specs(1, seed=9)[0])
    s = to_sample(frame)
    rng = np.random.default_rng(0)
    b = make_batch([s] * 8, rng)
    assert b["images"].shape == (8, 3, *INPUT_HW)
    assert float(b["images"].min()) >= 0.0
    assert float(b["images"].max()) <= 1.0
    xs = b["gt_boxes"][:, 0, 0].numpy()
    w = INPUT_HW[1]
    x0, x1 = s.boxes[0, 0], s.boxes[0, 2]
    assert set(np.round(xs, 3)) <= {round(float(x0), 3), round(float(w - x1), 3)}


def test_train_command_end_to_end(tmp_path: Path) -> None:
    from edge.plugins import build_registry
    from plugins.tools.train_detector import add_train_command

    reg = build_registry(load_entry_points=False, builtins=("plugins.tools.train_detector",))
    assert "train-detector" in reg.commands
    ap = argparse.ArgumentParser()
    handler = add_train_command(ap.add_subparsers(dest="command"))
    model = tmp_path / "det.onnx"
    args = ap.parse_args(["train-detector", "--frames", "8", "--val-frames", "3", "--epochs",
                          "2", "--batch", "4", "--jobs", "1", "--threads", "2", "--out",
                          str(model), "--report-dir", str(tmp_path / "report")])
    assert handler(args) == 0
    report = json.loads((tmp_path / "report" / "train_detector.json").read_text())
    assert report["steps"] == 4
    assert len(report["history"]) == 2
    assert set(report["heldout"]["per_class"]) == set(CLASSES)
    assert 0.0 <= report["heldout"]["mAP"] <= 1.0 or np.isnan(report["heldout"]["mAP"])
    assert (tmp_path / "report" / "train_detector_examples.png").stat().st_size > 1000
    det = make_detector({"model": model, "providers": ["CPUExecutionProvider"]})
    frame = render_frame(random_specs(1, seed=3)[0])
    boxes = det.detect(frame.image)  # an untrained net: any number of boxes, all well formed
    assert all(0 <= b.x0 < b.x1 <= frame.image.shape[1] and b.class_name in CLASSES
               for b in boxes)
    training = json.loads(det.session.get_modelmeta().custom_metadata_map["edge_training"])
    assert training["frames"] == 8
