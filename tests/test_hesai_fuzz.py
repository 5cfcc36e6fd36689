"""Fuzz: random and mutated packets on both XT32 ports. Nothing may raise or hang, and every
packet that is not valid must be counted as rejected.

The point-cloud packets are mutations of the real capture (bit flips, truncation, extension,
header and tail corruption, whole random packets), generated with numpy in one go. Packets are
fed in capture order, with the mutations sprinkled in, so the assembler also closes rotations
and decodes them. The expected number of rejects comes from the vectorised validator
(``protocol.validate_packets``), an independent twin of the per-packet check the assembler uses.
"""

from __future__ import annotations

import signal
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from drivers.hesai_xt32 import FrameAssembler, GpsDecoder, Xt32Decoder, Xt32Options
from drivers.hesai_xt32.calibration import Xt32Calibration
from drivers.hesai_xt32.gps import decode_gps_packet
from drivers.hesai_xt32.protocol import PACKET_SIZE, as_packets, validate_packets
from edge.pcap import read_udp
from simulators.hesai_xt32_control import encode_gps_packet

PCAP = Path("hesai/nebula_xt32_dual/xt32_dual_4scans.pcap")
N_POINTS = 100_000  # the issue asks for at least 10^5 per decoder
N_GPS = 100_000
T0 = 1_673_400_677_802_009_732


def mutate(base: np.ndarray, n: int, rng: np.random.Generator,
           header: tuple[int, ...] = (), max_extra: int = 64) -> list[bytes]:
    """``n`` packets made from the rows of ``base`` (in order, wrapping round): a quarter left
    intact, the rest bit-flipped, truncated, extended, header-corrupted or replaced with noise.
    ``header`` lists the byte offsets worth corrupting on purpose."""
    rows, size = base.shape
    idx = np.arange(n) % rows
    buf = np.zeros((n, size + max_extra), dtype=np.uint8)
    buf[:, :size] = base[idx]
    buf[:, size:] = rng.integers(0, 256, (n, max_extra), dtype=np.uint8)
    kind = rng.integers(0, 8, n)  # 0,1 intact; 2,3 flips; 4 trunc; 5 extend; 6 header; 7 noise
    length = np.full(n, size)
    flips = np.flatnonzero((kind == 2) | (kind == 3))
    n_bits = rng.integers(1, 9, flips.size)
    rows_f = np.repeat(flips, n_bits)
    pos = rng.integers(0, size, rows_f.size)
    np.bitwise_xor.at(buf, (rows_f, pos), (1 << rng.integers(0, 8, rows_f.size)).astype(np.uint8))
    trunc = kind == 4
    length[trunc] = rng.integers(0, size, int(trunc.sum()))
    ext = kind == 5
    length[ext] = size + rng.integers(1, max_extra + 1, int(ext.sum()))
    hdr = np.flatnonzero(kind == 6)
    if header and hdr.size:
        cols = np.asarray(header)[rng.integers(0, len(header), hdr.size)]
        buf[hdr, cols] = rng.integers(0, 256, hdr.size, dtype=np.uint8)
    noise = np.flatnonzero(kind == 7)
    buf[noise, :size] = rng.integers(0, 256, (noise.size, size), dtype=np.uint8)
    length[noise] = rng.choice([size, *rng.integers(0, size + max_extra, 3)], noise.size)
    return [buf[i, :length[i]].tobytes() for i in range(n)]


def expected_rejects(packets: list[bytes]) -> int:
    """Rejects by the vectorised validator: wrong length, or a non-zero reason code."""
    full = [p for p in packets if len(p) == PACKET_SIZE]
    codes = validate_packets(as_packets(np.frombuffer(b"".join(full), np.uint8)))
    return len(packets) - len(full) + int(np.count_nonzero(codes))


# The fields whose corruption the validator must notice: SOP, version, layout, return mode
# and count, distance unit, the block azimuth high bytes, the date and the microseconds.
POINT_HEADER = (0, 1, 2, 3, 6, 7, 9, 10, *(13 + 130 * b for b in range(8)), 1062, 1065, 1066,
                1067, 1068, 1069, 1070, 1073, 1074)
GPS_HEADER = (0, 1, *range(2, 14), 507)


@contextmanager
def deadline(seconds: int) -> Iterator[None]:
    """Fail, rather than hang, when the body runs past ``seconds``."""
    def expired(signum: int, frame: object) -> None:
        raise TimeoutError(f"fuzzing did not finish in {seconds} s")

    old = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def run_points(real: np.ndarray, n: int, seed: int) -> tuple[Counter[str], int, list]:
    rng = np.random.default_rng(seed)
    packets = mutate(real, n, rng, POINT_HEADER)
    counters: Counter[str] = Counter()
    asm = FrameAssembler("fuzz", Xt32Calibration.load(), Xt32Options(), counters=counters)
    frames = []
    for i, p in enumerate(packets):
        frame = asm.feed(p, T0 + i * 200_000)
        if frame is not None:
            frames.append(frame)
    last = asm.flush()
    if last is not None:
        frames.append(last)
    return counters, expected_rejects(packets), frames


