"""The data that flows: drivers -> buffers -> scheduler -> fusion -> tracker -> sinks.

Conventions (see DESIGN.md): body frame FRD (x forward, y starboard, z down), local level
frame NED, UTC as integer nanoseconds, SI units inside (metres, seconds, radians), point data
as float32 numpy arrays. Bearings and headings are radians clockwise from north.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]


class TimeQuality(enum.IntEnum):
    """How far a message's time stamp can be trusted (higher is better)."""

    HOST = 0  # host receive time: the sensor clock was missing or implausible
    SENSOR = 1  # the sensor's own clock, plausible but not known to be disciplined
    GNSS = 2  # the sensor's clock is locked to GNSS time (PPS / PTP)


class Frame(str, enum.Enum):
    """Coordinate frame of a point cloud."""

    SENSOR = "sensor"  # the sensor's own FRD frame (driver output)
    BODY = "body"  # vessel body FRD frame (after the mount transform)


@dataclass(frozen=True, eq=False)
class PointCloud:
    """One LiDAR frame (a full rotation).

    ``xyz`` is (N, 3) float32 metres in ``frame``; ``t_ns`` per-point UTC ns; ``intensity``
    the device's reflectivity (0..255 on Hesai, calibrated reflectivity on Ouster);
    ``channel`` the laser index (0-based); ``return_id`` 0 for the first/only listed return,
    1 for the second of a dual-return pair.
    """

    sensor: str
    stamp_ns: int  # frame time: the time of the first point
    xyz: F32
    t_ns: I64
    intensity: F32
    channel: U16
    return_id: U8
    frame: Frame = Frame.SENSOR
    time_quality: TimeQuality = TimeQuality.SENSOR
    frame_id: int = 0
    complete: bool = True  # False when packets were missing

    def __post_init__(self) -> None:
        n = self.xyz.shape[0]
        if self.xyz.shape != (n, 3) or self.xyz.dtype != np.float32:
            raise ValueError(f"xyz must be (N,3) float32, got {self.xyz.shape} {self.xyz.dtype}")
        for name in ("t_ns", "intensity", "channel", "return_id"):
            arr = getattr(self, name)
            if arr.shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def select(self, mask: npt.NDArray[np.bool_] | npt.NDArray[np.intp]) -> PointCloud:
        """A cloud with only the points picked by a boolean mask or index array."""
        return PointCloud(
            sensor=self.sensor,
            stamp_ns=self.stamp_ns,
            xyz=self.xyz[mask],
            t_ns=self.t_ns[mask],
            intensity=self.intensity[mask],
            channel=self.channel[mask],
            return_id=self.return_id[mask],
            frame=self.frame,
            time_quality=self.time_quality,
            frame_id=self.frame_id,
            complete=self.complete,
        )

    def with_xyz(self, xyz: F32, frame: Frame) -> PointCloud:
        """The same points expressed in another frame."""
        return PointCloud(
            sensor=self.sensor,
            stamp_ns=self.stamp_ns,
            xyz=xyz,
            t_ns=self.t_ns,
            intensity=self.intensity,
            channel=self.channel,
            return_id=self.return_id,
            frame=frame,
            time_quality=self.time_quality,
            frame_id=self.frame_id,
            complete=self.complete,
        )


@dataclass(frozen=True)
class GnssFix:
    """A position fix of the GNSS antenna (WGS84)."""

    sensor: str
    t_ns: int
    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0  # height above mean sea level
    quality: int = 1  # GGA fix quality (0 none, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, ...)
    num_sats: int = 0
    hdop: float = float("nan")
    time_quality: TimeQuality = TimeQuality.SENSOR
    geoid_sep_m: float = float("nan")  # geoid above the WGS84 ellipsoid, as the receiver gave it
    diff_age_s: float = float("nan")  # age of the differential corrections (DGPS/RTK)
    diff_station: str = ""  # differential reference station id, as the receiver wrote it


