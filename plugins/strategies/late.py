"""The "late" strategy (paper 002): camera boxes meet the LiDAR's clusters.

Each detection camera's 2D boxes are matched to the LiDAR: the frame's obstacle points are
projected into the image at the image's own time, the box keeps the nearest dense mode of
its points' depths (not their mean, which the water in front and the quay behind pull), and
the cluster(s) those points belong to give the position, with the same box fit the LiDAR
path uses; the class is the LiDAR classifier's and the detector's fused
(:func:`edge.perception.late_fusion.fuse_class`). Clusters no box claims stay LiDAR
detections; boxes no LiDAR point supports become camera-only detections placed where the
box's bottom edge meets the sea. The 2D detector runs on the tick's thread pool (option
``threads``; onnxruntime releases the GIL) while the tick's own thread does the LiDAR stage:
``detect`` is timed in the detector's thread, ``detect_wait`` is what the tick waited for it.

With ``pipeline: threaded`` (or ``previous``) the detector is off the tick altogether
(:mod:`edge.camera_worker`): each image's boxes are found on a worker thread from the tick
that first holds the image, and a tick fuses its LiDAR frame with the freshest finished boxes,
the points projected at that image's own time, camera-only positions levelled with the nav of
the image's own tick and moved to the bundle's time. ``inline`` (the default) detects in
the tick as above: on a loaded two-core box (the simulators beside the daemon, ticks 300 to
600 ms apart) half of ``mid``'s pipelined ticks found only results older than
``camera_max_age`` and ran LiDAR-only, which ``inline`` ticks do not. The harness pins
``inline`` whatever the default.
The ``camera`` level (no LiDAR) always detects in the tick: there is nothing to overlap
with, and its ticks are the camera's own frames. A pipelined tick reports the level
that ran: ``late`` only when it fused some camera's fresh result, ``lidar`` when none was
fresh (its detections are the LiDAR's alone); the load of the worker
(:meth:`edge.camera_worker.CameraWorker.load`) goes to the frame budget on the tick's clock.

Levels, best first: ``late`` needs the master LiDAR's frame and an image of the first
detection camera; ``lidar`` the master's frame; ``camera`` nothing (camera-only from
whatever images the bundle has). The strategy is not told which sensor is the master, so
its frame appears in the needs as ``"lidar"``: the scheduler gives a bundle clouds only on
a master tick (a camera-driven tick has ``clouds == {}``).
"""

from __future__ import annotations

import logging
from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from pydantic import Field, model_validator
from scipy.spatial import cKDTree

from edge.camera_worker import CameraMode, CameraResult, CameraWorker
from edge.config import StrategySpec
from edge.equip import DetectorRef
from edge.hookspecs import hookimpl
from edge.messages import Bundle, Detection, ImageFrame, NavState
from edge.perception.camera_rig import CameraRig
from edge.perception.cluster import Cluster
from edge.perception.detection2d import Box2D
from edge.perception.late_fusion import (
    CAMERA_MAX_RANGE_M,
    camera_only_position,
    contained_clusters,
    fuse_class,
    nearest_dense_mode,
)
from edge.perception.lidar_pipeline import detections_from, obstacle_mask, segment
from edge.perception.motion import to_time
from edge.perception.obstacles import measure_cluster
from edge.perception.projection import (
    Projection,
    box_point_indices,
    project_points,
    project_points_at,
)
from edge.strategy import Level, StageClock
from plugins.strategies.lidar import LidarStrategy, LidarStrategyOptions

_LOG = logging.getLogger(__name__)

# a cluster wholly inside a box joins its object when it starts no further behind the
# range mode than this (metres, or this share of the range)
CONTAINED_SLACK_M = 5.0
CONTAINED_SLACK_SHARE = 0.1
LIDAR_NEED = "lidar"  # the master LiDAR's frame, in the levels' needs (see the module doc)
# started detections of one tick: camera name -> (its job, the clock it is timed on)
Detections = dict[str, tuple["Future[list[Box2D]]", StageClock]]
# a pipelined tick's camera results: (rig, job kind, its freshest finished result or None)
Taken = list[tuple[CameraRig, str, "CameraResult[Any] | None"]]


