"""MAVLink 2 encoders for an autopilot's proximity avoidance (pure functions, no I/O).

What ArduPilot's ``AP_Proximity_MAV`` reads (``PRX1_TYPE = 2``):

- OBSTACLE_DISTANCE (330): 72 sectors of 5 deg, element ``j`` centred ``j * 5`` deg clockwise
  from the bow (``angle_offset`` 0, ``increment_f`` 5.0, frame MAV_FRAME_BODY_FRD = 12,
  which ArduPilot does not read but the spec asks for), distances in cm. ``max_distance + 1``
  says "nothing out to the sensor's range" (ArduPilot skips it, so the sector is free: it
  resets its boundary on every message, so one message must hold the whole 360 deg),
  65535 says "this sector is not seen" (also skipped, but honest to a ground station).
  uint16 cm caps the range at 655.34 m.
- OBSTACLE_DISTANCE_3D (11037): one obstacle a message, body FRD (the only frame ArduPilot
  accepts); those of one scan share ``time_boot_ms`` and go back to back (ArduPilot collects
  messages with one stamp that arrive within 50 ms into one scan).
- HEARTBEAT as an onboard component (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID).

The sector picture is built at the send instant (DESIGN, "Outputs"): the LiDAR's nearest
obstacle per sector (:class:`edge.messages.SectorRanges`, body frame at its ``t_ns``) moved
by the own ship's motion since (:func:`compensate`), and every track moved to the send
instant (:func:`edge.target_motion.move`) and rasterised with its hull
(:func:`body_targets`); each sector takes the nearest of the two.

Each obstacle, a LiDAR sector or a hull, is an arc: a centre azimuth, the arc's extent on
either side of it and one range (its nearest). A hull fills every 5 deg sector it overlaps;
a moved LiDAR sector (which may hold its point anywhere across its 5 deg) those it overlaps
by more than a quarter; both always the sector holding their middle. So a moved LiDAR
sector leaves no gap where two neighbours drifted apart, and the picture does not grow a
sector each side just because the ship closes on everything.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from edge.messages import NavState, SectorRanges, Target, TargetReport
from edge.target_motion import move

N_SECTORS = 72
SECTOR_DEG = 360.0 / N_SECTORS
UNKNOWN_CM = 65535  # UINT16_MAX: a sector the sensors do not see
MAX_RANGE_M = 655.34  # max_distance + 1 must still fit a uint16 of cm
FRAME_BODY_FRD = mavlink.MAV_FRAME_BODY_FRD  # 12
SENSOR_TYPES = {"laser": mavlink.MAV_DISTANCE_SENSOR_LASER,
                "ultrasound": mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND,
                "infrared": mavlink.MAV_DISTANCE_SENSOR_INFRARED,
                "radar": mavlink.MAV_DISTANCE_SENSOR_RADAR,
                "unknown": mavlink.MAV_DISTANCE_SENSOR_UNKNOWN}
_EPS_DEG = 1e-6  # an arc that only touches a sector's edge does not fill it
# A moved LiDAR sector fills a neighbour only past a quarter of it: approaching an obstacle
# widens every arc a little, and the picture should not grow a sector each side for that;
# a sector it leaves still keeps it unless the arc moved 3.75 deg (a near obstacle, fast).
LIDAR_OVERLAP_DEG = SECTOR_DEG / 4
_NS = 1e-9


@dataclass(frozen=True)
class Arcs:
    """Obstacles as arcs seen from the body origin: the centre azimuth (deg, clockwise from
    the bow), the arc's extent before and after it (deg, ``lo <= 0 <= hi``) and the
    nearest range (m); all (M,)."""

    az_deg: np.ndarray
    lo_deg: np.ndarray
    hi_deg: np.ndarray
    range_m: np.ndarray

    @staticmethod
    def empty() -> Arcs:
        e = np.empty(0)
        return Arcs(e, e, e, e)


def cover(arcs: Arcs, n: int = N_SECTORS, min_overlap_deg: float = _EPS_DEG) -> np.ndarray:
    """The nearest range per sector (``n`` sectors, sector ``j`` centred on ``j * 360 / n``
    deg clockwise from the bow; inf where no arc lies) of ``arcs``: each arc fills the
    sectors it overlaps by more than ``min_overlap_deg``, and the one holding its middle."""
    out = np.full(n, np.inf)
    if arcs.az_deg.size == 0:
        return out
    width = 360.0 / n
    az = arcs.az_deg[:, None]
    rel = (np.arange(n)[None, :] * width - az + 180.0) % 360.0 - 180.0  # centre - arc (M, n)
    overlap = (np.minimum(rel + width / 2, arcs.hi_deg[:, None])
               - np.maximum(rel - width / 2, arcs.lo_deg[:, None]))
    hit = overlap > min_overlap_deg
    mid = (arcs.az_deg + 0.5 * (arcs.lo_deg + arcs.hi_deg)) % 360.0
    j_mid = np.floor((mid + width / 2) / width).astype(np.int64) % n
    hit[np.arange(len(j_mid)), j_mid] = True
    return np.where(hit, arcs.range_m[:, None], np.inf).min(axis=0)


def _arcs_of_points(x: np.ndarray, y: np.ndarray, rng: np.ndarray) -> Arcs:
    """Arcs from (K, M) outline points (row 0 the centre), nearest range ``rng`` (M,)."""
    az = np.degrees(np.arctan2(y, x))
    rel = (az - az[0] + 180.0) % 360.0 - 180.0
    return Arcs(az[0] % 360.0, rel.min(axis=0), rel.max(axis=0), rng)


def heading_at(own: NavState, t_ns: int) -> float:
    """The own ship's true heading (rad) at ``t_ns``, turned on at its rate of turn."""
    return own.heading_rad + own.yaw_rate_rps * (t_ns - own.t_ns) * _NS


