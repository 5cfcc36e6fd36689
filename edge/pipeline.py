"""One tick of numeric work: fusion strategy -> geolocation -> tracker -> a target report.

Detections are placed with the nav state at the bundle's time, dead-reckoned or not; the
sinks decide what an invalid absolute position may still be used for.
"""

from __future__ import annotations

import numpy as np

from edge.ais_match import AisMatcher
from edge.config import Config
from edge.geo import body_to_geodetic
from edge.messages import Bundle, Detection, NavState, TargetReport
from edge.occupancy import sector_ranges
from edge.strategy import StageClock, Strategy
from edge.tracking import GeoDetection, KalmanTracker


class Pipeline:
    """Runs in the scheduler's worker thread; holds the tracker's state between ticks."""

    def __init__(self, config: Config, strategy: Strategy) -> None:
        self.strategy = strategy
        self.tracker = KalmanTracker(config.raw.tracker)
        self.ais = AisMatcher(config.raw.ais)  # AIS identity on the tracks (edge.ais_match)
        self.quality_levels = strategy.quality_levels
        self.ungeolocated = 0  # ticks whose detections could not be placed (no nav state)
        # the LiDAR's nearest obstacle per sector, for sinks that read it (the daemon says)
        self.sectors = True

    def run_tick(self, bundle: Bundle, quality: int, clock: StageClock) -> TargetReport:
        """``quality`` is the budget's cap; the strategy runs the best level at or below it
        that the bundle's sensors allow, and the report says which."""
        level = self.strategy.select_level(bundle, quality)
        name = self.strategy.levels[level].name
        detections = self.strategy.process(bundle, level, clock)
        cloud = self.strategy.obstacle_cloud() if self.sectors else None
        sectors = None if cloud is None else sector_ranges(cloud, bundle.t_ns)
        nav = bundle.nav
        # Dead reckoning keeps the targets: their range and bearing (TTM) stay right even
        # when the absolute position has drifted past what TLL may carry (``valid``).
        if nav is None or not (nav.valid or nav.mode == "dead_reckoning"):
            if detections:
                self.ungeolocated += 1
            # no track without a nav state, but AIS vessels carry their own positions: all
            # of them go out as AIS-only (the tracks' AIS pairs are kept for its return)
            ais_only = self.ais.heard(bundle.t_ns, bundle.extras.get("ais", {})) or []
            return TargetReport(bundle.t_ns, nav, (), level=name, sectors=sectors,
                                ais=tuple(ais_only))
        with clock.stage("geolocate"):
            geo = geolocate(detections, nav)
        with clock.stage("track"):
            targets = self.tracker.update(bundle.t_ns, nav, geo)
        targets, ais_only = self.ais.associate(bundle.t_ns, nav, targets,
                                               bundle.extras.get("ais", {}))
        return TargetReport(bundle.t_ns, nav, tuple(targets), level=name, sectors=sectors,
                            ais=tuple(ais_only))


def geolocate(detections: list[Detection], nav: NavState) -> list[GeoDetection]:
    """Body-frame detections placed in WGS84 with the nav state at their time."""
    if not detections:
        return []
    pts = np.array([d.position for d in detections])
    lat, lon, _ = body_to_geodetic(pts, nav)
    return [GeoDetection(float(a), float(o), d.n_points, d.class_name,
                         float(max(d.extent[0], d.extent[1])), d.class_prob,
                         source=d.source, sigma_m=d.sigma_m,
                         width_m=float(min(d.extent[0], d.extent[1])),
                         orientation_rad=_true_axis(d, nav.heading_rad))
            for a, o, d in zip(lat, lon, detections, strict=True)]


def _true_axis(det: Detection, heading_rad: float) -> float:
    """A LiDAR box's long axis, true (from north); nan for a camera box (no hull seen)."""
    if det.source == "camera" or det.extent[0] <= 0.0:
        return float("nan")
    axis = det.orientation_rad if det.extent[0] >= det.extent[1] else \
        det.orientation_rad + np.pi / 2
    return float((heading_rad + axis) % np.pi)
