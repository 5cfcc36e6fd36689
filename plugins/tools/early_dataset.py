"""Labelled early-fusion composites (paper 003) for ``edge train-detector --input early``.

Each frame is a :mod:`plugins.tools.detector_dataset` frame (one random scenario seen by one
random visual camera, labelled from the renderer's mask) in one of four conditions (clear,
fog, night, glare), plus what the other two sensors of the boat saw at the same instant:

- a simulated Hesai XT32 a little below and behind the camera: one rotation, its body-frame
  returns through the LiDAR path's own obstacle filter (:func:`obstacle_mask`: the water and
  spray it leaves are what the boat's composite sees too);
- a simulated thermal camera beside the visual one with its own lens (640 x 512): FLIR
  TLinear radiometric (0.01 K counts) or an 8-bit AGC frame with a span around the scene,
  at a random air and sea temperature.

The three are registered into the visual camera by :class:`CompositeBuilder`, the code the
``early`` strategy runs, so the network learns on the real registration's residue. A target
no channel shows (at night or deep in fog, with no LiDAR return and no warm pixel in its box)
is ignored (VOC "difficult"), as the labeller does with the too small.

A sample keeps the letterboxed planes apart (the visual grey as JPEG with the camera's
artefacts, the LiDAR and thermal planes as PNG: a JPEG of the three together would bleed
one channel into another through its chroma subsampling). :func:`make_early_batch` adds
the paper's sensor-failure augmentation: each channel blanked or frozen (another frame's
plane) with a set probability, never all three.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from plugins.tools.detector_dataset import DetFrame, random_spec, render_frame

CONDITIONS: tuple[str, ...] = ("clear", "fog", "night", "glare")
CONDITION_P = np.array([0.4, 0.2, 0.2, 0.2])
FAILED: tuple[str, ...] = ("none", "lidar", "thermal", "visual")
THERMAL_W, THERMAL_H = 640, 512
LIDAR_MAX_RANGE_M = 200.0


@dataclass(frozen=True, eq=False)
class EarlyFrame:
    """A composite (BGR order: B visual grey, G thermal, R LiDAR) with the visual frame's
    labels (``frame.image`` is the visual image), its condition and which channels hold
    data."""

    composite: np.ndarray  # (h, w, 3) uint8
    frame: DetFrame
    condition: str
    present: tuple[str, ...]


def random_early_spec(rng: np.random.Generator) -> dict[str, Any]:
    """A :func:`random_spec` frame with a condition, a LiDAR and a thermal camera."""
    spec = random_spec(rng, fog_probability=0.0)
    cond = str(rng.choice(CONDITIONS, p=CONDITION_P))
    heading = spec["scenario"]["own_ship"]["heading_deg"]
    spec["condition"] = cond
    spec["glare"] = True
    if cond == "fog":
        spec["fog_m"] = round(float(rng.uniform(150.0, 800.0)), 0)
    elif cond == "night":
        spec.update(light="night", deck_lights=bool(rng.uniform() < 0.5), sun_el_deg=-5.0)
    elif cond == "glare":
        spec.update(sun_az_deg=round((heading + float(rng.uniform(-15.0, 15.0))) % 360.0, 1),
                    sun_el_deg=round(float(rng.uniform(3.0, 10.0)), 1))
    cam = spec["mount"]
    f_th = float(rng.uniform(450.0, 800.0))
    spec["thermal"] = {
        "mount": {"x": round(cam["x"] - float(rng.uniform(0.0, 0.3)), 2),
                  "y": round(float(rng.uniform(-0.5, 0.5)), 2),
                  "z": round(cam["z"] + float(rng.uniform(-0.2, 0.3)), 2),
                  "pitch": cam["pitch"]},
        "camera": {"fx": round(f_th, 1), "fy": round(f_th, 1),
                   "cx": THERMAL_W / 2 + round(float(rng.uniform(-8, 8)), 1),
                   "cy": THERMAL_H / 2 + round(float(rng.uniform(-8, 8)), 1),
                   "width": THERMAL_W, "height": THERMAL_H},
        "radiometric": bool(rng.uniform() < 0.7),
        "ambient_k": round(float(rng.uniform(276.0, 300.0)), 2),
        "water_minus_k": round(float(rng.uniform(-1.0, 4.0)), 2),
        # the sea temperature told to the composite (a hull sensor, a forecast) or
        # estimated per frame from the image's lower half, as the strategy's options allow
        "water_known": bool(rng.uniform() < 0.5),
    }
    spec["lidar_mount"] = {"x": round(cam["x"] - float(rng.uniform(0.0, 0.6)), 2),
                           "y": round(float(rng.uniform(-0.3, 0.3)), 2),
                           "z": round(min(-0.8, cam["z"] + float(rng.uniform(0.3, 1.0))), 2)}
    return spec


def random_early_specs(n: int, seed: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng([seed, 3])
    return [random_early_spec(rng) for _ in range(n)]


def _lidar(spec: dict[str, Any]) -> tuple[np.ndarray, int]:
    """One XT32 rotation of the spec's scene: the obstacle points (body frame) and the
    instant half way through it (the camera's exposure)."""
    from edge.config import LidarPerceptionConfig, Mount, VesselConfig
    from edge.perception.lidar_pipeline import obstacle_mask
    from plugins.tools.fusion_scenes import nav_at
    from simulators.clock import SimClock
    from simulators.device import SimDeviceSpec
    from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
    from simulators.runner import parse_scenario
    from simulators.world import World

    world = World(parse_scenario(spec["scenario"]), 0)
    clock = SimClock(0, speed=0)
    sim = HesaiXt32Sim(SimDeviceSpec("lidar", "hesai_xt32", Mount(**spec["lidar_mount"]), None,
                                     Xt32SimOptions(rpm=600, return_mode="strongest",
                                                    gps_target=None, ptc_listen=None)),
                       world, clock)
    rev = max(1, int(spec["t_s"] * 10))
    xyz, refl, _ = sim.labelled_points(sim.render_frame(rev))
    t_ns = int(sim.rev_start_ns(rev) + sim.period_ns // 2)
    cfg = LidarPerceptionConfig(max_range_m=LIDAR_MAX_RANGE_M)
    keep = obstacle_mask(xyz, refl, cfg, VesselConfig(), nav_at(world, t_ns))
    return xyz[keep], t_ns


def _thermal(spec: dict[str, Any], t_ns: int) -> tuple[Any, Any]:
    """The thermal camera's image (ImageFrame) and rig at ``t_ns``."""
    from edge.config import Mount
    from edge.messages import ImageFrame
    from edge.perception.camera_model import CameraModel
    from edge.perception.camera_rig import mono_rig
    from simulators.camera import Intrinsics, camera_pose, render_view
    from simulators.camera_thermal import ThermalParams
    from simulators.runner import parse_scenario
    from simulators.world import World

    th = spec["thermal"]
    world = World(parse_scenario(spec["scenario"]), 0)
    mount = Mount(**th["mount"])
    k = Intrinsics(**th["camera"])
    amb = th["ambient_k"]
    params = ThermalParams(ambient_k=amb, water_k=amb - th["water_minus_k"],
                           agc_low_k=amb - 15.0, agc_high_k=amb + 15.0, netd_k=0.05)
    centre, rot = camera_pose(world, t_ns, mount.rotation(), mount.translation())
    mode = "thermal16" if th["radiometric"] else "thermal8"
    view = render_view(world, t_ns, centre, rot, k, spec.get("fog_m"),
                       spec.get("sun_az_deg", 150.0), spec.get("sun_el_deg", 25.0), mode=mode,
                       thermal=params, seed=(spec["seed"], 2))
    frame = ImageFrame("ir", t_ns, view.image, "mono16" if th["radiometric"] else "mono8",
                       radiometric=(0.01, 0.0) if th["radiometric"] else None)
    c = th["camera"]
    model = CameraModel(np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]]),
                        np.zeros(5), c["width"], c["height"], "ir")
    return frame, mono_rig("ir", mount, model, kind="thermal")