def gps_base() -> np.ndarray:
    rmc = "$GPRMC,031929.00,A,6326.40000,N,01024.00000,E,3.10,45.0,250719,,,A*"
    body = rmc[1:-1]
    c = 0
    for ch in body.encode():
        c ^= ch
    good = encode_gps_packet(1_564_024_769 * 10**9, f"{rmc}{c:02X}", locked=True)
    assert decode_gps_packet(good).nmea is not None
    return np.frombuffer(good, np.uint8).reshape(1, -1)


def run_gps(n: int, seed: int) -> tuple[Counter[str], list[bytes]]:
    rng = np.random.default_rng(seed)
    packets = mutate(gps_base(), n, rng, GPS_HEADER, max_extra=32)
    dec = GpsDecoder()
    for i, p in enumerate(packets):
        dec.feed(p, T0 + i)
    return dec.counters, packets


@pytest.fixture(scope="module")
def real(recordings: Path) -> np.ndarray:
    payloads = [p.payload for p in read_udp(recordings / PCAP, dst_port=2368)]
    return np.frombuffer(b"".join(payloads), np.uint8).reshape(-1, PACKET_SIZE)


def test_point_packets(real: np.ndarray) -> None:
    with deadline(60):
        counters, rejects, frames = run_points(real, N_POINTS, seed=1)
    assert counters["packets"] == N_POINTS
    counted = sum(v for k, v in counters.items() if k.startswith("rejected_"))
    assert counted == rejects
    assert N_POINTS // 10 < rejects < N_POINTS * 3 // 4  # both kinds were exercised
    assert counters["rotation_overflows"] == 0
    # corrupted sequence numbers do not turn into billions of "lost" packets
    assert counters["packets_lost"] < N_POINTS * 1000
    assert len(frames) >= N_POINTS // 1000  # real rotations still came through
    assert counters["frames"] == len(frames)
    for f in frames:
        assert np.isfinite(f.xyz).all()
        assert (np.linalg.norm(f.xyz, axis=1) <= 120.01).all()  # the range clamp held
    reasons = {k for k in counters if k.startswith("rejected_")}
    assert {"rejected_short", "rejected_long", "rejected_bad_sop"} <= reasons


def test_gps_packets() -> None:
    with deadline(60):
        counters, packets = run_gps(N_GPS, seed=2)
    assert counters["gps_packets"] == N_GPS
    rejected = sum(v for k, v in counters.items() if k.startswith("gps_rejected_"))
    accepted = counters["gps_pps_locked"] + counters["gps_pps_unlocked"]
    assert rejected + accepted == N_GPS
    expected = 0
    for p in packets:  # what the layout says, checked byte by byte here
        if len(p) != 512 or p[:2] != b"\xff\xee" or p[507] > 1 or not p[2:14].isdigit():
            expected += 1
    assert rejected == expected
    assert N_GPS // 10 < rejected < N_GPS * 3 // 4
    assert counters["gps_nmea_invalid"] > 0  # flipped sentence bytes kept the packet


def test_decoder_streams_and_wrong_layouts(real: np.ndarray,
                                           caplog: pytest.LogCaptureFixture) -> None:
    """Both streams and unknown ones through the driver's decoder; a packet of another Hesai
    layout (16 lasers) is reported once however often it comes."""
    caplog.set_level("WARNING")
    dec = Xt32Decoder("fuzz", Xt32Options(), Xt32Calibration.load())
    rng = np.random.default_rng(3)
    xt16 = real[:50].copy()
    xt16[:, 6] = 16
    for p in mutate(real, 2000, rng, POINT_HEADER) + [r.tobytes() for r in xt16]:
        dec.feed("points", p, T0)
    for p in mutate(gps_base(), 500, rng, GPS_HEADER):
        dec.feed("gps", p, T0)
    dec.feed("imu", b"\x00" * 48, T0)
    assert dec.counters["unknown_stream"] == 1
    assert dec.counters["rejected_bad_layout"] >= 50
    assert "16-channel" in dec.notes["mismatch"]["channels"]
    layouts = [r.getMessage() for r in caplog.records if "-channel packets" in r.getMessage()]
    assert len(layouts) == 1  # random corruption of the laser count alone is not reported
    assert "sends 16-channel packets" in layouts[0]
