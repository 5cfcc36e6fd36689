"""The "mid" strategy (paper 000, M-ACF): stereo boxes fused with LiDAR and stereo depth.

At level ``mid`` the 2D detector runs on the stereo pair's left (rectified) image; each box's
object-centric crop gets its LiDAR depth and stereo depth with their confidences, fused per
pixel with ``alpha = C_L / (C_L + C_S)``, back-projected and run through PCA-K-Means
(``edge.perception.macf``). Such a detection is ``source="fused"``; with no LiDAR point in
its crop its depth is the stereo's alone and ``sigma_m`` is the stereo error model's,
``Z^2 sigma_d / (f B)``. LiDAR clusters no box claims keep the LiDAR-only path; boxes with no
depth at all become camera-only detections (the late strategy's).

At level ``mid`` the visual detector runs on the stereo left image and on the mono
detection cameras (``cameras``), whose boxes are fused late beside the stereo ones only
where the stereo image does not see (:func:`outside_view`): a bow camera is often wider
than the pair (the harness's: 65 deg against 49), and a fog boat past the pair's edge whose
few returns make no LiDAR cluster is found only by a box (late fusion keeps it; without the
mono boxes mid lost it). A thermal camera's hot spots are still fused late beside them. The
detector runs on the tick's thread pool (``threads``) while this thread does the LiDAR stage
and the stereo matching (``detect`` is timed in its thread, ``detect_wait`` is what the
tick waited for it).

With ``pipeline: threaded`` (or ``previous``) the camera work that needs only the pair
leaves the tick (:mod:`edge.camera_worker`): the detector on the left image and the crops'
SGBM depths run on a worker thread from the tick that first holds the pair, and a tick fuses
its LiDAR frame with the freshest finished crops, the LiDAR projected at that left image's
own time. Such a tick reports the level that ran: ``mid`` with the pair's fresh crops, else
``late`` when a mono or thermal camera's fresh boxes were fused, else ``lidar``.

Levels, best first: ``mid`` (the master LiDAR and the stereo pair), then the late strategy's
``late``, ``lidar`` and ``camera``. With ``cameras`` empty the stereo left eye is the late
level's detection camera too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator

from edge.config import StrategySpec
from edge.hookspecs import hookimpl
from edge.messages import Bundle, Detection, ImageFrame, NavState
from edge.perception import macf
from edge.perception.camera_rig import CameraRig
from edge.perception.detection2d import Box2D
from edge.perception.late_fusion import fuse_class, nearest_dense_mode
from edge.perception.projection import (
    Projection,
    body_to_optical,
    box_point_indices,
    project_points,
    project_points_at,
)
from edge.perception.stereo import PROFILES, StereoMatcher
from edge.strategy import Level, StageClock
from plugins.strategies.late import (
    LIDAR_NEED,
    CameraJob,
    Detections,
    LateOptions,
    LateStrategy,
    LidarFrame,
    Taken,
)

# the object's depths reach this share of its LiDAR depth beyond the LiDAR mode's span
SPAN_SHARE = 0.1
# how far out a mono box's centre ray is put to ask whether the stereo pair sees it: the
# cameras sit decimetres apart, so past tens of metres their parallax is a few pixels
VIEW_RANGE_M = 50.0
# boxes of an earlier tick's image: its time and that tick's nav state (None: the bundle's)
ImageAt = tuple[int, NavState | None] | None


@dataclass(frozen=True)
class StereoCrops:
    """The camera half of M-ACF for one pair, which needs no LiDAR: the boxes on the left
    image (best score first), their object crops and the crops' stereo depths."""

    boxes: list[Box2D]
    windows: list[macf.Window]
    depths: list[macf.StereoDepth]
    width: int
    height: int
    nav: NavState | None = None


