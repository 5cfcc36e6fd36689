"""What a simulated LiDAR sees of what its rays hit: detection probability, beam footprint,
surfaces. The ray caster (simulators.raycast) says where each ray meets a solid; this module
says whether the sensor gets a return from it, and how strong.

Detection probability (the LiDAR equation for an extended Lambertian target, which fills
the footprint): received power ``P ~ rho cos(theta) exp(-2 alpha R) / R**2``. Written as the
signal relative to the datasheet's calibration point ``(rho_ref, R_ref)``::

    s = (rho cos(theta) / rho_ref) (R_ref / R)**2 exp(-2 alpha R)

the return exists when the pulse's fluctuating signal (speckle and scintillation: log-normal
with ``SIGMA_LN`` in natural-log units) clears the receiver's threshold, so
``P = Phi(z_ref + ln(s) / SIGMA_LN)`` with ``z_ref = Phi^-1(p_ref)``. The datasheets give
their ranges at "90 % detection probability" as a minimum, so ``p_ref`` = 0.95: the spec
holds with a margin at the calibration point, more inside it, less beyond. ``SIGMA_LN`` =
0.2 makes the XT32's 10 % target fall from 95 % at 80 m to 1 % at 120 m (its instrument
range); the OS1 datasheet's two points (120 m at 80 %, 40 m at 10 %: a ratio of 3.0 in
range for 8 in reflectivity, where 1/R**2 alone gives sqrt(8) = 2.83) agree with the same
law to 6 % in range (the 80 % target comes out at 85 % at 120 m). Fog: ``alpha = 3.912 / visibility`` (Koschmieder: visibility is where the
contrast falls to 2 %), the same at 905/850 nm as in the visible for fog droplets, which are
large against both wavelengths.

Datasheet figures (sources checked through the project's search tool):

* Hesai PandarXT-32 user manual, specifications and Appendix I (channel distribution):
  instrument range 0.05-120 m, ranging capability 80 m at 10 % reflectivity (the XT-16's
  table lists 80@10% for its central channels, 50@10% for the outer ones); Hesai's ranging
  capability is a minimum at 90 % detection probability (``p_ref`` 0.95 above). Reflectivity
  byte: "in percentage (0 to 255 %)", linear mapping by default.
* Ouster OS1 datasheet: 0.8-120 m at 80 % Lambertian, 0.8-40 m at 10 %, both at 100 klx
  sunlight and a false-positive rate of 1/10,000; beam divergence 0.13 deg FWHM (16/64
  channels), 0.18 deg FWHM (128 channels); range repeatability 1.5 cm (SNR > 250) to 10 cm
  (SNR 12).
* Ouster OS2: the long-range line's datasheet was not in the searchable corpus; its
  marketing figure, 240 m at 80 % / about 2x the OS1's reach, is used (120 m at 10 %), with
  the OS1-128's 0.18 deg divergence halved by its narrower field: 0.09 deg. Marked as an
  assumption in ``PRODUCTS``.
* XT32 beam divergence: not found in the corpus; 0.1 deg (between the OS1's 0.13 and the
  fine beams of 0.18-deg-resolution heads) is an assumption, configurable per sim.

Reflectivity (the scenario's per-target number, what the packets' reflectivity byte
carries): 0-100 is the diffuse reflectivity of a Lambertian target in percent, as both
vendors calibrate it (Hesai's linear mapping, Ouster's calibrated reflectivity); 101-255 are
retro-reflectors, which neither vendor maps to a published curve. For the link budget a
retro-reflector counts as ``100 * 10 ** ((r - 100) / 50)`` % of a white Lambertian target
(155: about 12x white, the order of reflective tape at 905 nm; 255: 3 decades).

Surfaces (``TargetSpec.surface``): ``matte`` is Lambertian; ``dark`` the same hull painted
dark (a fifth of the class's reflectivity: antifouling and navy paint against white gelcoat);
``wet`` a film of water over the hull: a fraction ``WET_DIFFUSE`` of the diffuse return plus
a specular lobe ``WET_SPECULAR * cos(theta) ** WET_EXPONENT`` that is strong only within a
few degrees of normal incidence (half power at 4.7 deg, gone by 20 deg).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.special import ndtr, ndtri

from simulators.raycast import Scene, may_meet_targets

SIGMA_LN = 0.2
KOSCHMIEDER = 3.912  # ln(1 / 0.02)
WET_DIFFUSE = 0.3
WET_SPECULAR = 3.0
WET_EXPONENT = 200.0
DARK_FACTOR = 0.2
SURFACES = ("matte", "dark", "wet")


@dataclass(frozen=True)
class LidarProduct:
    """A product line's link budget and optics: ``p_ref`` returns from a ``rho_ref`` %
    Lambertian target at ``range_ref_m``; nothing beyond ``instrument_range_m``."""

    name: str
    rho_ref: float
    range_ref_m: float
    p_ref: float
    instrument_range_m: float
    divergence_deg: float  # full width at half maximum
    source: str


PRODUCTS: dict[str, LidarProduct] = {
    "XT32": LidarProduct("XT32", 10.0, 80.0, 0.95, 120.0, 0.1,
                         "PandarXT-32 manual: 80 m @ 10 %, 0.05-120 m; divergence assumed"),
    "OS1-64": LidarProduct("OS1-64", 10.0, 40.0, 0.95, 120.0, 0.13,
                           "OS1 datasheet: 40 m @ 10 %, 120 m @ 80 %, 0.13 deg FWHM"),
    "OS1-32": LidarProduct("OS1-32", 10.0, 40.0, 0.95, 120.0, 0.13,
                           "OS1 datasheet: 40 m @ 10 %, 120 m @ 80 %, 0.13 deg FWHM"),
    "OS2-128": LidarProduct("OS2-128", 10.0, 120.0, 0.95, 240.0, 0.09,
                            "assumed: OS2 ~2x the OS1's reach (240 m @ 80 %), 0.09 deg"),
}


def lambertian_equivalent(reflectivity: npt.ArrayLike) -> np.ndarray:
    """The 0-255 reflectivity scale as % of a Lambertian target (retro-reflectors above 100)."""
    r = np.asarray(reflectivity, dtype=np.float64)
    return np.where(r <= 100.0, r, 100.0 * 10.0 ** ((r - 100.0) / 50.0))


def extinction(visibility_m: float | None) -> float:
    """Fog extinction coefficient alpha (1/m) from the meteorological visibility."""
    return 0.0 if visibility_m is None else KOSCHMIEDER / float(visibility_m)


def surface_gain(surface: npt.ArrayLike, cos_inc: npt.ArrayLike) -> np.ndarray:
    """Return strength relative to the target's diffuse reflectivity at normal incidence,
    cos(theta) included: per ray, ``surface`` codes are indices into ``SURFACES``."""
    code = np.asarray(surface)
    c = np.clip(np.asarray(cos_inc, dtype=np.float64), 0.0, 1.0)
    wet = WET_DIFFUSE * c + WET_SPECULAR * c ** WET_EXPONENT
    return np.select([code == 1, code == 2], [DARK_FACTOR * c, wet], c)


def detection_probability(product: LidarProduct, range_m: npt.ArrayLike,
                          rho_cos: npt.ArrayLike, alpha: float = 0.0) -> np.ndarray:
    """P(return) of rays meeting a target of apparent reflectivity ``rho_cos`` (% of a
    Lambertian target, the incidence and surface already in it) at ``range_m``."""
    r = np.maximum(np.asarray(range_m, dtype=np.float64), 1e-3)
    rho = np.maximum(np.asarray(rho_cos, dtype=np.float64), 1e-9)
    ln_s = (np.log(rho / product.rho_ref) + 2.0 * np.log(product.range_ref_m / r)
            - 2.0 * alpha * r)
    p = ndtr(float(ndtri(product.p_ref)) + ln_s / SIGMA_LN)
    return np.where(r <= product.instrument_range_m, p, 0.0)


def jitter_directions(d: np.ndarray, divergence_deg: float,
                      gen: np.random.Generator) -> np.ndarray:
    """Each unit ray turned to a uniform random point of its beam's cone (half-angle
    FWHM / 2): the ray then takes whatever that part of the footprint hits, so a beam
    straddling a hull edge returns from the hull for the share of its footprint on it and
    nothing lands farther than half a footprint (``R * divergence / 2``) off the edge.
    The decoded point still lies along the nominal direction, as the sensor reports it."""
    if divergence_deg <= 0 or len(d) == 0:
        return d
    half = math.radians(divergence_deg) / 2.0
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    h = np.maximum(np.hypot(dx, dy), 1e-9)  # these sensors never look straight down
    draw = gen.random((2, len(d)))
    rad = half * np.sqrt(draw[0])
    phi = draw[1] * (2.0 * math.pi)
    a, b = rad * np.cos(phi) / h, rad * np.sin(phi)
    # u = (dy, -dx, 0) / h and v = d x u = (dz dx / h, dz dy / h, -h): orthonormal to d, so
    # d + a u + b v has length sqrt(1 + rad**2)
    bh = b / h
    out = np.empty_like(d)
    out[:, 0] = dx + a * dy + bh * dz * dx
    out[:, 1] = dy - a * dx + bh * dz * dy
    out[:, 2] = dz - b * h
    out /= np.sqrt(1.0 + rad * rad)[:, None]
    return out


def beam_directions(origins: np.ndarray, d: np.ndarray, scene: Scene, dt: np.ndarray,
                    divergence_deg: float, gen: np.random.Generator,
                    also: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The rays to cast and the indices of those that can meet a target (raycast.cast's
    ``target_rays``). :func:`jitter_directions` turns only the rays whose footprint can
    matter: those that a direction within the beam's cone could meet a target with
    (raycast.may_meet_targets) and the rays ``also`` (bool: those that echo from the sea).
    Any other ray returns nothing wherever in its cone it points (no target within reach,
    the sea lost), so turning it would change nothing."""
    if divergence_deg <= 0 or len(d) == 0:
        return d, may_meet_targets(origins, d, scene, dt)
    half = math.radians(divergence_deg) / 2.0
    near = may_meet_targets(origins, d, scene, dt, half)
    pick = np.zeros(len(d), bool) if also is None else np.array(also, bool)
    pick[near] = True
    sel = np.flatnonzero(pick)
    out = d.copy()
    out[sel] = jitter_directions(d[sel], divergence_deg, gen)
    return out, near


