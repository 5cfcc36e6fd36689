"""Vectorised ray casting against yawed boxes, vertical cylinders and a wavy sea surface.

Everything is in one frame (the world's NED tangent plane, metres). Rays are vectorised;
primitives are looped over, grouped by target, and each target first culls the rays against
its bounding sphere so only the few rays that can hit it see the exact tests. Targets move:
a ray cast ``dt`` seconds after the scene's reference time meets each target displaced by
``velocity * dt``, which is the same as moving the ray's origin by ``-velocity * dt``.
Velocities are 3-D: a target heaving on the waves moves down/up at its heave rate within a
frame (linear in ``dt``; a 0.1 s frame of a sea state 4 buoy bends off that line by ~4 mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from simulators.sea import wave_sum

NO_HIT = -1
WATER = -2
SPRAY = -3
_EPS = 1e-6
# Rays at least this steep below the horizon iterate to the wavy surface; flatter ones keep
# the first correction (see ray_water).
STEEP_DEG = 4.0
MAX_STEPS = 8
TOLERANCE_M = 2e-3  # a ray stops iterating once it is this close to the surface


def _with_vd(rows: npt.ArrayLike, n_cols: int) -> np.ndarray:
    a = np.asarray(rows, dtype=np.float64)
    if a.size and a.shape[-1] == n_cols:
        a = np.column_stack([a.reshape(-1, n_cols), np.zeros(a.size // n_cols)])
    return a.reshape(-1, n_cols + 1)


@dataclass(frozen=True)
class Scene:
    """Primitives at ``t_ref_ns``.

    ``boxes`` rows: n, e, d (centre), half length, half width, half height, yaw (rad, about
    down), v_n, v_e, label, v_d. ``cylinders`` rows: n, e, d (centre), half height, radius,
    v_n, v_e, label, v_d. Labels are target indices (>= 0). The sea surface sits at
    d = ``-eta`` with ``eta = sum_i amp_i sin(k_i . (n, e) - omega_i * dt + phase_i)`` (up
    positive; one component is a regular wave, many an irregular sea), or nowhere when
    ``water`` is False.
    """

    boxes: np.ndarray
    cylinders: np.ndarray
    t_ref_ns: int = 0
    water: bool = True
    wave_amp: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wave_k: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    wave_omega: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wave_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def build(cls, boxes: npt.ArrayLike = (), cylinders: npt.ArrayLike = (),
              t_ref_ns: int = 0, water: bool = True, wave_amp: npt.ArrayLike = (),
              wave_k: npt.ArrayLike = (), wave_omega: npt.ArrayLike = (),
              wave_phase: npt.ArrayLike = ()) -> Scene:
        """Rows without the trailing v_d column (10 for boxes, 8 for cylinders) get v_d = 0;
        the wave arguments are scalars (one component) or arrays (``wave_k`` (M, 2))."""
        b = _with_vd(boxes, 10)
        c = _with_vd(cylinders, 8)
        amp = np.atleast_1d(np.asarray(wave_amp, dtype=np.float64))
        m = amp.size
        k = np.asarray(wave_k, dtype=np.float64).reshape(-1, 2)
        if k.shape[0] != m:
            raise ValueError(f"wave_k needs one (k_n, k_e) per component ({m}), got {k.shape}")
        om, ph = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (wave_omega, wave_phase))
        if om.size != m or ph.size != m:
            raise ValueError(f"wave_omega and wave_phase need one value per component ({m})")
        return cls(b, c, int(t_ref_ns), bool(water), amp, k, om, ph)

    def eta(self, n: npt.ArrayLike, e: npt.ArrayLike, dt: npt.ArrayLike = 0.0) -> np.ndarray:
        """Surface elevation (up, m) at north/east, ``dt`` seconds after ``t_ref_ns``."""
        if self.wave_amp.size == 0:
            return np.zeros(np.broadcast_shapes(np.shape(n), np.shape(e), np.shape(dt)))
        return wave_sum(self.wave_amp, self.wave_k[:, 0], self.wave_k[:, 1], self.wave_omega,
                        self.wave_phase, n, e, dt)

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
                vel = np.array([row[7], row[8], row[10]])
            for row in self.cylinders[ci]:
                ext = np.array([row[4], row[4], row[3]])
                lo.append(row[:3] - ext)
                hi.append(row[:3] + ext)
                vel = np.array([row[5], row[6], row[8]])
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


class _RayWaves:
    """The sea along many rays, in float32 (float32 sines are an order of magnitude faster
    than float64 ones, which is what keeps a 48-component sea in a LiDAR's frame time).

    Heights are asked at ``t0 + u`` along each ray, ``t0`` its mean-level crossing: the
    phases there are taken about a reference point near the rays in float64 and then kept
    in float32 (at most a few hundred radians: ~1e-5 rad, micrometres of height).
    """

    def __init__(self, scene: Scene, p0: np.ndarray, d: np.ndarray, dt: np.ndarray) -> None:
        k, om = scene.wave_k, scene.wave_omega
        ref = p0[:, :2].mean(axis=0)
        phase_ref = np.mod(k @ ref + scene.wave_phase, 2 * math.pi)
        coef = np.column_stack([k, -om, phase_ref]).astype(np.float32)
        x = np.empty((4, p0.shape[0]), np.float32)
        x[0], x[1], x[2], x[3] = p0[:, 0] - ref[0], p0[:, 1] - ref[1], dt, 1.0
        # einsum, not BLAS: a threaded BLAS on a busy 2-core box costs more than it saves
        base = np.einsum("mi,ir->mr", coef, x)  # (M, R) phases at the mean-level crossings
        slope = np.einsum("mi,ri->mr", coef[:, :2], d[:, :2].astype(np.float32))  # per metre
        self.both = np.concatenate([base, slope])  # one array: one copy when rays leave
        self.m = om.size
        self.amp = scene.wave_amp.astype(np.float32)

    def eta(self, u: np.ndarray | None = None) -> np.ndarray:
        """Elevation at ``t0 + u`` along the rays kept (at ``t0`` when ``u`` is None)."""
        base, slope = self.both[:self.m], self.both[self.m:]
        if u is None:
            arg = np.sin(base)
        else:
            arg = slope * u.astype(np.float32)[None, :]
            arg += base
            np.sin(arg, out=arg)
        return np.einsum("m,mr->r", self.amp, arg).astype(np.float64)

    def keep(self, j: np.ndarray) -> None:
        """From now on only rays ``j`` (of those kept so far)."""
        self.both = self.both[:, j]


def ray_water(o: np.ndarray, d: np.ndarray, scene: Scene,
              dt: np.ndarray | float = 0.0, exact: np.ndarray | None = None) -> np.ndarray:
    """Range to the sea surface (inf for rays that do not go down to it).

    Every downward ray starts at its mean-level crossing ``t0`` and takes one fixed-point
    correction ``u1 = -eta(p(t0)) / d_d`` (today's one correction). Rays steeper than
    ``STEEP_DEG`` below the horizon then iterate on the height residual
    ``f(u) = u d_d + eta(p(t0 + u))``, which is negative before the surface and positive
    after it and changes sign inside ``|u| <= sum |a_i| / d_d``: secant steps, kept inside
    the bracket the evaluations narrow (a step that would leave it bisects instead), up to
    ``MAX_STEPS``, until ``|f| < TOLERANCE_M``. Where the sea is steeper than the ray the
    crossing is not unique and this finds one, not necessarily the first. Flatter rays keep
    the first correction: near grazing a ray passes crests and troughs, and the returns are
    sparse and weak. Measured on seeded sea states 2, 4 and 5 from 2.5 m (200000 rays each):
    every ray steeper than 10 deg ends within 1 cm of the surface (99 % within 2 mm), rays
    of 4-10 deg 99 % within 2 mm (the worst 38 cm, in 8 steps), and rays under 4 deg are off
    by up to the wave height (1-3 m at sea state 4) at ranges of 35 m and more.

    ``exact`` (bool per ray) limits the work to the rays that matter: those that will return
    an echo if they meet the water (the simulators draw that before casting). Most rays that
    meet the sea are lost, and for them the mean-level crossing is as good an occluder as
    the exact one. None solves every downward ray.
    """
    oz, dz = o[:, 2], d[:, 2]
    down = dz > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.where(down, -oz / dz, np.inf)
    if scene.wave_amp.size == 0 or not np.any(scene.wave_amp):
        return np.where(t0 > _EPS, t0, np.inf)
    front = down & (t0 > _EPS)
    out = np.where(front, t0, np.inf)  # the mean-level crossing: occlusion for lost rays
    idx = np.flatnonzero(front if exact is None else front & np.asarray(exact, bool))
    if idx.size == 0:
        return out
    dts = np.broadcast_to(np.asarray(dt, dtype=np.float64), oz.shape)[idx]
    dzi = dz[idx]
    waves = _RayWaves(scene, o[idx] + t0[idx, None] * d[idx], d[idx], dts)
    r0 = waves.eta()
    u = -r0 / dzi
    act = np.flatnonzero(dzi >= math.sin(math.radians(STEEP_DEG)))
    waves.keep(act)
    lim = float(np.sum(np.abs(scene.wave_amp))) / dzi[act]
    lo, hi = np.where(r0[act] < 0, 0.0, -lim), np.where(r0[act] < 0, lim, 0.0)
    u_prev, r_prev, u_cur = np.zeros(act.size), r0[act], np.clip(u[act], lo, hi)
    for _ in range(MAX_STEPS):
        if act.size == 0:
            break
        r_cur = u_cur * dzi[act] + waves.eta(u_cur)
        u[act] = u_cur
        neg = r_cur < 0  # the residual grows along the ray: the crossing lies further on
        lo, hi = np.where(neg, u_cur, lo), np.where(neg, hi, u_cur)
        live = np.flatnonzero(np.abs(r_cur) > TOLERANCE_M)
        act, lo, hi = act[live], lo[live], hi[live]
        u_prev, r_prev, u_cur, r_cur = u_prev[live], r_prev[live], u_cur[live], r_cur[live]
        waves.keep(live)
        den = r_cur - r_prev
        ok = np.abs(den) > 1e-12
        sec = u_cur - np.where(ok, r_cur * (u_cur - u_prev) / np.where(ok, den, 1.0), 0.0)
        inside = ok & (sec > lo) & (sec < hi)
        u_prev, r_prev = u_cur, r_cur
        u_cur = np.where(inside, sec, 0.5 * (lo + hi))
    t = t0[idx] + u
    out[idx] = np.where(t > _EPS, t, t0[idx])
    return out


class _Culler:
    """Which rays can meet a bounding sphere: a cheap test of each ray's horizontal bearing
    against the sphere's (widened by how far the origins and the target move), then the exact
    sphere test on the few rays left. The bearing test compares the cosine of the angle off
    the sphere's bearing with dot products (no arctan2 per ray and target).

    ``within`` (rad) keeps every ray that some direction within that angle of it could meet
    the sphere with (a beam's cone): such a direction passes within ``t sin(within)`` of the
    ray at distance ``t``, and its bearing differs by at most ``within / h`` (``h`` the
    ray's horizontal part)."""

    def __init__(self, o: np.ndarray, d: np.ndarray, dts: np.ndarray, within: float = 0.0
                 ) -> None:
        self.o, self.d, self.dts = o, d, dts
        self.dn, self.de = d[:, 0].astype(np.float32), d[:, 1].astype(np.float32)
        self.h = np.hypot(self.dn, self.de)
        self.sin_within = math.sin(within) * 1.01
        h_min = float(self.h.min()) if len(d) else 1.0
        self.bearing_within = within * 1.01 / max(h_min, 1e-3) if within > 0 else 0.0
        self.o_ref = o[0, :2] if len(o) else np.zeros(2)
        # a bound on how far the origins are from the first (a box around them)
        self.spread = (float(np.hypot(np.ptp(o[:, 0]), np.ptp(o[:, 1]))) if len(o) else 0.0)
        self.dt_max = float(np.max(np.abs(dts))) if len(dts) else 0.0

    def __call__(self, centre: np.ndarray, radius: float, vel: np.ndarray | None) -> np.ndarray:
        speed = float(np.linalg.norm(vel)) if vel is not None else 0.0
        wide = radius + self.spread + speed * self.dt_max
        ch = centre[:2] - self.o_ref
        dist = float(np.hypot(ch[0], ch[1]))
        half = (math.asin(wide / dist) if dist > wide * 1.001 else math.pi) + self.bearing_within
        if half < math.pi / 2:
            # cos(angle off the sphere's bearing) >= cos(half), in float32 with a margin
            dot = self.dn * np.float32(ch[0] / dist)
            dot += self.de * np.float32(ch[1] / dist)
            idx = np.flatnonzero(dot >= self.h * np.float32(math.cos(half) - 1e-5))
        else:
            idx = np.arange(len(self.d))
        q = centre - self.o[idx]
        if vel is not None:
            q += self.dts[idx, None] * vel
        tq = np.einsum("ij,ij->i", q, self.d[idx])
        qq = np.einsum("ij,ij->i", q, q)
        miss2 = qq - tq * tq
        if not self.sin_within:
            return idx[(miss2 <= radius * radius) & (tq > -radius)]
        slack = (np.sqrt(qq) + radius) * self.sin_within
        r = radius + slack
        return idx[(miss2 <= r * r) & (tq > -radius - slack)]


def may_meet_targets(origins: npt.ArrayLike, dirs: npt.ArrayLike, scene: Scene,
                     dt: npt.ArrayLike | None = None, within_rad: float = 0.0) -> np.ndarray:
    """Indices of the rays that some ray within ``within_rad`` of them could meet a target
    with (its bounding sphere): the only rays a beam's footprint can change, so the only
    ones worth turning within their cone (lidar_physics.jitter_directions)."""
    d = np.asarray(dirs, dtype=np.float64)
    n = d.shape[0]
    groups = scene.groups()
    if not groups or n == 0:
        return np.zeros(0, np.int64)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
    dts = np.zeros(n) if dt is None else np.broadcast_to(np.asarray(dt, np.float64), (n,))
    cull = _Culler(o, d, dts, within_rad)
    pick = np.zeros(n, bool)
    for _, centre, radius, vel, _ in groups:
        pick[cull(centre, float(radius), vel if np.any(vel) and dt is not None else None)] = True
    return np.flatnonzero(pick)


def water_returns(d_down: np.ndarray, return_probability: float, falloff: float,
                  gen: np.random.Generator) -> np.ndarray:
    """Which rays return an echo if they meet the sea: ``p = return_probability *
    sin(grazing) ** falloff``, the grazing angle being the ray's own dip (``d_down``, the down
    component of its unit direction). Drawn before casting so that only those rays need the
    exact crossing (``cast(..., water_returns=...)``)."""
    out = np.zeros(d_down.shape[0], bool)
    down = np.flatnonzero(d_down > 0.0)
    if return_probability <= 0 or down.size == 0:
        return out
    p = return_probability * np.minimum(d_down[down], 1.0) ** falloff
    out[down] = gen.random(down.size) < p  # only the rays that can meet the sea draw
    return out


def spray_band(o_down: np.ndarray, d_down: np.ndarray, surface: np.ndarray, height_m: float,
               radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rays that cross the spray band (within ``height_m`` above the sea and
    ``radius_m`` of the sensor, at least 0.3 m before whatever they hit at ``surface``):
    (ray indices, nearest and farthest range in the band), worked out for the downward rays
    only."""
    down = np.flatnonzero(d_down > 0.01)
    dd, od = d_down[down], o_down[down]
    horiz = np.sqrt(np.maximum(1.0 - dd * dd, 1e-12))
    r_lo = np.maximum(0.5, (-od - height_m) / dd)
    r_hi = np.minimum(np.minimum(-od / dd, radius_m / horiz), surface[down] - 0.3)
    ok = np.flatnonzero(r_lo < r_hi)
    return down[ok], r_lo[ok], r_hi[ok]


def cast(origins: npt.ArrayLike, dirs: npt.ArrayLike, scene: Scene,
         dt: npt.ArrayLike | None = None, max_range: float = np.inf,
         water_returns: np.ndarray | None = None, target_rays: np.ndarray | None = None
         ) -> Hits:
    """Nearest hit of every ray. ``dirs`` (N,3) unit vectors; ``origins`` (N,3) or (3,);
    ``dt`` (N,) seconds after ``scene.t_ref_ns`` at which each ray is cast; ``water_returns``
    (N,) bool: the rays that echo from the sea (see :func:`water_returns`), the only ones whose
    sea crossing is solved exactly; ``target_rays``: indices of the only rays that can meet
    a target (a cull already made, e.g. :func:`may_meet_targets`), None: any ray."""
    d = np.ascontiguousarray(dirs, dtype=np.float64)
    n = d.shape[0]
    o = np.ascontiguousarray(np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape))
    dts = np.zeros(n) if dt is None else np.broadcast_to(np.asarray(dt, np.float64), (n,))
    best = np.full(n, float(max_range))
    label = np.full(n, NO_HIT, dtype=np.int32)
    prim = np.full(n, -1, dtype=np.int32)
    cos_inc = np.zeros(n)
    if scene.water:
        tw = ray_water(o, d, scene, dts, exact=water_returns)
        w = tw < best
        best[w], label[w], cos_inc[w] = tw[w], WATER, d[w, 2]
    nb = len(scene.boxes)
    groups = scene.groups()
    if target_rays is not None:
        sub = np.asarray(target_rays, np.int64)
        cull = _Culler(o[sub], d[sub], dts[sub]) if groups and sub.size else None
    else:
        sub, cull = None, _Culler(o, d, dts) if groups else None
    for lab, centre, radius, vel, rows in groups:
        if cull is None:
            break
        v = vel if np.any(vel) and dt is not None else None
        idx = cull(centre, float(radius), v)
        if sub is not None:
            idx = sub[idx]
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