@dataclass(frozen=True)
class Velocity:
    """Speed and course over ground."""

    sensor: str
    t_ns: int
    sog_mps: float
    cog_rad: float  # clockwise from true north
    time_quality: TimeQuality = TimeQuality.SENSOR


AttitudeSource = Literal["ins", "gnss", "compass", "imu", "cog", "unknown"]


@dataclass(frozen=True)
class Attitude:
    """Heading, roll, pitch and their rates of the vessel body frame (FRD), from one source.

    ``heading_rad`` is the true heading, clockwise from north; NaN when the source gives
    none (roll and pitch from an IMU filter). ``None`` for a quantity the source does not
    give. ``source`` says what kind of instrument it is, which the nav state uses to rank
    sources and to judge a heading: "ins" (an INS or autopilot EKF: SBG, ArduPilot), "gnss"
    (dual-antenna GNSS heading: HDT/THS from a GNSS compass), "compass" (magnetic, corrected
    to true), "imu" (roll/pitch from an IMU's gravity vector), "cog" (course over ground
    taken for heading), "unknown". Rates are body rates in rad/s (``yaw_rate_rps`` the rate
    of turn, positive turning to starboard).
    """

    sensor: str
    t_ns: int
    heading_rad: float  # true heading, clockwise from north; NaN when the source has none
    roll_rad: float | None = None
    pitch_rad: float | None = None
    time_quality: TimeQuality = TimeQuality.SENSOR
    roll_rate_rps: float | None = None
    pitch_rate_rps: float | None = None
    yaw_rate_rps: float | None = None
    source: AttitudeSource = "unknown"


@dataclass(frozen=True)
class ImuSample:
    """One inertial measurement in the sensor's own mount (rotate by the mount for the body).

    ``accel_mps2`` is specific force (what an accelerometer reads: level and at rest it is
    (0, 0, -9.81) in FRD, since z points down), ``gyro_rps`` the angular rate, both in the
    sensor frame given as FRD axes by the driver.
    """

    sensor: str
    t_ns: int
    accel_mps2: tuple[float, float, float]
    gyro_rps: tuple[float, float, float]
    time_quality: TimeQuality = TimeQuality.SENSOR


@dataclass(frozen=True)
class PpsEdge:
    """One pulse-per-second edge as the host clock saw it, labelled with the UTC second it
    marks (the NMEA time of that second, or gpsd's ``real_sec``).

    ``host_ns`` is the host clock (CLOCK_REALTIME, ns) at the pulse's assert edge;
    ``utc_ns`` the true UTC time of that edge (a whole second); ``sequence`` the kernel's
    assert count where the source has one (a gap means missed pulses), else -1. The clock
    model (:mod:`edge.timebase`) estimates the host clock's offset and drift from these.
    """

    sensor: str
    host_ns: int
    utc_ns: int
    sequence: int = -1


@dataclass(frozen=True)
class NavState:
    """Own-ship navigation state at one instant, for the vessel reference point (body origin)."""

    t_ns: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    heading_rad: float
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    sog_mps: float = 0.0
    cog_rad: float = 0.0
    valid: bool = True  # the position may be used for absolute (WGS84) outputs
    fix: GnssFix | None = None  # the receiver's fix nearest in time (of the antenna), relayed
    mode: NavMode = "gnss"  # "dead_reckoning" across a GNSS gap
    position_error_m: float = 0.0  # horizontal bound (95 %) on the position, grows in a gap
    heading_source: AttitudeSource = "unknown"  # the kind of source the heading came from
    attitude_sensor: str = ""  # the sensor roll and pitch came from; "" when none (0 assumed)
    roll_rate_rps: float = 0.0
    pitch_rate_rps: float = 0.0
    yaw_rate_rps: float = 0.0  # rate of turn, positive to starboard


NavMode = Literal["gnss", "dead_reckoning"]


