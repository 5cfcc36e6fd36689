"""The nmea_udp sink on loopback: datagrams parsed back with pynmea2."""

from __future__ import annotations

import asyncio
import dataclasses
import errno
import math
import socket

import numpy as np
import pynmea2
import pytest
from pydantic import ValidationError

from edge import geo
from edge.channel import Latest
from edge.config import SinkSpec
from edge.messages import GnssFix, NavState, Target, TargetReport
from edge.plugins import build_registry
from plugins.sinks.nmea_udp import NmeaUdpOptions, NmeaUdpSink, is_broadcast

NS = 1_000_000_000
T = 1_748_779_200 * NS  # 2025-06-01T12:00:00Z
OWN = NavState(t_ns=T, lat_deg=63.43677, lon_deg=10.39215, alt_m=2.1,
               heading_rad=math.radians(85.5), sog_mps=1.6, cog_rad=math.radians(87.0))


def target(track_id: int, number: int, ned: tuple[float, float], status: str = "T") -> Target:
    la, lo, _ = geo.ned_to_geodetic(np.array([ned[0], ned[1], 0.0]), OWN.lat_deg, OWN.lon_deg)
    rng, brg = geo.range_bearing(OWN.lat_deg, OWN.lon_deg, float(la[0]), float(lo[0]))
    return Target(track_id=track_id, number=number, t_ns=T, lat_deg=float(la[0]),
                  lon_deg=float(lo[0]), range_m=rng, bearing_rad=brg,
                  course_rad=math.radians(10.0), speed_mps=2.0, class_name="ship",
                  status=status)


def make_sink(port: int, **opts: object) -> NmeaUdpSink:
    options = NmeaUdpOptions(target=f"127.0.0.1:{port}", target_rate_hz=20.0,
                             own_ship_rate_hz=20.0, **opts)
    sink = NmeaUdpSink(SinkSpec("nmea_udp#0", "nmea_udp", options))
    sink.utc_now = lambda: T  # the send instant: the reports' own time, so nothing moves
    return sink


class Receiver:
    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = int(self.sock.getsockname()[1])

    async def take(self, n: int) -> list[bytes]:
        loop = asyncio.get_running_loop()
        return [await asyncio.wait_for(loop.sock_recv(self.sock, 2048), 5.0) for _ in range(n)]

    def close(self) -> None:
        self.sock.close()


def parse(datagram: bytes) -> pynmea2.NMEASentence:
    assert datagram.endswith(b"\r\n")
    assert datagram.count(b"\r\n") == 1
    assert len(datagram) <= 82
    return pynmea2.parse(datagram.decode("ascii").strip(), check=True)


async def _with_sink(sink: NmeaUdpSink, body: object) -> object:
    reports: Latest[TargetReport] = Latest()
    task = asyncio.create_task(sink.run(reports))
    try:
        return await body(reports)  # type: ignore[operator]
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task


def test_options_and_registration() -> None:
    opts = NmeaUdpOptions()
    assert opts.target == "127.0.0.1:10110"
    assert opts.sentences == ["TTM", "TLL"]
    assert opts.own_ship == ["GGA", "RMC", "HDT"]
    with pytest.raises(ValidationError):
        NmeaUdpOptions(sentences=["TTM", "VDM"])
    with pytest.raises(ValidationError):
        NmeaUdpOptions(target="no-port")
    with pytest.raises(ValidationError):
        NmeaUdpOptions(talker="ra1")
    reg = build_registry(builtins=("plugins.sinks.nmea_udp",), load_entry_points=False)
    assert reg.sinks.get("nmea_udp").options is NmeaUdpOptions


def test_is_broadcast() -> None:
    assert is_broadcast("255.255.255.255")
    assert is_broadcast("192.168.1.255")
    assert not is_broadcast("192.168.1.20")
    assert not is_broadcast("plotter.local")
    assert not is_broadcast("::1")


