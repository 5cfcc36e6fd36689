"""Paper 003's early-fusion composite: LiDAR depth, thermal and visual in one 8-bit image.

Everything is registered into one reference camera (the visual one) as its images arrive
(its rig's geometry, distortion included):

- R, LiDAR: the points projected straight into the reference image at the image's own time,
  ``255 (1 - d / d_max)`` (d the optical-axis depth), dilated with the paper's square kernel
  (30 px at its 1440 px width; scaled to the reference width by default) so the nearest
  point wins.
- G, thermal: binarised, ``255 if p > 128`` on 8-bit AGC frames, ``T > water + margin`` on
  radiometric ones (the water temperature given, or the median of the frame's lower half:
  a camera near level sees mostly sea there).
  The thermal camera has its own mount and lens, so every reference pixel is back-projected
  at a depth, projected into the thermal image and given the binarised pixel there
  (``cv2.remap``, nearest). The depth is the LiDAR's where it has one (dilated further, to
  cover the parallax of an object ``near_m`` away), the plane ``z = plane_m`` of the
  reference frame elsewhere. The map
  is the plane's plus the inverse depth times its secant slope (both smooth, built on a
  coarse grid and kept while the cameras' relative pose holds), so a tick costs a few
  whole-image operations. The own ship's motion between the two exposures is folded in when
  poses are given (a new relative pose rebuilds the grid).
- B, visual: the reference image in grey.

The image is in OpenCV's BGR memory order (plane 0 = B = visual, 1 = G = thermal, 2 = R =
LiDAR), which is what a BGR-fed detector turns into the paper's RGB and what ``cv2.imwrite``
shows as the paper's figure 4. A dead or unusable channel is zeros, and
:class:`Composite` says which channels were present and why any is blank; nothing a frame
holds raises.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from edge.messages import ImageFrame, PoseFn
from edge.perception.camera_model import CameraModel
from edge.perception.camera_rig import CameraRig
from edge.perception.motion import relative_motion
from edge.perception.projection import (
    Projection,
    body_to_optical,
    depth_channel_u8,
    max_normalised_radius,
    project_points,
    project_points_at,
    sparse_depth_image,
)

CHANNELS = ("lidar", "thermal", "visual")
PLANE = {"visual": 0, "thermal": 1, "lidar": 2}  # BGR memory order: B, G, R
PAPER_KERNEL_PX, PAPER_WIDTH_PX = 30, 1440  # paper 003's dilation at its image width
OUTSIDE = -1.0e4  # a thermal pixel coordinate that cv2.remap samples as the border
GRID_STEP_PX = 8  # the plane map is exact on this grid, bilinear between (smooth in u, v)


class CompositeOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    d_max_m: float = Field(200.0, gt=0, description="depth mapped to R = 0 (paper: m_d)")
    kernel_px: int | None = Field(None, ge=1, description="R dilation; None: 30 px at 1440 wide")
    plane_m: float = Field(50.0, gt=0, description="thermal warp depth where the LiDAR has none")
    near_m: float = Field(10.0, gt=0, description="warp depth spread to cover this near's parallax")
    agc_threshold: int = Field(128, ge=0, le=254, description="8-bit thermal: hot when p > this")
    water_k: float | None = Field(None, gt=0, description="sea temperature; None: per frame")
    warm_margin_k: float = Field(3.0, ge=0, description="radiometric: hot above water + this")


@dataclass(frozen=True, eq=False)
class Composite:
    """``image`` (H, W, 3) uint8 in the reference geometry (BGR order, see the module);
    ``present`` the channels built from live data; ``notes`` per channel what was used or
    why it is blank; ``problems`` the channels refused for bad input (a subset of the blank
    ones, for the caller to count); ``projection`` the LiDAR points in the reference image."""

    image: np.ndarray
    present: tuple[str, ...]
    notes: dict[str, str]
    problems: dict[str, str] = field(default_factory=dict)
    projection: Projection | None = None

    def channel(self, name: str) -> np.ndarray:
        """One channel (H, W) uint8 by name: lidar, thermal or visual."""
        out: np.ndarray = self.image[:, :, PLANE[name]]
        return out


def _rays(model: CameraModel, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(3, N) float64 optical-frame rays ``(x, y, 1)`` of distorted pixels ``u``, ``v``."""
    n: np.ndarray
    if not np.any(model.D):
        n = np.stack([(u - model.cx) / model.fx, (v - model.cy) / model.fy], -1)
    else:
        pts = np.stack([u, v], -1).astype(np.float64).reshape(-1, 1, 2)
        n = np.asarray(cv2.undistortPoints(pts, model.K, model.D)).reshape(-1, 2)
    return np.stack([n[:, 0], n[:, 1], np.ones(len(n))]).astype(np.float64)


