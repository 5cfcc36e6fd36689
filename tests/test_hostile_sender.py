"""A driver takes only its sensor's packets: a live simulated XT32 beside a hostile sender on
the same port (random bytes, truncated packets, 20-s-old copies with flipped bytes); the
frames are the ones the sensor's packets alone make. Then the time gate on its own, in both
assemblers: stale copies from the sensor's own address are dropped, a real clock step is
followed, and the source filter's learning and configured address."""

from __future__ import annotations

import asyncio
import calendar
import socket
import struct
import time
from collections import Counter

import numpy as np
import pytest

from drivers.hesai_xt32 import FrameAssembler, Xt32Driver, Xt32Options
from drivers.hesai_xt32.protocol import inspect_packet
from drivers.ouster import load_metadata
from drivers.ouster.assembler import FrameAssembler as OusterAssembler
from edge.config import Mount, SensorSpec
from edge.messages import TimeQuality
from edge.pcap import read_udp
from edge.source_filter import SourceFilter
from simulators.clock import SimClock
from simulators.device import SimDeviceSpec
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
from simulators.runner import parse_scenario
from simulators.world import World
from tests.conftest import free_udp_port
from tests.test_ouster_driver import OS1, recording

NS = 1_000_000_000
HESAI = "hesai/nebula_xt32_dual"
WORLD = {"origin": {"lat": 63.44, "lon": 10.4}, "spray": {"points_per_frame": 0},
         "targets": [{"id": "buoy", "class": "buoy", "position": {"north": 20, "east": 5}},
                     {"id": "boat", "class": "motor_boat", "position": {"north": 40, "east": -10},
                      "course_deg": 90.0, "speed_mps": 3.0}]}


