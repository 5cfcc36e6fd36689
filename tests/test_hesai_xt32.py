"""Hesai XT32 driver: nebula's real capture and ground truth, hand-made packets, the UDP path.

Hand-made packets are built with struct so the expected XYZ and times are known exactly.
"""

from __future__ import annotations

import asyncio
import calendar
import math
import socket
import struct
import time
from collections import Counter

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial import cKDTree

from drivers.hesai_xt32 import FrameAssembler, Xt32Driver, Xt32Options, replay_pcap
from drivers.hesai_xt32.calibration import (
    CalibrationError,
    Xt32Calibration,
    load_angles,
    nominal_angles,
    nominal_firetimes,
    parse_angles,
    parse_firetimes,
)
from drivers.hesai_xt32.protocol import (
    REASONS,
    as_packets,
    check_packet,
    decode_packets,
    frd_to_native,
    packet_time_ns,
    parse_header,
    validate_packets,
)
from edge.config import Mount, SensorSpec, validate_config
from edge.errors import ConfigError, DeviceOpenError, DriverError
from edge.messages import Frame, TimeQuality
from edge.pcap import read_udp
from edge.plugins import build_registry

DATA = "hesai/nebula_xt32_dual"


@pytest.fixture(scope="module")
def real(recordings):
    """(payloads, capture times, calibration path, nebula reference cloud) of the capture."""
    base = recordings / DATA
    pkts = list(read_udp(base / "xt32_dual_4scans.pcap", dst_port=2368))
    raw = (base / "1673400678101968885.pcd").read_bytes()
    head, body = raw.split(b"DATA binary\n", 1)
    assert b"FIELDS x y z" in head
    assert b"POINTS 63021" in head
    ref = np.frombuffer(body, dtype="<f4").reshape(-1, 3)
    return [p.payload for p in pkts], [p.t_ns for p in pkts], base / "PandarXT32.csv", ref


def real_options(real, **kw) -> Xt32Options:
    return Xt32Options(calibration=real[2], **kw)


# -- hand-made packets --------------------------------------------------------------------

def make_packet(units: dict[tuple[int, int], tuple[int, int]] | None = None, *,
                azimuths: tuple[int, ...] = (0,) * 8, return_mode: int = 0x37,
                utc: tuple[int, ...] = (124, 1, 2, 3, 4, 5), us: int = 123456, seq: int = 1,
                rpm: int = 600, dis_unit: int = 4, lasers: int = 32, blocks: int = 8,
                version: tuple[int, int] = (6, 1)) -> bytes:
    """One XT32 packet; ``units`` maps (block, channel) -> (raw distance, reflectivity)."""
    units = units or {}
    n_ret = 2 if return_mode in (0x39, 0x3B, 0x3C) else 1
    out = struct.pack("<12B", 0xEE, 0xFF, *version, 0, 0, lasers, blocks, n_ret - 1, dis_unit,
                      n_ret, 1)
    for b in range(8):
        out += struct.pack("<H", azimuths[b])
        for c in range(32):
            d, r = units.get((b, c), (0, 0))
            out += struct.pack("<HBB", d, r, 0xFF)
    out += bytes(9) + struct.pack("<BBH6BIBI", 0, return_mode, rpm, *utc, us, 0x42, seq)
    assert len(out) == 1080
    return out


def flat_calibration(elevation: dict[int, float] | None = None,
                     offset: dict[int, float] | None = None) -> Xt32Calibration:
    el, az = np.zeros(32), np.zeros(32)
    for c, v in (elevation or {}).items():
        el[c] = v
    for c, v in (offset or {}).items():
        az[c] = v
    return Xt32Calibration(el, az, 6 + 1.512 * np.arange(32), source="test")


T_2024 = calendar.timegm((2024, 1, 2, 3, 4, 5, 0, 0, 0)) * 10**9 + 123456 * 1000


# -- the real capture against nebula ------------------------------------------------------

