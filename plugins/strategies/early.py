"""The "early" strategy (paper 003): one detector on a composite of all three sensors.

Each tick builds the composite (:class:`edge.perception.composite.CompositeBuilder`) in the
reference camera's geometry (the first of ``cameras``, a visual one): R the LiDAR's obstacle
points as depth, G the thermal camera's image binarised and warped into the reference, B
the visual image in grey. The detector (default ``camera_yolo_early.onnx``, trained by
``edge train-detector --input early`` with channels blanked and frozen) finds boxes on it;
each box is placed as ``late`` places its boxes (the nearest dense mode of the LiDAR points
inside it and the clusters they belong to; camera-only from the bottom edge where the LiDAR
has none), bearing from the box, class from the detector. Clusters no box claims stay
LiDAR detections, so targets outside the camera's view are still reported.

Degradation: a dead channel is blanked, never waited for, and the level says which one is
missing: ``early`` (all three), ``early_no_thermal``, ``early_no_visual``, ``early_no_lidar``,
``early_visual_only``, ``early_thermal_only``; ``lidar`` is the LiDAR path (both cameras dead,
or the frame budget stepping down); ``idle`` when nothing is there. A channel is dead when
its sensor sent nothing fresh, when its image does not fit its calibration (counted per
camera, logged once), when it is frozen (the same picture repeating for ``frozen_s``:
:mod:`edge.perception.frozen`; counted) or when the composite refuses it (a radiometric
frame without its kelvin mapping; counted per channel, logged once). The detector's boxes
are searched while the tick's own thread clusters the LiDAR (``threads`` >= 2).
"""

from __future__ import annotations

import logging
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from edge.config import StrategySpec
from edge.equip import DetectorRef
from edge.hookspecs import hookimpl
from edge.messages import Bundle, Detection, ImageFrame
from edge.perception.camera_rig import CameraRig
from edge.perception.composite import Composite, CompositeBuilder, CompositeOptions
from edge.perception.detection2d import DEFAULT_EARLY_MODEL, Box2D
from edge.perception.frozen import FrozenStreams
from edge.strategy import Level, StageClock
from plugins.strategies.late import LIDAR_NEED, LateOptions, LateStrategy, LidarFrame

_LOG = logging.getLogger(__name__)
CHANNELS = ("lidar", "visual", "thermal")


def level_name(have: set[str]) -> str:
    """The level of a tick whose live channels are ``have``."""
    missing = [c for c in CHANNELS if c not in have]
    if not missing:
        return "early"
    if len(missing) == 1:
        return f"early_no_{missing[0]}"
    if have == {"lidar"}:
        return "lidar"
    if len(have) == 1:
        return f"early_{next(iter(have))}_only"
    return "idle"


# every level and the channels it runs on, best first: the budget's rungs, then the
# fallbacks the sensors force
LEVELS: dict[str, tuple[str, ...]] = {
    "early": CHANNELS, "lidar": ("lidar",),
    "early_no_thermal": ("lidar", "visual"), "early_no_visual": ("lidar", "thermal"),
    "early_no_lidar": ("visual", "thermal"), "early_visual_only": ("visual",),
    "early_thermal_only": ("thermal",), "idle": ()}
NAMES = tuple(LEVELS)
BUDGET = ("early", "lidar")


class EarlyOptions(LateOptions):
    CAMERA_FIELDS: ClassVar[dict[str, str]] = {"cameras": "camera", "thermal": "thermal"}
    DETECTOR_FIELDS: ClassVar[tuple[str, ...]] = ("detector",)

    cameras: list[str] = Field(default_factory=list, min_length=1, max_length=1,
                               description="the reference (visual) camera the composite is "
                                           "built in")
    thermal: str | None = Field(None, description="the thermal camera of the composite's G "
                                                  "channel (none: always early_no_thermal)")
    detector: DetectorRef = Field(DetectorRef(plugin="onnx", model=str(DEFAULT_EARLY_MODEL)),
                                  description="the detector of the composite")
    composite: CompositeOptions = Field(default_factory=CompositeOptions,
                                        description="how the composite is built")
    frozen_s: float = Field(1.0, gt=0.0, description="a camera whose frames repeat the same "
                                                     "picture for this long is dead (stuck)")
    camera_only_min_score: float = Field(
        0.5, ge=0.0, le=1.0, description="a box no LiDAR point supports is reported (camera-"
        "only) from this score up: the composite's detector fires on warm or lit clutter the "
        "visual one never sees (harness, every sensor alive: 4.7 false targets a minute at the "
        "detector's 0.25, 11 at night; 1.9 and 0 at 0.5, recall unchanged)")
    pipeline: Literal["inline"] = Field(
        "inline", description="early builds and detects in the tick (no camera worker yet)")


