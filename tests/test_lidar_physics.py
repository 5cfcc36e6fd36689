"""The simulated LiDARs' detection model measured through the real sims: a flat wall at
several ranges and reflectivities, its edge, dark and wet hulls (simulators.lidar_physics)."""

from __future__ import annotations

import math

import numpy as np

from edge.config import Mount
from simulators.clock import SimClock
from simulators.device import SimDeviceSpec
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
from simulators.runner import parse_scenario
from simulators.world import World

T0 = 1_700_000_000_000_000_000
FACE_HALF_WIDTH = 1.0  # the wall is 2 m thick: its face is 1 m short of its centre
MOUNT_X = 2.0


def sim(targets: list[dict], visibility_m: float | None = None, **opts: object) -> HesaiXt32Sim:
    data = {"origin": {"lat": 63.44, "lon": 10.4}, "spray": {"points_per_frame": 0},
            "water": {"return_probability": 0.0}, "targets": targets}
    if visibility_m is not None:
        data["visibility_m"] = visibility_m
    clock = SimClock(T0, speed=0)
    spec = SimDeviceSpec("lidar", "hesai_xt32", Mount(x=MOUNT_X, z=-2.5), None,
                         Xt32SimOptions(**opts))
    return HesaiXt32Sim(spec, World(parse_scenario(data), clock.start_ns), clock)


def wall(distance_m: float, reflectivity: float, east: float = 0.0, length: float = 60.0,
         surface: str = "matte") -> dict:
    """A quay face ``distance_m`` ahead of the sensor, square to the bow, running east-west."""
    return {"id": "wall", "class": "quay", "course_deg": 90.0, "reflectivity": reflectivity,
            "surface": surface,
            "position": {"north": distance_m + MOUNT_X + FACE_HALF_WIDTH, "east": east},
            "size": {"length": length, "width": 2 * FACE_HALF_WIDTH, "height": 20.0}}


def hit_fraction(dev: HesaiXt32Sim, frames: int = 4) -> float:
    """Share of the rays square to the wall (azimuth within 5 deg of the bow, elevation 0-4
    deg: all of them meet the face) that came back from it."""
    chans = np.flatnonzero((dev.elevation >= -0.1) & (dev.elevation <= 4.1))
    got = []
    for rev in range(frames):
        f = dev.render_frame(rev)
        az = (f.azimuth_deg + 180.0) % 360.0 - 180.0
        rows = np.abs(az) <= 5.0
        got.append(f.label[np.ix_(rows, chans)] == 0)
    return float(np.mean(np.concatenate([g.ravel() for g in got])))


def test_a_ten_percent_wall_meets_the_datasheet_at_80_m_and_fades_by_the_120_m_limit() -> None:
    at_80 = hit_fraction(sim([wall(80.0, 10.0)]))
    at_125 = hit_fraction(sim([wall(125.0, 10.0)]))
    assert at_80 >= 0.9  # PandarXT-32: 80 m at 10 % reflectivity, 90 % detection probability
    assert at_125 < 0.02
    assert hit_fraction(sim([wall(40.0, 10.0)])) > 0.99


def test_an_eighty_percent_wall_returns_at_100_m_and_fog_shortens_it() -> None:
    clear = hit_fraction(sim([wall(100.0, 80.0)]))
    assert clear > 0.97
    assert hit_fraction(sim([wall(100.0, 80.0)], visibility_m=150.0)) < 0.25 * clear
    # Koschmieder: 1 km visibility takes exp(-2 * 3.912 / 1000 * 100) = 46 % of the signal
    mid = hit_fraction(sim([wall(100.0, 10.0)]))
    assert hit_fraction(sim([wall(100.0, 10.0)], visibility_m=1000.0)) < mid


def test_a_wall_edge_gives_mixed_returns_within_half_a_footprint_and_none_beyond() -> None:
    dist, div = 50.0, 1.0
    half = dist * math.radians(div) / 2  # 0.44 m: half the beam's footprint at the wall
    dev = sim([wall(dist, 80.0, east=-30.0)], beam_divergence_deg=div)  # edge dead ahead
    chans = np.flatnonzero((dev.elevation >= -0.1) & (dev.elevation <= 4.1))
    lateral, hit = [], []
    for rev in range(6):
        f = dev.render_frame(rev)
        az = np.radians((f.azimuth_deg + 180.0) % 360.0 - 180.0)
        rows = np.abs(az) < math.radians(3.0)
        x = dist * np.tan(az[rows])  # the nominal ray's east offset at the face; edge at 0
        lateral.append(np.repeat(x, len(chans)))
        hit.append((f.label[np.ix_(rows, chans)] == 0).ravel())
    x, h = np.concatenate(lateral), np.concatenate(hit)
    assert not h[x > half * 1.02].any()  # past the footprint: nothing
    assert h[x < -half * 1.02].mean() > 0.97  # wholly on the wall: every ray
    band = h[np.abs(x) < half * 0.9]
    assert 0.1 < band.mean() < 0.9  # within the footprint: mixed
    # the share on the hull falls across the band, as the footprint slides off the edge
    inner = h[(x > -half * 0.9) & (x < -half * 0.3)].mean()
    outer = h[(x > half * 0.3) & (x < half * 0.9)].mean()
    assert inner > outer + 0.3
    # without divergence the edge is sharp: no return from a nominal ray past it
    sharp = sim([wall(dist, 80.0, east=-30.0)], beam_divergence_deg=0.0).render_frame(0)
    az0 = np.radians((sharp.azimuth_deg + 180.0) % 360.0 - 180.0)
    past = (az0 > math.radians(0.05)) & (az0 < math.radians(3.0))
    assert not (sharp.label[np.ix_(past, chans)] == 0).any()


def boat(surface: str, distance_m: float) -> dict:
    return {"id": "mb", "class": "motor_boat", "surface": surface, "course_deg": 90.0,
            "position": {"north": distance_m + MOUNT_X, "east": 0.0}}


def points_on(dev: HesaiXt32Sim, frames: int = 3) -> int:
    return sum(int(np.sum(dev.labelled_points(dev.render_frame(r))[2] == 0))
               for r in range(frames))


def test_a_dark_hull_gives_fewer_points_than_a_white_one_at_the_same_range() -> None:
    white = points_on(sim([boat("matte", 115.0)]))
    dark = points_on(sim([boat("dark", 115.0)]))
    assert white > 30
    assert dark < 0.6 * white


def incidence_deg(xyz: np.ndarray) -> np.ndarray:
    """Angle between the ray to each point and the wall's normal (the bow axis)."""
    rel = xyz - np.array([MOUNT_X, 0.0, -2.5], np.float32)
    return np.degrees(np.arccos(rel[:, 0] / np.linalg.norm(rel, axis=1)))


def test_a_wet_hull_is_strong_only_near_normal_incidence() -> None:
    dev = sim([wall(25.0, 40.0, surface="wet", length=80.0)])
    xyz, refl, lab = dev.labelled_points(dev.render_frame(0))
    on = lab == 0
    off_normal = incidence_deg(xyz[on])
    r = refl[on]
    assert np.median(r[off_normal < 2.0]) > 100  # the water film's mirror: a glint
    assert np.median(r[off_normal > 20.0]) < 0.4 * 40  # oblique: a weak diffuse return
    matte = sim([wall(25.0, 40.0, length=80.0)])
    xyz_m, refl_m, lab_m = matte.labelled_points(matte.render_frame(0))
    on_m = lab_m == 0
    ang_m = incidence_deg(xyz_m[on_m])
    assert np.median(refl_m[on_m][ang_m > 20.0]) > 0.8 * 40 * math.cos(math.radians(30))
