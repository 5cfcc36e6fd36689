"""Point filters in the vessel body frame: range, own hull, water surface."""

from __future__ import annotations

import math
from dataclasses import dataclass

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
    """Points inside an axis-aligned box (e.g. the own vessel's hull and superstructure).

    Axis by axis on the columns: a reduction over the short axis of an (N, 3) boolean array
    costs ten times the six comparisons (5.5 against 0.5 ms for 120k points)."""
    lo32, hi32 = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    inside = (xyz[:, 0] >= lo32[0]) & (xyz[:, 0] <= hi32[0])
    for k in (1, 2):
        inside &= xyz[:, k] >= lo32[k]
        inside &= xyz[:, k] <= hi32[k]
    return inside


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
    crest_m: float = 0.0,
) -> Mask:
    """Points that are the sea: weak returns near sea level, and anything well below it.

    Paper 001's water filter: intensity below a threshold close to the sea surface. "Close"
    reaches ``band_m`` above the level, or ``crest_m`` where the waves reach higher, and any
    depth below it (a weak return in a trough is the sea too). A strong return at sea level (a
    buoy's base, a low quay) is kept unless it lies ``below_m`` under the level.
    """
    z = level_height(xyz, roll_rad, pitch_rad)
    near_sea = z - np.float32(waterline_z) >= -max(band_m, crest_m)
    weak = intensity < intensity_max
    under = z > np.float32(waterline_z + below_m)  # FRD: down is positive
    return (near_sea & weak) | under


@dataclass(frozen=True)
class SeaSurface:
    """The sea as the water returns of one frame show it, in the body frame.

    ``roll_rad``/``pitch_rad``: the body's attitude that levels the sea (given, or fitted from
    the water when no attitude source is known); ``level_z``: the mean sea level in the levelled
    body frame (FRD, down positive: the configured waterline plus the heave of the moment);
    ``sigma_m``: the robust spread of the water returns about it (a quarter of the significant
    wave height, plus ranging noise); ``crest_m``/``trough_m``: how far above and below the
    level the highest and lowest water returns lie (the 0.5 % tails). Within a LiDAR's reach
    of 40 m a long swell is no plane but a slope and a crest or two, so the spread is skewed
    and a multiple of sigma misses the crests: the tails measure them.
    """

    roll_rad: float
    pitch_rad: float
    level_z: float
    sigma_m: float
    n_points: int
    fitted_tilt: bool
    crest_m: float = 0.0
    trough_m: float = 0.0


TAIL_PCT = 0.5  # the share of water returns (%) allowed outside the measured crest and trough


def _sea(roll: float, pitch: float, zl: np.ndarray, fitted: bool) -> SeaSurface:
    level = float(np.median(zl))
    lo, hi = np.percentile(zl, [TAIL_PCT, 100.0 - TAIL_PCT])
    return SeaSurface(roll, pitch, level, _robust_sigma(zl), int(zl.size), fitted,
                      crest_m=max(level - float(lo), 0.0), trough_m=max(float(hi) - level, 0.0))


def _robust_sigma(r: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(r - np.median(r)))) if r.size else 0.0


def fit_sea_surface(
    xyz: np.ndarray, intensity: np.ndarray, waterline_z: float, intensity_max: float,
    roll_rad: float | None = None, pitch_rad: float | None = None, *,
    min_range_m: float = 3.0, max_range_m: float = 40.0, search_m: float = 3.0,
    max_tilt_rad: float = math.radians(20.0), min_points: int = 30,
) -> SeaSurface | None:
    """The sea surface from the weak returns near the expected sea level (None: too few).

    With the attitude known only the level (the heave) and the spread are measured; without it
    the tilt is fitted too: a plane ``z = a x + b y + d`` by least squares, trimmed to the
    returns within three robust sigmas over three passes. A sea tilted by the body's roll and
    pitch is exactly such a plane; the first pass takes weak returns within ``search_m`` of
    the waterline plus what a tilt of ``max_tilt_rad`` could add at their range.
    """
    x = xyz[:, 0].astype(np.float64)
    y = xyz[:, 1].astype(np.float64)
    r = np.hypot(x, y)
    cand = (intensity < intensity_max) & (r >= min_range_m) & (r <= max_range_m)
    fit_tilt = roll_rad is None or pitch_rad is None
    if fit_tilt:
        z = xyz[:, 2].astype(np.float64)
        cand &= np.abs(z - waterline_z) <= search_m + r * math.tan(max_tilt_rad)
        idx = np.flatnonzero(cand)
        if idx.size < min_points:
            return None
        xs, ys, zs = x[idx], y[idx], z[idx]
        keep = np.ones(idx.size, bool)
        coef = np.zeros(3)
        for _ in range(3):
            a = np.column_stack([xs[keep], ys[keep], np.ones(int(keep.sum()))])
            coef, *_ = np.linalg.lstsq(a, zs[keep], rcond=None)
            res = zs - (coef[0] * xs + coef[1] * ys + coef[2])
            sigma = max(_robust_sigma(res[keep]), 0.05)
            keep = np.abs(res) <= 3.0 * sigma
            if keep.sum() < min_points:
                return None
        ca, cb, cd = (float(c) for c in coef)
        norm = math.sqrt(ca * ca + cb * cb + 1.0)
        pitch = math.asin(max(-1.0, min(1.0, ca / norm)))
        roll = math.atan2(-cb, 1.0)
        if abs(pitch) > max_tilt_rad or abs(roll) > max_tilt_rad:
            return None
        zl = level_height(xyz[idx], roll, pitch).astype(np.float64)
        return _sea(roll, pitch, zl[np.abs(zl - np.median(zl[keep])) <= search_m], True)
    zl = level_height(xyz, roll_rad or 0.0, pitch_rad or 0.0).astype(np.float64)
    cand &= np.abs(zl - waterline_z) <= search_m
    zs = zl[cand]
    if zs.size < min_points:
        return None
    return _sea(roll_rad or 0.0, pitch_rad or 0.0, zs, False)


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
