"""Target bookkeeping: stable ids from frame to frame.

This first tracker associates detections to tracks by nearest neighbour (an optimal
assignment, gated), smooths course and speed, and keeps NMEA target numbers (00..99)
stable for the life of a track. The multi-target tracker (Kalman filtering, CPA/TCPA)
replaces it behind the same ``update`` call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from edge.config import TrackerConfig
from edge.geo import geodetic_to_ned, range_bearing
from edge.messages import NavState, Target

_NS = 1e-9
_BIG = 1e9


@dataclass
class GeoDetection:
    """A detection placed in WGS84."""

    lat_deg: float
    lon_deg: float
    n_points: int
    class_name: str = "unknown"


@dataclass
class _Track:
    track_id: int
    number: int
    lat: float
    lon: float
    t_ns: int
    vel_ne: np.ndarray
    hits: int
    n_points: int
    class_name: str


class NearestTracker:
    """Gated nearest-neighbour association; lost tracks are reported once with status L."""

    def __init__(self, cfg: TrackerConfig, velocity_alpha: float = 0.3) -> None:
        self.cfg = cfg
        self.alpha = velocity_alpha
        self._tracks: list[_Track] = []
        self._next_id = 1

    def _free_number(self) -> int:
        used = {t.number for t in self._tracks}
        start = self._next_id % 100
        for k in range(100):
            n = (start + k) % 100
            if n not in used:
                return n
        return 0  # more than 100 live tracks: numbers repeat, names stay unique

    def update(self, t_ns: int, own: NavState, detections: list[GeoDetection]) -> list[Target]:
        """Associate this frame's detections; return confirmed and just-lost targets."""
        lat0, lon0, alt0 = own.lat_deg, own.lon_deg, 0.0
        det_ne = np.zeros((len(detections), 2))
        if detections:
            ned = geodetic_to_ned(np.array([d.lat_deg for d in detections]),
                                  np.array([d.lon_deg for d in detections]),
                                  np.zeros(len(detections)), lat0, lon0, alt0)
            det_ne = np.asarray(ned)[:, :2]
        pred_ne = np.zeros((len(self._tracks), 2))
        if self._tracks:
            ned = geodetic_to_ned(np.array([t.lat for t in self._tracks]),
                                  np.array([t.lon for t in self._tracks]),
                                  np.zeros(len(self._tracks)), lat0, lon0, alt0)
            dt = np.array([(t_ns - t.t_ns) * _NS for t in self._tracks])
            vel = np.array([t.vel_ne for t in self._tracks])
            pred_ne = np.asarray(ned)[:, :2] + vel * dt[:, None]

        matched_det: set[int] = set()
        if len(self._tracks) and len(detections):
            cost = np.linalg.norm(pred_ne[:, None, :] - det_ne[None, :, :], axis=2)
            cost = np.where(cost <= self.cfg.gate_m, cost, _BIG)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] >= _BIG:
                    continue
                self._correct(self._tracks[r], t_ns, det_ne[c], detections[c], lat0, lon0)
                matched_det.add(int(c))

        for i, det in enumerate(detections):
            if i not in matched_det:
                self._tracks.append(_Track(self._next_id, self._free_number(), det.lat_deg,
                                           det.lon_deg, t_ns, np.zeros(2), 1, det.n_points,
                                           det.class_name))
                self._next_id += 1

        out: list[Target] = []
        alive: list[_Track] = []
        for tr in self._tracks:
            age = (t_ns - tr.t_ns) * _NS
            if age > self.cfg.max_age_s:
                if tr.hits >= self.cfg.confirm_hits:
                    out.append(self._target(tr, own, status="L"))
                continue
            alive.append(tr)
            if tr.hits >= self.cfg.confirm_hits:
                out.append(self._target(tr, own, status="T"))
        self._tracks = alive
        return out

    def _correct(self, tr: _Track, t_ns: int, ne: np.ndarray, det: GeoDetection,
                 lat0: float, lon0: float) -> None:
        dt = (t_ns - tr.t_ns) * _NS
        if dt > 0:
            prev = np.asarray(geodetic_to_ned(np.array([tr.lat]), np.array([tr.lon]),
                                              np.zeros(1), lat0, lon0, 0.0))[0, :2]
            tr.vel_ne = (1 - self.alpha) * tr.vel_ne + self.alpha * (ne - prev) / dt
        tr.lat, tr.lon, tr.t_ns = det.lat_deg, det.lon_deg, t_ns
        tr.hits += 1
        tr.n_points = det.n_points
        tr.class_name = det.class_name

    def _target(self, tr: _Track, own: NavState, status: str) -> Target:
        rng, brg = range_bearing(own.lat_deg, own.lon_deg, tr.lat, tr.lon)
        vn, ve = float(tr.vel_ne[0]), float(tr.vel_ne[1])
        return Target(
            track_id=tr.track_id, number=tr.number, t_ns=tr.t_ns, lat_deg=tr.lat,
            lon_deg=tr.lon, range_m=float(rng), bearing_rad=float(brg),
            course_rad=math.atan2(ve, vn) % (2 * math.pi), speed_mps=math.hypot(vn, ve),
            class_name=tr.class_name, status=status, n_points=tr.n_points)



