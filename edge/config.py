"""Pydantic models of the whole configuration file, validated before anything starts.

Validation runs in two passes: the core sections first, then each sensor, strategy and sink
block against the options model its plugin registered. Every problem from both passes is
collected into one :class:`edge.errors.ConfigError`, each naming its key path
(``sensors.lidar_bow.listen``), the bad value and what was expected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from edge.config_rules import (
    LIDAR,
    Findings,
    SensorFacts,
    check_master,
    check_ports,
    check_positions,
    needs_positions,
    role_of,
)
from edge.errors import ConfigError, ConfigProblem, UnknownNameError
from edge.plugins import Registry


class StrictModel(BaseModel):
    """Base for config models: unknown keys are errors, values are not coerced loosely."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Mount(StrictModel):
    """Pose of a sensor in the vessel body frame (FRD).

    Position of the sensor's origin in metres, then the rotation from the sensor's own FRD
    frame to the body frame as yaw, then pitch, then roll, in degrees.
    """

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll: float = Field(0.0, ge=-180, le=180)
    pitch: float = Field(0.0, ge=-90, le=90)
    yaw: float = Field(0.0, ge=-360, le=360)

    def rotation(self) -> np.ndarray:
        """3x3 rotation taking sensor-frame vectors into the body frame."""
        from edge.geo import rotation_zyx

        return rotation_zyx(math.radians(self.yaw), math.radians(self.pitch),
                            math.radians(self.roll))

    def translation(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z], dtype=np.float64)


class Box(StrictModel):
    """An axis-aligned box in the body frame (metres)."""

    min: tuple[float, float, float]
    max: tuple[float, float, float]

    @model_validator(mode="after")
    def _ordered(self) -> Box:
        if any(a > b for a, b in zip(self.min, self.max, strict=True)):
            raise ValueError("every min must be <= the matching max")
        return self


class VesselConfig(StrictModel):
    """The own vessel: its name, where the sea surface is, and the hull to ignore."""

    name: str = "own ship"
    # z (FRD, down positive) of the calm sea surface in the body frame.
    waterline_z: float = 0.0
    # Points inside this box are the vessel itself (hull, superstructure) and are dropped.
    hull_box: Box | None = None


class ClusterConfig(StrictModel):
    """Which clustering method runs and its parameters (edge.perception.clustering).

    ``grid``: 8-connected cells of ``cell_m`` in the horizontal plane, clusters of at least
    ``min_points``. ``dbscan``: paper 001's baseline (``eps_m``, ``min_samples``).
    ``voxel_cc``: DBSCAN's rule with the same parameters, its neighbours found through
    voxels. ``pca_kmeans``: ``voxel_cc`` objects, each summarised by paper 000's
    Algorithm 1 (``pca_segment_m``, ``pca_max_k``). These three keep
    clusters of at least ``min_cluster_points`` raw points (paper 001: "more than 50").
    ``range_image``: one spinning LiDAR's frame in its range image, adjacent pixels joined by
    depth_clustering's angle criterion (``angle_deg``, ``max_gap_m``, ``gap_beams``,
    ``bridge_px``), all raw points (no voxel grid), clusters of at least ``min_points``; on
    merged multi-sensor clouds it falls back to ``grid``.
    """

    method: Literal["grid", "dbscan", "voxel_cc", "pca_kmeans", "range_image"] = "grid"
    cell_m: float = Field(1.0, gt=0, description="grid: cell size for connected components")
    min_points: int = Field(5, ge=1, description="grid: smallest cluster kept (raw points)")
    eps_m: float = Field(1.0, gt=0, description="dbscan, voxel_cc: neighbourhood radius")
    min_samples: int = Field(5, ge=1, description="dbscan, voxel_cc: points (raw, self "
                                                  "included) within eps of a core point")
    min_cluster_points: int = Field(51, ge=1, description="dbscan, voxel_cc, pca_kmeans: "
                                                          "smallest cluster kept (raw points)")
    pca_segment_m: float = Field(10.0, gt=0, description="pca_kmeans: length along PC1 "
                                                         "each centroid stands for")
    pca_max_k: int = Field(8, ge=1, description="pca_kmeans: most centroids per object")
    angle_deg: float = Field(10.0, gt=0, lt=90, description="range_image: adjacent points "
                             "join when the angle at the far one between its ray and the "
                             "near one exceeds this (depth_clustering's beta)")
    max_gap_m: float = Field(1.0, gt=0, description="range_image: adjacent points further "
                             "apart than this do not join...")
    gap_beams: float = Field(2.5, ge=0, description="range_image: ...unless within this many "
                             "ray spacings (far surfaces between sparse beams)")
    bridge_px: int = Field(2, ge=0, le=4, description="range_image: empty pixels an edge may "
                           "step over (dropouts, removed points)")
    range_image_columns: int | None = Field(None, gt=0, le=8192, description="range_image: "
                                            "azimuth columns; default: from the data")
    max_extent_m: float = Field(400.0, gt=0)


