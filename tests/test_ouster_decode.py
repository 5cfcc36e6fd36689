"""Ouster packet decoding: the four real recordings against the reference table and ouster-sdk
(the oracle, imported only where a test needs it), hand-made packets of every profile, channel
count and lidar mode, the CRC-64, the XYZ formula and the IMU packets.

Hand-made packets are built with numpy from the layout tables, so the expected values are
known exactly.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from drivers.ouster import load_metadata, replay_pcap
from drivers.ouster.crc import FW2_PLACEHOLDER_CRC, crc64_xz, crc64_xz_many, packet_crc_ok
from drivers.ouster.metadata import IMU_NMEA, LEGACY, RNG19, SensorInfo, parse_metadata
from drivers.ouster.protocol import (
    FIELDS,
    G,
    PacketLayout,
    decode_imu,
    decode_packets,
    destagger,
    frame_points,
    guess_layouts,
    layout,
    layout_for,
    make_xyz_lut,
    xyz_image,
    xyz_lut_native,
)
from edge.pcap import read_udp, write_pcap

DATA = "ouster"
FRD = np.array([1.0, -1.0, -1.0])
# (pcap, metadata, frame id, valid points, mean XYZ in the SDK's sensor frame) from
# recordings/reference/lidar-formats.md section 4.
RECORDINGS = [
    ("OS-1-64_1024x10_fw20.pcap", "OS-1-64_sensor_config_reduced.json", 189, 16749,
     (0.191248, 1.248951, 0.426872)),
    ("OS-1-32-G_v2.1.1_1024x10.pcap", "OS-1-32-G_v2.1.1_1024x10.json", 638, 27310,
     (1.007993, 0.910800, -0.072405)),
    ("OS-2-128-U1_v2.3.0_1024x10.pcap", "OS-2-128-U1_v2.3.0_1024x10.json", 1259, 119682,
     (-0.419193, -0.808490, 0.588309)),
    ("shot_limiting_test.pcap", "shot_limiting_test.json", 9496, 2048,
     (-0.038456, 0.005587, 0.038033)),
]
IDS = [r[0].split("_")[0] for r in RECORDINGS]


def lidar_payloads(path, info: SensorInfo) -> list[bytes]:
    size = layout_for(info).size
    return [p.payload for p in read_udp(path) if len(p.payload) == size]


def sdk_frame(core, open_source, pcap, meta):
    """The oracle's first frame of a capture and its XYZ (sensor frame, metres)."""
    frame = next(iter(open_source(str(pcap), meta=[str(meta)])))[0]
    info = core.SensorInfo(meta.read_text())
    return frame, core.XYZLut(info)(frame), info


# -- packet builder -----------------------------------------------------------------------------

