"""The "thermal_hotspot" detector: threshold, connected components, size filter (paper 003).

Paper 003 binarises 8-bit thermal at 128 (``255 if p > 128 else 0``). Radiometric frames are
thresholded on temperature instead: float frames are kelvin, uint16 frames are raw counts
mapped linearly (``K = raw * raw_scale_k + raw_offset_k``; FLIR Boson/ADK TLinear high
resolution is 0.01 K per count).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from edge.hookspecs import hookimpl
from edge.perception.detection2d import Box2D


class ThermalHotspotOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    threshold: int = Field(128, ge=0, le=254, description="8-bit frames: hot when p > threshold")
    temperature_threshold_k: float = Field(
        313.15, gt=0.0, description="radiometric frames: hot when T > this (kelvin)")
    raw_scale_k: float = Field(0.01, gt=0.0, description="uint16 radiometric: kelvin per count")
    raw_offset_k: float = Field(0.0, description="uint16 radiometric: kelvin at count 0")
    score_span_k: float = Field(20.0, gt=0.0,
                                description="radiometric: excess over threshold giving score 1")
    min_area_px: int = Field(4, ge=1, description="smaller blobs are noise")
    max_area_px: int | None = Field(None, ge=1, description="larger blobs are dropped")
    connectivity: int = Field(8, description="4 or 8")
    class_name: str = "hotspot"


class ThermalHotspotDetector:
    """Hot blobs as boxes; ``score`` grows with the blob's peak above the threshold."""

    def __init__(self, options: ThermalHotspotOptions | None = None) -> None:
        self.options = options or ThermalHotspotOptions()
        if self.options.connectivity not in (4, 8):
            raise ValueError("connectivity must be 4 or 8")

    def hot_mask(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(mask uint8 0/1, values compared, threshold, span) for any supported frame type."""
        o = self.options
        if frame.ndim == 3:
            if frame.dtype != np.uint8:
                raise ValueError(f"colour thermal frames must be uint8, got {frame.dtype}")
            frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if frame.ndim != 2:
            raise ValueError(f"expected an HxW thermal frame, got shape {frame.shape}")
        if frame.dtype == np.uint8:
            values = frame
            thr, span = float(o.threshold), 255.0 - o.threshold
        elif frame.dtype == np.uint16:
            values = frame.astype(np.float32) * np.float32(o.raw_scale_k) + np.float32(
                o.raw_offset_k)
            thr, span = o.temperature_threshold_k, o.score_span_k
        elif np.issubdtype(frame.dtype, np.floating):
            values = frame
            thr, span = o.temperature_threshold_k, o.score_span_k
        else:
            raise ValueError(f"unsupported thermal frame dtype {frame.dtype}")
        return (values > thr).astype(np.uint8), values, thr, span

    def detect(self, frame: np.ndarray) -> list[Box2D]:
        o = self.options
        mask, values, thr, span = self.hot_mask(frame)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=o.connectivity)
        if n <= 1:
            return []
        area = stats[1:, cv2.CC_STAT_AREA]
        ok = area >= o.min_area_px
        if o.max_area_px is not None:
            ok &= area <= o.max_area_px
        # Peak per component over the hot pixels only (label 0 is the background).
        hot = mask.astype(bool)
        peak = np.full(n, -np.inf)
        np.maximum.at(peak, labels[hot], values[hot].astype(np.float64))
        score = np.clip((peak[1:] - thr) / span, 0.0, 1.0)
        boxes = []
        for i in np.flatnonzero(ok):
            x, y, w, h = (int(v) for v in stats[i + 1, :4])
            boxes.append(Box2D(float(x), float(y), float(x + w), float(y + h),
                               float(score[i]), 0, o.class_name))
        boxes.sort(key=lambda b: -b.score)
        return boxes


def make_detector(options: ThermalHotspotOptions | dict[str, Any] | None = None
                  ) -> ThermalHotspotDetector:
    if options is not None and not isinstance(options, ThermalHotspotOptions):
        options = ThermalHotspotOptions.model_validate(options)
    return ThermalHotspotDetector(options)


@hookimpl
def edge_register_detectors(catalog: Any) -> None:
    catalog.add("thermal_hotspot", make_detector, options=ThermalHotspotOptions,
                summary="thermal hot spots: threshold, connected components, size filter")
