"""The maths of late fusion (paper 002): a camera box, the LiDAR points that fall in it, and
where the box says the obstacle is when no LiDAR point does.

Paper 002 averages the range and azimuth of the points inside a detection box. A mean is
pulled by whatever else the box holds: a wave crest in front of a boat, the quay behind it,
the sky-line of a far shore. :func:`nearest_dense_mode` keeps instead the points of the
nearest *dense* group along range, which is the object the box was drawn around (a box is
the object's silhouette; anything nearer that is dense enough would hide it).

Without LiDAR support, :func:`camera_only_position` places the box where its bottom edge
meets the sea (a hull sits on the water), and says how far off that can be.
:func:`fuse_class` combines the LiDAR classifier's and the detector's classes.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from edge.geo import rotation_zyx
from edge.messages import NavState
from edge.perception.camera_rig import CameraRig
from edge.perception.detection2d import Box2D

# -- the nearest dense mode of the in-box ranges ------------------------------------------------

MODE_BIN_M = 0.5  # histogram bin near the vessel...
MODE_BIN_SHARE = 0.01  # ...growing to this share of the range far out (1 m at 100 m)
MODE_MIN_SHARE = 0.15  # a dense bin holds at least this share of the box's points...
MODE_MIN_POINTS = 3  # ...and at least this many


def _bin_coordinate(r: np.ndarray, bin_m: float, share: float) -> np.ndarray:
    """Range in units of the local bin width ``w(r) = max(bin_m, share * r)``: linear near
    the vessel, logarithmic beyond ``r0 = bin_m / share``, continuous at ``r0``."""
    r0 = bin_m / share
    far = r > r0
    out = r / bin_m
    out[far] = r0 / bin_m + np.log(r[far] / r0) / share
    return out


def nearest_dense_mode(ranges: npt.ArrayLike, bin_m: float = MODE_BIN_M,
                       min_share: float = MODE_MIN_SHARE, bin_share: float = MODE_BIN_SHARE,
                       min_points: int = MODE_MIN_POINTS) -> np.ndarray:
    """Boolean mask of the points in the nearest dense mode of the range distribution.

    The ranges are histogrammed in bins that widen with range (``max(bin_m, bin_share *
    r)``: a hull's depth and the LiDAR's spread both grow with it). A bin is *dense* when
    it and its two neighbours together hold at least ``min_share`` of the points and at
    least ``min_points``; the mode is the nearest dense bin grown forwards and backwards
    over every neighbouring bin that holds any point, so a gap of one empty bin separates a
    boat from the quay behind it, and a few scattered water returns in front never make a
    dense bin. With no dense bin (too few points) the mask is empty.
    """
    r = np.asarray(ranges, dtype=np.float64).ravel()
    mask = np.zeros(len(r), bool)
    ok = np.isfinite(r) & (r > 0)
    if int(ok.sum()) < min_points:
        return mask
    s = _bin_coordinate(r[ok], bin_m, bin_share)
    b = np.floor(s - s.min()).astype(np.int64)
    counts = np.bincount(b)
    # each bin with its two neighbours (padded: "same" gives 3 values for 2 bins)
    smooth = np.convolve(np.pad(counts, 1), np.ones(3, np.int64), mode="valid")
    need = max(float(min_points), min_share * len(b))
    dense = np.flatnonzero((smooth >= need) & (counts > 0))
    if not dense.size:
        return mask
    first = int(dense[0])
    empty = np.flatnonzero(counts == 0)
    lo = int(empty[empty < first].max()) + 1 if np.any(empty < first) else 0
    hi = int(empty[empty > first].min()) if np.any(empty > first) else len(counts)
    idx = np.flatnonzero(ok)
    mask[idx[(b >= lo) & (b < hi)]] = True
    return mask


CONTAINED_SHARE = 0.8  # a cluster this much inside a box is part of the box's object


def contained_clusters(box_labels: np.ndarray, image_labels: np.ndarray, n_clusters: int,
                       min_share: float = CONTAINED_SHARE, min_points: int = MODE_MIN_POINTS
                       ) -> np.ndarray:
    """Boolean (n_clusters,): the clusters whose projected points lie at least ``min_share``
    inside a box (``box_labels``: the cluster label of each of its points, -1 none) out of
    all their points in the image (``image_labels``).

    A box is drawn around one object's silhouette, so a cluster wholly inside it is a part
    of that object the range mode may have cut off (a sailing boat's mast and sail behind
    its hull), while the quay behind a boat or the boat beside it runs out of the box.
    """
    inside = np.bincount(box_labels[box_labels >= 0], minlength=n_clusters)[:n_clusters]
    seen = np.bincount(image_labels[image_labels >= 0], minlength=n_clusters)[:n_clusters]
    out: np.ndarray = (seen >= min_points) & (inside >= min_share * np.maximum(seen, 1))
    return out


# -- camera-only position: where the box's bottom edge meets the sea ----------------------------

PIXEL_SIGMA = 1.5  # the box's bottom edge against the true waterline, pixels (1 sigma)
ATTITUDE_SIGMA_KNOWN_RAD = math.radians(0.3)  # roll/pitch from an attitude source
ATTITUDE_SIGMA_LEVEL_RAD = math.radians(2.0)  # assumed level: what a boat rolls unseen
CAMERA_MAX_RANGE_M = 300.0
DEPTH_SHARE = 0.25  # the object's centre behind its nearest waterline point, in box widths

# p_frd = OPTICAL_TO_FRD @ p_optical (x forward = optical z, y starboard = optical x, ...)
_OPTICAL_TO_FRD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _attitude_known(nav: NavState | None) -> bool:
    return nav is not None and bool(getattr(nav, "attitude_sensor", ""))


def _level(nav: NavState | None) -> np.ndarray:
    """Body -> levelled body (heading-free) rotation: un-roll and un-pitch when measured."""
    if nav is None or not _attitude_known(nav):
        return np.eye(3)
    return rotation_zyx(0.0, float(nav.pitch_rad), float(nav.roll_rad))


def pixel_ray(rig: CameraRig, u: float, v: float) -> tuple[np.ndarray, np.ndarray]:
    """``(origin, direction)`` in the body frame of the ray through pixel (u, v) of the
    rig's delivered image (its distortion removed)."""
    model = rig.model
    uv = np.array([[u, v]], np.float64)
    if np.any(model.D):
        uv = model.undistort_pixels(uv)
    ray_opt = np.array([(uv[0, 0] - model.cx) / model.fx, (uv[0, 1] - model.cy) / model.fy, 1.0])
    r_cb, t_cb = rig.pose
    d = np.asarray(r_cb, np.float64) @ (_OPTICAL_TO_FRD @ ray_opt)
    return np.asarray(t_cb, np.float64).reshape(3), d / np.linalg.norm(d)


