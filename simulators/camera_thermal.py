"""The thermal camera's scene: an apparent-temperature field (kelvin) and its sensor outputs.

Apparent temperatures in long-wave infrared: a clear sky is much colder than the air and
coldest overhead; the sea is emissive at steep incidence and mirrors the cold sky towards
grazing angles (a softened Fresnel term), so it reads a few kelvin under its skin temperature
and varies with the wave slopes; hulls sit a few kelvin above the air, sun-facing faces
warmer; engines (the stern of motor boats) and funnels (ships) are hot. Fog attenuates far
less than in the visible and greys towards the air temperature.

Outputs: ``raw16`` is FLIR TLinear high-resolution radiometry, ``round(K * 100)`` as uint16
(0.01 K per count); ``agc8`` is a fixed-span 8-bit mapping, so that hot parts land above the
hot-spot detector's threshold 128 and water and hulls well below it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

BASE_EXCESS_K = {"motor_boat": 3.0, "sailing_boat": 2.0, "ship": 4.0, "buoy": 0.5, "quay": 0.0}
SOLAR_GAIN_K = {"motor_boat": 4.0, "sailing_boat": 3.0, "ship": 4.0, "buoy": 3.0, "quay": 10.0}
FOG_IR_FACTOR = 3.0  # LWIR sees about this many times further through fog than the eye


@dataclass(frozen=True)
class ThermalParams:
    ambient_k: float = 288.15
    water_k: float = 286.15
    sky_horizon_k: float | None = None  # None: ambient - 18 K
    sky_zenith_k: float | None = None  # None: ambient - 38 K
    engine_k: float = 345.0  # peak of engine and funnel hot spots
    agc_low_k: float = 270.0  # 8-bit output: this maps to 0 ...
    agc_high_k: float = 350.0  # ... and this to 255
    netd_k: float = 0.0  # sensor noise (1 sigma) added before quantisation

    @property
    def horizon_k(self) -> float:
        return self.ambient_k - 18.0 if self.sky_horizon_k is None else self.sky_horizon_k

    @property
    def zenith_k(self) -> float:
        return self.ambient_k - 38.0 if self.sky_zenith_k is None else self.sky_zenith_k


def sky_kelvin(sin_elev: np.ndarray, p: ThermalParams) -> np.ndarray:
    e = np.sqrt(np.clip(sin_elev, 0.0, 1.0))
    return (p.horizon_k + (p.zenith_k - p.horizon_k) * e).astype(np.float32)


def water_kelvin(wave: np.ndarray, refl_sin_elev: np.ndarray, p: ThermalParams) -> np.ndarray:
    """Emitted skin temperature plus the reflected sky at the reflected ray's elevation."""
    s = np.clip(refl_sin_elev, 0.0, 1.0)
    r = 0.01 + 0.3 * (1.0 - s) ** 5
    skin = p.water_k + 0.3 * wave
    return ((1.0 - r) * skin + r * sky_kelvin(s, p)).astype(np.float32)


def hot_spot(cls: str, length: float, width: float, height: float
             ) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """(centre, sigma) in the target frame (x forward, y starboard, z down from the waterline
    centre) of the class's hot part, or None."""
    if cls == "motor_boat":  # outboard / exhaust at the transom
        return (-length / 2, 0.0, -0.2 * height), (0.12 * length, 0.6 * width, 0.25 * height)
    if cls == "ship":  # the funnel on the aft superstructure
        return (-0.3 * length, 0.0, -height), (0.06 * length, 1e6, 0.15 * height)
    return None


def target_kelvin(label: np.ndarray, local: np.ndarray, lit: np.ndarray,
                  classes: Sequence[str],
                  hot: Sequence[tuple[tuple[float, float, float], tuple[float, float, float]] | None],
                  p: ThermalParams, sun_up: bool) -> np.ndarray:
    """Temperature of target pixels: ``label`` target index, ``local`` (N, 3) target-frame
    hit points, ``lit`` (N,) cosine between the face normal and the sun (<= 0: shaded)."""
    base = np.array([BASE_EXCESS_K[c] for c in classes], np.float32)[label]
    t = p.ambient_k + base
    if sun_up:
        gain = np.array([SOLAR_GAIN_K[c] for c in classes], np.float32)[label]
        t = t + gain * np.clip(lit, 0.0, 1.0)
    wet = local[:, 2] > -0.3  # splashed band at the waterline, close to the water
    t = np.where(wet, t - 0.5 * (t - p.water_k), t)
    has = np.array([h is not None for h in hot], bool)
    if has.any():
        c = np.array([h[0] if h else (0.0, 0.0, 0.0) for h in hot], np.float64)[label]
        s = np.array([h[1] if h else (1.0, 1.0, 1.0) for h in hot], np.float64)[label]
        w = np.exp(-np.sum(((local - c) / s) ** 2, axis=1)) * has[label]
        t = t + w * (p.engine_k - t)
    return np.asarray(t, np.float32)


def fog(kelvin: np.ndarray, path_m: np.ndarray, visibility_m: float,
        p: ThermalParams) -> np.ndarray:
    trans = np.exp(-3.912 * path_m / (FOG_IR_FACTOR * visibility_m))
    return (kelvin * trans + p.ambient_k * (1.0 - trans)).astype(np.float32)


def raw16(kelvin: np.ndarray) -> np.ndarray:
    """TLinear high resolution: counts of 0.01 K."""
    return np.clip(np.rint(np.asarray(kelvin, np.float64) * 100.0), 0, 65535).astype(np.uint16)


def agc8(kelvin: np.ndarray, p: ThermalParams) -> np.ndarray:
    scale = 255.0 / (p.agc_high_k - p.agc_low_k)
    return np.clip(np.rint((kelvin - p.agc_low_k) * scale), 0, 255).astype(np.uint8)
