"""Paper 000's M-ACF fusion, one 2D detection at a time: object-centric crops, LiDAR and
stereo depth in each crop with their confidences, the confidence-weighted fused depth, its
back-projection to 3D and the object's position from PCA-K-Means.

The steps, as the paper gives them ("M-ACF Net" section), and what we chose where it is
silent:

- **Crop.** Each 2D box is grown by ``margin`` (a fraction of the box's own width and height,
  on each side) and clipped to the image (:func:`object_crop`). The paper names the crop step
  but gives no margin; the default :data:`DEFAULT_MARGIN` (0.1) keeps the boat's edges that a
  detector's box cuts off and gives the stereo matcher context, without taking in much sea.
- **LiDAR depth** (:func:`lidar_view`, :func:`lidar_depth`). The frame's body points are
  cropped to the camera's field of view (its image: the exact FOV, where the paper takes
  +-60 deg), reduced to 0.2 m voxel centroids (Eqs. 4-5), and, per crop, passed through SOR
  with ``std_ratio`` 1.5 (Eqs. 6-7). SOR runs on each crop's points, not on the whole frame:
  its statistics are global to the cloud it sees, and over a whole frame a sparse boat at
  100 m looks like an outlier beside near hulls (see ``edge.perception.sor``). The surviving
  voxels projected into the crop are the sparse map ``D_L`` (optical-axis depth, the nearest
  per pixel) and ``C_L = N_filtered / N_raw`` (Eq. 10): the SOR inliers over the voxels in
  the crop before SOR, the share of the crop's points the preprocessing keeps.
- **Stereo depth** (:func:`stereo_depth`): SGBM with the left-right check on a band of rows
  spanning the crop, and columns widened by the disparity search range (both views need it),
  so the cost scales with the boxes, not with the image. ``D_S = f B / d``;
  ``C_S = 1 - N_occ / N_total`` (Eq. 11) over the crop. With the matcher's
  ``lr_speckle_px``, the small islands the check left count as inconsistent too
  (``stereo.speckle_inconsistent``).
- **Fusion** (:func:`fuse_depth`): ``alpha = C_L / (C_L + C_S)`` (Eq. 9), one value per crop
  (the paper's "local region"), ``F = alpha D_L + (1 - alpha) D_S`` (Eq. 8) where both exist,
  the one that exists elsewhere. The paper fuses "sparse LiDAR and dense stereo" and does
  not densify ``D_L``; neither do we, so a fused map is the stereo's but at the LiDAR's
  pixels. One object's depth for the depth table comes two ways (:func:`object_depths`):
  the paper's, the robust depth of that map (``fused_eq8``: it follows the stereo), and
  ours, object-level (:func:`fuse_object_depth`: each source's object depth weighted by its
  own error model, the LiDAR's where they disagree).
- **3D** (:func:`backproject`): Eq. 12, ``X = Z (u - cx) / fx``, ``Y = Z (v - cy) / fy``, then
  the rig's pose into the body frame.
- **Object** (:func:`object_points`, :func:`object_fit`): the pixels of the nearest
  dense mode of the fused depths inside the box (:func:`nearest_mode`: water in front and the
  quay behind a boat are other modes), then Algorithm 1 (``clustering.pca_kmeans``): the
  position is the mean of the K-Means centroids (weighted by their points: the object's mean)
  or the PC1 extremity nearest the vessel. Algorithm 1 runs on the object's pixels thinned
  to the paper's 0.2 m voxels, weighted by their pixels (:func:`object_cloud`): the same
  position, without a K-Means over every pixel of a near hull.

Depths here are optical-axis (z) depths in metres, NaN where a map has none.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from edge.messages import PoseFn
from edge.perception.camera_model import CameraModel
from edge.perception.camera_rig import CameraRig
from edge.perception.clustering import PcaKMeans, pca_kmeans
from edge.perception.detection2d import Box2D
from edge.perception.obstacles import ClusterShape, measure_cluster
from edge.perception.projection import FRD_TO_OPTICAL, project_points_at
from edge.perception.sor import sor_mask
from edge.perception.stereo import StereoMatcher, lr_inconsistent, speckle_inconsistent
from edge.perception.voxel import voxel_downsample

DEFAULT_MARGIN = 0.1
VOXEL_M = 0.2  # paper 000's grid-searched voxel size
SOR_STD_RATIO = 1.5  # paper 000's SOR multiplier k
SOR_NEIGHBOURS = 20  # PCL's and Open3D's neighbour count (the paper gives none)
MODE_BIN = 0.02  # nearest_mode's bin width in log-depth: 2 % of the depth
Position = Literal["box", "centroid", "extremity"]


# --- crops --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Window:
    """A pixel window ``[x0, x1) x [y0, y1)`` of an image."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def width(self) -> int:
        return self.x1 - self.x0

    @property
    def height(self) -> int:
        return self.y1 - self.y0

    @property
    def empty(self) -> bool:
        return self.width <= 0 or self.height <= 0

    @property
    def slices(self) -> tuple[slice, slice]:
        """``image[window.slices]`` is the crop (rows, then columns)."""
        return slice(self.y0, self.y1), slice(self.x0, self.x1)


