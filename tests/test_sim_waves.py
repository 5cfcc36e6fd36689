"""The irregular sea of the simulated world: the spectrum, its seed, the own ship's response,
the rough surface the LiDARs hit, bobbing targets, and points that land on their solids."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.config import Mount
from edge.errors import ConfigError
from simulators.clock import NS
from simulators.raycast import WATER, cast, ray_water
from simulators.runner import load_scenario, parse_scenario
from simulators.sea import Sea, discretise, jonswap, pierson_moskowitz
from simulators.world import World, attitude_matrix
from tests.test_sim_hesai import decode, make

T0 = 1_750_000_000 * NS


def world(**kw: object) -> World:
    return World(parse_scenario({"origin": {"lat": 63.44, "lon": 10.40}, **kw}), T0)


def significant(x: np.ndarray) -> float:
    """Twice the standard deviation: the significant amplitude of a record."""
    return 2.0 * float(np.std(x))


# --- the spectrum ------------------------------------------------------------------------------

@pytest.mark.parametrize("spectrum", ["jonswap", "pierson_moskowitz"])
@pytest.mark.parametrize(("hs", "tp"), [(0.3, 4.0), (2.0, 7.1), (5.0, 11.0)])
def test_components_carry_the_asked_significant_height(spectrum: str, hs: float,
                                                       tp: float) -> None:
    sea = Sea(hs_m=hs, tp_s=tp, spectrum=spectrum, components=32)
    comps = discretise(sea, seed=11)
    assert comps.hs_from_components() == pytest.approx(hs, rel=0.05)
    # and a long record of the surface at one point has that Hs too (4 std)
    t = np.arange(0.0, 3600.0, 0.25)
    assert 4.0 * np.std(comps.eta(0.0, 0.0, t)) == pytest.approx(hs, rel=0.08)


def test_spectra_integrate_to_hs_squared_over_16() -> None:
    w = np.linspace(0.05, 30.0, 400_000)
    for dens in (pierson_moskowitz(w, 2.0, 7.0), jonswap(w, 2.0, 7.0, 3.3)):
        assert np.trapezoid(dens, w) == pytest.approx(2.0 ** 2 / 16, rel=0.02)
    # JONSWAP is the peakier: more density at the peak than PM of the same Hs
    wp = 2 * math.pi / 7.0
    assert jonswap(wp, 2.0, 7.0) > 1.5 * pierson_moskowitz(wp, 2.0, 7.0)


def test_same_seed_same_sea_another_seed_another() -> None:
    sea = {"sea_state": 4}
    n, e = np.meshgrid(np.linspace(-50, 50, 21), np.linspace(-50, 50, 21))
    w7a, w7b, w8 = world(seed=7, sea=sea), world(seed=7, sea=sea), world(seed=8, sea=sea)
    t = T0 + 12 * NS
    a, b, c = (w.scene(t).eta(n, e) for w in (w7a, w7b, w8))
    assert np.array_equal(a, b)
    assert np.std(a - c) > 0.3  # independent seas of Hs 2 m differ by ~0.7 m rms
    ta = T0 + np.arange(0, 60 * NS, NS // 10)
    assert np.array_equal(w7a.own_state(ta)["roll"], w7b.own_state(ta)["roll"])
    assert not np.allclose(w7a.own_state(ta)["roll"], w8.own_state(ta)["roll"])


# --- the own ship ------------------------------------------------------------------------------

def test_sea_state_4_rolls_10_deg_significant_over_10_minutes() -> None:
    w = world(seed=3, own_ship={"heading_deg": 40, "speed_mps": 4.0}, sea={"sea_state": 4})
    st = w.own_state(T0 + np.arange(0, 600 * NS, NS // 10))
    assert significant(np.degrees(st["roll"])) == pytest.approx(10.0, rel=0.2)
    assert 2.0 <= significant(np.degrees(st["pitch"])) <= 5.0  # a few degrees
    assert significant(st["heave"]) == pytest.approx(1.0, rel=0.3)
    assert np.allclose(st["ned"][:, 2], -st["heave"])
    # irregular: the largest roll of ten minutes is well above the significant amplitude
    assert np.degrees(np.abs(st["roll"]).max()) > 12.0


def test_own_ship_heave_follows_the_sea_under_it() -> None:
    w = world(seed=5, own_ship={"heading_deg": 90, "speed_mps": 3.0},
              sea={"hs_m": 1.5, "tp_s": 9.0, "hull_length_m": 5.0})
    t = T0 + np.arange(0, 120 * NS, NS // 5)
    st = w.own_state(t)
    eta = np.array([w.scene(int(ti)).eta(*st["ned"][k, :2]) for k, ti in enumerate(t)])
    # long waves under a short hull: the hull rides them (a few percent less, in phase)
    assert np.corrcoef(eta, st["heave"])[0, 1] > 0.99
    assert np.std(st["heave"]) == pytest.approx(np.std(eta), rel=0.05)


def test_harbour_is_the_old_size_and_harbour_sea4_is_sea_state_4() -> None:
    t = np.arange(0, 600 * NS, NS // 10)
    hb = World(load_scenario("harbour"), T0)
    st = hb.own_state(T0 + t)
    assert significant(np.degrees(st["roll"])) == pytest.approx(2.0, rel=0.25)
    assert significant(np.degrees(st["pitch"])) == pytest.approx(1.0, rel=0.25)
    assert hb.sea is not None
    assert hb.sea.hs_from_components() == pytest.approx(0.3, rel=0.05)
    s4 = load_scenario("harbour_sea4")
    assert s4.sea is not None
    assert s4.sea.sea_state == 4
    assert s4.targets == hb.scenario.targets
    assert s4.devices == hb.scenario.devices
    st4 = World(s4, T0).own_state(T0 + t)
    assert significant(np.degrees(st4["roll"])) == pytest.approx(10.0, rel=0.2)


def test_regular_waves_add_exactly_to_the_sea() -> None:
    waves = {"roll_amp_deg": 8, "period_s": 6.667}
    t = T0 + np.arange(0, 30 * NS, NS // 20)
    both = world(seed=2, own_ship={"waves": waves}, sea={"sea_state": 3}).own_state(t)
    sea = world(seed=2, sea={"sea_state": 3}).own_state(t)
    regular = world(own_ship={"waves": waves}).own_state(t)
    assert np.allclose(both["roll"], sea["roll"] + regular["roll"], atol=1e-12)
    assert np.degrees(regular["roll"]).max() == pytest.approx(8.0, abs=0.01)


@pytest.mark.parametrize(("sea", "water", "path", "says"), [
    ({"sea_state": 4, "hs_m": 3.0}, {}, "sea", "outside sea state 4 (moderate: 1.25-2.5 m)"),
    ({"tp_s": 6.0}, {}, "sea", "give sea_state (0..9) or hs_m"),
    ({"sea_state": 10}, {}, "sea.sea_state", "less than or equal to 9"),
    ({"sea_state": 2}, {"wave_height_m": 0.5}, "<top>", "drop water.wave_height_m"),
])
def test_bad_sea_sections_say_what_is_wrong(sea: dict, water: dict, path: str,
                                            says: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_scenario({"origin": {"lat": 1, "lon": 2}, "sea": sea, "water": water})
    assert [p.path for p in err.value.problems] == [path], err.value
    assert says in str(err.value)


# --- the surface the LiDARs hit ------------------------------------------------------------------

@pytest.mark.parametrize("sea", [{"sea_state": 4}, {"hs_m": 0.3, "tp_s": 2.8}])
def test_water_hits_lie_on_the_surface_for_rays_steeper_than_10_deg(sea: dict) -> None:
    w = world(seed=9, sea=sea)
    scene = w.scene(T0 + 40 * NS)
    rng = np.random.default_rng(4)
    n = 40_000
    el = np.radians(rng.uniform(10.0, 60.0, n))
    az = rng.uniform(0.0, 2 * math.pi, n)
    d = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    o = np.array([3.0, -2.0, -2.5]) + rng.normal(0.0, 0.3, (n, 3))
    dt = rng.uniform(0.0, 0.1, n)
    hits = cast(o, d, scene, dt)
    assert np.all(hits.label == WATER)
    p = o + hits.range[:, None] * d
    assert np.max(np.abs(p[:, 2] + scene.eta(p[:, 0], p[:, 1], dt))) < 0.05
    # the mean-level answer would be off by the waves themselves
    flat = o - (o[:, 2] / d[:, 2])[:, None] * d
    assert np.percentile(np.abs(scene.eta(flat[:, 0], flat[:, 1], dt)), 90) > 0.05


def test_grazing_rays_still_meet_the_sea_near_the_mean_level() -> None:
    scene = world(seed=1, sea={"sea_state": 4}).scene(T0)
    el = np.radians(np.linspace(0.5, 4.0, 200))
    d = np.column_stack([np.cos(el), np.zeros(200), np.sin(el)])
    t = ray_water(np.tile([0.0, 0.0, -2.5], (200, 1)), d, scene)
    assert np.all(np.isfinite(t))
    depth = -2.5 + t * d[:, 2]
    assert np.all(np.abs(depth) < float(np.sum(scene.wave_amp)))


# --- targets bob -------------------------------------------------------------------------------

def test_buoys_ride_the_sea_hulls_less_and_the_quay_not_at_all() -> None:
    targets = [
        {"id": "b", "class": "buoy", "position": {"north": 30, "east": 10}},
        {"id": "s", "class": "ship", "position": {"north": -40, "east": 25}, "speed_mps": 3},
        {"id": "q", "class": "quay", "position": {"north": 0, "east": -60}}]
    w = world(seed=6, sea={"sea_state": 4}, targets=targets)
    ts = T0 + np.arange(0, 120 * NS, NS // 4)
    heave = np.array([w.target_heave(int(t))[0] for t in ts])
    eta_b = np.array([w.scene(int(t)).eta(30.0, 10.0) for t in ts])
    assert np.allclose(heave[:, 0], eta_b, atol=1e-9)
    assert 0.2 * np.std(heave[:, 0]) < np.std(heave[:, 1]) < 0.8 * np.std(heave[:, 0])
    assert np.all(heave[:, 2] == 0.0)
    # the solids move with it, and the truth says by how much (centre still the waterline)
    t = int(ts[17])
    calm = world(targets=targets)
    dz = w.scene(t).cylinders[0, 2] - calm.scene(t).cylinders[0, 2]
    assert dz == pytest.approx(-heave[17, 0])
    rec = w.truth_records(t)
    assert rec[0]["heave_m"] == pytest.approx(heave[17, 0])
    assert rec[2]["heave_m"] == 0.0
    assert [r["north_m"] for r in rec] == [r["north_m"] for r in calm.truth_records(t)]
    # the heave rate the ray caster uses is the derivative of the heave
    h1, rate = w.target_heave(t)
    h2, _ = w.target_heave(t + NS // 1000)
    assert rate == pytest.approx((h2 - h1) * 1000, abs=2e-3)


# --- the LiDAR sees the world from the moving platform at each firing --------------------------

def _distance_to_solids(scene, ned: np.ndarray, lab: np.ndarray, t: np.ndarray) -> np.ndarray:
    """|signed distance| from each point to its target's nearest solid, moved (3-D) to the
    point's own time."""
    dt = (t - scene.t_ref_ns) / 1e9
    best = np.full(len(ned), np.inf)
    for row in scene.boxes:
        p = ned - row[:3] - dt[:, None] * row[[7, 8, 10]]
        c, s = np.cos(row[6]), np.sin(row[6])
        loc = np.column_stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1], p[:, 2]])
        q = np.abs(loc) - row[3:6]
        sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        best = np.where(lab == row[9], np.minimum(best, np.abs(sdf)), best)
    for row in scene.cylinders:
        p = ned - row[:3] - dt[:, None] * row[[5, 6, 8]]
        q = np.column_stack([np.hypot(p[:, 0], p[:, 1]) - row[4], np.abs(p[:, 2]) - row[3]])
        sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        best = np.where(lab == row[7], np.minimum(best, np.abs(sdf)), best)
    return best


