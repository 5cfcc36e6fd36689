"""The "range_gate" strategy: the LiDAR pipeline's detections within a band of ranges.

An example edge strategy composed of the perception blocks the built-in "lidar" strategy
uses (:func:`edge.perception.lidar_pipeline.merge_to_body` and ``detect_obstacles``), with
one step of its own: a detection whose nearest point lies closer than ``min_range_m`` or
farther than ``max_range_m`` (horizontal distance from the body origin) is dropped. Close
in, a LiDAR sees the vessel's own rigging, a swinging boom, the tender on its painter and
the wake, which a fixed ``vessel.hull_box`` cannot describe; far out, small clusters are too
sparse to be worth a track.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from edge.config import StrategySpec
from edge.hookspecs import hookimpl
from edge.messages import Bundle, Detection
from edge.perception.classifier import ClusterClassifier
from edge.perception.lidar_pipeline import detect_obstacles, merge_to_body
from edge.strategy import StageClock, Strategy


class RangeGateOptions(BaseModel):
    """The ``fusion`` block's own keys (besides strategy, master, budget_ms, sync_tolerance_ms)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_range_m: float = Field(5.0, ge=0, description="nearer detections are dropped")
    max_range_m: float | None = Field(None, gt=0, description="farther detections are dropped")
    classify: bool = Field(False, description="classify clusters with the shipped Random Forest")

    @model_validator(mode="after")
    def _band(self) -> RangeGateOptions:
        if self.max_range_m is not None and self.max_range_m <= self.min_range_m:
            raise ValueError("max_range_m must be larger than min_range_m")
        return self


class RangeGateStrategy(Strategy):
    """LiDAR-only detection, range-gated; quality "coarse" doubles the voxel size."""

    quality_levels = ("full", "coarse")

    def __init__(self, spec: StrategySpec) -> None:
        super().__init__(spec)
        if not isinstance(spec.options, RangeGateOptions):
            raise TypeError(f"expected RangeGateOptions, got {type(spec.options)}")
        self.options: RangeGateOptions = spec.options
        self.classifier = ClusterClassifier() if self.options.classify else None

    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Detection]:
        with clock.stage("to_body"):
            xyz, intensity = merge_to_body(bundle.clouds.values(), self.spec.mounts)
        found = detect_obstacles(xyz, intensity, bundle.t_ns, "+".join(sorted(bundle.clouds)),
                                 self.spec.perception.lidar, self.spec.vessel, bundle.nav,
                                 clock, voxel_scale=1.0 if quality == 0 else 2.0,
                                 classifier=self.classifier)
        with clock.stage("range_gate"):
            return self.gate(found)

    def gate(self, detections: list[Detection]) -> list[Detection]:
        """The detections whose nearest point lies within the configured band."""
        if not detections:
            return []
        nearest = np.array([d.nearest[:2] for d in detections], np.float64)
        r = np.hypot(nearest[:, 0], nearest[:, 1])
        keep = r >= self.options.min_range_m
        if self.options.max_range_m is not None:
            keep &= r <= self.options.max_range_m
        return [d for d, k in zip(detections, keep.tolist(), strict=True) if k]


@hookimpl
def edge_register_strategies(catalog: Any) -> None:
    catalog.add("range_gate", RangeGateStrategy, options=RangeGateOptions,
                summary="LiDAR-only detections between min_range_m and max_range_m")
