"""Vectorised ray casting against yawed boxes, vertical cylinders and a wavy sea surface.

Everything is in one frame (the world's NED tangent plane, metres). Rays are vectorised;
primitives are looped over, grouped by target, and each target first culls the rays against
its bounding sphere so only the few rays that can hit it see the exact tests. Targets move:
a ray cast ``dt`` seconds after the scene's reference time meets each target displaced by
``velocity * dt``, which is the same as moving the ray's origin by ``-velocity * dt``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

NO_HIT = -1
WATER = -2
SPRAY = -3
_EPS = 1e-6


@dataclass(frozen=True)
class Scene:
    """Primitives at ``t_ref_ns``.

    ``boxes`` rows: n, e, d (centre), half length, half width, half height, yaw (rad, about
    down), v_n, v_e, label. ``cylinders`` rows: n, e, d (centre), half height, radius, v_n,
    v_e, label. Labels are target indices (>= 0). The sea surface sits at d = ``-eta`` with
    ``eta = amp * sin(k . (n, e) - omega * dt + phase)`` (up positive), or nowhere when
    ``water`` is False.
    """

    boxes: np.ndarray
    cylinders: np.ndarray
    t_ref_ns: int = 0
    water: bool = True
    wave_amp: float = 0.0
    wave_k: tuple[float, float] = (0.0, 0.0)
    wave_omega: float = 0.0
    wave_phase: float = 0.0

    @classmethod
    def build(cls, boxes: npt.ArrayLike = (), cylinders: npt.ArrayLike = (),
              **kw: object) -> Scene:
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 10)
        c = np.asarray(cylinders, dtype=np.float64).reshape(-1, 8)
        return cls(b, c, **kw)  # type: ignore[arg-type]

    def groups(self) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """Per label: (label, bounding-sphere centre, radius, velocity, box/cyl row indices)."""
        out = []
        labels = np.union1d(self.boxes[:, 9], self.cylinders[:, 7]).astype(int)
        for lab in labels:
            bi = np.flatnonzero(self.boxes[:, 9] == lab)
            ci = np.flatnonzero(self.cylinders[:, 7] == lab)
            lo, hi, vel = [], [], np.zeros(3)
            for row in self.boxes[bi]:
                c, s = abs(np.cos(row[6])), abs(np.sin(row[6]))
                ext = np.array([c * row[3] + s * row[4], s * row[3] + c * row[4], row[5]])
                lo.append(row[:3] - ext)
                hi.append(row[:3] + ext)
                vel = np.array([row[7], row[8], 0.0])
            for row in self.cylinders[ci]:
                ext = np.array([row[4], row[4], row[3]])
                lo.append(row[:3] - ext)
                hi.append(row[:3] + ext)
                vel = np.array([row[5], row[6], 0.0])
            mn, mx = np.min(lo, axis=0), np.max(hi, axis=0)
            centre = (mn + mx) / 2
            out.append((int(lab), centre, np.array(np.linalg.norm(mx - mn) / 2), vel,
                        np.concatenate([bi, ci + len(self.boxes)])))
        return out


@dataclass(frozen=True)
class Hits:
    """Per ray: range (inf = none), label (target index, WATER or NO_HIT), primitive index
    (boxes first, then cylinders; -1 for none/water) and |cos| of the incidence angle."""

    range: np.ndarray
    label: np.ndarray
    prim: np.ndarray
    cos_inc: np.ndarray


def ray_box(o: np.ndarray, d: np.ndarray, centre: npt.ArrayLike, half: npt.ArrayLike,
            yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Slab test against a box yawed about the down axis; (t or inf, |cos incidence|)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rel = o - np.asarray(centre, dtype=np.float64)
    loc_o = (c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2])
    loc_d = (c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2])
    lows, highs = [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for oa, da, h in zip(loc_o, loc_d, np.asarray(half, dtype=np.float64), strict=True):
            inv = 1.0 / da
            t1, t2 = (-h - oa) * inv, (h - oa) * inv
            lows.append(np.fmin(t1, t2))
            highs.append(np.fmax(t1, t2))
    low = np.stack(lows)
    tnear = low.max(axis=0)
    tfar = np.minimum(np.minimum(highs[0], highs[1]), highs[2])
    hit = (tnear <= tfar) & (tnear > _EPS)
    axis = low.argmax(axis=0)
    cos_inc = np.abs(np.choose(axis, loc_d))
    return np.where(hit, tnear, np.inf), cos_inc


def ray_vcylinder(o: np.ndarray, d: np.ndarray, centre: npt.ArrayLike, half_height: float,
                  radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A vertical (down-axis) cylinder with flat caps; (t or inf, |cos incidence|)."""
    rel = o - np.asarray(centre, dtype=np.float64)
    ox, oy, oz = rel[:, 0], rel[:, 1], rel[:, 2]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    disc = b * b - a * (ox * ox + oy * oy - radius * radius)
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        side = (disc >= 0) & (a > 1e-12) & (ts > _EPS) & (np.abs(oz + ts * dz) <= half_height)
        t = np.where(side, ts, np.inf)
        cos_inc = np.where(side, np.abs((ox + ts * dx) * dx + (oy + ts * dy) * dy) / radius, 0.0)
        for zc in (-half_height, half_height):
            tc = (zc - oz) / dz
            px, py = ox + tc * dx, oy + tc * dy
            cap = (tc > _EPS) & (px * px + py * py <= radius * radius) & (tc < t)
            t = np.where(cap, tc, t)
            cos_inc = np.where(cap, np.abs(dz), cos_inc)
    return t, cos_inc


