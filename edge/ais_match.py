"""AIS vessels associated with tracks: the MMSI and name on a track, "dark" on the rest.

Once per tick, after the tracker, :class:`AisMatcher` takes the latest AisPicture of every AIS
receiver (``bundle.extras["ais"]``). An AIS position is old when it arrives and older by the
tick (class A reports every 2-10 s under way and every 3 min at anchor, class B every 30 s),
so each report is moved from its report time to the tick on its SOG/COG, and its uncertainty
grows with that age: ``sigma_m + speed_sigma * age`` (1 sigma, each axis). A track and a
vessel are candidates when the antenna's distance outside the hull they could share (the
track's extent, the AIS dimensions: :meth:`AisMatcher.costs`) is within the Mahalanobis
gate of the sum of both covariances, and, when either moves, the velocities agree
within theirs. Candidates are assigned optimally (``scipy.optimize.linear_sum_assignment`` on
the Mahalanobis costs), one MMSI to at most one track and one track to at most one MMSI.

Identity is sticky: a matched pair keeps its MMSI while it stays within the looser
``keep_chi2`` and is released only after failing it for ``release_s`` (a LiDAR track's centre
jumps as its view of a hull changes; an AIS report may be 10 s old). A matched track carries
``mmsi``, ``ship_name`` and ``ais="matched"``; every other track ``ais="dark"`` while a
receiver is heard; with no fresh picture (no receiver, or it fell silent) targets pass
unchanged. Vessels no track matched are returned for ``TargetReport.ais``, as heard.

A LiDAR sees the near side of a long hull, sometimes a third of it; the AIS static report
gives the whole (length, width, and where the antenna sits). A matched track that is shorter
than that reports the AIS hull (``hull_from_ais``, :func:`ais_hull`): placed where the
antenna's offsets put it along the AIS heading, then moved the least needed to cover what the
sensors see (the LiDAR's part is certain, the AIS position is metres off), so that the
autopilot's obstacle sectors and a plotter's outline hold the whole ship.

Distances are in the local level frame around the own ship (a flat plane: the gates are tens
of metres, the ranges a few kilometres).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from edge.config import AisConfig
from edge.geo import geodetic_to_ned, ned_to_geodetic
from edge.messages import AisPicture, AisVessel, NavState, Target

_NS = 1e-9
_BIG = 1e12  # cost of a pair outside the gates (never accepted)


_Frame = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass
class _Binding:
    mmsi: int
    failing_since_ns: int | None = None


@dataclass(frozen=True)
class Costs:
    """Per (track, vessel): position and velocity Mahalanobis squared, and which velocity
    terms apply (either moves and the vessel has a velocity)."""

    pos: np.ndarray  # (n, m)
    vel: np.ndarray  # (n, m); 0 where not gated
    moving: np.ndarray  # (n, m) bool


def _mahalanobis2(d: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """d^T S^-1 d for (..., 2) differences and symmetric S = [[a, b], [b, c]] (...)."""
    det = a * c - b * b
    return (c * d[..., 0] ** 2 - 2 * b * d[..., 0] * d[..., 1] + a * d[..., 1] ** 2) / det


def _velocity(speed: np.ndarray, course: np.ndarray) -> np.ndarray:
    return np.stack([speed * np.cos(course), speed * np.sin(course)], axis=-1)


class AisMatcher:
    """Associates AIS vessels with tracks, tick after tick (state: the sticky pairs)."""

    def __init__(self, config: AisConfig | None = None) -> None:
        self.config = config or AisConfig()
        self._bound: dict[int, _Binding] = {}  # track_id -> its MMSI
        self.counters: dict[str, int] = {"matched": 0, "released": 0}

    @property
    def bindings(self) -> dict[int, int]:
        """track_id -> MMSI of the current pairs."""
        return {tid: b.mmsi for tid, b in self._bound.items()}

    def heard(self, t_ns: int, pictures: Mapping[str, Any]) -> list[AisVessel] | None:
        """Every vessel of the receivers' fresh pictures at ``t_ns`` (its latest report, by
        MMSI); None when no receiver has a fresh picture. Leaves the pairs alone."""
        fresh = [p for p in pictures.values() if isinstance(p, AisPicture)
                 and (t_ns - p.t_ns) * _NS <= self.config.picture_stale_s]
        if not fresh:
            return None
        latest: dict[int, AisVessel] = {}
        for pic in fresh:
            for v in pic.vessels:
                if v.mmsi not in latest or v.t_ns > latest[v.mmsi].t_ns:
                    latest[v.mmsi] = v
        return sorted(latest.values(), key=lambda v: v.mmsi)

    def associate(self, t_ns: int, nav: NavState | None, targets: Sequence[Target],
                  pictures: Mapping[str, Any]) -> tuple[list[Target], list[AisVessel]]:
        """(targets with their AIS identity, AIS vessels no track matched) at ``t_ns``."""
        cfg = self.config
        heard = self.heard(t_ns, pictures)
        if heard is None:
            self._bound.clear()
            return list(targets), []
        tracks = list(targets)
        by_track = {t.track_id: i for i, t in enumerate(tracks)}
        if not heard or not tracks:
            self._bound.clear()
            return [dataclasses.replace(t, mmsi=0, ship_name="", ais="dark") for t in tracks], \
                heard
        # AIS hears for miles, a LiDAR sees hundreds of metres: only the vessels some track
        # could gate (or already holds) go into the cost matrices
        bound = {b.mmsi for b in self._bound.values()}
        frame = self._frame(t_ns, nav, tracks, heard)  # once: the gates take subsets of it
        reach = self.reachable(t_ns, nav, tracks, heard, frame)
        take = np.array([bool(r) or v.mmsi in bound for v, r in zip(heard, reach, strict=True)])
        vessels = [v for v, k in zip(heard, take, strict=True) if k]
        far = [v for v, k in zip(heard, take, strict=True) if not k]
        by_mmsi = {v.mmsi: j for j, v in enumerate(vessels)}
        if not vessels:
            self._bound.clear()
            return [dataclasses.replace(t, mmsi=0, ship_name="", ais="dark") for t in tracks], \
                far
        tp, vp, vv, known, sigma = frame
        costs = self.costs(t_ns, nav, tracks, vessels, (tp, vp[take], vv[take], known[take],
                                                        sigma[take]))
        age_ok = np.array([(t_ns - v.t_ns) * _NS <= cfg.max_report_age_s for v in vessels])
        live = np.array([t.status != "L" for t in tracks])
        vel_ok = ~costs.moving | (costs.vel <= cfg.velocity_gate_chi2)
        gate = (costs.pos <= cfg.gate_chi2) & vel_ok & age_ok[None, :] & live[:, None]
        keep = (costs.pos <= cfg.keep_chi2) & (~costs.moving | (costs.vel <= cfg.keep_chi2)) \
            & age_ok[None, :]

        taken_t: set[int] = set()
        taken_v: set[int] = set()
        for tid, b in list(self._bound.items()):
            i, j = by_track.get(tid), by_mmsi.get(b.mmsi)
            if i is None or j is None or j in taken_v:
                del self._bound[tid]  # the track or the vessel is gone
                continue
            if keep[i, j]:
                b.failing_since_ns = None
            else:
                if b.failing_since_ns is None:
                    b.failing_since_ns = t_ns
                if (t_ns - b.failing_since_ns) * _NS > cfg.release_s:
                    del self._bound[tid]
                    self.counters["released"] += 1
                    continue
            taken_t.add(i)
            taken_v.add(j)

        free_t = [i for i in range(len(tracks)) if i not in taken_t]
        free_v = [j for j in range(len(vessels)) if j not in taken_v]
        if free_t and free_v:
            sub = gate[np.ix_(free_t, free_v)]
            if sub.any():
                cost = np.where(sub, (costs.pos + costs.vel)[np.ix_(free_t, free_v)], _BIG)
                rows, cols = linear_sum_assignment(cost)
                for r, c in zip(rows, cols, strict=True):
                    if sub[r, c]:
                        i, j = free_t[r], free_v[c]
                        self._bound[tracks[i].track_id] = _Binding(vessels[j].mmsi)
                        self.counters["matched"] += 1
                        taken_v.add(j)

        out = []
        vp_taken = vp[take]
        for i, t in enumerate(tracks):
            pair = self._bound.get(t.track_id)
            if pair is None:
                out.append(dataclasses.replace(t, mmsi=0, ship_name="", ais="dark"))
                continue
            j = by_mmsi[pair.mmsi]
            v = vessels[j]
            matched = dataclasses.replace(t, mmsi=v.mmsi, ship_name=v.name, ais="matched")
            hull = ais_hull(t, v, vp_taken[j], tp[i]) if cfg.hull_from_ais else None
            if hull is not None:
                centre, length, width, axis = hull
                ref = self._ref(nav, tracks)
                lat, lon, _ = ned_to_geodetic(np.array([[centre[0], centre[1], 0.0]]), ref[0],
                                              ref[1], 0.0)
                matched = dataclasses.replace(matched, lat_deg=float(lat[0]),
                                              lon_deg=float(lon[0]),
                                              length_m=length, width_m=width,
                                              orientation_rad=axis)
                if nav is not None:  # the plane's origin is the own ship
                    matched = dataclasses.replace(
                        matched, range_m=float(math.hypot(centre[0], centre[1])),
                        bearing_rad=float(math.atan2(centre[1], centre[0]) % (2 * math.pi)))
            out.append(matched)
        only = [v for j, v in enumerate(vessels) if j not in taken_v] + far
        return out, sorted(only, key=lambda v: v.mmsi)

    def _frame(self, t_ns: int, nav: NavState | None, tracks: Sequence[Target],
               vessels: Sequence[AisVessel]) -> _Frame:
        """Track positions, vessel positions moved to ``t_ns``, vessel velocities, whether
        known, and the vessels' position sigmas: north/east metres around the own ship."""
        cfg = self.config
        ref = self._ref(nav, tracks)
        tp = np.asarray(geodetic_to_ned(np.array([t.lat_deg for t in tracks]),
                                        np.array([t.lon_deg for t in tracks]),
                                        np.zeros(len(tracks)), ref[0], ref[1], 0.0))[:, :2]
        vp = np.asarray(geodetic_to_ned(np.array([v.lat_deg for v in vessels]),
                                        np.array([v.lon_deg for v in vessels]),
                                        np.zeros(len(vessels)), ref[0], ref[1], 0.0))[:, :2]
        sog = np.array([v.sog_mps for v in vessels], dtype=np.float64)
        cog = np.array([v.cog_rad for v in vessels], dtype=np.float64)
        known = np.isfinite(sog) & np.isfinite(cog)
        vv = np.where(known[:, None], _velocity(np.nan_to_num(sog), np.nan_to_num(cog)), 0.0)
        age = np.array([(t_ns - v.t_ns) * _NS for v in vessels])
        vp = vp + vv * age[:, None]  # each report moved to the tick
        growth = np.where(known, cfg.speed_sigma_mps, cfg.unknown_speed_mps)
        sigma = cfg.sigma_m + growth * np.abs(age)
        return tp, vp, vv, known, sigma

    @staticmethod
    def _ref(nav: NavState | None, tracks: Sequence[Target]) -> tuple[float, float]:
        """The plane's origin: the own ship, or the first track without a nav state."""
        return (nav.lat_deg, nav.lon_deg) if nav is not None else (tracks[0].lat_deg,
                                                                  tracks[0].lon_deg)

    def reachable(self, t_ns: int, nav: NavState | None, tracks: Sequence[Target],
                  vessels: Sequence[AisVessel], frame: _Frame | None = None) -> np.ndarray:
        """Per vessel: whether some track could be within the wider of the gates (a distance
        bound: the Mahalanobis distance is at least the metres over the largest sigma);
        ``frame`` is :meth:`_frame` of these tracks and vessels when the caller has it."""
        cfg = self.config
        tp, vp, _, _, sigma = frame or self._frame(t_ns, nav, tracks, vessels)
        pc = np.array([t.pos_cov for t in tracks], dtype=np.float64).reshape(-1, 3)
        worst = float(np.max(pc[:, 0] + pc[:, 2])) + cfg.track_sigma_m ** 2
        reach = np.sqrt(max(cfg.gate_chi2, cfg.keep_chi2) * (sigma ** 2 + worst))
        # plus the most a shared hull can hold between a track's centre and an antenna
        lt = max((max(t.length_m, t.width_m, 0.0) for t in tracks), default=0.0)
        la = np.array([max(v.length_m, v.width_m) if math.isfinite(v.length_m + v.width_m)
                       else 0.0 for v in vessels])
        reach += np.maximum(lt / 2, la)
        d2 = np.sum((tp[:, None, :] - vp[None, :, :]) ** 2, axis=-1)
        return np.any(d2 <= (reach ** 2)[None, :], axis=0)

    def costs(self, t_ns: int, nav: NavState | None, tracks: Sequence[Target],
              vessels: Sequence[AisVessel], frame: _Frame | None = None) -> Costs:
        """The Mahalanobis terms of every (track, vessel) pair at ``t_ns``.

        The position term is the antenna's distance outside the hull the two could share:
        a track's centre is that of the part of the hull its sensors see, somewhere on the
        real hull, and the antenna anywhere on that. Along the track's axis the antenna may
        then lie up to ``max(L_track / 2, L_ais - L_track / 2)`` from the track's centre,
        across it ``max(W_track / 2, W_ais - W_track / 2)``; only what lies beyond counts,
        against the report's sigma and the track's covariance."""
        cfg = self.config
        tp, vp, vv, known, sigma = frame or self._frame(t_ns, nav, tracks, vessels)
        sog = np.array([v.sog_mps for v in vessels], dtype=np.float64)
        pc = np.array([t.pos_cov for t in tracks], dtype=np.float64).reshape(-1, 3)
        s2 = sigma[None, :] ** 2 + cfg.track_sigma_m ** 2
        d = vp[None, :, :] - tp[:, None, :]  # (n, m, 2) antenna from track centre
        ori = np.array([t.orientation_rad if math.isfinite(t.orientation_rad) else 0.0
                        for t in tracks], dtype=np.float64)
        u = np.stack([np.cos(ori), np.sin(ori)], axis=1)[:, None, :]
        v = np.stack([-np.sin(ori), np.cos(ori)], axis=1)[:, None, :]
        along, across = np.sum(d * u, axis=-1), np.sum(d * v, axis=-1)
        lt = np.array([max(t.length_m, 0.0) for t in tracks])[:, None]
        wt = np.array([max(t.width_m, 0.0) for t in tracks])[:, None]
        la = np.array([v.length_m if math.isfinite(v.length_m) else 0.0 for v in vessels])
        wa = np.array([v.width_m if math.isfinite(v.width_m) else 0.0 for v in vessels])
        slack_a = np.maximum(lt / 2, la[None, :] - lt / 2)
        slack_c = np.maximum(wt / 2, wa[None, :] - wt / 2)
        ea = np.sign(along) * np.maximum(np.abs(along) - slack_a, 0.0)
        ec = np.sign(across) * np.maximum(np.abs(across) - slack_c, 0.0)
        e = ea[..., None] * u + ec[..., None] * v  # back to north/east
        pos = _mahalanobis2(e, pc[:, None, 0] + s2, pc[:, None, 1] + 0 * s2, pc[:, None, 2] + s2)

        tv = _velocity(np.array([t.speed_mps for t in tracks], dtype=np.float64),
                       np.array([t.course_rad for t in tracks], dtype=np.float64))
        vc = np.array([t.vel_cov for t in tracks], dtype=np.float64).reshape(-1, 3)
        w2 = cfg.velocity_sigma_mps ** 2 + cfg.track_velocity_sigma_mps ** 2
        dv = tv[:, None, :] - vv[None, :, :]
        vel = _mahalanobis2(dv, vc[:, None, 0] + w2, vc[:, None, 1] + np.zeros(len(vessels)),
                            vc[:, None, 2] + w2)
        speeds = np.array([t.speed_mps for t in tracks], dtype=np.float64)
        moving = known[None, :] & ((speeds[:, None] > cfg.moving_mps)
                                   | (np.nan_to_num(sog)[None, :] > cfg.moving_mps))
        return Costs(pos, np.where(moving, vel, 0.0), moving)