def test_own_ship_gga_relays_the_receivers_fix() -> None:
    rx = Receiver()
    sink = make_sink(rx.port, own_ship=["GGA"], sentences=[])
    fix = GnssFix("gnss", T - 80_000_000, 63.43678, 10.39216, 5.3, quality=4, num_sats=9,
                  hdop=0.6, geoid_sep_m=40.5, diff_age_s=1.0, diff_station="0021")
    own = NavState(**{**OWN.__dict__, "fix": fix})

    async def body(reports: Latest[TargetReport]) -> list[bytes]:
        reports.put(TargetReport(T, own, ()))
        return await rx.take(1)

    try:
        (got,) = asyncio.run(_with_sink(sink, body))  # type: ignore[misc]
    finally:
        rx.close()
    gga = parse(got)
    assert gga.sentence_type == "GGA"
    assert (gga.gps_qual, gga.num_sats, gga.horizontal_dil) == (4, "09", "0.6")
    assert (gga.geo_sep, gga.age_gps_data, gga.ref_station_id) == ("40.5", "1.0", "0021")
    assert gga.latitude == pytest.approx(OWN.lat_deg, abs=1e-7)  # the body origin's


def test_burst_order_and_fields() -> None:
    rx = Receiver()
    sink = make_sink(rx.port, own_ship=["GGA", "RMC", "HDT", "OSD"])
    a, b = target(101, 1, (300.0, 400.0)), target(102, 2, (-1000.0, 0.0))

    async def body(reports: Latest[TargetReport]) -> list[bytes]:
        reports.put(TargetReport(T, OWN, (a, b)))
        return await rx.take(8)

    try:
        got = asyncio.run(_with_sink(sink, body))
    finally:
        rx.close()
    msgs = [parse(d) for d in got]  # type: ignore[union-attr]
    assert [m.sentence_type for m in msgs] == ["GGA", "RMC", "HDT", "OSD",
                                               "TTM", "TLL", "TTM", "TLL"]
    gga, rmc, hdt, osd, ttm_a, tll_a, ttm_b, tll_b = msgs
    assert gga.latitude == pytest.approx(OWN.lat_deg, abs=1e-7)
    assert rmc.status == "A"
    assert float(hdt.heading) == pytest.approx(85.5)
    assert osd.talker == "RA"
    assert ttm_a.talker == "RA"
    assert ttm_a.target_number == 1
    assert float(ttm_a.distance) * 1852 == pytest.approx(500.0, abs=1.0)
    assert float(ttm_a.bearing) == pytest.approx(math.degrees(math.atan2(400, 300)), abs=0.01)
    assert ttm_a.name == "SHIP101"
    assert tll_a.target_number == 1
    lat = pynmea2.dm_to_sd(tll_a.lat)
    assert lat == pytest.approx(a.lat_deg, abs=1e-6)
    assert ttm_b.target_number == 2
    assert float(ttm_b.bearing) == pytest.approx(180.0, abs=0.01)
    assert tll_b.lat_dir == "N"
    assert sink.counters["sent"] >= 8
    assert sink.counters["send_errors"] == 0


def test_lost_targets_are_sent_once() -> None:
    rx = Receiver()
    sink = make_sink(rx.port, own_ship=[], sentences=["TTM"])
    a, b = target(1, 1, (100.0, 0.0)), target(2, 2, (0.0, 100.0))

    async def body(reports: Latest[TargetReport]) -> list[pynmea2.NMEASentence]:
        reports.put(TargetReport(T, OWN, (a, b)))
        first = [parse(d) for d in await rx.take(2)]
        # Track 1 is reported lost, track 2 just vanishes.
        reports.put(TargetReport(T + NS, OWN, (Target(**{**a.__dict__, "status": "L"}),)))
        second = [parse(d) for d in await rx.take(2)]
        # Track 1 stays in the report as lost: not sent again. A new one keeps coming.
        c = target(3, 3, (50.0, 50.0))
        reports.put(TargetReport(T + 2 * NS, OWN,
                                 (Target(**{**a.__dict__, "status": "L"}), c)))
        third = [parse(d) for d in await rx.take(3)]
        return first + second + third

    try:
        msgs = asyncio.run(_with_sink(sink, body))
    finally:
        rx.close()
    seen = [(m.target_number, m.status) for m in msgs]  # type: ignore[union-attr]
    assert sorted(seen[:2]) == [(1, "T"), (2, "T")]
    assert sorted(seen[2:4]) == [(1, "L"), (2, "L")]
    assert seen[4:] == [(3, "T")] * 3
    assert sink.counters["lost_sent"] == 2


