"""The LiDAR pipeline: body frame -> filters -> voxels -> (SOR) -> clusters -> detections.

Split in two so strategies can reuse the segmentation: :func:`segment` gives the clusters
(points, intensities, voxel weights), :func:`detections_from` measures and, given a
classifier, labels them. :func:`detect_obstacles` is the two in a row.

With the ``range_image`` clustering method and the frame's range image (one spinning
LiDAR, built from its sensor-frame points before they are moved to the body frame, same
point order), the clustering runs on the image instead: filters -> image clusters, no voxel
grid and no SOR (the image is the sampling), every cluster's raw points with weights of
one. Without an image (merged multi-sensor clouds) the method falls back to ``grid``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from edge.config import LidarPerceptionConfig, Mount, VesselConfig
from edge.geo import transform_points
from edge.messages import Detection, NavState, PointCloud
from edge.perception.cluster import Cluster
from edge.perception.clustering import cluster, pca_kmeans_clusters, range_image_labels
from edge.perception.filters import (
    box_mask,
    fit_sea_surface,
    range_mask,
    spray_mask,
    water_mask,
)
from edge.perception.obstacles import ClusterShape, measure_cluster
from edge.perception.range_image import RangeImage
from edge.perception.sor import sor_mask
from edge.perception.voxel import voxel_downsample
from edge.strategy import StageClock


class Classifier(Protocol):
    """What :func:`detections_from` needs of a classifier: one class and probability per
    cluster, in order."""

    def predict(self, clusters: Sequence[Cluster]) -> tuple[list[str], list[float]]: ...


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


def has_attitude(nav: NavState | None) -> bool:
    """Whether the nav state's roll and pitch were measured (not assumed level)."""
    return nav is not None and bool(getattr(nav, "attitude_sensor", ""))


@dataclass(frozen=True)
class WaterBand:
    """What the water filter of one frame takes as the sea (see :func:`sea_level`)."""

    roll_rad: float
    pitch_rad: float
    level_z: float  # the sea's mean level, levelled body frame (FRD)
    band_m: float  # weak returns this near it are water...
    crest_m: float  # ...and up to this far above it, where the crests reach
    below_m: float  # anything this far below it is under the sea


def sea_level(xyz: np.ndarray, intensity: np.ndarray, cfg: LidarPerceptionConfig,
              vessel: VesselConfig, nav: NavState | None) -> WaterBand:
    """The water filter's sea for this frame.

    The attitude comes from the nav state when a source measured it, else from the sea itself
    (the weak returns' plane); the level, the spread and the crests from the weak returns
    (heave moves the sea against the body, waves spread it), the band never narrower than the
    configured one.
    """
    known = has_attitude(nav)
    roll = nav.roll_rad if known and nav is not None else 0.0
    pitch = nav.pitch_rad if known and nav is not None else 0.0
    flat = WaterBand(roll, pitch, vessel.waterline_z, cfg.water_band_m, 0.0, cfg.below_water_m)
    if not cfg.water_fit:
        return flat
    sea = fit_sea_surface(xyz, intensity, vessel.waterline_z, cfg.water_intensity_max,
                          roll if known else None, pitch if known else None,
                          min_range_m=cfg.min_range_m, max_range_m=cfg.water_fit_range_m)
    if sea is None:
        return flat
    band = max(cfg.water_band_m, cfg.water_band_sigmas * sea.sigma_m)
    return WaterBand(sea.roll_rad, sea.pitch_rad, sea.level_z, band,
                     sea.crest_m + CREST_MARGIN_M, max(cfg.below_water_m, band, sea.trough_m))


CREST_MARGIN_M = 0.2  # above the highest water returns measured: crests between the beams


