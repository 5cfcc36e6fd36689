"""The scenario world: own-ship track and motion, targets built from simple solids, truth.

Kinematics run in a local tangent plane (NED, metres) around ``origin``, the own ship's
position at t = 0; positions are turned into WGS84 through ECEF, exact for points of that
plane (centimetres over many kilometres). Times are UTC integer nanoseconds; scenario time
zero is ``World.start_ns``.

A target holds its ``course_deg`` and ``speed_mps`` unless it has ``manoeuvres``: segments from
a start time, each either a turn at a constant rate for a while (a coordinated-turn arc: the
hull points along its track, no drift) or a linear speed change to a new speed on a straight
line. A segment does one or the other, never both: each then integrates exactly in closed form
(sin/cos on an arc, quadratic on a line), and a turn that also slows is two segments, one
after the other. :meth:`World.target_ned`, :meth:`World.target_course` and
:meth:`World.target_velocity` are the one source every renderer and the truth take them from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from edge.config import Mount
from simulators.raycast import Scene
from simulators.sea import Sea, SeaComponents, discretise, hull_average, wave_sum

NS = 1_000_000_000
_A = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)
TargetClass = Literal["motor_boat", "sailing_boat", "ship", "buoy", "quay"]


# --- WGS84 (kept local: the simulator must not lean on the code it tests) ---------------------

def geodetic_to_ecef(lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike,
                     h_m: npt.ArrayLike = 0.0) -> np.ndarray:
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = _A / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
    h = np.asarray(h_m, dtype=np.float64)
    return np.stack(np.broadcast_arrays((n + h) * np.cos(lat) * np.cos(lon),
                                        (n + h) * np.cos(lat) * np.sin(lon),
                                        (n * (1.0 - _E2) + h) * np.sin(lat)), axis=-1)


def ecef_to_geodetic(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Iterated latitude (converges to micrometres in 5 steps near the surface)."""
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - _E2))
    for _ in range(5):
        n = _A / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - _E2 * n / (n + h)))
    n = _A / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
    return np.degrees(lat), np.degrees(np.arctan2(y, x)), p / np.cos(lat) - n


