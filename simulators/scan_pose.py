"""Own-ship pose at every firing of a LiDAR scan, and the scan's rays turned into NED.

A scan fires thousands of times a frame (the XT32 every 50 us), each at its own pose. The
world's own-ship state sums a 48-component sea three times over (heave, roll, pitch), so it
is evaluated on knots ``KNOT_NS`` apart and interpolated linearly between them: the motion's
shortest periods are a second or more, so over 1 ms the interpolation is off by
``A (w dt)**2 / 8``, under a microradian of attitude and a micrometre of heave even at sea
state 4 (and exact for the straight or steadily turning track).
"""

from __future__ import annotations

import numpy as np

from simulators.world import World, attitude_matrix

KNOT_NS = 1_000_000


def own_states(world: World, t_ns: np.ndarray, knot_ns: int = KNOT_NS) -> dict[str, np.ndarray]:
    """``world.own_state`` at the sorted instants ``t_ns``, through knots ``knot_ns`` apart
    (the exact state where there are fewer instants than knots)."""
    t = np.asarray(t_ns, dtype=np.int64)
    t0, t1 = int(t[0]), int(t[-1])
    n_knots = (t1 - t0) // knot_ns + 2
    if n_knots >= len(t):
        return world.own_state(t)
    knots = t0 + np.arange(n_knots, dtype=np.int64) * knot_ns
    st = world.own_state(knots)
    x, xk = (t - t0).astype(np.float64), (knots - t0).astype(np.float64)
    out = {key: np.interp(x, xk, st[key]) for key in ("roll", "pitch", "heave")}
    out["heading"] = np.mod(np.interp(x, xk, np.unwrap(st["heading"])), 2 * np.pi)
    out["ned"] = np.column_stack([np.interp(x, xk, st["ned"][:, i]) for i in range(3)])
    return out


def attitudes(st: dict[str, np.ndarray]) -> np.ndarray:
    """(n, 3, 3) body FRD -> NED rotations of the states."""
    return attitude_matrix(st["heading"], st["pitch"], st["roll"])


def rotate(r: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``r[i] @ d[i, j]`` for rotations ``r`` (n, 3, 3) and vectors ``d`` (n, m, 3):
    (n, m, 3), written out over the nine terms (a batched matmul of 3x3s is several times
    slower)."""
    out = np.empty(d.shape, np.float64)
    for i in range(3):
        np.multiply(r[:, i, 0, None], d[..., 0], out=out[..., i])
        out[..., i] += r[:, i, 1, None] * d[..., 1]
        out[..., i] += r[:, i, 2, None] * d[..., 2]
    return out