def _box_tuple(box: Box2D | npt.ArrayLike) -> tuple[float, float, float, float]:
    if isinstance(box, Box2D):
        return box.x0, box.y0, box.x1, box.y1
    b = np.asarray(box, np.float64).ravel()
    return float(b[0]), float(b[1]), float(b[2]), float(b[3])


def object_crop(box: Box2D | npt.ArrayLike, margin: float, width: int, height: int) -> Window:
    """The object-centric crop of a box ``(x0, y0, x1, y1)``: grown by ``margin`` times the
    box's width (left and right) and height (top and bottom), rounded outwards, clipped to
    the ``width`` x ``height`` image."""
    if margin < 0:
        raise ValueError("margin must be >= 0")
    x0, y0, x1, y1 = _box_tuple(box)
    mx, my = margin * max(x1 - x0, 0.0), margin * max(y1 - y0, 0.0)
    return Window(int(np.clip(np.floor(x0 - mx), 0, width)),
                  int(np.clip(np.floor(y0 - my), 0, height)),
                  int(np.clip(np.ceil(x1 + mx), 0, width)),
                  int(np.clip(np.ceil(y1 + my), 0, height)))


def box_window(box: Box2D | npt.ArrayLike, width: int, height: int) -> Window:
    """The box itself as a pixel window (a crop with no margin)."""
    return object_crop(box, 0.0, width, height)


# --- LiDAR depth in a crop ----------------------------------------------------------------------
@dataclass(frozen=True)
class LidarView:
    """One tick's LiDAR points as one camera image sees them (made once per camera)."""

    raw_uv: np.ndarray  # (N, 2) float32: pixels of the raw returns inside the image
    xyz: np.ndarray  # (M, 3) float32 body points: voxel centroids of the kept in-view points
    uv: np.ndarray  # (M, 2) float32 their pixels
    depth: np.ndarray  # (M,) float32 their optical-axis depth (m)


def lidar_view(raw_xyz: npt.ArrayLike, kept: npt.ArrayLike | None, t_points_ns: int,
               rig: CameraRig, image_t_ns: int, poses: PoseFn | None,
               voxel_m: float = VOXEL_M) -> LidarView:
    """Project a tick's body points (at ``t_points_ns``) into ``rig``'s image taken at
    ``image_t_ns`` (moved there with ``poses``): the raw returns for ``N_raw``, and the
    ``kept`` ones (a bool mask: the points the LiDAR path's water, hull and spray filters
    keep; all when None) inside the field of view as ``voxel_m`` voxel centroids."""
    pts = np.asarray(raw_xyz, np.float32).reshape(-1, 3)
    keep = np.ones(len(pts), bool) if kept is None else np.asarray(kept, bool)
    proj = project_points_at(pts, t_points_ns, rig.model, rig.pose, image_t_ns, poses)
    raw_uv = proj.uv[proj.mask]
    sel = proj.mask & keep
    if not sel.any():
        e2, e1 = np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
        return LidarView(raw_uv, np.zeros((0, 3), np.float32), e2, e1)
    vox = voxel_downsample(pts[sel], np.zeros(int(sel.sum()), np.float32), voxel_m)
    vp = project_points_at(vox.xyz, t_points_ns, rig.model, rig.pose, image_t_ns, poses)
    m = vp.mask  # a centroid can fall just outside the image its points were in
    return LidarView(raw_uv, vox.xyz[m], vp.uv[m], vp.depth[m])


@dataclass(frozen=True)
class LidarDepth:
    """The sparse LiDAR depth of one crop and its confidence."""

    depth: np.ndarray  # (h, w) float32 metres, NaN where no point
    confidence: float  # C_L = n_filtered / n_voxels (0 with no voxel in the crop)
    n_raw: int  # raw returns in the crop
    n_filtered: int  # voxels left in the crop after SOR
    xyz: np.ndarray  # (n_filtered, 3) float32 body points of those voxels
    n_voxels: int = 0  # voxels in the crop before SOR (the paper's N_raw)