def obstacle_mask(xyz: np.ndarray, intensity: np.ndarray, cfg: LidarPerceptionConfig,
                  vessel: VesselConfig, nav: NavState | None) -> np.ndarray:
    """The points of one body-frame cloud an obstacle can be made of: in range, off the own
    hull, not the sea (:func:`sea_level`), not spray."""
    keep = range_mask(xyz, cfg.min_range_m, cfg.max_range_m)
    if vessel.hull_box is not None:
        keep &= ~box_mask(xyz, vessel.hull_box.min, vessel.hull_box.max)
    sea = sea_level(xyz, intensity, cfg, vessel, nav)
    keep &= ~water_mask(xyz, intensity, sea.level_z, sea.band_m, cfg.water_intensity_max,
                        sea.below_m, sea.roll_rad, sea.pitch_rad, sea.crest_m)
    keep &= ~spray_mask(xyz, intensity, cfg.spray_radius_m, cfg.water_intensity_max)
    return np.asarray(keep, dtype=bool)


def segment(
    xyz: np.ndarray, intensity: np.ndarray, cfg: LidarPerceptionConfig, vessel: VesselConfig,
    nav: NavState | None, clock: StageClock, voxel_scale: float = 1.0,
    keep: np.ndarray | None = None, image: RangeImage | None = None,
) -> list[Cluster]:
    """The obstacle clusters of one body-frame cloud, in label order; ``keep`` is its
    :func:`obstacle_mask` when the caller has it already, ``image`` the cloud's range image
    (used by the ``range_image`` method; ``voxel_scale`` does not apply there)."""
    with clock.stage("filter"):
        if keep is None:
            keep = obstacle_mask(xyz, intensity, cfg, vessel, nav)
    if on_image(cfg, xyz, image) and image is not None:
        with clock.stage("cluster"):
            labels = range_image_labels(image, cfg.cluster, keep)
            return _groups(xyz, intensity, np.ones(len(xyz), np.int64), labels)
    with clock.stage("filter"):
        xyz, intensity = xyz[keep], intensity[keep]
    with clock.stage("voxel"):
        vox = voxel_downsample(xyz, intensity, cfg.voxel_m * voxel_scale)
    pts, inten, count = vox.xyz, vox.intensity, vox.count
    if cfg.sor:
        with clock.stage("sor"):
            ok = sor_mask(pts, cfg.sor_k, cfg.sor_std_ratio)
            pts, inten, count = pts[ok], inten[ok], count[ok]
    with clock.stage("cluster"):
        extremities: np.ndarray | None = None
        centroids: list[np.ndarray] | None = None
        if cfg.cluster.method == "pca_kmeans":
            frame = pca_kmeans_clusters(pts, cfg.cluster, count)
            labels, extremities, centroids = frame.labels, frame.extremities, frame.centroids
        elif cfg.cluster.method == "range_image":  # no image: the unordered default
            labels = cluster(pts, cfg.cluster.model_copy(update={"method": "grid"}), count)
        else:
            labels = cluster(pts, cfg.cluster, count)
        return _groups(pts, inten, count, labels, extremities, centroids)


def on_image(cfg: LidarPerceptionConfig, xyz: np.ndarray, image: RangeImage | None) -> bool:
    """Whether :func:`segment` clusters this cloud on its range image: the method asks for
    it and the image is this cloud's (one point per point)."""
    return cfg.cluster.method == "range_image" and image is not None and len(image) == len(xyz)


def _groups(pts: np.ndarray, inten: np.ndarray, count: np.ndarray, labels: np.ndarray,
            extremities: np.ndarray | None = None,
            centroids: list[np.ndarray] | None = None) -> list[Cluster]:
    """One :class:`Cluster` per label 0..K-1, in label order (-1 left out)."""
    order = np.argsort(labels, kind="stable")
    order = order[labels[order] >= 0]  # -1: noise, clusters too small to keep
    groups = np.split(order, np.flatnonzero(np.diff(labels[order])) + 1) if order.size else []
    return [Cluster(pts[idx], inten[idx], count[idx],
                    None if extremities is None else extremities[i],
                    None if centroids is None else centroids[i])
            for i, idx in enumerate(groups)]


