"""Point filters in the vessel body frame: range, own hull, water surface."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from edge.geo import rotation_zyx

Mask = npt.NDArray[np.bool_]


def range_mask(xyz: np.ndarray, min_m: float, max_m: float) -> Mask:
    """Points whose horizontal distance from the body origin lies in [min_m, max_m]."""
    r2 = xyz[:, 0].astype(np.float64) ** 2 + xyz[:, 1].astype(np.float64) ** 2
    return (r2 >= min_m * min_m) & (r2 <= max_m * max_m)


def box_mask(xyz: np.ndarray, lo: tuple[float, float, float],
             hi: tuple[float, float, float]) -> Mask:
    """Points inside an axis-aligned box (e.g. the own vessel's hull and superstructure)."""
    return np.all((xyz >= np.asarray(lo, np.float32)) & (xyz <= np.asarray(hi, np.float32)),
                  axis=1)


def level_height(xyz: np.ndarray, roll_rad: float, pitch_rad: float) -> np.ndarray:
    """z of each point in the level (heading-free) frame: the body frame un-rolled, un-pitched.

    The sea is level; the body frame rolls and pitches with the waves, so the sea surface is
    a plane in the body frame only after this correction.
    """
    if roll_rad == 0.0 and pitch_rad == 0.0:
        return xyz[:, 2]
    row = rotation_zyx(0.0, pitch_rad, roll_rad)[2].astype(np.float32)
    return xyz @ row


def water_mask(
    xyz: np.ndarray, intensity: np.ndarray, waterline_z: float, band_m: float,
    intensity_max: float, below_m: float, roll_rad: float = 0.0, pitch_rad: float = 0.0,
) -> Mask:
    """Points that are the sea: weak returns near sea level, and anything well below it.

    Paper 001's water filter: intensity below a threshold close to the sea surface. A strong
    return at sea level (a buoy's base, a low quay) is kept.
    """
    z = level_height(xyz, roll_rad, pitch_rad)
    near_sea = np.abs(z - np.float32(waterline_z)) <= band_m
    weak = intensity < intensity_max
    under = z > np.float32(waterline_z + below_m)  # FRD: down is positive
    return (near_sea & weak) | under


def spray_mask(xyz: np.ndarray, intensity: np.ndarray, radius_m: float,
               intensity_max: float) -> Mask:
    """Weak returns close to the vessel: spray, rain and droplets on the window.

    Hulls, buoys and quays return strongly at short range; a weak echo within a few metres
    is almost always water in the air.
    """
    r2 = xyz[:, 0].astype(np.float64) ** 2 + xyz[:, 1].astype(np.float64) ** 2
    return (r2 <= radius_m * radius_m) & (intensity < intensity_max)


def azimuth_window_mask(xyz: np.ndarray, centre_deg: float, width_deg: float) -> Mask:
    """Points within an azimuth window of the body frame (0 = bow, clockwise)."""
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    d = (az - math.radians(centre_deg) + math.pi) % (2 * math.pi) - math.pi
    return np.abs(d) <= math.radians(width_deg) / 2