def visual_rig(spec: dict[str, Any]) -> Any:
    from edge.config import Mount
    from edge.perception.camera_model import CameraModel
    from edge.perception.camera_rig import mono_rig

    c = spec["camera"]
    model = CameraModel(np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]]),
                        np.zeros(5), c["width"], c["height"], "eo")
    return mono_rig("eo", Mount(**spec["mount"]), model)


def render_early(spec: dict[str, Any]) -> EarlyFrame:
    """Render one spec (:func:`random_early_spec`): visual, thermal and LiDAR at the same
    instant, registered into the visual camera."""
    from edge.messages import ImageFrame
    from edge.perception.composite import CompositeBuilder, CompositeOptions

    points, t_ns = _lidar(spec)
    spec = {**spec, "t_s": t_ns / 1e9}
    frame = render_frame(spec)
    th_frame, th_rig = _thermal(spec, t_ns)
    amb = spec["thermal"]["ambient_k"]
    water = amb - spec["thermal"]["water_minus_k"] if spec["thermal"]["water_known"] else None
    builder = CompositeBuilder(visual_rig(spec), th_rig, CompositeOptions(water_k=water))
    comp = builder(ImageFrame("eo", t_ns, frame.image, "bgr8"), thermal=th_frame,
                   points_body=points, points_t_ns=t_ns)
    unseen = _unseen(comp.image, frame, spec)
    if unseen.any():
        frame = DetFrame(frame.image, frame.boxes, frame.classes, frame.ignore | unseen,
                         frame.pixels, frame.truncated, frame.occluded, frame.range_m,
                         frame.spec)
    return EarlyFrame(comp.image, frame, spec["condition"], comp.present)


