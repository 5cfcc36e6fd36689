"""The simulated AIS receiver: ITU-R M.1371 reporting intervals by class and speed, static
reports (type 5 in two parts, type 24 A and B), positions at the named UTC second within the
GNSS noise of the truth, decoded by the real driver's decoder; the fault options."""

from __future__ import annotations

import asyncio
import math
from collections import defaultdict
from typing import Any

import numpy as np
import pytest

import simulators.ais_transponder as ais_sim
from drivers.ais import AisDecoder
from edge.geo import range_bearing
from edge.plugins import build_registry
from simulators.runner import Simulation, parse_scenario
from simulators.world import World

NS = 1_000_000_000
START = 1_750_000_020 * NS

SCENARIO = {
    "seed": 3, "origin": {"lat": 63.44, "lon": 10.40},
    "own_ship": {"heading_deg": 90.0, "speed_mps": 2.0},
    "targets": [
        {"id": "fast_a", "class": "motor_boat", "position": {"range": 80, "bearing_deg": 40},
         "course_deg": 180.0, "speed_mps": 4.0,
         "ais": {"mmsi": 257000001, "name": "FAST A", "class": "A"}},
        {"id": "still_a", "class": "ship", "position": {"range": 150, "bearing_deg": 60},
         "ais": {"mmsi": 257000002, "name": "STILL A", "antenna_x": -20.0}},
        {"id": "moving_b", "class": "sailing_boat",
         "position": {"range": 90, "bearing_deg": 100}, "course_deg": 70.0, "speed_mps": 2.0,
         "ais": {"mmsi": 257000003, "name": "MOVING B", "class": "B"}},
        {"id": "buoy", "class": "buoy", "position": {"range": 30, "bearing_deg": 125}},
    ],
    "devices": [{"name": "ais", "sim": "ais_transponder", "target": "127.0.0.1:9"}],
}


class _Recorder:
    """Stands in for the UDP sender: every datagram with the sim time it left."""

    sent: list[tuple[int, bytes]] = []
    clock: Any = None

    def __init__(self, address: Any, counters: Any, source_port: int = 0) -> None:
        pass

    async def open(self) -> None:
        pass

    def send(self, datagrams: Any) -> None:
        for d in datagrams:
            _Recorder.sent.append((_Recorder.clock.now_ns(), d))

    def close(self) -> None:
        pass


def _run(monkeypatch: pytest.MonkeyPatch, seconds: float, **options: Any
         ) -> tuple[Simulation, list[tuple[int, bytes]]]:
    data = {**SCENARIO, "devices": [{**SCENARIO["devices"][0], **options}]}
    sim = Simulation(parse_scenario(data), build_registry(load_entry_points=False).simulators,
                     speed=0.0, start_ns=START)
    _Recorder.sent, _Recorder.clock = [], sim.clock
    monkeypatch.setattr(ais_sim, "UdpSender", _Recorder)
    asyncio.run(sim.run(duration_s=seconds))
    return sim, list(_Recorder.sent)


def _decode(sent: list[tuple[int, bytes]]) -> tuple[AisDecoder, list[tuple[int, Any]]]:
    dec = AisDecoder("ais", max_latency_s=10.0)
    got: list[tuple[int, Any]] = []
    dec.on_decoded = lambda msg, sentences, rx: got.append((rx, msg))
    for t, data in sent:
        dec.feed("nmea", data, t)
    return dec, got


def test_reporting_intervals_static_reports_and_positions(monkeypatch):
    sim, sent = _run(monkeypatch, 400.0, position_noise_m=3.0, slot_jitter_s=0.5)
    dec, got = _decode(sent)
    times: dict[int, list[int]] = defaultdict(list)
    for rx, msg in got:
        if int(msg.msg_type) in (1, 18):
            times[int(msg.mmsi)].append(rx)
    gaps = {m: np.diff(np.array(t)) / NS for m, t in times.items()}
    # class A at 7.8 kn: 10 s; class A still: 3 min; class B at 3.9 kn: 30 s (+ slot jitter)
    for mmsi, nominal in ((257000001, 10.0), (257000002, 180.0), (257000003, 30.0)):
        assert len(gaps[mmsi]) >= 1
        assert np.all(np.abs(gaps[mmsi] - nominal) <= 0.55), (mmsi, gaps[mmsi])
    types = defaultdict(set)
    for _, msg in got:
        types[int(msg.mmsi)].add(int(msg.msg_type))
    assert types[257000001] == {1, 5}
    assert types[257000003] == {18, 24}
    fives = sum(int(m.msg_type) == 5 for _, m in got)
    assert 3 <= fives <= 4  # with the first position report and 6 min on, 2 ships
    names = {m: e.name for m, e in dec.vessels.items()}
    assert names == {257000001: "FAST A", 257000002: "STILL A", 257000003: "MOVING B"}
    ship = dec.vessels[257000002]
    assert (ship.length_m, ship.width_m, ship.ship_type) == (60.0, 12.0, 70)
    assert dec.counters["fragments_lost"] == 0
    assert dec.counters["bad_checksum"] == 0

    # each position is the antenna at the whole second the report names, within its noise
    world = World(sim.scenario, START)
    index = {t.ais.mmsi: i for i, t in enumerate(world.targets) if t.ais is not None}
    errors = []
    for rx, msg in got:
        if int(msg.msg_type) not in (1, 18):
            continue
        t = rx - rx % NS - ((rx // NS) % 60 - int(msg.second)) % 60 * NS
        i = index[int(msg.mmsi)]
        target = world.targets[i]
        ne = world.target_ned(t)[i]
        c = math.radians(target.course_deg)
        ne = ne + target.ais.antenna_x * np.array([math.cos(c), math.sin(c)])
        lat, lon, _ = world.frame.ned_to_geodetic(np.array([ne[0], ne[1], 0.0]))
        errors.append(float(range_bearing(float(lat), float(lon), msg.lat, msg.lon)[0]))
    assert len(errors) > 40
    assert np.median(errors) < 4.0
    assert max(errors) < 15.0


def test_fault_options_lose_parts_and_send_garbage(monkeypatch):
    _, sent = _run(monkeypatch, 20.0, drop_part_probability=1.0, garbage_probability=1.0,
                   first_report_within_s=2.0)
    dec, got = _decode(sent)
    dec.poll(START + 30 * NS)
    assert dec.counters["fragments_lost"] == 2  # both class A type 5s lost a part
    assert dec.counters["garbage"] + dec.counters["bad_checksum"] >= 5
    assert dec.counters["position_reports"] >= 3
    assert not dec.vessels[257000001].name  # its static report never completed
    assert dec.vessels[257000003].name == "MOVING B"
