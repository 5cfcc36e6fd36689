"""The simulated Hesai XT32: packet layout against the reference and a real capture, geometry
decoded back with an independent decoder, timing, dual return, and UDP delivery."""

from __future__ import annotations

import asyncio
import calendar
import socket
import struct
from pathlib import Path

import numpy as np
import pytest

from edge.config import Mount
from simulators.clock import NS, SimClock
from simulators.device import SimDeviceSpec
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions, encode_packets
from simulators.raycast import SPRAY
from simulators.runner import parse_scenario
from simulators.world import World
from tests.conftest import drain_into
from tests.sim_geometry import distance_to_own_solids

T0 = 1_750_000_000 * NS + 123_000  # not on a whole millisecond on purpose
PCAP = Path("hesai/nebula_xt32_dual/xt32_dual_4scans.pcap")
CALIB = Path("hesai/nebula_xt32_dual/PandarXT32.csv")


def read_pcap_udp(path: Path) -> list[bytes]:
    """Classic pcap, Ethernet / IPv4 / UDP: the UDP payloads."""
    data = path.read_bytes()
    assert struct.unpack_from("<I", data)[0] == 0xA1B2C3D4
    off, out = 24, []
    while off + 16 <= len(data):
        incl = struct.unpack_from("<I", data, off + 8)[0]
        frame = data[off + 16: off + 16 + incl]
        off += 16 + incl
        ihl = (frame[14] & 0x0F) * 4
        if frame[12:14] == b"\x08\x00" and frame[23] == 17:
            out.append(frame[14 + ihl + 8:])
    return out