@dataclass(frozen=True)
class CameraJob:
    """What a camera frame's job needs: its rig, the frames (one image, or a stereo pair's
    left and right) and the nav state of the tick that started it (the attitude at about
    the image's time, for camera-only ranges)."""

    kind: str  # "boxes" or, for mid, "stereo"
    rig: CameraRig
    frames: tuple[ImageFrame, ...]
    nav: NavState | None


@dataclass(frozen=True)
class CameraBoxes:
    """A finished detection job: the boxes and the nav state of the tick that started it."""

    boxes: list[Box2D]
    nav: NavState | None


class LateOptions(LidarStrategyOptions):
    CAMERA_FIELDS: ClassVar[dict[str, str]] = {"cameras": "camera", "thermal": "thermal"}
    DETECTOR_FIELDS: ClassVar[tuple[str, ...]] = ("detector", "thermal_detector")

    cameras: list[str] = Field(default_factory=list,
                               description="detection cameras (visual), the first one best")
    thermal: str | None = Field(None, description="a thermal camera, read by the thermal "
                                                  "detector")
    detector: DetectorRef = Field(DetectorRef(plugin="onnx"),
                                  description="the 2D detector of the visual cameras")
    thermal_detector: DetectorRef = Field(DetectorRef(plugin="thermal_hotspot"),
                                          description="the 2D detector of the thermal camera")
    camera_only: bool = Field(True, description="report boxes without LiDAR support, placed "
                                                "where their bottom edge meets the sea")
    camera_only_max_range_m: float = Field(CAMERA_MAX_RANGE_M, gt=0.0)
    camera_only_max_error: float = Field(
        0.3, gt=0.0, description="drop a camera-only detection whose range error (1 sigma) is "
        "more than this share of its range: no target rather than one tens of metres off "
        "(far out, or with roll and pitch assumed level)")
    min_box_points: int = Field(3, ge=1, description="LiDAR points a box needs to be fused")
    min_cluster_share: float = Field(
        0.25, gt=0.0, le=1.0, description="a cluster joins a box holding this share of its mode")
    threads: int = Field(
        2, ge=1, le=8, description="threads one tick uses: the 2D detector runs on the others "
                                   "while this one does the LiDAR stage (and mid's stereo); "
                                   "1 runs everything in turn (a one-core budget study)")
    pipeline: CameraMode = Field(
        "inline", description="where the camera work runs: inline (in the tick, which waits "
        "for it), threaded (on a worker thread from the tick that first holds the image; a "
        "tick fuses the freshest finished result and never waits, and its load counts in "
        "the frame budget) or previous (the result of the frame an earlier tick started, "
        "waited for: deterministic)")
    camera_max_age: float = Field(
        1.5, gt=0.0, description="a pipelined camera result older than this many camera "
                                 "frame intervals is not used")

    def own_cameras(self) -> list[str]:
        """Cameras a subclass's options name besides ``cameras`` (a stereo pair)."""
        return []

    @model_validator(mode="after")
    def _some_camera(self) -> LateOptions:
        if not self.cameras and not self.own_cameras():
            raise ValueError("cameras: name at least one detection camera")
        return self


@dataclass(frozen=True)
class LidarFrame:
    """One bundle's LiDAR, as late fusion needs it, all in the body frame at ``t_ns``.

    ``points``/``intensity``: the obstacle points (range-limited, hull, water and spray
    removed), the ones projected into the cameras; ``clusters`` and ``detections``: the
    LiDAR path's clusters and their detections, same order (clusters longer than the
    configured maximum dropped from both).
    """

    t_ns: int
    points: np.ndarray  # (N, 3) float32
    intensity: np.ndarray  # (N,) float32
    clusters: list[Cluster] = field(default_factory=list)
    detections: list[Detection] = field(default_factory=list)
    link_m: float = 0.35  # a point further than this from every cluster point is in none
    _tree: list[Any] = field(default_factory=list, repr=False)  # lazily built KD tree

    def cluster_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Every cluster's points, concatenated, and the cluster index of each."""
        if not self.clusters:
            return np.empty((0, 3), np.float32), np.empty(0, np.int64)
        xyz = np.concatenate([c.xyz for c in self.clusters]).astype(np.float32)
        labels = np.repeat(np.arange(len(self.clusters)), [len(c.xyz) for c in self.clusters])
        return xyz, labels

    @property
    def empty(self) -> bool:
        return len(self.points) == 0

    def cluster_of(self, indices: np.ndarray) -> np.ndarray:
        """The cluster index of each of ``points[indices]``, -1 for none (the clusters hold
        voxel centroids, so a point belongs to the cluster whose centroid is nearest)."""
        if not self.clusters or len(indices) == 0:
            return np.full(len(indices), -1, np.int64)
        if not self._tree:
            xyz, labels = self.cluster_points()
            self._tree.extend([cKDTree(xyz), labels])
        tree, labels = self._tree
        dist, j = tree.query(self.points[indices], distance_upper_bound=self.link_m)
        out = np.full(len(indices), -1, np.int64)
        hit = np.isfinite(dist)
        out[hit] = labels[j[hit]]
        return out


