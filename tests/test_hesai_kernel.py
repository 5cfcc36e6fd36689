"""The compiled XT32 kernel (numba, optional) against the pure-numpy path, its oracle, and the
packet check's fast path against its full one.

The same packets through both decode paths must give the same arrays bit for bit: the real
dual-return capture with every turn option, a cut elsewhere, the native frame and a batch with
corrupted packets. Kernel tests are skipped where numba is not installed.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.hesai_xt32 import kernels
from drivers.hesai_xt32.calibration import Xt32Calibration
from drivers.hesai_xt32.driver import FrameAssembler, Xt32Options
from drivers.hesai_xt32.protocol import _inspect_full, decode_packets, inspect_packet
from edge.pcap import read_udp

DATA = "hesai/nebula_xt32_dual"
FIELDS = ("xyz", "t_ns", "reflectivity", "channel", "return_id", "turn", "reasons",
          "packet_time_ns", "return_mode", "motor_rpm", "udp_sequence")
CLOUD = ("xyz", "t_ns", "intensity", "channel", "return_id")
needs_numba = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba not installed")


@pytest.fixture(scope="module")
def capture(recordings):
    base = recordings / DATA
    pkts = list(read_udp(base / "xt32_dual_4scans.pcap", dst_port=2368))
    return ([p.payload for p in pkts], [p.t_ns for p in pkts],
            Xt32Calibration.load(base / "PandarXT32.csv"))


def damaged(payloads: list[bytes]) -> list[bytes]:
    """Every 37th packet with one field broken (a check it must fail), the rest intact."""
    out = []
    for i, p in enumerate(payloads):
        data = bytearray(p)
        if i % 37 == 5:
            at = (0, 6, 9, 1062, 13 + 130 * (i % 8), 1066, 1074)[i % 7]
            data[at] = 0xFF
        out.append(bytes(data))
    return out


def same(a: object, b: object, names: tuple[str, ...]) -> None:
    for name in names:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)


@needs_numba
@pytest.mark.parametrize("kw", [{}, {"only_turn": 2}, {"only_turn": -1}, {"frame": "native"},
                                {"cut_azimuth_deg": 181.5, "only_turn": 1},
                                {"prev_azimuth": 35990, "min_range_m": 2.0,
                                 "max_range_m": 30.0}])
def test_decode_kernel_equals_numpy(capture, kw):
    payloads, _, calib = capture
    for buf in (b"".join(payloads), b"".join(damaged(payloads))):
        a = decode_packets(buf, calib, compiled=False, **kw)
        b = decode_packets(buf, calib, compiled=True, **kw)
        assert a.n_turns == b.n_turns
        assert len(a) > 100
        same(a, b, FIELDS)


@needs_numba
def test_assembler_kernel_equals_numpy(capture):
    payloads, times, calib = capture
    results = []
    for compiled in (False, True):
        asm = FrameAssembler("k", calib, Xt32Options(), compiled=compiled)
        out = [f for p, t in zip(damaged(payloads), times, strict=True)
               if (f := asm.feed(p, t)) is not None]
        out.append(asm.flush())
        results.append((out, asm.counters))
    (fa, ca), (fb, cb) = results
    assert ca == cb
    assert len(fa) == len(fb) >= 4
    for a, b in zip(fa, fb, strict=True):
        assert (a.stamp_ns, a.frame_id, a.complete) == (b.stamp_ns, b.frame_id, b.complete)
        same(a, b, CLOUD)


def test_inspect_fast_path_equals_full_check(capture):
    payloads = capture[0]
    rng = np.random.default_rng(3)
    cases = list(payloads) + damaged(payloads)
    for p in payloads[:300]:  # single random byte flips anywhere in header and tail
        data = bytearray(p)
        at = int(rng.choice(np.r_[0:14, 922:924, 1052:1080]))
        data[at] = int(rng.integers(256))
        cases.append(bytes(data))
    for p in cases:
        assert inspect_packet(p) == _inspect_full(p)