FIT_POINTS = 2048  # raw-point clusters: the box is fitted to this many (see measure)


def measure(c: Cluster, fit_points: int | None = None) -> ClusterShape:
    """:func:`measure_cluster` of one cluster; with ``fit_points``, a cluster of more points
    has its box (heading, horizontal extent) fitted to every k-th point only, its centroid,
    nearest point, height and count still from all of them.

    The box fit tries 90 headings per point, which on the raw points of a dense frame (a
    quay of 30,000 returns) costs more than the clustering. Points of one spinning LiDAR
    come in firing order, column by column, so every k-th point still samples every column
    the cluster spans, and the horizontal extent loses at most the spacing of k points.
    """
    n = len(c.xyz)
    if fit_points is None or n <= fit_points:
        return measure_cluster(c.xyz, c.weights)
    p = c.xyz.astype(np.float64)
    nearest = int(np.argmin(p[:, 0] ** 2 + p[:, 1] ** 2))
    z0, z1 = float(p[:, 2].min()), float(p[:, 2].max())
    sub = np.r_[np.arange(0, n, -(-n // fit_points)), nearest]
    shape = measure_cluster(c.xyz[sub], c.weights[sub])
    w = c.weights.astype(np.float64)
    centre = shape.centre.copy()
    centre[2] = (z0 + z1) / 2
    extent = shape.extent.copy()
    extent[2] = z1 - z0
    return replace(shape, centroid=(p * w[:, None]).sum(axis=0) / w.sum(), nearest=p[nearest],
                   centre=centre, extent=extent, n_points=int(w.sum()))


def detections_from(
    clusters: Sequence[Cluster], t_ns: int, sensor: str,
    classifier: Classifier | None = None, max_extent_m: float | None = None,
    fit_points: int | None = None,
) -> list[Detection]:
    """One detection per cluster: box centre, centroid, nearest point, extent, count.

    ``nearest`` is the cluster's point nearest the vessel; ``extremity`` its principal-axis
    end nearest the vessel when the clustering method gives one (``pca_kmeans``). Clusters
    longer than ``max_extent_m`` are dropped before the classifier sees them.
    ``fit_points``: see :func:`measure` (the ``range_image`` path's raw-point clusters).
    """
    shapes, kept = [], []
    for c in clusters:
        shape = measure(c, fit_points)
        if max_extent_m is not None and shape.extent[:2].max() > max_extent_m:
            continue
        shapes.append(shape)
        kept.append(c)
    names: list[str] = ["unknown"] * len(kept)
    probs: list[float] = [0.0] * len(kept)
    if classifier is not None and kept:
        names, probs = classifier.predict(kept)
    return [Detection(t_ns=t_ns, sensor=sensor, position=s.centre, centroid=s.centroid,
                      nearest=s.nearest, extent=s.extent, n_points=s.n_points,
                      class_name=str(name), class_prob=float(prob),
                      orientation_rad=s.heading_rad,
                      extremity=None if c.extremity is None else
                      np.asarray(c.extremity, np.float64))
            for s, c, name, prob in zip(shapes, kept, names, probs, strict=True)]


def detect_obstacles(
    xyz: np.ndarray, intensity: np.ndarray, t_ns: int, sensor: str,
    cfg: LidarPerceptionConfig, vessel: VesselConfig, nav: NavState | None,
    clock: StageClock, voxel_scale: float = 1.0,
    classifier: Classifier | None = None, image: RangeImage | None = None,
) -> list[Detection]:
    """One detection per obstacle cluster, in the body frame (``image``: see
    :func:`segment`)."""
    clusters = segment(xyz, intensity, cfg, vessel, nav, clock, voxel_scale, image=image)
    fit = FIT_POINTS if on_image(cfg, xyz, image) else None
    with clock.stage("measure"):
        return detections_from(clusters, t_ns, sensor, classifier, cfg.cluster.max_extent_m,
                               fit)