def camera_only_position(box: Box2D, rig: CameraRig, nav: NavState | None,
                         waterline_z: float, max_range_m: float = CAMERA_MAX_RANGE_M,
                         pixel_sigma: float = PIXEL_SIGMA) -> tuple[np.ndarray, float] | None:
    """Where a box's object sits on the sea, in the body frame, and its 1-sigma error.

    The box's bottom edge is where the object's waterline comes nearest: the ray through
    the bottom-centre of the box meets the sea plane ``z = waterline_z`` of the levelled
    body frame (levelled with the nav state's roll and pitch when an attitude source
    measured them, else taken as level) at that nearest range ``D``. Box coordinates are
    pixel edges (a box around rows 10..19 ends at 20) and the camera model's are pixel
    centres, so the edge is half a pixel above ``y1`` (at 100 m from 3 m up that half pixel
    is 3 m of range). None when the ray does not come down to the sea (at or above the
    horizon) or meets it beyond ``max_range_m``.

    The nearest waterline point is a hull's nearest corner, which for a hull seen at an
    angle lies at one end of the box, not on its centre ray, and in front of the hull's
    middle. A centrally symmetric footprint's centre does lie on the centre ray (far off),
    ``d / 2`` behind the nearest point, ``d`` its depth along the line of sight; for an
    unknown heading a hull's mean ``d`` equals its mean apparent width ``w``. The point is
    placed :data:`DEPTH_SHARE` of ``w`` behind ``D`` on the centre ray: inside the footprint
    of any hull up to 3 times as long as wide at any heading (half ``w`` overshoots a hull
    seen broadside by up to half its length), and a buoy's near half.

    Error: with the camera ``h`` above the sea and the ray ``theta`` below the horizon,
    ``D = h / tan(theta)``, so ``dD/dtheta = (D^2 + h^2) / h``: it grows as range squared
    over height. ``theta`` is off by the edge's pixel error over the focal length and by
    the attitude error (much larger when level is assumed); across the ray, the same pixel
    error gives ``D * pixel_sigma / fx``; along it, the object's unknown depth adds half
    that offset (its centre within a quarter of ``w`` of the point for the hulls above).
    ``sigma_m`` is the three in quadrature.
    """
    u = 0.5 * (box.x0 + box.x1) - 0.5  # pixel edges -> the model's pixel centres
    v = float(box.y1) - 0.5
    origin, d = pixel_ray(rig, u, v)
    lev = _level(nav)
    o_l, d_l = lev @ origin, lev @ d
    h = float(waterline_z - o_l[2])  # camera height above the sea (FRD: z down)
    horiz = math.hypot(d_l[0], d_l[1])
    if h <= 0.0 or d_l[2] <= 1e-9 or horiz <= 0.0:
        return None
    theta = math.atan2(d_l[2], horiz)  # depression below the horizon
    dist = h / math.tan(theta)  # horizontal, from the camera
    s = h / d_l[2]
    width_m = max(float(box.width), 0.0) / rig.model.fx * s  # apparent width at the edge
    behind = DEPTH_SHARE * width_m
    p_l = o_l + s * d_l
    p_l[:2] += behind * d_l[:2] / horiz
    if math.hypot(p_l[0], p_l[1]) > max_range_m:
        return None
    att = ATTITUDE_SIGMA_KNOWN_RAD if _attitude_known(nav) else ATTITUDE_SIGMA_LEVEL_RAD
    sigma_theta = math.hypot(pixel_sigma / rig.model.fy, att)
    sigma_range = (dist * dist + h * h) / h * sigma_theta
    sigma_cross = dist * pixel_sigma / rig.model.fx
    return lev.T @ p_l, math.sqrt(sigma_range ** 2 + sigma_cross ** 2 + (0.5 * behind) ** 2)