def decode(payloads: list[bytes] | np.ndarray, elev: np.ndarray, azoff: np.ndarray) -> dict:
    """Independent decoder from lidar-formats.md section 2 (offsets and formulas only)."""
    a = np.asarray(payloads if isinstance(payloads, np.ndarray) else
                   [np.frombuffer(p, np.uint8) for p in payloads], dtype=np.uint8)
    n = len(a)
    blocks = a[:, 12:12 + 8 * 130].reshape(n, 8, 130)
    az = blocks[:, :, 0].astype(np.int64) | (blocks[:, :, 1].astype(np.int64) << 8)
    units = blocks[:, :, 2:].reshape(n, 8, 32, 4)
    raw = units[..., 0].astype(np.int64) | (units[..., 1].astype(np.int64) << 8)
    refl = units[..., 2]
    n_ret = a[:, 10].astype(np.int64)
    secs = np.array([calendar.timegm((1900 + int(r[1065]), int(r[1066]), int(r[1067]),
                                      int(r[1068]), int(r[1069]), int(r[1070]))) for r in a])
    us = np.array([struct.unpack_from("<I", r.tobytes(), 1071)[0] for r in a])
    T = secs * NS + us * 1000
    b = np.arange(8)[None, :, None]
    c = np.arange(32)[None, None, :]
    t = (T[:, None, None] + 5632 - 50000 * ((7 - b) // n_ret[:, None, None]) + 368 + 1512 * c)
    r = raw * 4 / 1000.0
    alpha = np.radians(az[:, :, None] / 100.0 + azoff[None, None, :])
    w = np.radians(elev)[None, None, :]
    xyz = np.stack([r * np.cos(w) * np.sin(alpha), r * np.cos(w) * np.cos(alpha),
                    r * np.sin(w)], axis=-1)
    return {"xyz": xyz, "t": t, "raw": raw, "refl": refl, "az": az, "T": T}


def make(world_kw: dict, mount: Mount | None = None, **opts: object) -> HesaiXt32Sim:
    data = {"origin": {"lat": 63.44, "lon": 10.4}, "spray": {"points_per_frame": 0}, **world_kw}
    clock = SimClock(T0, speed=0)
    w = World(parse_scenario(data), clock.start_ns)
    spec = SimDeviceSpec("lidar", "hesai_xt32", mount or Mount(x=2.0, z=-2.5), None,
                         Xt32SimOptions(**opts))
    return HesaiXt32Sim(spec, w, clock)


def u16(p: bytes, off: int) -> int:
    return int(struct.unpack_from("<H", p, off)[0])


def u32(p: bytes, off: int) -> int:
    return int(struct.unpack_from("<I", p, off)[0])


# --- layout --------------------------------------------------------------------------------------

def test_encoder_layout_by_offsets() -> None:
    n = 3
    az = np.array([[0.0, 0.18, 0.36, 0.54, 0.72, 0.9, 1.08, 1.26]] * n) + [[0], [10], [359.9]]
    dist = np.zeros((n, 8, 32))
    dist[0, 0, 0], dist[0, 7, 31], dist[1, 3, 5] = 1.0, 123.456, np.inf
    refl = np.full((n, 8, 32), 77)
    t = np.array([1709251199_999_950_000, 1709251200_000_000_000, 1709251200_000_400_000])
    pk = encode_packets(az, dist, refl, t, seq0=4294967294, return_mode=0x37, rpm=600)
    assert pk.shape == (3, 1080)
    assert pk.dtype == np.uint8
    p0 = pk[0].tobytes()
    assert p0[0:2] == b"\xee\xff"
    assert p0[2:4] == b"\x06\x01"
    assert p0[4:6] == b"\x00\x00"
    assert (p0[6], p0[7], p0[8], p0[9], p0[10], p0[11]) == (32, 8, 0, 4, 1, 1)
    assert u16(p0, 12) == 0
    assert u16(p0, 12 + 130) == 18
    assert u16(p0, 12 + 7 * 130) == 126
    assert u16(p0, 14) == 250
    assert p0[16] == 77
    assert p0[17] == 0xFF
    assert u16(p0, 12 + 7 * 130 + 2 + 4 * 31) == round(123.456 / 0.004)
    assert u16(pk[1].tobytes(), 12 + 3 * 130 + 2 + 4 * 5) == 0  # inf: no return
    assert u16(pk[2].tobytes(), 12) == 35990
    assert u16(pk[2].tobytes(), 12 + 130) == 8
    assert p0[1052:1061] == bytes(9)
    assert p0[1061] == 0
    assert p0[1062] == 0x37
    assert u16(p0, 1063) == 600
    assert p0[1075] == 0x42
    assert tuple(p0[1065:1071]) == (124, 2, 29, 23, 59, 59)
    assert u32(p0, 1071) == 999950
    p1 = pk[1].tobytes()
    assert tuple(p1[1065:1071]) == (124, 3, 1, 0, 0, 0)
    assert u32(p1, 1071) == 0
    assert [u32(r.tobytes(), 1076) for r in pk] == [4294967294, 4294967295, 0]


def test_constant_bytes_match_a_real_xt32_packet(recordings: Path) -> None:
    real = read_pcap_udp(recordings / PCAP)
    assert len(real) == 2000
    assert {len(p) for p in real} == {1080}
    r = real[0]
    for mode in ("strongest", "dual"):
        f = make({}, return_mode=mode, rpm=600).render_frame(0)
        s = f.packets[0].tobytes()
        for off in (0, 1, 2, 3, 4, 5, 6, 7, 9, 11, 1075):
            assert s[off] == r[off], f"byte {off}"
        if mode == "dual":  # the capture is dual return
            assert (s[8], s[10], s[1062]) == (r[8], r[10], r[1062]) == (1, 2, 0x39)
            assert s[17] == r[17] == 0xFF  # per-unit reserved byte
    # the real capture's timing is what our timing reproduces: 200 us per dual packet
    T = decode(real[:10], np.zeros(32), np.zeros(32))["T"]
    assert set(np.diff(T) // 1000) <= {199, 200, 201}


# --- frames and timing ---------------------------------------------------------------------------

@pytest.mark.parametrize(("mode", "rpm", "n_packets", "step"), [
    ("strongest", 600, 250, 18), ("last", 600, 250, 18), ("dual", 600, 500, 18),
    ("strongest", 1200, 125, 36), ("dual", 1200, 250, 36)])
def test_frame_sizes_azimuths_sequence_and_times(mode: str, rpm: int, n_packets: int,
                                                 step: int) -> None:
    dev = make({}, return_mode=mode, rpm=rpm)
    f0, f1 = dev.render_frame(0), dev.render_frame(1)
    assert f0.packets.shape == (n_packets, 1080)
    d = decode(np.concatenate([f0.packets, f1.packets]), dev.elevation, dev.azimuth_offset)
    az = d["az"][:n_packets].ravel()
    if mode == "dual":
        assert np.array_equal(d["az"][:, 0::2], d["az"][:, 1::2])
        az = az[0::2]
    assert az[0] == 0
    assert np.all(np.diff(az) == step)
    assert az[-1] == 36000 - step
    seq = [u32(p.tobytes(), 1076) for p in np.concatenate([f0.packets, f1.packets])]
    assert seq == list(range(2 * n_packets))
    # decoded per-point times are the simulated firing times, to the nanosecond
    fires = np.concatenate([f0.firing_ns, f1.firing_ns])
    n_ret = 2 if mode == "dual" else 1
    t_first_channel = d["t"][:, ::n_ret, 0].ravel()
    assert np.array_equal(t_first_channel, fires + 6000)
    assert np.all(d["T"] % 1000 == 0)
    assert fires[0] >= T0
    assert fires[0] - T0 < 1000
    assert np.all(np.diff(fires) == 50_000)
    assert int(np.diff(d["T"])[0]) == 50_000 * 8 // n_ret


def test_points_land_on_the_target_solids() -> None:
    world_kw = {
        "own_ship": {"heading_deg": 30, "speed_mps": 3.0, "turn_rate_deg_s": 2.0,
                     "waves": {"roll_amp_deg": 4, "pitch_amp_deg": 2, "heave_amp_m": 0.4,
                               "period_s": 3}},
        "water": {"return_probability": 0.0},
        "targets": [
            {"id": "m", "class": "motor_boat", "position": {"range": 25, "bearing_deg": 60},
             "course_deg": 200, "speed_mps": 8},
            {"id": "y", "class": "sailing_boat", "position": {"range": 40, "bearing_deg": 300},
             "course_deg": 10, "speed_mps": 3},
            {"id": "b", "class": "buoy", "position": {"range": 15, "bearing_deg": 150}}]}
    mount = Mount(x=2.0, y=0.5, z=-2.5, yaw=20.0, pitch=3.0, roll=-2.0)
    # a pencil beam: the footprint's spread (up to R * divergence / 2 off the solid, see
    # tests/test_lidar_physics.py) would hide the geometry this measures
    dev = make(world_kw, mount, range_noise_m=0.0, beam_divergence_deg=0.0)
    f = dev.render_frame(3)
    d = decode(f.packets, dev.elevation, dev.azimuth_offset)
    valid = d["raw"].reshape(-1, 32) > 0
    label = f.label
    assert np.array_equal(valid, np.isfinite(f.range_m))
    assert set(np.unique(label[valid])) == {0, 1, 2}
    # Hesai (x right, y forward, z up) -> sensor FRD -> body -> NED at each point's time
    h = d["xyz"].reshape(-1, 32, 3)[valid]
    frd = np.column_stack([h[:, 1], h[:, 0], -h[:, 2]])
    body = frd @ mount.rotation().T + mount.translation()
    t = d["t"].reshape(-1, 32)[valid]
    st = dev.world.own_state(t)
    from simulators.world import attitude_matrix
    r_att = attitude_matrix(st["heading"], st["pitch"], st["roll"])
    ned = np.einsum("nij,nj->ni", r_att, body) + st["ned"]
    # distance from each point to the nearest solid of its target, where that target is then
    best = distance_to_own_solids(dev, ned, label[valid], t, int(f.firing_ns[0]))
    assert np.all(best < 0.005), np.max(best)  # 4 mm distance quantisation
    assert np.all(d["refl"].reshape(-1, 32)[valid] >= 11)


def test_known_range_dead_ahead() -> None:
    # a ship lying across our bow, its side 44 m ahead of the vessel origin; sensor at x = 2
    dev = make({"targets": [{"id": "s", "class": "ship", "position": {"north": 50, "east": 0},
                             "course_deg": 90}], "water": {"return_probability": 0}},
               range_noise_m=0.0)
    d = decode(dev.render_frame(0).packets, dev.elevation, dev.azimuth_offset)
    ch = int(np.flatnonzero(dev.elevation == 0.0)[0])  # channel 16, elevation 0
    assert d["az"][0, 0] == 0
    assert d["raw"][0, 0, ch] * 0.004 == pytest.approx(42.0, abs=0.002)


def test_calibration_csv_is_used(recordings: Path) -> None:
    dev = make({}, calibration=recordings / CALIB)
    assert dev.elevation[0] == pytest.approx(14.972363)
    assert dev.azimuth_offset[0] == pytest.approx(0.082385)
    assert dev.elevation[31] < -16.0


def test_dual_return_even_last_odd_strongest() -> None:
    dev = make({"targets": [{"id": "q", "class": "quay", "position": {"north": 0, "east": 0},
                             "size": {"length": 30, "width": 30, "height": 0.3}}],
                "spray": {"points_per_frame": 4000, "radius_m": 15.0},
                "water": {"return_probability": 0.0}},
               return_mode="dual", range_noise_m=0.0)
    f = dev.render_frame(0)
    d = decode(f.packets, dev.elevation, dev.azimuth_offset)
    last, odd = d["raw"][:, 0::2], d["raw"][:, 1::2]
    differ = last != odd
    assert differ.sum() > 100  # spray droplets in front of a low deck around the ship
    assert np.all(odd[differ] < last[differ])
    assert np.all(odd[differ] > 0)
    assert np.all(d["refl"][:, 1::2][differ] <= 8)
    assert np.all(d["refl"][:, 0::2][differ] >= 11)
    only_spray = (f.label == SPRAY).reshape(last.shape)
    assert np.array_equal(last[only_spray], odd[only_spray])


def test_strongest_mode_keeps_the_target_behind_spray() -> None:
    kw = {"targets": [{"id": "q", "class": "quay", "position": {"north": 0, "east": 0},
                       "size": {"length": 30, "width": 30, "height": 0.3}}],
          "spray": {"points_per_frame": 4000, "radius_m": 15.0},
          "water": {"return_probability": 0.0}}
    strong = decode(make(kw, return_mode="strongest", range_noise_m=0.0).render_frame(0).packets,
                    np.zeros(32), np.zeros(32))
    dual = decode(make(kw, return_mode="dual", range_noise_m=0.0).render_frame(0).packets,
                  np.zeros(32), np.zeros(32))
    assert np.array_equal(strong["raw"].reshape(-1, 32), dual["raw"][:, 0::2].reshape(-1, 32))


# --- the device on the wire ----------------------------------------------------------------------

def test_device_delivers_packets_over_udp(udp_port: int) -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    rx.bind(("127.0.0.1", udp_port))
    rx.setblocking(False)
    got: list[bytes] = []

    async def main() -> dict:
        dev = make({"targets": [{"id": "b", "class": "buoy",
                                 "position": {"north": 20, "east": 0}}]})
        dev = HesaiXt32Sim(SimDeviceSpec("lidar", "hesai_xt32", Mount(), f"127.0.0.1:{udp_port}",
                                         dev.opts), dev.world, SimClock(T0, speed=0))
        loop = asyncio.get_running_loop()

        drain = drain_into(rx, got)
        loop.add_reader(rx.fileno(), drain)
        task = asyncio.ensure_future(dev.run())
        await dev.clock.sleep_until(T0 + 250_000_000)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await asyncio.sleep(0.05)
        drain()
        loop.remove_reader(rx.fileno())
        return dev.status()

    try:
        status = asyncio.run(main())
    finally:
        rx.close()
    assert 500 <= len(got) <= 625
    assert status["packets"] == len(got)
    assert {len(p) for p in got} == {1080}
    seq = [u32(p, 1076) for p in got]
    assert seq == list(range(len(got)))
    assert status["frames"] >= 2
