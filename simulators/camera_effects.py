"""Light and lens effects of the visual camera: darkness (exposure and sensor noise) and sun
glare (the sun's disc, a bloom around it and a veiling glare that lifts the blacks).

Darkness is an illuminance factor relative to daylight (day 1, dusk 0.2, night 0.01); the
camera's auto-exposure makes up part of it, so the picture keeps ``factor ** 0.55`` of its
daylight brightness, and the gain it needed shows as noise.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from simulators.camera_lens import Intrinsics, pixel_grid

LIGHT_FACTOR = {"day": 1.0, "dusk": 0.2, "night": 0.01}
SUN_RADIUS = math.radians(0.27)
GLARE_REACH_DEG = 30.0  # farther than this outside the view, no glare
SUN_COLOUR = np.array([235.0, 248.0, 255.0], np.float32)  # BGR, slightly warm


def light_factor(light: str | float) -> float:
    if isinstance(light, str):
        try:
            return LIGHT_FACTOR[light]
        except KeyError:
            raise ValueError(f"light must be one of {sorted(LIGHT_FACTOR)} or a factor, "
                             f"got {light!r}") from None
    f = float(light)
    if not 0.0 < f <= 1.0:
        raise ValueError(f"light factor must be in (0, 1], got {f}")
    return f


def exposure(factor: float) -> float:
    """Brightness left after auto-exposure, relative to daylight."""
    return factor ** 0.55


# A CMOS sensor's temporal noise floor in daylight, 8-bit digital numbers (1 sigma): read and
# shot noise of a machine-vision sensor at mid-grey (EMVA 1288 sheets of the Sony IMX2xx
# class put it at 1-2 DN): enough that stereo on a textureless sea is not perfect.
NOISE_FLOOR_DN = 1.5


def noise_sigma(factor: float) -> float:
    """Sensor noise (grey levels, 1 sigma) at that illuminance: the floor in daylight, the
    auto-exposure's gain added in quadrature as the light fails."""
    return math.hypot(NOISE_FLOOR_DN, 5.0 * (1.0 - exposure(factor)))


def sun_vector(az_deg: float, el_deg: float) -> np.ndarray:
    """Unit NED vector towards the sun."""
    az, el = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)])


def sun_off_view_deg(sun_ned: np.ndarray, rot: np.ndarray, k: Intrinsics) -> float:
    """Angle from the sun to the nearest ray of the view (0 when it is in the picture)."""
    s = rot.T @ sun_ned  # camera frame
    if s[0] > 1e-9:
        u, v = k.cx + k.fx * s[1] / s[0], k.cy + k.fy * s[2] / s[0]
        if 0 <= u < k.width and 0 <= v < k.height:
            return 0.0
    u, v, _ = pixel_grid(k)
    cols = np.concatenate([u, u, np.full(len(v), u[0]), np.full(len(v), u[-1])])
    rows = np.concatenate([np.full(len(u), v[0]), np.full(len(u), v[-1]), v, v])
    edge = np.stack([np.ones_like(cols), cols, rows], axis=1).astype(np.float64)
    cos = (edge @ s) / np.linalg.norm(edge, axis=1)
    return math.degrees(math.acos(float(np.clip(cos.max(), -1.0, 1.0))))


def glare_strength(off_view_deg: float) -> float:
    """0..1: how much veiling glare (and glint) the sun puts into the picture."""
    if off_view_deg >= GLARE_REACH_DEG:
        return 0.0
    return math.exp(-off_view_deg / 8.0)


def apply_glare(img: np.ndarray, k: Intrinsics, rot: np.ndarray, sun_ned: np.ndarray,
                sky: np.ndarray, strength: float) -> None:
    """Sun disc on the sky, bloom and veiling glare, in place on a (3, N) float image (B, G,
    R planes) of the ideal view ``k`` with orientation ``rot`` (camera FRD -> NED)."""
    u, v, norm = pixel_grid(k)
    s = rot.T @ sun_ned  # the sun in the camera frame: ray (1, u, v) . s, separable
    cos = (np.float32(s[0]) + np.float32(s[1]) * u)[None, :] + (np.float32(s[2]) * v)[:, None]
    cos = cos.reshape(-1)
    cos /= norm
    g = 2.0 * (1.0 - cos)  # ~ angle squared (rad^2), cheap and monotonic
    bloom = cv2.exp(g * np.float32(-1.0 / math.radians(1.5) ** 2)).reshape(-1)
    bloom *= np.float32(1.2)
    bloom += 0.5 / (1.0 + g * np.float32(1.0 / math.radians(5.0) ** 2))
    veil = np.float32(0.35 * strength)
    disc = np.flatnonzero(sky & (g < SUN_RADIUS ** 2))
    for c in range(3):  # img (1 - veil) + bloom * sun + veil * 235, one pass a plane
        cv2.addWeighted(img[c], float(1.0 - veil), bloom, float(SUN_COLOUR[c]),
                        float(veil * 235.0), dst=img[c])
        img[c, disc] = 255.0 * 4  # far over white, so a remap keeps it saturated


@functools.lru_cache(maxsize=4)
def _noise_bank(n: int) -> np.ndarray:
    bank = np.random.default_rng(12345).standard_normal(3 * n, dtype=np.float32)
    bank.flags.writeable = False
    return bank


def add_noise(img: np.ndarray, sigma: float, rng: np.random.Generator) -> None:
    """Gaussian noise, in place: a window at a random offset into a fixed bank of normal
    deviates (three frames long), a fraction of the cost of drawing them afresh; two views
    get horizontally uncorrelated noise unless their offsets fall within a row's width."""
    if sigma <= 0:
        return
    n = img.size
    off = int(rng.integers(0, 2 * n))
    window = _noise_bank(n)[off:off + n]
    if img.dtype == np.float32 and img.flags.c_contiguous:
        flat = img.reshape(-1)
        cv2.scaleAdd(window, float(sigma), flat, dst=flat)  # one pass, no temporary
    else:
        img += (window * np.float32(sigma)).reshape(img.shape)