def _unseen(composite: np.ndarray, frame: DetFrame, spec: dict[str, Any]) -> np.ndarray:
    """Boxes no channel shows: no LiDAR pixel, no warm pixel and the visual hidden (night,
    or fog thicker than the target's range)."""
    out = np.zeros(len(frame.boxes), bool)
    cond = spec["condition"]
    for i, b in enumerate(frame.boxes):
        x0, y0, x1, y1 = (int(v) for v in b)
        sub = composite[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)]
        if sub.size == 0 or sub[..., 1:].any():
            continue
        fog = spec.get("fog_m")
        hidden = cond == "night" or (fog is not None and frame.range_m[i] > 0.8 * fog)
        out[i] = hidden
    return out


# --- training samples -----------------------------------------------------------------------

@dataclass(frozen=True)
class EarlySample:
    """A training composite, letterboxed to the network input: the visual plane as JPEG,
    the thermal and LiDAR planes as PNG; boxes in input pixels."""

    visual: bytes
    thermal: bytes
    lidar: bytes
    boxes: np.ndarray  # (M, 4) float32
    classes: np.ndarray  # (M,) int64
    ignore: np.ndarray  # (K, 4) float32


def to_early_sample(ef: EarlyFrame, input_hw: tuple[int, int] = (480, 640)) -> EarlySample:
    from edge.perception.detection2d import letterbox

    canvas, lb = letterbox(ef.composite, input_hw)
    quality = 70 + int(ef.frame.spec.get("seed", 0)) % 26
    planes = []
    for i, ext, args in ((0, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, quality]),
                         (1, ".png", [cv2.IMWRITE_PNG_COMPRESSION, 3]),
                         (2, ".png", [cv2.IMWRITE_PNG_COMPRESSION, 3])):
        ok, buf = cv2.imencode(ext, np.ascontiguousarray(canvas[:, :, i]), args)
        if not ok:
            raise RuntimeError("encoding a composite plane failed")
        planes.append(buf.tobytes())
    f = ef.frame
    xyxy = f.boxes * lb.scale + np.array([lb.pad_x, lb.pad_y] * 2, np.float32)
    return EarlySample(planes[0], planes[1], planes[2], xyxy[~f.ignore].astype(np.float32),
                       f.classes[~f.ignore], xyxy[f.ignore].astype(np.float32))