def _in_window(uv: np.ndarray, w: Window) -> np.ndarray:
    u, v = uv[:, 0], uv[:, 1]
    return (u >= w.x0) & (u < w.x1) & (v >= w.y0) & (v < w.y1)


def lidar_depth(view: LidarView, window: Window, std_ratio: float = SOR_STD_RATIO,
                neighbours: int = SOR_NEIGHBOURS) -> LidarDepth:
    """``D_L`` and ``C_L`` of one crop: SOR on the crop's voxels, the survivors' depth at
    their pixels (the nearest where two share one). ``C_L`` is the share of the crop's
    voxels SOR keeps (paper 000, Eq. 10: ``N_raw`` counts the points after the voxel grid,
    ``N_filtered`` the SOR inliers among them); it is not voxels over raw returns, which
    falls with the returns per voxel (small close in, where a voxel holds dozens) and so
    says how dense the cloud is, not how clean."""
    depth = np.full((max(window.height, 0), max(window.width, 0)), np.nan, np.float32)
    n_raw = int(np.count_nonzero(_in_window(view.raw_uv, window))) if not window.empty else 0
    idx = np.flatnonzero(_in_window(view.uv, window)) if not window.empty else np.zeros(0, int)
    n_vox = int(idx.size)
    if idx.size:
        idx = idx[sor_mask(view.xyz[idx], neighbours, std_ratio)]
    if idx.size:
        u = view.uv[idx, 0].astype(np.int64) - window.x0
        v = view.uv[idx, 1].astype(np.int64) - window.y0
        d = view.depth[idx]
        lin = v * window.width + u
        order = np.lexsort((-d, lin))  # per pixel the nearest written last: it wins
        depth.ravel()[lin[order]] = d[order]
    conf = idx.size / n_vox if n_vox else 0.0
    return LidarDepth(depth, float(conf), n_raw, int(idx.size), view.xyz[idx], n_vox)


# --- stereo depth in a crop ---------------------------------------------------------------------
@dataclass(frozen=True)
class StereoDepth:
    """The stereo depth of one crop and its confidence."""

    depth: np.ndarray  # (h, w) float32 metres, NaN where no consistent disparity
    disparity: np.ndarray  # (h, w) float32 px, 0 where none
    inconsistent: np.ndarray  # (h, w) bool: failed the left-right check
    confidence: float  # C_S = 1 - n_occ / n_total (0 for an empty crop)


def stereo_band(window: Window, matcher: StereoMatcher, width: int, height: int) -> Window:
    """The window SGBM matches for a crop: its rows (plus the block's half height), its
    columns widened on both sides by the search range and the block (the left view's matches
    lie up to that far left, the right view's to the right), aligned to the downscale."""
    p = matcher.params
    s = p.downscale
    reach = (p.min_disparity + p.num_disparities) * s + p.block_size * s
    half = p.block_size * s
    x0, x1 = max(window.x0 - reach, 0), min(window.x1 + reach, width)
    y0, y1 = max(window.y0 - half, 0), min(window.y1 + half, height)
    x0, y0 = x0 - x0 % s, y0 - y0 % s
    x1, y1 = min(x1 + (-x1) % s, width), min(y1 + (-y1) % s, height)
    return Window(x0, y0, x1, y1)


def stereo_depth(left: np.ndarray, right: np.ndarray, window: Window, matcher: StereoMatcher,
                 focal_px: float, baseline_m: float) -> StereoDepth:
    """``D_S = f B / d`` and ``C_S`` of one crop of a rectified pair, SGBM and the
    left-right check run on :func:`stereo_band` only."""
    h, w = left.shape[:2]
    shape = (max(window.height, 0), max(window.width, 0))
    if window.empty:
        return StereoDepth(np.full(shape, np.nan, np.float32), np.zeros(shape, np.float32),
                           np.zeros(shape, bool), 0.0)
    band = stereo_band(window, matcher, w, h)
    dl, bad = _match_band(left, right, band, matcher)
    return _crop_depth(dl, bad, band, window, focal_px, baseline_m)


