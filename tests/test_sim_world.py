"""Scenario world: geodesy, kinematics, truth, ray casting, the sim clock, the runner."""

from __future__ import annotations

import argparse
import asyncio
import json
import math

import numpy as np
import pytest

from edge.errors import ConfigError
from edge.plugins import Catalog, build_registry
from simulators import plugin
from simulators.clock import NS, SimClock
from simulators.raycast import NO_HIT, WATER, Scene, cast, ray_box, ray_vcylinder
from simulators.runner import device_specs, load_scenario, parse_scenario, run_scenario
from simulators.world import LocalFrame, World

T0 = 1_750_000_000 * NS


def catalog() -> Catalog:
    cat: Catalog = Catalog("simulator")
    plugin.edge_register_simulators(cat)
    return cat


def world(**kw: object) -> World:
    data = {"origin": {"lat": 63.44, "lon": 10.40}, **kw}
    return World(parse_scenario(data), T0)


# --- geodesy ---------------------------------------------------------------------------------

def test_ned_geodetic_round_trip_to_millimetres() -> None:
    frame = LocalFrame(63.44, 10.40, 12.0)
    rng = np.random.default_rng(1)
    ned = rng.uniform(-5000, 5000, (200, 3)) * [1, 1, 0.01]
    lat, lon, h = frame.ned_to_geodetic(ned)
    back = frame.geodetic_to_ned(lat, lon, h)
    assert np.max(np.abs(back - ned)) < 1e-3


def test_geodetic_matches_pymap3d() -> None:
    pymap3d = pytest.importorskip("pymap3d")
    frame = LocalFrame(-33.9, 151.2, 0.0)
    for n, e, d in [(1000.0, 0.0, 0.0), (-2500.0, 3000.0, 1.5), (10.0, -4000.0, -3.0)]:
        lat, lon, h = frame.ned_to_geodetic([n, e, d])
        rlat, rlon, rh = pymap3d.ned2geodetic(n, e, d, -33.9, 151.2, 0.0)
        ref = frame.geodetic_to_ned(rlat, rlon, rh)
        assert np.allclose(frame.geodetic_to_ned(lat, lon, h), ref, atol=0.01)
        assert abs(float(lat) - rlat) < 1e-7
        assert abs(float(lon) - rlon) < 1e-7


# --- kinematics and truth ----------------------------------------------------------------------

def test_target_moving_north_is_20_m_further_after_10_s() -> None:
    w = world(targets=[{"id": "a", "class": "motor_boat", "position": {"north": 5, "east": 7},
                        "course_deg": 0, "speed_mps": 2.0}])
    r0, r1 = w.truth_records(T0)[0], w.truth_records(T0 + 10 * NS)[0]
    assert r1["north_m"] - r0["north_m"] == pytest.approx(20.0, abs=1e-9)
    assert r1["east_m"] == pytest.approx(7.0)
    ned = w.frame.geodetic_to_ned(r1["lat"], r1["lon"], 0.0)
    assert ned[0] == pytest.approx(25.0, abs=1e-3)
    assert ned[1] == pytest.approx(7.0, abs=1e-3)
    assert r1["class"] == "motor_boat"
    assert r1["id"] == "a"
    assert r1["t_ns"] == T0 + 10 * NS


def test_range_bearing_and_relative_truth() -> None:
    w = world(own_ship={"heading_deg": 90, "speed_mps": 3.0},
              targets=[{"id": "b", "class": "buoy", "position": {"range": 50, "bearing_deg": 30}}])
    r = w.truth_records(T0)[0]
    assert r["range_m"] == pytest.approx(50.0)
    assert r["bearing_deg"] == pytest.approx(30.0)
    later = w.truth_records(T0 + 4 * NS)[0]  # we moved 12 m east, the buoy did not move
    assert later["east_m"] == pytest.approx(r["east_m"] - 12.0)
    assert later["t"].endswith("Z")
    assert later["t"].startswith("2025-06-15T")


