"""The ONNX detector on tiny models whose outputs are constants, so the boxes are known exactly.

The image is 1280 x 960 and the network input 640: scale 0.5, 80 rows of padding on top.
Two objects: A (100, 200)-(300, 400) class 0, score 0.9; B (600, 500)-(800, 700) class 1, 0.8.
In network-input pixels they are A' (50, 180)-(150, 280) and B' (300, 330)-(400, 430).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from edge.perception.detection2d import Box2D
from plugins.detectors import onnx_detector
from plugins.detectors.onnx_detector import (
    DetectorError,
    OnnxDetector,
    OnnxDetectorOptions,
    make_detector,
)

A = (100.0, 200.0, 300.0, 400.0)
B = (600.0, 500.0, 800.0, 700.0)
A_IN = [50.0, 180.0, 150.0, 280.0]
B_IN = [300.0, 330.0, 400.0, 430.0]
IMAGE = np.full((960, 1280, 3), 90, np.uint8)


def build_model(path: Path, outputs: dict[str, np.ndarray], meta: dict[str, str] | None = None,
                input_hw: tuple[int, int] = (640, 640)) -> Path:
    """A graph whose outputs are Constant -> Identity; the image input is accepted and unused."""
    nodes, outs = [], []
    for name, value in outputs.items():
        nodes.append(helper.make_node("Constant", [], [f"{name}_c"],
                                      value=numpy_helper.from_array(value, f"{name}_v")))
        nodes.append(helper.make_node("Identity", [f"{name}_c"], [name]))
        elem = helper.np_dtype_to_tensor_dtype(value.dtype)
        outs.append(helper.make_tensor_value_info(name, elem, list(value.shape)))
    image = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, *input_hw])
    graph = helper.make_graph(nodes, "tiny", [image], outs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in (meta or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def xywh(box: list[float]) -> list[float]:
    return [(box[0] + box[2]) / 2, (box[1] + box[3]) / 2, box[2] - box[0], box[3] - box[1]]


def assert_expected(boxes: list[Box2D], names: tuple[str, str] = ("boat", "buoy")) -> None:
    assert len(boxes) == 2
    a, b = boxes
    np.testing.assert_allclose([a.x0, a.y0, a.x1, a.y1], A, atol=1e-3)
    np.testing.assert_allclose([b.x0, b.y0, b.x1, b.y1], B, atol=1e-3)
    assert (a.class_id, a.class_name, b.class_id, b.class_name) == (0, names[0], 1, names[1])
    assert a.score == pytest.approx(0.9, abs=1e-6)
    assert b.score == pytest.approx(0.8, abs=1e-6)


def detector(path: Path, **kw: object) -> OnnxDetector:
    return make_detector({"model": path, "providers": ["CPUExecutionProvider"], **kw})


def test_yolov8_raw_with_metadata_names(tmp_path: Path) -> None:
    anchors = np.zeros((16, 6), np.float32)  # cx, cy, w, h, boat, buoy
    anchors[:, :4] = [320, 320, 10, 10]
    anchors[:, 4:] = 0.05  # background anchors under the threshold
    anchors[0] = [*xywh(A_IN), 0.9, 0.05]
    anchors[1] = [*xywh([52, 182, 152, 282]), 0.6, 0.0]  # duplicate of A: suppressed by NMS
    anchors[2] = [*xywh(B_IN), 0.1, 0.8]
    anchors[3] = [*xywh([51, 180, 151, 280]), 0.0, 0.3]  # buoy on top of A: kept (class-aware)
    path = build_model(tmp_path / "v8.onnx", {"output0": anchors.T[None].copy()},
                       {"names": "{0: 'boat', 1: 'buoy'}", "stride": "32", "task": "detect"})
    det = detector(path)
    assert det.layout == "yolov8"
    assert det.input_size == (640, 640)
    boxes = det.detect(IMAGE)
    assert len(boxes) == 3
    assert boxes[2].class_name == "buoy"
    np.testing.assert_allclose([boxes[2].x0, boxes[2].y0], [102, 200], atol=1e-3)
    assert_expected(boxes[:2])
    # raising the threshold removes the stray buoy
    assert_expected(detector(path, score_threshold=0.5).detect(IMAGE))


def test_yolov8_nms_output(tmp_path: Path) -> None:
    out = np.zeros((1, 300, 6), np.float32)  # zero-padded rows
    out[0, 0] = [*B_IN, 0.8, 1]
    out[0, 1] = [*A_IN, 0.9, 0]
    path = build_model(tmp_path / "v8nms.onnx", {"output0": out},
                       {"names": "{0: 'boat', 1: 'buoy'}", "end2end": "True"})
    det = detector(path)
    assert det.layout == "yolov8_nms"
    assert_expected(det.detect(IMAGE))


def test_yolov7_end_to_end(tmp_path: Path) -> None:
    out = np.array([[0, *A_IN, 0, 0.9], [0, *B_IN, 1, 0.8],
                    [1, 0, 0, 100, 100, 0, 0.95],  # another batch item: ignored
                    [0, 400, 400, 500, 500, 0, 0.1]], np.float32)  # under the threshold
    path = build_model(tmp_path / "v7e2e.onnx", {"output": out})
    det = detector(path, class_names=["vessel", "marker"])
    assert det.layout == "yolov7_e2e"
    assert_expected(det.detect(IMAGE), ("vessel", "marker"))


def test_yolov7_raw_objectness(tmp_path: Path) -> None:
    rows = np.zeros((20, 7), np.float32)  # cx, cy, w, h, obj, cls0, cls1
    rows[:, :4] = [320, 320, 10, 10]
    rows[:, 4:] = [0.9, 0.2, 0.1]  # obj x cls = 0.18 < 0.25
    rows[0] = [*xywh(A_IN), 1.0, 0.9, 0.0]
    rows[1] = [*xywh(B_IN), 0.8, 0.0, 1.0]
    rows[2] = [*xywh([50, 181, 150, 281]), 0.9, 0.8, 0.0]  # 0.72, duplicate of A
    path = build_model(tmp_path / "v7raw.onnx", {"output": rows[None].copy()})
    det = detector(path, class_names={0: "boat", 1: "buoy"})
    assert det.layout == "yolov7_raw"
    assert_expected(det.detect(IMAGE))


def test_efficient_nms_outputs(tmp_path: Path) -> None:
    boxes = np.zeros((1, 100, 4), np.float32)
    boxes[0, :3] = [A_IN, B_IN, [0, 0, 1, 1]]
    scores = np.zeros((1, 100), np.float32)
    scores[0, :3] = [0.9, 0.8, 0.99]  # the third is beyond num_dets
    classes = np.zeros((1, 100), np.int32)
    classes[0, 1] = 1
    path = build_model(tmp_path / "trt.onnx", {
        "num_dets": np.array([[2]], np.int32), "det_boxes": boxes, "det_scores": scores,
        "det_classes": classes}, {"names": "['boat', 'buoy']"})
    det = detector(path)
    assert det.layout == "efficient_nms"
    assert_expected(det.detect(IMAGE))


def test_input_size_from_model_and_grayscale(tmp_path: Path) -> None:
    out = np.array([[0, 25, 90, 75, 140, 0, 0.9]], np.float32)  # input 320: scale 0.25, pad 40
    path = build_model(tmp_path / "m.onnx", {"output": out}, input_hw=(320, 320))
    det = detector(path)
    assert det.input_size == (320, 320)
    (box,) = det.detect(np.zeros((960, 1280), np.uint8))
    np.testing.assert_allclose([box.x0, box.y0, box.x1, box.y1], A, atol=1e-3)
    assert box.class_name == "class_0"
    with pytest.raises(ValueError, match="BGR uint8"):
        det.detect(np.zeros((10, 10, 3), np.float32))


def test_truncated_missing_and_garbage_models(tmp_path: Path) -> None:
    good = build_model(tmp_path / "good.onnx", {"output": np.zeros((1, 7), np.float32)})
    data = good.read_bytes()
    bad = tmp_path / "truncated.onnx"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DetectorError, match="cannot be loaded"):
        detector(bad)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model at all" * 10)
    with pytest.raises(DetectorError, match="cannot be loaded"):
        detector(junk)
    with pytest.raises(DetectorError, match="does not exist"):
        detector(tmp_path / "missing.onnx")


def test_unrecognised_output_is_a_clear_error(tmp_path: Path) -> None:
    path = build_model(tmp_path / "heads.onnx", {"p3": np.zeros((1, 3, 4, 4, 7), np.float32)})
    with pytest.raises(DetectorError, match="unrecognised detector output"):
        detector(path)
    assert detector(path, layout="yolov7_raw").layout == "yolov7_raw"  # explicit override


def test_provider_fallback_is_logged(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                     caplog: pytest.LogCaptureFixture) -> None:
    import onnxruntime as ort

    path = build_model(tmp_path / "m.onnx", {"output": np.zeros((1, 7), np.float32)})
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    with caplog.at_level(logging.WARNING, logger=onnx_detector.__name__):
        det = OnnxDetector(OnnxDetectorOptions(model=path))  # default: TensorRT, CUDA, CPU
    assert det.provider == "CPUExecutionProvider"
    assert "TensorrtExecutionProvider is not available; falling back to CPUExecutionProvider" \
        in caplog.text
    with pytest.raises(DetectorError, match="none of the execution providers"):
        detector(path, providers=["CUDAExecutionProvider"])


def test_registry_and_hook() -> None:
    from edge.plugins import Catalog

    assert set(onnx_detector.DETECTORS) == {"onnx", "thermal_hotspot"}
    hot = onnx_detector.DETECTORS["thermal_hotspot"]({"min_area_px": 1})
    frame = np.zeros((20, 20), np.uint8)
    frame[5:8, 5:9] = 200
    assert [(b.x0, b.y0, b.x1, b.y1) for b in hot.detect(frame)] == [(5, 5, 9, 8)]
    catalog: Catalog[object] = Catalog("detector")
    onnx_detector.edge_register_detectors(catalog)
    assert catalog.get("onnx").options is OnnxDetectorOptions
