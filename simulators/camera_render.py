"""Rendering the scenario world from a camera: visual (BGR) or thermal, with ground truth.

One pass of geometry serves every mode: per-pixel rays, the sea plane (d = 0) with two wave
trains, every target's solids (boxes; cylinders as their bounding boxes) as polygons
z-buffered per pixel. Then either the visual picture (sky gradient, sea with the sun's glint,
flat-shaded hulls with a boot-top and plating, fog; darkness, navigation lights and sun glare;
small targets area-sampled: their image box rendered again at 2-4x and averaged down)
or the thermal one (camera_thermal). A lens with distortion is rendered on an ideal canvas
and resampled: image and temperature bilinear, depth and mask nearest.

Ground truth with every render: ``depth`` is the z-depth along the optical axis (m, inf for
sky), ``mask`` the target index (-1 for sea and sky), ``kelvin`` the apparent temperature
(thermal modes; None for visual).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from simulators import camera_effects as fx
from simulators import camera_thermal as th
from simulators.camera_lens import Intrinsics, ideal_canvas, ned_rays, pixel_grid, project
from simulators.camera_lights import draw_lights, visible_lights
from simulators.raycast import Scene
from simulators.world import World, attitude_matrix

__all__ = ["MODES", "Intrinsics", "Render", "camera_pose", "project", "render_view"]

MODES = ("visual", "thermal8", "thermal16")
SEA = np.array([95.0, 70.0, 30.0], np.float32)  # BGR
SKY_TOP = np.array([200.0, 140.0, 80.0], np.float32)
SKY_HORIZON = np.array([235.0, 215.0, 200.0], np.float32)
FOG_GREY = np.array([190.0, 190.0, 190.0], np.float32)
CLASS_COLOUR = {"motor_boat": (230, 230, 235), "sailing_boat": (240, 240, 240),
                "ship": (40, 40, 160), "buoy": (20, 90, 240), "quay": (120, 130, 135)}
# box faces as corner indices (corners: bit 0 = +x, bit 1 = +y, bit 2 = +z of the box frame)
FACES = ((0, 2, 6, 4), (1, 3, 7, 5), (0, 1, 5, 4), (2, 3, 7, 6), (0, 1, 3, 2), (4, 5, 7, 6))
FACE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]],
                        dtype=np.float64)
CORNER_BITS = np.array([[(i >> b) & 1 for b in range(3)] for i in range(8)]) * 2.0 - 1.0


def target_boxes(scene: Scene) -> list[tuple[np.ndarray, np.ndarray, float, int]]:
    """Every target solid as a box: (centre NED, half extents, yaw, target index);
    cylinders as their bounding boxes."""
    boxes = [(r[:3], r[3:6], float(r[6]), int(r[9])) for r in scene.boxes]
    boxes += [(r[:3], np.array([r[4], r[4], r[3]]), 0.0, int(r[7])) for r in scene.cylinders]
    return boxes


def box_corners(centre: np.ndarray, half: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """The box's 8 corners (NED, CORNER_BITS order) and its rotation about down."""
    cy_, sy_ = math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy_, -sy_, 0.0], [sy_, cy_, 0.0], [0.0, 0.0, 1.0]])
    return centre + (CORNER_BITS * half) @ rz.T, rz


@dataclass(frozen=True, eq=False)
class Render:
    """One view: ``image`` (BGR uint8 visual, grey uint8 thermal8, uint16 counts of 0.01 K
    thermal16), z-depth (float32 m, inf = sky), target mask (int16, -1) and ``kelvin``
    (float32 apparent temperature; None for visual)."""

    image: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    kelvin: np.ndarray | None = None
    coverage: np.ndarray | None = None  # float32 share of each pixel on a target (visual)


