"""Labelled camera frames for the 2D detector, rendered from random simulated scenarios.

Each frame is one random scenario seen by one random forward camera: one to six targets of
the five classes at 10..300 m (log-uniform, so near and far are both common) and at
bearings within the camera's field of view (a little beyond it too, so some are cut by the
image border), with random size, course (hence aspect), own-ship heading and attitude
(roll, pitch and heave from the scenario's waves at a random phase), camera height and
tilt, intrinsics near 640x480 with f = 500..900 px, sun and, on some frames, light fog.

The labels come from the renderer's ground-truth mask: each target's box is the tight box
of its visible pixels. ``occluded`` is the share of the target's own silhouette inside the
image (its above-water faces filled as the renderer fills them, nothing in front) that other
targets hide; ``truncated`` the share of its solids' projected box that falls outside the
image. A target with fewer than ``min_pixels`` visible pixels, truncated by more than
``max_truncation`` or hidden by more than ``max_occlusion`` is marked ``ignore``: it is no
training target, and evaluation neither asks for it nor punishes a detection on it (VOC's
"difficult"). Frames are a pure function of their spec, so a set is
reproducible from its seed whatever the number of worker processes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from edge.perception.dataset import random_size
from edge.progress import Progress

CLASSES: tuple[str, ...] = ("motor_boat", "sailing_boat", "ship", "buoy", "quay")
# how often each class is drawn: buoys are small and often unseen, so a little more often
CLASS_WEIGHTS = np.array([1.0, 1.0, 0.9, 1.2, 1.0])
MIN_PIXELS = 20
MAX_TRUNCATION = 0.6
MAX_OCCLUSION = 0.8
T = TypeVar("T")


@dataclass(frozen=True, eq=False)
class DetFrame:
    """One labelled frame: BGR image and one row per visible target (boxes in pixels)."""

    image: np.ndarray  # (h, w, 3) uint8 BGR
    boxes: np.ndarray  # (M, 4) float32 x0, y0, x1, y1 (pixel edges: columns 10..19 -> 10, 20)
    classes: np.ndarray  # (M,) int64 index into CLASSES
    ignore: np.ndarray  # (M,) bool: too small or mostly clipped
    pixels: np.ndarray  # (M,) int64 visible pixels
    truncated: np.ndarray  # (M,) float32 0..1
    occluded: np.ndarray  # (M,) float32 0..1
    range_m: np.ndarray  # (M,) float32
    spec: dict[str, Any] = field(default_factory=dict)

    def labels(self) -> tuple[np.ndarray, np.ndarray]:
        """The training targets: boxes and classes of the rows not ignored."""
        keep = ~self.ignore
        return self.boxes[keep], self.classes[keep]


def random_spec(rng: np.random.Generator, fog_probability: float = 0.25,
                n_targets: tuple[int, int] = (1, 6), range_m: tuple[float, float] = (10.0, 300.0),
                ) -> dict[str, Any]:
    """A random frame: scenario dict (the simulator's schema), camera, time, weather."""
    width = int(rng.choice([640, 640, 640, 608, 672]))
    height = width * 3 // 4
    f = float(rng.uniform(500.0, 900.0))
    cam = {"fx": round(f, 1), "fy": round(f * float(rng.uniform(0.99, 1.01)), 1),
           "cx": round(width / 2 + float(rng.uniform(-15, 15)), 1),
           "cy": round(height / 2 + float(rng.uniform(-12, 12)), 1),
           "width": width, "height": height}
    half_fov = math.degrees(math.atan(width / 2 / f))
    heading = float(rng.uniform(0.0, 360.0))
    targets = []
    p = CLASS_WEIGHTS / CLASS_WEIGHTS.sum()
    for i in range(int(rng.integers(n_targets[0], n_targets[1] + 1))):
        cls = CLASSES[int(rng.choice(len(CLASSES), p=p))]
        size = random_size(cls, rng)
        r_min = max(range_m[0], 0.55 * size["length"] + 6.0)
        r = math.exp(rng.uniform(math.log(min(r_min, range_m[1] - 1.0)), math.log(range_m[1])))
        rel = float(rng.uniform(-1.1, 1.1)) * half_fov
        targets.append({"id": f"t{i}", "class": cls,
                        "position": {"range": round(r, 2),
                                     "bearing_deg": round((heading + rel) % 360.0, 2)},
                        "course_deg": round(float(rng.uniform(0.0, 360.0)), 1), "size": size})
    sea = float(rng.uniform(0.0, 1.0))
    fog = float(rng.uniform(300.0, 2000.0)) if rng.uniform() < fog_probability else None
    period = round(float(rng.uniform(4.0, 9.0)), 2)
    return {
        "scenario": {
            "origin": {"lat": 63.44, "lon": 10.4},
            "own_ship": {"heading_deg": round(heading, 1), "speed_mps": 0.0,
                         "waves": {"roll_amp_deg": round(8.0 * sea, 2),
                                   "pitch_amp_deg": round(4.0 * sea, 2),
                                   "heave_amp_m": round(0.4 * sea, 2), "period_s": period}},
            "targets": targets},
        "mount": {"x": round(float(rng.uniform(0.0, 5.0)), 2),
                  "z": round(-float(rng.uniform(1.5, 6.0)), 2),
                  "pitch": round(float(rng.uniform(-3.0, 1.0)), 2)},
        "camera": cam,
        "t_s": round(float(rng.uniform(0.0, period)), 3),
        "fog_m": None if fog is None else round(fog, 0),
        "sun_az_deg": round(float(rng.uniform(0.0, 360.0)), 1),
        "sun_el_deg": round(float(rng.uniform(5.0, 60.0)), 1),
        "seed": int(rng.integers(0, 2**31 - 1)),  # for what is drawn after rendering
    }


def random_specs(n: int, seed: int, fog_probability: float = 0.25) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    return [random_spec(rng, fog_probability) for _ in range(n)]


def silhouettes(world: Any, t_ns: int, centre: np.ndarray, rot: np.ndarray, k: Any
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each target alone, as if nothing hid it: its above-water solids' faces filled the way
    the renderer fills them (pinhole), giving the pixels it would cover inside the image
    ``(n,)``, the image box of its corners ``(n, 4)`` (unclipped) and whether a corner lies
    behind the camera ``(n,)``."""
    from simulators.camera_lens import project
    from simulators.camera_render import FACE_NORMALS, FACES, box_corners, fill_face, target_boxes

    scene = world.scene(t_ns)
    n = len(world.targets)
    lo = np.full((n, 2), np.inf)
    hi = np.full((n, 2), -np.inf)
    behind = np.zeros(n, bool)
    solids: dict[int, list[tuple[np.ndarray, np.ndarray, float]]] = {}
    for c, half, yaw, label in target_boxes(scene):
        solids.setdefault(label, []).append((c, half, yaw))
    area = np.zeros(n, np.int64)
    for label, parts in solids.items():
        polys = []
        for c, half, yaw in parts:
            corners, rz = box_corners(c, half, yaw)
            corners[:, 2] = np.minimum(corners[:, 2], 0.0)  # what is under water is not seen
            uv, z = project(corners, centre, rot, k)  # k: the set's pinhole intrinsics
            behind[label] |= bool(np.any(z <= 0.05))
            front = z > 0.05
            if front.any():
                lo[label] = np.minimum(lo[label], uv[front].min(axis=0))
                hi[label] = np.maximum(hi[label], uv[front].max(axis=0))
            for face, nrm in zip(FACES, FACE_NORMALS @ rz.T, strict=True):
                if nrm @ (corners[face[0]] - centre) >= 0 or np.any(z[list(face)] < 0.05):
                    continue
                polys.append(uv[list(face)])
        if not polys:
            continue
        pts = np.concatenate(polys)
        x0, y0 = np.maximum(np.floor(pts.min(axis=0)).astype(int), 0)
        x1 = min(int(np.ceil(pts[:, 0].max())) + 1, k.width)
        y1 = min(int(np.ceil(pts[:, 1].max())) + 1, k.height)
        if x0 >= x1 or y0 >= y1:
            continue
        sub = np.zeros((y1 - y0, x1 - x0), np.uint8)
        for poly in polys:
            fill_face(sub, poly, x0, y0)  # the pixels the renderer draws of each face
        area[label] = int(np.count_nonzero(sub))
    return area, np.concatenate([lo, hi], axis=1), behind


def _area(b: np.ndarray) -> np.ndarray:
    return np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)


def mask_boxes(mask: np.ndarray, n_targets: int) -> tuple[np.ndarray, np.ndarray]:
    """Tight boxes ``(n, 4)`` of every target index's pixels and their pixel counts ``(n,)``
    (rows of absent targets are zero)."""
    ys, xs = np.nonzero(mask >= 0)
    lab = mask[ys, xs].astype(np.int64)
    count = np.bincount(lab, minlength=n_targets)[:n_targets]
    boxes = np.zeros((n_targets, 4))
    big = np.iinfo(np.int64).max
    x0 = np.full(n_targets, big)
    y0 = np.full(n_targets, big)
    x1 = np.full(n_targets, -1)
    y1 = np.full(n_targets, -1)
    np.minimum.at(x0, lab, xs)
    np.minimum.at(y0, lab, ys)
    np.maximum.at(x1, lab, xs)
    np.maximum.at(y1, lab, ys)
    seen = count > 0
    boxes[seen] = np.stack([x0, y0, x1 + 1, y1 + 1], axis=1)[seen]
    return boxes, count


def render_frame(spec: dict[str, Any], min_pixels: int = MIN_PIXELS,
                 max_truncation: float = MAX_TRUNCATION,
                 max_occlusion: float = MAX_OCCLUSION) -> DetFrame:
    """Render one spec (from :func:`random_spec`) and label it from the ground-truth mask.
    Optional keys ``light`` (day, dusk, night), ``glare`` and ``deck_lights`` are the
    camera simulator's (absent: daylight, no glare)."""
    from edge.config import Mount
    from simulators.camera import Intrinsics, camera_pose, render_view
    from simulators.runner import parse_scenario
    from simulators.world import World

    sc = parse_scenario(spec["scenario"])
    world = World(sc, 0)
    t_ns = round(spec["t_s"] * 1e9)
    mount = Mount(**spec["mount"])
    k = Intrinsics(**spec["camera"])
    centre, rot = camera_pose(world, t_ns, mount.rotation(), mount.translation())
    view = render_view(world, t_ns, centre, rot, k, spec.get("fog_m"),
                       spec.get("sun_az_deg", 150.0), spec.get("sun_el_deg", 25.0),
                       light=spec.get("light", "day"), glare=bool(spec.get("glare", False)),
                       deck_lights=bool(spec.get("deck_lights", False)))
    n = len(sc.targets)
    boxes, pixels = mask_boxes(view.mask, n)
    alone, proj, behind = silhouettes(world, t_ns, centre, rot, k)
    image_box = np.array([[0.0, 0.0, k.width, k.height]])
    inside = np.concatenate([np.maximum(proj[:, :2], image_box[:, :2]),
                             np.minimum(proj[:, 2:], image_box[:, 2:])], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        trunc = 1.0 - _area(inside) / _area(proj)
        occ = 1.0 - pixels / alone
    trunc = np.clip(np.nan_to_num(trunc, nan=1.0), 0.0, 1.0)
    # a target partly behind the camera fills much of the view: mostly clipped
    trunc = np.where(behind, np.maximum(trunc, 0.75), trunc)
    occ = np.clip(np.nan_to_num(occ, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 1.0)
    seen = np.flatnonzero(pixels > 0)
    own = world.own_state(t_ns)["ned"][:2]
    rng_m = np.linalg.norm(world.target_ned(t_ns) - own, axis=1)
    cls = np.array([CLASSES.index(t.cls) for t in sc.targets], np.int64)
    ignore = (pixels < min_pixels) | (trunc > max_truncation) | (occ > max_occlusion)
    return DetFrame(view.image, boxes[seen].astype(np.float32), cls[seen], ignore[seen],
                    pixels[seen].astype(np.int64), trunc[seen].astype(np.float32),
                    occ[seen].astype(np.float32), rng_m[seen].astype(np.float32), spec)


def _identity(frame: DetFrame) -> DetFrame:
    return frame


def _job(spec: dict[str, Any], transform: Callable[[Any], T],
         render: Callable[[dict[str, Any]], Any]) -> T:
    return transform(render(spec))


def render_set(specs: Sequence[dict[str, Any]], jobs: int = 1,
               transform: Callable[[Any], Any] = _identity,
               progress: bool | Callable[[int, int, float, str], None] = True,
               render: Callable[[dict[str, Any]], Any] = render_frame) -> list[Any]:
    """Render every spec (``jobs`` worker processes), in order; ``transform`` runs in the
    worker on each frame (e.g. to compress it) and must be picklable when ``jobs`` > 1, as
    ``render`` (default :func:`render_frame`; the early composites have their own)."""
    from functools import partial

    report = Progress() if progress is True else progress
    out: list[Any] = []
    t0 = time.monotonic()
    job = partial(_job, transform=transform, render=render)
    if jobs > 1 and len(specs) > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for res in pool.map(job, specs, chunksize=8):
                out.append(res)
                if callable(report):
                    report(len(out), len(specs), t0, "")
    else:
        for spec in specs:
            out.append(job(spec))
            if callable(report):
                report(len(out), len(specs), t0, "")
    return out
