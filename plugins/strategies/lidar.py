"""The "lidar" strategy: LiDAR-only detection (the fallback every fusion strategy degrades to)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from edge.config import StrategySpec
from edge.hookspecs import hookimpl
from edge.messages import F32, Bundle, Detection
from edge.perception.classifier import ClusterClassifier
from edge.perception.lidar_pipeline import (
    detections_from,
    merge_to_body,
    obstacle_mask,
    segment,
)
from edge.perception.motion import merge_to_body_at
from edge.strategy import StageClock, Strategy

_LOG = logging.getLogger(__name__)


class LidarStrategyOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    coarse_voxel_scale: float = Field(2.0, ge=1.0, description="voxel growth at quality 'coarse'")
    classify: bool = Field(True, description="classify clusters with the Random Forest")
    model: Path | None = Field(None, description="ONNX classifier; default: the shipped one "
                               "(17 features; edge/perception/models/lidar_rf19.onnx has all "
                               "19 of paper 001)")
    motion_compensation: bool = Field(
        True, description="move every point to the bundle time with the own ship's poses "
                          "(when the bundle has them)")


class LidarStrategy(Strategy):
    """Clusters the merged LiDAR cloud; quality 1 doubles the voxel size to save time."""

    quality_levels = ("full", "coarse")

    def __init__(self, spec: StrategySpec) -> None:
        super().__init__(spec)
        self.options: LidarStrategyOptions = spec.options  # type: ignore[assignment]
        self.classifier: ClusterClassifier | None = None
        self.deskew_failures = 0  # bundles whose poses could not be used
        self._obstacles: F32 | None = None  # the latest process() call's obstacle points
        if self.options.classify:  # a broken model file stops start-up (ModelError)
            self.classifier = (ClusterClassifier(self.options.model) if self.options.model
                               else ClusterClassifier())

    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Detection]:
        self._obstacles = None
        xyz, intensity = self._to_body(bundle, clock)
        scale = 1.0 if quality == 0 else self.options.coarse_voxel_scale
        sensor = "+".join(sorted(bundle.clouds))
        cfg, vessel = self.spec.perception.lidar, self.spec.vessel
        with clock.stage("filter"):  # the mask once: for the clusters and the sectors
            keep = obstacle_mask(xyz, intensity, cfg, vessel, bundle.nav)
            self._obstacles = xyz[keep] if bundle.clouds else None
        clusters = segment(xyz, intensity, cfg, vessel, bundle.nav, clock, scale, keep=keep)
        with clock.stage("measure"):
            return detections_from(clusters, bundle.t_ns, sensor, self.classifier,
                                   cfg.cluster.max_extent_m)

    def obstacle_cloud(self) -> F32 | None:
        return self._obstacles

    def _to_body(self, bundle: Bundle, clock: StageClock) -> tuple[F32, F32]:
        """The bundle's clouds in the body frame: at the bundle time ("deskew") when it has
        poses, else through the mounts alone ("to_body"), as when the poses cannot be had."""
        clouds = bundle.clouds.values()
        if bundle.poses is not None and self.options.motion_compensation:
            try:
                with clock.stage("deskew"):
                    return merge_to_body_at(clouds, self.spec.mounts, bundle.t_ns,
                                            bundle.poses)
            except ValueError as exc:  # no usable pose (no fix yet, a bad answer)
                self.deskew_failures += 1
                if self.deskew_failures == 1 or self.deskew_failures % 1000 == 0:
                    _LOG.warning("motion compensation skipped (%d times so far): %s",
                                 self.deskew_failures, exc)
        with clock.stage("to_body"):
            return merge_to_body(clouds, self.spec.mounts)


@hookimpl
def edge_register_strategies(catalog: Any) -> None:
    catalog.add("lidar", LidarStrategy, options=LidarStrategyOptions,
                summary="LiDAR-only: filters, voxels, clusters, Random Forest classes")