def test_own_pose_starts_at_the_origin_and_follows_the_track() -> None:
    w = world(own_ship={"heading_deg": 45, "speed_mps": 2.0})
    p0, p1 = w.own_pose(T0), w.own_pose(T0 + 100 * NS)
    assert (p0.lat, p0.lon) == (pytest.approx(63.44, abs=1e-12), pytest.approx(10.40, abs=1e-12))
    ned = w.frame.geodetic_to_ned(p1.lat, p1.lon, p1.alt)
    assert ned[:2] == pytest.approx([200 / math.sqrt(2)] * 2, abs=1e-3)
    assert math.degrees(p1.heading_rad) == pytest.approx(45.0)
    assert p1.sog_mps == 2.0


def test_turning_own_ship_closes_a_circle() -> None:
    w = world(own_ship={"heading_deg": 0, "speed_mps": 2.0, "turn_rate_deg_s": 3.0})
    st = w.own_state(np.array([T0, T0 + 120 * NS, T0 + 60 * NS]))  # 360 deg takes 120 s
    assert np.allclose(st["ned"][1], st["ned"][0], atol=1e-6)
    diameter = 2 * 2.0 / math.radians(3.0)
    assert np.hypot(*st["ned"][2][:2]) == pytest.approx(diameter)
    assert st["heading"][2] == pytest.approx(math.pi)


