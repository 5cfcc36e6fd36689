"""Manoeuvring targets: coordinated-turn arcs and speed changes in closed form, the same
course and speed in the truth, the ray-cast solids and the AIS reports; bad plans refused."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest

import simulators.ais_transponder as ais_sim
from drivers.ais import AisDecoder
from edge.errors import ConfigError
from edge.plugins import build_registry
from simulators.raycast import cast
from simulators.runner import Simulation, parse_scenario
from simulators.world import World

NS = 1_000_000_000
T0 = 1_750_000_000 * NS
ORIGIN = {"lat": 63.44, "lon": 10.40}

TURN = {"id": "turn", "class": "motor_boat", "position": {"north": 100.0, "east": -20.0},
        "course_deg": 30.0, "speed_mps": 5.0,
        "manoeuvres": [{"at_s": 10, "turn_rate_deg_s": 6, "duration_s": 15},
                       {"at_s": 30, "speed_mps": 2.0, "accel_mps2": 0.5}]}
STRAIGHT = {"id": "straight", "class": "sailing_boat", "position": {"north": 40.0, "east": 35.0},
            "course_deg": 250.0, "speed_mps": 3.0}


def world(*targets: dict[str, Any], **kw: Any) -> World:
    return World(parse_scenario({"origin": ORIGIN, "targets": list(targets), **kw}), T0)


def at(*seconds: float) -> np.ndarray:
    return T0 + np.round(np.array(seconds) * NS).astype(np.int64)


def test_a_turn_is_an_arc_of_radius_v_over_omega_ending_where_the_closed_form_says() -> None:
    w = world(TURN)
    v, omega, c0 = 5.0, math.radians(6.0), math.radians(30.0)
    start = np.array([100.0, -20.0]) + 50.0 * np.array([math.cos(c0), math.sin(c0)])
    r = v / omega
    centre = start + r * np.array([-math.sin(c0), math.cos(c0)])  # to starboard
    during = w.target_ned(at(*np.linspace(10.0, 25.0, 31)))[:, 0]
    assert np.allclose(np.hypot(*(during - centre).T), r, atol=1e-9)
    c1 = c0 + math.radians(90.0)
    end = centre + r * np.array([math.sin(c1), -math.cos(c1)])
    assert np.allclose(w.target_ned(at(25.0))[0, 0], end, atol=1e-9)
    assert w.target_course_deg(at(25.0))[0, 0] == pytest.approx(120.0)
    assert np.degrees(w.target_course(at(17.5))[0, 0]) == pytest.approx(75.0)
    assert w.target_turn_rate(at(17.5))[0, 0] == pytest.approx(omega)
    assert w.target_turn_rate(at(26.0))[0, 0] == 0.0
    # straight on at 120 deg, then slowing 5 -> 2 m/s at 0.5 m/s^2: 6 s and 21 m
    c = np.array([math.cos(c1), math.sin(c1)])
    assert np.allclose(w.target_ned(at(30.0))[0, 0], end + 25.0 * c)
    assert w.target_speed(at(33.0))[0, 0] == pytest.approx(3.5)
    assert np.allclose(w.target_ned(at(36.0))[0, 0], end + (25.0 + 21.0) * c)
    assert np.allclose(w.target_ned(at(46.0))[0, 0], end + (25.0 + 21.0 + 20.0) * c)
    assert np.allclose(w.target_velocity(at(46.0))[0, 0], 2.0 * c)


def test_the_velocity_is_the_derivative_of_the_position() -> None:
    w = world(TURN)
    t = np.linspace(-5.0, 50.0, 55001)
    pos = w.target_ned(at(*t))[:, 0]
    vel = w.target_velocity(at(*t))[:, 0]
    integral = pos[0] + np.concatenate([np.zeros((1, 2)), np.cumsum(
        0.5 * (vel[1:] + vel[:-1]) * np.diff(t)[:, None], axis=0)])
    assert np.max(np.abs(integral - pos)) < 1e-4
    speed = np.hypot(*vel.T)
    assert np.allclose(speed, w.target_speed(at(*t))[:, 0])
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    d = (heading - w.target_course(at(*t))[:, 0] + math.pi) % (2 * math.pi) - math.pi
    assert np.max(np.abs(d)) < 1e-9


def test_a_target_without_manoeuvres_is_exactly_the_constant_velocity_formula() -> None:
    ts = at(-3.0, 0.0, 0.05, 12.3456789, 40.0)
    t = (ts - T0) / NS
    c = math.radians(250.0)
    vel = 3.0 * np.array([np.cos(c), np.sin(c)])
    for w in (world(STRAIGHT), world(TURN, STRAIGHT)):  # alone, and beside a manoeuvre
        i = len(w.targets) - 1
        assert np.array_equal(w.target_ned(ts)[:, i], np.array([40.0, 35.0]) + vel * t[:, None])
        assert np.array_equal(w.target_velocity(ts)[:, i], np.broadcast_to(vel, (5, 2)))
        assert np.all(w.target_course_deg(ts)[:, i] == 250.0)
        assert np.all(w.target_speed(ts)[:, i] == 3.0)
        rec = w.truth_records(int(ts[3]))[i]
        assert (rec["course_deg"], rec["speed_mps"]) == (250.0, 3.0)
    # and before its first manoeuvre a manoeuvring target is where it would be without one
    plain = world({**TURN, "manoeuvres": []})
    assert np.array_equal(world(TURN).target_ned(at(-2.0, 9.99)), plain.target_ned(at(-2.0, 9.99)))


def test_truth_and_the_ray_cast_hull_follow_the_instant_course() -> None:
    w = world(TURN)
    t = int(at(17.5)[0])
    rec = w.truth_records(t)[0]
    assert rec["course_deg"] == pytest.approx(75.0)
    assert rec["speed_mps"] == pytest.approx(5.0)
    scene = w.scene(t)
    hull = scene.boxes[0]
    assert hull[6] == pytest.approx(math.radians(75.0))
    assert np.allclose(hull[7:9], w.target_velocity(t)[0])
    # the superstructure (0.8 m aft of the centre) moves with the hull plus the turn
    top = scene.boxes[1]
    c, omega = math.radians(75.0), math.radians(6.0)
    r = top[:2] - w.target_ned(t)[0]
    assert np.allclose(r, -0.8 * np.array([math.cos(c), math.sin(c)]))
    assert np.allclose(top[7:9], w.target_velocity(t)[0] + omega * np.array([-r[1], r[0]]))
    # rays from the own ship hit the hull on its rectangle turned to 75 deg, not to 30 deg
    own = np.array([0.0, 0.0, -2.5])
    centre = w.target_ned(t)[0]
    aim = np.array([centre[0], centre[1], -0.3]) - own
    az = math.atan2(aim[1], aim[0]) + np.linspace(-0.08, 0.08, 400)
    el = math.atan2(-aim[2], math.hypot(aim[0], aim[1]))
    d = np.stack([np.cos(az) * math.cos(el), np.sin(az) * math.cos(el),
                  np.full_like(az, -math.sin(el))], axis=-1)
    hits = cast(own, d, scene)
    ok = hits.label == 0
    assert ok.sum() > 50
    p = own + d[ok] * hits.range[ok, None] - np.array([centre[0], centre[1], 0.0])
    for course, inside in ((75.0, True), (30.0, False)):
        cc, sc = math.cos(math.radians(course)), math.sin(math.radians(course))
        x, y = cc * p[:, 0] + sc * p[:, 1], -sc * p[:, 0] + cc * p[:, 1]
        on = (np.abs(x) <= 4.0 + 1e-6) & (np.abs(y) <= 1.5 + 1e-6)
        assert on.all() == inside


class _Recorder:
    """Stands in for the AIS simulator's UDP sender."""

    sent: list[tuple[int, bytes]] = []
    clock: Any = None

    def __init__(self, address: Any, counters: Any, source_port: int = 0) -> None:
        pass

    async def open(self) -> None:
        pass

    def send(self, datagrams: Any) -> None:
        _Recorder.sent += [(_Recorder.clock.now_ns(), d) for d in datagrams]

    def close(self) -> None:
        pass


