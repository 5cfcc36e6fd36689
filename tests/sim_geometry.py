"""Ground-truth geometry checks shared by the simulated-LiDAR tests."""

from __future__ import annotations

import numpy as np

from simulators.device import SimDevice


def distance_to_own_solids(dev: SimDevice, ned: np.ndarray, lab: np.ndarray, t: np.ndarray,
                           t_ref: int) -> np.ndarray:
    """|signed distance| from each point to the nearest solid of its target at its time."""
    scene = dev.world.scene(t_ref)
    dt = (t - t_ref) / 1e9
    best = np.full(len(ned), np.inf)
    for row in scene.boxes:
        p = ned - row[:3] - dt[:, None] * [row[7], row[8], 0.0]
        c, s = np.cos(row[6]), np.sin(row[6])
        loc = np.column_stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1], p[:, 2]])
        q = np.abs(loc) - row[3:6]
        sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        best = np.where(lab == row[9], np.minimum(best, np.abs(sdf)), best)
    for row in scene.cylinders:
        p = ned - row[:3] - dt[:, None] * [row[5], row[6], 0.0]
        q = np.column_stack([np.hypot(p[:, 0], p[:, 1]) - row[4], np.abs(p[:, 2]) - row[3]])
        sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        best = np.where(lab == row[7], np.minimum(best, np.abs(sdf)), best)
    return best