@dataclass(frozen=True)
class Detection:
    """One obstacle found in one frame, in the body frame."""

    t_ns: int
    sensor: str
    position: F64  # (3,) best estimate of the obstacle's centre, body FRD metres
    centroid: F64  # (3,) mean of its points
    nearest: F64  # (3,) the point nearest the vessel
    extent: F64  # (3,) length, width, height of its bounding box (m)
    n_points: int
    class_name: str = "unknown"
    class_prob: float = 0.0
    orientation_rad: float = 0.0  # the box's long axis in the body frame (from x, to starboard)
    extremity: F64 | None = None  # PCA-K-Means: the PC1 end nearest the vessel (paper 000)
    # what measured it: "lidar" (LiDAR alone), "fused" (a camera box with LiDAR or stereo
    # depth), "camera" (a camera box alone: bearing from the box, range from the sea)
    source: DetectionSource = "lidar"
    sigma_m: float = 0.0  # 1-sigma horizontal position error where known (0: LiDAR-grade)
    camera: str = ""  # the camera whose box it came from ("" for LiDAR alone)


DetectionSource = Literal["lidar", "fused", "camera"]


@dataclass(frozen=True)
class Target:
    """A tracked obstacle placed in WGS84, ready for the sinks.

    ``t_ns`` is the instant the position describes (the tick's time as the tracker reports
    it; a sink moves it to its send instant with :func:`edge.target_motion.at`);
    ``seen_t_ns`` the time of the latest measurement that updated the track, so
    ``t_ns - seen_t_ns`` is how far it was dead-reckoned. Covariances are north/east,
    (nn, ne, ee), of the filter at ``t_ns``: m^2 for the position, (m/s)^2 for the velocity.
    """

    track_id: int  # stable for the life of the track
    number: int  # 0..99 for NMEA TTM/TLL
    t_ns: int
    lat_deg: float
    lon_deg: float
    range_m: float  # from own ship reference point
    bearing_rad: float  # true, clockwise from north
    course_rad: float = 0.0
    speed_mps: float = 0.0
    class_name: str = "unknown"
    status: str = "T"  # T tracking, Q acquiring, L lost
    n_points: int = 0
    source: DetectionSource = "lidar"  # of its latest detection ("camera": camera-only)
    seen_t_ns: int = 0  # latest measurement (0: not known, taken as t_ns)
    pos_cov: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (nn, ne, ee) m^2
    vel_cov: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (nn, ne, ee) (m/s)^2
    length_m: float = 0.0  # extent along ``orientation_rad`` (true, from north)
    width_m: float = 0.0
    orientation_rad: float = 0.0
    cpa_m: float = math.nan  # closest point of approach with own ship (nan: not known)
    tcpa_s: float = math.nan  # time to it from ``t_ns``, negative once past
    risk: bool = False  # CPA and TCPA within the configured limits
    mmsi: int = 0  # of the AIS report associated with it (0: none)
    ship_name: str = ""  # AIS static name, when associated
    ais: AisState = ""  # "matched", "dark" (an AIS receiver runs, nothing matches), "only"

    @property
    def sigma_pos_m(self) -> float:
        """1-sigma of the position along its worst direction."""
        return _major_sigma(self.pos_cov)

    @property
    def sigma_vel_mps(self) -> float:
        """1-sigma of the velocity along its worst direction."""
        return _major_sigma(self.vel_cov)


AisState = Literal["", "matched", "dark", "only"]


def _major_sigma(cov: tuple[float, float, float]) -> float:
    a, b, c = cov
    half = 0.5 * (a + c)
    return math.sqrt(max(half + math.sqrt(max(0.25 * (a - c) ** 2 + b * b, 0.0)), 0.0))