class MidOptions(LateOptions):
    CAMERA_FIELDS: ClassVar[dict[str, str]] = {**LateOptions.CAMERA_FIELDS,
                                               "stereo": "stereo"}

    cameras: list[str] = Field(default_factory=list,
                               description="mono detection cameras for the late level (when "
                                           "the stereo pair is missing), the first one best")
    stereo: str = Field(description="the stereo pair whose left image is detected and fused "
                                    "(at level mid the only visual image detected)")
    crop_margin: float = Field(macf.DEFAULT_MARGIN, ge=0.0, le=1.0,
                               description="crop growth, a share of the box on each side")
    sgbm: str = Field("jetson_fast", description="SGBM profile (edge/perception/stereo.py)")
    position: Literal["box", "centroid", "extremity"] = Field(
        "box", description="a fused object's position: the box fit of its points, the "
                           "PCA-K-Means centroid, or the PC1 extremity nearest the vessel")
    stereo_sigma_px: float = Field(0.25, gt=0.0, description="disparity noise, 1 sigma (px)")
    stereo_max_error: float = Field(
        0.05, gt=0.0, le=1.0,
        description="the largest relative depth error (1 sigma, the error model's) a stereo "
                    "depth may have to be used: an object whose disparity is below "
                    "stereo_sigma_px / this has no stereo depth (0.4 m x 700 px: none past "
                    "56 m)")

    def own_cameras(self) -> list[str]:
        return [self.stereo]

    @field_validator("sgbm")
    @classmethod
    def _known_profile(cls, v: str) -> str:
        if v not in PROFILES:
            raise ValueError(f"one of the stereo profiles: {', '.join(sorted(PROFILES))}")
        return v