class LidarPerceptionConfig(StrictModel):
    """The first LiDAR pipeline: range and water filtering, voxels, clustering."""

    min_range_m: float = Field(1.0, ge=0)
    max_range_m: float = Field(200.0, gt=0)
    voxel_m: float = Field(0.2, ge=0, description="voxel size; 0 turns downsampling off")
    water_intensity_max: float = Field(10.0, ge=0)
    water_band_m: float = Field(0.6, ge=0, description="half-height of the band around sea level")
    below_water_m: float = Field(1.0, ge=0, description="points this far under the sea are dropped")
    spray_radius_m: float = Field(10.0, ge=0, description="weak returns this close are spray")
    water_fit: bool = Field(True, description="measure the sea from each frame's weak returns: "
                            "its level (heave), its spread (the waves) and, without an "
                            "attitude source, its tilt")
    water_fit_range_m: float = Field(40.0, gt=0, description="weak returns out to this range "
                                     "measure the sea")
    water_band_sigmas: float = Field(3.0, ge=0, description="the water band is at least this "
                                     "many robust sigmas of the measured sea")
    sor: bool = Field(False, description="statistical outlier removal after the voxel grid")
    sor_k: int = Field(20, ge=1, description="SOR: nearest neighbours averaged per point")
    sor_std_ratio: float = Field(1.5, gt=0, description="SOR: drop mean distances above "
                                                        "global mean + this many std (paper 000)")
    cluster: ClusterConfig = ClusterConfig()

    @model_validator(mode="after")
    def _ranges(self) -> LidarPerceptionConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError("min_range_m must be smaller than max_range_m")
        return self


class PerceptionConfig(StrictModel):
    lidar: LidarPerceptionConfig = LidarPerceptionConfig()


class FusionConfig(BaseModel):
    """Which strategy runs, on which master sensor, within which budget.

    The strategy's own options go under ``options:``; keys other than those below are
    taken as its options too (the older, flat form), but not both at once.
    """

    model_config = ConfigDict(extra="allow", frozen=True)

    strategy: str = "lidar"
    master: str | None = Field(None, description="sensor whose frames drive the ticks")
    options: dict[str, Any] | None = Field(None, description="the strategy's own options")
    budget_ms: float | None = Field(None, gt=0, description="frame budget; default from profile")
    sync_tolerance_ms: float = Field(150.0, gt=0)


class SchedulerConfig(StrictModel):
    profile: Literal["generic_x86", "orin_nx_16gb", "agx_orin", "orin_nano_8gb"] = "generic_x86"
    ewma_alpha: float = Field(0.2, gt=0, le=1)