def test_header_fields_of_real_capture(real):
    payloads = real[0]
    h = parse_header(payloads[0])
    assert h.version == (6, 1)
    assert h.laser_num == 32
    assert h.block_num == 8
    assert (h.dis_unit_mm, h.return_num, h.flags, h.first_block_return) == (4, 2, 1, 1)
    assert (h.return_mode, h.motor_rpm, h.factory) == (0x39, 599, 0x42)
    assert h.dual
    assert h.utc == (119, 7, 25, 3, 19, 29)
    assert h.timestamp_us == 619165
    assert h.time_ns == calendar.timegm((2019, 7, 25, 3, 19, 29)) * 10**9 + 619165000
    assert h.azimuth == 108
    seqs = [parse_header(p).udp_sequence for p in payloads]
    assert seqs == list(range(301676, 303676))
    pts = decode_packets(b"".join(payloads), Xt32Calibration.load(real[2]))
    assert pts.accepted.all()
    assert pts.packet_time_ns.tolist() == [parse_header(p).time_ns for p in payloads]
    assert pts.udp_sequence.tolist() == seqs
    assert set(pts.return_mode.tolist()) == {0x39}
    assert set(pts.motor_rpm.tolist()) <= {599, 600}


def test_rotation_3_matches_nebula_ground_truth(real):
    frames = list(replay_pcap(real[2].parent / "xt32_dual_4scans.pcap", real_options(real)))
    assert [len(f) for f in frames] == [62826, 63058, 63040, 63021]
    assert [f.complete for f in frames] == [False, True, True, True]  # the first is partial
    assert [f.frame_id for f in frames] == [0, 1, 2, 3]
    ref = real[3]
    frame = frames[3]
    assert len(frame) == len(ref) == 63021
    native = frd_to_native(frame.xyz)
    to_ref, _ = cKDTree(ref).query(native)
    to_ours, _ = cKDTree(native).query(ref)
    assert to_ref.max() < 1e-3
    assert to_ours.max() < 1e-3
    # The other rotations are different clouds: the comparison can tell them apart.
    assert cKDTree(ref).query(frd_to_native(frames[2].xyz))[0].max() > 0.01
    # One batch call over the whole capture picks out the same rotation.
    batch = decode_packets(b"".join(real[0]), Xt32Calibration.load(real[2]), only_turn=3)
    np.testing.assert_array_equal(batch.xyz, frame.xyz)
    np.testing.assert_array_equal(batch.channel, frame.channel)
    assert frame.frame == Frame.SENSOR
    assert frame.xyz.dtype == np.float32
    assert set(np.unique(frame.return_id).tolist()) == {0, 1}
    assert frame.channel.max() == 31
    assert frame.intensity.dtype == np.float32


def test_frames_span_one_rotation_in_time(real):
    frames = list(replay_pcap(real[2].parent / "xt32_dual_4scans.pcap", real_options(real)))
    for f in frames[1:]:
        span = f.t_ns.max() - f.t_ns.min()
        assert 99e6 < span < 101e6  # 600 rpm
        assert f.stamp_ns == f.t_ns.min()


# -- hand-made packets: geometry, time ----------------------------------------------------

def test_frd_conversion_and_uint16_overflow():
    calib = flat_calibration(elevation={5: 30.0, 9: -10.0}, offset={9: 0.5})
    pkt = make_packet({(0, 0): (65535, 200), (1, 5): (1000, 10), (2, 9): (2500, 20)},
                      azimuths=(9000, 0, 27000, 27000, 27000, 27000, 27000, 27000))
    # 65535 * 4 mm = 262.14 m: past the default 120 m clamp, kept with a wider one.
    assert len(decode_packets(pkt, calib)) == 2
    pts = decode_packets(pkt, calib, max_range_m=300.0)
    assert pts.channel.tolist() == [0, 5, 9]
    r9, a9, e9 = 10.0, math.radians(270.5), math.radians(-10.0)
    x9, y9, z9 = r9 * math.cos(e9) * math.sin(a9), r9 * math.cos(e9) * math.cos(a9), r9 * math.sin(e9)
    expected_frd = np.array([
        [0.0, 262.14, 0.0],  # 90 deg azimuth = to the right = starboard
        [4 * math.cos(math.radians(30)), 0.0, -2.0],  # ahead, 30 deg up = negative down
        [y9, x9, -z9],
    ])
    np.testing.assert_allclose(pts.xyz, expected_frd, atol=1e-4)
    assert pts.reflectivity.tolist() == [200, 10, 20]
    native = decode_packets(pkt, calib, max_range_m=300.0, frame="native")
    np.testing.assert_allclose(native.xyz[2], [x9, y9, z9], atol=1e-5)
    np.testing.assert_array_equal(frd_to_native(pts.xyz), native.xyz)