def compensate(sectors: SectorRanges, own: NavState | None, t_ns: int) -> Arcs:
    """The LiDAR's sectors as arcs in the body frame at ``t_ns``: each sector's nearest point
    (and its two edges) moved by the own ship's travel since ``sectors.t_ns`` (SOG/COG,
    expressed in the body frame of then) and turned by its rate of turn; the world is taken
    as still (what moves is a track). Without ``own``, or with no heading to turn the
    travel into the body frame, only the turn (or nothing) is applied."""
    r = np.asarray(sectors.ranges_m, np.float64)
    j = np.flatnonzero(np.isfinite(r))
    if j.size == 0:
        return Arcs.empty()
    w = sectors.width_deg
    ang = np.radians(j * w + np.array([[0.0], [-w / 2], [w / 2]]))  # (3, M): centre, edges
    x, y = r[j] * np.cos(ang), r[j] * np.sin(ang)
    turn = 0.0
    if own is not None:
        dt = (t_ns - sectors.t_ns) * _NS
        turn = own.yaw_rate_rps * dt
        psi = heading_at(own, sectors.t_ns)
        if math.isfinite(psi) and own.sog_mps > 0.0 and math.isfinite(own.cog_rad):
            dn = own.sog_mps * dt * math.cos(own.cog_rad)
            de = own.sog_mps * dt * math.sin(own.cog_rad)
            x = x - (dn * math.cos(psi) + de * math.sin(psi))
            y = y - (-dn * math.sin(psi) + de * math.cos(psi))
    c, s = math.cos(-turn), math.sin(-turn)
    x, y = c * x - s * y, s * x + c * y
    return _arcs_of_points(x, y, np.hypot(x, y).min(axis=0))


@dataclass(frozen=True)
class BodyTargets:
    """Targets in the body frame at one instant: the hull's centre and the hull point
    nearest the body origin (x forward, y starboard, m) and the hull as an arc; (M,)."""

    targets: tuple[Target, ...]
    centre: np.ndarray  # (M, 2)
    nearest: np.ndarray  # (M, 2)
    arcs: Arcs
    axis: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))  # (M, 2) the hull's long axis
    half: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))  # (M, 2) half length, width


