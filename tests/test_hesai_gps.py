"""Hesai XT32 GPS packet: hand-made packets built from the reference offsets, the simulated
sensor's packets against its world, the PPS lock turning point-cloud time GNSS, and the
raw-stream tap replaying through make_decoder() to the same frames."""

from __future__ import annotations

import asyncio
import calendar
from collections import Counter

import pytest

from drivers.hesai_xt32 import GpsDecoder, Xt32Decoder, Xt32Driver, Xt32Options, decode_gps_packet
from drivers.hesai_xt32.calibration import Xt32Calibration
from drivers.hesai_xt32.gps import GPS_REASONS, GpsPacketError
from edge.config import Mount, SensorSpec
from edge.messages import TimeQuality
from simulators.clock import NS, SimClock
from simulators.device import SimDeviceSpec
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
from simulators.hesai_xt32_control import gps_packet
from simulators.runner import parse_scenario
from simulators.world import World
from tests.conftest import free_udp_port

RMC = "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"
GGA = "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47"
T0 = 1_750_000_000 * NS


def units_first(*values: int) -> bytes:
    return b"".join(f"{v:02d}"[::-1].encode() for v in values)


def packet(date: tuple[int, int, int] = (24, 3, 9), hms: tuple[int, int, int] = (13, 5, 7),
           nmea: str = RMC, status: bytes = b"A", pps: int = 1, size: int = 512,
           header: bytes = b"\xff\xee") -> bytes:
    """A GPS packet laid out by the offsets of lidar-formats.md section 2.3."""
    p = bytearray(b"\xdf" * 512)
    p[0:2] = header
    p[2:8] = units_first(*date)  # year, month, day
    p[8:14] = units_first(hms[2], hms[1], hms[0])  # second, minute, hour
    p[14:18] = bytes(4)
    p[18:118] = (nmea.encode() + b"\r\n").ljust(100, b"\x00")
    p[506:507] = status
    p[507] = pps
    p[508:512] = bytes(4)
    return bytes(p[:size]) if size <= 512 else bytes(p) + bytes(size - 512)


def test_date_time_units_digit_first_and_nmea() -> None:
    raw = packet()
    assert raw[2:14] == b"423090" + b"705031"  # 24-03-09 and 07 s, 05 min, 13 h, units first
    pkt = decode_gps_packet(raw)
    assert pkt.t_ns == calendar.timegm((2024, 3, 9, 13, 5, 7)) * NS
    assert pkt.pps_locked
    assert pkt.status == "A"
    assert pkt.nmea == RMC
    assert pkt.sentence_type == "RMC"
    assert pkt.lat_deg == pytest.approx(48 + 7.038 / 60)
    assert pkt.lon_deg == pytest.approx(11 + 31.0 / 60)
    assert pkt.fix_valid
    gga = decode_gps_packet(packet(nmea=GGA, status=b"1", pps=0))
    assert (gga.sentence_type, gga.status, gga.fix_valid, gga.pps_locked) == ("GGA", "1", True,
                                                                             False)
    assert decode_gps_packet(packet(nmea=RMC.replace(",A,", ",V,").replace("*6A", "*7D"),
                                    status=b"V")).fix_valid is False


def test_bad_nmea_keeps_the_packet_and_counts_it() -> None:
    dec = GpsDecoder()
    for text in (RMC[:-2] + "00", "", "garbage without a start", RMC[:-3]):
        pkt = dec.feed(packet(nmea=text), T0)
        assert pkt is not None
        assert pkt.nmea is None
        assert pkt.pps_locked
    assert dec.counters["gps_nmea_invalid"] == 4
    impossible = dec.feed(packet(date=(23, 2, 30)), T0)  # digits fine, no such day
    assert impossible is not None
    assert impossible.t_ns is None
    assert dec.counters["gps_time_invalid"] == 1


@pytest.mark.parametrize(("raw", "reason"), [
    (packet(size=511), "short"), (packet(size=513), "long"), (b"", "short"),
    (packet(header=b"\xee\xff"), "bad_header"), (packet(pps=2), "bad_pps_flag"),
    (packet()[:2] + b"4A3090705031" + packet()[14:], "bad_datetime"),
])
def test_malformed_packets_are_counted_not_raised(raw: bytes, reason: str) -> None:
    with pytest.raises(GpsPacketError) as err:
        decode_gps_packet(raw)
    assert err.value.reason == reason
    dec = GpsDecoder()
    assert dec.feed(raw, T0) is None
    assert dec.counters == Counter({"gps_packets": 1, f"gps_rejected_{reason}": 1})
    assert reason in GPS_REASONS


def test_lock_holds_for_a_few_seconds_of_receive_time() -> None:
    dec = GpsDecoder()
    assert not dec.locked(T0)
    dec.feed(packet(pps=1), T0)
    assert dec.locked(T0 + 2 * NS)
    assert not dec.locked(T0 + 4 * NS)  # the GPS port went quiet: nothing is known
    dec.feed(packet(pps=0), T0 + 5 * NS)
    assert not dec.locked(T0 + 5 * NS)


# -- against the simulated sensor ---------------------------------------------------------

def world() -> World:
    data = {"origin": {"lat": 63.44, "lon": 10.4}, "spray": {"points_per_frame": 0},
            "own_ship": {"heading_deg": 45, "speed_mps": 4.0},
            "targets": [{"id": "b", "class": "buoy", "position": {"north": 20, "east": 0}}]}
    return World(parse_scenario(data), T0)


