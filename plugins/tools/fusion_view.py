"""Which targets some configured camera could see: the harness's "in view" truth flag.

A one-camera rig cannot report what is behind it, so the harness also scores recall over the
targets inside a camera's frustum. A target is *in view* at an instant when a point of its
waterline footprint (its centre or a corner of its hull rectangle, on the sea) projects
inside the image of some configured camera, through the camera's own calibration and mount
and the own ship's true pose. Occlusion, light and weather are not considered: those are
what the detector has to cope with, so they count against it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from edge.config import Config
from edge.perception.camera_rig import CameraRig
from edge.perception.projection import project_points

PoseFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def configured_rigs(config: Config) -> list[CameraRig]:
    """Every camera of the configuration as its driver describes its images (a stereo pair
    by its left eye), as :func:`edge.equip.equip` builds them; a camera whose calibration
    cannot be read is an error, as it is at start-up."""
    rigs = []
    for name, sensor in config.sensors.items():
        build = getattr(sensor.options, "camera_rig", None)
        if callable(build):
            rigs.append(build(name, sensor.mount))
    return rigs


def footprint_points(ne: np.ndarray, course_rad: np.ndarray, length_m: np.ndarray,
                     width_m: np.ndarray) -> np.ndarray:
    """(n, 5, 2) north/east of each target's waterline centre and its hull's four corners."""
    c, s = np.cos(course_rad)[:, None], np.sin(course_rad)[:, None]
    a = np.array([0.0, 1.0, 1.0, -1.0, -1.0])[None, :] * (np.asarray(length_m)[:, None] / 2)
    b = np.array([0.0, 1.0, -1.0, 1.0, -1.0])[None, :] * (np.asarray(width_m)[:, None] / 2)
    return np.stack([ne[:, None, 0] + a * c - b * s, ne[:, None, 1] + a * s + b * c], axis=-1)


def in_view(truth: Any, rigs: Iterable[CameraRig], poses: PoseFn) -> np.ndarray:
    """(n,) bool: each target of ``truth`` (a :class:`~plugins.tools.fusion_scenes.TickTruth`)
    inside some rig's image at ``truth.t_ns``."""
    n = len(truth.ids)
    seen = np.zeros(n, bool)
    rigs = list(rigs)
    if not n or not rigs:
        return seen
    r_bn, origin = poses(np.array([truth.t_ns], np.int64))
    r_bn = np.asarray(r_bn, np.float64).reshape(3, 3)
    origin = np.asarray(origin, np.float64).reshape(3)
    pts = footprint_points(truth.ne, truth.course_rad, truth.length_m, truth.width_m)
    ned = np.concatenate([pts.reshape(-1, 2), np.zeros((pts.shape[0] * pts.shape[1], 1))], 1)
    body = (ned - origin) @ r_bn  # R^T (p - o) for each row
    for rig in rigs:
        proj = project_points(body, rig.model, rig.pose)
        seen |= np.asarray(proj.mask, bool).reshape(n, -1).any(axis=1)
    return seen
