"""Seeded random scenarios for the fusion harness, rendered offline through the real decoders.

A scenario is a harbour (a quay, buoys, moored and moving boats) or open water (boats and
ships), targets at 10-300 m, the own ship under way at 2-6 m/s in a gentle turn, in one of four
conditions: ``clear``, ``fog`` (visibility 250-800 m), ``night`` (moonless, deck lights) or
``glare`` (a low sun ahead). The scenario dict is the simulator's schema
(:class:`simulators.world.Scenario`), devices included, so ``edge simulate`` can run it too.

:func:`render` turns one into ticks with no socket: the simulated Hesai XT32's packets go
through the ``hesai_xt32`` driver's decoder, the simulated cameras' JPEG parts (with their
``X-Timestamp``) through the ``camera`` driver's decoder, which splits the side-by-side stereo
stream and rectifies it with the calibration file written from the simulated lenses, and
the thermal camera's 16-bit radiometric PNG parts. The decoders come from the driver
registry, as replay gets them. The camera and stereo frames are
triggered on the LiDAR's rotation starts (10 Hz, PPS-locked, as a hardware trigger does).

The navigation is the world's truth (NavState and the pose function both from the scenario's
own-ship motion): the harness measures fusion, not navigation.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.config import Mount, SensorSpec
from edge.messages import ImageFrame, NavState, PointCloud

NS = 1_000_000_000
START_NS = 1_750_000_000 * NS  # whole seconds: rotations and triggers on 0.1 s of UTC
CONDITIONS: tuple[str, ...] = ("clear", "fog", "night", "glare")
KINDS: tuple[str, ...] = ("harbour", "open_water")
LIDAR = "lidar_bow"
CAMERA = "eo_bow"
STEREO = "stereo_bow"
THERMAL = "ir_bow"
LIDAR_MOUNT = {"x": 2.0, "z": -2.5}
CAMERA_MOUNT = {"x": 2.2, "z": -3.2}
STEREO_MOUNT = {"x": 2.0, "y": -0.2, "z": -3.0}
THERMAL_MOUNT = {"x": 2.2, "y": 0.3, "z": -3.2}
CAMERA_LENS = {"width": 640, "height": 480, "fx": 500.0, "fy": 500.0}
STEREO_LENS = {"width": 640, "height": 480, "fx": 700.0, "fy": 700.0}
# a 640 x 512 radiometric core (12 um) behind a 6.8 mm lens: ~60 deg across
THERMAL_LENS = {"width": 640, "height": 512, "fx": 560.0, "fy": 560.0}
THERMAL_NETD_K = 0.05  # real cores' noise: without it a still scene's frames repeat exactly
STEREO_BASELINE_M = 0.4
CAMERA_VIEW_DEG = 30.0  # most targets are drawn within this of the bow (the cameras' view)
LATENCY_NS = 30_000_000  # exposure to receipt, as the simulated camera's default


# --- scenarios --------------------------------------------------------------------------------

def _size(cls: str, rng: np.random.Generator) -> dict[str, float]:
    from edge.perception.dataset import random_size

    return random_size(cls, rng)


def _bearing(rng: np.random.Generator, heading: float, in_view: float = 0.8) -> float:
    """Mostly within the cameras' view of the bow, sometimes anywhere around."""
    if rng.uniform() < in_view:
        rel = float(rng.uniform(-CAMERA_VIEW_DEG, CAMERA_VIEW_DEG))
    else:
        rel = float(rng.uniform(-180.0, 180.0))
    return (heading + rel) % 360.0


