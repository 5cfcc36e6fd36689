"""The shipped camera detector through the "onnx" plugin on held-out renders (issue 5: mAP@0.5
of at least 0.8 on clear-weather scenes), and a damaged copy of it refused clearly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge.perception.detection2d import DEFAULT_DETECTOR_MODEL
from edge.perception.detection_metrics import DetectionReport
from plugins.detectors.onnx_detector import DetectorError, make_detector
from plugins.tools.detector_dataset import CLASSES, random_specs, render_set
from plugins.tools.train_detector import evaluate_model

HELD_OUT_SEED = 777_777  # never used in training (the shipped model: seed 1, held-out 1001)
FRAMES = 36

pytestmark = pytest.mark.skipif(not DEFAULT_DETECTOR_MODEL.is_file(),
                                reason="the shipped detector model is not in this checkout")


def test_shipped_model_is_the_default_and_reads_as_yolov8() -> None:
    det = make_detector({"providers": ["CPUExecutionProvider"]})
    assert det.options.model == DEFAULT_DETECTOR_MODEL
    assert det.layout == "yolov8"
    assert det.input_size == (480, 640)
    assert det.class_names == dict(enumerate(CLASSES))
    assert DEFAULT_DETECTOR_MODEL.stat().st_size < 8_000_000


def test_shipped_model_map_on_held_out_clear_weather_renders() -> None:
    frames = render_set(random_specs(FRAMES, HELD_OUT_SEED, fog_probability=0.0), progress=False)
    report, dets = evaluate_model(DEFAULT_DETECTOR_MODEL, frames)
    print(f"\nshipped detector on {FRAMES} held-out renders (seed {HELD_OUT_SEED}):\n"
          f"{report.table()}")
    n_gt = sum(c.n_gt for c in report.per_class.values())
    assert n_gt >= 60  # enough objects for the figure to mean something
    assert report.mean_ap >= 0.8
    # at the plugin's default score threshold it finds most objects with few false alarms
    tp, fp = at_threshold(report, 0.25)
    print(f"at score >= 0.25: recall {tp / n_gt:.3f}, precision {tp / max(tp + fp, 1):.3f}")
    assert tp >= 0.7 * n_gt  # 300 held-out frames: recall 0.82, precision 0.85
    assert tp >= 0.75 * (tp + fp)
    assert all(np.all(d.scores >= 0.01) for d in dets)


def at_threshold(report: DetectionReport, threshold: float) -> tuple[int, int]:
    """True and false positives among the ranked detections scoring at least ``threshold``."""
    tp = fp = 0
    for c in report.per_class.values():
        k = int(np.sum(c.scores >= threshold))
        if k:
            t = round(float(c.recall[k - 1]) * c.n_gt)
            tp, fp = tp + t, fp + k - t
    return tp, fp


def test_truncated_model_is_a_clear_detector_error(tmp_path: Path) -> None:
    data = DEFAULT_DETECTOR_MODEL.read_bytes()
    broken = tmp_path / "truncated.onnx"
    broken.write_bytes(data[: len(data) // 2])
    with pytest.raises(DetectorError, match="cannot be loaded"):
        make_detector({"model": broken, "providers": ["CPUExecutionProvider"]})
    with pytest.raises(DetectorError, match="does not exist"):
        make_detector({"model": tmp_path / "missing.onnx"})