def camera_pose(world: World, t_ns: int, mount_r: np.ndarray, mount_t: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """(camera centre in NED, rotation camera FRD -> NED) at ``t_ns``."""
    st = world.own_state(t_ns)
    att = attitude_matrix(st["heading"], st["pitch"], st["roll"])
    return st["ned"] + att @ mount_t, att @ mount_r


@dataclass(eq=False)
class _Geometry:
    rays: np.ndarray  # (3, N) float32 planar N, E, D, scaled to unit z-depth
    norm: np.ndarray  # (N,) metres of path per metre of z-depth
    depth: np.ndarray  # (N,) float32
    mask: np.ndarray  # (N,) int16
    face: np.ndarray  # (N,) int16 index into ``normals`` of the face hit, -1
    normals: np.ndarray  # (F, 3) float32 outward face normals (NED)
    # The sea is worked out over one contiguous block of pixels, from the first that sees
    # it to the last (below the horizon nearly all do): no gathers and scatters per pixel.
    sea0: int  # flat index of the block's first pixel
    sea_in: np.ndarray  # (n_block,) bool: the block's pixels that see the sea
    wave: np.ndarray  # (n_block,) wave height term, -1..1 (meaningless off the sea)
    refl: np.ndarray  # (3, n_block) unit reflected rays off the wavy surface
    faces: list[tuple[np.ndarray, np.ndarray, float, int]]  # _front_faces of the view


def _front_faces(scene: Scene, centre: np.ndarray, rot: np.ndarray, k: Intrinsics
                 ) -> list[tuple[np.ndarray, np.ndarray, float, int]]:
    """Every target face turned to the camera and wholly in front of it: (image polygon,
    outward normal NED, ``normal . (corner - centre)`` (negative), target index)."""
    out = []
    for c, half, yaw, label in target_boxes(scene):
        corners, rz = box_corners(c, half, yaw)
        uv, z = project(corners, centre, rot, k)  # k: an ideal pinhole here
        for face, nrm in zip(FACES, FACE_NORMALS @ rz.T, strict=True):
            facing = float(nrm @ (corners[face[0]] - centre))
            if facing >= 0 or np.any(z[list(face)] < 0.05):
                continue  # back face, or crossing the image plane (not clipped: dropped)
            out.append((uv[list(face)], nrm, facing, label))
    return out


def _sea_and_sky(world: World, t_ns: int, centre: np.ndarray, rays: np.ndarray,
                 norm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray,
                                            np.ndarray, np.ndarray]:
    """(depth, mask, face id, sea block start, sea in block, wave term, reflected rays) of
    rays that see only the sea (d = 0) and the sky."""
    n_px = rays.shape[1]
    depth = np.full(n_px, np.inf, np.float32)
    mask = np.full(n_px, -1, np.int16)
    face_id = np.full(n_px, -1, np.int16)
    cn, ce, cd = (float(c) for c in centre)
    down = rays[2] > 1e-6
    sea0 = int(np.argmax(down)) if cd < 0 and down.any() else n_px
    sea_in = down[sea0:]
    rn, re, rd = rays[0, sea0:], rays[1, sea0:], np.maximum(rays[2, sea0:], np.float32(1e-6))
    s = np.float32(-cd) / rd
    np.copyto(depth[sea0:], s, where=sea_in)
    ts = float(world.seconds(t_ns))
    n, e = cn + s * rn, ce + s * re
    wave = 0.6 * np.sin(0.5 * n + 0.2 * e - 1.3 * ts) + 0.4 * np.sin(0.9 * e - 0.3 * n + ts)
    inv = 1.0 / norm[sea0:]
    refl = np.stack([rn * inv + 0.08 * wave, re * inv, -rd * inv])
    refl /= np.sqrt(refl[0] ** 2 + refl[1] ** 2 + refl[2] ** 2)
    return depth, mask, face_id, sea0, sea_in, wave.astype(np.float32), refl


def _z_write(idx: np.ndarray, rays: np.ndarray, nrm: np.ndarray, facing: float, label: int,
             depth: np.ndarray, mask: np.ndarray, face_id: np.ndarray,
             normals: list[np.ndarray]) -> None:
    """One face into the z-buffer: of the rays ``idx`` inside its polygon, those it is
    nearest for take its depth, target ``label`` and face id (the index of its normal,
    appended to ``normals``)."""
    dot = rays[0, idx] * nrm[0] + rays[1, idx] * nrm[1] + rays[2, idx] * nrm[2]
    with np.errstate(divide="ignore"):
        sface = (facing / dot).astype(np.float32)
    # a face seen edge-on: its rasterised outline has rays that miss the plane ahead
    near = (sface > 0.05) & (sface < depth[idx])
    idx = idx[near]
    depth[idx] = sface[near]
    mask[idx] = label
    face_id[idx] = len(normals)
    normals.append(nrm)


_KERNEL3 = np.ones((3, 3), np.uint8)


def _geometry(world: World, t_ns: int, centre: np.ndarray, rot: np.ndarray,
              k: Intrinsics) -> _Geometry:
    """Every pixel of the (ideal) view ``k``."""
    h, w = k.height, k.width
    rays = ned_rays(k, rot)
    norm = pixel_grid(k)[2]
    depth, mask, face_id, sea0, sea_in, wave, refl = _sea_and_sky(world, t_ns, centre, rays,
                                                                  norm)
    normals: list[np.ndarray] = []
    faces = _front_faces(world.scene(t_ns), centre, rot, k)
    for poly, nrm, facing, label in faces:
        x0, y0 = np.floor(poly.min(axis=0)).astype(int)
        x1, y1 = np.ceil(poly.max(axis=0)).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1 + 1, w), min(y1 + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        sub = np.zeros((y1 - y0, x1 - x0), np.uint8)
        fill_face(sub, poly, x0, y0)
        ys, xs = np.nonzero(sub)
        _z_write((ys + y0) * w + (xs + x0), rays, nrm, facing, label, depth, mask, face_id,
                 normals)
    return _Geometry(rays, norm, depth, mask, face_id,
                     np.array(normals, np.float32).reshape(-1, 3), sea0, sea_in, wave, refl,
                     faces)


def _geometry_at(world: World, t_ns: int, centre: np.ndarray, rot: np.ndarray,
                 k: Intrinsics, u: np.ndarray, v: np.ndarray,
                 faces: list[tuple[np.ndarray, np.ndarray, float, int]]) -> _Geometry:
    """The same geometry for rays through arbitrary image points ``u``, ``v`` (pixel
    coordinates of the ideal view ``k``; pixel centres are whole numbers); ``faces`` the
    view's :func:`_front_faces`."""
    x = ((u - k.cx) / k.fx).astype(np.float32)
    y = ((v - k.cy) / k.fy).astype(np.float32)
    r = np.asarray(rot, np.float32)
    rays = np.stack([r[i, 0] + r[i, 1] * x + r[i, 2] * y for i in range(3)])
    norm = np.sqrt(1.0 + x * x + y * y)
    depth, mask, face_id, sea0, sea_in, wave, refl = _sea_and_sky(world, t_ns, centre, rays,
                                                                  norm)
    normals: list[np.ndarray] = []
    u_lo, u_hi, v_lo, v_hi = float(u.min()), float(u.max()), float(v.min()), float(v.max())
    for poly, nrm, facing, label in faces:
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        if lo[0] > u_hi or hi[0] < u_lo or lo[1] > v_hi or hi[1] < v_lo:
            continue
        cand = np.flatnonzero((u >= lo[0]) & (u <= hi[0]) & (v >= lo[1]) & (v <= hi[1]))
        if cand.size == 0:
            continue
        cand = cand[_centres_inside(poly, u[cand], v[cand])]
        _z_write(cand, rays, nrm, facing, label, depth, mask, face_id, normals)
    return _Geometry(rays, norm, depth, mask, face_id,
                     np.array(normals, np.float32).reshape(-1, 3), sea0, sea_in, wave, refl,
                     faces)


# Small targets are area-sampled: their box in the image is rendered again at SUPERSAMPLE x
# the resolution and averaged down (INTER_AREA), so a target a few pixels across covers the
# fraction of each pixel it really covers instead of all of it or none. Larger ones only at
# their edges matter, a smaller share of them: up to SMALL_PX across at 4x, MEDIUM_PX at 2x.
SMALL_PX, MEDIUM_PX = 48, 160


def _target_rois(faces: list[tuple[np.ndarray, np.ndarray, float, int]], k: Intrinsics
                 ) -> list[tuple[int, int, int, int, int]]:
    """(x0, y0, x1, y1, factor) of every target's image box that is worth area sampling,
    from the view's front faces (a box's outline is the outline of its faces turned to the
    camera)."""
    by_label: dict[int, list[np.ndarray]] = {}
    for poly, _, _, label in faces:
        by_label.setdefault(label, []).append(poly)
    out = []
    for uvs in by_label.values():
        uv = np.concatenate(uvs)
        x0, y0 = (int(v) for v in np.floor(uv.min(axis=0)) - 1)
        x1, y1 = (int(v) for v in np.ceil(uv.max(axis=0)) + 2)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, k.width), min(y1, k.height)
        size = max(x1 - x0, y1 - y0)
        if x0 >= x1 or y0 >= y1 or size > MEDIUM_PX:
            continue
        out.append((x0, y0, x1, y1, 4 if size <= SMALL_PX else 2))
    return out