def test_ais_reports_the_instant_course_speed_and_reports_faster_in_the_turn(monkeypatch):
    data = {"seed": 5, "origin": ORIGIN, "targets": [
        {**TURN, "ais": {"mmsi": 257000011, "class": "A"}}],
        "devices": [{"name": "ais", "sim": "ais_transponder", "target": "127.0.0.1:9",
                     "first_report_within_s": 1.0, "slot_jitter_s": 0.2}]}
    sim = Simulation(parse_scenario(data), build_registry(load_entry_points=False).simulators,
                     speed=0.0, start_ns=T0)
    _Recorder.sent, _Recorder.clock = [], sim.clock
    monkeypatch.setattr(ais_sim, "UdpSender", _Recorder)
    asyncio.run(sim.run(duration_s=50.0))
    dec = AisDecoder("ais", max_latency_s=10.0)
    got: list[tuple[int, Any]] = []
    dec.on_decoded = lambda msg, sentences, rx: got.append((rx, msg))
    for t, d in _Recorder.sent:
        dec.feed("nmea", d, t)
    w = World(sim.scenario, T0)
    reports = [(rx, m) for rx, m in got if int(m.msg_type) == 1]
    fixes = []
    for rx, m in reports:
        fix = rx - rx % NS - ((rx // NS) % 60 - int(m.second)) % 60 * NS
        fixes.append(fix)
        course, speed = w.target_course_deg(fix)[0] % 360.0, w.target_speed(fix)[0]
        assert abs((float(m.course) - course + 180.0) % 360.0 - 180.0) < 5.0  # 1 deg noise
        assert float(m.speed) / ais_sim.KNOTS_PER_MPS == pytest.approx(speed, abs=0.3)
        assert int(m.heading) == round(course) % 360
        turning = w.target_turn_rate(fix)[0] != 0
        assert (float(m.turn) > 300.0) if turning else float(m.turn) == 0.0  # 360 deg/min
    s = (np.array(fixes) - T0) / NS
    in_turn = np.diff(s)[(s[:-1] > 10.0) & (s[:-1] < 21.0)]
    assert len(in_turn) >= 2
    assert np.all(in_turn <= 4.5)  # 3 1/3 s while changing course
    assert np.all(np.diff(s)[s[:-1] > 26.0] >= 9.0)  # 10 s on a straight course again


@pytest.mark.parametrize(("target", "path", "words"), [
    ({**TURN, "manoeuvres": [{"at_s": 5, "turn_rate_deg_s": 5, "speed_mps": 2}]},
     "targets.0.manoeuvres.0", "exactly one of turn_rate_deg_s and speed_mps"),
    ({**TURN, "manoeuvres": [{"at_s": 5, "turn_rate_deg_s": 5}]},
     "targets.0.manoeuvres.0", "duration_s"),
    ({**TURN, "manoeuvres": [{"at_s": 5, "turn_rate_deg_s": 25, "duration_s": 3}]},
     "targets.0.manoeuvres.0.turn_rate_deg_s", "less than or equal to 20"),
    ({**TURN, "manoeuvres": [{"at_s": 5, "speed_mps": 2, "accel_mps2": 0}]},
     "targets.0.manoeuvres.0.accel_mps2", "greater than 0"),
    ({**TURN, "manoeuvres": [{"at_s": 5, "turn_deg": 90}]},
     "targets.0.manoeuvres.0.turn_deg", "no such key"),
    ({**TURN, "manoeuvres": [{"at_s": 10, "turn_rate_deg_s": 6, "duration_s": 15},
                             {"at_s": 20, "speed_mps": 2}]},
     "targets.0.manoeuvres", "manoeuvres[1].at_s"),
    ({**TURN, "manoeuvres": [{"at_s": 10, "speed_mps": 5}]},
     "targets.0.manoeuvres", "manoeuvres[0].speed_mps"),
    ({"id": "q", "class": "quay", "position": {"north": 1, "east": 2},
      "manoeuvres": [{"at_s": 1, "turn_rate_deg_s": 2, "duration_s": 3}]},
     "targets.0", "a quay does not manoeuvre"),
])
def test_bad_plans_are_refused_naming_the_key(target: dict, path: str, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_scenario({"origin": ORIGIN, "targets": [target]})
    assert any(p.path == path and words in str(p) for p in err.value.problems), err.value
