"""WGS84 / ECEF / NED, mounts and attitude (vectorised)."""

from __future__ import annotations

import math

import numpy as np


def rotation_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll), radians: child-frame vectors into the parent frame.

    With FRD frames, positive yaw turns the child's x axis to starboard, positive pitch
    raises its nose, positive roll lowers its starboard side.
    """
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])