def target_returns(product: LidarProduct, range_m: np.ndarray, reflectivity: np.ndarray,
                   surface: np.ndarray, cos_inc: np.ndarray, alpha: float,
                   gen: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per target hit: (kept, reported reflectivity 0-255). ``reflectivity`` is the
    target's scenario value, ``surface`` its code; the reported value is the apparent
    reflectivity (incidence and surface included; a wet hull near normal incidence reads
    like a retro-reflector), the link budget uses its Lambertian equivalent."""
    gain = surface_gain(surface, cos_inc)
    rho_cos = lambertian_equivalent(reflectivity) * gain
    p = detection_probability(product, range_m, rho_cos, alpha)
    kept = gen.random(len(range_m)) < p
    return kept, np.asarray(reflectivity, dtype=np.float64) * gain


def apply_to_hits(product: LidarProduct, rng: np.ndarray, label: np.ndarray,
                  cos_inc: np.ndarray, reflectivity: np.ndarray, surfaces: np.ndarray,
                  alpha: float, gen: np.random.Generator) -> np.ndarray:
    """In place on a cast's ``rng``/``label`` (target hits the sensor misses become no
    return, label -1); returns the reported 0-255 reflectivity of every ray (0 elsewhere):
    the apparent value with 3 counts of noise, floored at 11 (above the water filter's weak
    returns: a real dark hull this weak near the waterline is lost to that filter too)."""
    refl = np.zeros(rng.shape)
    tgt = np.flatnonzero(label >= 0)
    if tgt.size == 0:
        return refl
    lab = label[tgt]
    kept, seen = target_returns(product, rng[tgt], reflectivity[lab], surfaces[lab],
                                cos_inc[tgt], alpha, gen)
    lost = tgt[~kept]
    rng[lost], label[lost] = np.inf, -1
    keep = tgt[kept]
    refl[keep] = np.clip(seen[kept] + gen.normal(0.0, 3.0, keep.size), 11, 255)
    return refl