def with_time(packet: bytes, t_ns: int) -> bytes:
    """An XT32 packet with its UTC date and microsecond fields set to ``t_ns``."""
    tm = time.gmtime(t_ns // NS)
    out = bytearray(packet)
    out[1065:1071] = bytes((tm.tm_year - 1900, tm.tm_mon, tm.tm_mday, tm.tm_hour, tm.tm_min,
                            tm.tm_sec))
    out[1071:1075] = struct.pack("<I", (t_ns % NS) // 1000)
    return bytes(out)


def stale_copy(packet: bytes, rng: np.random.Generator, back_s: float = 20.0) -> bytes:
    """The packet ``back_s`` older, with a few bytes of its point data flipped."""
    t = inspect_packet(packet)[4]
    out = bytearray(with_time(packet, t - int(back_s * NS)))
    for at in rng.integers(12, 1052, 3):
        out[at] ^= 0xFF
    return bytes(out)


# -- live: the simulated sensor and a hostile sender on one port ----------------------------------

def test_hostile_sender_beside_a_live_xt32_changes_no_frame():
    port = free_udp_port()
    clock = SimClock(None, speed=1.0)
    world = World(parse_scenario(WORLD), clock.start_ns)
    sim = HesaiXt32Sim(SimDeviceSpec("lidar", "hesai_xt32", Mount(z=-2.5), f"127.0.0.1:{port}",
                                     Xt32SimOptions(gps_target=None, ptc_listen=None, seed=5,
                                                    range_noise_m=0.0)), world, clock)
    sent: list[np.ndarray] = []  # every packet the sensor sent, in order
    real_send = sim._send

    first = asyncio.Event()

    async def record(frame, sender) -> None:
        sent.append(frame.packets.copy())
        first.set()
        await real_send(frame, sender)

    sim._send = record  # type: ignore[method-assign]
    driver = Xt32Driver(SensorSpec("lidar_bow", "hesai_xt32", Mount(), Xt32Options(
        listen=f"127.0.0.1:{port}", gps_listen=None)))
    frames: list = []
    hostile = Counter()

    async def attack() -> None:
        rng = np.random.default_rng(7)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            await first.wait()
            early = bytes(sent[0][3])  # one packet from the start of the run
            while True:
                for kind in ("random", "truncated", "stale", "stale", "stale"):
                    if kind == "random":
                        data = rng.bytes(int(rng.choice([1080, int(rng.integers(1, 1500))])))
                    elif kind == "truncated":
                        data = early[:int(rng.integers(1, 1080))]
                    else:
                        data = stale_copy(early, rng)
                    tx.sendto(data, ("127.0.0.1", port))
                    hostile[kind] += 1
                await asyncio.sleep(0.01)  # about 500 datagrams a second

    async def main() -> None:
        drv = asyncio.create_task(driver.run(frames.append))
        for _ in range(1000):  # until the socket is bound
            if "listen" in driver.notes:
                break
            await asyncio.sleep(0.005)
        clock.start()
        tasks = [asyncio.create_task(sim.run()), asyncio.create_task(attack())]
        for _ in range(1500):
            if len(frames) >= 12:
                break
            await asyncio.sleep(0.01)
        for task in (*tasks, drv):
            task.cancel()
        await asyncio.gather(*tasks, drv, return_exceptions=True)

    asyncio.run(asyncio.wait_for(main(), 40))
    c = driver.counters
    assert len(frames) >= 12, dict(c)
    assert sum(hostile.values()) >= 100, hostile

    # The sensor's address was learned and everything else dropped as foreign.
    src = driver.notes["source"]
    assert src["mode"] == "learned", src
    assert c["foreign_source"] >= 0.5 * sum(hostile.values()), (dict(c), hostile)
    assert c["packets"] <= sum(len(p) for p in sent)  # not one hostile datagram decoded

    # Frame times: monotonic, sensor quality, at the live stream's time (not 20 s back).
    stamps = np.array([f.stamp_ns for f in frames])
    assert (np.diff(stamps) > 0).all()
    assert {f.time_quality for f in frames} == {TimeQuality.SENSOR}
    assert np.abs(stamps - clock.start_ns).max() < 15 * NS

    # The same frames as the sensor's own packets alone give, point for point.
    offline = driver.make_decoder()
    expect = {}
    for packets in sent:
        for row in packets:
            p = bytes(row)
            for f in offline.feed("points", p, inspect_packet(p)[4]):
                expect[f.stamp_ns] = f
    same = [f for f in frames if f.stamp_ns in expect and len(f) == len(expect[f.stamp_ns])
            and np.array_equal(f.xyz, expect[f.stamp_ns].xyz)]
    if c["packets_lost"] == 0 and c["kernel_drops"] == 0:
        assert len(same) >= len(frames) - 1  # the first may have started mid-rotation
    assert len(same) >= 0.7 * len(frames), (len(same), len(frames), dict(c))


# -- the time gate inside the assemblers, packets from the sensor's own address -----------------

@pytest.fixture(scope="module")
def xt32(recordings):
    pkts = list(read_udp(recordings / HESAI / "xt32_dual_4scans.pcap", dst_port=2368))
    return [p.payload for p in pkts], [p.t_ns for p in pkts], recordings / HESAI / "PandarXT32.csv"


def _feed(assembler, payloads, times) -> list:
    out = []
    for p, t in zip(payloads, times, strict=True):
        got = assembler.feed(p, t)
        out.extend(got if isinstance(got, list) else [got] if got is not None else [])
    return out


def _same_frames(a: list, b: list) -> None:
    assert [(f.stamp_ns, f.complete, len(f), f.time_quality) for f in a] == \
        [(f.stamp_ns, f.complete, len(f), f.time_quality) for f in b]
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa.xyz, fb.xyz)


def test_stale_copies_from_the_sensor_address_do_not_touch_xt32_frames(xt32):
    payloads, times, calib = xt32
    opts = Xt32Options(calibration=calib)
    clean = _feed(FrameAssembler.from_options("x", opts), payloads, times)
    rng = np.random.default_rng(1)
    mixed_p, mixed_t = [], []
    for i, (p, t) in enumerate(zip(payloads, times, strict=True)):
        mixed_p.append(p)
        mixed_t.append(t)
        if i % 4 == 3:  # a 20-s-old copy of an early packet, every fourth datagram
            mixed_p.append(stale_copy(payloads[2], rng))
            mixed_t.append(t)
    counters: Counter[str] = Counter()
    got = _feed(FrameAssembler.from_options("x", opts, counters=counters), mixed_p, mixed_t)
    _same_frames(got, clean)
    rejected = sum(v for k, v in counters.items() if k.startswith("rejected_"))
    assert counters["stale_or_foreign"] + rejected == len(payloads) // 4  # (a flipped azimuth)
    assert counters["stale_or_foreign"] > 0.8 * len(payloads) // 4
    assert counters["clock_steps"] == 0
    assert counters["sequence_gaps"] == 0  # the copies never reached the sequence check


def test_a_real_xt32_clock_step_is_followed_after_a_short_while(xt32):
    payloads, times, calib = xt32
    step = 50 * NS  # PTP lock acquired: the sensor's time jumps 50 s, for good
    moved = [with_time(p, inspect_packet(p)[4] + step) if i >= 1000 else p
             for i, p in enumerate(payloads)]
    counters: Counter[str] = Counter()
    frames = _feed(FrameAssembler.from_options("x", Xt32Options(calibration=calib),
                                               counters=counters), moved, times)
    assert counters["clock_steps"] == 1
    assert 0 < counters["stale_or_foreign"] <= 64  # dropped only while it proved itself
    assert len(frames) >= 3
    assert len(frames[-1]) > 60_000  # the rotation after the step is whole again


def test_stale_copies_do_not_open_ouster_frames(recordings):
    payloads, _, times, meta = recording(recordings, OS1)
    info = load_metadata(meta)
    clean = _feed(OusterAssembler("os", info), payloads, times)
    lay_ts = OusterAssembler("os", info)._ts_at
    old = bytearray(payloads[0])  # the first packet again, its columns 20 s older
    col = len(old) // info.columns_per_packet
    for k in range(info.columns_per_packet):
        at = lay_ts - (info.columns_per_packet - 1 - k) * col
        ts = int.from_bytes(old[at:at + 8], "little")
        old[at:at + 8] = (ts - 20 * NS).to_bytes(8, "little")
    old[col // 2] ^= 0xFF
    mixed_p, mixed_t = [], []
    for i, (p, t) in enumerate(zip(payloads, times, strict=True)):
        mixed_p.append(p)
        mixed_t.append(t)
        if i % 3 == 1:
            mixed_p.append(bytes(old))
            mixed_t.append(t)
    counters: Counter[str] = Counter()
    got = _feed(OusterAssembler("os", info, counters=counters), mixed_p, mixed_t)
    _same_frames(got, clean)
    assert counters["stale_or_foreign"] == len(range(1, len(payloads), 3))
    assert counters["late_packets"] == 0


# -- the source filter -----------------------------------------------------------------------

def _key(p: bytes) -> int | None:
    check = inspect_packet(p)
    return check[4] if check[0] is None else None


def test_source_is_learned_from_a_consistent_stream_only(xt32):
    payloads, times, _ = xt32
    counters: Counter[str] = Counter()
    notes: dict = {}
    filt = SourceFilter("x", _key, counters, notes)
    sensor, other = ("127.0.0.7", 10000), ("127.0.0.66", 2368)
    rng = np.random.default_rng(3)
    admitted = []
    for p, t in zip(payloads[:200], times[:200], strict=True):
        # the foreign source talks first and keeps talking: copies of one packet, random bytes
        for data in (stale_copy(payloads[0], rng, 0.0), rng.bytes(1080)):
            assert not filt.admit(data, other, t)
        if filt.admit(p, sensor, t):
            admitted += [b for b, _ in filt.take_backlog()] + [p]
    assert notes["source"] == {"address": "127.0.0.7:10000", "mode": "learned"}
    assert admitted == payloads[:200]  # the packets that proved it are handed over, none lost
    assert counters["foreign_source"] > 300
    # silent for long: the next stream is learned again
    t = times[199] + 5 * NS
    for k, p in enumerate(payloads[200:260]):
        filt.admit(p, other, t + k * 500_000)
    assert counters["source_relearns"] == 1
    assert notes["source"]["address"] == "127.0.0.66:2368"


def test_configured_address_admits_that_host_only(xt32):
    payloads, times, _ = xt32
    counters: Counter[str] = Counter()
    filt = SourceFilter("x", _key, counters, {}, host="127.0.0.7", port=10000)
    assert filt.admit(payloads[0], ("127.0.0.7", 10000), times[0])
    assert not filt.admit(payloads[1], ("127.0.0.7", 10001), times[1])
    assert not filt.admit(payloads[1], ("127.0.0.8", 10000), times[1] + 10 * NS)
    assert filt.same_host(("127.0.0.7", 5000))
    assert not filt.same_host(("127.0.0.9", 5000))
    assert counters["foreign_source"] == 3
    with pytest.raises(ValueError, match="port must be"):
        Xt32Options(sensor_address="127.0.0.7:99999")
    assert Xt32Options(sensor_address="127.0.0.7").sensor_address == "127.0.0.7"


def test_packet_time_from_inspect_matches_the_full_decoder(xt32):
    from drivers.hesai_xt32.protocol import parse_header

    for p in xt32[0][:50]:
        assert inspect_packet(p)[4] == parse_header(p).time_ns
    assert calendar.timegm(time.gmtime(0)) == 0