def ais_hull(track: Target, vessel: AisVessel, antenna_ne: np.ndarray, track_ne: np.ndarray
             ) -> tuple[np.ndarray, float, float, float] | None:
    """(centre north/east, length, width, axis) of the hull a matched pair shares, or None
    when the track already holds as much as the AIS dimensions say (or no axis is known).

    ``antenna_ne``: the AIS position moved to the tick; ``track_ne``: the track's centre, the
    centre of the part its sensors see (``track.length_m`` by ``track.width_m``). The axis is
    the AIS true heading, else the track's orientation, else the AIS course. The AIS centre
    (the antenna moved by its offsets; the antenna itself when they are not known) is moved
    the least that puts the seen part inside the hull.
    """
    length, seen_l = vessel.length_m, max(track.length_m, 0.0)
    if not (math.isfinite(length) and length > seen_l):
        return None
    axis = next((a for a in (vessel.heading_rad, track.orientation_rad, vessel.cog_rad)
                 if math.isfinite(a)), None)
    if axis is None:
        return None
    seen_w = max(track.width_m, 0.0)
    width = vessel.width_m if math.isfinite(vessel.width_m) and vessel.width_m > 0 else seen_w
    width = max(width, seen_w)
    u = np.array([math.cos(axis), math.sin(axis)])
    v = np.array([-math.sin(axis), math.cos(axis)])  # to starboard
    ahead = vessel.to_bow_m - length / 2 if math.isfinite(vessel.to_bow_m) else 0.0
    aside = width / 2 - vessel.to_port_m if math.isfinite(vessel.to_port_m) else 0.0
    d = np.asarray(antenna_ne, dtype=np.float64) + ahead * u + aside * v - track_ne
    along = float(np.clip(d @ u, -(length - seen_l) / 2, (length - seen_l) / 2))
    across = float(np.clip(d @ v, -(width - seen_w) / 2, (width - seen_w) / 2))
    return track_ne + along * u + across * v, float(length), float(width), float(axis)