def _log_range(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _clear_of(placed: list[tuple[float, float, float]], north: float, east: float,
              radius: float) -> bool:
    return all(math.hypot(north - n, east - e) > radius + r + 5.0 for n, e, r in placed)


def _target(i: int, cls: str, rng: np.random.Generator, heading: float, r_lo: float,
            r_hi: float, speed: tuple[float, float], placed: list[tuple[float, float, float]],
            in_view: float = 0.8) -> dict[str, Any] | None:
    size = _size(cls, rng)
    radius = size["length"] / 2
    for _ in range(20):
        r = _log_range(rng, max(r_lo, radius + 8.0), r_hi)
        b = _bearing(rng, heading, in_view)
        n, e = r * math.cos(math.radians(b)), r * math.sin(math.radians(b))
        if _clear_of(placed, n, e, radius):
            placed.append((n, e, radius))
            spd = 0.0 if cls in ("quay", "buoy") else float(rng.uniform(*speed))
            return {"id": f"{cls}_{i}", "class": cls,
                    "position": {"range": round(r, 2), "bearing_deg": round(b, 2)},
                    "course_deg": round(float(rng.uniform(0.0, 360.0)), 1),
                    "speed_mps": round(spd, 2), "size": size}
    return None


def _targets(kind: str, rng: np.random.Generator, heading: float) -> list[dict[str, Any]]:
    placed: list[tuple[float, float, float]] = [(0.0, 0.0, 8.0)]  # the own ship
    plan: list[tuple[str, float, float, tuple[float, float], float]] = []
    if kind == "harbour":
        plan += [("quay", 60.0, 250.0, (0.0, 0.0), 0.6)
                 for _ in range(int(rng.integers(1, 3)))]
        plan += [("buoy", 10.0, 150.0, (0.0, 0.0), 0.8) for _ in range(int(rng.integers(2, 5)))]
        plan += [(str(rng.choice(["motor_boat", "sailing_boat"])), 20.0, 250.0, (0.0, 0.0), 0.8)
                 for _ in range(int(rng.integers(1, 3)))]  # moored
        plan += [(str(rng.choice(["motor_boat", "sailing_boat"])), 15.0, 250.0, (2.0, 6.0), 0.8)
                 for _ in range(int(rng.integers(1, 4)))]
    else:
        plan += [(str(rng.choice(["motor_boat", "sailing_boat", "ship"], p=[0.4, 0.3, 0.3])),
                  15.0, 300.0, (2.0, 8.0), 0.8) for _ in range(int(rng.integers(2, 6)))]
        plan += [("buoy", 10.0, 120.0, (0.0, 0.0), 0.8) for _ in range(int(rng.integers(0, 2)))]
    out = []
    for i, (cls, lo, hi, speed, view) in enumerate(plan):
        t = _target(i, cls, rng, heading, lo, hi, speed, placed, view)
        if t is not None:
            if cls in ("quay", "buoy") or speed == (0.0, 0.0):
                t["speed_mps"] = 0.0
            out.append(t)
    return out


def _camera_conditions(condition: str, heading: float, rng: np.random.Generator
                       ) -> dict[str, Any]:
    """The camera simulator's weather and light keys for a condition."""
    sun_away = (heading + 180.0 + float(rng.uniform(-60.0, 60.0))) % 360.0
    base: dict[str, Any] = {"sun_azimuth_deg": round(sun_away, 1),
                            "sun_elevation_deg": round(float(rng.uniform(20.0, 50.0)), 1),
                            "glare": True}
    if condition == "fog":
        base["fog_visibility_m"] = round(float(rng.uniform(250.0, 800.0)), 0)
    elif condition == "night":
        base.update(light="night", deck_lights=True, sun_elevation_deg=-5.0)
    elif condition == "glare":
        base.update(sun_azimuth_deg=round((heading + float(rng.uniform(-12.0, 12.0))) % 360.0, 1),
                    sun_elevation_deg=round(float(rng.uniform(3.0, 10.0)), 1))
    return base


def random_scenario(rng: np.random.Generator, kind: str, condition: str,
                    seed: int) -> dict[str, Any]:
    """One scenario dict in the simulator's schema (devices included)."""
    heading = round(float(rng.uniform(0.0, 360.0)), 1)
    hs = float(rng.uniform(0.1, 0.4) if kind == "harbour" else rng.uniform(0.3, 0.8))
    cam = _camera_conditions(condition, heading, rng)
    return {
        "seed": seed,
        "origin": {"lat": 63.44, "lon": 10.40},
        "own_ship": {"heading_deg": heading,
                     "speed_mps": round(float(rng.uniform(2.0, 6.0)), 2),
                     "turn_rate_deg_s": round(float(rng.uniform(-1.0, 1.0)), 2)},
        "targets": _targets(kind, rng, heading),
        "sea": {"hs_m": round(hs, 2), "tp_s": round(float(rng.uniform(3.5, 6.0)), 2),
                "direction_deg": round(float(rng.uniform(0.0, 360.0)), 1),
                "roll_deg": round(3.0 * hs / 0.4, 2), "pitch_deg": round(1.5 * hs / 0.4, 2)},
        "water": {"return_probability": 0.5, "falloff": 1.5, "intensity": [1, 8]},
        "spray": {"points_per_frame": 30, "radius_m": 10.0, "height_m": 0.8},
        "devices": [
            {"name": LIDAR, "sim": "hesai_xt32", "target": "127.0.0.1:2368",
             "mount": LIDAR_MOUNT, "rpm": 600, "return_mode": "strongest"},
            {"name": CAMERA, "sim": "camera", "listen": "127.0.0.1:18080", "mount": CAMERA_MOUNT,
             "fps": 10, "trigger_aligned": True, **CAMERA_LENS, **cam},
            {"name": STEREO, "sim": "camera", "listen": "127.0.0.1:18081", "mount": STEREO_MOUNT,
             "fps": 10, "trigger_aligned": True, "side_by_side": True,
             "baseline_m": STEREO_BASELINE_M, **STEREO_LENS, **cam},
            {"name": THERMAL, "sim": "camera", "listen": "127.0.0.1:18082",
             "mount": THERMAL_MOUNT, "fps": 10, "trigger_aligned": True, "mode": "thermal16",
             "netd_k": THERMAL_NETD_K, **THERMAL_LENS, **cam},
        ],
    }


def random_scenarios(n: int, seed: int) -> list[dict[str, Any]]:
    """``n`` scenarios cycling through every kind and condition, the rest drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        kind, cond = KINDS[i % len(KINDS)], CONDITIONS[(i // len(KINDS) + i) % len(CONDITIONS)]
        sc = random_scenario(rng, kind, cond, seed=int(rng.integers(0, 2**31 - 1)))
        sc["name"] = f"{i:02d}_{kind}_{cond}"
        out.append(sc)
    return out


# --- calibration and the daemon's sensor blocks -----------------------------------------------

def write_calibrations(directory: Path) -> dict[str, Path]:
    """OpenCV calibration files of the simulated lenses (pinhole, no distortion; the stereo
    right eye ``STEREO_BASELINE_M`` to starboard), as a calibration would give them."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = {n: directory / f"{n}.yaml" for n in (CAMERA, STEREO, THERMAL)}
    for name, lens in ((CAMERA, CAMERA_LENS), (STEREO, STEREO_LENS), (THERMAL, THERMAL_LENS)):
        K = np.array([[lens["fx"], 0.0, lens["width"] / 2], [0.0, lens["fy"], lens["height"] / 2],
                      [0.0, 0.0, 1.0]])
        fs = cv2.FileStorage(str(paths[name]), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", int(lens["width"]))
        fs.write("image_height", int(lens["height"]))
        if name != STEREO:
            fs.write("camera_matrix", K)
            fs.write("distortion_coefficients", np.zeros(5))
        else:
            for key, value in (("K1", K), ("D1", np.zeros(5)), ("K2", K), ("D2", np.zeros(5)),
                               ("R", np.eye(3)), ("T", np.array([-STEREO_BASELINE_M, 0.0, 0.0]))):
                fs.write(key, value)
        fs.release()
    return paths


def sensor_blocks(calibrations: dict[str, Path]) -> dict[str, Any]:
    """The daemon's ``sensors`` section for the simulated boat (loopback addresses; nothing
    is opened: the harness feeds the decoders itself)."""
    return {
        LIDAR: {"driver": "hesai_xt32", "listen": "127.0.0.1:2368", "max_range_m": 200.0,
                "mount": LIDAR_MOUNT},
        CAMERA: {"driver": "camera", "url": "http://127.0.0.1:18080/stream", "fps": 10,
                 "timestamps": "header", "calibration": str(calibrations[CAMERA]),
                 "mount": CAMERA_MOUNT},
        STEREO: {"driver": "camera", "url": "http://127.0.0.1:18081/stream", "fps": 10,
                 "timestamps": "header", "side_by_side": True,
                 "calibration": str(calibrations[STEREO]), "mount": STEREO_MOUNT},
        THERMAL: {"driver": "camera", "url": "http://127.0.0.1:18082/stream", "fps": 10,
                  "timestamps": "header", "mode": "thermal16",
                  "calibration": str(calibrations[THERMAL]), "mount": THERMAL_MOUNT},
    }


# --- rendering --------------------------------------------------------------------------------

@dataclass(frozen=True)
class TickTruth:
    """Every target at one instant, in the scenario's tangent plane (NED metres)."""

    t_ns: int
    own_ne: np.ndarray  # (2,) own ship's body origin
    ne: np.ndarray  # (n, 2) waterline centres
    course_rad: np.ndarray  # (n,)
    length_m: np.ndarray  # (n,)
    width_m: np.ndarray  # (n,)
    classes: tuple[str, ...]
    ids: tuple[str, ...]
    in_view: np.ndarray | None = None  # (n,) bool, inside some camera's image (fusion_view)
    speed_mps: np.ndarray | None = None  # (n,) speed over ground at this instant

    @property
    def range_m(self) -> np.ndarray:
        return np.asarray(np.hypot(*(self.ne - self.own_ne).T))


@dataclass(frozen=True)
class SeenObject:
    """A target as the stereo left eye saw it: its box from the renderer's mask and its true
    optical-axis depth (the median over its visible pixels), for the depth table."""

    target: int
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 (pixel edges)
    depth_m: float
    pixels: int


@dataclass(frozen=True, eq=False)
class Tick:
    t_ns: int
    cloud: PointCloud | None
    images: dict[str, ImageFrame]
    nav: NavState
    truth: TickTruth
    seen: tuple[SeenObject, ...] = ()
    # the bow camera's true boxes (x0, y0, x1, y1), class indices into the detector's
    # classes and which are too small to ask for, from the renderer's mask (detector mAP)
    camera_boxes: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


@dataclass(eq=False)
class RenderedScene:
    name: str
    scenario: dict[str, Any]
    world: Any  # simulators.world.World
    ticks: list[Tick] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def condition(self) -> str:
        """The scenario's light and weather (``random_scenarios`` ends each name with it)."""
        last = self.name.rsplit("_", 1)[-1]
        return last if last in CONDITIONS else "unknown"

    def poses(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The own ship's true poses (body FRD -> NED, body origin in the tangent plane)."""
        from simulators.world import attitude_matrix

        st = self.world.own_state(np.asarray(t_ns, dtype=np.int64).reshape(-1))
        return attitude_matrix(st["heading"], st["pitch"], st["roll"]), st["ned"]

    def to_ne(self, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
        """WGS84 -> the scenario's tangent plane (north, east), for the scorer."""
        return np.asarray(self.world.frame.geodetic_to_ned(lat, lon))[..., :2]


def truth_at(world: Any, t_ns: int) -> TickTruth:
    """Every target at ``t_ns``: position, course and speed of that instant (a manoeuvring
    target's change), size, class."""
    own = world.own_state(t_ns)["ned"]
    ts = world.targets
    return TickTruth(int(t_ns), np.asarray(own[:2], dtype=np.float64),
                     np.asarray(world.target_ned(t_ns), dtype=np.float64).reshape(-1, 2),
                     np.asarray(world.target_course(t_ns), dtype=np.float64).reshape(-1),
                     np.array([t.dims()[0] for t in ts], dtype=np.float64),
                     np.array([t.dims()[1] for t in ts], dtype=np.float64),
                     tuple(t.cls for t in ts), tuple(t.id for t in ts),
                     speed_mps=np.asarray(world.target_speed(t_ns),
                                          dtype=np.float64).reshape(-1))


def nav_at(world: Any, t_ns: int) -> NavState:
    """The world's own-ship state as the daemon's nav state (the truth: see the module note)."""
    p = world.own_pose(int(t_ns))
    s = world.scenario.own_ship
    return NavState(int(t_ns), p.lat, p.lon, p.alt, p.heading_rad, p.roll_rad, p.pitch_rad,
                    sog_mps=p.sog_mps, cog_rad=p.cog_rad, heading_source="ins",
                    attitude_sensor="truth", yaw_rate_rps=math.radians(s.turn_rate_deg_s))


def _decoders(registry: Any, sensors: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for name, block in sensors.items():
        entry = registry.drivers.get(block["driver"])
        opts = entry.options.model_validate(
            {k: v for k, v in block.items() if k not in ("driver", "mount")})
        spec = SensorSpec(name, block["driver"], Mount(**block["mount"]), opts)
        out[name] = entry.factory(spec).make_decoder()
    return out


def _sims(scenario: dict[str, Any], world: Any, clock: Any) -> dict[str, Any]:
    from simulators.camera import CameraSim, CameraSimOptions
    from simulators.device import SimDeviceSpec
    from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions

    sims: dict[str, Any] = {}
    for dev in scenario["devices"]:
        keys = {k: v for k, v in dev.items() if k not in ("name", "sim", "target", "mount")}
        mount = Mount(**dev["mount"])
        if dev["sim"] == "hesai_xt32":
            keys.update(gps_target=None, ptc_listen=None)
            spec = SimDeviceSpec(dev["name"], "hesai_xt32", mount, None, Xt32SimOptions(**keys))
            sims[dev["name"]] = HesaiXt32Sim(spec, world, clock)
        elif dev["sim"] == "camera":
            spec = SimDeviceSpec(dev["name"], "camera", mount, None, CameraSimOptions(**keys))
            sims[dev["name"]] = CameraSim(spec, world, clock)
    return sims


def render(scenario: dict[str, Any], ticks: int, calibrations: dict[str, Path],
           registry: Any, progress: Callable[[str], None] | None = None) -> RenderedScene:
    """``ticks`` LiDAR rotations of the scenario (10 Hz) with the camera and stereo frames of
    the same instants, each through its driver's decoder."""
    from simulators.clock import SimClock
    from simulators.runner import parse_scenario
    from simulators.world import World

    body = {k: v for k, v in scenario.items() if k != "name"}
    world = World(parse_scenario(body), START_NS)
    clock = SimClock(START_NS, speed=0)
    sims = _sims(body, world, clock)
    decoders = _decoders(registry, sensor_blocks(calibrations))
    lidar = sims[LIDAR]
    scene = RenderedScene(str(scenario.get("name", "scenario")), scenario, world)
    clouds: list[PointCloud] = []
    for rev in range(ticks + 2):  # a rotation is cut when the next one starts
        frame = lidar.render_frame(rev)
        rx = frame.packet_times_ns + 100_000
        for pkt, t in zip(frame.packets, rx, strict=True):
            out = decoders[LIDAR].feed("points", pkt.tobytes(), int(t))
            clouds += [m for m in out if isinstance(m, PointCloud)]
    by_rev = {int(round((c.stamp_ns - START_NS) / lidar.period_ns)): c for c in clouds
              if c.complete}
    for k in range(ticks):
        cloud = by_rev.get(k + 1)  # rotation 0 is the first, maybe partial: start at 1
        t = lidar.rev_start_ns(k + 1)
        images, cam_views = _camera_frames(sims[CAMERA], decoders[CAMERA], t)
        pair, views = _camera_frames(sims[STEREO], decoders[STEREO], t)
        images.update(pair)
        if THERMAL in sims:  # (a scenario written before the thermal camera has none)
            images.update(_camera_frames(sims[THERMAL], decoders[THERMAL], t)[0])
        if cloud is None:
            scene.counters["lidar_frames_missing"] = scene.counters.get(
                "lidar_frames_missing", 0) + 1
        scene.ticks.append(Tick(t if cloud is None else cloud.stamp_ns, cloud, images,
                                nav_at(world, t), truth_at(world, t),
                                seen_objects(views[0], len(world.targets)) if views else (),
                                camera_boxes(cam_views[0], world) if cam_views else None))
        if progress is not None and (k + 1) % 10 == 0:
            progress(f"{scene.name}: rendered {k + 1}/{ticks} ticks")
    return scene


def _camera_frames(sim: Any, decoder: Any, t_ns: int) -> tuple[dict[str, ImageFrame], list[Any]]:
    """The simulator's frame at ``t_ns`` as its MJPEG part (JPEG + X-Timestamp) through the
    camera driver's decoder, and the simulator's views (ground truth) of it."""
    views = sim.render(t_ns)
    enc = sim.encode(views)
    if enc is None:
        return {}, views
    rx = t_ns + LATENCY_NS
    decoder.feed("stamps", str(t_ns).encode(), rx)
    out = decoder.feed("frames", enc[0], rx)
    return {f.sensor: f for f in out if isinstance(f, ImageFrame)}, views


def camera_boxes(view: Any, world: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The true boxes of a rendered view, as the detector's training labels them: each
    target's tight box of visible pixels, its class, ignored under ``MIN_PIXELS``."""
    from plugins.tools.detector_dataset import CLASSES, MIN_PIXELS, mask_boxes

    boxes, pixels = mask_boxes(view.mask, len(world.targets))
    seen = np.flatnonzero(pixels > 0)
    cls = np.array([CLASSES.index(t.cls) if t.cls in CLASSES else -1 for t in world.targets],
                   np.int64)
    keep = seen[cls[seen] >= 0]
    return (boxes[keep].astype(np.float32), cls[keep], pixels[keep] < MIN_PIXELS)


def seen_objects(view: Any, n_targets: int, min_pixels: int = 30,
                 max_hidden: float = 0.1) -> tuple[SeenObject, ...]:
    """Every target with at least ``min_pixels`` visible pixels in a rendered view whose box
    another, nearer target covers less than ``max_hidden`` of (an object behind another is
    the nearer one's depth to any sensor). Its true depth is the renderer's depth map over
    its own pixels through the estimator the strategies use on theirs
    (``edge.perception.macf.robust_depth``: the nearest dense mode, so the near face of a
    long oblique quay, not its middle), the median where that is not there."""
    from plugins.tools.detector_dataset import mask_boxes

    try:
        from edge.perception.macf import robust_depth as estimate
    except ImportError:
        estimate = None
    boxes, pixels = mask_boxes(view.mask, n_targets)
    out = []
    for i in np.flatnonzero(pixels >= min_pixels):
        x0, y0, x1, y1 = (int(v) for v in boxes[i])
        m, z = view.mask[y0:y1, x0:x1], view.depth[y0:y1, x0:x1]
        own = (m == i) & np.isfinite(z)
        if not own.any():
            continue
        depth = float(estimate(z[own]) if estimate is not None else np.median(z[own]))
        hidden = np.count_nonzero((m >= 0) & (m != i) & (z < depth))
        if not np.isfinite(depth) or hidden > max_hidden * np.count_nonzero(own):
            continue
        out.append(SeenObject(int(i), (float(x0), float(y0), float(x1), float(y1)), depth,
                              int(pixels[i])))
    return tuple(out)