class TrackerConfig(StrictModel):
    """The Kalman tracker's tuning (edge/tracking.py); every constant it uses is here."""

    gate_m: float = Field(8.0, gt=0, description="association: the farthest a detection may "
                          "lie from its track's prediction, beyond the detection's own 3 sigma "
                          "(a ceiling on the Mahalanobis gate of a coasting track)")
    gate_chi2: float = Field(13.8, gt=0, description="association: Mahalanobis gate, squared "
                             "(2 degrees of freedom: 13.8 keeps 99.9 % of true detections)")
    max_age_s: float = Field(3.0, gt=0, description="a track unseen this long is lost")
    confirm_hits: int = Field(2, ge=1, description="M of the M-of-N confirmation: a track goes "
                              "on the outputs after this many sightings...")
    confirm_frames: int | None = Field(None, ge=1, description="...within its first N frames "
                                       "(default M + 2); a new track that cannot make it is "
                                       "dropped unseen: clutter does not persist")
    hold_hits: int = Field(5, ge=1, description="ARPA's continuity rule: a confirmed track is "
                           "reported while seen on this many...")
    hold_scans: int = Field(10, ge=1, le=60, description="...of its last scans (tracker "
                            "updates); it then coasts unreported until seen or max_age_s")
    fragment_m: float = Field(8.0, ge=0, description="a new detection this near a track is part of it")
    accel_sigma_mps2: float = Field(0.1, gt=0, description="process noise: the white "
                                    "acceleration (1 sigma) of the constant-velocity model")
    motion_model: Literal["cv", "imm"] = Field("imm", description="cv: one constant-velocity "
                                               "filter per track; imm: an interacting "
                                               "multiple model of it and two coordinated "
                                               "turns (to port and starboard at "
                                               "imm_turn_rate_deg_s)")
    imm_turn_rate_deg_s: float = Field(4.0, gt=0, le=30, description="imm: the turn models' "
                                       "rate (a boat's turn at its helm's usual rate; the "
                                       "mix covers rates between)")
    imm_turn_accel_sigma_mps2: float = Field(0.15, gt=0, description="imm: the turn models' "
                                             "white acceleration (the turn rate is not "
                                             "exactly theirs)")
    imm_mode_time_s: float = Field(30.0, gt=0, description="imm: the mean time a target "
                                   "keeps one motion (turning or holding its course)")
    imm_turn_prior: float = Field(0.1, gt=0, lt=1, description="imm: a new track's "
                                  "probability of turning (either way)")
    lidar_sigma_m: float = Field(1.0, gt=0, description="1 sigma of a LiDAR-grade detection's "
                                 "centre (cluster centres jitter as the view changes)...")
    size_sigma_share: float = Field(0.1, ge=0, description="...or this share of its length if "
                                    "more: which parts of a hull the beams hit changes with "
                                    "the view, so a ship's centre is metres uncertain")
    init_speed_sigma_mps: float = Field(5.0, gt=0, description="1 sigma of a new track's "
                                        "velocity (it starts at rest)")
    extent_shrink_s: float = Field(30.0, gt=0, description="a hull seen shorter than its "
                                   "track shrinks it with this time constant (partial views "
                                   "are the rule; it grows at once to what is seen whole)")
    huber_k: float = Field(2.5, gt=0, description="an innovation beyond this many sigmas moves "
                           "its track as if it were this far (bounded influence: a split "
                           "cluster cannot yank a track)")
    settled_speed_sigma_mps: float = Field(0.5, gt=0, description="status T once the velocity's "
                                           "1 sigma is within this; Q (acquiring) before")
    risk_cpa_m: float = Field(100.0, ge=0, description="collision risk: CPA within this...")
    risk_tcpa_s: float = Field(300.0, ge=0, description="...reached within this many seconds")

    @model_validator(mode="before")
    @classmethod
    def _gone(cls, data: Any) -> Any:
        if isinstance(data, dict) and "report_coast_s" in data:
            raise ValueError("report_coast_s is gone: ARPA's continuity rule replaced it "
                             "(hold_hits of the last hold_scans scans, default 5 of 10)")
        return data

    @model_validator(mode="after")
    def _m_of_n(self) -> TrackerConfig:
        if self.confirm_frames is not None and self.confirm_frames < self.confirm_hits:
            raise ValueError(f"confirm_frames ({self.confirm_frames}) must be at least "
                             f"confirm_hits ({self.confirm_hits})")
        return self

    @property
    def window(self) -> int:
        """N of the M-of-N rule."""
        return self.confirm_frames if self.confirm_frames is not None else self.confirm_hits + 2


