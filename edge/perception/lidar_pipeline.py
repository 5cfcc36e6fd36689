"""The first LiDAR pipeline: body frame -> filters -> voxels -> clusters -> detections."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from edge.config import LidarPerceptionConfig, Mount, VesselConfig
from edge.geo import transform_points
from edge.messages import Detection, NavState, PointCloud
from edge.perception.filters import box_mask, range_mask, spray_mask, water_mask
from edge.perception.grid_clusters import grid_labels
from edge.perception.obstacles import measure_cluster
from edge.perception.voxel import voxel_downsample
from edge.strategy import StageClock


def merge_to_body(clouds: Iterable[PointCloud], mounts: dict[str, Mount]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """All clouds' points in the body frame, concatenated: (xyz float32, intensity float32)."""
    xyzs, intens = [], []
    for cloud in clouds:
        mount = mounts.get(cloud.sensor, Mount())
        xyzs.append(transform_points(cloud.xyz, mount.rotation(), mount.translation()))
        intens.append(cloud.intensity)
    if not xyzs:
        return np.empty((0, 3), np.float32), np.empty(0, np.float32)
    return np.concatenate(xyzs), np.concatenate(intens)


def detect_obstacles(
    xyz: np.ndarray, intensity: np.ndarray, t_ns: int, sensor: str,
    cfg: LidarPerceptionConfig, vessel: VesselConfig, nav: NavState | None,
    clock: StageClock, voxel_scale: float = 1.0,
) -> list[Detection]:
    """One detection per obstacle cluster, in the body frame."""
    with clock.stage("filter"):
        keep = range_mask(xyz, cfg.min_range_m, cfg.max_range_m)
        if vessel.hull_box is not None:
            keep &= ~box_mask(xyz, vessel.hull_box.min, vessel.hull_box.max)
        roll = nav.roll_rad if nav is not None else 0.0
        pitch = nav.pitch_rad if nav is not None else 0.0
        keep &= ~water_mask(xyz, intensity, vessel.waterline_z, cfg.water_band_m,
                            cfg.water_intensity_max, cfg.below_water_m, roll, pitch)
        keep &= ~spray_mask(xyz, intensity, cfg.spray_radius_m, cfg.water_intensity_max)
        xyz, intensity = xyz[keep], intensity[keep]
    with clock.stage("voxel"):
        vox = voxel_downsample(xyz, intensity, cfg.voxel_m * voxel_scale)
    with clock.stage("cluster"):
        labels = grid_labels(vox.xyz[:, :2], cfg.cluster.cell_m, vox.count,
                             cfg.cluster.min_points)
    with clock.stage("measure"):
        detections = []
        order = np.argsort(labels, kind="stable")
        order = order[labels[order] >= 0]  # -1: points in clusters too small to keep
        sl = labels[order]
        for idx in np.split(order, np.flatnonzero(np.diff(sl)) + 1) if order.size else []:
            shape = measure_cluster(vox.xyz[idx], vox.count[idx])
            if shape.extent[:2].max() > cfg.cluster.max_extent_m:
                continue
            detections.append(Detection(
                t_ns=t_ns, sensor=sensor, position=shape.centre, centroid=shape.centroid,
                nearest=shape.nearest, extent=shape.extent, n_points=shape.n_points))
    return detections