def ray_water(o: np.ndarray, d: np.ndarray, scene: Scene,
              dt: np.ndarray | float = 0.0) -> np.ndarray:
    """Range to the sea surface (inf for rays that do not go down to it).

    The exact crossing of a wavy surface needs iteration that diverges for grazing rays; one
    correction from the mean-level crossing is enough for sparse, noisy water returns.
    """
    oz, dz = o[:, 2], d[:, 2]
    down = dz > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.where(down, -oz / dz, np.inf)
        if scene.wave_amp > 0:
            kn, ke = scene.wave_k
            t0f = np.where(down, t0, 0.0)
            n, e = o[:, 0] + t0f * d[:, 0], o[:, 1] + t0f * d[:, 1]
            eta = scene.wave_amp * np.sin(kn * n + ke * e - scene.wave_omega * dt
                                          + scene.wave_phase)
            t1 = (-eta - oz) / dz
            t0 = np.where(down & (t1 > _EPS), t1, t0)
    return np.where(t0 > _EPS, t0, np.inf)


class _Culler:
    """Which rays can meet a bounding sphere: a cheap test of each ray's horizontal bearing
    against the sphere's (widened by how far the origins and the target move), then the exact
    sphere test on the few rays left."""

    def __init__(self, o: np.ndarray, d: np.ndarray, dts: np.ndarray) -> None:
        self.o, self.d, self.dts = o, d, dts
        self.bearing = np.arctan2(d[:, 1], d[:, 0])
        self.o_ref = o[0, :2]
        self.spread = float(np.sqrt(np.max(np.sum((o[:, :2] - self.o_ref) ** 2, axis=1))))
        self.dt_max = float(np.max(np.abs(dts))) if len(dts) else 0.0

    def __call__(self, centre: np.ndarray, radius: float, vel: np.ndarray | None) -> np.ndarray:
        speed = float(np.hypot(vel[0], vel[1])) if vel is not None else 0.0
        wide = radius + self.spread + speed * self.dt_max
        ch = centre[:2] - self.o_ref
        dist = float(np.hypot(ch[0], ch[1]))
        if dist > wide * 1.001:
            half = np.arcsin(wide / dist)
            off = np.abs(np.mod(self.bearing - np.arctan2(ch[1], ch[0]) + np.pi, 2 * np.pi)
                         - np.pi)
            idx = np.flatnonzero(off <= half)
        else:
            idx = np.arange(len(self.d))
        q = centre - self.o[idx]
        if vel is not None:
            q += self.dts[idx, None] * vel
        tq = np.einsum("ij,ij->i", q, self.d[idx])
        miss2 = np.einsum("ij,ij->i", q, q) - tq * tq
        return idx[(miss2 <= radius * radius) & (tq > -radius)]


def cast(origins: npt.ArrayLike, dirs: npt.ArrayLike, scene: Scene,
         dt: npt.ArrayLike | None = None, max_range: float = np.inf) -> Hits:
    """Nearest hit of every ray. ``dirs`` (N,3) unit vectors; ``origins`` (N,3) or (3,);
    ``dt`` (N,) seconds after ``scene.t_ref_ns`` at which each ray is cast."""
    d = np.ascontiguousarray(dirs, dtype=np.float64)
    n = d.shape[0]
    o = np.ascontiguousarray(np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape))
    dts = np.zeros(n) if dt is None else np.broadcast_to(np.asarray(dt, np.float64), (n,))
    best = np.full(n, float(max_range))
    label = np.full(n, NO_HIT, dtype=np.int32)
    prim = np.full(n, -1, dtype=np.int32)
    cos_inc = np.zeros(n)
    if scene.water:
        tw = ray_water(o, d, scene, dts)
        w = tw < best
        best[w], label[w], cos_inc[w] = tw[w], WATER, d[w, 2]
    nb = len(scene.boxes)
    groups = scene.groups()
    cull = _Culler(o, d, dts) if groups else None
    for lab, centre, radius, vel, rows in groups:
        v = vel if np.any(vel) and dt is not None else None
        idx = cull(centre, float(radius), v)  # type: ignore[misc]
        if idx.size == 0:
            continue
        os_, ds = o[idx], d[idx]
        if v is not None:
            os_ = os_ - dts[idx, None] * v
        b_sub, c_sub = best[idx], cos_inc[idx]
        p_sub, hit_any = prim[idx], np.zeros(idx.size, dtype=bool)
        for r in rows:
            if r < nb:
                row = scene.boxes[r]
                t, ci = ray_box(os_, ds, row[:3], row[3:6], row[6])
            else:
                row = scene.cylinders[r - nb]
                t, ci = ray_vcylinder(os_, ds, row[:3], row[3], row[4])
            closer = t < b_sub
            b_sub[closer], c_sub[closer], p_sub[closer] = t[closer], ci[closer], r
            hit_any |= closer
        best[idx], cos_inc[idx], prim[idx] = b_sub, c_sub, p_sub
        label[idx[hit_any]] = lab
    best[label == NO_HIT] = np.inf
    return Hits(best, label, prim, cos_inc)
