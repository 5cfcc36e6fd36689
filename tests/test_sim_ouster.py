"""The simulated Ouster: packet layout against the reference and a real capture, CRC-64/XZ,
geometry decoded back with an independent decoder, the vendor SDK as an oracle, IMU, the
HTTP API, and UDP delivery."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edge.config import Mount
from edge.pcap import read_udp, write_pcap
from simulators.clock import NS, SimClock
from simulators.device import SimDeviceSpec
from simulators.ouster import OusterSim, OusterSimOptions
from simulators.ouster_http import OusterHttpServer, metadata_document
from simulators.ouster_packets import Crc64Rows, crc64_xz
from simulators.raycast import WATER
from simulators.runner import load_scenario, parse_scenario
from simulators.world import World, attitude_matrix
from tests.conftest import drain_into, free_udp_port
from tests.sim_geometry import distance_to_own_solids

T0 = 1_750_000_000 * NS + 123_000
RNG19 = "RNG19_RFL8_SIG16_NIR16"
OUSTER = Path("ouster")
NEAR = {"targets": [
    {"id": "m", "class": "motor_boat", "position": {"range": 25, "bearing_deg": 60},
     "course_deg": 200, "speed_mps": 8},
    {"id": "y", "class": "sailing_boat", "position": {"range": 40, "bearing_deg": 300},
     "course_deg": 10, "speed_mps": 3},
    {"id": "b", "class": "buoy", "position": {"range": 15, "bearing_deg": 150}}],
    "water": {"return_probability": 0.0}}


def make(world_kw: dict[str, Any] | None = None, mount: Mount | None = None,
         target: str | None = None, clock: SimClock | None = None, **opts: Any) -> OusterSim:
    data = {"origin": {"lat": 63.44, "lon": 10.4}, "spray": {"points_per_frame": 0},
            **(world_kw or {})}
    clock = clock or SimClock(T0, speed=0)
    w = World(parse_scenario(data), clock.start_ns)
    spec = SimDeviceSpec("lidar", "ouster", mount or Mount(x=2.0, z=-2.5), target,
                         OusterSimOptions(**opts))
    return OusterSim(spec, w, clock)


def frame(dev: OusterSim, n: int = 0) -> Any:
    """Frame ``n`` after the scenario start (frame numbers count from power-on)."""
    return dev.render_frame(dev.first_frame(dev.snapshot()) + n)


def served_metadata(dev: OusterSim) -> dict[str, Any]:
    s = dev.snapshot()
    return metadata_document(dev.model, s.params, s.init_id, dev.prod_sn, dev.firmware)


def crc64_bitwise(data: bytes) -> int:
    """CRC-64/XZ, bit by bit from its definition (reflected ECMA-182, init and xorout ~0)."""
    crc = 0xFFFF_FFFF_FFFF_FFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ (0xC96C5795D7870F42 if crc & 1 else 0)
    return crc ^ 0xFFFF_FFFF_FFFF_FFFF


def u(buf: np.ndarray, dtype: str) -> np.ndarray:
    """Little-endian integers out of the last axis of a uint8 array."""
    return np.ascontiguousarray(buf).view(dtype)[..., 0]


def decode(packets: np.ndarray | list[bytes], h: int, profile: str) -> dict[str, np.ndarray]:
    """Independent decoder from lidar-formats.md 1.2 / 1.3 (offsets and masks only)."""
    a = np.array([np.frombuffer(bytes(p), np.uint8) for p in packets])
    n, legacy = len(a), profile == "LEGACY"
    base, col_hdr = (0, 16) if legacy else (32, 12)
    cs = col_hdr + 12 * h + (4 if legacy else 0)
    cols = a[:, base:base + 16 * cs].reshape(n * 16, cs)
    ch = cols[:, col_hdr:col_hdr + 12 * h].reshape(n * 16, h, 12)
    out = {"ts": u(cols[:, 0:8], "<u8"), "mid": u(cols[:, 8:10], "<u2"),
           "range": u(ch[..., 0:4], "<u4") & (0xFFFFF if legacy else 0x7FFFF),
           "refl": ch[..., 4], "signal": u(ch[..., 6:8], "<u2"), "nir": u(ch[..., 8:10], "<u2")}
    if legacy:
        out["fid"] = u(cols[:, 10:12], "<u2")
        out["enc"] = u(cols[:, 12:16], "<u4")
        out["status"] = u(cols[:, cs - 4:cs], "<u4")
    else:
        out["fid"] = np.repeat(u(a[:, 2:4], "<u2"), 16)
        out["status"] = u(cols[:, 10:12], "<u2")
        out["window"] = ch[..., 11]
    return out


def xyz_sensor(rng_mm: np.ndarray, mid: np.ndarray, meta: dict[str, Any]) -> np.ndarray:
    """The reference XYZ formula (lidar-formats.md 1.6), metres in the sensor frame."""
    bi, w = meta["beam_intrinsics"], meta["lidar_data_format"]["columns_per_frame"]
    b = np.reshape(bi["beam_to_lidar_transform"], (4, 4))
    t = np.reshape(meta["lidar_intrinsics"]["lidar_to_sensor_transform"], (4, 4))
    assert b[2, 3] == 0
    n = b[0, 3]
    te = (2 * np.pi - mid * 2 * np.pi / w)[:, None]
    ta = -np.radians(bi["beam_azimuth_angles"])[None, :]
    phi = np.radians(bi["beam_altitude_angles"])[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(te + ta) * np.cos(phi),
                                     np.sin(te + ta) * np.cos(phi), np.sin(phi)), axis=-1)
    off = np.stack([np.cos(te) * n - d[..., 0] * n, np.sin(te) * n - d[..., 1] * n,
                    -d[..., 2] * n], axis=-1)
    p = (rng_mm[..., None] * (d @ t[:3, :3].T) + off @ t[:3, :3].T + t[:3, 3]) * 0.001
    return np.where(rng_mm[..., None] > 0, p, 0.0)


# --- layout --------------------------------------------------------------------------------------

@pytest.mark.parametrize(("model", "profile", "size"), [
    ("OS1-64", "LEGACY", 12608), ("OS1-64", RNG19, 12544), ("OS2-128", "LEGACY", 24896),
    ("OS2-128", RNG19, 24832), ("OS1-32", "LEGACY", 6464), ("OS1-32", RNG19, 6400),
    ("OS1-128", "LEGACY", 24896), ("OS1-128", RNG19, 24832)])
def test_packet_sizes(model: str, profile: str, size: int) -> None:
    f = make(model=model, udp_profile_lidar=profile).render_frame(0)
    assert f.packets.shape == (64, size)


def test_rng19_fields_by_offset_and_crc() -> None:
    dev = make(NEAR, init_id=0x123456, prod_sn=992210000957, timestamp_mode="TIME_FROM_PTP_1588",
               uptime_s=6560.0)
    f = frame(dev)
    assert f.k == 65600
    p = f.packets[1].tobytes()
    assert struct.unpack_from("<HH", p, 0) == (1, 65600 % 65536)  # frame ids wrap
    assert int.from_bytes(p[4:7], "little") == 0x123456
    assert int.from_bytes(p[7:12], "little") == 992210000957
    assert p[12:32] == bytes(20)
    cs = 12 + 12 * 64
    for c in range(16):
        ts, mid, status = struct.unpack_from("<QHH", p, 32 + c * cs)
        assert mid == 16 + c
        assert status == 1
        assert ts == f.col_ns[16 + c] + 37 * NS  # PTP: TAI
    assert p[-32:-8] == bytes(24)
    assert struct.unpack_from("<Q", p, len(p) - 8)[0] == crc64_bitwise(p[:-8])
    d = decode(f.packets, 64, RNG19)
    assert np.array_equal(d["range"].T, f.range_mm)
    assert np.all(d["window"] == 0xFF)
    assert (d["range"] > 0).sum() > 1000
    assert np.all(d["refl"][d["range"] > 0] >= 11)
    assert np.all(d["signal"][d["range"] > 0] > 0)
    assert np.all(d["signal"][d["range"] == 0] == 0)


def test_crc_implementations_against_definition_and_real_packet(recordings: Path) -> None:
    assert crc64_bitwise(b"123456789") == 0x995DC9BBDF1939FA
    assert crc64_xz(b"123456789") == 0x995DC9BBDF1939FA
    rows = np.random.default_rng(3).integers(0, 256, (3, 1001), dtype=np.uint8)
    assert [int(v) for v in Crc64Rows(1001)(rows)] == [crc64_bitwise(r.tobytes()) for r in rows]
    real = next(read_udp(recordings / OUSTER / "shot_limiting_test.pcap")).payload  # fw 3.2
    want = struct.unpack_from("<Q", real, len(real) - 8)[0]
    body = np.frombuffer(real[:-8], np.uint8)[None, :]
    assert int(Crc64Rows(len(real) - 8)(body)[0]) == crc64_xz(real[:-8]) == want


def test_fw2_writes_the_placeholder_footer() -> None:
    f = make(firmware="v2.3.0").render_frame(0)
    for row in f.packets[:3]:
        assert row[-32:].tobytes() == bytes(24) + bytes.fromhex("dec00000efbeadde")
        assert np.all(decode([row], 64, RNG19)["window"] == 0)


def test_legacy_columns_frame_ids_encoder_and_times() -> None:
    dev = make(udp_profile_lidar="LEGACY", lidar_mode="2048x10", firmware="v2.3.0")
    f0, f1 = dev.render_frame(5), dev.render_frame(6)
    d = decode(np.concatenate([f0.packets, f1.packets]), 64, "LEGACY")
    assert f0.packets.shape == (128, 12608)
    assert np.array_equal(d["mid"], np.tile(np.arange(2048), 2))
    assert np.array_equal(d["enc"], np.tile(np.arange(2048) * 44, 2))
    assert np.array_equal(d["fid"], np.repeat([5, 6], 2048))
    assert np.all(d["status"] == 0xFFFFFFFF)
    # internal oscillator: nanoseconds since the simulated power-on, a column every P / W
    assert int(d["ts"][0]) == f0.col_ns[0] - dev.power_on_ns
    assert int(f0.col_ns[0] - dev.power_on_ns) == 5 * 100_000_000
    assert set(np.diff(d["ts"].astype(np.int64))) == {48828, 48829}


def test_structure_matches_a_real_rng19_packet(recordings: Path) -> None:
    meta_path = recordings / OUSTER / "OS-2-128-U1_v2.3.0_1024x10.json"
    real = [p.payload for p in read_udp(recordings / OUSTER / "OS-2-128-U1_v2.3.0_1024x10.pcap")
            if p.dst_port == 7502]
    dev = make(NEAR, metadata=meta_path, firmware="v2.3.0")
    ours = [row.tobytes() for row in dev.render_frame(1259).packets]
    assert {len(p) for p in ours} == {len(p) for p in real} == {24832}
    assert len(ours) == len(real) == 64
    r, s = real[0], ours[0]
    assert s[:2] == r[:2]  # packet type
    assert s[2:4] == r[2:4]  # the same frame id, as rendered
    assert s[4:12] == r[4:12]  # init id and serial: from the metadata file, as the sensor's
    assert s[12:32] == r[12:32] == bytes(20)
    assert s[-32:] == r[-32:]  # fw 2.3 placeholder footer
    dr, ds = decode(real, 128, RNG19), decode(ours, 128, RNG19)
    assert np.array_equal(dr["mid"], ds["mid"])
    assert np.array_equal(dr["status"], ds["status"])
    assert np.all(dr["window"] == 0)
    assert np.all(ds["window"] == 0)
    for d in (dr, ds):
        a = np.array([np.frombuffer(p, np.uint8) for p in (real if d is dr else ours)])
        ch = a[:, 32:32 + 16 * 1548].reshape(-1, 1548)[:, 12:].reshape(-1, 128, 12)
        assert np.all(ch[..., 5] == 0)
        assert np.all(ch[..., 10] == 0)
        assert np.all((u(ch[..., 0:4], "<u4") >> 19) & 0x1F == 0)  # no flags set
    step_r, step_s = np.diff(dr["ts"].astype(np.int64)), np.diff(ds["ts"].astype(np.int64))
    assert abs(np.mean(step_r) - np.mean(step_s)) < 200  # ~97.66 us per column in both
    assert set(step_s) == {97656, 97657}
    # the served metadata says what the real unit's file says
    want = json.loads(meta_path.read_text())
    got = served_metadata(dev)
    assert got["lidar_data_format"]["pixel_shift_by_row"] == \
        want["data_format"]["pixel_shift_by_row"]
    assert got["beam_intrinsics"]["beam_altitude_angles"] == want["beam_altitude_angles"]
    assert got["sensor_info"]["prod_sn"] == want["prod_sn"]


def test_fw3_pixel_shift_rule_reproduces_the_real_fw32_metadata(recordings: Path) -> None:
    meta_path = recordings / OUSTER / "shot_limiting_test.json"
    want = json.loads(meta_path.read_text())
    dev = make(metadata=meta_path, firmware="v3.2.0", lidar_mode="1024x20")
    got = served_metadata(dev)
    assert got["lidar_data_format"]["pixel_shift_by_row"] == \
        want["lidar_data_format"]["pixel_shift_by_row"]
    assert got["lidar_data_format"]["fps"] == 20
    assert got["sensor_info"]["initialization_id"] == 15109686


# --- geometry ------------------------------------------------------------------------------------

@pytest.mark.parametrize("profile", ["LEGACY", RNG19])
def test_points_land_on_the_target_solids(profile: str) -> None:
    world_kw = {**NEAR, "own_ship": {
        "heading_deg": 30, "speed_mps": 3.0, "turn_rate_deg_s": 2.0,
        "waves": {"roll_amp_deg": 4, "pitch_amp_deg": 2, "heave_amp_m": 0.4, "period_s": 3}}}
    mount = Mount(x=2.0, y=0.5, z=-2.5, yaw=20.0, pitch=3.0, roll=-2.0)
    # a pencil beam: the footprint's spread (tests/test_lidar_physics.py) would hide the
    # geometry this measures
    dev = make(world_kw, mount, udp_profile_lidar=profile, range_noise_m=0.0,
               timestamp_mode="TIME_FROM_SYNC_PULSE_IN",  # with NMEA: stamps are UTC
               beam_divergence_deg=0.0)
    f = frame(dev, 3)
    d = decode(f.packets, 64, profile)
    valid = d["range"] > 0
    lab = f.label.T
    assert set(np.unique(lab[valid])) == {0, 1, 2}
    assert np.array_equal(valid, lab >= 0)
    p = xyz_sensor(d["range"].astype(np.float64), d["mid"], served_metadata(dev))[valid]
    frd = p * [1.0, -1.0, -1.0]  # Ouster sensor frame (x fwd, y left, z up) -> FRD
    body = frd @ mount.rotation().T + mount.translation()
    t = np.broadcast_to(d["ts"].astype(np.int64)[:, None], valid.shape)[valid]
    st = dev.world.own_state(t)
    ned = np.einsum("nij,nj->ni", attitude_matrix(st["heading"], st["pitch"], st["roll"]),
                    body) + st["ned"]
    best = distance_to_own_solids(dev, ned, lab[valid], t, int(f.col_ns[0]))
    assert np.all(best < 0.002), np.max(best)  # 1 mm range quantisation


def test_known_range_dead_ahead() -> None:
    # a ship lying across our bow, its side 44 m ahead of the vessel origin; sensor at x = 2
    dev = make({"targets": [{"id": "s", "class": "ship", "position": {"north": 50, "east": 0},
                             "course_deg": 90}], "water": {"return_probability": 0}},
               range_noise_m=0.0, lidar_mode="2048x10")
    f = frame(dev)
    beam = int(np.argmin(np.abs(dev.model.altitude_deg)))  # 0.12 deg up
    az = dev.model.azimuth_deg[beam]
    col = int(round(1024 - az * 2048 / 360))  # encoder pi + azimuth: straight ahead
    assert f.range_mm[beam, col] / 1000 == pytest.approx(42.0, abs=0.003)


def test_targets_return_strong_the_sea_weak() -> None:
    dev = make({**NEAR, "water": {"return_probability": 1.0, "falloff": 0.0}})
    f = frame(dev)
    d = decode(f.packets, 64, RNG19)
    lab = f.label.T
    sea, tgt = lab == WATER, lab >= 0
    assert sea.sum() > 5000
    assert tgt.sum() > 500
    assert np.all((d["refl"][sea] >= 1) & (d["refl"][sea] <= 8))
    assert np.all(d["refl"][tgt] >= 11)
    assert np.median(d["signal"][tgt]) > 3 * np.median(d["signal"][sea])
    assert np.all(d["nir"] > 0)  # ambient light on every pixel, return or not


# --- the vendor SDK as an oracle -----------------------------------------------------------------

@pytest.mark.parametrize(("model", "profile", "fw"), [
    ("OS1-64", RNG19, "v3.1.0"), ("OS1-64", "LEGACY", "v2.3.0"), ("OS2-128", RNG19, "v2.3.0"),
    ("OS1-128", RNG19, "v3.1.0")])
def test_ouster_sdk_decodes_our_packets(tmp_path: Path, model: str, profile: str,
                                        fw: str) -> None:
    sdk = pytest.importorskip("ouster.sdk")
    from ouster.sdk import core
    from ouster.sdk import pcap as opcap

    dev = make(NEAR, model=model, udp_profile_lidar=profile, firmware=fw, range_noise_m=0.0)
    k0 = dev.first_frame(dev.snapshot())
    frames = [dev.render_frame(k) for k in (k0, k0 + 1)]
    server = OusterHttpServer(dev)
    server.start()
    try:
        url = "http://{}:{}/api/v1/sensor/metadata".format(*server.address)
        text = urllib.request.urlopen(url, timeout=5).read().decode()
    finally:
        server.stop()
    meta = tmp_path / "meta.json"
    meta.write_text(text)
    info = core.SensorInfo(text)
    dgrams = [(int(t), 7502, 7502, r.tobytes()) for f in frames for t, r in
              zip(f.ready_ns, f.packets, strict=True)]
    dgrams += [(int(t), 7503, 7503, r.tobytes()) for f in frames for t, r in
               zip(f.imu_ready_ns, f.imu_packets, strict=True)]
    cap = tmp_path / "sim.pcap"
    write_pcap(cap, sorted(dgrams, key=lambda g: g[0]))
    n_lidar = 0
    for _, pkt in opcap.PcapPacketSource(str(cap), sensor_info=[info]):
        if isinstance(pkt, core.LidarPacket):
            n_lidar += 1
            assert str(pkt.validate(info)).endswith("NONE")
            if profile == RNG19 and fw.startswith("v3"):
                assert pkt.crc() == pkt.calculate_crc()
    assert n_lidar == 128
    got = [fr for fs in sdk.open_source(str(cap), meta=[str(meta)]) for fr in fs
           if fr is not None]
    assert [fr.frame_id for fr in got] == [k0, k0 + 1]
    fr, f = got[0], frames[0]
    rng = fr.field(core.ChanField.RANGE)
    assert np.array_equal(rng, f.range_mm)
    assert (rng > 0).sum() > 500
    assert np.array_equal(fr.timestamp.astype(np.int64), f.col_ns - dev.power_on_ns)
    ours = decode([r.tobytes() for r in f.packets], info.h, profile)
    assert np.array_equal(fr.field(core.ChanField.REFLECTIVITY), ours["refl"].T)
    assert np.array_equal(fr.field(core.ChanField.NEAR_IR), ours["nir"].T)
    xyz = core.XYZLut(info)(fr)  # (H, W, 3) metres, sensor frame
    mine = xyz_sensor(ours["range"].astype(np.float64), ours["mid"], json.loads(text))
    assert np.max(np.abs(xyz - np.transpose(mine, (1, 0, 2)))) < 1e-6


# --- IMU and clocks ------------------------------------------------------------------------------

def test_imu_at_rest_and_turning() -> None:
    still = make({"own_ship": {"heading_deg": 40}})
    f = still.render_frame(2)
    assert f.imu_packets.shape == (10, 48)  # 100 Hz over a 100 ms frame
    rec = np.frombuffer(f.imu_packets.tobytes(), dtype="<u8,<u8,<u8,(3,)<f4,(3,)<f4")
    assert np.allclose(rec["f3"], [0.0, 0.0, 1.0], atol=1e-4)  # +1 g up: gravity reaction
    assert np.allclose(rec["f4"], 0.0, atol=1e-3)
    sys_ts = rec["f0"].astype(np.int64)
    assert set(np.diff(sys_ts)) == {10_000_000}
    assert np.all(rec["f1"].astype(np.int64) - sys_ts == 200_000)
    # turning to starboard at 3 deg/s, the sensor pitched nose up 10 deg on its mount: the
    # yaw rate (about body down) shows on -z and, tilted, on -x; the gravity reaction (up)
    # tips onto +x
    turn = make({"own_ship": {"turn_rate_deg_s": 3.0, "speed_mps": 0.0}}, Mount(pitch=10.0))
    rec = np.frombuffer(turn.render_frame(2).imu_packets.tobytes(),
                        dtype="<u8,<u8,<u8,(3,)<f4,(3,)<f4")
    s10, c10 = np.sin(np.radians(10)), np.cos(np.radians(10))
    assert np.allclose(rec["f4"], [-3.0 * s10, 0.0, -3.0 * c10], atol=1e-3)
    assert np.allclose(rec["f3"], [s10, 0.0, c10], atol=1e-4)


@pytest.mark.parametrize(("mode", "offset_s"), [
    ("TIME_FROM_SYNC_PULSE_IN", 0), ("TIME_FROM_PTP_1588", 37)])
def test_timestamp_modes(mode: str, offset_s: int) -> None:
    dev = make(timestamp_mode=mode)
    f = dev.render_frame(4)
    d = decode(f.packets[:1], 64, RNG19)
    assert int(d["ts"][0]) == f.col_ns[0] + offset_s * NS
    assert f.col_ns[0] == dev.power_on_ns + 4 * 100_000_000


# --- HTTP API ------------------------------------------------------------------------------------

def http(base: str, path: str, body: dict[str, Any] | None = None) -> tuple[int, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method="GET" if data is None else "POST",
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=5) as resp:
            raw = resp.read()
            return resp.status, json.loads(raw) if raw else None
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read() or b"null")


def test_http_api_answers_and_post_config_changes_the_mode() -> None:
    dev = make(NEAR)
    server = OusterHttpServer(dev)
    server.start()
    base = "http://{}:{}".format(*server.address)
    try:
        code, meta = http(base, "/api/v1/sensor/metadata")
        assert code == 200
        assert set(meta) >= {"sensor_info", "beam_intrinsics", "lidar_intrinsics",
                             "imu_intrinsics", "lidar_data_format", "config_params"}
        assert meta["lidar_data_format"]["columns_per_frame"] == 1024
        assert len(meta["beam_intrinsics"]["beam_altitude_angles"]) == 64
        init0 = meta["sensor_info"]["initialization_id"]
        assert http(base, "/api/v1/sensor/metadata/lidar_data_format") == \
            (200, meta["lidar_data_format"])
        assert http(base, "/api/v1/sensor/metadata/nothing")[0] == 404
        code, fw = http(base, "/api/v1/system/firmware")
        assert code == 200
        assert "v3.1.0" in fw["fw"]
        code, tm = http(base, "/api/v1/time")
        assert tm["timestamp"]["mode"] == "TIME_FROM_INTERNAL_OSC"
        assert tm["timestamp"]["time"] == pytest.approx(60.0)  # uptime at the sim start
        assert http(base, "/api/v1/sensor/config")[1]["lidar_mode"] == "1024x10"
        # a bad value changes nothing
        code, err = http(base, "/api/v1/sensor/config", {"lidar_mode": "999x1"})
        assert code == 400
        assert "lidar_mode" in err["error"]
        assert http(base, "/api/v1/sensor/config", {"no_such_key": 1})[0] == 400
        # staged only, then applied
        assert http(base, "/api/v1/sensor/config?staging=true&reinit=false&persist=false",
                    {"lidar_mode": "512x20"})[0] == 204
        assert http(base, "/api/v1/sensor/config?staging=true")[1]["lidar_mode"] == "512x20"
        assert http(base, "/api/v1/sensor/config")[1]["lidar_mode"] == "1024x10"
        assert http(base, "/api/v1/sensor/config",
                    {"udp_profile_lidar": "LEGACY", "timestamp_mode": "TIME_FROM_PTP_1588"}
                    )[0] == 204
        cfg = http(base, "/api/v1/sensor/config")[1]
        assert (cfg["lidar_mode"], cfg["udp_profile_lidar"]) == ("512x20", "LEGACY")
        meta = http(base, "/api/v1/sensor/metadata")[1]
        assert meta["lidar_data_format"]["columns_per_frame"] == 512
        assert meta["lidar_data_format"]["fps"] == 20
        assert meta["sensor_info"]["initialization_id"] == init0 + 1
        f = frame(dev)
        assert f.packets.shape == (32, 12608)
        assert decode(f.packets, 64, "LEGACY")["enc"][1] == 176
        # the fw < 3.1 command endpoints
        assert http(base, "/api/v1/sensor/cmd/set_config_param?args=udp_port_lidar+7777") == \
            (200, "set_config_param")
        assert http(base, "/api/v1/sensor/cmd/get_config_param?args=staged")[1][
            "udp_port_lidar"] == 7777
        assert http(base, "/api/v1/sensor/cmd/reinitialize") == (200, {})
        assert dev.snapshot().params["udp_port_lidar"] == 7777
        assert http(base, "/api/v1/sensor/config", {"udp_dest": "@auto"})[0] == 204
        assert dev.snapshot().params["udp_dest"] == "127.0.0.1"
    finally:
        server.stop()


# --- the device on the wire ----------------------------------------------------------------------

def run_on_udp(speed: float, until_ms: int, post_at_ms: int | None = None,
               post: dict[str, Any] | None = None,
               ) -> tuple[dict[str, Any], dict[str, Any], dict[str, list[bytes]]]:
    """Run a device sending to two local sockets until ``until_ms`` of sim time, POSTing
    ``post`` to its HTTP API at ``post_at_ms``; (final status, config read back, datagrams)."""
    lidar_port, imu_port = free_udp_port(), free_udp_port()
    socks, got = [], {"lidar": [], "imu": []}
    for port in (lidar_port, imu_port):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
        s.bind(("127.0.0.1", port))
        s.setblocking(False)
        socks.append(s)

    async def main() -> tuple[dict[str, Any], dict[str, Any]]:
        dev = make(NEAR, target=f"127.0.0.1:{lidar_port}", imu_target=f"127.0.0.1:{imu_port}",
                   clock=SimClock(T0, speed=speed), reinit_s=0.05)
        loop = asyncio.get_running_loop()
        drains = [drain_into(s, got[k]) for s, k in zip(socks, got, strict=True)]
        for s, dr in zip(socks, drains, strict=True):
            loop.add_reader(s.fileno(), dr)
        task = asyncio.ensure_future(dev.run())
        await dev.clock.sleep_until(T0 + 20_000_000)
        base = "http://" + dev.status()["http"]
        _, cfg = await asyncio.to_thread(http, base, "/api/v1/sensor/config")
        if post_at_ms is not None:
            await dev.clock.sleep_until(T0 + post_at_ms * 1_000_000)
            await asyncio.to_thread(http, base, "/api/v1/sensor/config", post)
        await dev.clock.sleep_until(T0 + until_ms * 1_000_000)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await asyncio.sleep(0.05)
        for s, dr in zip(socks, drains, strict=True):
            dr()
            loop.remove_reader(s.fileno())
        return dev.status(), cfg

    try:
        status, cfg = asyncio.run(main())
    finally:
        for s in socks:
            s.close()
    assert cfg["udp_port_lidar"] == lidar_port
    assert cfg["udp_port_imu"] == imu_port
    assert "http" not in status  # the API stopped with the device
    assert status["packets"] == len(got["lidar"])
    assert status["imu_packets"] == len(got["imu"])
    return status, cfg, got


def test_device_delivers_lidar_and_imu_over_udp_faster_than_real_time() -> None:
    status, _, got = run_on_udp(speed=2.0, until_ms=600)
    lidar, imu = got["lidar"], got["imu"]
    assert len(lidar) >= 64
    assert len(imu) >= 10
    assert {len(p) for p in lidar} == {12544}
    assert {len(p) for p in imu} == {48}
    fids = [struct.unpack_from("<H", p, 2)[0] for p in lidar]
    assert fids == sorted(fids)
    assert set(np.diff(np.unique(fids))) <= {1}
    assert {int.from_bytes(p[4:7], "little") for p in lidar} == {status["init_id"]}
    assert all(crc64_xz(p[:-8]) == struct.unpack_from("<Q", p, len(p) - 8)[0]
               for p in lidar[:3])
    assert status["frames"] >= 1


def test_reconfigured_over_http_while_sending() -> None:
    # as fast as possible: sim time stands still while the test waits for the HTTP reply
    status, _, got = run_on_udp(speed=0, until_ms=900, post_at_ms=350,
                                post={"udp_profile_lidar": "LEGACY"})
    sizes = [len(p) for p in got["lidar"]]
    n_rng19 = sizes.count(12544)
    assert sizes == [12544] * n_rng19 + [12608] * (len(sizes) - n_rng19)
    # frames 600..602 whole, 603 cut at 350 ms; 50 ms later LEGACY frames 0..3 whole, 4 cut
    assert 3 * 64 < n_rng19 < 4 * 64
    assert 4 * 64 < len(sizes) - n_rng19 < 5 * 64
    assert status["profile"] == "LEGACY"
    rng19 = got["lidar"][:n_rng19]
    assert sorted({struct.unpack_from("<H", p, 2)[0] for p in rng19}) == [600, 601, 602, 603]
    assert {int.from_bytes(p[4:7], "little") for p in rng19} == {status["init_id"] - 1}
    d = decode(got["lidar"][n_rng19:], 64, "LEGACY")
    assert sorted(set(d["fid"])) == [0, 1, 2, 3, 4]  # counted from the reinitialisation
    assert 75 <= len(got["imu"]) <= 90  # 100 Hz, a gap while it reinitialises


def test_harbour_ouster_scenario_builds_through_the_registry() -> None:
    from edge.plugins import build_registry
    from simulators.runner import Simulation

    sc = load_scenario("harbour_ouster")
    sim = Simulation(sc, build_registry().simulators, speed=0)
    dev = next(d for d in sim.devices if d.name == "lidar_bow")
    assert isinstance(dev, OusterSim)
    assert dev.address == ("127.0.0.1", 7502)
    assert dev.snapshot().params["udp_port_imu"] == 7503
    assert dev.opts.http == "127.0.0.1:8080"
    f = dev.render_frame(dev.first_frame(dev.snapshot()))
    assert f.packets.shape == (64, 12544)
    assert (f.label >= 0).sum() > 200  # the harbour's targets are in view