def test_waves_move_roll_pitch_heave() -> None:
    w = world(own_ship={"waves": {"roll_amp_deg": 5, "pitch_amp_deg": 2, "heave_amp_m": 0.5,
                                  "period_s": 4}})
    st = w.own_state(T0 + np.arange(0, 4 * NS, NS // 20))
    assert np.degrees(st["roll"]).max() == pytest.approx(5.0, abs=0.05)
    assert np.degrees(st["pitch"]).min() == pytest.approx(-2.0, abs=0.05)
    assert np.allclose(st["ned"][:, 2], -st["heave"])


# --- scenario validation -----------------------------------------------------------------------

@pytest.mark.parametrize(("data", "path"), [
    ({"origin": {"lat": 1, "lon": 2}, "own_ship": {"heding_deg": 3}}, "own_ship.heding_deg"),
    ({"origin": {"lat": 1}}, "origin.lon"),
    ({"origin": {"lat": 1, "lon": 2}, "targets": [
        {"id": "q", "class": "quay", "position": {"north": 1, "east": 2}, "speed_mps": 1}]},
     "targets.0"),
    ({"origin": {"lat": 1, "lon": 2}, "targets": [
        {"id": "x", "class": "submarine", "position": {"north": 1, "east": 2}}]},
     "targets.0.class"),
    ({"origin": {"lat": 1, "lon": 2}, "spray": {"intensity": [9, 2]}}, "spray.intensity"),
    ({"origin": {"lat": 1, "lon": 2}, "water": {"intensity": [1, 300]}}, "water.intensity"),
])
def test_bad_scenarios_name_the_key(data: dict, path: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_scenario(data)
    assert any(p.path.startswith(path) for p in err.value.problems), err.value


def test_device_options_are_validated_against_the_catalog() -> None:
    sc = parse_scenario({"origin": {"lat": 1, "lon": 2}, "devices": [
        {"sim": "hesai_xt32", "rpm": 900}, {"sim": "nmea_gnss", "rate_hz": 50},
        {"sim": "sonar"}]})
    with pytest.raises(ConfigError) as err:
        device_specs(sc, catalog())
    paths = {p.path for p in err.value.problems}
    assert {"devices.0.rpm", "devices.1.rate_hz", "devices.2.sim"} <= paths


def test_builtin_harbour_scenario() -> None:
    sc = load_scenario("harbour")
    specs = device_specs(sc, build_registry().simulators)
    assert [(s.sim, s.target) for s in specs] == [("hesai_xt32", "127.0.0.1:2368"),
                                                  ("nmea_gnss", "127.0.0.1:10111"),
                                                  ("camera", None),
                                                  ("camera", None),  # thermal_bow
                                                  ("ais_transponder", "127.0.0.1:10113"),
                                                  ("mavlink_autopilot", "127.0.0.1:14555"),
                                                  ("camera", None)]  # stereo_bow
    assert specs[2].options.listen == "127.0.0.1:18080"  # type: ignore[attr-defined]
    assert specs[3].options.mode == "thermal16"  # type: ignore[attr-defined]
    assert specs[0].mount.x == 2.0
    assert specs[0].mount.z == -2.5
    recs = World(sc, T0).truth_records(T0)
    assert len(recs) >= 5
    assert all(20 <= r["range_m"] <= 150 for r in recs)
    assert {"buoy", "motor_boat", "sailing_boat", "ship", "quay"} <= {r["class"] for r in recs}


# --- ray casting -------------------------------------------------------------------------------

def test_ray_box_face_distance_exact() -> None:
    o = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    t, cos_inc = ray_box(o, d, centre=[12.0, 0.0, 0.0], half=[2.0, 1.0, 1.0])
    assert t[0] == pytest.approx(10.0)
    assert cos_inc[0] == pytest.approx(1.0)
    assert np.isinf(t[1])
    assert np.isinf(t[2])
    # yawed 90 deg: the box's half width now lies along north
    t, _ = ray_box(o[:1], d[:1], centre=[12.0, 0.0, 0.0], half=[2.0, 1.0, 1.0],
                   yaw=math.pi / 2)
    assert t[0] == pytest.approx(11.0)


def test_ray_cylinder() -> None:
    o = np.zeros((2, 3))
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    t, cos_inc = ray_vcylinder(o, d, centre=[20.0, 0.0, 0.0], half_height=2.0, radius=0.5)
    assert t[0] == pytest.approx(19.5)
    assert cos_inc[0] == pytest.approx(1.0)
    assert np.isinf(t[1])
    down = np.array([[0.0, 0.0, 1.0]])
    t, _ = ray_vcylinder(np.array([[20.0, 0.2, -10.0]]), down, [20.0, 0.0, 0.0], 2.0, 0.5)
    assert t[0] == pytest.approx(8.0)  # the top cap at d = -2


def test_water_plane_at_minus_10_deg_from_2_5_m() -> None:
    e = math.radians(10.0)
    d = np.array([[math.cos(e), 0.0, math.sin(e)], [1.0, 0.0, 0.0]])
    hits = cast([0.0, 0.0, -2.5], d, Scene.build())
    assert hits.label[0] == WATER
    assert hits.label[1] == NO_HIT
    assert hits.range[0] * math.cos(e) == pytest.approx(2.5 / math.tan(e))


def test_moving_target_is_hit_where_it_is_at_the_ray_time() -> None:
    box = [[30.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 2.0, 0.0, 0]]  # moves north at 2 m/s
    hits = cast(np.zeros(3), np.tile([1.0, 0.0, 0.0], (2, 1)), Scene.build(box),
                dt=np.array([0.0, 5.0]))
    assert hits.range == pytest.approx([29.0, 39.0])
    assert list(hits.label) == [0, 0]


def test_culling_does_not_change_the_answer() -> None:
    w = world(targets=[
        {"id": "s", "class": "ship", "position": {"range": 60, "bearing_deg": 10},
         "course_deg": 100, "speed_mps": 6},
        {"id": "y", "class": "sailing_boat", "position": {"range": 25, "bearing_deg": 60},
         "course_deg": 45, "speed_mps": 9},
        {"id": "b", "class": "buoy", "position": {"range": 12, "bearing_deg": 170}}])
    scene = w.scene(T0)
    rng = np.random.default_rng(3)
    n = 20000
    d = rng.normal(size=(n, 3)) * [1, 1, 0.2]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.array([0.0, 0.0, -2.5]) + rng.uniform(-1.5, 1.5, (n, 3)) * [1, 1, 0.1]
    dt = rng.uniform(0.0, 0.5, n)  # targets move up to 4.5 m while the rays are cast
    hits = cast(o, d, scene, dt)
    brute = np.full(n, np.inf)
    brute_label = np.full(n, -1)
    solids = [(row, row[7:9], int(row[9]), ray_box, (row[:3], row[3:6], row[6]))
              for row in scene.boxes]
    solids += [(row, row[5:7], int(row[7]), ray_vcylinder, (row[:3], row[3], row[4]))
               for row in scene.cylinders]
    for _row, vel, lab, fn, args in solids:
        shifted = o - dt[:, None] * [vel[0], vel[1], 0.0]
        t = fn(shifted, d, *args)[0]
        brute_label = np.where(t < brute, lab, brute_label)
        brute = np.minimum(brute, t)
    tgt = hits.label >= 0
    assert tgt.sum() > 500
    assert np.allclose(hits.range[tgt], brute[tgt])
    # every brute-force hit nearer than the sea is found, with its target label
    nearer = brute < np.where(hits.label == WATER, hits.range, np.inf)
    assert np.array_equal(nearer, tgt)
    assert np.array_equal(hits.label[tgt], brute_label[tgt])


# --- clock and runner --------------------------------------------------------------------------

def test_fast_clock_wakes_tasks_in_time_order() -> None:
    clock = SimClock(T0, speed=0)
    log: list[tuple[str, int]] = []

    async def ticker(name: str, period_ms: int, n: int) -> None:
        for k in range(1, n + 1):
            await clock.sleep_until(T0 + k * period_ms * 1_000_000)
            log.append((name, clock.now_ns()))

    async def main() -> None:
        await asyncio.gather(ticker("a", 30, 10), ticker("b", 70, 4))

    asyncio.run(main())
    times = [t for _, t in log]
    assert times == sorted(times)
    assert len(log) == 14
    assert log[-1] == ("a", T0 + 300_000_000)


def test_scaled_clock_runs_faster_than_wall_time() -> None:
    clock = SimClock(T0, speed=50.0)

    async def main() -> int:
        await clock.sleep_until(T0 + NS // 2)
        return clock.now_ns()

    assert asyncio.run(main()) >= T0 + NS // 2
    with pytest.raises(ValueError, match="speed"):
        SimClock(T0, speed=-1)


def test_run_scenario_writes_truth_and_stops(tmp_path) -> None:
    sc = parse_scenario({
        "origin": {"lat": 63.44, "lon": 10.4}, "spray": {"points_per_frame": 0},
        "targets": [{"id": "b", "class": "buoy", "position": {"north": 20, "east": 0}}],
        "devices": [{"sim": "nmea_gnss", "target": "127.0.0.1:9", "rate_hz": 10}]})
    truth = tmp_path / "truth.jsonl"
    status = asyncio.run(run_scenario(sc, catalog(), speed=0, duration_s=2.0, truth_path=truth,
                                      start_ns=T0, truth_rate_hz=5))
    assert status["sim_time_s"] == pytest.approx(2.0)
    assert status["devices"]["nmea_gnss#0"]["epochs"] == 20
    recs = [json.loads(line) for line in truth.read_text().splitlines()]
    assert len(recs) == 11
    assert {r["id"] for r in recs} == {"b"}
    assert recs[1]["t_ns"] - recs[0]["t_ns"] == NS // 5


def test_simulate_command(tmp_path, udp_port: int) -> None:
    scen = tmp_path / "s.yaml"
    scen.write_text(
        "origin: {lat: 63.44, lon: 10.4}\n"
        f"devices: [{{sim: nmea_gnss, target: '127.0.0.1:{udp_port}'}}]\n")
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    handler = plugin.add_simulate_command(sub)
    truth = tmp_path / "t.jsonl"
    args = parser.parse_args(["simulate", str(scen), "--speed", "0", "--seconds", "1",
                              "--truth", str(truth)])
    assert handler(args) == 0
    assert truth.exists()
    bad = tmp_path / "bad.yaml"
    bad.write_text("origin: {lat: 63.44, lon: 10.4}\nwhater: {}\n")
    assert handler(parser.parse_args(["simulate", str(bad)])) == 2
