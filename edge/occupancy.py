"""The nearest obstacle per sector around the vessel, from the LiDAR's obstacle points.

What an autopilot's proximity avoidance wants (ArduPilot's OBSTACLE_DISTANCE: 72 sectors of
5 degrees clockwise from the bow): for each sector, the horizontal distance from the body
origin to the nearest point that is not water, vessel or clutter.
"""

from __future__ import annotations

import numpy as np

from edge.messages import SectorRanges


def sector_ranges(points_body: np.ndarray, t_ns: int, n_sectors: int = 72,
                  min_m: float = 0.5, max_m: float = 200.0) -> SectorRanges:
    """``points_body`` (N, 3) body FRD metres -> the nearest horizontal range per sector,
    sector ``j`` centred on ``j * 360 / n_sectors`` degrees clockwise from the bow (inf
    where no point lies within [min_m, max_m])."""
    width = 360.0 / n_sectors
    out = np.full(n_sectors, np.inf)
    pts = np.asarray(points_body, np.float64).reshape(-1, 3)
    if len(pts):
        r = np.hypot(pts[:, 0], pts[:, 1])
        keep = (r >= min_m) & (r <= max_m)
        az = np.degrees(np.arctan2(pts[keep, 1], pts[keep, 0]))  # clockwise from the bow
        j = np.floor((az + width / 2.0) / width).astype(np.int64) % n_sectors
        np.minimum.at(out, j, r[keep])
    return SectorRanges(t_ns, out, width, min_m, max_m)