def stereo_depths(left: np.ndarray, right: np.ndarray, windows: list[Window],
                  matcher: StereoMatcher, focal_px: float, baseline_m: float
                  ) -> list[StereoDepth]:
    """:func:`stereo_depth` of several crops of one pair, SGBM run once per group of crops
    whose bands share rows (the boxes of one scene sit along the horizon, so their bands
    overlap and one SGBM over the group's rows costs less than one per crop); a crop's
    result is its part of its group's band."""
    h, w = left.shape[:2]
    out: list[StereoDepth | None] = [None] * len(windows)
    live = [i for i, win in enumerate(windows) if not win.empty]
    for i in set(range(len(windows))) - set(live):
        out[i] = stereo_depth(left, right, windows[i], matcher, focal_px, baseline_m)
    bands = {i: stereo_band(windows[i], matcher, w, h) for i in live}
    for group in _row_groups(bands):
        x0 = min(bands[i].x0 for i in group)
        x1 = max(bands[i].x1 for i in group)
        band = Window(x0, min(bands[i].y0 for i in group), x1,
                      max(bands[i].y1 for i in group))
        dl, bad = _match_band(left, right, band, matcher)
        for i in group:
            out[i] = _crop_depth(dl, bad, band, windows[i], focal_px, baseline_m)
    return [d for d in out if d is not None]


def _row_groups(bands: dict[int, Window]) -> list[list[int]]:
    """The bands' indices grouped where their row ranges overlap (transitively)."""
    groups: list[list[int]] = []
    end = -1
    for i in sorted(bands, key=lambda j: bands[j].y0):
        if groups and bands[i].y0 < end:
            groups[-1].append(i)
            end = max(end, bands[i].y1)
        else:
            groups.append([i])
            end = bands[i].y1
    return groups


def _match_band(left: np.ndarray, right: np.ndarray, band: Window, matcher: StereoMatcher
                ) -> tuple[np.ndarray, np.ndarray]:
    """Left disparity of a band and its left-right inconsistent pixels."""
    lb, rb = left[band.slices], right[band.slices]
    dl = matcher.disparity_left(lb, rb)
    if matcher.params.lr_check:
        bad = lr_inconsistent(dl, matcher.disparity_right(lb, rb),
                              matcher.params.lr_tolerance_px)
        bad = speckle_inconsistent(dl, bad, matcher.params.lr_speckle_px,
                                   float(matcher.params.downscale))
    else:
        bad = ~(dl > 0)
    return dl, bad


def _crop_depth(dl: np.ndarray, bad: np.ndarray, band: Window, window: Window,
                focal_px: float, baseline_m: float) -> StereoDepth:
    """``D_S`` and ``C_S`` of a crop from its band's disparity and inconsistency."""
    rows = slice(window.y0 - band.y0, window.y1 - band.y0)
    cols = slice(window.x0 - band.x0, window.x1 - band.x0)
    d, inc = dl[rows, cols], bad[rows, cols]
    ok = ~inc & (d > 0)
    z = np.full(d.shape, np.nan, np.float32)
    z[ok] = np.float32(focal_px * baseline_m) / d[ok]
    conf = 1.0 - float(np.count_nonzero(inc)) / inc.size
    return StereoDepth(z, d, inc, conf)


def stereo_sigma_m(depth_m: float | np.ndarray, focal_px: float, baseline_m: float,
                   sigma_d_px: float) -> float | np.ndarray:
    """The stereo depth error model ``sigma_Z = Z^2 sigma_d / (f B)`` (1 sigma, metres)."""
    return np.asarray(depth_m) ** 2 * sigma_d_px / (focal_px * baseline_m)


def disparity_floor(sigma_d_px: float, max_rel_error: float) -> float:
    """The smallest disparity (px) whose depth the error model puts within ``max_rel_error``
    of itself (1 sigma): ``sigma_Z / Z = sigma_d / d``, so ``d >= sigma_d / max_rel_error``.

    Below it a stereo depth is noise, and worse, biased: on the harness's 0.4 m x 700 px
    pair matched at half resolution, targets at 105-140 m (true disparity 2-2.7 px) came
    out at 2.0-2.4 px, 15-40 % far, at every tick."""
    if max_rel_error <= 0:
        raise ValueError("max_rel_error must be > 0")
    return float(sigma_d_px / max_rel_error)