def _to_pixels(p: np.ndarray, model: CameraModel, max_radius: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) float32 distorted pixels of optical points (3, N) and (N,) whether each is
    seen: not behind the lens nor beyond the field of view (where distortion polynomials
    fold back); those are at OUTSIDE."""
    out = np.full((p.shape[1], 2), OUTSIDE, np.float32)
    z = p[2]
    ok = z > 0.1
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = p[0] / z, p[1] / z
    r2 = x * x + y * y
    ok &= r2 <= max_radius * max_radius
    x, y, r2 = x[ok], y[ok], r2[ok]
    d = model.D
    if len(d) > 8:  # thin prism / tilted sensor terms: OpenCV's own model
        img, _ = cv2.projectPoints(np.stack([x, y, np.ones_like(x)], -1).astype(np.float64),
                                   np.zeros(3), np.zeros(3), model.K, d)
        out[ok] = img.reshape(-1, 2)
        return out, ok
    k1, k2, p1, p2, k3, k4, k5, k6 = (float(v) for v in np.pad(d, (0, 8 - len(d))))
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    out[ok, 0] = model.fx * xd + model.K[0, 1] * yd + model.cx
    out[ok, 1] = model.fy * yd + model.cy
    return out, ok


def reference_to_thermal(reference: CameraRig, thermal: CameraRig,
                         motion: tuple[np.ndarray, np.ndarray] | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``(M, c)``: ``p_thermal = M @ p_reference + c`` between the two optical frames;
    ``motion`` ``(A, b)`` moves body points of the reference exposure to the thermal one."""
    r_r, t_r = body_to_optical(reference.pose)
    r_t, t_t = body_to_optical(thermal.pose)
    a, b = (np.eye(3), np.zeros(3)) if motion is None else motion
    m = r_t @ a @ r_r.T
    return m, r_t @ (b - a @ r_r.T @ t_r) + t_t


