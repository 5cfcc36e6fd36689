"""The "lidar" strategy: LiDAR-only detection (the fallback every fusion strategy degrades to)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from edge.config import StrategySpec
from edge.hookspecs import hookimpl
from edge.messages import F32, Bundle, Detection, Frame
from edge.perception.classifier import ClusterClassifier
from edge.perception.lidar_pipeline import (
    FIT_POINTS,
    detections_from,
    merge_to_body,
    obstacle_mask,
    on_image,
    segment,
)
from edge.perception.motion import merge_to_body_at
from edge.perception.range_image import RangeImage, RangeImager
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
    """Clusters the merged LiDAR cloud; quality 1 doubles the voxel size to save time.

    With the ``range_image`` clustering method and a bundle of one LiDAR cloud, the cloud's
    range image is built from its sensor-frame points before they move to the body frame
    (same point order, so the image's labels are the body-frame points'), and the clusters
    come from it (quality does not change them: there is no voxel grid to coarsen). A
    bundle of several clouds takes the unordered path."""

    quality_levels = ("full", "coarse")

    def __init__(self, spec: StrategySpec) -> None:
        super().__init__(spec)
        self.options: LidarStrategyOptions = spec.options  # type: ignore[assignment]
        self.classifier: ClusterClassifier | None = None
        self.deskew_failures = 0  # bundles whose poses could not be used
        self._obstacles: F32 | None = None  # the latest process() call's obstacle points
        self._imagers: dict[str, RangeImager] = {}  # per sensor: column count, buffers
        if self.options.classify:  # a broken model file stops start-up (ModelError)
            self.classifier = (ClusterClassifier(self.options.model) if self.options.model
                               else ClusterClassifier())

    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Detection]:
        self._obstacles = None
        image = self._range_image(bundle, clock)
        xyz, intensity = self._to_body(bundle, clock)
        scale = 1.0 if quality == 0 else self.options.coarse_voxel_scale
        sensor = "+".join(sorted(bundle.clouds))
        cfg, vessel = self.spec.perception.lidar, self.spec.vessel
        with clock.stage("filter"):  # the mask once: for the clusters and the sectors
            keep = obstacle_mask(xyz, intensity, cfg, vessel, bundle.nav)
            self._obstacles = xyz[keep] if bundle.clouds else None
        clusters = segment(xyz, intensity, cfg, vessel, bundle.nav, clock, scale, keep=keep,
                           image=image)
        fit = FIT_POINTS if on_image(cfg, xyz, image) else None
        with clock.stage("measure"):
            return detections_from(clusters, bundle.t_ns, sensor, self.classifier,
                                   cfg.cluster.max_extent_m, fit)

    def _range_image(self, bundle: Bundle, clock: StageClock) -> RangeImage | None:
        """The range image of the bundle's one sensor-frame LiDAR cloud, when the clustering
        method works on one; None for merged multi-sensor bundles (the unordered path)."""
        cluster_cfg = self.spec.perception.lidar.cluster
        if cluster_cfg.method != "range_image" or len(bundle.clouds) != 1:
            return None
        cloud = next(iter(bundle.clouds.values()))
        if cloud.frame != Frame.SENSOR or len(cloud) == 0:
            return None
        imager = self._imagers.get(cloud.sensor)
        if imager is None:
            imager = self._imagers[cloud.sensor] = RangeImager(cluster_cfg.range_image_columns)
        with clock.stage("range_image"):
            return imager.build(cloud.xyz, cloud.channel, cloud.return_id)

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