class LocalFrame:
    """NED tangent plane at (lat0, lon0, h0) <-> WGS84."""

    def __init__(self, lat0: float, lon0: float, h0: float = 0.0) -> None:
        self.lat0, self.lon0, self.h0 = lat0, lon0, h0
        la, lo = math.radians(lat0), math.radians(lon0)
        self._rot = np.array([  # rows: N, E, D unit vectors in ECEF
            [-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)],
            [-math.sin(lo), math.cos(lo), 0.0],
            [-math.cos(la) * math.cos(lo), -math.cos(la) * math.sin(lo), -math.sin(la)]])
        self._ecef0 = geodetic_to_ecef(lat0, lon0, h0)

    def ned_to_geodetic(self, ned: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ecef = self._ecef0 + np.asarray(ned, dtype=np.float64) @ self._rot
        return ecef_to_geodetic(ecef)

    def geodetic_to_ned(self, lat: npt.ArrayLike, lon: npt.ArrayLike,
                        h: npt.ArrayLike = 0.0) -> np.ndarray:
        return (geodetic_to_ecef(lat, lon, h) - self._ecef0) @ self._rot.T


# --- scenario models ---------------------------------------------------------------------------

class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Origin(_Strict):
    lat: float = Field(ge=-89.0, le=89.0)
    lon: float = Field(ge=-180.0, le=180.0)
    alt: float = Field(0.0, description="ellipsoidal height of the sea surface (m)")


class Waves(_Strict):
    """A regular sinusoidal motion (exact: the deskew tests lean on it); adds to ``sea``."""

    roll_amp_deg: float = Field(0.0, ge=0, le=30)
    pitch_amp_deg: float = Field(0.0, ge=0, le=20)
    heave_amp_m: float = Field(0.0, ge=0, le=5)
    period_s: float = Field(6.0, gt=0)


class OwnShip(_Strict):
    heading_deg: float = 0.0
    speed_mps: float = Field(0.0, ge=0, le=30)
    turn_rate_deg_s: float = Field(0.0, ge=-10, le=10)
    waves: Waves = Waves()


class NorthEast(_Strict):
    north: float
    east: float


class RangeBearing(_Strict):
    range: float = Field(gt=0)
    bearing_deg: float = Field(description="true bearing from own ship at t=0, clockwise")


class Size(_Strict):
    length: float = Field(gt=0)
    width: float = Field(gt=0)
    height: float = Field(gt=0, description="highest point above the waterline")


DEFAULT_SIZE: dict[str, tuple[float, float, float]] = {
    "motor_boat": (8.0, 3.0, 2.8), "sailing_boat": (10.0, 3.2, 14.0),
    "ship": (60.0, 12.0, 16.0), "buoy": (1.6, 1.6, 2.5), "quay": (80.0, 10.0, 1.6)}
# % of a Lambertian target, 101-255 retro-reflective (simulators.lidar_physics): white GRP
# gelcoat, a dark steel hull, harbour concrete, a buoy's retro-reflective tape.
DEFAULT_REFLECTIVITY = {"motor_boat": 70.0, "sailing_boat": 70.0, "ship": 15.0,
                        "buoy": 150.0, "quay": 30.0}
Surface = Literal["matte", "dark", "wet"]


class AisTransponder(_Strict):
    """An AIS transponder on a target (``simulators.ais_transponder`` transmits for it).

    The antenna (the position it reports) sits ``antenna_x`` forward of the hull centre and
    ``antenna_y`` to starboard; the static report gives the dimensions from it."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    mmsi: int = Field(ge=1, le=999_999_999)
    name: str = Field("", max_length=20)
    cls: Literal["A", "B"] = Field("A", alias="class", description="A: type 1 + 5; B: 18 + 24")
    ship_type: int | None = Field(None, ge=0, le=99, description="default by target class: "
                                  "37 pleasure craft, 36 sailing, 70 cargo")
    nav_status: int | None = Field(None, ge=0, le=15, description="class A; default 0 (under "
                                   "way using engine), 1 (at anchor) when still")
    callsign: str = Field("", max_length=7)
    antenna_x: float = 0.0
    antenna_y: float = 0.0


class Manoeuvre(_Strict):
    """One segment of a target's manoeuvre plan, starting ``at_s`` seconds into the scenario.

    A turn: ``turn_rate_deg_s`` (positive to starboard: the course grows) for ``duration_s``,
    at the speed the target has. Or a speed change: to ``speed_mps`` at ``accel_mps2``
    (speeding up or slowing down), on the course it has; it lasts |change| / ``accel_mps2``.
    Between and after segments the target holds its course and speed."""

    at_s: float = Field(ge=0, le=86400, description="start, seconds after the scenario start")
    turn_rate_deg_s: float | None = Field(None, ge=-20, le=20, description=(
        "a turn: degrees per second, positive to starboard"))
    duration_s: float | None = Field(None, gt=0, le=3600, description="how long the turn lasts")
    speed_mps: float | None = Field(None, ge=0, le=40, description="a speed change: the new speed")
    accel_mps2: float = Field(0.5, gt=0, le=5, description="how fast the speed changes")

    @model_validator(mode="after")
    def _turn_or_speed(self) -> Manoeuvre:
        turn, speed = self.turn_rate_deg_s is not None, self.speed_mps is not None
        if turn == speed:
            raise ValueError("a manoeuvre is a turn (turn_rate_deg_s with duration_s) or a "
                             "speed change (speed_mps, accel_mps2): give exactly one of "
                             "turn_rate_deg_s and speed_mps (two segments turn and change "
                             "speed one after the other)")
        if turn and self.turn_rate_deg_s == 0:
            raise ValueError("turn_rate_deg_s must not be 0 (a target holds its course "
                             "between manoeuvres)")
        if turn and self.duration_s is None:
            raise ValueError("a turn needs duration_s")
        if turn and "accel_mps2" in self.model_fields_set:
            raise ValueError("accel_mps2 belongs to a speed change (speed_mps), not a turn")
        if speed and self.duration_s is not None:
            raise ValueError("duration_s belongs to a turn: a speed change lasts "
                             "|speed_mps - speed before| / accel_mps2")
        return self


def _segments(plan: list[Manoeuvre], speed_mps: float) -> list[tuple[float, float, float, float]]:
    """(start s, end s, turn rate deg/s, signed accel m/s^2) per segment, checked: in time
    order, none starting before the one before ends, every speed change changing the speed."""
    out: list[tuple[float, float, float, float]] = []
    end, v = -math.inf, speed_mps
    for i, m in enumerate(plan):
        if m.at_s < end:
            raise ValueError(f"manoeuvres[{i}].at_s: {m.at_s:g} s is before manoeuvre {i - 1} "
                             f"ends ({end:g} s); list them in time order, none overlapping")
        if m.turn_rate_deg_s is not None:
            assert m.duration_s is not None
            out.append((m.at_s, m.at_s + m.duration_s, m.turn_rate_deg_s, 0.0))
        else:
            assert m.speed_mps is not None
            dv = m.speed_mps - v
            if dv == 0:
                raise ValueError(f"manoeuvres[{i}].speed_mps: the target already does "
                                 f"{v:g} m/s then")
            out.append((m.at_s, m.at_s + abs(dv) / m.accel_mps2, 0.0,
                        math.copysign(m.accel_mps2, dv)))
            v = m.speed_mps
        end = out[-1][1]
    return out


class TargetSpec(_Strict):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    id: str
    cls: TargetClass = Field(alias="class")
    position: NorthEast | RangeBearing
    course_deg: float = 0.0
    speed_mps: float = Field(0.0, ge=0, le=40)
    size: Size | None = None
    reflectivity: float | None = Field(None, ge=1, le=255, description=(
        "0-100: % of a Lambertian target; 101-255: retro-reflective (the packets' scale)"))
    surface: Surface = Field("matte", description=(
        "matte: Lambertian; dark: dark paint (a fifth of the reflectivity); wet: strong "
        "only near normal incidence"))
    ais: AisTransponder | None = Field(None, description="its AIS transponder; none: dark")
    manoeuvres: list[Manoeuvre] = Field([], description=(
        "turns and speed changes, in time order, none overlapping the one before"))

    @field_validator("manoeuvres")
    @classmethod
    def _plan(cls, v: list[Manoeuvre], info: ValidationInfo) -> list[Manoeuvre]:
        if "speed_mps" in info.data:
            _segments(v, info.data["speed_mps"])
        return v

    @model_validator(mode="after")
    def _static_quay(self) -> TargetSpec:
        if self.cls == "quay" and self.speed_mps != 0:
            raise ValueError("a quay is static: speed_mps must be 0")
        if self.cls in ("quay", "buoy") and self.manoeuvres:
            raise ValueError(f"a {self.cls} does not manoeuvre: drop manoeuvres")
        return self

    def segments(self) -> list[tuple[float, float, float, float]]:
        """The plan as (start s, end s, turn rate deg/s, signed accel m/s^2) per segment."""
        return _segments(self.manoeuvres, self.speed_mps)

    def north_east(self) -> tuple[float, float]:
        p = self.position
        if isinstance(p, NorthEast):
            return p.north, p.east
        b = math.radians(p.bearing_deg)
        return p.range * math.cos(b), p.range * math.sin(b)

    def dims(self) -> tuple[float, float, float]:
        s = self.size
        return (s.length, s.width, s.height) if s else DEFAULT_SIZE[self.cls]


def _low_high(cls: type, v: tuple[float, float]) -> tuple[float, float]:
    if not 0 <= v[0] <= v[1] <= 255:
        raise ValueError("intensity must be [low, high] with 0 <= low <= high <= 255")
    return v


class Water(_Strict):
    """Sea-surface returns; the ``wave_*`` keys are a single regular wave, used when the
    scenario has no ``sea:`` section (with one, the sea's spectrum is the surface)."""

    return_probability: float = Field(0.5, ge=0, le=1, description="at steep incidence")
    falloff: float = Field(1.5, ge=0, description="p = return_probability * sin(grazing)**falloff")
    intensity: tuple[float, float] = (1.0, 8.0)
    wave_height_m: float = Field(0.3, ge=0, description="crest to trough")
    wavelength_m: float = Field(25.0, gt=0)
    wave_direction_deg: float = 0.0

    _intensity = field_validator("intensity")(_low_high)


class Spray(_Strict):
    """Droplets over the sea within ``radius_m`` (horizontal) of the sensor and ``height_m``
    of the surface: weak returns in front of whatever the ray would hit."""

    points_per_frame: int = Field(40, ge=0)
    radius_m: float = Field(10.0, gt=0)
    height_m: float = Field(0.8, gt=0)
    intensity: tuple[float, float] = (1.0, 8.0)
    _intensity = field_validator("intensity")(_low_high)


class DeviceBlock(BaseModel):
    """A simulated device: catalog name, where it sends, its mount; its options inline."""

    model_config = ConfigDict(extra="allow", frozen=True)

    sim: str
    target: str | None = None
    mount: Mount = Mount()
    name: str | None = None


class Scenario(_Strict):
    start_time: datetime | None = None
    duration_s: float | None = Field(None, gt=0)
    seed: int = 0
    origin: Origin
    own_ship: OwnShip = OwnShip()
    targets: list[TargetSpec] = []
    water: Water = Water()
    sea: Sea | None = None
    spray: Spray = Spray()
    visibility_m: float | None = Field(None, gt=0, description=(
        "meteorological visibility in fog (LiDAR extinction 3.912 / visibility); None: clear"))
    devices: list[DeviceBlock] = []

    @model_validator(mode="after")
    def _unique_ids(self) -> Scenario:
        ids = [t.id for t in self.targets]
        if len(ids) != len(set(ids)):
            raise ValueError(f"target ids must be unique, got {ids}")
        mmsis = [t.ais.mmsi for t in self.targets if t.ais is not None]
        if len(mmsis) != len(set(mmsis)):
            raise ValueError(f"AIS MMSIs must be unique, got {mmsis}")
        return self

    @model_validator(mode="after")
    def _one_surface(self) -> Scenario:
        both = {"wave_height_m", "wavelength_m", "wave_direction_deg"} & self.water.model_fields_set
        if self.sea is not None and both:
            raise ValueError(f"the sea section is the surface: drop water.{sorted(both)[0]} "
                             "(water.wave_* is the single regular wave of a scenario without sea)")
        return self

    def start_ns(self) -> int | None:
        if self.start_time is None:
            return None
        st = self.start_time
        st = st.replace(tzinfo=timezone.utc) if st.tzinfo is None else st.astimezone(timezone.utc)
        return round(st.timestamp() * 1e6) * 1000  # whole microseconds, like the devices


# --- shapes ------------------------------------------------------------------------------------

# A part in the target frame (x along course, y to starboard, z down, origin at the waterline
# centre). ("box", cx, cy, z_top, z_bottom, length, width) or ("cyl", cx, cy, z_top, z_bottom, r).
Part = tuple[str, float, float, float, float, float, float]


def shape(cls: str, length: float, width: float, height: float) -> list[Part]:
    """Each class as a handful of boxes and vertical cylinders."""
    L, W, H = length, width, height
    if cls == "motor_boat":
        f = 0.4 * H
        return [("box", 0.0, 0.0, -f, 0.5, L, W),
                ("box", -0.1 * L, 0.0, -H, -f, 0.4 * L, 0.8 * W)]
    if cls == "sailing_boat":
        f = min(1.2, 0.3 * H)
        mast_x = 0.1 * L
        return [("box", 0.0, 0.0, -f, 0.6, L, W),
                ("cyl", mast_x, 0.0, -H, -f, max(0.06, 0.012 * L), 0.0),
                ("box", mast_x - 0.2 * L, 0.0, -0.92 * H, -(f + 1.0), 0.38 * L, 0.06)]
    if cls == "ship":
        f = 0.35 * H
        return [("box", 0.0, 0.0, -f, 3.0, L, W),
                ("box", -0.3 * L, 0.0, -H, -f, 0.2 * L, 0.9 * W)]
    if cls == "buoy":
        return [("cyl", 0.0, 0.0, -H, 0.5, 0.5 * W, 0.0)]
    if cls == "quay":
        return [("box", 0.0, 0.0, -H, 2.0, L, W)]
    raise ValueError(f"unknown target class {cls!r}")


def _follow(cls: str, length: float, k: np.ndarray) -> np.ndarray:
    """How much of each wave component a target heaves with: a buoy all of it, a hull the
    part its length averages, a quay none. Heave only: the solids are yawed boxes and upright
    cylinders, so targets do not tilt."""
    if cls == "buoy":
        return np.ones_like(k)
    if cls == "quay":
        return np.zeros_like(k)
    return hull_average(k, length)


# --- target kinematics -------------------------------------------------------------------------

_CRUISE, _TURN, _SPEED = 0, 1, 2  # phase kinds: straight at constant speed, arc, speed change


def _motion(dt: np.ndarray, kind: np.ndarray, pn: np.ndarray, pe: np.ndarray,
            c_deg: np.ndarray, v: np.ndarray, w_deg: np.ndarray, a: np.ndarray,
            vn: np.ndarray, ve: np.ndarray) -> tuple[np.ndarray, ...]:
    """Closed-form state ``dt`` s into a phase that starts at (pn, pe) on course ``c_deg``
    at speed ``v``: (north, east, course deg, speed, v_north, v_east). A cruise moves by its
    velocity (vn, ve) times dt (exactly the constant-velocity formula); an arc at turn rate
    ``w_deg`` has radius v / w; a speed change at ``a`` covers v dt + a dt^2 / 2."""
    turn, cruise = kind == _TURN, kind == _CRUISE
    course = c_deg + w_deg * dt
    speed = v + a * dt
    c0, c1 = np.radians(c_deg), np.radians(course)
    r = v / np.radians(np.where(turn, w_deg, 1.0))
    s = v * dt + 0.5 * a * dt * dt
    dn = np.where(turn, r * (np.sin(c1) - np.sin(c0)), s * np.cos(c0))
    de = np.where(turn, r * (np.cos(c0) - np.cos(c1)), s * np.sin(c0))
    return (np.where(cruise, pn + vn * dt, pn + dn), np.where(cruise, pe + ve * dt, pe + de),
            course, speed, np.where(cruise, vn, speed * np.cos(c1)),
            np.where(cruise, ve, speed * np.sin(c1)))


# --- the world ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class ShipPose:
    t_ns: int
    ned: np.ndarray  # (3,) body origin in the tangent plane
    lat: float
    lon: float
    alt: float
    heading_rad: float
    roll_rad: float
    pitch_rad: float
    heave_m: float
    sog_mps: float
    cog_rad: float


def attitude_matrix(heading: npt.ArrayLike, pitch: npt.ArrayLike,
                    roll: npt.ArrayLike) -> np.ndarray:
    """Body FRD -> NED, (..., 3, 3); the vectorised form of edge.geo.rotation_zyx."""
    cy, sy = np.cos(heading), np.sin(heading)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    m = np.stack(np.broadcast_arrays(
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr), axis=-1)
    return m.reshape(m.shape[:-1] + (3, 3))


class World:
    """Scenario kinematics and ground truth at any UTC time (ns)."""

    def __init__(self, scenario: Scenario, start_ns: int) -> None:
        self.scenario = scenario
        self.start_ns = int(start_ns)
        o = scenario.origin
        self.frame = LocalFrame(o.lat, o.lon, o.alt)
        self.targets = scenario.targets
        self._t0 = np.array([t.north_east() for t in self.targets]).reshape(-1, 2)
        crs = np.radians([t.course_deg for t in self.targets])
        spd = np.array([t.speed_mps for t in self.targets], dtype=np.float64)
        self._tvel = np.stack([spd * np.cos(crs), spd * np.sin(crs)], axis=-1).reshape(-1, 2)
        self._course0 = np.array([t.course_deg for t in self.targets], dtype=np.float64)
        self._speed0 = spd
        self._manoeuvring = any(t.manoeuvres for t in self.targets)
        if self._manoeuvring:
            self._phases()
        self._parts = [shape(t.cls, *t.dims()) for t in self.targets]
        self.sea: SeaComponents | None = (None if scenario.sea is None else
                                          discretise(scenario.sea, scenario.seed))
        if self.sea is not None:
            sea = scenario.sea
            assert sea is not None
            self._own_heave_amp = self.sea.amp * hull_average(self.sea.k, sea.hull_length_m)
            self._bob_amp = np.array([self.sea.amp * _follow(t.cls, t.dims()[0], self.sea.k)
                                      for t in self.targets]).reshape(-1, self.sea.amp.size)

    def seconds(self, t_ns: npt.ArrayLike) -> np.ndarray:
        return (np.asarray(t_ns, dtype=np.int64) - self.start_ns) / NS

    # own ship
    def own_state(self, t_ns: npt.ArrayLike) -> dict[str, np.ndarray]:
        """Vectorised own-ship state: ned (...,3), heading, roll, pitch (rad), heave (m, up)."""
        t = self.seconds(t_ns)
        s = self.scenario.own_ship
        psi0, v = math.radians(s.heading_deg), s.speed_mps
        w = math.radians(s.turn_rate_deg_s)
        psi = psi0 + w * t
        if abs(w) < 1e-12:
            n, e = v * t * math.cos(psi0), v * t * math.sin(psi0)
        else:
            n = v / w * (np.sin(psi) - math.sin(psi0))
            e = v / w * (math.cos(psi0) - np.cos(psi))
        wv = s.waves
        ph = 2 * math.pi * t / wv.period_s
        heave = wv.heave_amp_m * np.sin(ph + 1.0)
        roll = np.radians(wv.roll_amp_deg) * np.sin(ph)
        pitch = np.radians(wv.pitch_amp_deg) * np.sin(ph + math.pi / 2)
        sea = self.sea
        if sea is not None:
            nn, ee = np.broadcast_arrays(n, e)
            heave = heave + wave_sum(self._own_heave_amp, sea.kn, sea.ke, sea.omega, sea.phase,
                                     nn, ee, t)
            zero = np.zeros_like(sea.omega)
            roll = roll + wave_sum(sea.roll_amp, zero, zero, sea.omega, sea.roll_phase, 0.0,
                                   0.0, t)
            pitch = pitch + wave_sum(sea.pitch_amp, zero, zero, sea.omega, sea.pitch_phase,
                                     0.0, 0.0, t)
        ned = np.stack(np.broadcast_arrays(n, e, -heave), axis=-1)
        return {"ned": ned, "heading": np.mod(psi, 2 * math.pi),
                "roll": roll, "pitch": pitch, "heave": heave}

    def own_pose(self, t_ns: int) -> ShipPose:
        st = self.own_state(t_ns)
        lat, lon, h = self.frame.ned_to_geodetic(st["ned"])
        s = self.scenario.own_ship
        return ShipPose(int(t_ns), st["ned"], float(lat), float(lon), float(h),
                        float(st["heading"]), float(st["roll"]), float(st["pitch"]),
                        float(st["heave"]), s.speed_mps, float(st["heading"]))

    def point_ned(self, t_ns: npt.ArrayLike, lever: npt.ArrayLike) -> np.ndarray:
        """NED position of a point fixed on the vessel (body FRD ``lever``) at ``t_ns``."""
        st = self.own_state(t_ns)
        r = attitude_matrix(st["heading"], st["pitch"], st["roll"])
        return st["ned"] + r @ np.asarray(lever, dtype=np.float64)

    # targets
    def _phases(self) -> None:
        """Each target's plan as a table of phases (n targets, P phases, padded): start time,
        kind and the state at the start, each phase's start state the end of the one before
        (closed form, so the table is exact). Phase 0 is the spec's course and speed, from
        minus infinity: before its first manoeuvre a target is where it was without one."""
        rows: list[list[tuple[float, ...]]] = []
        for i, t in enumerate(self.targets):
            n0, e0 = self._t0[i]
            vn0, ve0 = self._tvel[i]
            row: list[tuple[float, ...]] = [
                (0.0, _CRUISE, n0, e0, t.course_deg, t.speed_mps, 0.0, 0.0, vn0, ve0)]
            for start, end, w, a in t.segments():
                for t_from, kind, ww, aa in ((start, _TURN if w else _SPEED, w, a),
                                             (end, _CRUISE, 0.0, 0.0)):
                    t_prev, *prev = row[-1]
                    n, e, c, v, vn, ve = (float(x) for x in _motion(
                        np.asarray(t_from - t_prev), *(np.asarray(x) for x in prev)))
                    row.append((t_from, kind, n, e, c, v, ww, aa, vn, ve))
            rows.append(row)
        width = max(len(r) for r in rows)
        table = np.zeros((len(rows), width, 10))
        for i, row in enumerate(rows):
            table[i, :len(row)] = row
            table[i, len(row):, 0] = np.inf  # padding: never reached
        self._ph = table
        self._ph_from = table[:, :, 0].copy()
        self._ph_from[:, 0] = -np.inf

    def _kinematics(self, t_ns: npt.ArrayLike) -> tuple[np.ndarray, ...]:
        """(north, east, course deg, speed, v_north, v_east, turn rate deg/s), each
        (..., n_targets), at ``t_ns``."""
        t = self.seconds(t_ns)[..., None]
        nt = len(self.targets)
        if not self._manoeuvring:
            shape = t.shape[:-1] + (nt,)
            pos = self.target_ned(t_ns)
            vel = np.broadcast_to(self._tvel, shape + (2,))
            return (pos[..., 0], pos[..., 1], np.broadcast_to(self._course0, shape),
                    np.broadcast_to(self._speed0, shape), vel[..., 0], vel[..., 1],
                    np.zeros(shape))
        j = np.sum(t[..., None] >= self._ph_from, axis=-1) - 1
        ph = self._ph[np.arange(nt), j]  # (..., n, 10)
        kind = ph[..., 1].astype(np.int64)
        out = _motion(t - ph[..., 0], kind, *np.moveaxis(ph[..., 2:], -1, 0))
        return (*out, ph[..., 6])

    def target_ned(self, t_ns: npt.ArrayLike) -> np.ndarray:
        """(..., n_targets, 2) north/east of every target's waterline centre."""
        if not self._manoeuvring:
            t = self.seconds(t_ns)[..., None, None]
            return self._t0 + self._tvel * t
        n, e, *_ = self._kinematics(t_ns)
        return np.stack([n, e], axis=-1)

    def target_course_deg(self, t_ns: npt.ArrayLike) -> np.ndarray:
        """(..., n_targets) course over ground in degrees, not wrapped: the spec's course
        plus the turns so far (the hull points along it)."""
        return np.asarray(self._kinematics(t_ns)[2])

    def target_course(self, t_ns: npt.ArrayLike) -> np.ndarray:
        """(..., n_targets) course over ground (rad, not wrapped)."""
        return np.radians(self.target_course_deg(t_ns))

    def target_speed(self, t_ns: npt.ArrayLike) -> np.ndarray:
        """(..., n_targets) speed over ground (m/s)."""
        return np.asarray(self._kinematics(t_ns)[3])

    def target_velocity(self, t_ns: npt.ArrayLike) -> np.ndarray:
        """(..., n_targets, 2) north/east velocity (m/s)."""
        k = self._kinematics(t_ns)
        return np.stack([k[4], k[5]], axis=-1)

    def target_turn_rate(self, t_ns: npt.ArrayLike) -> np.ndarray:
        """(..., n_targets) rate of turn (rad/s, positive to starboard)."""
        return np.radians(self._kinematics(t_ns)[6])

    def target_heave(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(n_targets,) heave (m, up) of every target's waterline centre and its rate (m/s):
        the sea at the target, as much of it as the target follows (``_follow``). Zero
        without a ``sea:`` section."""
        nt = len(self.targets)
        if self.sea is None or nt == 0:
            return np.zeros(nt), np.zeros(nt)
        sea, t = self.sea, float(self.seconds(t_ns))
        pos, vel = self.target_ned(t_ns), self.target_velocity(t_ns)
        arg = pos[:, :1] * sea.kn + pos[:, 1:] * sea.ke - sea.omega * t + sea.phase
        k_dot_v = vel[:, :1] * sea.kn + vel[:, 1:] * sea.ke
        heave = np.sum(self._bob_amp * np.sin(arg), axis=1)
        rate = np.sum(self._bob_amp * np.cos(arg) * (k_dot_v - sea.omega), axis=1)
        return heave, rate

    def scene(self, t_ns: int) -> Scene:
        """Every target's solids in NED at ``t_ns``, turned to the course of that instant,
        with their velocities (heave rate as v_d), for the ray caster; the sea surface as the
        sea's components (or the single regular wave of ``water``). In a turn each part moves
        with the hull's velocity plus the turn's (w x r, r from the hull centre to the part);
        the caster translates the solids over a frame and does not turn them (0.6 deg in a
        0.1 s frame at 6 deg/s)."""
        pos = self.target_ned(t_ns)
        _, _, course, _, vn_all, ve_all, turn = self._kinematics(t_ns)
        heave, rate = self.target_heave(t_ns)
        boxes: list[list[float]] = []
        cyls: list[list[float]] = []
        for i, parts in enumerate(self._parts):
            c = math.radians(float(course[i]))
            cc, sc = math.cos(c), math.sin(c)
            vn, ve = float(vn_all[i]), float(ve_all[i])
            omega = math.radians(float(turn[i]))
            vd = -float(rate[i])
            for kind, cx, cy, ztop, zbot, a, b in parts:
                n = pos[i, 0] + cc * cx - sc * cy
                e = pos[i, 1] + sc * cx + cc * cy
                pvn, pve = vn, ve
                if omega:
                    pvn, pve = (vn - omega * (sc * cx + cc * cy),
                                ve + omega * (cc * cx - sc * cy))
                z, hz = (ztop + zbot) / 2 - float(heave[i]), (zbot - ztop) / 2
                if kind == "box":
                    boxes.append([n, e, z, a / 2, b / 2, hz, c, pvn, pve, i, vd])
                else:
                    cyls.append([n, e, z, hz, a, pvn, pve, i, vd])
        boxes_a, cyls_a = np.array(boxes).reshape(-1, 11), np.array(cyls).reshape(-1, 9)
        t_s = float(self.seconds(t_ns))
        if self.sea is not None:
            sea = self.sea
            return Scene.build(boxes_a, cyls_a, t_ref_ns=int(t_ns), water=True,
                               wave_amp=sea.amp, wave_k=np.column_stack([sea.kn, sea.ke]),
                               wave_omega=sea.omega,
                               wave_phase=np.mod(sea.phase - sea.omega * t_s, 2 * math.pi))
        w = self.scenario.water
        k = 2 * math.pi / w.wavelength_m
        wd = math.radians(w.wave_direction_deg)
        omega = math.sqrt(9.81 * k)  # deep-water waves
        return Scene.build(boxes_a, cyls_a, t_ref_ns=int(t_ns), water=True,
                           wave_amp=w.wave_height_m / 2,
                           wave_k=(k * math.cos(wd), k * math.sin(wd)), wave_omega=omega,
                           wave_phase=float(-omega * t_s) % (2 * math.pi))

    def truth_records(self, t_ns: int) -> list[dict[str, Any]]:
        """One dict per target: id, time, WGS84 position, class, where it is from us, and its
        course and speed over ground at that instant."""
        t_ns = int(t_ns)
        pos = self.target_ned(t_ns)
        _, _, course, speed, *_ = self._kinematics(t_ns)
        own = self.own_state(t_ns)["ned"]
        heave, _ = self.target_heave(t_ns)
        lat, lon, _ = self.frame.ned_to_geodetic(np.column_stack([pos, np.zeros(len(pos))]))
        iso = datetime.fromtimestamp(t_ns // NS, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S")
        iso += f".{t_ns % NS // 1000:06d}Z"
        out = []
        for i, t in enumerate(self.targets):
            dn, de = pos[i, 0] - own[0], pos[i, 1] - own[1]
            L, W, H = t.dims()
            out.append({
                "id": t.id, "t_ns": t_ns, "t": iso, "lat": float(lat[i]), "lon": float(lon[i]),
                "class": t.cls, "north_m": float(dn), "east_m": float(de),
                "range_m": float(math.hypot(dn, de)),
                "bearing_deg": float(math.degrees(math.atan2(de, dn)) % 360.0),
                "course_deg": float(course[i]) % 360.0, "speed_mps": float(speed[i]),
                "length_m": L, "width_m": W, "height_m": H, "heave_m": float(heave[i])})
        return out

    def reflectivity(self) -> np.ndarray:
        return np.array([t.reflectivity or DEFAULT_REFLECTIVITY[t.cls] for t in self.targets],
                        dtype=np.float64)

    def surfaces(self) -> np.ndarray:
        """Per target, its surface as an index into ``lidar_physics.SURFACES``."""
        order = ("matte", "dark", "wet")
        return np.array([order.index(t.surface) for t in self.targets], dtype=np.int8)