class NavConfig(StrictModel):
    """How the nav state picks its sources and how far it trusts dead reckoning.

    ``position``, ``heading`` and ``attitude`` list sensor names, best first; a source not
    listed ranks after the listed ones, by its kind (ins > gnss > compass > imu > cog) and
    then in the order of ``sensors``. A source silent for ``stale_s`` gives way to the next.
    Past ``max_extrapolation_s`` without a fix the position is dead-reckoned; its 95 % bound
    grows as ``fix error + velocity_error_mps * t + dead_reckoning_accel_mps2 * t^2 / 2`` and
    absolute outputs (TLL) stop when it passes ``max_dead_reckoning_error_m``.
    """

    position: list[str] = Field(default_factory=list, description="GNSS sensors, best first")
    heading: list[str] = Field(default_factory=list, description="heading sensors, best first")
    attitude: list[str] = Field(default_factory=list, description="roll/pitch sensors, best first")
    stale_s: float = Field(1.0, gt=0, description="a source silent this long gives way")
    max_extrapolation_s: float = Field(1.0, gt=0, description="beyond: dead reckoning")
    cog_heading_min_speed_mps: float = Field(1.0, ge=0, description="COG is a heading above this")
    heading_disagreement_deg: float = Field(5.0, gt=0, le=180)
    max_dead_reckoning_error_m: float = Field(10.0, gt=0, description="TLL stops past this bound")
    dead_reckoning_accel_mps2: float = Field(0.1, ge=0, description="unmodelled acceleration")
    velocity_error_mps: float = Field(0.1, ge=0, description="95 % error of the last velocity")
    horizon_s: float = Field(30.0, gt=0, description="history kept per source")


class AisConfig(StrictModel):
    """How AIS reports (``sensors`` with the ``ais`` driver) are associated with tracks
    (:mod:`edge.ais_match`).

    Each report is moved from its report time to the tick on its SOG/COG; its position
    uncertainty (1 sigma) is ``sigma_m + speed_sigma_mps * age`` (an old report has
    drifted), added to the track's own covariance (plus ``track_sigma_m``), against the
    antenna's distance outside the hull the track and the vessel could share. A pair is a
    candidate within ``gate_chi2`` (Mahalanobis squared, 2 dof); when either moves faster
    than ``moving_mps`` their velocities must agree too (``velocity_gate_chi2``, with
    ``velocity_sigma_mps`` on AIS and ``track_velocity_sigma_mps`` more on the track).
    Once matched, the MMSI stays on the track while it keeps within ``keep_chi2`` and is
    released after failing it for ``release_s``.
    """

    sigma_m: float = Field(5.0, gt=0, description="AIS position 1-sigma at report time: "
                           "the transponder's GNSS (where its antenna sits on the hull is "
                           "the hull's extent, matched as such)")
    speed_sigma_mps: float = Field(0.5, ge=0, description="growth of the position sigma per "
                                   "second of report age (speed and course error, turns)")
    unknown_speed_mps: float = Field(5.0, ge=0, description="growth per second when the "
                                     "report has no speed or course")
    velocity_sigma_mps: float = Field(0.5, gt=0, description="AIS velocity 1-sigma (SOG "
                                      "and COG errors, per axis)")
    track_sigma_m: float = Field(2.0, gt=0, description="added to the track's position "
                                 "sigma (its centre against the hull's; a tracker without "
                                 "covariance reports 0)")
    track_velocity_sigma_mps: float = Field(0.3, gt=0, description="added to the track's "
                                            "velocity covariance (its centre's motion is not "
                                            "quite the hull's)")
    moving_mps: float = Field(1.0, ge=0, description="velocities are gated when either "
                              "speed is above this")
    gate_chi2: float = Field(13.8, gt=0, description="position gate, Mahalanobis squared "
                             "(13.8: 99.9 % for 2 dof)")
    velocity_gate_chi2: float = Field(13.8, gt=0, description="velocity gate, Mahalanobis "
                                      "squared")
    keep_chi2: float = Field(40.0, gt=0, description="looser position gate a matched pair "
                             "stays within")
    release_s: float = Field(5.0, ge=0, description="a matched pair outside keep_chi2 (or "
                             "out of velocity agreement) this long is released")
    max_report_age_s: float = Field(180.0, gt=0, description="older reports are not "
                                    "matched (still forwarded as AIS-only)")
    picture_stale_s: float = Field(10.0, gt=0, description="a receiver whose latest picture "
                                   "is this old is taken as gone: targets unflagged")
    hull_from_ais: bool = Field(True, description="a matched track that sees less of its hull "
                                "than the AIS dimensions say reports the AIS hull (length, "
                                "width, placed by the antenna's offsets and heading, kept over "
                                "the part the sensors see)")