class LateStrategy(LidarStrategy):
    """Late fusion of the detection cameras' boxes and the LiDAR's clusters (paper 002)."""

    quality_levels = ("late", "lidar", "camera")
    # the levels whose camera work the camera worker does, with pipeline previous|threaded
    pipelined_levels: ClassVar[frozenset[str]] = frozenset({"late"})

    def __init__(self, spec: StrategySpec) -> None:
        super().__init__(spec)
        self.options: LateOptions = spec.options  # type: ignore[assignment]
        self.rigs: list[CameraRig] = [spec.cameras[n] for n in self.detection_cameras()
                                      if n in spec.cameras]
        able = [r.name for r in self.rigs if self._detector_key(r) in spec.detectors]
        first = able[0] if able else (self.rigs[0].name if self.rigs else None)
        lidar = self.lidar_need
        self.set_levels([Level("late", frozenset({lidar, first} if first else {lidar})),
                         Level("lidar", frozenset({lidar})), Level("camera", budget=False)])
        self.tick_streams = tuple(r.image_stream for r in self.rigs)
        if not any(self._detector_key(r) in spec.detectors for r in self.rigs):
            self.unavailable["late"] = "; ".join(spec.problems.values()) or \
                "no detection camera with a detector"
        self.refused: dict[str, int] = {}  # images refused per camera (size vs calibration)
        self._last_refused: dict[str, tuple[str, int, int]] = {}
        self.detector_failures: dict[str, int] = {}
        # per camera, the latest image the detector ran on: its time and the boxes found
        # (what the fusion harness scores the detector by)
        self.detected: dict[str, tuple[int, list[Box2D]]] = {}
        self._box_cache: dict[str, tuple[tuple[int, int], list[Box2D]]] = {}
        self._pool: ThreadPoolExecutor | None = None
        self.counters: Counter[str] = Counter()
        mode = self.options.pipeline
        self.camera_worker: CameraWorker[Any] | None = None if mode == "inline" else \
            CameraWorker(self.camera_job, mode, self.options.camera_max_age,
                         name=f"{spec.name}-camera")
        # select_level's camera results for the tick's bundle, which process then fuses
        self._taken: tuple[Bundle, str, Taken] | None = None

    def status(self) -> dict[str, Any]:
        """For the daemon's status (pipeline.strategy): what was refused or dropped, and
        what the camera worker did with its results."""
        worker = self.camera_worker.counters if self.camera_worker is not None else {}
        return {"images_refused": dict(self.refused),
                "detector_failures": dict(self.detector_failures), **self.counters, **worker}

    @staticmethod
    def _detector_key(rig: CameraRig) -> str:
        return "thermal_detector" if rig.kind == "thermal" else "detector"

    def detection_cameras(self) -> list[str]:
        """The cameras whose boxes are fused, in order (the visual ones, then thermal)."""
        names = list(self.options.cameras)
        if self.options.thermal:
            names.append(self.options.thermal)
        return names

    # -- what the bundle offers ---------------------------------------------------------------

    @property
    def lidar_need(self) -> str:
        """The master LiDAR's name in the levels' needs (any LiDAR frame when the spec does
        not name a master)."""
        return self.spec.master or LIDAR_NEED

    def present(self, bundle: Bundle) -> set[str]:
        have = super().present(bundle)
        if bundle.clouds and (not self.spec.master or self.spec.master in bundle.clouds):
            have.add(LIDAR_NEED)  # "the master's frame is here", whatever its name
        for rig in self.spec.cameras.values():
            for stream in rig.streams:
                img = bundle.images.get(stream)
                why = rig.size_problem(img.width, img.height) if img is not None else None
                if why is None:
                    continue
                have.discard(rig.name)
                ident = (stream, img.t_ns, img.frame_id)  # present() runs twice a tick
                if self._last_refused.get(rig.name) == ident:
                    break
                self._last_refused[rig.name] = ident
                n = self.refused.get(rig.name, 0) + 1
                self.refused[rig.name] = n
                if n == 1:
                    _LOG.error("%s; its images are not used (counted from now on)", why)
                break
        return have

    def select_level(self, bundle: Bundle, cap: int = 0) -> int:
        """The level that will run: a pipelined level takes its camera results here (once
        per tick, for :meth:`process` to fuse) and is the level reported only when they
        allow it (:meth:`level_ran`)."""
        i = super().select_level(bundle, cap)
        self._taken = None
        name = self.levels[i].name
        if self.camera_worker is None or name not in self.pipelined_levels:
            return i
        taken = self.take_results(bundle, name)
        self._taken = (bundle, name, taken)
        ran = self.level_ran(name, taken)
        return next(j for j, lv in enumerate(self.levels) if lv.name == ran)

    def take_results(self, bundle: Bundle, level: str) -> Taken:
        """Start the bundle's frames of the level's cameras on the camera worker and take
        each one's freshest finished result."""
        have = self.present(bundle)
        return [(rig, "boxes", self.pipelined(bundle, rig)) for rig in self.rigs
                if rig.name in have]

    def level_ran(self, level: str, taken: Taken) -> str:
        """What a pipelined ``level`` with these results runs: ``late`` when a camera has a
        fresh result to fuse, else the LiDAR alone."""
        return level if any(res is not None for *_, res in taken) else "lidar"

    # -- the LiDAR side -----------------------------------------------------------------------

    def obstacle_points(self, bundle: Bundle, clock: StageClock
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The bundle's cloud in the body frame at ``bundle.t_ns`` (deskewed when it has
        poses), its intensity and its :func:`obstacle_mask`; empty without a cloud."""
        if not bundle.clouds:
            return np.empty((0, 3), np.float32), np.empty(0, np.float32), np.empty(0, bool)
        xyz, intensity = self._to_body(bundle, clock)
        with clock.stage("obstacle_points"):
            keep = obstacle_mask(xyz, intensity, self.spec.perception.lidar, self.spec.vessel,
                                 bundle.nav)
        return xyz, intensity, keep

    def lidar_frame(self, bundle: Bundle, clock: StageClock,
                    obstacle: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                    ) -> LidarFrame:
        """The bundle's LiDAR in the body frame at ``bundle.t_ns`` (deskewed when it has
        poses): obstacle points, clusters and their LiDAR-only detections; ``obstacle`` is
        :meth:`obstacle_points` when the caller has it already."""
        if not bundle.clouds:
            self._obstacles = None
            return LidarFrame(bundle.t_ns, np.empty((0, 3), np.float32),
                              np.empty(0, np.float32))
        xyz, intensity, keep = obstacle if obstacle is not None else \
            self.obstacle_points(bundle, clock)
        cfg, vessel = self.spec.perception.lidar, self.spec.vessel
        clusters = segment(xyz, intensity, cfg, vessel, bundle.nav, clock, keep=keep)
        sensor = "+".join(sorted(bundle.clouds))
        with clock.stage("measure"):
            dets = detections_from(clusters, bundle.t_ns, sensor, self.classifier)
        top = cfg.cluster.max_extent_m
        if top is not None:
            ok = [i for i, d in enumerate(dets) if d.extent[:2].max() <= top]
            clusters, dets = [clusters[i] for i in ok], [dets[i] for i in ok]
        link = float(np.sqrt(3.0) * cfg.voxel_m) + 0.05
        frame = LidarFrame(bundle.t_ns, xyz[keep], intensity[keep], clusters, dets, link)
        self._obstacles = frame.points  # the tick's obstacle_cloud(), for the proximity sectors
        return frame

    # -- the camera side ----------------------------------------------------------------------

    def boxes(self, bundle: Bundle, rig: CameraRig, clock: StageClock) -> list[Box2D]:
        """The 2D detector's boxes in the rig's image (none without an image or a detector);
        run once per image (cached by stream and frame), so a 5 Hz camera read by 10 Hz
        ticks costs one detection per image."""
        stream = rig.image_stream
        frame = bundle.images.get(stream)
        key = self._detector_key(rig)
        detector = self.spec.detectors.get(key)
        if frame is None or detector is None:
            return []
        ident = (frame.frame_id, frame.t_ns)
        cached = self._box_cache.get(stream)
        if cached is not None and cached[0] == ident:
            return cached[1]
        found = self.detect_image(rig, frame, clock)
        self._box_cache[stream] = (ident, found)
        return found

    def detect_image(self, rig: CameraRig, frame: ImageFrame, clock: StageClock
                     ) -> list[Box2D]:
        """The rig's detector on one image (``detect``); a detector that raises loses this
        image's boxes, counted and logged once per thousand, never the tick."""
        key = self._detector_key(rig)
        detector = self.spec.detectors.get(key)
        if detector is None:
            return []
        with clock.stage("detect"):
            try:
                found = list(detector.detect(self._detector_input(frame)))
            except Exception as exc:  # noqa: BLE001 - a detector must not stop the tick
                n = self.detector_failures.get(rig.name, 0) + 1
                self.detector_failures[rig.name] = n
                if n == 1 or n % 1000 == 0:
                    _LOG.error("camera %s: the %s failed (%d times so far): %s: %s",
                               rig.name, key, n, type(exc).__name__, exc)
                return []
        self.detected[rig.name] = (frame.t_ns, found)
        return found

    # -- the camera side, pipelined (pipeline: threaded | previous) -----------------------------

    def camera_job(self, job: CameraJob, clock: StageClock) -> Any:
        """One frame's work on the camera worker: its boxes (mid adds the stereo kind)."""
        return CameraBoxes(self.detect_image(job.rig, job.frames[0], clock), job.nav)

    def pipelined(self, bundle: Bundle, rig: CameraRig, kind: str = "boxes"
                  ) -> CameraResult[Any] | None:
        """Start this bundle's frame of ``rig`` on the camera worker (when new) and take the
        freshest finished result to fuse (None: none yet, or too old)."""
        assert self.camera_worker is not None
        if kind == "stereo":
            frames = (bundle.images[f"{rig.name}/left"], bundle.images[f"{rig.name}/right"])
        else:
            frames = (bundle.images[rig.image_stream],)
        first = frames[0]
        job = CameraJob(kind, rig, frames, bundle.nav)
        return self.camera_worker.take(_stream(kind, rig), (first.frame_id, first.t_ns),
                                       first.t_ns, job, bundle.t_ns)

    def start_boxes(self, bundle: Bundle, rigs: list[CameraRig]) -> Detections:
        """Start :meth:`boxes` of each rig on the tick's thread pool (onnxruntime releases
        the GIL, so the detector runs beside the LiDAR stage); nothing with ``threads=1``.
        Every started job must be collected with :meth:`collect_boxes` or
        :meth:`finish_boxes` before the tick returns."""
        if self.options.threads < 2 or not rigs:
            return {}
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.options.threads - 1,
                                            thread_name_prefix=f"{self.spec.name}-detect")
        jobs: Detections = {}
        for rig in rigs:
            clk = StageClock()
            jobs[rig.name] = (self._pool.submit(self.boxes, bundle, rig, clk), clk)
        return jobs

    def collect_boxes(self, bundle: Bundle, rig: CameraRig, clock: StageClock,
                      jobs: Detections) -> list[Box2D]:
        """The rig's boxes: its started job's (``detect`` as timed in its thread,
        ``detect_wait`` the time this tick waited for it), else detected here."""
        job = jobs.pop(rig.name, None)
        if job is None:
            return self.boxes(bundle, rig, clock)
        future, clk = job
        with clock.stage("detect_wait"):
            found = future.result()
        for name, cost in clk.costs.items():
            clock.costs[name] = clock.costs.get(name, 0.0) + cost
        return found

    @staticmethod
    def finish_boxes(jobs: Detections) -> None:
        """Wait for jobs no one collected (a tick that ended early), so none outlives it."""
        for future, _ in jobs.values():
            future.result()
        jobs.clear()

    @staticmethod
    def _detector_input(frame: ImageFrame) -> np.ndarray:
        """Radiometric thermal frames in kelvin, anything else as delivered."""
        return frame.kelvin() if frame.radiometric is not None else frame.image

    def _project(self, bundle: Bundle, pts: np.ndarray, t_ns: int, rig: CameraRig,
                 image_t_ns: int | None = None) -> Projection:
        """Body-frame points of ``t_ns`` into the rig's image, at the image's own time (the
        bundle's image of the rig, or the one taken at ``image_t_ns``)."""
        img = bundle.images.get(rig.image_stream)
        if image_t_ns is None and img is not None:
            image_t_ns = img.t_ns
        if image_t_ns is not None and bundle.poses is not None and \
                self.options.motion_compensation:
            try:
                return project_points_at(pts, t_ns, rig.model, rig.pose, image_t_ns,
                                         bundle.poses)
            except ValueError:  # no usable pose: as they are (counted by the deskew)
                self.deskew_failures += 1
        return project_points(pts, rig.model, rig.pose)

    def fuse_boxes(self, bundle: Bundle, frame: LidarFrame, rig: CameraRig,
                   boxes: list[Box2D], clock: StageClock,
                   taken: set[int] | None = None, image_t_ns: int | None = None
                   ) -> tuple[list[Detection], set[int], list[Box2D]]:
        """Fused detections, the cluster indices they used, and the boxes no LiDAR point
        supports. Boxes are taken best score first; a box whose clusters an earlier box (or
        ``taken``: another camera's) already claimed is supported but adds nothing. The boxes
        are of the bundle's image of the rig, or of the image taken at ``image_t_ns``."""
        if frame.empty or not boxes:
            return [], set(), list(boxes)
        with clock.stage("project"):
            c_xyz, c_label = frame.cluster_points()
            n = len(frame.points)
            both = self._project(bundle, np.concatenate([frame.points, c_xyz]), frame.t_ns, rig,
                                 image_t_ns)
            proj = Projection(both.uv[:n], both.depth[:n], both.mask[:n], both.width,
                              both.height)
            cproj = Projection(both.uv[n:], both.depth[n:], both.mask[n:], both.width,
                               both.height)
            c_seen = c_label[cproj.mask]
        fused: list[Detection] = []
        used: set[int] = set()
        claimed = set(taken or ())
        unsupported: list[Box2D] = []
        opts = self.options
        with clock.stage("fuse"):
            for box in sorted(boxes, key=lambda b: -b.score):
                idx = box_point_indices(proj, (box.x0, box.y0, box.x1, box.y1))
                sel = idx[nearest_dense_mode(proj.depth[idx])] if len(idx) else idx
                if len(sel) < opts.min_box_points:
                    unsupported.append(box)
                    continue
                owner = frame.cluster_of(sel)
                ids, counts = np.unique(owner[owner >= 0], return_counts=True)
                mine = [int(i) for i, c in zip(ids, counts, strict=True)
                        if c >= opts.min_cluster_share * len(sel)]
                if mine:  # parts of the same object the range mode cut off (a mast)
                    far = float(proj.depth[sel].max())
                    front = float(proj.depth[sel].min())
                    cidx = box_point_indices(cproj, (box.x0, box.y0, box.x1, box.y1))
                    whole = contained_clusters(c_label[cidx], c_seen, len(frame.clusters))
                    near = np.zeros(len(frame.clusters), bool)
                    if cidx.size:
                        order = np.argsort(c_label[cidx], kind="stable")
                        lab, d = c_label[cidx][order], cproj.depth[cidx][order]
                        starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
                        # a part the range mode cut off starts within the slack of the
                        # mode, behind or in front: a boat passing in front of a ship's box
                        # is another object, not the ship's
                        first = np.minimum.reduceat(d, starts)
                        slack = max(CONTAINED_SLACK_M, CONTAINED_SLACK_SHARE * far)
                        near[lab[starts]] = (first <= far + slack) & (first >= front - slack)
                    mine = sorted(set(mine) | {int(i) for i in np.flatnonzero(whole & near)})
                if mine and set(mine) <= claimed:
                    continue  # another box (a mast, another camera) already has it
                mine = [i for i in mine if i not in claimed]
                det = self._fused_detection(frame, sel, mine, box, rig)
                claimed.update(mine)
                used.update(mine)
                fused.append(det)
        return fused, used, unsupported

    def _fused_detection(self, frame: LidarFrame, sel: np.ndarray, mine: list[int],
                         box: Box2D, rig: CameraRig) -> Detection:
        """The detection of one box from its clusters (or, when its points are in none,
        the mode's points themselves)."""
        if len(mine) == 1:
            base = frame.detections[mine[0]]
        else:
            if mine:
                pts = np.concatenate([frame.clusters[i].xyz for i in mine])
                w = np.concatenate([frame.clusters[i].weights for i in mine])
            else:
                pts, w = frame.points[sel], np.ones(len(sel), np.int64)
            s = measure_cluster(pts, w)
            biggest = max(mine, key=lambda i: frame.clusters[i].n_points, default=None)
            ref = frame.detections[biggest] if biggest is not None else None
            base = Detection(t_ns=frame.t_ns, sensor=ref.sensor if ref else "lidar",
                             position=s.centre, centroid=s.centroid, nearest=s.nearest,
                             extent=s.extent, n_points=s.n_points,
                             class_name=ref.class_name if ref else "unknown",
                             class_prob=ref.class_prob if ref else 0.0,
                             orientation_rad=s.heading_rad)
        rng = float(np.hypot(base.position[0], base.position[1]))
        if rig.kind == "thermal":  # a hot spot says nothing of the class
            name, prob = base.class_name, base.class_prob
        else:
            name, prob = fuse_class(base.class_name, base.class_prob, base.n_points,
                                    box.class_name, box.score, rng)
        return Detection(t_ns=base.t_ns, sensor=base.sensor, position=base.position,
                         centroid=base.centroid, nearest=base.nearest, extent=base.extent,
                         n_points=base.n_points, class_name=name, class_prob=prob,
                         orientation_rad=base.orientation_rad, extremity=base.extremity,
                         source="fused", camera=rig.name)

    def camera_only(self, bundle: Bundle, rig: CameraRig, boxes: list[Box2D],
                    image: tuple[int, NavState | None] | None = None) -> list[Detection]:
        """Detections of boxes alone: bearing from the box, range from where its bottom edge
        meets the sea, ``sigma_m`` from that geometry; boxes that do not reach the sea (at
        or above the horizon), lie beyond ``camera_only_max_range_m`` or whose range error is
        over ``camera_only_max_error`` of their range are dropped. Boxes of an earlier tick's
        image come with ``image``: its time and its tick's nav state (levelled with that
        attitude, then moved to the bundle's time with the poses)."""
        out: list[Detection] = []
        t_image, nav = (bundle.t_ns, bundle.nav) if image is None else image
        poses = bundle.poses if self.options.motion_compensation else None
        for box in boxes:
            found = camera_only_position(box, rig, nav, self.spec.vessel.waterline_z,
                                         self.options.camera_only_max_range_m)
            if found is None:
                continue
            p, sigma = found
            p = np.asarray(p, np.float64)
            if poses is not None and t_image != bundle.t_ns:
                try:
                    p = to_time(p, t_image, bundle.t_ns, poses)[0].astype(np.float64)
                except ValueError:  # no usable pose: where the image saw it
                    self.deskew_failures += 1
            dist = float(np.linalg.norm(p - np.asarray(rig.pose[1], np.float64)))
            if sigma > self.options.camera_only_max_error * dist:
                self.counters["camera_only_too_uncertain"] += 1
                continue
            width = box.width / rig.model.fx * dist
            height = box.height / rig.model.fy * dist
            out.append(Detection(t_ns=bundle.t_ns, sensor=rig.name, position=p,
                                 centroid=p.copy(), nearest=p.copy(),
                                 extent=np.array([width, width, height]), n_points=0,
                                 class_name=box.class_name, class_prob=float(box.score),
                                 source="camera", sigma_m=float(sigma), camera=rig.name))
        return out

    # -- one tick -----------------------------------------------------------------------------

    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Detection]:
        self._obstacles = None  # until lidar_frame() runs on this bundle (not at "camera")
        level = self.levels[quality].name if 0 <= quality < len(self.levels) else "camera"
        taken, self._taken = self._taken, None
        if taken is not None and taken[0] is bundle:  # select_level's (the level it named)
            return self.pipelined_tick(bundle, taken[1], taken[2], clock)
        if self.camera_worker is not None and level in self.pipelined_levels:
            return self.pipelined_tick(bundle, level, self.take_results(bundle, level), clock)
        have = self.present(bundle)
        rigs = [r for r in self.rigs if r.name in have]
        if level == "camera":
            out: list[Detection] = []
            for rig in rigs:
                boxes = self.boxes(bundle, rig, clock)
                with clock.stage("camera_only"):
                    out += self.camera_only(bundle, rig, boxes)
            return out
        if level != "late":
            return list(self.lidar_frame(bundle, clock).detections)
        jobs = self.start_boxes(bundle, rigs)
        try:
            return self._late(bundle, rigs, clock, jobs)
        finally:
            self.finish_boxes(jobs)

    def _late(self, bundle: Bundle, rigs: list[CameraRig], clock: StageClock,
              jobs: Detections) -> list[Detection]:
        frame = self.lidar_frame(bundle, clock)
        fused: list[Detection] = []
        used: set[int] = set()
        alone: list[Detection] = []
        for rig in rigs:
            boxes = self.collect_boxes(bundle, rig, clock, jobs)
            got, claimed, unsupported = self.fuse_boxes(bundle, frame, rig, boxes, clock, used)
            fused += got
            used |= claimed
            if self.options.camera_only and unsupported:
                with clock.stage("camera_only"):
                    alone += self.camera_only(bundle, rig, unsupported)
        lidar = [d for i, d in enumerate(frame.detections) if i not in used]
        return lidar + fused + alone

    def pipelined_tick(self, bundle: Bundle, level: str, taken: Taken, clock: StageClock
                       ) -> list[Detection]:
        """A pipelined level's tick on the results taken for it; the worker's load of those
        streams goes on the clock for the frame budget."""
        assert self.camera_worker is not None
        clock.background = self.camera_worker.load(_stream(k, rig) for rig, k, _ in taken)
        return self.fuse_taken(bundle, level, taken, clock)

    def fuse_taken(self, bundle: Bundle, level: str, taken: Taken, clock: StageClock
                   ) -> list[Detection]:
        return self._late_pipelined(bundle, [(rig, res) for rig, _, res in taken], clock)

    def _late_pipelined(self, bundle: Bundle,
                        results: list[tuple[CameraRig, CameraResult[Any] | None]],
                        clock: StageClock) -> list[Detection]:
        """:meth:`_late` with each rig's boxes from the camera worker: the freshest finished
        ones, fused at their image's time; a rig with none fresh adds nothing this tick."""
        frame = self.lidar_frame(bundle, clock)
        fused: list[Detection] = []
        used: set[int] = set()
        alone: list[Detection] = []
        for rig, res in results:
            if res is None:
                continue
            got, claimed, unsupported = self.fuse_boxes(bundle, frame, rig, res.value.boxes,
                                                        clock, used, res.t_ns)
            fused += got
            used |= claimed
            if self.options.camera_only and unsupported:
                with clock.stage("camera_only"):
                    alone += self.camera_only(bundle, rig, unsupported,
                                              (res.t_ns, res.value.nav))
        lidar = [d for i, d in enumerate(frame.detections) if i not in used]
        return lidar + fused + alone


def _stream(kind: str, rig: CameraRig) -> str:
    """The camera worker's stream of a job kind on a rig."""
    return f"{kind}:{rig.name}"


@hookimpl
def edge_register_strategies(catalog: Any) -> None:
    catalog.add("late", LateStrategy, options=LateOptions,
                summary="late fusion (paper 002): camera boxes on LiDAR clusters, nearest "
                        "dense mode, camera-only from the waterline")