def _edge_pixels(g: _Geometry, k: Intrinsics, centre_down: float, x0: int, y0: int, x1: int,
                 y1: int) -> np.ndarray:
    """Flat indices of the pixels in [x0, x1) x [y0, y1) that a target's edge may cross:
    those an outline of a face drawn passes through, or where the face seen changes from a
    neighbour's (solids meeting, a hull's boot-top), and their 8 neighbours. Every other pixel sees one face,
    or sea or sky, over its whole area."""
    w = k.width
    sub = np.zeros((y1 - y0, x1 - x0), np.uint8)
    for poly, *_ in g.faces:
        pts = np.round((poly - [x0, y0]) * 16).astype(np.int32)
        cv2.polylines(sub, [pts], True, 1, lineType=cv2.LINE_8, shift=4)
    face = g.face.reshape(k.height, w)[y0:y1, x0:x1].astype(np.int32) * 2
    # the boot-top's line across a hull shades like an edge
    with np.errstate(invalid="ignore"):  # the sky: inf depth along a level ray
        face += (g.depth.reshape(k.height, w)[y0:y1, x0:x1] * g.rays[2].reshape(k.height, w)[
            y0:y1, x0:x1] + np.float32(centre_down) > -0.3) & (face >= 0)
    sub[:, 1:] |= face[:, 1:] != face[:, :-1]
    sub[1:, :] |= face[1:, :] != face[:-1, :]
    sub = cv2.dilate(sub, _KERNEL3)
    ys, xs = np.nonzero(sub)
    return (ys + y0) * w + (xs + x0)