def test_stale_reports_mark_targets_lost_then_stop() -> None:
    rx = Receiver()
    sink = make_sink(rx.port, own_ship=["GGA"], sentences=["TLL"], stale_after_s=0.3)

    async def body(reports: Latest[TargetReport]) -> list[pynmea2.NMEASentence]:
        reports.put(TargetReport(T, OWN, (target(7, 7, (10.0, 10.0)),)))
        msgs: list[pynmea2.NMEASentence] = []
        while not msgs or msgs[-1].sentence_type != "TLL" or msgs[-1].target_status != "L":
            msgs.append(parse((await rx.take(1))[0]))
        await asyncio.sleep(0.3)
        return msgs

    try:
        msgs = asyncio.run(_with_sink(sink, body))
        with pytest.raises(BlockingIOError):  # nothing after the lost notice
            rx.sock.recv(2048)
    finally:
        rx.close()
    assert msgs[0].sentence_type == "GGA"  # type: ignore[index]
    assert sink.counters["stale"] >= 1


class _Unreachable:
    def __init__(self) -> None:
        self.calls = 0

    def sendto(self, data: bytes, addr: object) -> int:
        self.calls += 1
        raise OSError(errno.ENETUNREACH, "Network is unreachable")

    def close(self) -> None:
        pass


def test_send_errors_are_counted_and_ridden_out(caplog: pytest.LogCaptureFixture) -> None:
    sink = make_sink(9)
    sink._sock = _Unreachable()  # type: ignore[assignment]
    sink._addr = ("127.0.0.1", 9)
    report = TargetReport(T, OWN, (target(1, 1, (100.0, 0.0)),))
    with caplog.at_level("WARNING"):
        for _ in range(3):
            sink.send_own_ship(report)
            sink.send_targets(report)
    assert sink.counters["send_errors"] == 3 * 5
    assert sink.counters["sent"] == 0
    assert len([r for r in caplog.records if "failed" in r.getMessage()]) == 1


def test_broadcast_target_enables_so_broadcast() -> None:
    opts = NmeaUdpOptions(target="127.255.255.255:10110")
    sink = NmeaUdpSink(SinkSpec("nmea_udp#0", "nmea_udp", opts))

    async def open_it() -> int:
        await sink._open()
        assert sink._sock is not None
        value = sink._sock.getsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST)
        sink._sock.close()
        return int(value)

    assert asyncio.run(open_it()) == 1


def test_dead_reckoning_keeps_ttm_and_tll_only_while_valid() -> None:
    """In a GNSS gap the targets keep coming as TTM; TLL (absolute) only while the
    dead-reckoning bound is within the limit; own ship goes out as estimated (quality 6)."""
    rx = Receiver()
    sink = make_sink(rx.port, own_ship=["GGA", "RMC"])
    a = target(101, 1, (300.0, 400.0))
    fix = GnssFix("gnss", T - 5 * NS, OWN.lat_deg, OWN.lon_deg, quality=4, num_sats=20, hdop=0.5)
    valid = dataclasses.replace(OWN, mode="dead_reckoning", position_error_m=4.0, fix=fix)
    drifted = dataclasses.replace(valid, valid=False, position_error_m=14.0)

    async def body(reports: Latest[TargetReport]) -> list[bytes]:
        reports.put(TargetReport(T, valid, (a,)))
        first = await rx.take(4)
        await asyncio.sleep(0.1)  # let the sink's next bursts go, then drain them
        while True:
            try:
                rx.sock.recv(2048)
            except BlockingIOError:
                break
        reports.put(TargetReport(T + NS, drifted, (a,)))
        return first + await rx.take(10)  # a burst of the old report may still come first

    try:
        got = asyncio.run(_with_sink(sink, body))
    finally:
        rx.close()
    msgs = [parse(d) for d in got]  # type: ignore[union-attr]
    kinds = [m.sentence_type for m in msgs]
    assert kinds[:4] == ["GGA", "RMC", "TTM", "TLL"]
    drifted_from = min(i for i, m in enumerate(msgs) if m.sentence_type == "RMC"
                       and m.status == "V")  # the first burst of the drifted report
    later = kinds[drifted_from:]
    assert later.count("TTM") >= 2
    assert "TLL" not in later  # no TLL once invalid
    assert len(later) >= 5
    ggas = [m for m in msgs if m.sentence_type == "GGA"]
    assert {g.gps_qual for g in ggas} == {6}  # estimated, valid or not
    assert {g.num_sats for g in ggas} == {""}  # no satellites in a dead-reckoned position
    rmcs = [m for m in msgs if m.sentence_type == "RMC"]
    assert {r.mode_indicator for r in rmcs} == {"E"}
    assert rmcs[-1].status == "V"
    assert sink.counters["tll_withheld"] >= 2