def stereo_within(sd: StereoDepth, window: Window, box: Window, max_depth_m: float
                  ) -> StereoDepth:
    """The crop's stereo depth, or none at all when the object's (:func:`robust_depth` of
    the box's pixels) lies past ``max_depth_m`` (its disparity under the floor,
    :func:`disparity_floor`). The cut is per object, not per pixel: a hull's disparities
    scatter about its true one, and a per-pixel floor keeps those just over it, a false mode
    at the floor's depth. ``C_S`` is kept (Eq. 11 counts left-right inconsistent pixels)."""
    z = robust_depth(_inner(sd.depth, window, box))
    if not np.isfinite(z) or z <= max_depth_m:
        return sd
    return StereoDepth(np.full(sd.depth.shape, np.nan, np.float32), sd.disparity,
                       sd.inconsistent, sd.confidence)


# --- fusion -------------------------------------------------------------------------------------
def fusion_weight(c_l: float, c_s: float) -> float:
    """Eq. 9, ``alpha = C_L / (C_L + C_S)``; 0.5 when neither has any confidence."""
    total = c_l + c_s
    return 0.5 if total <= 0 else float(c_l / total)


def fuse_depth(d_l: np.ndarray, d_s: np.ndarray, c_l: float, c_s: float,
               max_gap: float | np.ndarray | None = None) -> np.ndarray:
    """Eq. 8 per pixel: ``alpha D_L + (1 - alpha) D_S`` where both maps have a depth, the one
    that has it elsewhere, NaN where neither (a map marks "none" with NaN or 0).

    ``max_gap`` (metres, a scalar or a map like ``d_l``): where both have a depth but differ
    by more, they did not see the same surface (a block-matched edge of a nearer boat, a
    mismatch) and the LiDAR's, measured at that pixel, is kept: a blend of a 30 m and a
    95 m depth is a 70 m depth where nothing is."""
    a = fusion_weight(c_l, c_s)
    dl = np.asarray(d_l, np.float32)
    ds = np.asarray(d_s, np.float32)
    has_l, has_s = np.isfinite(dl) & (dl > 0), np.isfinite(ds) & (ds > 0)
    out = np.full(dl.shape, np.nan, np.float32)
    if max_gap is not None:
        with np.errstate(invalid="ignore"):
            has_s &= ~(has_l & (np.abs(ds - dl) > max_gap))
    both = has_l & has_s
    out[both] = np.float32(a) * dl[both] + np.float32(1.0 - a) * ds[both]
    out[has_l & ~has_s] = dl[has_l & ~has_s]
    out[has_s & ~has_l] = ds[has_s & ~has_l]
    return out