def _area_sampled(img: np.ndarray, g: _Geometry, world: World, t_ns: int, centre: np.ndarray,
                  rot: np.ndarray, k: Intrinsics, sun: np.ndarray, fog_m: float | None,
                  sun_up: bool, glare: float) -> np.ndarray:
    """``img`` (3, N) planes with every pixel on a small target's edge replaced by the mean
    of ``s`` x ``s`` samples over its area (the rest of the pixel sees one surface, and its
    centre stands for it); returns the (H, W) float32 share of each pixel that targets
    cover."""
    h, w = k.height, k.width
    cover = (g.mask >= 0).astype(np.float32)
    for x0, y0, x1, y1, s in _target_rois(g.faces, k):
        idx = _edge_pixels(g, k, float(centre[2]), x0, y0, x1, y1)
        if idx.size == 0:
            continue
        off = (np.arange(s) + 0.5) / s - 0.5  # sample centres within a pixel
        u = (idx % w)[:, None, None] + off[None, None, :]
        v = (idx // w)[:, None, None] + off[None, :, None]
        gs = _geometry_at(world, t_ns, centre, rot, k,
                          np.broadcast_to(u, (idx.size, s, s)).ravel(),
                          np.broadcast_to(v, (idx.size, s, s)).ravel(), g.faces)
        fine = _visual(gs, world, centre, sun, fog_m, sun_up, glare)
        img[:, idx] = fine.reshape(3, idx.size, s * s).mean(axis=2)
        cover[idx] = (gs.mask >= 0).reshape(idx.size, s * s).mean(axis=1)
    return cover.reshape(h, w)


def fill_face(sub: np.ndarray, poly: np.ndarray, x0: int, y0: int) -> None:
    """Set to 1 the pixels of ``sub`` (a window whose top-left pixel is ``x0``, ``y0``) whose
    centres lie inside the convex image polygon ``poly``: what the renderer draws of a face.

    The rasteriser also takes pixels the edges merely touch, all within a pixel's
    half-diagonal of the outline: a pixel whose 8 neighbours it took is inside, so only the
    ring left by an erosion needs the exact test of its centre."""
    face = np.zeros_like(sub)
    pts = np.round((poly - [x0, y0]) * 16).astype(np.int32)
    cv2.fillConvexPoly(face, pts, 1, lineType=cv2.LINE_8, shift=4)
    ring = face - cv2.erode(face, _KERNEL3, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    ry, rx = np.nonzero(ring)
    out = ~_centres_inside(poly, rx + x0, ry + y0)
    face[ry[out], rx[out]] = 0
    sub |= face


def _centres_inside(poly: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Which pixel centres lie inside the convex polygon: the rasteriser's outline also takes
    pixels the edges merely touch, which would grow every face by up to a pixel."""
    nxt = np.concatenate([poly[1:], poly[:1]])
    area2 = float(np.sum(poly[:, 0] * nxt[:, 1] - nxt[:, 0] * poly[:, 1]))
    sign = 1.0 if area2 >= 0 else -1.0
    ok = np.ones(xs.shape, bool)
    for (ax, ay), (bx, by) in zip(poly.tolist(), nxt.tolist(), strict=True):
        ok &= sign * ((bx - ax) * (ys - ay) - (by - ay) * (xs - ax)) >= -1e-9
    return ok


def _sun_cos(vec: np.ndarray, sun: np.ndarray) -> np.ndarray:
    """Cosines between planar (3, M) unit vectors and the sun."""
    return vec[0] * np.float32(sun[0]) + vec[1] * np.float32(sun[1]) + vec[2] * np.float32(sun[2])


def _visual(g: _Geometry, world: World, centre: np.ndarray, sun: np.ndarray,
            fog_m: float | None, sun_up: bool, glare: float) -> np.ndarray:
    """(3, N) float32 daylight B, G, R planes of radiance on the 0..255 scale (may exceed
    255). Planes, not (N, 3) pixels: numpy runs a channel's whole plane in one contiguous
    loop, where an inner axis of three costs several times as much."""
    n = g.depth.size
    img = np.empty((3, n), np.float32)
    # the sky, up to the last pixel that does not see the sea (all after it do)
    off_sea = ~g.sea_in
    sky_end = g.sea0 + (off_sea.size - int(np.argmax(off_sea[::-1])) if off_sea.any() else 0)
    s = np.sqrt(np.clip(-g.rays[2, :sky_end] / g.norm[:sky_end], 0.0, 1.0))
    for c in range(3):
        np.multiply(s, SKY_TOP[c] - SKY_HORIZON[c], out=img[c, :sky_end])
        img[c, :sky_end] += SKY_HORIZON[c]
    if g.sea_in.size:
        shade = 1.0 + 0.25 * g.wave
        hit, glint = np.zeros(0, np.int64), np.zeros(0, np.float32)
        if sun_up:  # glint: the reflected ray close to the sun; a wider, brighter path in glare
            cos = _sun_cos(g.refl, sun)
            hit = np.flatnonzero((cos > 0.9) & g.sea_in)
            power = 200.0 / (1.0 + glare)
            glint = cos[hit] ** power * np.float32(255.0 * (1.0 + 1.5 * glare))
        for c in range(3):
            sea = SEA[c] * shade
            sea[hit] += glint
            np.copyto(img[c, g.sea0:], sea, where=g.sea_in)
    tgt = np.flatnonzero(g.mask >= 0)
    if len(tgt):
        label = g.mask[tgt]
        colour = np.array([CLASS_COLOUR[t.cls] for t in world.targets], np.float32)[label]
        face_lit = np.clip(g.normals @ sun.astype(np.float32), 0.0, 1.0) if sun_up else (
            np.zeros(len(g.normals), np.float32))
        shade = (0.45 + 0.55 * face_lit)[g.face[tgt]]
        hit_d = np.float32(centre[2]) + g.depth[tgt] * g.rays[2, tgt]
        band = np.where(hit_d > -0.3, np.float32(0.55), np.float32(1.0))  # boot-top
        grain = 1.0 + 0.06 * np.sin(3.0 * hit_d)  # plating
        f = shade * band * grain
        for c in range(3):
            img[c, tgt] = colour[:, c] * f
    if fog_m is not None:
        trans = np.exp(g.depth * g.norm * np.float32(-3.912 / fog_m))
        for c in range(3):
            img[c] = img[c] * trans + FOG_GREY[c] * (1.0 - trans)
    return img


def _local_points(world: World, t_ns: int, centre: np.ndarray, g: _Geometry,
                  tgt: np.ndarray) -> np.ndarray:
    """Target-frame (forward, starboard, down) coordinates of the target pixels' hit points."""
    label = g.mask[tgt]
    d = g.depth[tgt].astype(np.float64)
    pos = world.target_ned(t_ns)[label]
    crs = world.target_course(t_ns)[label]
    dn = centre[0] + d * g.rays[0, tgt] - pos[:, 0]
    de = centre[1] + d * g.rays[1, tgt] - pos[:, 1]
    c, s = np.cos(crs), np.sin(crs)
    return np.stack([c * dn + s * de, -s * dn + c * de, centre[2] + d * g.rays[2, tgt]], axis=-1)


def _thermal(g: _Geometry, world: World, t_ns: int, centre: np.ndarray, sun: np.ndarray,
             fog_m: float | None, p: th.ThermalParams) -> np.ndarray:
    kelvin = th.sky_kelvin(-g.rays[2] / g.norm, p)
    if g.sea_in.size:
        np.copyto(kelvin[g.sea0:], th.water_kelvin(g.wave, -g.refl[2], p), where=g.sea_in)
    tgt = np.flatnonzero(g.mask >= 0)
    if len(tgt):
        classes = [t.cls for t in world.targets]
        hot = [th.hot_spot(t.cls, *t.dims()) for t in world.targets]
        lit = (g.normals @ sun.astype(np.float32))[g.face[tgt]]
        kelvin[tgt] = th.target_kelvin(g.mask[tgt], _local_points(world, t_ns, centre, g, tgt),
                                       lit, classes, hot, p, sun_up=bool(sun[2] < 0))
    if fog_m is not None:
        kelvin = th.fog(kelvin, g.depth * g.norm, fog_m, p)
    return kelvin


def _sun_hidden(g: _Geometry, sun: np.ndarray, centre: np.ndarray, rot: np.ndarray,
                k: Intrinsics) -> bool:
    """The sun's centre is in the picture but behind a target (no bloom then)."""
    uv, z = project(centre + 1e6 * sun[None, :], centre, rot, k)
    u, v = uv[0]
    if not (z[0] > 0 and 0 <= u < k.width - 0.5 and 0 <= v < k.height - 0.5):
        return False
    return bool(g.mask[int(round(v)) * k.width + int(round(u))] >= 0)


def render_view(world: World, t_ns: int, centre: np.ndarray, rot: np.ndarray,
                k: Intrinsics, fog_m: float | None = None, sun_az_deg: float = 150.0,
                sun_el_deg: float = 25.0, *, mode: str = "visual", light: str | float = "day",
                glare: bool = False, deck_lights: bool = False,
                thermal: th.ThermalParams | None = None,
                seed: int | Sequence[int] | None = None) -> Render:
    """The world seen from a camera at ``centre`` (NED) with orientation ``rot`` (camera FRD
    -> NED) through the lens ``k`` (distortion included).

    ``mode``: visual, thermal8 or thermal16. ``light``: day, dusk, night or an illuminance
    factor in (0, 1] (visual only: at night there is no sun, only the targets' lights;
    ``deck_lights`` adds floods and quay lamps). ``glare``: the sun's disc, bloom and veiling
    glare when it is in or near the view (visual only). ``seed``: of the sensor noise
    (default: scenario seed and ``t_ns``)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    centre = np.asarray(centre, np.float64)
    rot = np.asarray(rot, np.float64)
    canvas = ideal_canvas(k) if k.distorted else None
    kc = canvas.ideal if canvas is not None else k
    g = _geometry(world, t_ns, centre, rot, kc)
    sun = fx.sun_vector(sun_az_deg, sun_el_deg)
    rng = np.random.default_rng(seed if seed is not None
                                else (world.scenario.seed, max(int(t_ns), 0)))
    shape2 = (kc.height, kc.width)
    kelvin: np.ndarray | None = None
    coverage: np.ndarray | None = None
    if mode == "visual":
        factor = fx.light_factor(light)
        sun_up = sun_el_deg > -math.degrees(fx.SUN_RADIUS) and factor >= 0.1
        strength = (fx.glare_strength(fx.sun_off_view_deg(sun, rot, kc))
                    if glare and sun_up and not _sun_hidden(g, sun, centre, rot, kc) else 0.0)
        img = _visual(g, world, centre, sun, fog_m, sun_up, strength)
        coverage = _area_sampled(img, g, world, t_ns, centre, rot, kc, sun, fog_m, sun_up,
                                 strength)
        if factor < 1.0:
            img *= np.float32(fx.exposure(factor))
        if strength > 0.0:
            sky = (g.mask < 0) & np.isinf(g.depth)
            fx.apply_glare(img, kc, rot, sun, sky, strength)
        img = cv2.merge([p.reshape(shape2) for p in img])  # planes -> H x W x BGR
        if factor < 0.5:
            lights = visible_lights(world, t_ns, centre, rot, kc, g.depth.reshape(shape2),
                                    deck_lights)
            draw_lights(img, lights, 1.0 if factor < 0.05 else 0.6)
        field: np.ndarray = img
    else:
        kelvin = _thermal(g, world, t_ns, centre, sun, fog_m,
                          thermal or th.ThermalParams()).reshape(shape2)
        field = kelvin
    depth, mask = g.depth.reshape(shape2), g.mask.reshape(shape2)
    if canvas is not None:
        field = cv2.remap(field, canvas.map_x, canvas.map_y, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        near, ok = canvas.nearest, canvas.nearest >= 0
        depth = np.where(ok, g.depth[near], np.float32(np.inf)).reshape(k.height, k.width)
        mask = np.where(ok, g.mask[near], np.int16(-1)).reshape(k.height, k.width)
        if kelvin is not None:
            kelvin = field = np.where(ok.reshape(depth.shape), field, np.float32(0.0))
        if coverage is not None:
            coverage = cv2.remap(coverage, canvas.map_x, canvas.map_y, cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if mode == "visual":
        fx.add_noise(field, fx.noise_sigma(fx.light_factor(light)), rng)
        image = np.clip(field, 0, 255, out=field).astype(np.uint8)
    else:
        assert kelvin is not None
        p = thermal or th.ThermalParams()
        measured = kelvin
        if p.netd_k > 0:
            measured = kelvin + rng.standard_normal(kelvin.shape, dtype=np.float32) * np.float32(
                p.netd_k)
        image = th.raw16(measured) if mode == "thermal16" else th.agc8(measured, p)
    return Render(image, depth.astype(np.float32, copy=False), mask, kelvin, coverage)