# -- the class of a fused detection --------------------------------------------------------------

LIDAR_WEIGHT = 0.5  # the Random Forest's full weight against the detector's 1
LIDAR_POINTS_HALF = 50.0  # the LiDAR classifier's weight is half its full at this many points
CAMERA_RANGE_HALF_M = 150.0  # the detector's weight is 1/2 at this range


def class_key(name: str) -> str:
    """One spelling for a class name ("Motor boat" -> "motor_boat")."""
    return name.strip().lower().replace(" ", "_").replace("-", "_")


def fuse_class(lidar_class: str, lidar_prob: float, lidar_points: int, cam_class: str,
               cam_score: float, range_m: float) -> tuple[str, float]:
    """The fused class and its probability: a weighted naive-Bayes product.

    Each source is read as a distribution over the classes either names (the named class at
    its probability, the rest spread evenly over the others), raised to a weight in [0, 1]
    (a logarithmic opinion pool) and the two multiplied and normalised. The LiDAR's weight
    ``0.5 n / (n + 50)`` grows with its points (the Random Forest is trained on clusters of
    more than 50 points, paper 001) but stays at half the detector's: it sees one side of a
    cluster's shape, where a ship's broadside and a quay's wall look alike, while the
    detector sees the whole silhouette with its superstructure. The camera's ``1 / (1 + (r / 150 m)^2)`` falls with range as
    a target shrinks to a few pixels. A LiDAR class "unknown" (no classifier) or a
    probability of 0 carries nothing. Agreement raises the probability above either
    source's; on disagreement the better-weighted, more confident source wins.
    """
    lc, cc = class_key(lidar_class), class_key(cam_class)
    lidar_known = lc not in ("", "unknown") and lidar_prob > 0.0
    if not lidar_known:
        return cc, float(cam_score)
    classes = sorted({lc, cc} | {"_other"})  # a third class keeps "the rest" non-empty
    k = len(classes)

    def dist(name: str, p: float) -> np.ndarray:
        p = float(np.clip(p, 1e-3, 1.0 - 1e-3))
        out = np.full(k, (1.0 - p) / (k - 1))
        out[classes.index(name)] = p
        return out

    w_l = LIDAR_WEIGHT * lidar_points / (lidar_points + LIDAR_POINTS_HALF)
    w_c = 1.0 / (1.0 + (max(range_m, 0.0) / CAMERA_RANGE_HALF_M) ** 2)
    log_post = w_l * np.log(dist(lc, lidar_prob)) + w_c * np.log(dist(cc, cam_score))
    post = np.exp(log_post - log_post.max())
    post /= post.sum()
    post[classes.index("_other")] = -1.0  # never the answer
    best = int(np.argmax(post))
    return classes[best], float(post[best])