def body_targets(targets: Sequence[Target], own: NavState, t_ns: int) -> BodyTargets:
    """``targets`` in the body frame at ``t_ns`` (moved there by
    :func:`edge.target_motion.move`, from the own ship then, turned by its heading then,
    :func:`heading_at`): each hull a rectangle of ``length_m`` along
    ``orientation_rad`` (true; unknown: a square of the longer side) and ``width_m`` across
    (a point when they are 0), as an arc from its outline's azimuths at its nearest range
    (every sector round when the body origin is inside it)."""
    tg = tuple(t for t in targets if math.isfinite(t.lat_deg) and math.isfinite(t.lon_deg))
    heading = heading_at(own, t_ns)
    if not tg or not math.isfinite(heading):
        z = np.empty((0, 2))
        return BodyTargets((), z, z, Arcs.empty())
    ne = move(tg, own, t_ns).rel_ne
    assert ne is not None  # with an own ship
    ch, sh = math.cos(heading), math.sin(heading)
    centre = np.column_stack([ne[:, 0] * ch + ne[:, 1] * sh, -ne[:, 0] * sh + ne[:, 1] * ch])
    dims = np.maximum(np.nan_to_num(np.array([[t.length_m, t.width_m] for t in tg])), 0.0)
    ori = np.array([t.orientation_rad for t in tg])
    unknown = ~np.isfinite(ori)  # an extent without an axis: a square that holds any turn
    dims[unknown] = dims[unknown].max(axis=1, keepdims=True) if unknown.any() else 0.0
    half = 0.5 * dims
    ori = np.where(unknown, 0.0, ori) - heading
    u = np.column_stack([np.cos(ori), np.sin(ori)])  # the hull's long axis, body frame
    v = np.column_stack([-u[:, 1], u[:, 0]])  # across it, to starboard of it
    # the hull point nearest the origin: the origin in hull axes, clamped into the hull
    a = np.clip(-np.sum(centre * u, axis=1), -half[:, 0], half[:, 0])
    b = np.clip(-np.sum(centre * v, axis=1), -half[:, 1], half[:, 1])
    nearest = centre + a[:, None] * u + b[:, None] * v
    near_r = np.hypot(nearest[:, 0], nearest[:, 1])
    signs = np.array([[0.0, 0.0], [1, 1], [1, -1], [-1, 1], [-1, -1]])  # centre, corners
    pts = (centre[None] + signs[:, None, 0:1] * half[None, :, 0:1] * u[None]
           + signs[:, None, 1:2] * half[None, :, 1:2] * v[None])  # (5, M, 2)
    arcs = _arcs_of_points(pts[..., 0], pts[..., 1], near_r)
    inside = near_r < 1e-6
    if inside.any():  # on top of us: the whole circle, at zero range
        lo, hi = arcs.lo_deg.copy(), arcs.hi_deg.copy()
        lo[inside], hi[inside] = -180.0, 180.0
        arcs = Arcs(arcs.az_deg, lo, hi, arcs.range_m)
    return BodyTargets(tg, centre, nearest, arcs, u, half)


def blind_mask(arcs_deg: Sequence[tuple[float, float]], n: int = N_SECTORS) -> np.ndarray:
    """Sectors whose centre lies in one of the arcs (from, to; deg clockwise from the bow,
    going clockwise from ``from`` to ``to``): where the sensors cannot see."""
    centres = np.arange(n) * (360.0 / n)
    out = np.zeros(n, bool)
    for start, end in arcs_deg:
        span = (end - start) % 360.0 or 360.0
        out |= (centres - start) % 360.0 <= span
    return out


@dataclass(frozen=True)
class Picture:
    """What one burst sends: the nearest range per sector (inf: nothing), which sectors the
    sensors see, and the tracked targets (all but the lost) in the body frame, all at
    ``t_ns``."""

    t_ns: int
    ranges_m: np.ndarray  # (72,)
    seen: np.ndarray  # (72,) bool
    targets: BodyTargets