def test_per_point_time_formula_single_and_dual():
    single = make_packet({(0, 0): (100, 1), (3, 7): (100, 1), (7, 31): (100, 1)})
    pts = decode_packets(single, flat_calibration())
    expected = [T_2024 + 5632 - 50000 * (7 - b) + 368 + 1512 * c for b, c in ((0, 0), (3, 7), (7, 31))]
    assert pts.t_ns.tolist() == expected
    assert pts.return_id.tolist() == [0, 0, 0]
    dual = make_packet({(2, 4): (100, 1), (3, 4): (200, 1), (7, 0): (300, 1)}, return_mode=0x39)
    pts = decode_packets(dual, flat_calibration())
    expected = [T_2024 + 5632 - 50000 * ((7 - b) // 2) + 368 + 1512 * c
                for b, c in ((2, 4), (3, 4), (7, 0))]
    assert pts.t_ns.tolist() == expected
    assert pts.return_id.tolist() == [0, 1, 1]
    assert expected[0] == expected[1]  # a dual pair fires once


def test_year_zero_means_big_endian_unix_seconds():
    secs = 1_700_000_123
    pkt = make_packet({(7, 0): (100, 1)}, utc=(0, 0, *secs.to_bytes(4, "big")), us=250)
    assert check_packet(pkt) is None
    assert parse_header(pkt).time_ns == secs * 10**9 + 250_000
    assert packet_time_ns((0, 0, *secs.to_bytes(4, "big")), 250) == secs * 10**9 + 250_000
    pts = decode_packets(pkt, flat_calibration())
    assert pts.packet_time_ns.tolist() == [secs * 10**9 + 250_000]
    assert pts.t_ns.tolist() == [secs * 10**9 + 250_000 + 5632 + 368]


def test_dual_return_dedupe_and_threshold():
    units = {(0, 0): (2500, 50), (1, 0): (2500, 50),  # identical: one point, the odd block
             (0, 1): (2500, 50), (1, 1): (3000, 50),  # different distance: both
             (0, 2): (2500, 50), (1, 2): (2500, 60),  # different reflectivity: both
             (0, 3): (2500, 50), (1, 3): (2510, 50)}  # 4 cm apart
    pkt = make_packet(units, return_mode=0x39)
    pts = decode_packets(pkt, flat_calibration())
    got = sorted(zip(pts.channel.tolist(), pts.return_id.tolist(), strict=True))
    assert got == [(0, 1), (1, 0), (1, 1), (2, 0), (2, 1), (3, 0), (3, 1)]
    pts = decode_packets(pkt, flat_calibration(), dual_return_distance_threshold_m=0.1)
    got = sorted(zip(pts.channel.tolist(), pts.return_id.tolist(), strict=True))
    assert got == [(0, 1), (1, 0), (1, 1), (2, 1), (3, 1)]
    # The same bytes in single-return mode keep every block as its own return.
    assert len(decode_packets(make_packet(units, return_mode=0x37), flat_calibration())) == 8


def test_range_clamp_and_zero_distance():
    pkt = make_packet({(0, 0): (0, 9), (0, 1): (12, 9), (0, 2): (13, 9), (0, 3): (29999, 9),
                       (0, 4): (30000, 9)})
    pts = decode_packets(pkt, flat_calibration())  # 0.05 .. 120 m
    # 12 * 4 mm < 5 cm; 30000 * 0.004f is 120.00001 in float32 (nebula's arithmetic) > 120 m.
    assert pts.channel.tolist() == [2, 3]
    pts = decode_packets(pkt, flat_calibration(), min_range_m=0.0, max_range_m=200.0)
    assert pts.channel.tolist() == [1, 2, 3, 4]  # a zero distance is never a point


def test_firetime_correction_turns_azimuth():
    calib = flat_calibration()
    pkt = make_packet({(0, 10): (2500, 1)}, azimuths=(4500,) * 8, rpm=600)
    plain = decode_packets(pkt, calib, frame="native").xyz[0]
    fixed = decode_packets(pkt, calib, frame="native", firetime_correction=True).xyz[0]
    shift = (6 + 1.512 * 10) * 600 * 6e-6  # degrees the head turns during the channel delay
    assert math.degrees(math.atan2(plain[0], plain[1])) == pytest.approx(45.0, abs=1e-5)
    assert math.degrees(math.atan2(fixed[0], fixed[1])) == pytest.approx(45.0 + shift, abs=1e-5)


def test_validation_reasons_scalar_and_vectorised():
    good = make_packet({(0, 0): (100, 1)})

    def patched(offset: int, value: bytes) -> bytes:
        return good[:offset] + value + good[offset + len(value):]

    cases = {
        "bad_sop": patched(0, b"\xff\xee"),
        "bad_version": patched(2, b"\x04\x03"),
        "bad_layout": patched(6, b"\x28"),
        "bad_return_mode": patched(1062, b"\x40"),
        "bad_dis_unit": patched(9, b"\x00"),
        "bad_azimuth": patched(12 + 130 * 3, struct.pack("<H", 36000)),
        "bad_time": patched(1066, b"\x0d"),  # month 13
    }
    cases["bad_return_mode_count"] = patched(10, b"\x02")  # single mode, two returns
    buf = b"".join([good, *cases.values()])
    reasons = validate_packets(as_packets(buf))
    names = [REASONS[r] for r in reasons]
    expected = ["ok", *[k.replace("_count", "") for k in cases]]
    assert names == expected
    assert [check_packet(p) or "ok" for p in [good, *cases.values()]] == expected
    assert check_packet(good[:100]) == "short"
    assert check_packet(good + b"\0") == "long"
    pts = decode_packets(buf, flat_calibration())
    assert len(pts) == 1
    assert pts.accepted.tolist() == [True] + [False] * len(cases)
    assert sum(pts.rejected_counts().values()) == len(cases)


# -- the frame assembler ------------------------------------------------------------------

def feed_all(assembler: FrameAssembler, payloads, times) -> list:
    return [f for p, t in zip(payloads, times, strict=True)
            if (f := assembler.feed(p, t)) is not None]


def test_assembler_counts_and_drops_malformed(real):
    payloads, times, cal, _ = real
    rng = np.random.default_rng(1)
    garbage_bytes = bytearray(rng.integers(0, 256, 1080, dtype=np.uint8).tobytes())
    garbage_bytes[0] = 0
    bad = {"rejected_short": payloads[0][:200], "rejected_long": payloads[0] + b"\x00",
           "rejected_bad_sop": b"\x00" + payloads[0][1:], "rejected_bad_version":
           payloads[0][:2] + b"\x05\x01" + payloads[0][4:]}
    mixed_p, mixed_t = [], []
    for i, (p, t) in enumerate(zip(payloads, times, strict=True)):
        mixed_p.append(p)
        mixed_t.append(t)
        if i % 100 == 50:
            for junk in [*bad.values(), bytes(garbage_bytes), b""]:
                mixed_p.append(junk)
                mixed_t.append(t)
    counters: Counter[str] = Counter()
    assembler = FrameAssembler.from_options("xt32", real_options(real), counters=counters)
    frames = feed_all(assembler, mixed_p, mixed_t)
    assert [len(f) for f in frames] == [62826, 63058, 63040, 63021]
    assert [f.complete for f in frames] == [False, True, True, True]
    # 20 of each; the random bytes add to bad_sop and the empty datagrams to short.
    assert {k: v for k, v in counters.items() if k.startswith("rejected_")} == {
        "rejected_short": 40, "rejected_long": 20, "rejected_bad_sop": 40,
        "rejected_bad_version": 20}
    assert counters["packets"] == 2000 + 20 * 6
    assert counters["frames"] == 4
    assert counters["frames_incomplete"] == 1


def test_sequence_gap_and_duplicates(real):
    payloads, times, _, _ = real
    keep = [i for i in range(2000) if i != 1200]  # a packet of the third rotation lost
    counters: Counter[str] = Counter()
    assembler = FrameAssembler.from_options("xt32", real_options(real), counters=counters)
    frames = feed_all(assembler, [payloads[i] for i in keep], [times[i] for i in keep])
    assert [f.complete for f in frames] == [False, True, False, True]
    assert counters["packets_lost"] == 1
    assert counters["sequence_gaps"] == 1
    counters.clear()
    assembler = FrameAssembler.from_options("xt32", real_options(real), counters=counters)
    doubled = [p for p in payloads for _ in (0, 1)]
    frames = feed_all(assembler, doubled, [t for t in times for _ in (0, 1)])
    assert [len(f) for f in frames] == [62826, 63058, 63040, 63021]
    assert counters["duplicates"] == 2000


def test_unsynced_sensor_clock_falls_back_to_host_time(real):
    payloads, times, _, _ = real
    # The capture's sensor clock says 2019; its receive times say 2023.
    host0 = time.time_ns()
    host = [host0 + (t - times[0]) for t in times]
    assembler = FrameAssembler.from_options("xt32", real_options(real))
    frames = feed_all(assembler, payloads, host)
    assert all(f.time_quality == TimeQuality.HOST for f in frames)
    assert assembler.counters["clock_host_frames"] == 4
    for f in frames:
        assert abs(f.stamp_ns - host0) < 1e9
        assert abs(f.t_ns.max() - host[-1]) < 1e9
        assert 99e6 < f.t_ns.max() - f.t_ns.min() < 101e6 or not f.complete


def test_synced_sensor_clock_is_kept(real):
    payloads, times, _, _ = real
    now = time.time()
    date = time.gmtime(now)
    utc = bytes([date.tm_year - 1900, date.tm_mon, date.tm_mday, date.tm_hour, date.tm_min,
                 date.tm_sec])
    # Rewrite each packet's date to now (keeping its µs field), then feed at host time.
    synced = [p[:1065] + utc + p[1071:] for p in payloads[:600]]
    assembler = FrameAssembler.from_options("xt32", real_options(real))
    frames = feed_all(assembler, synced, [time.time_ns()] * len(synced))
    assert frames
    assert frames[0].time_quality == TimeQuality.SENSOR
    assert frames[0].stamp_ns == frames[0].t_ns.min()
    assert abs(frames[0].stamp_ns - int(now) * 10**9) < 2 * 10**9


def test_flush_returns_the_open_rotation(real):
    frames = list(replay_pcap(real[2].parent / "xt32_dual_4scans.pcap", real_options(real),
                              include_partial=True))
    assert len(frames) == 5
    assert not frames[-1].complete
    # Only the points after the last crossing: none of rotation 3's points come again.
    batch = decode_packets(b"".join(real[0]), Xt32Calibration.load(real[2]))
    assert len(frames[-1]) == int((batch.turn == 4).sum()) == 187
    np.testing.assert_array_equal(frames[-1].xyz, batch.xyz[batch.turn == 4])


def test_overflow_flush_loses_and_repeats_nothing(real):
    payloads, times, _, _ = real
    counters: Counter[str] = Counter()
    assembler = FrameAssembler(  # a rotation is 500 packets: every one overflows once
        "xt32", Xt32Calibration.load(real[2]), counters=counters, max_packets=300)
    frames = feed_all(assembler, payloads, times)
    frames.append(assembler.flush())
    assert counters["rotation_overflows"] == 4
    assert not any(f.complete for f in frames)
    batch = decode_packets(b"".join(payloads), Xt32Calibration.load(real[2]))
    assert sum(len(f) for f in frames) == len(batch)
    ours = np.concatenate([f.xyz for f in frames])

    def rows(a: np.ndarray) -> np.ndarray:
        return a[np.lexsort(a.T)]

    np.testing.assert_array_equal(rows(ours), rows(batch.xyz))


# -- calibration files --------------------------------------------------------------------

def test_calibration_files(real):
    el, az, src = load_angles(real[2])
    assert el[0] == pytest.approx(14.972363)
    assert az[0] == pytest.approx(0.082385)
    assert src.endswith("PandarXT32.csv")
    assert el.shape == az.shape == (32,)
    nel, naz, _ = nominal_angles()
    assert nel.tolist() == [15.0 - i for i in range(32)]
    assert not naz.any()
    ft, _ = nominal_firetimes()
    np.testing.assert_allclose(ft, 6 + 1.512 * np.arange(32))


def test_calibration_parsing_rules():
    lines = ["Channel,Elevation,Azimuth"] + [f"{c},{16 - c}.5,0.0{c % 10}" for c in range(1, 33)]
    text = "\ufeff" + "\r\n".join(lines[:5] + ["a comment line", "1,2", "x,y,z,w"] + lines[5:])
    el, az = parse_angles(text)
    assert el[0] == 15.5
    assert az[2] == pytest.approx(0.03)
    with pytest.raises(CalibrationError, match=r"cal\.csv, line 3: elevation 'abc'"):
        parse_angles("\n".join(lines[:2] + ["2,abc,0"] + lines[3:]), "cal.csv")
    with pytest.raises(CalibrationError, match=r"channel\(s\) \[32\]"):
        parse_angles("\n".join(lines[:-1]), "cal.csv")
    with pytest.raises(CalibrationError, match="appears twice"):
        parse_angles("\n".join([*lines, "3,1,1"]), "cal.csv")
    with pytest.raises(CalibrationError, match="outside 1..32"):
        parse_angles("\n".join([*lines, "33,1,1"]), "cal.csv")
    ft = parse_firetimes("\ufeffChannel,fire time(us)\r\n" + "\r\n".join(
        f"{c},{c * 0.5}" for c in range(1, 33)))
    assert ft[31] == 16.0


def test_bad_calibration_file_is_a_config_error(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("Channel,Elevation,Azimuth\n1,15,zero\n")
    with pytest.raises(ValidationError, match=r"bad\.csv, line 2"):
        Xt32Options(calibration=bad)
    with pytest.raises(ValidationError, match="cannot read"):
        Xt32Options(calibration=tmp_path / "missing.csv")


# -- options, plugin, UDP driver ----------------------------------------------------------

def test_options_and_registration(real):
    assert Xt32Options.ROLE == "lidar"
    with pytest.raises(ValidationError):
        Xt32Options(listen="no-port-here")
    with pytest.raises(ValidationError):
        Xt32Options(min_range_m=10, max_range_m=5)
    with pytest.raises(ValidationError):
        Xt32Options(colour="red")
    registry = build_registry(load_entry_points=False,
                              builtins=("drivers.hesai_xt32", "plugins.strategies.lidar"))
    entry = registry.drivers.get("hesai_xt32")
    assert entry.options is Xt32Options
    cfg = validate_config({"sensors": {"gnss_like": {"driver": "hesai_xt32", "listen": ":2369"},
                                       "bow": {"driver": "hesai_xt32",
                                               "calibration": str(real[2])}}}, registry)
    driver = entry.factory(cfg.sensors["bow"])
    assert isinstance(driver, Xt32Driver)
    assert driver.notes["calibration"] == str(real[2])
    with pytest.raises(ConfigError, match="sensors.bow.listen"):
        validate_config({"sensors": {"bow": {"driver": "hesai_xt32", "listen": "x:99999"}}},
                        registry)


def make_driver(listen: str, real) -> Xt32Driver:
    return Xt32Driver(SensorSpec("lidar_bow", "hesai_xt32", Mount(),
                                 Xt32Options(listen=listen, calibration=real[2])))


def test_udp_loopback_publishes_frames(real, udp_port):
    payloads = real[0]
    driver = make_driver(f"127.0.0.1:{udp_port}", real)
    frames: list = []

    async def main() -> None:
        task = asyncio.create_task(driver.run(frames.append))
        for _ in range(1000):  # until the socket is bound
            if "listen" in driver.notes:
                break
            await asyncio.sleep(0.005)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for i, p in enumerate(payloads):
                tx.sendto(p, ("127.0.0.1", udp_port))
                if i % 25 == 24:
                    await asyncio.sleep(0.001)
        for _ in range(500):
            if len(frames) >= 4:
                break
            await asyncio.sleep(0.01)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(asyncio.wait_for(main(), 20))
    assert len(frames) >= 3
    assert all(f.sensor == "lidar_bow" and f.time_quality == TimeQuality.HOST for f in frames)
    assert driver.notes["rcvbuf_granted"] > 0
    assert driver.counters["frames"] == len(frames)
    assert driver.last_message_mono is not None
    assert "kernel_drops" in driver.counters  # read from /proc/net/udp
    if driver.counters["packets"] == 2000:  # no datagram lost on the way
        assert [len(f) for f in frames] == [62826, 63058, 63040, 63021]


def test_unbindable_address_raises_device_open_error(real):
    driver = make_driver("192.0.2.55:2368", real)  # TEST-NET-1, not an address of this host
    with pytest.raises(DeviceOpenError):
        asyncio.run(driver.run(lambda m: None))


def test_socket_error_raises_driver_error(real, monkeypatch, udp_port):
    import drivers.hesai_xt32.driver as mod

    real_open = mod.open_sourced_receiver

    async def failing_open(host, port, on_datagram, on_error, rcvbuf):
        result = await real_open(host, port, on_datagram, on_error, rcvbuf=rcvbuf)
        asyncio.get_running_loop().call_later(0.05, on_error, OSError(101, "Network is unreachable"))
        return result

    monkeypatch.setattr(mod, "open_sourced_receiver", failing_open)
    driver = make_driver(f"127.0.0.1:{udp_port}", real)
    with pytest.raises(DriverError, match="unreachable"):
        asyncio.run(asyncio.wait_for(driver.run(lambda m: None), 5))