def test_lidar_points_land_on_static_and_bobbing_targets_under_sea_state_4() -> None:
    world_kw = {
        "seed": 4, "sea": {"sea_state": 4},
        "own_ship": {"heading_deg": 10, "speed_mps": 4.0, "turn_rate_deg_s": 1.5},
        "water": {"return_probability": 0.0},
        "targets": [
            {"id": "q", "class": "quay", "position": {"range": 35, "bearing_deg": 60},
             "course_deg": 150},
            {"id": "b", "class": "buoy", "position": {"range": 18, "bearing_deg": 320}}]}
    mount = Mount(x=2.0, z=-2.5, yaw=5.0)
    # a point-sized beam: the footprint puts returns up to R * divergence / 2 off the
    # nominal ray (3 cm at 35 m), which is not what this test measures
    dev = make(world_kw, mount, range_noise_m=0.0, beam_divergence_deg=0.0)
    f = dev.render_frame(2)
    d = decode(f.packets, dev.elevation, dev.azimuth_offset)
    valid = d["raw"].reshape(-1, 32) > 0
    lab = f.label[valid]
    assert (lab == 0).sum() > 100
    assert (lab == 1).sum() > 20
    h = d["xyz"].reshape(-1, 32, 3)[valid]  # Hesai (x right, y forward, z up)
    body = np.column_stack([h[:, 1], h[:, 0], -h[:, 2]]) @ mount.rotation().T
    body += mount.translation()
    t = d["t"].reshape(-1, 32)[valid]
    st = dev.world.own_state(t)
    ned = np.einsum("nij,nj->ni", attitude_matrix(st["heading"], st["pitch"], st["roll"]),
                    body) + st["ned"]
    dist = _distance_to_solids(dev.world.scene(int(f.firing_ns[0])), ned, lab, t)
    assert np.max(dist[lab == 0]) < 0.02
    assert np.max(dist[lab == 1]) < 0.02
    # the same points placed with one pose for the whole frame miss by decimetres
    one = dev.world.own_state(np.full_like(t, t.min()))
    ned1 = np.einsum("nij,nj->ni", attitude_matrix(one["heading"], one["pitch"], one["roll"]),
                     body) + one["ned"]
    far = _distance_to_solids(dev.world.scene(int(f.firing_ns[0])), ned1, lab, t)
    assert np.max(far[lab == 0]) > 0.1