class MidStrategy(LateStrategy):
    """M-ACF mid-level fusion of the stereo pair and the LiDAR (paper 000)."""

    quality_levels = ("mid", "late", "lidar", "camera")
    pipelined_levels: ClassVar[frozenset[str]] = frozenset({"mid", "late"})

    def __init__(self, spec: StrategySpec) -> None:
        super().__init__(spec)
        self.options: MidOptions = spec.options  # type: ignore[assignment]
        self.stereo: CameraRig | None = spec.cameras.get(self.options.stereo)
        self.matcher = StereoMatcher(self.options.sgbm)
        need = frozenset({LIDAR_NEED, self.options.stereo})
        self.set_levels([Level("mid", need), *self.levels])
        if "detector" not in spec.detectors:
            self.unavailable["mid"] = "; ".join(spec.problems.values()) or "no detector"
        elif self.stereo is None:
            self.unavailable["mid"] = f"no camera rig for {self.options.stereo}"
        if self.stereo is not None and self.stereo.image_stream not in self.tick_streams:
            self.tick_streams = (*self.tick_streams, self.stereo.image_stream)

    def detection_cameras(self) -> list[str]:
        names = super().detection_cameras()
        return names if self.options.cameras else [self.options.stereo, *names]

    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Detection]:
        level = self.levels[quality].name if 0 <= quality < len(self.levels) else "camera"
        rig = self.stereo
        if self._taken is not None and self._taken[0] is bundle:
            return super().process(bundle, quality, clock)  # select_level's pipelined level
        if level != "mid" or rig is None or rig.name not in self.present(bundle):
            return super().process(bundle, max(quality, 1), clock)
        if self.camera_worker is not None:
            return super().process(bundle, quality, clock)
        others = self._beside(bundle)
        jobs = self.start_boxes(bundle, [rig, *(r for r in others if r.kind == "thermal")])
        try:
            return self._mid(bundle, rig, others, clock, jobs)
        finally:
            self.finish_boxes(jobs)

    def _beside(self, bundle: Bundle) -> list[CameraRig]:
        """The bundle's cameras fused late beside the pair at level mid: the mono detection
        cameras, then the thermal ones."""
        have = self.present(bundle)
        return [r for r in self.rigs if r.name in have and r.name != self.options.stereo]

    def _lidar_beside(self, bundle: Bundle, frame: LidarFrame, rig: CameraRig,
                      mono: CameraRig) -> bool:
        """Whether the frame has the points of a box (``min_box_points``) in no LiDAR
        cluster, inside the mono camera's image and outside the pair's. A mono box is fused
        beside the pair only with LiDAR points, and a cluster there is reported by the LiDAR
        path anyway: what the box adds is the returns too few for a cluster (a fog boat's).
        Without them its detection (as costly as the pair's) adds nothing."""
        if frame.empty:
            return False
        seen = [self._points_in(bundle, frame, r, bundle.images[s].t_ns).mask
                for r, s in ((mono, mono.image_stream), (rig, f"{rig.name}/left"))]
        beside = np.flatnonzero(seen[0] & ~seen[1])
        loose = np.count_nonzero(frame.cluster_of(beside) < 0) if beside.size else 0
        return int(loose) >= self.options.min_box_points

    def _late_boxes(self, rig: CameraRig, boxes: list[Box2D]) -> list[Box2D]:
        """A camera's boxes fused late beside the pair: a thermal camera's all, a visual
        one's those outside the stereo image (the pair's own box covers the rest)."""
        if rig.kind == "thermal" or self.stereo is None:
            return boxes
        return outside_view(boxes, rig, self.stereo)

    def _mid(self, bundle: Bundle, rig: CameraRig, others: list[CameraRig],
             clock: StageClock, jobs: Detections) -> list[Detection]:
        frame = self.lidar_frame(bundle, clock)
        others = [r for r in others if r.kind == "thermal" or self._lidar_beside(bundle, frame,
                                                                                 rig, r)]
        jobs.update(self.start_boxes(bundle, [r for r in others if r.kind != "thermal"]))
        boxes = self.collect_boxes(bundle, rig, clock, jobs)
        fused, used, unsupported = self.fuse_stereo(bundle, frame, rig, boxes, clock)
        hot = [(other, self._late_boxes(other, self.collect_boxes(bundle, other, clock, jobs)),
                None) for other in others]
        return self._finish(bundle, frame, fused, used, [(c, b, None) for c, b in unsupported],
                            hot, clock)

    def take_results(self, bundle: Bundle, level: str) -> Taken:
        """At ``mid``: the pair's crops, then each mono and thermal camera's boxes."""
        if level != "mid" or self.stereo is None:
            return super().take_results(bundle, level)
        return [(self.stereo, "stereo", self.pipelined(bundle, self.stereo, "stereo")),
                *((r, "boxes", self.pipelined(bundle, r)) for r in self._beside(bundle))]

    def level_ran(self, level: str, taken: Taken) -> str:
        """``mid`` with the pair's fresh crops; without them ``late`` when a mono or thermal
        camera's fresh boxes are fused beside the LiDAR, else the LiDAR alone."""
        if level != "mid":
            return super().level_ran(level, taken)
        if taken and taken[0][2] is not None:
            return "mid"
        return "late" if any(res is not None for *_, res in taken[1:]) else "lidar"

    def fuse_taken(self, bundle: Bundle, level: str, taken: Taken, clock: StageClock
                   ) -> list[Detection]:
        if level != "mid" or not taken or taken[0][1] != "stereo":
            return super().fuse_taken(bundle, level, taken, clock)
        return self._mid_pipelined(bundle, taken, clock)

    def _mid_pipelined(self, bundle: Bundle, taken: Taken, clock: StageClock
                       ) -> list[Detection]:
        """:meth:`_mid` with the pair's boxes and crop depths, and the hot spots, from the
        camera worker (the freshest finished ones, fused at their own image's time)."""
        rig, _, res = taken[0]
        hot_res = [(other, r) for other, _, r in taken[1:]]
        frame = self.lidar_frame(bundle, clock)
        fused: list[Detection] = []
        used: set[int] = set()
        rest: list[tuple[CameraRig, Box2D, ImageAt]] = []
        if res is not None:
            crops: StereoCrops = res.value
            fused, used, none = self.fuse_crops(bundle, frame, rig, crops, res.t_ns, clock)
            rest = [(rig, b, (res.t_ns, crops.nav)) for _, b in none]
        hot = [(other, self._late_boxes(other, r.value.boxes), (r.t_ns, r.value.nav))
               for other, r in hot_res if r is not None]
        return self._finish(bundle, frame, fused, used, rest, hot, clock)

    def _finish(self, bundle: Bundle, frame: LidarFrame, fused: list[Detection],
                used: set[int], unsupported: list[tuple[CameraRig, Box2D, ImageAt]],
                hot: list[tuple[CameraRig, list[Box2D], ImageAt]], clock: StageClock
                ) -> list[Detection]:
        """The other cameras' boxes (the mono ones' outside the pair's view, the thermal
        hot spots) fused late beside the stereo boxes, the boxes with no depth camera-only,
        and the LiDAR clusters no box claimed. A mono box past the pair's view with no LiDAR
        point is dropped, not camera-only: its range from where the box meets the sea is
        tens of metres out past 100 m (the harness's 00_harbour_clear: a false track for
        every one it kept), and what mid adds there is the LiDAR's sub-cluster returns."""
        alone: list[Detection] = []
        for other, boxes, at in hot:
            got, claimed, left = self.fuse_boxes(bundle, frame, other, boxes, clock, used,
                                                 at[0] if at is not None else None)
            fused += got
            used |= claimed
            if other.kind == "thermal":  # a mono box past the pair's view needs the LiDAR
                unsupported += [(other, b, at) for b in left]
        if self.options.camera_only:
            with clock.stage("camera_only"):
                for cam, box, at in unsupported:
                    alone += self.camera_only(bundle, cam, [box], at)
        lidar = [d for i, d in enumerate(frame.detections) if i not in used]
        return lidar + fused + alone

    def camera_job(self, job: CameraJob, clock: StageClock) -> Any:
        """One frame's work on the camera worker: a pair's boxes and crop depths, or (a
        thermal camera) the late strategy's boxes."""
        if job.kind != "stereo":
            return super().camera_job(job, clock)
        left, right = job.frames
        boxes = self.detect_image(job.rig, left, clock)
        return self.stereo_crops(job.rig, left, right, boxes, clock, job.nav)

    def stereo_crops(self, rig: CameraRig, left: ImageFrame, right: ImageFrame,
                     boxes: list[Box2D], clock: StageClock, nav: NavState | None = None
                     ) -> StereoCrops:
        """The boxes' object crops (best score first) and their SGBM depths (``stereo``)."""
        h, w = left.image.shape[:2]
        boxes = sorted(boxes, key=lambda b: -b.score)
        wins = [macf.object_crop(b, self.options.crop_margin, w, h) for b in boxes]
        sds: list[macf.StereoDepth] = []
        if boxes:
            with clock.stage("stereo"):
                sds = macf.stereo_depths(left.image, right.image, wins, self.matcher,
                                         rig.focal_px, rig.baseline_m)
        return StereoCrops(boxes, wins, sds, w, h, nav)

    def fuse_stereo(self, bundle: Bundle, frame: LidarFrame, rig: CameraRig,
                    boxes: list[Box2D], clock: StageClock
                    ) -> tuple[list[Detection], set[int], list[tuple[CameraRig, Box2D]]]:
        """M-ACF detections of the stereo boxes, the LiDAR clusters they claim, and the boxes
        with no depth at all."""
        left = bundle.images[f"{rig.name}/left"]
        right = bundle.images[f"{rig.name}/right"]
        if not boxes:
            return [], set(), []
        crops = self.stereo_crops(rig, left, right, boxes, clock)
        return self.fuse_crops(bundle, frame, rig, crops, left.t_ns, clock)

    def fuse_crops(self, bundle: Bundle, frame: LidarFrame, rig: CameraRig,
                   crops: StereoCrops, image_t_ns: int, clock: StageClock
                   ) -> tuple[list[Detection], set[int], list[tuple[CameraRig, Box2D]]]:
        """The LiDAR half of M-ACF on a pair's crops (its left image taken at
        ``image_t_ns``): each crop's LiDAR depth, fused with its stereo depth, clustered."""
        w, h = crops.width, crops.height
        out: list[Detection] = []
        used: set[int] = set()
        none: list[tuple[CameraRig, Box2D]] = []
        if not crops.boxes:
            return out, used, none
        with clock.stage("lidar_depth"):
            view = self._view(bundle, frame, rig, image_t_ns)
            proj = self._points_in(bundle, frame, rig, image_t_ns) if not frame.empty else None
        opts = self.options
        floor = macf.disparity_floor(opts.stereo_sigma_px, opts.stereo_max_error)
        stereo_max_m = rig.focal_px * rig.baseline_m / floor
        for box, win, sd in zip(crops.boxes, crops.windows, crops.depths, strict=True):
            inner = macf.box_window(box, w, h)
            mine, taken = self._claim(frame, proj, box, used)
            if taken:  # its LiDAR object is an earlier box's: a second box on it adds nothing
                continue
            sd = macf.stereo_within(sd, win, inner, stereo_max_m)
            with clock.stage("lidar_depth"):
                ld = macf.lidar_depth(view, win)
                span = self._lidar_span(ld, win, inner, rig)
            with clock.stage("fuse"):
                gap = 3.0 * macf.stereo_sigma_m(ld.depth, rig.focal_px, rig.baseline_m,
                                                opts.stereo_sigma_px)
                fused = macf.fuse_depth(ld.depth, sd.depth, ld.confidence, sd.confidence,
                                        np.maximum(gap, macf.VOXEL_M))
                pts = macf.object_points(fused, win, inner, rig, span)
                if mine:  # the LiDAR's own measure of the object joins its fused pixels
                    pts = np.concatenate([pts, *(frame.clusters[i].xyz for i in sorted(mine))])
            with clock.stage("cluster"):
                cloud = macf.object_cloud(pts)
                if len(cloud.xyz) < 3:  # a speck: too few voxels for PCA, its pixels
                    cloud = macf.ObjectCloud(pts, np.ones(len(pts), np.int64), len(pts))
                found = macf.object_fit(cloud.xyz, self.options.position, cloud.weights)
            if found is None:
                none.append((rig, box))
                continue
            used |= mine
            with clock.stage("measure_fused"):
                out.append(self._detection(bundle, frame, rig, box, cloud, found, ld, sd,
                                           mine))
        return out, used, none

    def _view(self, bundle: Bundle, frame: LidarFrame, rig: CameraRig, image_t_ns: int
              ) -> macf.LidarView:
        """The frame's obstacle points in the stereo image (at its time when poses allow).
        Its points are the ones the LiDAR path's water, hull and spray filters leave."""
        poses = bundle.poses if self.options.motion_compensation else None
        try:
            return macf.lidar_view(frame.points, None, frame.t_ns, rig, image_t_ns, poses)
        except ValueError:  # no usable pose: as they are (counted by the deskew)
            self.deskew_failures += 1
            return macf.lidar_view(frame.points, None, frame.t_ns, rig, image_t_ns, None)

    def _points_in(self, bundle: Bundle, frame: LidarFrame, rig: CameraRig, image_t_ns: int
                   ) -> Projection:
        """The frame's obstacle points in the image (to find the clusters a box claims)."""
        poses = bundle.poses if self.options.motion_compensation else None
        try:
            return project_points_at(frame.points, frame.t_ns, rig.model, rig.pose,
                                     image_t_ns, poses)
        except ValueError:  # no usable pose: as they are
            return project_points_at(frame.points, frame.t_ns, rig.model, rig.pose,
                                     image_t_ns, None)

    def _lidar_span(self, ld: macf.LidarDepth, win: macf.Window, inner: macf.Window,
                    rig: CameraRig) -> tuple[float, float] | None:
        """The depths the object may have when the LiDAR measured it in the box: its LiDAR
        mode's span widened by twice the stereo error model there, and by a tenth of its
        depth (the parts of a hull the LiDAR's rings missed: a deck, a cabin's far side)."""
        span = macf.depth_span(ld.depth, win, inner, self.options.min_box_points)
        if span is None:
            return None
        tol = max(2.0 * float(macf.stereo_sigma_m(span[1], rig.focal_px, rig.baseline_m,
                                                  self.options.stereo_sigma_px)),
                  SPAN_SHARE * span[1], macf.VOXEL_M)
        return span[0] - tol, span[1] + tol

    def _claim(self, frame: LidarFrame, proj: Projection | None, box: Box2D, used: set[int]
               ) -> tuple[set[int], bool]:
        """The clusters whose points are the box's nearest dense mode (as late fusion), and
        whether that mode's clusters are all ``used`` already (the box is a duplicate)."""
        if proj is None:
            return set(), False
        idx = box_point_indices(proj, (box.x0, box.y0, box.x1, box.y1))
        sel = idx[nearest_dense_mode(proj.depth[idx])] if len(idx) else idx
        if len(sel) < self.options.min_box_points:
            return set(), False
        owner = frame.cluster_of(sel)
        ids, counts = np.unique(owner[owner >= 0], return_counts=True)
        mine = {int(i) for i, c in zip(ids, counts, strict=True)
                if c >= self.options.min_cluster_share * len(sel)}
        return mine - used, bool(mine) and mine <= used

    def _detection(self, bundle: Bundle, frame: LidarFrame, rig: CameraRig, box: Box2D,
                   cloud: macf.ObjectCloud, found: macf.ObjectFit,
                   ld: macf.LidarDepth, sd: macf.StereoDepth, mine: set[int]) -> Detection:
        position, pk, shape = found.position, found.pca, found.shape
        rng = float(np.hypot(position[0], position[1]))
        alpha = macf.fusion_weight(ld.confidence, sd.confidence)
        z = _weighted_median(np.linalg.norm(cloud.xyz - np.asarray(rig.pose[1]), axis=1),
                             cloud.weights)
        sigma = float(macf.stereo_sigma_m(z, rig.focal_px, rig.baseline_m,
                                          self.options.stereo_sigma_px))
        if ld.n_filtered or mine:
            # Eq. 8 gives the stereo's error the weight 1 - alpha; a stereo depth unused
            # (past the floor) leaves the LiDAR's alone: LiDAR-grade. The tracker widens its
            # gate and fragment reach by 3 sigma, so a stereo sigma on a LiDAR position makes
            # a neighbouring target at 100 m a "fragment" that never gets its own track.
            sigma *= 1.0 - alpha if np.isfinite(sd.depth).any() else 0.0
        lidar = [frame.detections[i] for i in mine]
        if lidar:
            ref = max(lidar, key=lambda d: d.n_points)
            name, prob = fuse_class(ref.class_name, ref.class_prob, ref.n_points,
                                    box.class_name, box.score, rng)
        else:
            name, prob = box.class_name, float(box.score)
        sensor = "+".join(sorted(bundle.clouds)) or rig.name
        return Detection(t_ns=bundle.t_ns, sensor=sensor, position=position,
                         centroid=np.asarray(pk.mean, np.float64),
                         nearest=np.asarray(shape.nearest, np.float64), extent=shape.extent,
                         n_points=cloud.n_pixels, class_name=name, class_prob=prob,
                         orientation_rad=shape.heading_rad,
                         extremity=np.asarray(pk.extremity, np.float64), source="fused",
                         sigma_m=sigma, camera=rig.name)


def outside_view(boxes: list[Box2D], camera: CameraRig, stereo: CameraRig) -> list[Box2D]:
    """The boxes of ``camera`` whose centre, put :data:`VIEW_RANGE_M` out along its ray,
    falls outside the ``stereo`` pair's (left, rectified) image."""
    if not boxes:
        return []
    uv = np.array([[(b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2] for b in boxes], np.float64)
    model = camera.model
    ideal = model.undistort_pixels(uv) if np.any(model.D) else uv
    ray = np.column_stack([(ideal - [model.cx, model.cy]) / [model.fx, model.fy],
                           np.ones(len(uv))])
    r, t = body_to_optical(camera.pose)
    body = (VIEW_RANGE_M * ray - t) @ r  # optical -> body: R^T (p - t)
    seen = project_points(body, stereo.model, stereo.pose).mask
    return [b for b, s in zip(boxes, seen, strict=True) if not s]


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


@hookimpl
def edge_register_strategies(catalog: Any) -> None:
    catalog.add("mid", MidStrategy, options=MidOptions,
                summary="mid-level fusion (paper 000, M-ACF): stereo boxes, confidence-"
                        "weighted LiDAR and stereo depth, PCA-K-Means")