def picture(report: TargetReport, t_ns: int, blind: np.ndarray | None = None) -> Picture:
    """The report's world at ``t_ns``: its LiDAR sectors compensated for the own ship's
    motion, its tracks moved and rasterised, the nearest of both (:func:`nearest`). Every
    track that is not
    lost is an obstacle, acquiring (Q) as much as tracking (T): the status says how settled
    its velocity is, not whether it is there. The LiDAR sees all round (but ``blind``) when
    the report has sectors; without them only the tracks' sectors are known. Tracks need
    the own ship's heading to enter the body frame."""
    own = report.own
    lidar = (cover(compensate(report.sectors, own, t_ns), min_overlap_deg=LIDAR_OVERLAP_DEG)
             if report.sectors is not None else np.full(N_SECTORS, np.inf))
    seen = np.full(N_SECTORS, report.sectors is not None)
    if blind is not None:
        seen &= ~blind
    present = [t for t in report.targets if t.status != "L"]
    body = BodyTargets((), np.empty((0, 2)), np.empty((0, 2)), Arcs.empty())
    if own is not None and present:
        body = body_targets(present, own, t_ns)
    return Picture(t_ns, nearest(lidar, hull_ranges(body), body), seen, body)


OUTLINE_STEP_M = 0.5  # hull outlines sampled this finely for their per-sector distances


def hull_ranges(body: BodyTargets, n: int = N_SECTORS) -> np.ndarray:
    """The distance of each hull per sector, (M, n) (inf where it is not): each hull's
    outline (its rectangle's edges, sampled every ``OUTLINE_STEP_M`` and at least 8 points
    an edge) binned by azimuth, so a long hull seen obliquely reads its own distance in
    every sector it crosses (a quay face 100 m off at the bow and 140 m off 40 deg aside),
    not its nearest point's everywhere; the sector holding the hull's nearest point reads
    that, and a hull the body origin is in reads 0 all round."""
    m = len(body.targets)
    out = np.full((m, n), np.inf)
    if not m:
        return out
    width = 360.0 / n
    near_r = np.hypot(body.nearest[:, 0], body.nearest[:, 1])
    out[near_r < 1e-6] = 0.0
    u, half = body.axis, body.half
    v = np.column_stack([-u[:, 1], u[:, 0]])
    corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]], np.float64)
    k = int(np.maximum(8, np.ceil(2.0 * half.max(axis=1) / OUTLINE_STEP_M)).max())
    f = np.linspace(0.0, 1.0, k)[:, None]
    pts, owner = [body.nearest], [np.arange(m)]
    for e in range(4):
        a = (body.centre + corners[e, 0] * half[:, :1] * u + corners[e, 1] * half[:, 1:] * v)
        b = (body.centre + corners[e + 1, 0] * half[:, :1] * u
             + corners[e + 1, 1] * half[:, 1:] * v)
        pts.append((a[None] + f[:, :, None] * (b - a)[None]).reshape(-1, 2))
        owner.append(np.tile(np.arange(m), k))
    p, who = np.concatenate(pts), np.concatenate(owner)
    r = np.hypot(p[:, 0], p[:, 1])
    j = np.floor((np.degrees(np.arctan2(p[:, 1], p[:, 0])) + width / 2) / width).astype(
        np.int64) % n
    np.minimum.at(out, (who, j), r)
    return out


STILL_MPS = 0.5  # a track slower than this is taken where the LiDAR sees it
LIDAR_AGREES_M = 3.0  # a LiDAR reading this far either side of a still hull is that hull


def nearest(lidar: np.ndarray, hulls: np.ndarray, body: BodyTargets) -> np.ndarray:
    """The nearest obstacle per sector from the LiDAR and the hulls. A moving track's hull
    counts as it is (the LiDAR's points are the world of the tick; the track moves it to
    now). A still one (a quay, a buoy, a moored boat) yields to the LiDAR where the LiDAR
    sees its hull: a track's rectangle stands on the centre of the part of the hull the
    sensors saw, nearer the sensor than the real one, and a quay's face is where its points
    are; it counts where the LiDAR missed it this scan or sees only what lies behind it."""
    if not len(body.targets):
        return lidar.copy()
    still = np.array([t.speed_mps < STILL_MPS for t in body.targets])
    moving = hulls[~still].min(axis=0, initial=np.inf)
    # how far behind its rectangle's near side a still hull's real face may lie: its beam
    depth = 2.0 * body.half[still].min(axis=1, initial=np.inf)[:, None]
    sh = hulls[still]
    agrees = (lidar[None, :] >= sh - LIDAR_AGREES_M) & (lidar[None, :] <= sh + depth
                                                        + LIDAR_AGREES_M)
    still_r = np.where(agrees, lidar[None, :], sh).min(axis=0, initial=np.inf)
    return np.minimum(np.minimum(lidar, moving), still_r)


