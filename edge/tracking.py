"""Multi-target tracker: a Kalman filter per track, vectorised over tracks.

The motion model (``motion_model``) is a constant-velocity filter, or (the default) an
interacting multiple model of it and two coordinated turns (:mod:`edge.imm`). ``x`` and
``P`` are always the models' mix, so everything below reads one estimate.

Each scan (one tracker update per tick) predicts every track to the scan's time, gates the
detections on the Mahalanobis distance of their innovation, assigns them optimally
(``scipy.optimize.linear_sum_assignment`` on the negative log-likelihood, after the pairs
only one way can take are set aside) and updates the matched tracks. The state is north,
east, v_north, v_east in a tangent plane anchored near the own ship (re-anchored as it
travels), so a track's velocity is over ground and the own ship's motion does not enter it.

What the measurements are:

- a LiDAR-grade detection's centre has ``lidar_sigma_m``, or ``size_sigma_share`` of its
  length, or its own ``sigma_m``, whichever is largest (which parts of a hull the beams hit
  changes with the view);
- a camera-only one is a bearing (0.5 deg) with a range from where its box meets the sea:
  its covariance is long along the line of sight. That range is biased, not noisy (the same
  error frame after frame), so it moves the track's velocity only across the line of sight;
- a sighting shorter than the hull of a track over ``PARTIAL_MIN_LENGTH_M`` (a
  superstructure above a hull the beams miss, a bow beside an occluder, a ship half out of
  view) saw part of it: its centre may lie anywhere along the unseen part, and frame after
  frame on the same side, so it is referred to whichever of its readings (its centre,
  either end) agrees with the track (:meth:`KalmanTracker._reference`); the track's length
  shrinks only slowly (``extent_shrink_s``) when seen shorter.

An innovation beyond ``huber_k`` sigmas moves its track as one at ``huber_k`` would (Huber's
bounded influence); a class that never moves (``quay``) keeps zero velocity. An unmatched
detection within a track's hull (plus ``fragment_m`` and both position errors) is a fragment
of it (a cabin seen apart from its hull), not a new target; a camera-only one only where
the two silhouettes' widths overlap across the line of sight.

Track life: M-of-N confirmation (``confirm_hits`` of the first ``confirm_frames`` scans,
else dropped unseen); then ARPA's continuity rule: reported while seen on ``hold_hits`` of
its last ``hold_scans`` scans, status Q (acquiring) until the velocity's 1 sigma is within
``settled_speed_sigma_mps``, then T; coasting unreported beyond that, and sent once as lost
(L) when unseen for ``max_age_s``.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import chain
from operator import attrgetter

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from edge import imm
from edge.config import TrackerConfig
from edge.messages import NavState, Target
from edge.tangent_plane import TangentPlane
from edge.target_motion import cpa_tcpa, velocity_ne

_NS = 1e-9
_BIG = 1e9
PARTIAL_MIN_LENGTH_M = 8.0  # obstacles this long can be seen in part
PARTIAL_SHARE = 0.6  # a detection shorter than this share of its track saw only part
STATIC_CLASSES = frozenset({"quay"})  # their tracks keep zero velocity
# a camera-only detection's bearing error (1 sigma): the box's centre on the silhouette's
# within a few pixels, and the heading's error
CAMERA_BEARING_SIGMA_RAD = math.radians(0.5)
REANCHOR_M = 2000.0  # the tangent plane follows the own ship in steps of this
MOVING_MPS = 1.0  # faster than this a hull points along its course
_SOURCES = ("lidar", "fused", "camera")
_SWEEP_MAX_SHARE = 16  # candidate pairs per point beyond which _pairs takes a k-d tree
_SHIFTS = np.array([0.0, 1.0, -1.0])  # a partial sighting's readings: centre, ends
_EYE2, _EYE4 = np.eye(2), np.eye(4)
# a symmetric 2x2's adjugate [[d, -b], [-b, a]]: where its entries are, and their signs
_ADJ_ROW, _ADJ_COL = np.array([[1, 0], [0, 0]]), np.array([[1, 1], [1, 0]])
_ADJ_SIGN = np.array([[1.0, -1.0], [-1.0, 1.0]])
_ONE = np.uint64(1)
_LOW_BITS = np.array([(1 << k) - 1 for k in range(64)], np.uint64)  # [k]: the lowest k set
_COV_ROW, _COV_COL = np.array([0, 0, 1, 2, 2, 3]), np.array([0, 1, 1, 2, 3, 3])  # pos, vel
_POS, _VEL, _ALL4 = np.arange(2), np.arange(2, 4), np.arange(4)  # state indices


@dataclass
class GeoDetection:
    """A detection placed in WGS84."""

    lat_deg: float
    lon_deg: float
    n_points: int
    class_name: str = "unknown"
    length_m: float = 0.0  # longest horizontal extent of its box
    class_prob: float = 0.0
    source: str = "lidar"  # "lidar", "fused" or "camera" (a camera box alone)
    sigma_m: float = 0.0  # 1-sigma horizontal position error (0: LiDAR-grade)
    width_m: float = 0.0  # the box's other horizontal extent
    orientation_rad: float = math.nan  # its long axis, true (nan: not known)


_NUMERIC = attrgetter("lat_deg", "lon_deg", "sigma_m", "length_m", "width_m", "orientation_rad",
                      "class_prob", "n_points")  # a GeoDetection's numbers, as _measurements reads
_N_NUMERIC = 8
_CLASS_NAME, _SOURCE = attrgetter("class_name"), attrgetter("source")
_SOURCE_INDEX = {s: i for i, s in enumerate(_SOURCES)}


def _inv2(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses and determinants of (..., 2, 2) symmetric matrices."""
    a, b, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 1]
    det = a * d - b * b
    return m[..., _ADJ_ROW, _ADJ_COL] * _ADJ_SIGN / det[..., None, None], det