def test_simulated_gps_packet_carries_the_own_ship_fix() -> None:
    w = world()
    t = T0 + 7 * NS
    pkt = decode_gps_packet(gps_packet(w, t, locked=True))
    pose = w.own_pose(t)
    assert pkt.t_ns == t
    assert pkt.pps_locked
    assert pkt.sentence_type == "RMC"
    assert pkt.fix_valid
    assert pkt.lat_deg == pytest.approx(pose.lat, abs=1e-6)  # 5 decimals of minutes
    assert pkt.lon_deg == pytest.approx(pose.lon, abs=1e-6)
    assert pose.lat > 63.44  # it moved north-east in 7 s
    assert not decode_gps_packet(gps_packet(w, t, locked=False)).pps_locked


def sim(**opts: object) -> HesaiXt32Sim:
    clock = SimClock(T0, speed=0)
    spec = SimDeviceSpec("lidar", "hesai_xt32", Mount(), None, Xt32SimOptions(**opts))
    return HesaiXt32Sim(spec, world(), clock)


def frames_through(decoder: Xt32Decoder, dev: HesaiXt32Sim, gps: list[tuple[int, bytes]],
                   revs: int = 3, host_ahead_ns: int = 0) -> list:
    """Feed rendered revolutions (received ``host_ahead_ns`` after their packet time) with GPS
    packets interleaved."""
    out = []
    events = [(t, "gps", p) for t, p in gps]
    for rev in range(revs):
        f = dev.render_frame(rev)
        events += [(int(t) + host_ahead_ns, "points", bytes(p))
                   for t, p in zip(f.packet_times_ns, f.packets, strict=True)]
    for t, stream, payload in sorted(events, key=lambda e: e[0]):
        out += decoder.feed(stream, payload, t)
    return out


def test_pps_lock_makes_point_cloud_time_gnss() -> None:
    dev = sim()
    calib = Xt32Calibration.load()
    opts = Xt32Options()
    locked = frames_through(Xt32Decoder("l", opts, calib), dev,
                            [(T0 + 1000, gps_packet(dev.world, T0, True))])
    assert len(locked) == 2
    assert {f.time_quality for f in locked} == {TimeQuality.GNSS}
    unlocked = frames_through(Xt32Decoder("l", opts, calib), dev,
                              [(T0 + 1000, gps_packet(dev.world, T0, False))])
    assert {f.time_quality for f in unlocked} == {TimeQuality.SENSOR}
    stale = frames_through(Xt32Decoder("l", opts, calib), dev,
                           [(T0 - 5 * NS, gps_packet(dev.world, T0 - 5 * NS, True))])
    assert {f.time_quality for f in stale} == {TimeQuality.SENSOR}
    # a locked PPS never makes a sensor clock two days off the host's trustworthy
    ahead = 2 * 86400 * NS
    far = frames_through(Xt32Decoder("l", opts, calib), dev,
                         [(T0 + ahead, gps_packet(dev.world, T0, True))], host_ahead_ns=ahead)
    assert {f.time_quality for f in far} == {TimeQuality.HOST}


def test_udp_driver_taps_both_streams_and_replays_to_the_same_frames() -> None:
    lp, gp = free_udp_port(), free_udp_port()
    tapped: list[tuple[str, str, bytes, int]] = []
    frames: list = []

    async def main() -> Xt32Driver:
        clock = SimClock(None, speed=0)  # as fast as possible, from now
        spec = SimDeviceSpec("lidar", "hesai_xt32", Mount(), f"127.0.0.1:{lp}",
                             Xt32SimOptions(gps_target=f"127.0.0.1:{gp}", ptc_listen=None))
        dev = HesaiXt32Sim(spec, World(world().scenario, clock.start_ns), clock)
        drv = Xt32Driver(SensorSpec("lidar", "hesai_xt32", Mount(), Xt32Options(
            listen=f"127.0.0.1:{lp}", gps_listen=f"127.0.0.1:{gp}")))
        drv.tap = lambda *rec: tapped.append(rec)
        run = asyncio.ensure_future(drv.run(frames.append))
        for _ in range(1000):  # until both sockets are bound
            if "gps_listen" in drv.notes:
                break
            await asyncio.sleep(0.005)
        send = asyncio.ensure_future(dev.run())
        await clock.sleep_until(clock.start_ns + int(2.5 * NS))
        send.cancel()
        await asyncio.gather(send, return_exceptions=True)
        await asyncio.sleep(0.1)
        run.cancel()
        await asyncio.gather(run, return_exceptions=True)
        return drv

    drv = asyncio.run(asyncio.wait_for(main(), 30))
    assert drv.streams == ("points", "gps")
    assert {rec[1] for rec in tapped} == {"points", "gps"}
    assert all(rec[0] == "lidar" for rec in tapped)
    assert drv.counters["gps_packets"] == sum(rec[1] == "gps" for rec in tapped) >= 2
    assert drv.notes["gps"]["pps_locked"] is True
    assert drv.notes["gps"]["sentence"] == "RMC"
    assert len(frames) >= 20
    assert frames[-1].time_quality == TimeQuality.GNSS
    # replay: the tapped records through a fresh decoder give the same frames
    decoder = drv.make_decoder()
    replayed = [m for _, stream, payload, rx in tapped for m in decoder.feed(stream, payload, rx)]
    assert len(replayed) == len(frames)
    for a, b in zip(frames, replayed, strict=True):
        assert a.frame_id == b.frame_id
        assert a.time_quality == b.time_quality
        assert (a.xyz == b.xyz).all()
        assert (a.t_ns == b.t_ns).all()
    assert decoder.counters["frames"] == drv.counters["frames"]