def distances_cm(ranges_m: np.ndarray, seen: np.ndarray, min_m: float, max_m: float
                 ) -> np.ndarray:
    """OBSTACLE_DISTANCE's 72 uint16: an obstacle within ``max_m`` in cm (rounded down,
    at least ``min_m``: nearer than the sensor's minimum is still an obstacle),
    ``max_m + 1 cm`` where a seen sector has none, 65535 where a sector is not seen."""
    if not 0.0 < min_m < max_m <= MAX_RANGE_M:
        raise ValueError(f"need 0 < min_m < max_m <= {MAX_RANGE_M}: {min_m}, {max_m}")
    lo, hi = round(min_m * 100), round(max_m * 100)
    r = np.asarray(ranges_m, np.float64)
    hit = np.isfinite(r) & (r <= max_m)
    cm = np.clip(np.floor(np.where(hit, r, 0.0) * 100.0), lo, hi)
    out = np.where(hit, cm, np.where(seen, hi + 1, UNKNOWN_CM))
    return out.astype(np.uint16)


class Encoder:
    """MAVLink 2 frames of one component (its sequence numbers; no I/O)."""

    def __init__(self, system_id: int = 1, component_id: int = 196,
                 sensor_type: int = mavlink.MAV_DISTANCE_SENSOR_LASER,
                 min_m: float = 0.5, max_m: float = 200.0) -> None:
        if not 0.0 < min_m < max_m <= MAX_RANGE_M:
            raise ValueError(f"need 0 < min_m < max_m <= {MAX_RANGE_M}: {min_m}, {max_m}")
        self.mav = mavlink.MAVLink(None, system_id, component_id)
        self.sensor_type = sensor_type
        self.min_m, self.max_m = min_m, max_m

    def _pack(self, msg: mavlink.MAVLink_message) -> bytes:
        return bytes(msg.pack(self.mav))

    def heartbeat(self, state: int = mavlink.MAV_STATE_ACTIVE) -> bytes:
        return self._pack(self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, state))

    def obstacle_distance(self, pic: Picture) -> bytes:
        """The whole 360 deg in one message, stamped with the picture's UNIX time (us)."""
        d = distances_cm(pic.ranges_m, pic.seen, self.min_m, self.max_m)
        return self._pack(self.mav.obstacle_distance_encode(
            pic.t_ns // 1000, self.sensor_type, d.tolist(), round(SECTOR_DEG),
            round(self.min_m * 100), round(self.max_m * 100), SECTOR_DEG, 0.0,
            FRAME_BODY_FRD))

    def obstacles_3d(self, pic: Picture, time_boot_ms: int, limit: int) -> list[bytes]:
        """One OBSTACLE_DISTANCE_3D per target of the picture within the sensor range, nearest
        first, at most ``limit``: its hull point nearest the vessel (body FRD, z 0: at the
        body origin's height, on the water), all with one ``time_boot_ms``."""
        body = pic.targets
        if limit <= 0 or not body.targets:
            return []
        r = np.hypot(body.nearest[:, 0], body.nearest[:, 1])
        order = [i for i in np.argsort(r, kind="stable") if self.min_m <= r[i] <= self.max_m]
        stamp = int(time_boot_ms) & 0xFFFFFFFF
        return [self._pack(self.mav.obstacle_distance_3d_encode(
            stamp, self.sensor_type, FRAME_BODY_FRD, body.targets[i].track_id % 0xFFFF,
            float(body.nearest[i, 0]), float(body.nearest[i, 1]), 0.0, self.min_m, self.max_m))
            for i in order[:limit]]
