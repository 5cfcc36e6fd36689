"""Ouster driver: frame assembly by frame id (lost, late, duplicate and reordered packets), CRC
policy by firmware, metadata mismatches reported once, the timestamp modes, a fuzz of 10^5
random and mutated datagrams, and the live UDP path (loopback, re-bind, HTTP metadata).
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import socket
import time
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from drivers.ouster import OusterDecoder, OusterDriver, OusterOptions, load_metadata, replay_pcap
from drivers.ouster.assembler import FrameAssembler
from drivers.ouster.crc import crc64_xz
from drivers.ouster.metadata import RNG19, MetadataError, parse_metadata
from drivers.ouster.protocol import layout_for
from edge.config import Mount, SensorSpec, validate_config
from edge.errors import ConfigError, DeviceOpenError, DriverError
from edge.messages import ImuSample, PointCloud, TimeQuality
from edge.pcap import read_udp
from edge.plugins import build_registry
from tests.conftest import free_udp_port
from tests.test_ouster_decode import build_frame, synthetic_info
from tests.test_ouster_metadata import FakeSensor

DATA = "ouster"
OS1 = ("OS-1-64_1024x10_fw20.pcap", "OS-1-64_sensor_config_reduced.json")
OS1_32 = ("OS-1-32-G_v2.1.1_1024x10.pcap", "OS-1-32-G_v2.1.1_1024x10.json")
OS2 = ("OS-2-128-U1_v2.3.0_1024x10.pcap", "OS-2-128-U1_v2.3.0_1024x10.json")
SHOT = ("shot_limiting_test.pcap", "shot_limiting_test.json")


def recording(recordings, which):
    """(lidar payloads, IMU payloads, capture times of the lidar ones, metadata path)."""
    pcap, meta = recordings / DATA / which[0], recordings / DATA / which[1]
    info = load_metadata(meta)
    pkts = list(read_udp(pcap))
    lidar = [p for p in pkts if p.dst_port == (info.udp_port_lidar or 7502)]
    imu = [p.payload for p in pkts if p.dst_port == (info.udp_port_imu or 7503)]
    return [p.payload for p in lidar], imu, [p.t_ns for p in lidar], meta


def with_frame_id(payload: bytes, fid: int, legacy: bool, crc: bool = False) -> bytes:
    data = bytearray(payload)
    if legacy:
        col = len(data) // 16
        for k in range(16):
            data[k * col + 10:k * col + 12] = fid.to_bytes(2, "little")
    else:
        data[2:4] = fid.to_bytes(2, "little")
        if crc:
            data[-8:] = crc64_xz(bytes(data[:-8])).to_bytes(8, "little")
    return bytes(data)


def feed_all(target, payloads, t_ns=None) -> list:
    t_ns = t_ns or [time.time_ns()] * len(payloads)
    return [f for p, t in zip(payloads, t_ns, strict=True) for f in target.feed(p, t)]


def assembler(meta, **kw) -> FrameAssembler:
    info = meta if not hasattr(meta, "suffix") else load_metadata(meta)
    return FrameAssembler("os", info, **kw)


# -- frame assembly -----------------------------------------------------------------------------

def test_complete_frame_is_delivered_on_its_last_packet(recordings):
    payloads, _, times, meta = recording(recordings, OS1)
    asm = assembler(meta)
    assert feed_all(asm, payloads[:-1], times[:-1]) == []
    (frame,) = asm.feed(payloads[-1], times[-1])
    assert frame.complete
    assert frame.frame_id == 189
    assert len(frame) == 16749
    assert asm.counters["accepted"] == 64
    assert asm.counters["frames"] == 1
    assert asm.flush() is None


def test_missing_packet_gives_a_partial_frame_on_the_next_frame(recordings):
    payloads, _, _, meta = recording(recordings, OS1)
    full = feed_all(assembler(meta), payloads)[0]
    asm = assembler(meta)
    lost = payloads[:10] + payloads[11:]
    assert feed_all(asm, lost) == []  # waits: the frame may still complete
    nxt = with_frame_id(payloads[0], 190, legacy=True)
    (partial,) = asm.feed(nxt, time.time_ns())
    assert not partial.complete
    assert partial.frame_id == 189
    assert asm.counters["packets_missing"] == 1
    assert asm.counters["frames_incomplete"] == 1
    single = assembler(meta)  # packet 10 alone: the points the partial frame lacks
    (alone,) = feed_all(single, [payloads[10]]) or [single.flush()]
    assert len(partial) == len(full) - len(alone)
    assert len(alone) > 0
    ours = {tuple(p) for p in partial.xyz.tolist()}
    assert ours <= {tuple(p) for p in full.xyz.tolist()}
    assert not ours & {tuple(p) for p in alone.xyz.tolist()}
    # The rest of the next frame: one packet so far, delivered by flush as partial.
    last = asm.flush()
    assert last.frame_id == 190
    assert not last.complete


def test_late_duplicate_and_reordered_packets(recordings):
    payloads, _, _, meta = recording(recordings, OS2)
    full = feed_all(assembler(meta), payloads)[0]
    order = np.random.default_rng(4).permutation(64)
    asm = assembler(meta)
    shuffled = feed_all(asm, [payloads[i] for i in order])
    assert len(shuffled) == 1
    assert shuffled[0].complete
    np.testing.assert_array_equal(shuffled[0].xyz, full.xyz)  # placed by measurement id
    np.testing.assert_array_equal(shuffled[0].channel, full.channel)
    assert feed_all(asm, payloads[:3]) == []  # the same frame again: late, dropped
    assert asm.counters["late_packets"] == 3
    asm2 = assembler(meta)
    feed_all(asm2, payloads[:5] + payloads[:5])
    assert asm2.counters["duplicates"] == 5
    assert asm2.counters["accepted"] == 5


def test_frame_id_gaps_are_counted_and_wrap(recordings):
    payloads, _, _, meta = recording(recordings, OS2)
    asm = assembler(meta)
    for fid in (65533, 65534, 65535, 0, 3):
        assert len(feed_all(asm, [with_frame_id(p, fid, False) for p in payloads])) == 1
    assert asm.counters["frames_lost"] == 2  # 1 and 2
    assert asm.counters["frames"] == 5


def test_column_window_sets_which_packets_make_a_frame():
    info = synthetic_info(RNG19, 32, extra={"data_format": {"udp_profile_lidar": RNG19,
                                                            "column_window": [1000, 200]}})
    payloads, _ = build_frame(layout_for(info), 1024)
    window = payloads[62:] + payloads[:13]  # columns 992..1023 and 0..207
    asm = assembler(info)
    frames = feed_all(asm, window)
    assert len(frames) == 1
    assert frames[0].complete
    assert set(np.unique(frames[0].channel).tolist()) <= set(range(32))


# -- CRC ----------------------------------------------------------------------------------------

def test_crc_policy_follows_the_firmware(recordings):
    (fw32,), _, _, meta = recording(recordings, SHOT)
    bad = bytearray(fw32)
    bad[4000] ^= 1
    asm = assembler(meta)
    assert feed_all(asm, [bytes(bad)]) == []
    assert asm.counters["rejected_crc"] == 1
    assert asm.counters["crc_mismatch"] == 1
    assert len(feed_all(asm, [fw32]) + [asm.flush()]) == 1
    assert asm.counters["crc_ok"] == 1
    off = assembler(meta, verify_crc=False)
    feed_all(off, [bytes(bad)])
    assert off.counters["accepted"] == 1
    assert "crc_mismatch" not in off.counters
    # fw 2.3: the placeholder footer is counted; another footer is a counted mismatch, kept.
    payloads, _, _, meta23 = recording(recordings, OS2)
    asm = assembler(meta23)
    odd = payloads[0][:-8] + bytes(8)
    frames = feed_all(asm, [odd, *payloads[1:]])
    assert len(frames) == 1
    assert frames[0].complete
    assert asm.counters["crc_placeholder"] == 63
    assert asm.counters["crc_mismatch"] == 1
    assert "rejected_crc" not in asm.counters


# -- metadata mismatches: once each -------------------------------------------------------------

def _mismatch_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "disagree with the metadata" in
            r.getMessage()]


@pytest.mark.parametrize(("packets", "meta", "kind", "text"), [
    (OS1, OS2[1], "profile", "12608-byte packets look like LEGACY with 64 channels"),
    (OS1_32, OS1[1], "channels", "look like LEGACY with 32 channels"),
])
def test_wrong_packets_are_reported_once(recordings, caplog, packets, meta, kind, text):
    payloads, _, _, _ = recording(recordings, packets)
    notes: dict = {}
    asm = assembler(recordings / DATA / meta, notes=notes)
    with caplog.at_level(logging.WARNING):
        assert feed_all(asm, payloads * 3) == []
    assert asm.counters[f"mismatch_{kind}"] == 192
    assert asm.counters["rejected_size"] == 192
    assert list(notes["mismatch"]) == [kind]
    assert text in notes["mismatch"][kind]
    assert len(_mismatch_warnings(caplog)) == 1


def test_lidar_mode_mismatches_are_reported_once(recordings, caplog, tmp_path):
    payloads, _, _, meta = recording(recordings, OS2)
    doc = json.loads(meta.read_text())
    doc["lidar_mode"] = "512x10"
    doc["data_format"].update(columns_per_frame=512, column_window=[0, 511])
    doc = json.dumps(doc)
    narrow = tmp_path / "512.json"
    narrow.write_text(doc)
    notes: dict = {}
    fast = tmp_path / "20hz.json"
    fast.write_text(meta.read_text().replace('"1024x10"', '"1024x20"'))
    notes_fast: dict = {}
    with caplog.at_level(logging.WARNING):
        feed_all(assembler(narrow, notes=notes), [
            with_frame_id(p, fid, False) for fid in (1, 2, 3) for p in payloads])
        frames = feed_all(assembler(fast, notes=notes_fast), [
            with_frame_id(p, fid, False) for fid in (1, 2, 3) for p in payloads])
    # 512x10 metadata, 1024x10 sensor: ids past 511, and 512 columns pass in half the time.
    assert re.match(r"measurement ids reach \d+, but the metadata says 512 columns per frame",
                    notes["mismatch"]["columns_per_frame"])
    assert "512 columns take 50." in notes["mismatch"]["frame_rate"]
    assert "1024x20 (50.0 ms per frame)" in notes_fast["mismatch"]["frame_rate"]
    assert list(notes_fast["mismatch"]) == ["frame_rate"]
    assert len(frames) == 3  # still decoded: the geometry does not depend on the rate
    assert len(_mismatch_warnings(caplog)) == 3


def test_serial_and_init_id_mismatches(recordings, tmp_path):
    payloads, _, _, meta = recording(recordings, OS2)
    other = tmp_path / "other.json"
    other.write_text(meta.read_text().replace("992210000957", "992210000958").replace(
        "5431293", "5431294"))
    notes: dict = {}
    asm = assembler(other, notes=notes)
    feed_all(asm, payloads)
    assert "mismatch" not in notes  # said once seen in three frames
    feed_all(asm, [with_frame_id(p, fid, False) for fid in (1, 2) for p in payloads])
    assert set(notes["mismatch"]) == {"serial", "init_id"}
    assert "992210000957" in notes["mismatch"]["serial"]
    assert "re-initialised" in notes["mismatch"]["init_id"]
    clean: dict = {}
    feed_all(assembler(meta, notes=clean), payloads)
    assert "mismatch" not in clean


def test_shot_limiting_and_thermal_state_in_notes(recordings):
    (fw32,), _, _, meta = recording(recordings, SHOT)
    notes: dict = {}
    asm = assembler(meta, notes=notes)
    feed_all(asm, [fw32])
    asm.flush()
    assert notes["shot_limiting"] == "IMMINENT"
    assert notes["thermal_shutdown"] == "IMMINENT"


# -- time ---------------------------------------------------------------------------------------

def _timed_info(mode: str | None, **config):
    extra = {"timestamp_mode": mode} if mode else {}
    doc = {"beam_intrinsics": {"beam_altitude_angles": np.linspace(20, -20, 16).tolist(),
                               "beam_azimuth_angles": [0.0] * 16},
           "lidar_data_format": {"columns_per_frame": 1024, "udp_profile_lidar": RNG19},
           "sensor_info": {"build_rev": "v3.1.0"},
           "config_params": {"lidar_mode": "1024x10", **extra, **config}}
    return parse_metadata(doc)


@pytest.mark.parametrize(("mode", "config", "ahead_s", "quality"), [
    ("TIME_FROM_SYNC_PULSE_IN", {}, 0, TimeQuality.GNSS),  # PPS + NMEA: UTC
    ("TIME_FROM_SYNC_PULSE_IN", {"nmea_leap_seconds": 37}, 37, TimeQuality.GNSS),  # TAI
    ("TIME_FROM_PTP_1588", {}, 37, TimeQuality.GNSS),  # PTP carries TAI
    (None, {}, 0, TimeQuality.SENSOR),
    ("TIME_FROM_PTP_1588", {}, None, TimeQuality.HOST),  # PTP not locked yet: 1970-ish
    ("TIME_FROM_INTERNAL_OSC", {}, 0, TimeQuality.HOST),  # counts from power-on: never trusted
])
def test_timestamp_modes(caplog, mode, config, ahead_s, quality):
    info = _timed_info(mode, **config)
    host = time.time_ns()
    ts0 = host - 150_000_000 + (ahead_s or 0) * 10**9 if ahead_s is not None else 5 * 10**9
    payloads, _ = build_frame(layout_for(info), 1024, ts0=ts0)
    asm = assembler(info)
    with caplog.at_level(logging.WARNING):
        frames = feed_all(asm, payloads * 1, [host] * 64)
        frames += feed_all(asm, [with_frame_id(p, 8, False, crc=True) for p in payloads],
                           [host + 10**8] * 64)
    assert [f.time_quality for f in frames] == [quality, quality]
    f = frames[0]
    span = int(f.t_ns.max() - f.t_ns.min())
    assert 99e6 < span < 100.1e6  # per-point column times survive the offset
    assert f.stamp_ns == int(f.t_ns.min())
    if quality == TimeQuality.HOST:
        assert abs(int(f.t_ns.max()) - host) < 10**6  # the last column arrived at ``host``
        assert len([r for r in caplog.records if "host receive time" in r.getMessage()]) == 1
    else:
        assert f.stamp_ns == ts0 - ahead_s * 10**9  # on UTC


def test_host_offset_follows_the_fastest_packets():
    info = _timed_info("TIME_FROM_INTERNAL_OSC")
    asm = assembler(info)
    clock = asm.clock
    base = 10**18
    step = 10_000_000  # 10 ms of sensor time: the offset may rise 10 us (1000 ppm)
    jitter = [300_000, 50_000, 900_000, 200_000, 40_000]
    offsets = [clock.verdict(step * i, base + step * i + j).offset_ns - base
               for i, j in enumerate(jitter)]
    assert offsets == [300_000, 50_000, 60_000, 70_000, 40_000]
    assert clock.verdict(0, base + 10**10).offset_ns == base + 10**10  # a jump restarts it
    assert asm.counters["clock_resets"] == 1


# -- fuzz ---------------------------------------------------------------------------------------

FUZZ_N = 100_000


def _fuzz_packets(rng, bases: list[bytes], n: int, with_fid: bool = True) -> list[bytes]:
    """Bit flips, truncations, extensions, random bytes of the right size, junk, header
    rewrites and untouched packets: generated from vectorised draws."""
    size = len(bases[0])
    kind = rng.choice(7, n, p=[0.35, 0.12, 0.1, 0.15, 0.1, 0.03 if with_fid else 0.0,
                               0.15 if with_fid else 0.18])
    base = rng.integers(0, len(bases), n)
    flips = rng.integers(0, size * 8, (n, 8))
    nflip = rng.integers(1, 9, n)
    cut = rng.integers(0, size, n)
    pool = rng.integers(0, 256, size * 4, dtype=np.uint8).tobytes()
    start = rng.integers(0, size * 3, n)
    out = []
    for i in range(n):
        k, b = kind[i], bases[base[i]]
        if k == 0:
            data = bytearray(b)
            for pos in flips[i, :nflip[i]].tolist():
                data[pos >> 3] ^= 1 << (pos & 7)
            out.append(bytes(data))
        elif k == 1:
            out.append(b[:cut[i]])
        elif k == 2:
            out.append(b + pool[start[i]:start[i] + 1 + cut[i] % 64])
        elif k == 3:
            out.append(pool[start[i]:start[i] + size])
        elif k == 4:
            out.append(pool[start[i]:start[i] + cut[i] % 100])
        elif k == 5:  # a packet of another frame, or one whose measurement ids moved
            data = bytearray(b)
            at = int(flips[i, 0]) % 2
            data[2 + 8 * at:4 + 8 * at] = int(flips[i, 1] % 65536).to_bytes(2, "little")
            out.append(bytes(data))
        else:
            out.append(b)
    return out


def test_fuzz_nothing_escapes_and_everything_is_counted(recordings):
    rng = np.random.default_rng(2024)
    os1, imu1, _, meta1 = recording(recordings, OS1)
    os2, _, _, meta2 = recording(recordings, OS2)
    (fw32,), _, _, meta3 = recording(recordings, SHOT)
    cases = [(meta1, os1, imu1, 60_000), (meta2, os2, [], 32_000), (meta3, [fw32], [], 4_000)]
    total = 0
    for meta, lidar, imu, n in cases:
        dec = OusterDecoder("fuzz", load_metadata(meta))
        c = dec.counters
        frames = 0
        for p in _fuzz_packets(rng, lidar, n):
            frames += len(dec.feed("lidar", p, 1))
        for p in _fuzz_packets(rng, imu or [bytes(48)], n // 10, with_fid=False):
            dec.feed("imu", p, 1)
        frames += len(dec.flush())
        total += n + n // 10
        rejected = sum(v for k, v in c.items() if k.startswith("rejected_"))
        assert c["packets"] == n == (c["accepted"] + c["duplicates"] + c["late_packets"]
                                     + c["stale_or_foreign"] + rejected)
        assert c["imu_packets"] == n // 10 == c["imu_accepted"] + c["imu_rejected"]
        assert frames == c["frames"] > 0
        assert rejected > n // 5
        assert c["rejected_size"] > 0
        assert "internal_errors" not in c
    assert total >= FUZZ_N


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=30_000), st.sampled_from(["lidar", "imu", "other"]))
def test_arbitrary_bytes_never_raise(data, stream):
    dec = _HYPOTHESIS_DECODER
    before = dec.counters["packets"] + dec.counters["imu_packets"]
    dec.feed(stream, data, 0)
    assert dec.counters["packets"] + dec.counters["imu_packets"] == before + (stream != "other")


_HYPOTHESIS_DECODER = OusterDecoder("h", synthetic_info(RNG19, 128))


# -- options and plugin -------------------------------------------------------------------------

def test_options_and_registration(recordings):
    meta = recordings / DATA / OS1[1]
    assert OusterOptions.ROLE == "lidar"
    o = OusterOptions(metadata=meta)
    assert (o.lidar_listen, o.imu_listen) == ("0.0.0.0:7502", "0.0.0.0:7503")
    assert OusterOptions(sensor_host="os-122406002141.local").metadata is None
    with pytest.raises(ValidationError, match="set metadata"):
        OusterOptions()
    with pytest.raises(ValidationError, match="cannot read metadata"):
        OusterOptions(metadata=recordings / DATA / "nope.json")
    with pytest.raises(ValidationError):
        OusterOptions(metadata=meta, lidar_listen="nope")
    with pytest.raises(ValidationError):
        OusterOptions(metadata=meta, min_range_m=5, max_range_m=1)
    with pytest.raises(ValidationError):
        OusterOptions(metadata=meta, colour="red")
    registry = build_registry(load_entry_points=False, builtins=("drivers.ouster",
                                                                 "plugins.strategies.lidar"))
    entry = registry.drivers.get("ouster")
    assert entry.options is OusterOptions
    cfg = validate_config({"sensors": {"mast": {"driver": "ouster", "metadata": str(meta),
                                                "imu_listen": None}}}, registry)
    driver = entry.factory(cfg.sensors["mast"])
    assert isinstance(driver, OusterDriver)
    assert driver.streams == ("lidar", "imu")
    with pytest.raises(ConfigError, match="sensors.mast"):
        validate_config({"sensors": {"mast": {"driver": "ouster"}}}, registry)


# -- the live UDP path --------------------------------------------------------------------------

def make_driver(meta=None, *, lidar_port: int, imu_port: int | None = None,
                host: str | None = None) -> OusterDriver:
    opts = OusterOptions(metadata=meta, sensor_host=host, lidar_listen=f"127.0.0.1:{lidar_port}",
                         imu_listen=None if imu_port is None else f"127.0.0.1:{imu_port}")
    return OusterDriver(SensorSpec("lidar_mast", "ouster", Mount(), opts))


async def _bound(driver: OusterDriver) -> None:
    for _ in range(1000):
        if "lidar_listen" in driver.notes:
            return
        await asyncio.sleep(0.005)


async def _send(payloads, port: int) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for i, p in enumerate(payloads):
            tx.sendto(p, ("127.0.0.1", port))
            if i % 8 == 7:
                await asyncio.sleep(0.001)


async def _wait(cond, timeout: float = 5.0) -> None:
    for _ in range(int(timeout / 0.01)):
        if cond():
            return
        await asyncio.sleep(0.01)


def test_udp_loopback_lidar_and_imu(recordings):
    payloads, imu, _, meta = recording(recordings, OS1)
    lp, ip = free_udp_port(), free_udp_port()
    driver = make_driver(meta, lidar_port=lp, imu_port=ip)
    frames: list = []
    samples: list = []
    tapped: list = []
    driver.tap = lambda name, stream, data, rx: tapped.append((name, stream, len(data)))

    async def main() -> None:
        task = asyncio.create_task(driver.run(
            lambda m: (frames if isinstance(m, PointCloud) else samples).append(m)))
        await _bound(driver)
        await _send(imu, ip)
        await _send(payloads, lp)
        await _wait(lambda: frames and driver.counters["imu_packets"] == 11)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(asyncio.wait_for(main(), 20))
    assert driver.counters["imu_packets"] == 11
    assert driver.counters["imu_samples"] == 11
    assert len(samples) == 11
    assert all(isinstance(m, ImuSample) for m in samples)
    assert driver.notes["imu"]["time_quality"] == "HOST"
    assert driver.notes["lidar_rcvbuf_granted"] > 0
    assert "lidar_kernel_drops" in driver.counters
    assert {s for _, s, _ in tapped} == {"lidar", "imu"}
    assert tapped[0][0] == "lidar_mast"
    assert len(tapped) == driver.counters["packets"] + driver.counters["imu_packets"]
    if driver.counters["packets"] == 64:  # nothing lost on loopback
        assert len(frames) == 1
        assert frames[0].complete
        assert len(frames[0]) == 16749
        assert frames[0].time_quality == TimeQuality.HOST
        assert abs(frames[0].stamp_ns - time.time_ns()) < 30 * 10**9
    # Replay through make_decoder gives what the live path gave.
    decoder = driver.make_decoder()
    replayed = [m for p in payloads for m in decoder.feed("lidar", p, time.time_ns())]
    if frames and frames[0].complete:
        np.testing.assert_array_equal(replayed[0].xyz, frames[0].xyz)


def test_driver_rebinds_after_its_socket_fails(recordings, monkeypatch):
    import drivers.ouster.driver as mod

    payloads, _, _, meta = recording(recordings, OS2)
    port = free_udp_port()
    driver = make_driver(meta, lidar_port=port)
    real_open = mod.open_sourced_receiver

    async def failing_open(host, port, on_datagram, on_error, rcvbuf):
        result = await real_open(host, port, on_datagram, on_error, rcvbuf=rcvbuf)
        asyncio.get_running_loop().call_later(0.05, on_error, OSError(100, "Network is down"))
        return result

    monkeypatch.setattr(mod, "open_sourced_receiver", failing_open)
    with pytest.raises(DriverError, match="Network is down"):
        asyncio.run(asyncio.wait_for(driver.run(lambda m: None), 5))
    monkeypatch.setattr(mod, "open_sourced_receiver", real_open)
    frames: list = []

    async def again() -> None:  # what the supervisor does: run the same driver again
        task = asyncio.create_task(driver.run(frames.append))
        await _bound(driver)
        await _send(payloads, port)
        await _wait(lambda: frames)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(asyncio.wait_for(again(), 20))
    assert frames
    assert frames[0].frame_id == 1259


def test_unbindable_address_is_a_device_open_error(recordings):
    opts = OusterOptions(metadata=recordings / DATA / OS1[1], lidar_listen="192.0.2.55:7502")
    driver = OusterDriver(SensorSpec("x", "ouster", Mount(), opts))
    with pytest.raises(DeviceOpenError, match="lidar packets on 192.0.2.55:7502"):
        asyncio.run(driver.run(lambda m: None))


def test_driver_fetches_metadata_over_http_and_flushes_on_silence(recordings):
    payloads, _, _, meta = recording(recordings, OS2)
    port = free_udp_port()
    frames: list = []
    with FakeSensor({"/api/v1/sensor/metadata": (200, meta.read_bytes())}) as sensor:
        driver = make_driver(host=sensor.host, lidar_port=port)

        async def main() -> None:
            task = asyncio.create_task(driver.run(frames.append))
            await _bound(driver)
            await _send(payloads[:20], port)  # then the sensor goes quiet mid-frame
            await _wait(lambda: frames)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

        asyncio.run(asyncio.wait_for(main(), 20))
    assert driver.notes["metadata"].endswith("/api/v1/sensor/metadata")
    assert frames
    assert not frames[0].complete
    assert driver.counters["flushed_on_silence"] == 1
    assert driver.make_decoder().info is driver.info  # fetched once, reused for replay


def test_unreachable_sensor_host_fails_the_run():
    with socket.socket() as closed:
        closed.bind(("127.0.0.1", 0))
        host = f"127.0.0.1:{closed.getsockname()[1]}"
    driver = make_driver(host=host, lidar_port=free_udp_port())
    with pytest.raises(MetadataError, match="not reachable"):
        asyncio.run(asyncio.wait_for(driver.run(lambda m: None), 10))
    assert issubclass(MetadataError, DriverError)


def test_replay_pcap_counts(recordings):
    counters: Counter[str] = Counter()
    frames = list(replay_pcap(recordings / DATA / OS2[0], recordings / DATA / OS2[1], counters=counters))
    assert len(frames) == 1
    assert counters["imu_samples"] == 10
    assert counters["packets"] == 64
    nested = parse_metadata((recordings / DATA / SHOT[1]).read_text())
    assert list(replay_pcap(recordings / DATA / SHOT[0], nested)) == []  # one packet: still open
