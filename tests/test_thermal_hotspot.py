"""Thermal hot spots on synthetic frames with known blobs."""

from __future__ import annotations

import numpy as np
import pytest

from plugins.detectors.thermal_hotspot import (
    ThermalHotspotDetector,
    ThermalHotspotOptions,
    make_detector,
)


def boxes(det: ThermalHotspotDetector, frame: np.ndarray) -> list[tuple[float, ...]]:
    return sorted((b.x0, b.y0, b.x1, b.y1) for b in det.detect(frame))


def test_8bit_threshold_128_components_and_size_filter() -> None:
    rng = np.random.default_rng(0)
    frame = rng.integers(20, 110, (480, 640)).astype(np.uint8)  # cold water, noisy
    frame[100:140, 200:260] = 200  # hull: 40 x 60
    frame[300:305, 500:510] = 129  # just above the threshold
    frame[50:60, 50:60] = 128  # exactly at the threshold: not hot (p > 128)
    frame[400, 10] = 255  # single hot pixel: noise
    frame[10:13, 600:603] = 250  # 9 px, under min_area 20
    det = make_detector({"min_area_px": 20})
    assert boxes(det, frame) == [(200, 100, 260, 140), (500, 300, 510, 305)]
    found = det.detect(frame)
    assert found[0].x0 == 200
    assert found[0].class_name == "hotspot"
    assert found[0].score == pytest.approx((200 - 128) / 127)
    assert found[1].score == pytest.approx(1 / 127)
    assert len(make_detector({"min_area_px": 1}).detect(frame)) == 4
    assert boxes(make_detector({"min_area_px": 20, "max_area_px": 100}), frame) == [
        (500, 300, 510, 305)]


def test_connectivity_joins_diagonal_blobs_only_with_8() -> None:
    frame = np.zeros((30, 30), np.uint8)
    frame[5:10, 5:10] = 255
    frame[10:15, 10:15] = 255  # touches the first at a corner
    assert boxes(make_detector({"connectivity": 8}), frame) == [(5, 5, 15, 15)]
    assert boxes(make_detector({"connectivity": 4}), frame) == [(5, 5, 10, 10),
                                                                  (10, 10, 15, 15)]
    with pytest.raises(ValueError, match="connectivity"):
        make_detector({"connectivity": 6})


def test_radiometric_kelvin_and_raw_counts() -> None:
    temp = np.full((120, 160), 288.0, np.float32)  # 15 C water
    temp[20:40, 30:70] = 305.0  # warm hull, under 40 C
    temp[25:30, 40:46] = 360.0  # hot engine
    temp[80:90, 100:110] = 320.0
    det = make_detector({"temperature_threshold_k": 313.15, "min_area_px": 4})
    found = det.detect(temp)
    assert [(b.x0, b.y0, b.x1, b.y1) for b in found] == [(40, 25, 46, 30), (100, 80, 110, 90)]
    assert found[0].score == 1.0
    assert found[1].score == pytest.approx((320 - 313.15) / 20, 1e-5)
    raw = np.round(temp * 100).astype(np.uint16)  # Boson TLinear: 0.01 K per count
    assert boxes(det, raw) == boxes(det, temp)
    cold = make_detector({"temperature_threshold_k": 300.0})
    assert boxes(cold, temp) == [(30, 20, 70, 40), (100, 80, 110, 90)]


def test_colour_frame_and_rejects() -> None:
    frame = np.zeros((20, 20, 3), np.uint8)
    frame[2:6, 3:9] = 255
    assert boxes(ThermalHotspotDetector(), frame) == [(3, 2, 9, 6)]
    assert ThermalHotspotDetector().detect(np.zeros((20, 20), np.uint8)) == []
    with pytest.raises(ValueError, match="dtype"):
        ThermalHotspotDetector().detect(np.zeros((20, 20), np.int32))
    with pytest.raises(ValueError, match="HxW"):
        ThermalHotspotDetector().detect(np.zeros(20, np.uint8))
    assert isinstance(make_detector(ThermalHotspotOptions()), ThermalHotspotDetector)