def decode_sample(s: EarlySample) -> np.ndarray:
    """The letterboxed composite (BGR order) of a sample."""
    planes = []
    for b in (s.visual, s.thermal, s.lidar):
        p = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_GRAYSCALE)
        if p is None:
            raise ValueError("a training sample's plane does not decode")
        planes.append(p)
    return cv2.merge(planes)


def fail_channels(imgs: list[np.ndarray], rng: np.random.Generator, blank_p: float,
                  frozen_p: float) -> None:
    """Paper 003's sensor-failure augmentation, in place: each channel of each image is
    blanked with ``blank_p`` or frozen (the same plane of another image of the batch: a stuck
    stream shows another moment) with ``frozen_p``; one channel always survives."""
    n = len(imgs)
    for i, img in enumerate(imgs):
        u = rng.uniform(size=3)
        blank = u < blank_p
        frozen = (u >= blank_p) & (u < blank_p + frozen_p) & (n > 1)
        if blank.all():
            blank[int(rng.integers(0, 3))] = False
        for c in np.flatnonzero(blank):
            img[:, :, c] = 0
        for c in np.flatnonzero(frozen):
            j = (i + 1 + int(rng.integers(0, n - 1))) % n
            img[:, :, c] = imgs[j][:, :, c]


def _jitter_visual(plane: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast and noise of the grey visual plane only (the others are
    measurements, not exposures)."""
    mean = float(plane[::8, ::8].mean())
    v = np.arange(256, dtype=np.float32)
    lut = np.clip((v - mean) * rng.uniform(0.7, 1.3) + mean + rng.uniform(-25, 25), 0, 255)
    out = cv2.LUT(plane, lut.astype(np.uint8))
    sigma = rng.uniform(0.0, 5.0)
    if sigma > 0.5:
        noise = rng.normal(0.0, sigma, plane.shape[:2]).astype(np.float32)
        out = np.clip(out.astype(np.float32) + noise, 0, 255).astype(np.uint8)
    return out


def make_early_batch(samples: Sequence[EarlySample], rng: np.random.Generator,
                     augment: bool = True, blank_p: float = 0.15, frozen_p: float = 0.05
                     ) -> dict[str, Any]:
    """:func:`plugins.tools.train_detector.make_batch` for composites: flips, the visual
    plane's jitter and the failure augmentation; channels go in as the detector plugin feeds
    them (BGR memory turned RGB: R = LiDAR, G = thermal, B = visual)."""
    from plugins.tools.train_detector import stack_batch

    imgs, boxes, classes, ignores = [], [], [], []
    for s in samples:
        img = decode_sample(s)
        b, ig = s.boxes.copy(), s.ignore.copy()
        if augment:
            if rng.uniform() < 0.5:
                img = np.ascontiguousarray(img[:, ::-1])
                w = img.shape[1]
                b[:, [0, 2]] = w - b[:, [2, 0]]
                ig[:, [0, 2]] = w - ig[:, [2, 0]]
            img[:, :, 0] = _jitter_visual(img[:, :, 0], rng)
        imgs.append(img)
        boxes.append(b)
        classes.append(s.classes)
        ignores.append(ig)
    if augment:
        fail_channels(imgs, rng, blank_p, frozen_p)
    return stack_batch(imgs, boxes, classes, ignores)


def blanked(composite: np.ndarray, channel: str) -> np.ndarray:
    """The composite with one channel (lidar, thermal, visual) dead, as the strategy builds
    it then; ``none`` returns it as it is."""
    from edge.perception.composite import PLANE

    if channel == "none":
        return composite
    out = composite.copy()
    out[:, :, PLANE[channel]] = 0
    return out