class SupervisorConfig(StrictModel):
    backoff_initial_s: float = Field(0.5, gt=0)
    backoff_max_s: float = Field(30.0, gt=0)
    stable_after_s: float = Field(30.0, gt=0)
    max_restarts: int = Field(10, ge=1)
    restart_window_s: float = Field(60.0, gt=0)


class StatusConfig(StrictModel):
    file: Path | None = None  # JSON status written here (and at shutdown)
    interval_s: float = Field(1.0, gt=0)
    sensor_timeout_s: float = Field(1.0, gt=0, description="a sensor silent this long is missing")


class RecordingConfig(StrictModel):
    """Raw sensor streams to MCAP files (``edge record``, ``edge replay``)."""

    enabled: bool = False
    dir: Path = Field(Path("recordings"), description="directory the MCAP files go to")
    rotate_mb: float = Field(512.0, gt=0, description="start a new file past this size")
    rotate_s: float = Field(600.0, gt=0, description="start a new file after this long")
    chunk_kib: int = Field(128, ge=4, le=65536, description="MCAP chunk size")
    compression: Literal["none", "lz4", "zstd"] = "lz4"
    flush_s: float = Field(1.0, gt=0, description="close the open chunk at least this often: "
                                                  "what a crash can lose")
    fsync_s: float = Field(5.0, ge=0, description="fsync the file this often; 0 never")
    queue_mib: float = Field(64.0, gt=0, description="buffer before packets are dropped")


class SensorBlock(BaseModel):
    """A sensor: driver name, mount, and the driver's own options inline."""

    model_config = ConfigDict(extra="allow", frozen=True)

    driver: str
    mount: Mount = Mount()
    enabled: bool = True


class OutputBlock(BaseModel):
    """An output: sink name and the sink's own options inline."""

    model_config = ConfigDict(extra="allow", frozen=True)

    sink: str
    enabled: bool = True


class RawConfig(StrictModel):
    """The whole file after the first pass (plugin options still unvalidated)."""

    vessel: VesselConfig = VesselConfig()
    sensors: dict[str, SensorBlock]
    fusion: FusionConfig = FusionConfig()
    perception: PerceptionConfig = PerceptionConfig()
    tracker: TrackerConfig = TrackerConfig()
    outputs: list[OutputBlock] = []
    scheduler: SchedulerConfig = SchedulerConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    nav: NavConfig = NavConfig()
    status: StatusConfig = StatusConfig()
    recording: RecordingConfig = RecordingConfig()
    ais: AisConfig = AisConfig()


@dataclass(frozen=True)
class SensorSpec:
    """A validated sensor block: what a driver factory receives."""

    name: str
    driver: str
    mount: Mount
    options: BaseModel


@dataclass(frozen=True)
class StrategySpec:
    """What a strategy factory receives.

    ``cameras`` and ``detectors`` are built once at start-up by :func:`edge.equip.equip`
    from the sensors and detectors the strategy's options name: ``cameras`` maps a camera
    sensor's name to its :class:`edge.perception.camera_rig.CameraRig`, ``detectors`` an
    options field (``"detector"``, ``"thermal_detector"``) to the detector instance.
    ``problems`` says what could not be built and why (a detector model that fails to load),
    by key path: the strategy runs without it, at the levels it can.
    """

    name: str
    options: BaseModel
    perception: PerceptionConfig
    vessel: VesselConfig
    mounts: dict[str, Mount]
    master: str = ""  # the sensor whose frames drive the ticks (a level's needs name it)
    cameras: dict[str, Any] = field(default_factory=dict)
    detectors: dict[str, Any] = field(default_factory=dict)
    problems: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class SinkSpec:
    """What a sink factory receives."""

    name: str  # e.g. "nmea_udp#0"
    sink: str
    options: BaseModel