class EarlyStrategy(LateStrategy):
    """Early fusion: the detector on paper 003's composite, boxes placed by the LiDAR."""

    quality_levels = ("early", "lidar")  # type: ignore[assignment]
    pipelined_levels: ClassVar[frozenset[str]] = frozenset()

    def __init__(self, spec: StrategySpec) -> None:
        super().__init__(spec)
        self.options: EarlyOptions = spec.options  # type: ignore[assignment]
        o = self.options
        self.reference: CameraRig | None = spec.cameras.get(o.cameras[0])
        self.thermal_rig: CameraRig | None = spec.cameras.get(o.thermal) if o.thermal else None
        lidar = self.lidar_need
        ref = o.cameras[0]
        needs = {"lidar": lidar, "visual": ref, "thermal": o.thermal or "thermal"}
        levels = [Level(name, frozenset(needs[c] for c in chans),
                        budget=name in BUDGET) for name, chans in LEVELS.items()]
        self.set_levels(levels)
        self.unavailable.pop("late", None)
        if "detector" not in spec.detectors:
            why = "; ".join(spec.problems.values()) or "no detector"
            for name in NAMES:
                if name.startswith("early"):
                    self.unavailable[name] = why
        self.builder: CompositeBuilder | None = None
        if self.reference is not None:
            self.builder = CompositeBuilder(self.reference, self.thermal_rig, o.composite)
        self.frozen = FrozenStreams(o.frozen_s)
        self.composite_refused: dict[str, int] = {}
        self._last_problem: dict[str, tuple[str, int, int]] = {}
        self.last_composite: Composite | None = None

    def status(self) -> dict[str, Any]:
        return {**super().status(), "frozen_frames": dict(self.frozen.frozen_frames),
                "freezes": dict(self.frozen.freezes),
                "composite_refused": dict(self.composite_refused)}

    @staticmethod
    def _detector_key(rig: CameraRig) -> str:
        return "detector"

    # -- what the bundle offers ---------------------------------------------------------------

    def _image(self, bundle: Bundle, rig: CameraRig | None, have: set[str], channel: str
               ) -> ImageFrame | None:
        """The rig's fresh, usable, unfrozen image of this bundle, or None."""
        if rig is None or rig.name not in have or self.builder is None:
            return None
        frame = bundle.images.get(rig.image_stream)
        if frame is None or self.frozen.check(rig.image_stream, frame):
            return None
        why = self.builder.thermal_problem(frame) if channel == "thermal" else \
            self.builder.visual_problem(frame)
        if why is not None:
            ident = (channel, frame.t_ns, frame.frame_id)  # channels() runs twice a tick
            if self._last_problem.get(channel) != ident:
                self._last_problem[channel] = ident
                n = self.composite_refused.get(channel, 0) + 1
                self.composite_refused[channel] = n
                if n == 1:
                    _LOG.error("early: the %s channel is blanked (counted from now on): %s",
                               channel, why)
            return None
        return frame

    def channels(self, bundle: Bundle) -> tuple[set[str], ImageFrame | None, ImageFrame | None]:
        """The live channels of the bundle and the visual and thermal images behind them."""
        have = self.present(bundle)
        visual = self._image(bundle, self.reference, have, "visual")
        thermal = self._image(bundle, self.thermal_rig, have, "thermal")
        live = {c for c, ok in (("lidar", LIDAR_NEED in have),
                                ("visual", visual is not None),
                                ("thermal", thermal is not None)) if ok}
        return live, visual, thermal

    def select_level(self, bundle: Bundle, cap: int = 0) -> int:
        """The level the live channels allow (see the module); the budget's cap at ``lidar``
        or below runs the LiDAR path when there is a LiDAR frame."""
        live, _, _ = self.channels(bundle)
        name = level_name(live)
        if (cap >= NAMES.index("lidar") and "lidar" in live) or (
                name in self.unavailable and "lidar" in live):
            name = "lidar"
        if name in self.unavailable:
            name = "idle"
        return NAMES.index(name)

    # -- one tick -----------------------------------------------------------------------------

    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Detection]:
        self._obstacles = None  # until lidar_frame() runs on this bundle
        level = self.levels[quality].name if 0 <= quality < len(self.levels) else "idle"
        if level == "idle" or self.builder is None or self.reference is None:
            return []
        if level == "lidar":
            return list(self.lidar_frame(bundle, clock).detections)
        live, visual, thermal = self.channels(bundle)
        obstacle = self.obstacle_points(bundle, clock) if "lidar" in live else None
        points = obstacle[0][obstacle[2]] if obstacle is not None else None
        job: Future[list[Box2D]] | None = None
        clk = StageClock()
        if self.options.threads >= 2:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.options.threads - 1,
                                                thread_name_prefix=f"{self.spec.name}-detect")
            job = self._pool.submit(self._composite_boxes, bundle, visual, thermal, points, clk)
        try:
            frame = self.lidar_frame(bundle, clock, obstacle) if obstacle is not None else \
                LidarFrame(bundle.t_ns, np.empty((0, 3), np.float32), np.empty(0, np.float32))
        finally:
            if job is not None:
                with clock.stage("detect_wait"):
                    boxes = job.result()
                for name, cost in clk.costs.items():
                    clock.costs[name] = clock.costs.get(name, 0.0) + cost
        if job is None:
            boxes = self._composite_boxes(bundle, visual, thermal, points, clock)
        rig = self.reference
        # the composite is in the reference's geometry at its image's time (the bundle's
        # without a usable image), where the boxes are
        t_img = visual.t_ns if visual is not None else bundle.t_ns
        fused, used, unsupported = self.fuse_boxes(bundle, frame, rig, boxes, clock,
                                                   image_t_ns=t_img)
        alone: list[Detection] = []
        unsupported = [b for b in unsupported if b.score >= self.options.camera_only_min_score]
        if self.options.camera_only and unsupported:
            with clock.stage("camera_only"):
                alone = self.camera_only(bundle, rig, unsupported)
        lidar = [d for i, d in enumerate(frame.detections) if i not in used]
        return lidar + fused + alone

    def _composite_boxes(self, bundle: Bundle, visual: ImageFrame | None,
                         thermal: ImageFrame | None, points: np.ndarray | None,
                         clock: StageClock) -> list[Box2D]:
        """Build the composite of the live channels and run the detector on it."""
        assert self.builder is not None
        assert self.reference is not None
        poses = bundle.poses if self.options.motion_compensation else None
        with clock.stage("composite"):
            comp = self.builder(visual, thermal=thermal, points_body=points,
                                points_t_ns=bundle.t_ns, t_ns=bundle.t_ns, poses=poses)
        self.last_composite = comp
        for channel, why in comp.problems.items():
            n = self.composite_refused.get(channel, 0) + 1
            self.composite_refused[channel] = n
            if n == 1:
                _LOG.error("early: the %s channel is refused and blanked (counted from now "
                           "on): %s", channel, why)
        if not comp.present:
            return []
        carrier = ImageFrame(self.reference.name, visual.t_ns if visual is not None else
                             bundle.t_ns, comp.image, "bgr8")
        return self.detect_image(self.reference, carrier, clock)

    def _fused_detection(self, frame: LidarFrame, sel: np.ndarray, mine: list[int],
                         box: Box2D, rig: CameraRig) -> Detection:
        """``late``'s placement, with the detector's class (it saw all three channels)."""
        det = super()._fused_detection(frame, sel, mine, box, rig)
        return replace(det, class_name=box.class_name, class_prob=float(box.score))


@hookimpl
def edge_register_strategies(catalog: Any) -> None:
    catalog.add("early", EarlyStrategy, options=EarlyOptions,
                summary="early fusion (paper 003): one detector on the LiDAR depth, thermal "
                        "and visual composite; boxes placed by the LiDAR, any channel may die")