# --- 3D -----------------------------------------------------------------------------------------
def backproject(depth_crop: np.ndarray, window: Window, model: CameraModel,
                pose: tuple[npt.ArrayLike, npt.ArrayLike] | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 12 for every pixel of the crop with a depth: ``(points (N, 3) float64, flat pixel
    indices into the crop (N,))``. Points are in the camera's optical frame, or, with
    ``pose`` (``rig.pose``: camera FRD -> body rotation and position), in the body frame.
    A distorted model's pixels are undistorted first."""
    d = np.asarray(depth_crop, np.float64)
    flat = np.flatnonzero(np.isfinite(d) & (d > 0))
    z = d.ravel()[flat]
    v, u = np.divmod(flat, d.shape[1])
    uv = np.stack([u + window.x0, v + window.y0], axis=1).astype(np.float64)
    if np.any(model.D) and len(uv):
        n = cv2.undistortPoints(uv.reshape(-1, 1, 2), model.K, model.D).reshape(-1, 2)
    else:
        n = (uv - [model.cx, model.cy]) / [model.fx, model.fy]
    p = np.column_stack([n * z[:, None], z])
    if pose is not None:
        r_cb = np.asarray(pose[0], np.float64).reshape(3, 3)
        t_cb = np.asarray(pose[1], np.float64).reshape(3)
        p = p @ (r_cb @ FRD_TO_OPTICAL.T).T + t_cb  # optical -> camera FRD -> body
    return p, flat


# --- the object ---------------------------------------------------------------------------------
def nearest_mode(depths: npt.ArrayLike, min_share: float = 0.15, bin_rel: float = MODE_BIN
                 ) -> np.ndarray:
    """Bool mask of the depths in the nearest dense mode of their distribution.

    A histogram over log-depth (bins ``bin_rel`` wide: 2 % of the depth, so a mode keeps its
    width in bins at any range), smoothed over 3 bins. The mode is the nearest local maximum
    holding at least ``min_share`` of all the depths in its 3 bins ("dense"); it extends
    either side while the smoothed count stays above a fifth of its peak. Sea in front of a
    boat and the quay behind it are other modes, or a thin spread that is no mode at all.
    Without any dense mode, the highest peak is taken.
    """
    z = np.asarray(depths, np.float64)
    out = np.zeros(z.shape, bool)
    ok = np.isfinite(z) & (z > 0)
    if not ok.any():
        return out
    lz = np.log(z[ok])
    lo = lz.min()
    idx = ((lz - lo) / bin_rel).astype(np.int64)
    counts = np.bincount(idx)
    smooth = np.convolve(counts, np.ones(3), mode="same")
    n = lz.size
    left = np.r_[-1.0, smooth[:-1]]
    right = np.r_[smooth[1:], -1.0]
    peaks = np.flatnonzero((smooth >= left) & (smooth >= right) & (smooth >= min_share * n))
    peak = int(peaks[0]) if peaks.size else int(np.argmax(smooth))
    floor = 0.2 * smooth[peak]
    below = np.flatnonzero(smooth[:peak] < floor)
    above = np.flatnonzero(smooth[peak:] < floor)
    first = int(below[-1]) + 1 if below.size else 0
    last = peak + int(above[0]) - 1 if above.size else len(smooth) - 1
    sel = (idx >= first) & (idx <= last)
    out[np.flatnonzero(ok)[sel]] = True
    return out


def robust_depth(depth_map: np.ndarray) -> float:
    """One depth for an object from a depth map (its box's pixels): the median of the
    nearest dense mode (:func:`nearest_mode`); NaN when the map has no depth."""
    z = np.asarray(depth_map, np.float64).ravel()
    m = nearest_mode(z)
    return float(np.median(z[m])) if m.any() else float("nan")


def _inner(crop: np.ndarray, window: Window, inner: Window) -> np.ndarray:
    """The part of a crop's map inside ``inner`` (a window within ``window``), NaN outside."""
    out = np.full(crop.shape, np.nan, np.float32)
    r = slice(max(inner.y0 - window.y0, 0), max(inner.y1 - window.y0, 0))
    c = slice(max(inner.x0 - window.x0, 0), max(inner.x1 - window.x0, 0))
    out[r, c] = crop[r, c]
    return out


def depth_span(depth_crop: np.ndarray, window: Window, box: Window, min_pixels: int = 3
               ) -> tuple[float, float] | None:
    """The depth span ``(near, far)`` of the nearest dense mode of a map's pixels inside the
    box (:func:`nearest_mode`), None with fewer than ``min_pixels`` of them: on ``D_L``, where
    the LiDAR puts the object."""
    z = _inner(depth_crop, window, box).ravel()
    m = nearest_mode(z)
    if np.count_nonzero(m) < min_pixels:
        return None
    return float(z[m].min()), float(z[m].max())


def object_points(fused: np.ndarray, window: Window, box: Window, rig: CameraRig,
                  span: tuple[float, float] | None = None) -> np.ndarray:
    """The object's body points (N, 3) from a fused crop: the pixels inside the box (not its
    margin) in the nearest dense depth mode, back-projected. With ``span`` (the depths where
    the LiDAR measured the object, :func:`depth_span` on ``D_L``, widened by the stereo's
    error) only the pixels within it count: the stereo pixels of a nearer boat that overlaps
    the box, or of the sea in front of it, are far more than a sparse LiDAR mode's pixels,
    so the fused map's own nearest mode is theirs and the object is lost."""
    inside = _inner(fused, window, box)
    if span is not None:
        inside[~((inside >= span[0]) & (inside <= span[1]))] = np.nan
    mode = nearest_mode(inside.ravel()).reshape(inside.shape)
    pts, _ = backproject(np.where(mode, inside, np.nan), window, rig.model, rig.pose)
    return pts


@dataclass(frozen=True)
class ObjectCloud:
    """An object's back-projected pixels thinned to voxel centroids."""

    xyz: np.ndarray  # (M, 3) float64 body points: centroids of the occupied voxels
    weights: np.ndarray  # (M,) int64 pixels per voxel
    n_pixels: int  # pixels before thinning


def object_cloud(points: npt.ArrayLike, voxel_m: float = VOXEL_M) -> ObjectCloud:
    """The object's points on the paper's ``voxel_m`` grid, each voxel weighted by its
    pixels. A dense crop back-projects to one point per pixel (tens of thousands for a near
    hull) packed far closer than the grid: Algorithm 1 and the box fit on the weighted
    centroids give the same position within a voxel at a small fraction of the cost."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    vox = voxel_downsample(p, np.zeros(len(p), np.float32), voxel_m)
    return ObjectCloud(np.asarray(vox.xyz, np.float64), vox.count, len(p))


@dataclass(frozen=True)
class ObjectFit:
    """Where Algorithm 1 and the box fit put one object."""

    position: np.ndarray  # (3,) the position asked for
    pca: PcaKMeans
    shape: ClusterShape  # the box fit (extent, heading, nearest point)


def object_fit(points: np.ndarray, position: Position = "box",
               weights: np.ndarray | None = None) -> ObjectFit | None:
    """Algorithm 1 and the box fit on the object's points, and the object's position:
    ``centroid`` (the mean of the K-Means centroids weighted by their points), ``extremity``
    (the PC1 end nearest the vessel) or ``box`` (the centre of the box the LiDAR path fits,
    ``obstacles.measure_cluster``: a camera sees only the near faces, whose centroid lies
    short of the hull's centre). ``weights``: what each point stands for (the pixels of an
    :func:`object_cloud` voxel). None with too few points for PCA.

    Measured on rendered stereo + XT32 scenes against the simulator's target centres:
    ``box`` is the closest, ``extremity`` the furthest (it is an end of the hull by design:
    the point that matters for collision avoidance, not the centre)."""
    if len(points) < 3:
        return None
    r = pca_kmeans(points, weights)
    shape = measure_cluster(points, weights)
    if position == "extremity":
        return ObjectFit(np.asarray(r.extremity, np.float64), r, shape)
    if position == "box":
        return ObjectFit(np.asarray(shape.centre, np.float64), r, shape)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, np.float64)
    mass = np.bincount(r.labels, weights=w, minlength=len(r.centroids))
    return ObjectFit((mass @ r.centroids) / mass.sum(), r, shape)


def object_position(points: np.ndarray, position: Position = "box",
                    weights: np.ndarray | None = None
                    ) -> tuple[np.ndarray, PcaKMeans] | None:
    """:func:`object_fit`'s position and Algorithm 1's result."""
    fit = object_fit(points, position, weights)
    return None if fit is None else (fit.position, fit.pca)


# --- per-object depths for the accuracy harness -------------------------------------------------
LIDAR_RANGE_SIGMA_M = 0.02  # XT32 range accuracy (Hesai: +-2 cm), taken as 1 sigma
STEREO_SIGMA_PX = 0.25  # the mid strategy's default disparity noise (1 sigma)
MIN_LIDAR_POINTS = 3  # the mid strategy's min_box_points
AGREE_SIGMAS = 3.0  # two object depths further apart than this many sigmas saw different things


@dataclass(frozen=True)
class SourceDepth:
    """One source's depth of one object, its 1-sigma error from that source's model and the
    map pixels it rests on."""

    depth: float  # metres, NaN where the map has none in the box
    sigma: float  # metres, inf where no depth
    n: int


def lidar_object_depth(d_l: np.ndarray, window: Window, box: Window,
                       range_sigma_m: float = LIDAR_RANGE_SIGMA_M) -> SourceDepth:
    """The object's depth from the sparse ``D_L``: :func:`robust_depth` of the box's LiDAR
    pixels (the median of their nearest dense mode). Its sigma: the median's spread over the
    mode's ``n`` depths (``1.2533 std / sqrt(n)``: where the rings fell on a hull that spans
    metres in depth) with the range noise."""
    z = _inner(d_l, window, box).ravel()
    m = nearest_mode(z)
    n = int(np.count_nonzero(m))
    if n == 0:
        return SourceDepth(float("nan"), float("inf"), 0)
    zm = z[m].astype(np.float64)
    spread = 1.2533 * float(np.std(zm)) / np.sqrt(n)
    return SourceDepth(float(np.median(zm)), float(np.hypot(spread, range_sigma_m)), n)


def stereo_object_depth(d_s: np.ndarray, window: Window, box: Window, focal_px: float,
                        baseline_m: float, sigma_d_px: float = STEREO_SIGMA_PX) -> SourceDepth:
    """The object's depth from ``D_S`` (:func:`robust_depth` of the box's pixels) and the
    disparity model's sigma ``Z^2 sigma_d / (f B)`` at it, not divided by the pixel count:
    a hull's disparities share their error (SGBM's sub-pixel interpolation locks them to
    the same whole pixel), so a thousand pixels are not a thousand measurements."""
    z = _inner(d_s, window, box).ravel()
    m = nearest_mode(z)
    n = int(np.count_nonzero(m))
    if n == 0:
        return SourceDepth(float("nan"), float("inf"), 0)
    d = float(np.median(z[m]))
    return SourceDepth(d, float(stereo_sigma_m(d, focal_px, baseline_m, sigma_d_px)), n)


def fuse_object_depth(lidar: SourceDepth, stereo: SourceDepth,
                      min_lidar_points: int = MIN_LIDAR_POINTS,
                      agree_sigmas: float = AGREE_SIGMAS) -> float:
    """One object's fused depth from the two sources' object depths (our deviation from the
    paper's per-pixel Eq. 8, see :func:`object_depths`): their inverse-variance mean where
    both exist and agree within ``agree_sigmas`` of their combined error; the LiDAR's where
    they disagree (it measured that surface; the stereo matched another one or mismatched,
    as Eq. 8's gap guard in the strategy rules); the one that exists elsewhere. A LiDAR
    depth on fewer than ``min_lidar_points`` pixels does not count (a stray return)."""
    has_l = np.isfinite(lidar.depth) and lidar.n >= min_lidar_points
    has_s = bool(np.isfinite(stereo.depth))
    if has_l and has_s:
        if abs(lidar.depth - stereo.depth) > agree_sigmas * np.hypot(lidar.sigma, stereo.sigma):
            return lidar.depth
        w_l, w_s = 1.0 / max(lidar.sigma, 1e-6) ** 2, 1.0 / max(stereo.sigma, 1e-6) ** 2
        return float((w_l * lidar.depth + w_s * stereo.depth) / (w_l + w_s))
    if has_l:
        return lidar.depth
    return stereo.depth if has_s else float("nan")


@dataclass(frozen=True)
class ObjectDepth:
    """One box's object depth (optical-axis, metres; NaN where that map has none)."""

    lidar: float  # from D_L alone
    stereo: float  # from D_S alone
    fused: float  # the object-level rule (fuse_object_depth)
    alpha: float  # the crop's fusion weight
    c_lidar: float
    c_stereo: float
    fused_eq8: float = float("nan")  # the paper's: robust depth of the per-pixel Eq. 8 map
    n_lidar: int = 0  # LiDAR pixels of the object's mode in the box
    sigma_lidar: float = float("inf")
    sigma_stereo: float = float("inf")


def object_depths(boxes: list[Box2D] | list[tuple[float, float, float, float]],
                  left: np.ndarray, right: np.ndarray, view: LidarView, rig: CameraRig,
                  matcher: StereoMatcher, margin: float = DEFAULT_MARGIN,
                  sigma_d_px: float = STEREO_SIGMA_PX) -> list[ObjectDepth]:
    """Per box, the object's depth from LiDAR alone, stereo alone and fused, two ways.

    ``left``/``right``: the rectified pair ``rig`` delivers; ``view``: the tick's LiDAR points
    in that image (:func:`lidar_view`); ``matcher``: SGBM with the left-right check. Each
    source's depth is the same robust estimator (:func:`robust_depth`: median of the nearest
    dense mode) over the box's pixels of its map.

    ``fused_eq8`` is the paper's: the robust depth of the per-pixel Eq. 8 map with the crop's
    alpha. Eq. 8 blends only where both maps have a depth; ``D_L`` is sparse (tens of voxel
    pixels on a hull of thousands, the paper's "sparse LiDAR"), so everywhere else the fused
    map is ``D_S`` and its robust depth is the stereo's, errors and all. ``fused`` is ours,
    object-level (:func:`fuse_object_depth`): each source's object depth weighted by the
    inverse variance of its own error model. On the harness's quick scenes it is the better
    of the two in every range bin (README, depth table). Nothing here looks at ground truth.
    """
    h, w = left.shape[:2]
    out: list[ObjectDepth] = []
    for box in boxes:
        win = object_crop(box, margin, w, h)
        inner = box_window(box, w, h)
        ld = lidar_depth(view, win)
        sd = stereo_depth(left, right, win, matcher, rig.focal_px, rig.baseline_m)
        eq8 = fuse_depth(ld.depth, sd.depth, ld.confidence, sd.confidence)
        lo = lidar_object_depth(ld.depth, win, inner)
        so = stereo_object_depth(sd.depth, win, inner, rig.focal_px, rig.baseline_m,
                                 sigma_d_px)
        out.append(ObjectDepth(lo.depth, so.depth, fuse_object_depth(lo, so),
                               fusion_weight(ld.confidence, sd.confidence),
                               ld.confidence, sd.confidence,
                               robust_depth(_inner(eq8, win, inner)), lo.n, lo.sigma,
                               so.sigma))
    return out