def _cov_along(u: np.ndarray, along: np.ndarray, across: np.ndarray) -> np.ndarray:
    """(K, 2, 2) covariances with variances ``along`` unit vectors ``u`` (K, 2), ``across``."""
    uu = u[:, :, None] * u[:, None, :]
    return along[:, None, None] * uu + across[:, None, None] * (_EYE2 - uu)


class KalmanTracker:
    """Tracks in WGS84 from geolocated detections; see the module docstring."""

    def __init__(self, cfg: TrackerConfig) -> None:
        self.cfg = cfg
        self._anchor: tuple[float, float] | None = None
        self._plane: TangentPlane | None = None
        self._t_ns: int | None = None
        self._dt = 0.0  # of the latest scan
        self._model_dt: tuple[float, float, np.ndarray, np.ndarray] | None = None  # _model
        self._own_ne = np.zeros(2)  # the own ship in the plane at the latest scan
        self._next_id = 1
        self._classes: list[str] = []
        self._static_of = np.zeros(0, bool)  # see _static_classes
        self._imm = cfg.motion_model == "imm"
        self._imm_dt: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._arrays = self._ARRAYS + (("xm", "Pm", "mu") if self._imm else ())
        self._alloc(0)

    # -- storage -------------------------------------------------------------------------------

    def _alloc(self, n: int) -> None:
        self.x = np.zeros((n, 4))
        self.P = np.zeros((n, 4, 4))
        self.ids = np.zeros(n, np.int64)
        self.numbers = np.zeros(n, np.int64)
        self.hist = np.zeros(n, np.uint64)  # bit k: seen k scans ago
        self.frames = np.zeros(n, np.int64)
        self.hits = np.zeros(n, np.int64)
        self.confirmed = np.zeros(n, bool)
        self.seen_ns = np.zeros(n, np.int64)
        self.length = np.zeros(n)
        self.width = np.zeros(n)
        self.axis = np.zeros((n, 2))  # hull axis as (cos 2a, sin 2a), summed by weight
        self.static = np.zeros(n, bool)
        self.source = np.zeros(n, np.int8)
        self.n_points = np.zeros(n, np.int64)
        self.votes = np.zeros((n, len(self._classes)))
        if self._imm:  # per motion model (cv, turn to starboard, to port): x and P are their mix
            self.xm = np.zeros((n, imm.N_MODELS, 4))
            self.Pm = np.zeros((n, imm.N_MODELS, 4, 4))
            self.mu = np.zeros((n, imm.N_MODELS))

    _ARRAYS = ("x", "P", "ids", "numbers", "hist", "frames", "hits", "confirmed", "seen_ns",
               "length", "width", "axis", "static", "source", "n_points", "votes")

    def _keep(self, mask: np.ndarray) -> None:
        for name in self._arrays:
            setattr(self, name, getattr(self, name)[mask])

    def _append(self, k: int) -> slice:
        """Room for ``k`` new tracks at the end; returns their slice."""
        n = len(self.x)
        for name in self._arrays:
            a = getattr(self, name)
            setattr(self, name, np.concatenate([a, np.zeros((k, *a.shape[1:]), a.dtype)]))
        return slice(n, n + k)

    def _class_index(self, name: str) -> int:
        if name not in self._classes:
            self._classes.append(name)
            self.votes = np.concatenate([self.votes, np.zeros((len(self.votes), 1))], axis=1)
        return self._classes.index(name)

    def _static_classes(self) -> np.ndarray:
        """[c]: whether class c keeps zero velocity (kept until a class is added)."""
        if len(self._static_of) != len(self._classes):
            self._static_of = np.array([c in STATIC_CLASSES for c in self._classes], bool)
        return self._static_of

    def __len__(self) -> int:
        return len(self.x)

    # -- frames --------------------------------------------------------------------------------

    def _to_plane(self, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
        assert self._plane is not None
        return self._plane.to_plane(lat, lon)

    def _to_geodetic(self, ne: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        assert self._plane is not None
        return self._plane.to_geodetic(ne)

    def _anchor_at(self, own: NavState) -> np.ndarray:
        """The own ship in the plane, moving the plane's anchor to it when it has travelled
        ``REANCHOR_M`` (the tracks' positions carried over exactly)."""
        if self._plane is None:
            self._anchor = (own.lat_deg, own.lon_deg)
            self._plane = TangentPlane(own.lat_deg, own.lon_deg)
        own_ne = self._plane.point(own.lat_deg, own.lon_deg)
        if float(np.hypot(*own_ne)) > REANCHOR_M:
            lat, lon = self._to_geodetic(self.x[:, :2])
            self._anchor = (own.lat_deg, own.lon_deg)
            self._plane = TangentPlane(own.lat_deg, own.lon_deg)
            if len(self.x):
                moved = self._to_plane(lat, lon) - self.x[:, :2]
                self.x[:, :2] += moved
                if self._imm:
                    self.xm[:, :, :2] += moved[:, None, :]
            own_ne = np.zeros(2)
        return own_ne

    # -- one scan ------------------------------------------------------------------------------

    def update(self, t_ns: int, own: NavState, detections: list[GeoDetection]) -> list[Target]:
        """One scan: predict, associate, update, start and end tracks; returns the tracks
        on the outputs (Q/T) and those lost this scan (L, once)."""
        own_ne = self._own_ne = self._anchor_at(own)
        self._predict(t_ns)
        z, R, dets = self._measurements(detections, own_ne)
        used = np.zeros(len(z), bool)
        self.hist <<= _ONE
        if len(self.x) and len(z):
            rows, cols, S, Sinv, d2, y = self._associate(z, R, dets)
            if len(rows):
                self._correct(rows, cols, y, S, Sinv, d2, dets, t_ns)
                self.hist[_every(rows, len(self.x))] |= _ONE  # seen this scan
                used[cols] = True
        self.frames += 1
        self._spawn(np.flatnonzero(~used), z, R, dets, own_ne, t_ns)
        return self._manage(t_ns, own)

    def _predict(self, t_ns: int) -> None:
        dt = 0.0 if self._t_ns is None else max((t_ns - self._t_ns) * _NS, 0.0)
        self._dt = dt
        self._t_ns = t_ns if self._t_ns is None else max(self._t_ns, t_ns)
        if dt == 0.0 or not len(self.x):
            return
        if self._imm:
            self._imm_predict(dt)
        else:
            F, Q = self._model(dt)
            self.x = self.x @ F.T
            self.P = F @ self.P @ F.T + Q
        self._pin_static()

    def _model(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The transition and process noise over ``dt`` (the latest pair kept: scans come
        at one rate)."""
        q = self.cfg.accel_sigma_mps2 ** 2
        if self._model_dt is None or self._model_dt[:2] != (dt, q):
            self._model_dt = (dt, q, *imm.cv_model(dt, self.cfg.accel_sigma_mps2))
        return self._model_dt[2], self._model_dt[3]

    def _imm_model(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`edge.imm.models` over ``dt`` (the latest kept: scans come at one rate)."""
        cfg = self.cfg
        if self._imm_dt is None or self._imm_dt[0] != dt:
            self._imm_dt = (dt, *imm.models(dt, cfg.accel_sigma_mps2,
                                            math.radians(cfg.imm_turn_rate_deg_s),
                                            cfg.imm_turn_accel_sigma_mps2, cfg.imm_mode_time_s))
        return self._imm_dt[1], self._imm_dt[2], self._imm_dt[3]

    def _imm_predict(self, dt: float) -> None:
        """Every track's models mixed and predicted; x and P their mixture."""
        self.mu, self.xm, self.Pm = imm.predict(self.mu, self.xm, self.Pm, *self._imm_model(dt))
        self.x, self.P = imm.mix(self.mu, self.xm, self.Pm)

    def _pin_static(self) -> None:
        s = self.static
        if s.any():
            self.x[s, 2:] = 0.0
            self.P[np.ix_(s, _ALL4, _VEL)] = 0.0
            self.P[np.ix_(s, _VEL, _POS)] = 0.0
            if self._imm:
                self.xm[s, :, 2:] = 0.0
                self.Pm[s, :, :, 2:] = 0.0
                self.Pm[s, :, 2:, :2] = 0.0

    def _measurements(self, detections: list[GeoDetection], own_ne: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Detections in the plane, their covariances and their attributes as arrays."""
        n = len(detections)
        if n == 0:
            return np.zeros((0, 2)), np.zeros((0, 2, 2)), {}
        names = list(map(_CLASS_NAME, detections))
        cls_index = {c: i for i, c in enumerate(self._classes)}
        cls_index["unknown"] = -1
        if not cls_index.keys() >= set(names):  # classes new to the tracker first (rare)
            for c in dict.fromkeys(names):
                if c not in cls_index:
                    cls_index[c] = self._class_index(c)
        # attribute by attribute in C (map, attrgetter, fromiter): no tuple per detection
        a = np.fromiter(chain.from_iterable(map(_NUMERIC, detections)), np.float64,
                        n * _N_NUMERIC).reshape(n, _N_NUMERIC)
        cls = np.fromiter(map(cls_index.__getitem__, names), np.int64, n)
        sources = list(map(_SOURCE, detections))
        src_index = _SOURCE_INDEX  # an unknown source reads as the first
        if not src_index.keys() >= set(sources):
            src_index = {**{s: 0 for s in sources}, **_SOURCE_INDEX}
        source = np.fromiter(map(src_index.__getitem__, sources), np.int8, n)
        z = self._to_plane(a[:, 0], a[:, 1])
        sigma = a[:, 2]
        camera = source == _SOURCES.index("camera")
        los = z - own_ne
        rng = np.maximum(np.hypot(los[:, 0], los[:, 1]), 1e-6)
        los = los / rng[:, None]
        length = np.maximum(a[:, 3], 0.0)
        floor = np.maximum(self.cfg.lidar_sigma_m, self.cfg.size_sigma_share * length)
        along = np.maximum(sigma, floor) ** 2
        across = np.where(camera, np.maximum(rng * math.sin(CAMERA_BEARING_SIGMA_RAD), floor)
                          ** 2, along)
        R = _cov_along(los, along, across)
        dets = {
            "sigma": np.maximum(sigma, floor), "extra": sigma, "camera": camera, "los": los,
            "length": length, "width": np.maximum(a[:, 4], 0.0), "orient": a[:, 5],
            "prob": np.maximum(a[:, 6], 1e-3), "n_points": a[:, 7].astype(np.int64),
            "class": cls, "source": source,
        }
        return z, R, dets

    def _hull_axis(self) -> np.ndarray:
        """(T, 2) unit vectors along each track's hull (north/east), zero where unknown."""
        v = self.x[:, 2:]
        speed = np.hypot(v[:, 0], v[:, 1])
        fast = speed > MOVING_MPS
        out = v / np.where(fast, speed, 1.0)[:, None]
        out[~fast] = 0.0
        slow = ~fast & (np.hypot(self.axis[:, 0], self.axis[:, 1]) > 0)
        if slow.any():  # the trigonometry only where the axis is a hull's seen one
            ang = 0.5 * np.arctan2(self.axis[slow, 1], self.axis[slow, 0])
            out[slow] = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        return out

    def _reference(self, tr: np.ndarray, di: np.ndarray, z: np.ndarray, y: np.ndarray,
                   length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where sightings ``di`` put track ``tr``'s centre, and the extra covariance that
        leaves: a sighting shorter than the hull saw part of it, and along the hull's axis
        its centre is not the hull's. When the axis is known, one of its ends usually is a
        hull end (the other an occluder's edge, the field of view): the centre is taken
        half a hull from whichever reading (its centre, either end) lies nearest the
        prediction, which holds frame after frame as the visible part slides. Without an
        axis, the unseen part's offset is a uniform variance both ways.

        ``y``: the sightings' innovations; returns them referred so, and the variance (K,)
        the unseen part adds on both axes."""
        lt, ld = self.length[tr], length[di]
        short = np.maximum(lt - ld, 0.0) * (lt > PARTIAL_MIN_LENGTH_M)
        axis = self._hull_axis()[tr]
        known = np.hypot(axis[:, 0], axis[:, 1]) > 0
        along = y[:, 0] * axis[:, 0] + y[:, 1] * axis[:, 1]  # innovation along the hull
        half = short / 2.0
        shift = half[:, None] * _SHIFTS  # to the centre from the centre, either end
        best = np.argmin(np.abs(along[:, None] + shift), axis=1)
        chosen = half * _SHIFTS[best] * known
        var = np.where(known, 0.0, short ** 2 / 12.0)
        return (z[di] + axis * chosen[:, None]) - self.x[tr, :2], var

    def _associate(self, z: np.ndarray, R: np.ndarray, dets: dict[str, np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                              np.ndarray]:
        """Optimal gated assignment: (track rows, ascending, detection cols, their 2x2
        innovation covariances and its inverses, their squared Mahalanobis distances, their
        innovations)."""
        cfg = self.cfg
        pred = self.x[:, :2]
        track_sig = np.sqrt(np.maximum(self.P[:, 0, 0], self.P[:, 1, 1]))
        # candidates at each track's widest reach (no pair's own is wider), then each pair's
        ball = (cfg.gate_m + 3.0 * np.hypot(dets["sigma"].max(), track_sig)
                + np.maximum(self.length - dets["length"].min(), 0.0) / 2.0)
        tr, di, y = _pairs(pred, z, ball)
        reach = (cfg.gate_m + 3.0 * np.hypot(dets["sigma"][di], track_sig[tr])
                 + np.maximum(self.length[tr] - dets["length"][di], 0.0) / 2.0)
        ok = np.flatnonzero(np.hypot(y[:, 0], y[:, 1]) <= reach)
        tr, di = tr[ok], di[ok]
        if not len(tr):
            return tr, di, np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), np.zeros(0), np.zeros((0, 2))
        y, var = self._reference(tr, di, z, y[ok], dets["length"])
        S = self.P[tr, :2, :2] + R[di]
        S[:, 0, 0] += var
        S[:, 1, 1] += var
        Sinv, det = _inv2(S)
        d2 = np.einsum("ki,kij,kj->k", y, Sinv, y)
        gated = np.flatnonzero(d2 <= cfg.gate_chi2)  # S, Sinv, d2 and y are taken at the end
        tr, di = tr[gated], di[gated]
        if not len(tr):
            return tr, di, S[gated], Sinv[gated], d2[gated], y[gated]
        cost = d2[gated] + np.log(det[gated])
        # a track whose candidates no other track wants takes its cheapest one (ties: the
        # earlier detection): no solver
        cols_n = np.bincount(di, minlength=len(z))
        shared = np.bincount(tr, weights=cols_n[di] > 1, minlength=len(self.x)) > 0
        own = ~shared[tr]
        order = np.lexsort((di, cost, tr))
        first = order[own[order]]
        if len(first):
            first = first[np.concatenate([[True], tr[first][1:] != tr[first][:-1]])]
        pick = [first]
        rest = np.flatnonzero(~own)
        if len(rest):
            ur, rr = _compact(tr[rest], len(self.x))
            uc, cc = _compact(di[rest], len(z))
            m = np.full((ur, uc), _BIG)
            m[rr, cc] = cost[rest] - cost[rest].min() + 1.0  # positive, finite
            index = np.full((ur, uc), -1)
            index[rr, cc] = rest
            a, b = linear_sum_assignment(m)
            good = m[a, b] < _BIG
            pick.append(index[a[good], b[good]])
        sel = np.concatenate(pick)
        sel = sel[np.argsort(tr[sel])]  # by track: see _every
        g = gated[sel]
        return tr[sel], di[sel], S[g], Sinv[g], d2[g], y[g]

    def _correct(self, rows: np.ndarray, cols: np.ndarray, y: np.ndarray, S: np.ndarray,
                 Sinv: np.ndarray, d2: np.ndarray, dets: dict[str, np.ndarray], t_ns: int
                 ) -> None:
        """Kalman update of the matched tracks (Joseph form: the gain is not always the
        optimal one, see the camera rule in the module docstring); with the IMM, each of a
        track's models takes the same measurement (:func:`edge.imm.update`)."""
        cfg = self.cfg
        d = np.sqrt(d2)
        scale = np.where(d > cfg.huber_k, cfg.huber_k / np.maximum(d, 1e-12), 1.0)
        cam = dets["camera"][cols]
        proj = None
        if cam.any():  # a camera-only range says nothing of the motion along its sight line
            n = np.stack([-dets["los"][cols, 1], dets["los"][cols, 0]], axis=1)
            proj = n[:, :, None] * n[:, None, :]
        r = _every(rows, len(self.x))
        P = self.P[r]
        Rm = S - P[:, :2, :2]  # the measurement's covariance, partial sightings included
        if self._imm:
            across = None if proj is None else np.where(cam[:, None, None], proj, np.nan)
            mu, xm, Pm = imm.update(self.mu[rows], self.xm[rows], self.Pm[rows],
                                    self.x[rows, :2] + y, Rm, scale, across)
            self.mu[rows], self.xm[rows], self.Pm[rows] = mu, xm, Pm
            self.x[rows], self.P[rows] = imm.mix(mu, xm, Pm)
        else:
            K = P[:, :, :2] @ Sinv  # (K, 4, 2)
            if proj is not None:
                K[cam, 2:, :] = proj[cam] @ K[cam, 2:, :]
            self.x[r] += np.einsum("kij,kj->ki", K, y * scale[:, None])
            IKH = np.empty_like(P)
            IKH[:, :, 2:] = _EYE4[:, 2:]
            np.subtract(_EYE4[:, :2], K, out=IKH[:, :, :2])
            self.P[r] = IKH @ P @ IKH.transpose(0, 2, 1) + K @ Rm @ K.transpose(0, 2, 1)
        self._absorb(rows, cols, dets, t_ns)
        self._pin_static()

    def _absorb(self, rows: np.ndarray, cols: np.ndarray, dets: dict[str, np.ndarray],
                t_ns: int) -> None:
        """What a matched detection gives its track besides the position: extent, class,
        source."""
        r = _every(rows, len(self.x))
        self.hits[r] += 1
        self.seen_ns[r] = t_ns
        ld, wd = dets["length"][cols], dets["width"][cols]
        # a whole view is quickly believed, a partial one shrinks the hull slowly
        shrink = 1.0 - math.exp(-self._dt / self.cfg.extent_shrink_s)
        lt, wt = self.length[r], self.width[r]
        self.length[r] = lt + np.where(ld > lt, 0.5, shrink) * (ld - lt)
        self.width[r] = wt + np.where(wd > wt, 0.5, shrink) * (wd - wt)
        o = dets["orient"][cols]
        known = np.isfinite(o)
        if known.any():
            r, oo = rows[known], o[known]
            self.axis[r] = 0.8 * self.axis[r] + 0.2 * np.stack([np.cos(2 * oo), np.sin(2 * oo)], 1)
        self._took(rows, cols, dets)

    def _took(self, rows: np.ndarray, cols: np.ndarray, dets: dict[str, np.ndarray]) -> None:
        """Source, size and the class vote: the track's class is the one with the most
        probability over its sightings, so a frame that sees only a sail or only a hull
        does not flip it."""
        r = _every(rows, len(self.x))
        self.source[r] = dets["source"][cols]
        self.n_points[r] = dets["n_points"][cols]
        c = dets["class"][cols]
        voted = c >= 0
        if voted.any():
            np.add.at(self.votes, (rows[voted], c[voted]), dets["prob"][cols[voted]])
            static = self._static_classes()
            votes = self.votes[r]
            self.static[r] = static[np.argmax(votes, axis=1)] & (votes.max(axis=1) > 0)

    def _spawn(self, free: np.ndarray, z: np.ndarray, R: np.ndarray,
               dets: dict[str, np.ndarray], own_ne: np.ndarray, t_ns: int) -> None:
        """New tracks from the detections no track took, fragments of a track (or of a
        track started from an earlier detection this scan) excepted."""
        if not len(free):
            return
        cfg = self.cfg
        zf = z[free]
        sig_f = dets["extra"][free]  # fragment_m is the margin of LiDAR-grade positions
        half_f = dets["length"][free] / 2.0
        cam_f = dets["camera"][free]
        if len(self.x):
            _, frag = self._fragment_of(self.x[:, :2], self._extra_sigma(), self.length / 2.0,
                                        zf, sig_f, half_f, cam_f, own_ne)
            keep = np.ones(len(free), bool)
            keep[frag] = False
            if not keep.any():
                return
            free, zf, sig_f, half_f, cam_f = (free[keep], zf[keep], sig_f[keep], half_f[keep],
                                              cam_f[keep])
        if not len(free):
            return
        among = np.zeros((len(free), len(free)), bool)
        among[self._fragment_of(zf, sig_f, half_f, zf, sig_f, half_f, cam_f, own_ne)] = True
        among = np.triu(among, 1)  # [i, j]: j is a fragment of the earlier i
        accept = np.ones(len(free), bool)
        for j in np.flatnonzero(among.any(axis=0)):
            accept[j] = not (among[:j, j] & accept[:j]).any()
        free = free[accept]
        k = len(free)
        s = self._append(k)
        self.x[s, :2] = z[free]
        self.P[s, :2, :2] = R[free]
        self.P[s, 2, 2] = self.P[s, 3, 3] = cfg.init_speed_sigma_mps ** 2
        if self._imm:
            self.xm[s] = self.x[s, None, :]
            self.Pm[s] = self.P[s, None, :, :]
            self.mu[s] = (1.0 - cfg.imm_turn_prior, cfg.imm_turn_prior / 2, cfg.imm_turn_prior / 2)
        self.ids[s] = np.arange(self._next_id, self._next_id + k)
        self.numbers[s] = self._free_numbers(s.start, self.ids[s])
        self._next_id += k
        self.hist[s] = 1
        self.frames[s] = 1
        self.hits[s] = 1
        self.seen_ns[s] = t_ns
        self.length[s] = dets["length"][free]
        self.width[s] = dets["width"][free]
        o = dets["orient"][free]
        self.axis[s] = np.where(np.isfinite(o)[:, None],
                                np.stack([np.cos(2 * o), np.sin(2 * o)], 1), 0.0)
        self._took(np.arange(s.start, s.stop), free, dets)
        self._pin_static()

    def _extra_sigma(self) -> np.ndarray:
        """Each track's position error beyond LiDAR grade (1 sigma, its worst axis)."""
        var = np.maximum(self.P[:, 0, 0], self.P[:, 1, 1]) - self.cfg.lidar_sigma_m ** 2
        return np.sqrt(np.maximum(var, 0.0))

    def _fragment_of(self, centre: np.ndarray, sigma: np.ndarray, half: np.ndarray,
                     zf: np.ndarray, sig_f: np.ndarray, half_f: np.ndarray, cam_f: np.ndarray,
                     own_ne: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (i, j): detection j lies within object i's hull plus ``fragment_m`` and
        both position errors (3 sigma, root sum square); for a camera-only detection also
        where the two widths overlap across its line of sight."""
        ball = self.cfg.fragment_m + half + 3.0 * np.hypot(sigma, sig_f.max())
        i, j, diff = _pairs(centre, zf, ball)  # none of the pairs' own reaches is wider
        if not len(i):
            return i, j
        dist = np.hypot(diff[:, 0], diff[:, 1])
        ok = dist < self.cfg.fragment_m + half[i] + 3.0 * np.hypot(sigma[i], sig_f[j])
        cam = cam_f[j]
        if cam.any():
            los = zf[j] - own_ne
            rng = np.maximum(np.hypot(los[:, 0], los[:, 1]), 1e-9)
            normal = np.stack([-los[:, 1], los[:, 0]], axis=1) / rng[:, None]
            across = np.abs(np.sum(diff * normal, axis=1))
            slack = 3.0 * rng * math.sin(CAMERA_BEARING_SIGMA_RAD)
            ok &= ~cam | (across < half[i] + half_f[j] + slack)
        return i[ok], j[ok]

    def _free_numbers(self, start: int, ids: np.ndarray) -> list[int]:
        """NMEA target numbers (00..99) for new tracks, each from its id on, skipping those
        in use; past 100 live tracks numbers repeat (names stay unique)."""
        free = sorted(set(range(100)) - set(self.numbers[:start].tolist()))
        out = []
        for tid in ids.tolist():
            if not free:
                out.append(tid % 100)
                continue
            k = bisect.bisect_left(free, tid % 100) % len(free)
            out.append(free.pop(k))
        return out

    # -- track life and outputs ----------------------------------------------------------------

    def _manage(self, t_ns: int, own: NavState) -> list[Target]:
        cfg = self.cfg
        m, n = cfg.confirm_hits, cfg.window
        self.confirmed |= self.hits >= m
        hopeless = ~self.confirmed & (self.hits + np.maximum(n - self.frames, 0) < m)
        unseen = (t_ns - self.seen_ns) * _NS > cfg.max_age_s
        lost = self.confirmed & unseen
        window = np.minimum(self.frames, cfg.hold_scans)
        seen_in = _popcount(self.hist & _LOW_BITS[window])
        held = self.confirmed & ~unseen & (window - seen_in <= cfg.hold_scans - cfg.hold_hits)
        out = self._targets(np.flatnonzero(held), t_ns, own)
        out += self._targets(np.flatnonzero(lost), t_ns, own, status="L")
        keep = ~(hopeless | unseen)
        if not keep.all():
            self._keep(keep)
        return out

    def _range_bearing(self, rel_ne: np.ndarray, own: NavState) -> tuple[np.ndarray, np.ndarray]:
        """Range and true bearing from the own ship, from plane offsets: the plane's north
        is the anchor's, turned from the own ship's by the meridians' convergence
        (``REANCHOR_M`` apart at most: 0.03 deg at 60 deg N, and a millimetre of range)."""
        assert self._anchor is not None
        gamma = math.radians(own.lon_deg - self._anchor[1]) * math.sin(math.radians(own.lat_deg))
        rng = np.hypot(rel_ne[:, 0], rel_ne[:, 1])
        brg = np.mod(np.arctan2(rel_ne[:, 1], rel_ne[:, 0]) + gamma, 2 * math.pi)
        return rng, brg

    def _targets(self, rows: np.ndarray, t_ns: int, own: NavState,
                 status: str | None = None) -> list[Target]:
        if not len(rows):
            return []
        cfg = self.cfg
        n, r = len(rows), _every(rows, len(self.x))
        xr, P = self.x[r], self.P[r]
        pos, v = xr[:, :2], xr[:, 2:]
        lat, lon = self._to_geodetic(pos)
        rel = pos - self._own_ne
        cpa, tcpa = cpa_tcpa(rel, v - velocity_ne(own.sog_mps, own.cog_rad)[None, :])
        speed = np.hypot(v[:, 0], v[:, 1])
        course = np.arctan2(v[:, 1], v[:, 0]) % (2 * math.pi)
        axis = self._hull_axis()[r]
        orient = np.arctan2(axis[:, 1], axis[:, 0]) % (2 * math.pi)
        rng, brg = self._range_bearing(rel, own)
        votes = self.votes[r]
        names = [*self._classes, "unknown"]
        cls = np.where(votes.max(axis=1, initial=0.0) > 0,
                       np.argmax(votes, axis=1) if votes.shape[1] else -1, -1)
        if status is None:
            settled = np.sqrt(np.maximum(P[:, 2, 2], P[:, 3, 3])) <= cfg.settled_speed_sigma_mps
            states = list(map(("Q", "T").__getitem__, settled.tolist()))
            risk = (cpa <= cfg.risk_cpa_m) & (tcpa >= 0.0) & (tcpa <= cfg.risk_tcpa_s)
        else:
            states = [status] * n
            cpa = tcpa = np.full(n, math.nan)
            risk = np.zeros(n, bool)
        # numbers to Python by kind, one tolist each (the per-call cost is the rows' 17)
        (lat, lon, rng, brg, course, speed, p_nn, p_ne, p_ee, v_nn, v_ne, v_ee, length, width,
         orient, cpa, tcpa) = np.stack([lat, lon, rng, brg, course, speed,
                                        *P[:, _COV_ROW, _COV_COL].T, self.length[r],
                                        self.width[r], orient, cpa, tcpa]).tolist()
        ids, numbers, n_points, seen = np.stack([self.ids[r], self.numbers[r],
                                                 self.n_points[r], self.seen_ns[r]]).tolist()
        cols = zip(ids, numbers, lat, lon, rng, brg, course, speed,
                   list(map(names.__getitem__, cls.tolist())), states, n_points,
                   list(map(_SOURCES.__getitem__, self.source[r].tolist())), seen,
                   zip(p_nn, p_ne, p_ee, strict=True), zip(v_nn, v_ne, v_ee, strict=True),
                   length, width, orient, cpa, tcpa, risk.tolist(), strict=True)
        return _targets_from(t_ns, cols)


_MINE = ("track_id", "number", "lat_deg", "lon_deg", "range_m", "bearing_rad", "course_rad",
         "speed_mps", "class_name", "status", "n_points", "source", "seen_t_ns", "pos_cov",
         "vel_cov", "length_m", "width_m", "orientation_rad", "cpa_m", "tcpa_s", "risk")
_REST = {f.name: f.default for f in dataclasses.fields(Target)
         if f.name not in _MINE and f.name != "t_ns"}
_FIELDS = dict.fromkeys(f.name for f in dataclasses.fields(Target))  # the constructor's order


def _targets_from(t_ns: int, rows: Iterable[tuple]) -> list[Target]:  # type: ignore[type-arg]
    """Targets without the frozen dataclass's ``__init__`` (27 ``object.__setattr__`` calls,
    10 us each: 2 ms of a 200-track scan): each gets a fresh ``__dict__`` (the defaults it
    does not set, then ``_MINE`` from ``rows``); the test suite checks they equal the
    constructor's."""
    base = {**_FIELDS, **_REST, "t_ns": t_ns}  # all keys there: the update resizes nothing
    new, put = object.__new__, object.__setattr__
    out = []
    for values in rows:
        d = base.copy()
        d.update(zip(_MINE, values, strict=True))
        t = new(Target)
        put(t, "__dict__", d)
        out.append(t)
    return out


def _pairs(a: np.ndarray, b: np.ndarray, radius: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate index pairs (i, j), in no particular order, and ``b[j] - a[i]``: every
    ``b[j]`` within ``radius[i]`` of ``a[i]`` and some beyond (each caller checks its own,
    smaller, reach). A sweep: ``b`` sorted along the axis it spreads most on, each ``a[i]``
    takes the slice within its radius there (two binary searches). The dense distance
    matrix of 200 tracks and 300 detections costs more than the filter, two k-d trees five
    times the sweep; where the slices hold many more pairs than there are points (points
    along two crossing lines), a k-d tree pair."""
    if not len(a) or not len(b):
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))
    spread = b.max(axis=0) - b.min(axis=0)
    ax = int(spread[1] > spread[0])
    order = np.argsort(b[:, ax], kind="stable")
    key = b[order, ax]
    pad = radius + 1e-6  # rounding never drops a pair
    lo = np.searchsorted(key, a[:, ax] - pad, "left")
    n = np.searchsorted(key, a[:, ax] + pad, "right") - lo
    total = int(n.sum())
    if total > _SWEEP_MAX_SHARE * (len(a) + len(b)):
        pairs = cKDTree(a).sparse_distance_matrix(cKDTree(b), float(np.max(pad)),
                                                  output_type="ndarray")
        ok = pairs["v"] <= pad[pairs["i"]]
        i, j = pairs["i"][ok].astype(np.int64), pairs["j"][ok].astype(np.int64)
    else:
        i = np.repeat(np.arange(len(a)), n)
        j = order[np.arange(total) + np.repeat(lo - (np.cumsum(n) - n), n)]
    return i, j, b[j] - a[i]


def _every(rows: np.ndarray, n: int) -> np.ndarray | slice:
    """Ascending distinct ``rows`` of n as a slice where they are all n (the usual scan:
    every track seen, every track reported): views and slice writes, not copies."""
    return slice(None) if len(rows) == n else rows


def _compact(v: np.ndarray, n: int) -> tuple[int, np.ndarray]:
    """How many distinct values ``v`` (in 0..n-1) holds, and each one's rank among them
    (``np.unique``'s inverse, without its sort)."""
    there = np.zeros(n, bool)
    there[v] = True
    rank = np.cumsum(there) - 1
    return int(rank[-1]) + 1, rank[v]


def _popcount(a: np.ndarray) -> np.ndarray:
    """Set bits of each uint64 (numpy < 2 has no bitwise_count)."""
    if hasattr(np, "bitwise_count"):
        return np.bitwise_count(a).astype(np.int64)
    b = a.astype(np.uint64)
    return np.array([bin(int(v)).count("1") for v in b], np.int64)
