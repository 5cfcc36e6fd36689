"""The "lidar" strategy: LiDAR-only detection (the fallback every fusion strategy degrades to)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from edge.config import StrategySpec
from edge.hookspecs import hookimpl
from edge.messages import Bundle, Detection
from edge.perception.classifier import ClusterClassifier
from edge.perception.lidar_pipeline import detect_obstacles, merge_to_body
from edge.strategy import StageClock, Strategy


class LidarStrategyOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    coarse_voxel_scale: float = Field(2.0, ge=1.0, description="voxel growth at quality 'coarse'")
    classify: bool = Field(True, description="classify clusters with the Random Forest")
    model: Path | None = Field(None, description="ONNX classifier; default: the shipped one")


class LidarStrategy(Strategy):
    """Clusters the merged LiDAR cloud; quality 1 doubles the voxel size to save time."""

    quality_levels = ("full", "coarse")

    def __init__(self, spec: StrategySpec) -> None:
        super().__init__(spec)
        self.options: LidarStrategyOptions = spec.options  # type: ignore[assignment]
        self.classifier: ClusterClassifier | None = None
        if self.options.classify:  # a broken model file stops start-up (ModelError)
            self.classifier = (ClusterClassifier(self.options.model) if self.options.model
                               else ClusterClassifier())

    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Detection]:
        with clock.stage("to_body"):
            xyz, intensity = merge_to_body(bundle.clouds.values(), self.spec.mounts)
        scale = 1.0 if quality == 0 else self.options.coarse_voxel_scale
        sensor = "+".join(sorted(bundle.clouds))
        return detect_obstacles(xyz, intensity, bundle.t_ns, sensor,
                                self.spec.perception.lidar, self.spec.vessel, bundle.nav,
                                clock, voxel_scale=scale, classifier=self.classifier)


@hookimpl
def edge_register_strategies(catalog: Any) -> None:
    catalog.add("lidar", LidarStrategy, options=LidarStrategyOptions,
                summary="LiDAR-only: filters, voxels, clusters, Random Forest classes")