@dataclass(frozen=True)
class AisVessel:
    """One vessel as an AIS receiver last heard it (decoded by pyais).

    ``t_ns`` is when its latest position report was received (AIS carries only the UTC
    second of the report, ``second``: 60 when not available); ``sentences`` are the raw
    ``!AIVDM`` lines of that position report and of its latest static report, unchanged,
    for sinks that forward AIS as received.
    """

    mmsi: int
    t_ns: int
    lat_deg: float
    lon_deg: float
    sog_mps: float = math.nan  # nan: not available
    cog_rad: float = math.nan  # true; nan: not available
    heading_rad: float = math.nan
    name: str = ""
    ship_type: int = 0
    msg_type: int = 0  # of the position report: 1/2/3 class A, 18/19 class B, 27 long range
    nav_status: int = 15
    second: int = 60
    length_m: float = 0.0
    width_m: float = 0.0
    # where the reported position (the GNSS antenna) sits: metres aft of the bow and to
    # starboard of the port side (to_bow, to_port of the static report); nan: not known
    to_bow_m: float = math.nan
    to_port_m: float = math.nan
    sentences: tuple[str, ...] = ()


@dataclass(frozen=True)
class AisPicture:
    """Every vessel one AIS receiver has heard recently: published whole, so the latest
    picture is all a consumer needs (the bundle carries it as ``extras["ais"][sensor]``)."""

    sensor: str
    t_ns: int
    vessels: tuple[AisVessel, ...] = ()
    time_quality: TimeQuality = TimeQuality.HOST


@dataclass(frozen=True, eq=False)
class SectorRanges:
    """Nearest obstacle around the vessel, body frame: ``ranges_m[j]`` is the nearest
    horizontal distance from the body origin in the sector centred ``j * width_deg``
    clockwise from the bow (inf: nothing seen out to ``max_m``), at ``t_ns``."""

    t_ns: int
    ranges_m: F64
    width_deg: float = 5.0
    min_m: float = 0.5
    max_m: float = 200.0


@dataclass(frozen=True)
class TargetReport:
    """Everything a sink needs for one output cycle."""

    t_ns: int
    own: NavState | None
    targets: tuple[Target, ...] = field(default_factory=tuple)
    level: str = ""  # the strategy level that produced it ("mid", "late", "lidar", "camera")
    ais: tuple[AisVessel, ...] = ()  # AIS vessels no track matched, to forward as heard
    sectors: SectorRanges | None = None  # the LiDAR's nearest obstacle per sector


Encoding = Literal["bgr8", "mono8", "mono16"]


@dataclass(frozen=True, eq=False)
class ImageFrame:
    """One camera image. ``image`` is (H, W, 3) uint8 for bgr8, (H, W) uint8 for mono8,
    (H, W) uint16 for mono16; ``t_ns`` the capture time (UTC ns) judged by ``time_quality``."""

    sensor: str
    t_ns: int
    image: np.ndarray
    encoding: Encoding
    time_quality: TimeQuality = TimeQuality.HOST
    frame_id: int = 0
    radiometric: tuple[float, float] | None = None  # mono16 thermal: (K per count, K at 0)

    def kelvin(self) -> np.ndarray:
        """A radiometric frame's temperatures (float32 K); ValueError for any other frame."""
        if self.radiometric is None:
            raise ValueError(f"{self.sensor}: not a radiometric frame")
        gain, offset = self.radiometric
        return self.image.astype(np.float32) * np.float32(gain) + np.float32(offset)

    def __post_init__(self) -> None:
        want = {"bgr8": (3, np.uint8), "mono8": (2, np.uint8), "mono16": (2, np.uint16)}
        ndim, dtype = want[self.encoding]
        if self.image.ndim != ndim or self.image.dtype != dtype or \
                (ndim == 3 and self.image.shape[2] != 3):
            raise ValueError(f"{self.encoding} image must be {ndim}-D {np.dtype(dtype).name}, "
                             f"got {self.image.shape} {self.image.dtype}")

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


Message = PointCloud | GnssFix | Velocity | Attitude | ImageFrame | ImuSample | PpsEdge


