"""The tracker the appliance shipped before the Kalman tracker (edge/tracking.py), kept
only as the baseline of ``edge bench tracking``: gated nearest-neighbour association, an
alpha-beta filter with hand rules on top (bounded residuals, partial-sighting scaling, a
growing-memory start, camera take-over). Not used by the daemon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from edge.config import TrackerConfig
from edge.geo import geodetic_to_ned, ned_to_geodetic, range_bearing
from edge.messages import NavState, Target
from edge.tracking import GeoDetection

_NS = 1e-9
_BIG = 1e9
PARTIAL_MIN_LENGTH_M = 8.0  # obstacles this long can be seen in part
PARTIAL_SHARE = 0.6  # a detection shorter than this share of its track saw only part
# Classes that never move: their tracks keep zero velocity. A quay seen in part slides its
# visible centre along the face as the own ship passes; a velocity learned from that carried
# its track off the quay at walking pace.
STATIC_CLASSES = frozenset({"quay"})
# A track a LiDAR-supported detection placed this recently is not moved by a camera-only one
LIDAR_HOLD_S = 0.5
# A camera-only detection's range is uncertain, its bearing is not: the box's centre on the
# silhouette's within a few pixels, and the heading's error (1 sigma)
CAMERA_BEARING_SIGMA_RAD = math.radians(0.5)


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
    length_m: float = 0.0
    votes: dict[str, float] = field(default_factory=dict)  # class -> summed probability
    first: list[tuple[int, float, float]] = field(default_factory=list)  # (t, lat, lon) seen
    frames: int = 1  # tracker updates since it was born, that one included
    source: str = "lidar"  # of the latest detection
    sigma_m: float = 0.0  # 1-sigma position error of the latest detection (0: LiDAR-grade)


class NearestTracker:
    """Gated nearest-neighbour association; lost tracks are reported once with status L."""

    def __init__(self, cfg: TrackerConfig, alpha: float = 0.5, beta: float = 0.03,
                 huber_m: float = 1.5, init_sightings: int = 10,
                 report_coast_s: float = 1.0) -> None:
        self.cfg = cfg
        self.report_coast_s = report_coast_s
        self.alpha, self.beta, self.huber_m = alpha, beta, huber_m
        self.init_sightings = init_sightings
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
        track_ne = np.zeros((len(self._tracks), 2))
        pred_ne = track_ne
        if self._tracks:
            ned = geodetic_to_ned(np.array([t.lat for t in self._tracks]),
                                  np.array([t.lon for t in self._tracks]),
                                  np.zeros(len(self._tracks)), lat0, lon0, alt0)
            dt = np.array([max((t_ns - t.t_ns) * _NS, 0.0) for t in self._tracks])
            vel = np.array([t.vel_ne for t in self._tracks])
            track_ne = np.asarray(ned)[:, :2]
            pred_ne = track_ne + vel * dt[:, None]

        for tr in self._tracks:
            tr.frames += 1
        matched_det: set[int] = set()
        if len(self._tracks) and len(detections):
            cost = np.linalg.norm(pred_ne[:, None, :] - det_ne[None, :, :], axis=2)
            # a camera-only detection's range is metres uncertain: its gate widens with it;
            # and it never moves a track a LiDAR-supported
            # detection placed moments ago (it is that obstacle's fragment, below)
            # a track a camera-only range placed is as uncertain: a precise detection of that
            # obstacle may lie its 3 sigma away
            slack = self._slack(detections, det_ne)
            track_slack = 3.0 * np.array([t.sigma_m for t in self._tracks])
            gate = np.maximum(np.maximum(self.cfg.gate_m, slack)[None, :], track_slack[:, None])
            cost = np.where(cost <= gate, cost, _BIG)
            cam = np.array([d.source == "camera" for d in detections])
            held = np.array([t.source != "camera" and (t_ns - t.t_ns) * _NS < LIDAR_HOLD_S
                             for t in self._tracks])
            cost[np.ix_(held, cam)] = _BIG
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] >= _BIG:
                    continue
                self._correct(self._tracks[r], t_ns, track_ne[r], pred_ne[r], det_ne[c],
                              detections[c], lat0, lon0)
                matched_det.add(int(c))

        # A detection near an existing track (or one started this frame) is a fragment of
        # that obstacle (a cabin seen apart from its hull, a grazing face), not a new target:
        # "near" is within fragment_m of the obstacle's hull, so half its length counts, and
        # a camera-only detection's range error too (3 sigma: its range comes from where the
        # box meets the sea, tens of metres uncertain far out) -- along its line of sight;
        # when both are uncertain, their errors add as independent ones (root sum square).
        # Across it a box is a whole silhouette at a sharp bearing: it is a fragment only
        # where the two objects' widths overlap (a buoy 10 m beside a boat at 90 m is a
        # second target, however uncertain both ranges are).
        occupied = [*pred_ne]
        reach = [self.cfg.fragment_m + t.length_m / 2 for t in self._tracks]
        sigma = [t.sigma_m for t in self._tracks]
        half = [t.length_m / 2 for t in self._tracks]
        for i, det in enumerate(detections):
            if i in matched_det:
                continue
            if occupied:
                occ = np.array(occupied)
                both = 3.0 * np.hypot(np.array(sigma), det.sigma_m)
                near = np.linalg.norm(occ - det_ne[i], axis=1) < np.array(reach) + both
                if det.source == "camera":
                    near &= self._across(occ, det_ne[i:i + 1])[:, 0] < (
                        np.array(half) + det.length_m / 2
                        + self._bearing_slack(det_ne[i:i + 1])[0])
                if np.any(near):
                    continue
            occupied.append(det_ne[i])
            reach.append(self.cfg.fragment_m + det.length_m / 2)
            sigma.append(det.sigma_m)
            half.append(det.length_m / 2)
            track = _Track(self._next_id, self._free_number(), det.lat_deg, det.lon_deg, t_ns,
                           np.zeros(2), 1, det.n_points, det.class_name, det.length_m,
                           first=[(t_ns, det.lat_deg, det.lon_deg)], source=det.source,
                           sigma_m=det.sigma_m)
            self._vote(track, det)
            self._tracks.append(track)
            self._next_id += 1

        out: list[Target] = []
        alive: list[_Track] = []
        m, n = self.cfg.confirm_hits, self.cfg.window
        for tr in self._tracks:
            age = (t_ns - tr.t_ns) * _NS
            confirmed = tr.hits >= m
            if not confirmed and tr.hits + max(n - tr.frames, 0) < m:
                continue  # M of N out of reach: clutter, never shown
            if age > self.cfg.max_age_s:
                if confirmed:
                    out.append(self._target(tr, own, status="L"))
                continue
            alive.append(tr)
            if confirmed and age <= self.report_coast_s:
                out.append(self._target(tr, own, status="T", t_ns=t_ns))
        self._tracks = alive
        return out

    @staticmethod
    def _slack(detections: list[GeoDetection], det_ne: np.ndarray) -> np.ndarray:
        """Per detection, how far its range error may put it (3 sigma; the strategies drop
        camera-only detections whose sigma is over 30 % of their range): 0 for LiDAR-grade
        detections."""
        return 3.0 * np.array([d.sigma_m for d in detections], dtype=np.float64)

    @staticmethod
    def _across(points_ne: np.ndarray, det_ne: np.ndarray) -> np.ndarray:
        """(points, dets): how far each point lies across each detection's line of sight
        (from the own ship, the origin of these north/east coordinates)."""
        r = np.linalg.norm(det_ne, axis=1)
        normal = np.stack([-det_ne[:, 1], det_ne[:, 0]], axis=1) / np.maximum(r, 1e-9)[:, None]
        diff = points_ne[:, None, :] - det_ne[None, :, :]
        return np.abs(np.einsum("pdk,dk->pd", diff, normal))

    @staticmethod
    def _bearing_slack(det_ne: np.ndarray) -> np.ndarray:
        """3 sigma of a camera-only detection's position across its line of sight."""
        return 3.0 * np.linalg.norm(det_ne, axis=1) * math.sin(CAMERA_BEARING_SIGMA_RAD)

    def _correct(self, tr: _Track, t_ns: int, prev: np.ndarray, pred: np.ndarray,
                 ne: np.ndarray, det: GeoDetection, lat0: float, lon0: float) -> None:
        """Alpha-beta filter: cluster centres jitter by a metre between frames (a sail seen,
        then a hull), so position and velocity are smoothed rather than differentiated.

        ``prev`` and ``pred`` are the track's last and predicted positions, ``ne`` the
        detection, all north/east from own ship.
        """
        dt = (t_ns - tr.t_ns) * _NS
        resid = ne - pred
        norm = float(np.hypot(*resid))
        if tr.sigma_m > 3.0 * max(det.sigma_m, self.huber_m) and norm <= 3.0 * tr.sigma_m:
            # a track only a camera's range placed, seen by a detection far more precise
            # (the LiDAR has reached it): that detection is where it is; its velocity, drawn
            # from uncertain ranges, is not fed the jump
            self._take_over(tr, t_ns, ne, det, lat0, lon0)
            return
        huber = max(self.huber_m, det.sigma_m)
        if norm > huber:  # bounded influence: one split cluster cannot yank a track
            resid = resid * (huber / norm)
        # A detection much shorter than the obstacle it belongs to saw part of it (a
        # superstructure above a hull the beams miss, a bow beside an occluder): its centre is
        # not the obstacle's, so it moves the track in proportion to how much of it it saw.
        if tr.length_m > PARTIAL_MIN_LENGTH_M and det.length_m < PARTIAL_SHARE * tr.length_m:
            resid = resid * (max(det.length_m, 0.0) / tr.length_m)
        est = pred + self.alpha * resid
        if len(tr.first) < self.init_sightings:
            tr.first.append((t_ns, det.lat_deg, det.lon_deg))
        if dt > 0:
            if tr.hits == 1:  # the second sighting gives the first velocity
                tr.vel_ne = (ne - prev) / dt * 0.5
            elif len(tr.first) > 2 and tr.hits < self.init_sightings:
                tr.vel_ne = self._initial_velocity(tr, lat0, lon0)
            else:
                tr.vel_ne = tr.vel_ne + self.beta * resid / dt
        la, lo, _ = ned_to_geodetic(np.array([[est[0], est[1], 0.0]]), lat0, lon0, 0.0)
        tr.lat, tr.lon, tr.t_ns = float(la[0]), float(lo[0]), t_ns
        self._took(tr, det)

    def _take_over(self, tr: _Track, t_ns: int, ne: np.ndarray, det: GeoDetection,
                   lat0: float, lon0: float) -> None:
        la, lo, _ = ned_to_geodetic(np.array([[ne[0], ne[1], 0.0]]), lat0, lon0, 0.0)
        tr.lat, tr.lon, tr.t_ns = float(la[0]), float(lo[0]), t_ns
        tr.first = [(t_ns, det.lat_deg, det.lon_deg)]  # its motion learnt afresh from here
        self._took(tr, det)

    def _took(self, tr: _Track, det: GeoDetection) -> None:
        """What every matched detection gives its track besides the position."""
        tr.hits += 1
        tr.n_points = det.n_points
        tr.source = det.source
        tr.sigma_m = det.sigma_m
        self._vote(tr, det)
        if tr.class_name in STATIC_CLASSES:
            tr.vel_ne = np.zeros(2)
        tr.length_m = max(det.length_m, 0.9 * tr.length_m)  # fragments must not shrink it

    @staticmethod
    def _initial_velocity(tr: _Track, lat0: float, lon0: float) -> np.ndarray:
        """Least-squares velocity over a young track's sightings (growing memory): a small
        beta would take seconds to learn a ship's speed, and the track lags it meanwhile."""
        t = np.array([f[0] for f in tr.first], np.float64) * _NS
        ned = np.asarray(geodetic_to_ned(np.array([f[1] for f in tr.first]),
                                         np.array([f[2] for f in tr.first]),
                                         np.zeros(len(tr.first)), lat0, lon0, 0.0))[:, :2]
        tc = t - t.mean()
        return np.asarray((tc @ (ned - ned.mean(axis=0))) / (tc @ tc))

    @staticmethod
    def _vote(tr: _Track, det: GeoDetection) -> None:
        """The track's class is the one with the most probability over its sightings, so a
        frame that sees only a sail or only a hull does not flip it."""
        if det.class_name != "unknown":
            tr.votes[det.class_name] = tr.votes.get(det.class_name, 0.0) + max(det.class_prob,
                                                                                1e-3)
            tr.class_name = max(tr.votes, key=tr.votes.__getitem__)

    def _target(self, tr: _Track, own: NavState, status: str, t_ns: int | None = None
                ) -> Target:
        """The track as a target; one not seen this frame is dead-reckoned to ``t_ns``."""
        lat, lon, t = tr.lat, tr.lon, tr.t_ns
        if t_ns is not None and t_ns > tr.t_ns:
            dt = (t_ns - tr.t_ns) * _NS
            ned = np.array([[tr.vel_ne[0] * dt, tr.vel_ne[1] * dt, 0.0]])
            la, lo, _ = ned_to_geodetic(ned, tr.lat, tr.lon, 0.0)
            lat, lon, t = float(la[0]), float(lo[0]), t_ns
        rng, brg = range_bearing(own.lat_deg, own.lon_deg, lat, lon)
        vn, ve = float(tr.vel_ne[0]), float(tr.vel_ne[1])
        return Target(
            track_id=tr.track_id, number=tr.number, t_ns=t, lat_deg=lat,
            lon_deg=lon, range_m=float(rng), bearing_rad=float(brg),
            course_rad=math.atan2(ve, vn) % (2 * math.pi), speed_mps=math.hypot(vn, ve),
            class_name=tr.class_name, status=status, n_points=tr.n_points,
            source=tr.source)  # type: ignore[arg-type]