@dataclass(frozen=True)
class Config:
    """The whole validated configuration.

    ``warnings`` are what validation found doubtful but not fatal (port clashes, no position
    source); ``edge check-config`` prints them and the daemon logs them once at start.
    """

    raw: RawConfig
    sensors: dict[str, SensorSpec]
    strategy: StrategySpec
    outputs: list[SinkSpec]
    master: str
    warnings: tuple[ConfigProblem, ...] = ()
    strategy_prefix: str = "fusion"  # key path of the strategy's options: "fusion.options"

    @property
    def fusion(self) -> FusionConfig:
        return self.raw.fusion


def _dotted(prefix: tuple[str | int, ...], loc: tuple[str | int, ...]) -> str:
    return ".".join(str(p) for p in (*prefix, *loc))


def problems_from(err: ValidationError, prefix: tuple[str | int, ...] = ()
                  ) -> list[ConfigProblem]:
    """Every error of a pydantic ValidationError as a ConfigProblem with its key path."""
    out = []
    for e in err.errors(include_url=False):
        path = _dotted(prefix, tuple(e["loc"])) or "<top>"
        if e["type"] == "missing":
            out.append(ConfigProblem(path, None, "a value (this key is required)"))
        elif e["type"] == "extra_forbidden":
            out.append(ConfigProblem(path, e.get("input"), "no such key (unknown key)"))
        else:
            out.append(ConfigProblem(path, e.get("input"), e["msg"]))
    return out


def _validate_options(
    model: type[BaseModel], data: dict[str, Any], prefix: tuple[str | int, ...],
    problems: list[ConfigProblem],
) -> BaseModel | None:
    try:
        return model.model_validate(data)
    except ValidationError as err:
        problems.extend(problems_from(err, prefix))
        return None


def _unknown(path: str, err: UnknownNameError) -> ConfigProblem:
    known = ", ".join(err.known) or "none"
    return ConfigProblem(path, err.name, f"one of the known {err.kind}s: {known}")


def _section(data: dict[str, Any], key: str, kind: type) -> Any:
    value = data.get(key)
    return value if isinstance(value, kind) else kind()


