"""The compiled Ouster kernel (numba, optional) against the pure-numpy path, its oracle.

The same packets through both paths must give the same arrays bit for bit: the real
recordings whole, in part, shuffled with duplicates, range-limited and with corrupted columns.
Skipped where numba is not installed (the numpy path is then the only one).
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.ouster import kernels, load_metadata
from drivers.ouster.assembler import FrameAssembler
from drivers.ouster.protocol import decode_packets, frame_points, layout_for, make_xyz_lut
from edge.pcap import read_udp

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba not installed")

DATA = "ouster"
RECORDINGS = [
    ("OS-1-64_1024x10_fw20.pcap", "OS-1-64_sensor_config_reduced.json"),
    ("OS-1-32-G_v2.1.1_1024x10.pcap", "OS-1-32-G_v2.1.1_1024x10.json"),
    ("OS-2-128-U1_v2.3.0_1024x10.pcap", "OS-2-128-U1_v2.3.0_1024x10.json"),
    ("shot_limiting_test.pcap", "shot_limiting_test.json"),
]
IDS = [r[0].split("_")[0] for r in RECORDINGS]
CLOUD = ("xyz", "t_ns", "intensity", "channel", "return_id")
POINTS = ("xyz", "t_sensor_ns", "reflectivity", "channel", "per_column")


def same_arrays(a: object, b: object, names: tuple[str, ...]) -> None:
    for name in names:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)


def packets(recordings, pcap: str, meta: str):
    info = load_metadata(recordings / DATA / meta)
    size = layout_for(info).size
    return info, [p.payload for p in read_udp(recordings / DATA / pcap) if len(p.payload) == size]


@pytest.mark.parametrize(("pcap", "meta"), RECORDINGS, ids=IDS)
def test_frame_points_kernel_equals_numpy(recordings, pcap, meta):
    info, payloads = packets(recordings, pcap, meta)
    lay, lut, width = layout_for(info), make_xyz_lut(info), info.columns_per_frame
    rng = np.random.default_rng(7)
    order = rng.permutation(len(payloads))
    batches = [payloads, payloads[len(payloads) // 3: len(payloads) // 2],
               [payloads[i] for i in np.r_[order, order[:3]]]]  # shuffled, with duplicates
    for batch in batches:
        image = decode_packets(b"".join(batch), lay, width)
        for lo, hi in ((1, 0xFFFFFFFF), (1000, 5000), (3000, 2000)):
            same_arrays(frame_points(image, lut, lo, hi, compiled=False),
                        frame_points(image, lut, lo, hi, compiled=True), POINTS)


def renumbered(payloads: list[bytes], info, fid: int) -> list[bytes]:
    """The same packets as frame ``fid`` (the CRC is not checked in these tests)."""
    lay = layout_for(info)
    out = []
    for p in payloads:
        data = bytearray(p)
        for k in range(lay.columns) if lay.legacy else (0,):
            at = lay.mid_offset(k) + 2 if lay.legacy else 2
            data[at:at + 2] = fid.to_bytes(2, "little")
        out.append(bytes(data))
    return out


def corrupted(payloads: list[bytes], info) -> list[bytes]:
    """Middle columns with the valid bit cleared or a measurement id past the frame."""
    lay = layout_for(info)
    out = []
    for i, p in enumerate(payloads):
        data = bytearray(p)
        col = lay.mid_offset(7) - 8
        if i % 5 == 1:  # column 7 not valid
            at = col + lay.col_size - 4 if lay.legacy else col + 10
            data[at] &= 0xFE
        if i % 7 == 2:  # column 8 claims a measurement id outside the frame
            at = lay.mid_offset(8)
            data[at:at + 2] = (info.columns_per_frame + 5).to_bytes(2, "little")
        out.append(bytes(data))
    return out


@pytest.mark.parametrize(("pcap", "meta"), RECORDINGS, ids=IDS)
def test_assembler_kernel_equals_numpy(recordings, pcap, meta):
    info, payloads = packets(recordings, pcap, meta)
    clouds, counters = [], []
    for compiled in (False, True):
        asm = FrameAssembler("k", info, compiled=compiled, verify_crc=False, min_range_m=0.5,
                             max_range_m=60.0)
        assert asm.compiled is compiled
        out = []
        for stream in (renumbered(payloads, info, 1), corrupted(renumbered(payloads, info, 2), info),
                       renumbered(payloads, info, 3)[::2]):
            for p in stream:
                out += asm.feed(p, 1_700_000_000_000_000_000)
            flushed = asm.flush()
            out += [flushed] if flushed is not None else []
        clouds.append(out)
        counters.append(asm.counters)
    assert counters[0] == counters[1]
    if len(payloads) > 2:  # the corrupted columns were seen
        assert counters[0]["columns_bad_measurement_id"] > 0
    assert len(clouds[0]) == len(clouds[1]) >= 3
    for a, b in zip(*clouds, strict=True):
        assert (a.stamp_ns, a.frame_id, a.complete, a.time_quality) == (
            b.stamp_ns, b.frame_id, b.complete, b.time_quality)
        same_arrays(a, b, CLOUD)