def build_frame(lay: PacketLayout, width: int, *, frame_id: int = 7, seed: int = 0,
                ts0: int = 10**12, fps: int = 10, crc: bool = True
                ) -> tuple[list[bytes], dict[str, np.ndarray]]:
    """The packets of one whole frame with random pixels, and the (H, W) images they hold."""
    rng = np.random.default_rng(seed)
    h, n = lay.channels, width // lay.columns
    images = {
        "range": rng.integers(0, 1 << (20 if lay.legacy else 19), (h, width), dtype=np.uint32),
        "reflectivity": rng.integers(0, 256, (h, width), dtype=np.uint8),
        "signal": rng.integers(0, 65536, (h, width), dtype=np.uint16),
        "near_ir": rng.integers(0, 65536, (h, width), dtype=np.uint16),
    }
    images["range"][rng.random((h, width)) < 0.2] = 0
    pk = np.zeros(n, dtype=lay.dtype)
    cols = pk["cols"]
    mids = np.arange(width).reshape(n, lay.columns)
    cols["measurement_id"] = mids
    cols["timestamp"] = ts0 + mids * (10**9 // (fps * width))
    cols["status"] = 0xFFFFFFFF if lay.legacy else 1
    for name in ("reflectivity", "signal", "near_ir"):
        cols["px"][name] = images[name].T.reshape(n, lay.columns, h)
    flags = rng.integers(0, 16, (h, width), dtype=np.uint32)
    cols["px"]["word"] = images["range"].T.reshape(n, lay.columns, h) | (
        flags.T.reshape(n, lay.columns, h) << (28 if lay.legacy else 24))
    if lay.legacy:
        cols["frame_id"] = frame_id
        cols["encoder"] = mids * (90112 // width)
    else:
        pk["packet_type"] = 1
        pk["frame_id"] = frame_id
    raw = pk.view(np.uint8).reshape(n, lay.size).copy()
    if not lay.legacy and crc:
        raw[:, -8:] = crc64_xz_many(raw[:, :-8]).astype("<u8").view(np.uint8).reshape(n, 8)
    return [bytes(row) for row in raw], images


def synthetic_info(profile: str, channels: int, mode: str = "1024x10", *, fw: str = "v3.1.0",
                   extra: dict | None = None) -> SensorInfo:
    doc = {
        "beam_altitude_angles": np.linspace(22.5, -22.5, channels).tolist(),
        "beam_azimuth_angles": np.resize([3.0, 1.0, -1.0, -3.0], channels).tolist(),
        "lidar_mode": mode, "prod_line": f"OS-1-{channels}", "build_rev": fw,
        "data_format": {"udp_profile_lidar": profile}, **(extra or {}),
    }
    return parse_metadata(doc, "synthetic")


# -- the real recordings: reference table (no SDK needed) ---------------------------------------

@pytest.mark.parametrize(("pcap", "meta", "frame_id", "valid", "mean"), RECORDINGS, ids=IDS)
def test_recordings_match_reference_table(recordings, pcap, meta, frame_id, valid, mean):
    base = recordings / DATA
    frames = list(replay_pcap(base / pcap, base / meta, include_partial=True))
    assert len(frames) == 1
    frame = frames[0]
    assert frame.frame_id == frame_id
    assert len(frame) == valid
    np.testing.assert_allclose(frame.xyz.astype(np.float64).mean(axis=0) * FRD, mean, atol=2e-6)
    assert frame.complete == (pcap != "shot_limiting_test.pcap")  # that one holds one packet
    assert frame.xyz.dtype == np.float32
    assert frame.xyz.flags.c_contiguous
    assert frame.intensity.dtype == np.float32
    info = load_metadata(base / meta)
    assert int(frame.channel.max()) < info.channels
    assert (frame.return_id == 0).all()


def test_frame_times_are_the_column_timestamps(recordings):
    base = recordings / DATA
    info = load_metadata(base / "OS-1-64_sensor_config_reduced.json")
    payloads = lidar_payloads(base / "OS-1-64_1024x10_fw20.pcap", info)
    image = decode_packets(b"".join(payloads), layout_for(info), 1024)
    assert image.timestamp[:2].tolist() == [278211490950, 278211585730]
    pts = frame_points(image, make_xyz_lut(info))
    np.testing.assert_array_equal(pts.t_sensor_ns, image.timestamp[pts.column].astype(np.int64))
    span = int(image.timestamp.max() - image.timestamp.min())
    assert 99e6 < span < 100.1e6  # 1024 columns at 10 Hz
    assert (np.diff(pts.column) >= 0).all()  # column by column


def test_point_extraction_agrees_with_the_xyz_image(recordings):
    base = recordings / DATA
    info = load_metadata(base / "OS-2-128-U1_v2.3.0_1024x10.json")
    image = decode_packets(b"".join(lidar_payloads(base / "OS-2-128-U1_v2.3.0_1024x10.pcap",
                                                   info)), layout_for(info), 1024)
    lut = make_xyz_lut(info)
    pts = frame_points(image, lut)
    full = xyz_image(image, lut)
    np.testing.assert_allclose(pts.xyz, full[pts.channel, pts.column], atol=1e-6)
    rng = image.range_mm[pts.channel, pts.column]
    assert (rng > 0).all()
    np.testing.assert_array_equal(pts.reflectivity, image.field("reflectivity")[pts.channel,
                                                                                  pts.column])
    payloads = lidar_payloads(base / "OS-2-128-U1_v2.3.0_1024x10.pcap", info)
    some = decode_packets(b"".join(payloads[5:10]), layout_for(info), 1024)  # columns 80..159
    part = frame_points(some, lut)
    assert part.column.min() >= 80
    assert part.column.max() < 160
    np.testing.assert_array_equal(part.xyz, pts.xyz[(pts.column >= 80) & (pts.column < 160)])
    np.testing.assert_array_equal(part.t_sensor_ns, some.timestamp[part.column].astype(np.int64))
    near = frame_points(image, lut, min_range_mm=1000, max_range_mm=5000)
    r = image.range_mm[near.channel, near.column]
    assert r.min() >= 1000
    assert r.max() <= 5000
    assert len(near) == int(((image.range_mm >= 1000) & (image.range_mm <= 5000)).sum())


# -- the real recordings against ouster-sdk -----------------------------------------------------

@pytest.mark.parametrize(("pcap", "meta", "frame_id", "valid", "mean"), RECORDINGS, ids=IDS)
def test_recordings_equal_ouster_sdk(recordings, pcap, meta, frame_id, valid, mean):
    sdk = pytest.importorskip("ouster.sdk")
    core = sdk.core
    base = recordings / DATA
    frame, xyz, sinfo = sdk_frame(core, sdk.open_source, base / pcap, base / meta)
    info = load_metadata(base / meta)
    image = decode_packets(b"".join(lidar_payloads(base / pcap, info)), layout_for(info),
                           info.columns_per_frame, (*FIELDS, "flags"))
    assert int(frame.frame_id) == frame_id
    for ours, theirs in (("range", "RANGE"), ("reflectivity", "REFLECTIVITY"),
                         ("signal", "SIGNAL"), ("near_ir", "NEAR_IR"), ("flags", "FLAGS")):
        np.testing.assert_array_equal(image.field(ours), frame.field(theirs), err_msg=ours)
        assert image.field(ours).dtype == frame.field(theirs).dtype
    np.testing.assert_array_equal(image.timestamp, frame.timestamp)
    np.testing.assert_array_equal(image.status, frame.status)
    ours_xyz = xyz_image(image, make_xyz_lut(info)) * FRD
    assert np.abs(ours_xyz - xyz).max() < 1e-3  # float32 table: about 0.03 mm here
    d, o = xyz_lut_native(info)  # the float64 formula is the SDK's to rounding
    r = image.fields_t["range"].astype(np.float64)[..., None]
    assert np.abs(((d * r + o) * (r != 0)).transpose(1, 0, 2) - xyz).max() < 1e-9
    np.testing.assert_array_equal(destagger(info, image.field("range")),
                                  core.destagger(sinfo, frame.field("RANGE")))
    assert int((frame.field("RANGE") != 0).sum()) == valid


def test_invalid_columns_are_zeroed_as_the_sdk_does(recordings, tmp_path):
    """Columns whose status bit 0 is clear hold no data; the SDK zeroes them, so do we."""
    base = recordings / DATA
    pkts = list(read_udp(base / "OS-2-128-U1_v2.3.0_1024x10.pcap"))
    info = load_metadata(base / "OS-2-128-U1_v2.3.0_1024x10.json")
    lay = layout_for(info)
    records = []
    for i, p in enumerate(pkts):
        data = bytearray(p.payload)
        if i == 3:
            struct.pack_into("<H", data, lay.mid_offset(2) + 2, 0)  # column 2: status 0
            struct.pack_into("<H", data, lay.mid_offset(5) + 2, 2)  # column 5: bit 0 clear
        records.append((p.t_ns, p.src_port, p.dst_port, bytes(data)))
    write_pcap(tmp_path / "cut.pcap", records)
    payloads = lidar_payloads(tmp_path / "cut.pcap", info)
    image = decode_packets(b"".join(payloads), lay, 1024)
    mid0 = struct.unpack_from("<H", payloads[3], lay.mid_offset(0))[0]
    for col in (mid0 + 2, mid0 + 5):
        assert image.timestamp[col] == 0
        assert image.status[col] == 0
        assert not image.range_mm[:, col].any()
    assert image.range_mm[:, mid0 + 3].any()
    sdk = pytest.importorskip("ouster.sdk")
    frame = next(iter(sdk.open_source(str(tmp_path / "cut.pcap"),
                                      meta=[str(base / "OS-2-128-U1_v2.3.0_1024x10.json")])))[0]
    np.testing.assert_array_equal(image.range_mm, frame.field("RANGE"))
    np.testing.assert_array_equal(image.timestamp, frame.timestamp)
    np.testing.assert_array_equal(image.status, frame.status)


# -- every profile, channel count and lidar mode ------------------------------------------------

@pytest.mark.parametrize("profile", [LEGACY, RNG19])
@pytest.mark.parametrize("channels", [16, 32, 64, 128])
@pytest.mark.parametrize("mode", ["512x10", "512x20", "1024x10", "1024x20", "2048x10"])
def test_every_layout_round_trips(profile, channels, mode):
    info = synthetic_info(profile, channels, mode)
    lay = layout_for(info)
    assert lay.size == (16 * (20 + 12 * channels) if profile == LEGACY
                        else 64 + 16 * (12 + 12 * channels))
    width = info.columns_per_frame
    payloads, images = build_frame(lay, width, seed=channels + width)
    if not lay.legacy:
        assert all(packet_crc_ok(p) for p in payloads)
    image = decode_packets(b"".join(payloads), lay, width)
    for name, expected in images.items():
        np.testing.assert_array_equal(image.field(name), expected, err_msg=name)
    assert image.frame_id.tolist() == [7] * (width // 16)
    # Shuffled and with a packet missing: the same pixels where they arrived, zeros elsewhere.
    order = np.random.default_rng(1).permutation(len(payloads))[:-1]
    part = decode_packets(b"".join(payloads[i] for i in order), lay, width)
    lost = sorted(set(range(len(payloads))) - set(order.tolist()))[0]
    cols = np.arange(lost * 16, lost * 16 + 16)
    assert not part.received[cols].any()
    assert part.received.sum() == width - 16
    assert not part.range_mm[:, cols].any()
    keep = np.setdiff1d(np.arange(width), cols)
    np.testing.assert_array_equal(part.range_mm[:, keep], images["range"][:, keep])
    pts = frame_points(image, make_xyz_lut(info))
    assert len(pts) == int((images["range"] != 0).sum())


def test_geometry_and_frd_axes():
    """Beams at 0 deg azimuth and altitude, no beam offset, identity lidar->sensor transform."""
    doc = {"beam_intrinsics": {"beam_altitude_angles": [0.0] * 15 + [30.0],
                               "beam_azimuth_angles": [0.0] * 16,
                               "beam_to_lidar_transform": np.eye(4).ravel().tolist()},
           "lidar_intrinsics": {"lidar_to_sensor_transform": np.eye(4).ravel().tolist()},
           "lidar_data_format": {"columns_per_frame": 1024, "columns_per_packet": 16,
                                 "pixels_per_column": 16, "udp_profile_lidar": RNG19}}
    info = parse_metadata(doc)
    lay = layout_for(info)
    payloads, _ = build_frame(lay, 1024)
    pk = np.frombuffer(b"".join(payloads), dtype=lay.dtype).copy()
    px = np.zeros((1024, 16), dtype=np.uint32)  # (column, beam) ranges in mm
    px[0, 0] = 10_000  # column 0: straight ahead (encoder angle 2 pi)
    px[256, 0] = 10_000  # a quarter turn on: the sensor spins clockwise seen from above
    px[512, 15] = 20_000  # half a turn, beam 30 deg up
    pk["cols"]["px"]["word"] = px.reshape(64, 16, 16)
    image = decode_packets(pk.view(np.uint8), lay, 1024)
    pts = frame_points(image, make_xyz_lut(info))
    np.testing.assert_allclose(pts.xyz, [[10, 0, 0], [0, 10, 0],
                                         [-20 * math.cos(math.pi / 6), 0, -10]], atol=1e-5)


# -- CRC-64/XZ ----------------------------------------------------------------------------------

def _crc_reference(data: bytes) -> int:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ (0xC96C5795D7870F42 if c & 1 else 0)
        table.append(c)
    c = 0xFFFFFFFFFFFFFFFF
    for b in data:
        c = table[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFFFFFFFFFF


def test_crc64_known_answers_and_packets(recordings):
    assert crc64_xz(b"123456789") == 0x995DC9BBDF1939FA  # the CRC-64/XZ check value
    assert crc64_xz(b"") == 0
    rng = np.random.default_rng(3)
    for n in (1, 7, 8, 255, 256, 257, 511, 1000, 2049):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc64_xz(data) == _crc_reference(data), n
    batch = rng.integers(0, 256, (5, 700), dtype=np.uint8)
    assert crc64_xz_many(batch).tolist() == [_crc_reference(r.tobytes()) for r in batch]
    base = recordings / DATA
    fw32 = next(read_udp(base / "shot_limiting_test.pcap")).payload
    assert packet_crc_ok(fw32)
    flipped = bytearray(fw32)
    flipped[5000] ^= 0x10
    assert not packet_crc_ok(bytes(flipped))
    fw23 = lidar_payloads(base / "OS-2-128-U1_v2.3.0_1024x10.pcap",
                          load_metadata(base / "OS-2-128-U1_v2.3.0_1024x10.json"))
    assert not any(packet_crc_ok(p) for p in fw23)  # fw 2.3 writes a placeholder
    assert {int.from_bytes(p[-8:], "little") for p in fw23} == {FW2_PLACEHOLDER_CRC}


def test_packet_header_fields(recordings):
    base = recordings / DATA
    info = load_metadata(base / "shot_limiting_test.json")
    image = decode_packets(next(read_udp(base / "shot_limiting_test.pcap")).payload,
                           layout_for(info), 1024)
    assert image.frame_id.tolist() == [9496]
    assert image.init_id.tolist() == [15109686] == [info.initialization_id]
    assert image.prod_sn.tolist() == [122406002141]
    assert image.alert_flags.tolist() == [0x98]
    assert image.thermal_shutdown.tolist() == [1]
    assert image.shot_limiting.tolist() == [1]
    assert image.received.sum() == 16
    assert image.received[16:32].all()


def test_guess_layouts_by_size():
    assert guess_layouts(12608) == [layout(LEGACY, 64)]
    assert guess_layouts(24832) == [layout(RNG19, 128)]
    assert guess_layouts(6400) == [layout(RNG19, 32)]
    assert guess_layouts(1234) == []


# -- IMU ----------------------------------------------------------------------------------------

def test_legacy_imu_packet(recordings):
    base = recordings / DATA
    info = load_metadata(base / "OS-1-64_sensor_config_reduced.json")
    first = next(read_udp(base / "OS-1-64_1024x10_fw20.pcap", dst_port=7503)).payload
    (sample,) = decode_imu(first, info)
    # (-0.0288, 0.0222, 0.9961) g and (-0.572, 1.289, -0.755) deg/s in the IMU frame: the
    # default imu_to_sensor rotation is identity, then FRD flips y and z.
    np.testing.assert_allclose(sample.accel_mps2, np.array([-0.02880859, -0.0222168,
                                                            -0.99609375]) * G, rtol=1e-6)
    np.testing.assert_allclose(np.rad2deg(sample.gyro_rps), [-0.5722046, -1.2893677,
                                                             0.7553101], rtol=1e-6)
    assert (sample.sys_ns, sample.accel_ns, sample.gyro_ns) == (
        278215156970, 278215370890, 278215592400)
    assert sample.t_ns == sample.gyro_ns
    assert decode_imu(first[:40], info) is None
    assert decode_imu(first[:24] + struct.pack("<f", float("nan")) + first[28:], info) is None


def test_accel32_gyro32_nmea_imu_packet():
    info = synthetic_info(RNG19, 64, extra={"data_format": {"udp_profile_lidar": RNG19,
                                                            "udp_profile_imu": IMU_NMEA}})
    assert info.imu_profile == IMU_NMEA
    assert info.imu_measurements_per_packet == 8
    packet = bytearray(32 + 100 + 36 * 8 + 32)
    for i in range(8):
        struct.pack_into("<QHH6f", packet, 132 + 36 * i, 1000 + i, i, 0 if i == 3 else 1,
                         0.0, 0.0, 1.0, 10.0 * i, 0.0, 0.0)
    samples = decode_imu(bytes(packet), info)
    assert [s.t_ns for s in samples] == [1000, 1001, 1002, 1004, 1005, 1006, 1007]
    np.testing.assert_allclose(samples[0].accel_mps2, [0, 0, -G])
    assert samples[-1].gyro_rps[0] == pytest.approx(math.radians(70.0))
    assert decode_imu(bytes(packet[:-1]), info) is None