class CompositeBuilder:
    """Builds composites for one reference camera and (optionally) one thermal camera; holds
    what does not change from tick to tick (the thermal warp of the plane while the
    cameras' relative pose holds). One per strategy."""

    def __init__(self, reference: CameraRig, thermal: CameraRig | None = None,
                 options: CompositeOptions | None = None) -> None:
        self.reference, self.thermal, self.options = reference, thermal, options or CompositeOptions()
        m = reference.model
        self.size = (m.height, m.width)
        k = self.options.kernel_px
        self.kernel_px = k if k is not None else max(1, round(
            PAPER_KERNEL_PX * m.width / PAPER_WIDTH_PX))
        self._plane: tuple[np.ndarray, ...] | None = None
        self._plane_key = b""
        self.warp_kernel_px = self.kernel_px
        if thermal is not None:
            # nodes where cv2.resize's bilinear samples (its pixel centres: node i at u =
            # s i - s/2 - 1/2), one step beyond the image on each side, cropped after
            st = GRID_STEP_PX
            nu, nv = -(-m.width // st) + 2, -(-m.height // st) + 2
            cu, cv = np.meshgrid(np.arange(nu) * st - (st / 2 + 0.5),
                                 np.arange(nv) * st - (st / 2 + 0.5))
            self._coarse_rays = _rays(m, cu.ravel(), cv.ravel())
            self._coarse_shape = (nv, nu)
            self._th_radius = max_normalised_radius(thermal.model)
            m0, c0 = reference_to_thermal(reference, thermal)
            centre = -m0.T @ c0  # the thermal camera's centre in the reference frame
            lateral = float(np.hypot(centre[0], centre[1]))
            o = self.options
            spread = m.fx * lateral * max(0.0, 1.0 / o.near_m - 1.0 / o.plane_m)
            self.warp_kernel_px = max(self.kernel_px, 2 * math.ceil(spread) + 1)

    def __call__(self, visual: ImageFrame | None, *, thermal: ImageFrame | None = None,
                 points_body: npt.ArrayLike | None = None, points_t_ns: int | None = None,
                 t_ns: int | None = None, poses: PoseFn | None = None) -> Composite:
        """The composite of one tick. ``points_body`` (N, 3) are body-frame points of the
        instant ``points_t_ns`` (the bundle's time); they are projected at the visual image's
        time, or at ``t_ns`` without one. A missing argument is a dead channel."""
        h, w = self.size
        planes: list[np.ndarray | None] = [None, None, None]
        notes: dict[str, str] = {}
        problems: dict[str, str] = {}
        present: list[str] = []

        def put(name: str, plane: np.ndarray | None, why: str) -> None:
            notes[name] = why
            if plane is None:
                problems[name] = why
            else:
                planes[PLANE[name]] = plane
                present.append(name)

        t_ref = visual.t_ns if visual is not None else t_ns
        if visual is not None:
            put("visual", *self._grey(visual))
        else:
            notes["visual"] = "no image"
        proj, depth, lin = None, None, None
        if points_body is not None:
            proj, depth, why = self._lidar(points_body, points_t_ns, t_ref, poses)
            if proj is not None:  # the pixels the points fell on, as sparse_depth_image has
                uv = proj.uv[proj.mask].astype(np.int64)
                lin = uv[:, 1] * w + uv[:, 0]
            put("lidar", None if depth is None else depth_channel_u8(
                depth, self.options.d_max_m, self.kernel_px, lin), why)
        else:
            notes["lidar"] = "no points"
        if self.thermal is None:
            notes["thermal"] = "no thermal camera"
        elif thermal is None:
            notes["thermal"] = "no image"
        else:
            put("thermal", *self._thermal(thermal, depth, lin, t_ref, poses))
        present.sort(key=CHANNELS.index)
        blank = np.zeros((h, w), np.uint8) if any(p is None for p in planes) else None
        image = cv2.merge([blank if p is None else p for p in planes])
        return Composite(image, tuple(present), notes, problems, proj)

    def visual_problem(self, frame: ImageFrame) -> str | None:
        """Why ``frame`` cannot be the visual channel (None: it can)."""
        why = self.reference.size_problem(frame.width, frame.height)
        if why is None and frame.encoding not in ("bgr8", "mono8"):
            why = f"camera {self.reference.name}: {frame.encoding} is not a visual image"
        return why

    def thermal_problem(self, frame: ImageFrame) -> str | None:
        """Why ``frame`` cannot be the thermal channel (None: it can): no thermal camera,
        another size than its calibration, 16-bit counts without a usable kelvin mapping."""
        if self.thermal is None:
            return "no thermal camera is configured"
        why = self.thermal.size_problem(frame.width, frame.height)
        return why if why is not None else self._mapping_problem(frame)[1]

    def _mapping_problem(self, frame: ImageFrame) -> tuple[tuple[float, float] | None, str | None]:
        """((K per count, K at 0), None) of a 16-bit radiometric frame, (None, None) of an
        8-bit one, (None, why) when the counts have no usable kelvin mapping."""
        if frame.encoding in ("bgr8", "mono8"):
            return None, None
        name = frame.sensor or (self.thermal.name if self.thermal else "thermal")
        if frame.radiometric is None:
            return None, (f"camera {name}: 16-bit frames without a kelvin mapping "
                          "(radiometric: true, kelvin_gain, kelvin_offset)")
        try:
            gain, offset = (float(v) for v in frame.radiometric)
        except (TypeError, ValueError):
            gain = offset = math.nan
        if not (math.isfinite(gain) and math.isfinite(offset)) or gain <= 0:
            return None, f"camera {name}: kelvin mapping {frame.radiometric} is not usable"
        return (gain, offset), None

    # -- channels ------------------------------------------------------------------------

    def _grey(self, frame: ImageFrame) -> tuple[np.ndarray | None, str]:
        why = self.visual_problem(frame)
        if why is not None:
            return None, why
        if frame.encoding == "bgr8":
            return cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY), "grey of bgr8"
        return frame.image, "mono8"

    def _lidar(self, points_body: npt.ArrayLike, points_t_ns: int | None, t_ref: int | None,
               poses: PoseFn | None) -> tuple[Projection | None, np.ndarray | None, str]:
        """The points in the reference image and their sparse depth image (nearest wins)."""
        try:
            pts = np.asarray(points_body)
        except ValueError as exc:  # ragged
            return None, None, f"points must be (N, 3) numbers ({exc})"
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
            return None, None, f"points must be (N, 3) numbers, got {pts.shape} {pts.dtype}"
        note = ""
        cam, pose = self.reference.model, self.reference.pose
        if poses is not None and points_t_ns is not None and t_ref is not None:
            try:
                proj = project_points_at(pts, points_t_ns, cam, pose, t_ref, poses)
            except ValueError as exc:  # no usable pose: as they are
                proj = project_points(pts, cam, pose)
                note = f", not moved to the image time ({exc})"
        else:
            proj = project_points(pts, cam, pose)
        return proj, sparse_depth_image(proj), \
            f"{len(pts)} points, {int(proj.mask.sum())} in view{note}"

    def _thermal(self, frame: ImageFrame, depth: np.ndarray | None, lin: np.ndarray | None,
                 t_ref: int | None, poses: PoseFn | None) -> tuple[np.ndarray | None, str]:
        rig = self.thermal
        assert rig is not None
        why = rig.size_problem(frame.width, frame.height)
        if why is not None:
            return None, why
        values, thr, why = self._thermal_values(frame)
        if values is None:
            return None, why
        motion = None
        if poses is not None and t_ref is not None and frame.t_ns != t_ref:
            try:
                a, b = relative_motion(poses, [t_ref], frame.t_ns)
                motion = (a[0], b[0])
            except ValueError as exc:
                why += f", not moved to its exposure ({exc})"
        # binarised in the thermal image, then sampled nearest: an edge moves by at most half
        # a thermal pixel, and it costs a third of interpolating the values first
        if values.dtype == np.uint8 or values.dtype == np.uint16:
            # (integer counts: v > thr exactly when v > floor(thr); OpenCV rounds the scalar)
            hot = cv2.compare(values, float(math.floor(thr)), cv2.CMP_GT)  # 0 / 255, uint8
        else:
            hot = np.greater(values, thr).view(np.uint8) * np.uint8(255)
        return self._warp(hot, reference_to_thermal(self.reference, rig, motion), depth,
                          lin), why

    def _thermal_values(self, frame: ImageFrame
                        ) -> tuple[np.ndarray | None, float, str]:
        """(the frame's values to sample, the threshold in their units, a note)."""
        o = self.options
        if frame.encoding == "bgr8":
            return cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY), o.agc_threshold, "bgr8 AGC"
        if frame.encoding == "mono8":
            return frame.image, o.agc_threshold, f"AGC, p > {o.agc_threshold}"
        mapping, why = self._mapping_problem(frame)
        if mapping is None:
            return None, 0.0, why or "no kelvin mapping"
        gain, offset = mapping
        img = frame.image
        if o.water_k is not None:
            water, src = o.water_k, "given"
        else:
            # a camera near level sees mostly sea in its lower half (not with a hull across it:
            # configure water_k where that happens)
            water = float(np.median(img[img.shape[0] // 2::4, ::4])) * gain + offset
            src = "lower half's median"
        thr_k = water + o.warm_margin_k
        return img, (thr_k - offset) / gain, \
            f"radiometric, T > {thr_k:.2f} K (water {water:.2f} K, {src})"

    def _plane_and_slope(self, mc: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, ...]:
        """(x, y, dx/dw, dy/dw), each (H, W) float32: the thermal pixel of every reference
        pixel on the plane, and its change per unit of inverse depth w (the secant to
        ``near_m``). Both are smooth in the pixel: exact on a grid every GRID_STEP_PX,
        bilinear between; kept while the cameras' relative pose is the same."""
        key = mc[0].tobytes() + mc[1].tobytes()
        if self._plane_key == key and self._plane is not None:
            return self._plane
        assert self.thermal is not None
        m, c = mc
        th, o = self.thermal.model, self.options
        w0 = 1.0 / o.plane_m
        w1 = 1.0 / o.near_m if o.near_m < o.plane_m else 2.0 * w0
        p0, seen0 = _to_pixels(m @ (self._coarse_rays / w0) + c[:, None], th, self._th_radius)
        p1, seen1 = _to_pixels(m @ (self._coarse_rays / w1) + c[:, None], th, self._th_radius)
        slope = np.where((seen0 & seen1)[:, None], (p1 - p0) / np.float32(w1 - w0),
                         np.float32(0.0)).astype(np.float32)
        planes = tuple(self._upsample(a) for a in (p0[:, 0], p0[:, 1], slope[:, 0], slope[:, 1]))
        if not seen0.all():  # pixels next to a node the thermal camera cannot see see nothing
            # (an x at OUTSIDE is enough: the slopes there are bounded, the nodes' are 0)
            planes[0][self._upsample(seen0.astype(np.float32)) < 0.999] = OUTSIDE
        self._plane, self._plane_key = planes, key
        return planes

    def _upsample(self, nodes: np.ndarray) -> np.ndarray:
        """(H, W) float32 bilinear between the grid's node values (flat, row-major): a view
        into the resized grid (OpenCV takes its row stride)."""
        nv, nu = self._coarse_shape
        st, (h, w) = GRID_STEP_PX, self.size
        fine = cv2.resize(np.ascontiguousarray(nodes, np.float32).reshape(nv, nu),
                          (nu * st, nv * st), interpolation=cv2.INTER_LINEAR)
        out: np.ndarray = fine[st:st + h, st:st + w]
        return out

    def _band(self, depth: np.ndarray | None, lin: np.ndarray | None
              ) -> tuple[int, int, np.ndarray] | None:
        """(r0, r1, the inverse depth of rows r0..r1 minus the plane's, dilated): every row
        a LiDAR depth reaches lies in [r0, r1), so dilating that band alone is exact; None
        without depth. ``lin``: the flat indices of the depth image's pixels, when known."""
        if depth is None:
            return None
        if lin is None:
            lin = np.flatnonzero(depth)
        if lin.size == 0:
            return None
        h, w = self.size
        k = self.warp_kernel_px
        r0 = max(int(lin.min()) // w - k // 2, 0)
        r1 = min(int(lin.max()) // w + k // 2 + 1, h)
        # inverse depth, dilated: the largest (the nearest) wins, empty stays 0
        inv = np.zeros((r1 - r0, w), np.float32)
        inv.ravel()[lin - r0 * w] = np.float32(1.0) / depth.ravel()[lin]
        band = cv2.dilate(inv, np.ones((k, k), np.uint8))
        band -= np.float32(1.0 / self.options.plane_m) * (band > 0)
        return r0, r1, band

    def _maps(self, mc: tuple[np.ndarray, np.ndarray], depth: np.ndarray | None = None,
              lin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(map_x, map_y), (H, W) float32: the thermal pixel of every reference pixel on the
        plane, moved along the secant by the inverse depth the LiDAR gives in the sparse
        ``depth`` image, dilated to cover the parallax of an object ``near_m`` away. A
        sideways offset between undistorted cameras makes the pixel linear in inverse depth;
        distortion and an offset along the axis bend it a little (bench_composite measures
        how little). :meth:`_warp` samples with it without building it whole."""
        px, py, sx, sy = self._plane_and_slope(mc)
        got = self._band(depth, lin)
        if got is None:
            return px, py
        r0, r1, band = got
        mx, my = px.copy(), py.copy()
        mx[r0:r1] += band * sx[r0:r1]
        my[r0:r1] += band * sy[r0:r1]
        return mx, my

    def _warp(self, hot: np.ndarray, mc: tuple[np.ndarray, np.ndarray],
              depth: np.ndarray | None = None, lin: np.ndarray | None = None) -> np.ndarray:
        """The binarised thermal image ``hot`` sampled (nearest) at :meth:`_maps`: rows no
        LiDAR depth reaches straight on the cached plane map, the band's on the moved one."""
        px, py, sx, sy = self._plane_and_slope(mc)
        h, w = self.size
        out = np.empty((h, w), np.uint8)

        def sample(r0: int, r1: int, mx: np.ndarray, my: np.ndarray) -> None:
            if r1 > r0:
                cv2.remap(hot, mx, my, cv2.INTER_NEAREST, dst=out[r0:r1],
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)

        got = self._band(depth, lin)
        if got is None:
            sample(0, h, px, py)
            return out
        r0, r1, band = got
        sample(0, r0, px[:r0], py[:r0])
        sample(r0, r1, px[r0:r1] + band * sx[r0:r1], py[r0:r1] + band * sy[r0:r1])
        sample(r1, h, px[r1:], py[r1:])
        return out


def composite_image(reference: CameraRig, visual: ImageFrame | None, *,
                    thermal_rig: CameraRig | None = None, thermal: ImageFrame | None = None,
                    points_body: npt.ArrayLike | None = None, points_t_ns: int | None = None,
                    t_ns: int | None = None, poses: PoseFn | None = None,
                    options: CompositeOptions | None = None) -> Composite:
    """One composite (see the module). Per tick, keep a :class:`CompositeBuilder` instead:
    it keeps the thermal warp between ticks."""
    return CompositeBuilder(reference, thermal_rig, options)(
        visual, thermal=thermal, points_body=points_body, points_t_ns=points_t_ns, t_ns=t_ns,
        poses=poses)


def parallax_px(reference: CameraRig, thermal: CameraRig, true_m: npt.ArrayLike,
                plane_m: float, pixels: npt.ArrayLike | None = None) -> np.ndarray:
    """Registration error (reference pixels) the plane ``z = plane_m`` leaves on a thermal
    image of an object whose true depth is ``true_m`` (broadcast), seen at the reference
    ``pixels`` (N, 2; default the image centre): (K, N) for K depths.

    The object at pixel u and depth ``true_m`` shows in the thermal image at q; the plane
    map puts q where the thermal ray through q meets the plane, seen from the reference:
    u'. The error is ``|u' - u|``.
    """
    ref = reference.model
    uv = np.array([[ref.cx, ref.cy]]) if pixels is None else \
        np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    z = np.atleast_1d(np.asarray(true_m, dtype=np.float64)).ravel()
    m, c = reference_to_thermal(reference, thermal)
    rays = _rays(ref, uv[:, 0], uv[:, 1])  # (3, N)
    p_ref = (rays[:, None, :] * z[None, :, None]).reshape(3, -1)  # (3, K N)
    p_t = m @ p_ref + c[:, None]  # the object in the thermal frame
    # the thermal ray through it, in the reference frame: from the thermal camera's centre
    # -M^T c along M^T p_t; it meets the plane z = plane_m at s
    centre = -m.T @ c
    d = m.T @ p_t
    s = (plane_m - centre[2]) / d[2]
    q = centre[:, None] + d * s
    err = np.hypot(*(ref.project(q.T) - ref.project(p_ref.T)).T)
    out: np.ndarray = err.reshape(len(z), len(uv))
    return out