@dataclass(frozen=True)
class Bundle:
    """What one scheduler tick hands the fusion strategy: time-aligned sensor data."""

    t_ns: int  # the master frame's time
    clouds: dict[str, PointCloud]  # LiDAR frames in their sensor frames, by sensor name
    nav: NavState | None  # own ship at t_ns, when known
    missing: tuple[str, ...] = ()  # sensors expected but absent or stale this tick
    # camera images nearest t_ns within the sync tolerance, by stream ("cam", "stereo/left")
    images: dict[str, ImageFrame] = field(default_factory=dict)
    # own-ship poses at any instants, for motion compensation: None without a nav state
    poses: PoseFn | None = None
    # registered message kinds routed "bundle": {kind name: {sensor: its latest message}}
    extras: dict[str, dict[str, Any]] = field(default_factory=dict)


PoseFn = Callable[[I64], tuple[F64, F64]]
"""``poses(t_ns)`` for (K,) UTC ns: ((K, 3, 3) body FRD -> NED rotations, (K, 3) body-origin
NED positions in metres about an origin fixed for that one call)."""



# -- message kinds from plugins ---------------------------------------------------------------

KindRoute = Literal["bundle", "nav", "ignore"]
NavMessage = GnssFix | Velocity | Attitude
BUILTIN_KINDS: tuple[type, ...] = (PointCloud, GnssFix, Velocity, Attitude, ImageFrame,
                                   ImuSample, PpsEdge)


@dataclass(frozen=True)
class MessageKind:
    """How the daemon routes a message class that a plugin brought (see register_kind)."""

    cls: type
    name: str
    route: KindRoute
    to_nav: Callable[[Any], Iterable[NavMessage]] | None = None


_KINDS: dict[type, MessageKind] = {}


def register_kind(cls: type, route: KindRoute = "bundle", *, name: str | None = None,
                  to_nav: Callable[[Any], Iterable[NavMessage]] | None = None) -> type:
    """Tell the daemon what to do with a message class that is not one of edge's own.

    A third-party driver publishes its own dataclass (it needs ``sensor`` and ``t_ns``) and
    registers it once, at import. ``route``:

    - ``"bundle"``: the latest message of the kind from each sensor rides in every bundle,
      ``bundle.extras[name][sensor]``, for the strategies (``name`` defaults to the class
      name);
    - ``"nav"``: ``to_nav(msg)`` turns it into GnssFix / Velocity / Attitude messages that go
      into the nav state like a built-in driver's;
    - ``"ignore"``: accepted and counted (recorded, replayed, not routed).

    Returns ``cls``, so it also works as ``@functools.partial(register_kind, route=...)``.
    Registering the same class again with the same settings is a no-op; anything else that
    clashes raises ValueError.
    """
    if not isinstance(cls, type):
        raise TypeError(f"register_kind wants a class, got {cls!r}")
    if issubclass(cls, BUILTIN_KINDS):
        raise ValueError(f"{cls.__name__} is one of edge's own messages; they route themselves")
    if route not in ("bundle", "nav", "ignore"):
        raise ValueError(f"route must be 'bundle', 'nav' or 'ignore', got {route!r}")
    if route == "nav" and not callable(to_nav):
        raise ValueError(f"route 'nav' for {cls.__name__} needs a to_nav(msg) function")
    kind = MessageKind(cls, name or cls.__name__, route, to_nav)
    old = _KINDS.get(cls)
    if old is not None and old != kind:
        raise ValueError(f"{cls.__name__} is already registered as {old}")
    clash = next((k for k in _KINDS.values() if k.name == kind.name and k.cls is not cls), None)
    if clash is not None:
        raise ValueError(f"kind name {kind.name!r} is taken by {clash.cls.__module__}."
                         f"{clash.cls.__qualname__}")
    _KINDS[cls] = kind
    return cls


def unregister_kind(cls: type) -> None:
    """Forget a registration (tests, plugin unload)."""
    _KINDS.pop(cls, None)


def kind_of(msg: object) -> MessageKind | None:
    """The registration of ``msg``'s class (or of its nearest registered base class)."""
    for klass in type(msg).__mro__:
        kind = _KINDS.get(klass)
        if kind is not None:
            return kind
    return None


# AIS pictures ride in every bundle (the latest from each receiver): the pipeline matches
# them with the tracks after tracking.
register_kind(AisPicture, "bundle", name="ais")