def validate_config(data: Any, registry: Registry, source: str = "config") -> Config:
    """Validate a parsed YAML document; raise ConfigError listing every problem.

    The plugin blocks are checked even when the core sections have errors, so one run of
    ``edge check-config`` shows everything that is wrong; then the rules across blocks
    (:mod:`edge.config_rules`: the master, position sources, UDP ports).
    """
    if not isinstance(data, dict):
        raise ConfigError([ConfigProblem("<top>", data, "a mapping of sections")], source)
    problems: list[ConfigProblem] = []
    raw: RawConfig | None = None
    try:
        raw = RawConfig.model_validate(data)
    except ValidationError as err:
        problems.extend(problems_from(err))

    sensors: dict[str, SensorSpec] = {}
    facts: dict[str, SensorFacts] = {}
    for name, block_data in _section(data, "sensors", dict).items():
        try:
            block = SensorBlock.model_validate(block_data)
        except ValidationError:
            continue  # already reported by the first pass
        if not block.enabled:
            if block.driver in registry.drivers:
                role = role_of(registry.drivers.get(block.driver).options)
                facts[name] = SensorFacts(block.driver, False, role)
            continue
        try:
            entry = registry.drivers.get(block.driver)
        except UnknownNameError as err:
            problems.append(_unknown(f"sensors.{name}.driver", err))
            continue
        facts[name] = SensorFacts(block.driver, True, role_of(entry.options))
        opts = _validate_options(entry.options, dict(block.model_extra or {}),
                                 ("sensors", name), problems)
        if opts is not None:
            sensors[name] = SensorSpec(name, block.driver, block.mount, opts)

    strategy_opts: BaseModel | None = None
    prefix = "fusion"
    try:
        fusion = FusionConfig.model_validate(_section(data, "fusion", dict))
    except ValidationError:
        fusion = None
    if fusion is not None:
        flat = dict(fusion.model_extra or {})
        given = flat
        if fusion.options is not None:
            prefix, given = "fusion.options", dict(fusion.options)
            if flat:
                problems.append(ConfigProblem(f"fusion.{next(iter(flat))}", flat[next(iter(flat))],
                                              "a key under fusion.options (the strategy's "
                                              "options go there, or all beside 'strategy', "
                                              "not both)"))
        try:
            sentry = registry.strategies.get(fusion.strategy)
            strategy_opts = _validate_options(sentry.options, given,
                                              tuple(prefix.split(".")), problems)
        except UnknownNameError as err:
            problems.append(_unknown("fusion.strategy", err))
        if strategy_opts is not None:
            from edge.equip import check_references

            problems.extend(check_references(strategy_opts, prefix, sensors,
                                             list(_section(data, "sensors", dict)), registry))

    outputs: list[SinkSpec] = []
    enabled_outputs = 0
    needing: list[tuple[int, str]] = []  # outputs that need a position source
    sink_options: list[tuple[int, BaseModel]] = []
    for i, out_data in enumerate(_section(data, "outputs", list)):
        try:
            out = OutputBlock.model_validate(out_data)
        except ValidationError:
            continue
        if not out.enabled:
            continue
        enabled_outputs += 1
        try:
            oentry = registry.sinks.get(out.sink)
        except UnknownNameError as err:
            problems.append(_unknown(f"outputs.{i}.sink", err))
            continue
        if needs_positions(oentry.options):
            needing.append((i, out.sink))
        oopts = _validate_options(oentry.options, dict(out.model_extra or {}), ("outputs", i),
                                  problems)
        if oopts is not None:
            outputs.append(SinkSpec(f"{out.sink}#{i}", out.sink, oopts))
            sink_options.append((i, oopts))

    master = fusion.master if fusion is not None else None
    found = Findings()
    check_master(master, list(_section(data, "sensors", dict)), facts, enabled_outputs > 0,
                 found)
    check_positions(facts, needing, found)
    check_ports({n: s.options for n, s in sensors.items()}, sink_options, found)
    if raw is not None:
        names = list(_section(data, "sensors", dict))
        for key in ("position", "heading", "attitude"):
            for k, name in enumerate(getattr(raw.nav, key)):
                if name not in names and name.removesuffix(".imu") not in names:
                    problems.append(ConfigProblem(
                        f"nav.{key}.{k}", name, f"one of the sensors (or <sensor>.imu for "
                        f"roll/pitch filtered from its IMU): {', '.join(names)}"))
    problems.extend(found.errors)
    if master is None:
        # Default master: the first sensor whose driver produces point clouds.
        lidars = [n for n, s in sensors.items() if role_of(s.options) == LIDAR]
        master = lidars[0] if lidars else next(iter(sensors), "")

    if problems or raw is None:
        raise ConfigError(problems, source)
    assert strategy_opts is not None
    strategy = StrategySpec(raw.fusion.strategy, strategy_opts, raw.perception, raw.vessel,
                            {n: s.mount for n, s in sensors.items()}, master=master)
    return Config(raw=raw, sensors=sensors, strategy=strategy, outputs=outputs, master=master,
                  warnings=tuple(found.warnings), strategy_prefix=prefix)


def read_yaml(path: str | Path) -> Any:
    """A YAML file's document; an unreadable file or bad YAML is a ConfigError."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError([ConfigProblem("<file>", str(p), f"a readable file ({err.strerror})")],
                          str(p)) from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown place"
        raise ConfigError([ConfigProblem("<yaml>", where, f"valid YAML ({err})")], str(p)) from None


def load_config(path: str | Path, registry: Registry) -> Config:
    """Read and validate a YAML configuration file."""
    return validate_config(read_yaml(path), registry, source=str(path))
