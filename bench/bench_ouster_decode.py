"""Benchmark: the Ouster driver's decode against ouster-sdk, side by side, on the sample pcaps.

For each of the four recordings in ``tests/data/ouster/`` (one frame each), on one core:

- ours, packets -> frame: the driver's decoder (``OusterDecoder.feed``: per-packet checks,
  frame assembly, the vectorised decode and XYZ) from lidar payloads in memory to a
  ``PointCloud`` of the valid returns with per-point times, channels and reflectivity;
- sdk, packets -> frame: ouster-sdk's ``FrameBatcher`` into a ``LidarFrame`` plus ``XYZLut``
  (float64 (H, W, 3) for every pixel), from ``LidarPacket`` objects in memory;
- sdk + points: the same, then the valid points picked out with numpy (``xyz[range != 0]``
  and their column times), which is what a driver has to publish;
- ours / sdk, pcap -> frame: both again from the file (``edge.pcap`` + our decoder; the SDK's
  ``PcapPacketSource`` + batcher + ``XYZLut``).

Ratio = SDK time / our time for the same work (above 1: we are faster). ouster-sdk is a
test/bench-only oracle (its licence includes the Ouster freeware EULA). Writes
bench/out/ouster_decode.json. Run: ``PYTHONPATH=. python bench/bench_ouster_decode.py``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import os
import platform
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from bench.common import cpu_model, find_data, measure, pin_one_core  # noqa: E402
from drivers.ouster import OusterDecoder, kernels, load_metadata, replay_pcap  # noqa: E402
from drivers.ouster.crc import crc64_xz  # noqa: E402
from drivers.ouster.protocol import layout_for  # noqa: E402
from edge.pcap import read_udp  # noqa: E402

RECORDINGS = [
    ("OS-1-64 LEGACY 64x1024", "OS-1-64_1024x10_fw20.pcap", "OS-1-64_sensor_config_reduced.json"),
    ("OS-1-32 LEGACY 32x1024", "OS-1-32-G_v2.1.1_1024x10.pcap", "OS-1-32-G_v2.1.1_1024x10.json"),
    ("OS-2-128 RNG19 128x1024", "OS-2-128-U1_v2.3.0_1024x10.pcap",
     "OS-2-128-U1_v2.3.0_1024x10.json"),
    ("OS-0-128 fw3.2 RNG19 1 pkt + CRC", "shot_limiting_test.pcap", "shot_limiting_test.json"),
]








def with_frame_id(payload: bytes, fid: int, legacy: bool, crc: bool) -> bytes:
    """The same packet in another frame, so a long-lived decoder sees a new frame each time."""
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


def bench_frames(pcap: Path, meta: Path) -> list[list[bytes]]:
    """The capture's lidar payloads as 8 frames (frame ids 0..7), which both sides cycle
    through, so that neither reads the same few megabytes from cache every run."""
    info = load_metadata(meta)
    lay = layout_for(info)
    lidar = [p.payload for p in read_udp(pcap) if len(p.payload) == lay.size]
    return [[with_frame_id(p, fid, lay.legacy, info.fw_version is not None
                           and info.fw_version[0] >= 3) for p in lidar] for fid in range(8)]


def our_cases(pcap: Path, meta: Path) -> dict[str, tuple[Callable[[], object], int, int]]:
    info = load_metadata(meta)
    frames = bench_frames(pcap, meta)
    now = time.time_ns()

    def decoder_run(compiled: bool) -> Callable[[], int]:
        decoder = OusterDecoder("bench", info)
        decoder.assembler.compiled = compiled and kernels.AVAILABLE
        state = {"i": 0}

        def decode() -> int:
            batch = frames[state["i"] % 8]
            state["i"] += 1
            n = 0
            for p in batch:
                for frame in decoder.feed("lidar", p, now):
                    n += len(frame)
            return n
        return decode

    decode, decode_numpy = decoder_run(True), decoder_run(False)
    points = max(decode(), decode())  # a one-packet capture emits on the next frame
    max(decode_numpy(), decode_numpy())

    def from_file() -> int:
        return sum(len(f) for f in replay_pcap(pcap, info, include_partial=True))

    cases = {"ours, packets -> frame": (decode, len(frames[0]), points)}
    if kernels.AVAILABLE:
        cases["ours numpy, pkts -> frame"] = (decode_numpy, len(frames[0]), points)
    cases["ours, pcap -> frame"] = (from_file, len(frames[0]), from_file())
    return cases


def sdk_cases(pcap: Path, meta: Path) -> dict[str, tuple[Callable[[], object], int, int]]:
    from ouster.sdk import core
    from ouster.sdk import pcap as opcap

    info = core.SensorInfo(meta.read_text())
    fmt = core.PacketFormat(info)
    frames = []
    for payloads in bench_frames(pcap, meta):  # the very packets our side decodes
        frame_packets = []
        for payload in payloads:
            pk = core.LidarPacket(fmt)
            pk.buf[:] = np.frombuffer(payload, dtype=np.uint8)
            frame_packets.append(pk)
        frames.append(frame_packets)
    state = {"i": 0}
    xyzlut = core.XYZLut(info)

    def batch(source) -> object:
        batcher, frame = core.FrameBatcher(info), core.LidarFrame(info)
        for pk in source:
            if isinstance(pk, core.LidarPacket) and batcher.batch(pk, frame):
                break
        return frame

    def decode() -> object:
        lidar = frames[state["i"] % 8]
        state["i"] += 1
        frame = batch(lidar)
        return frame, xyzlut(frame)

    def points() -> int:
        frame, xyz = decode()
        valid = frame.field(core.ChanField.RANGE) != 0
        pts = xyz[valid]
        times = np.broadcast_to(frame.timestamp, valid.shape)[valid]
        assert len(times) == len(pts)
        return len(pts)

    def from_file() -> object:
        source = (pk for _, pk in opcap.PcapPacketSource(str(pcap), sensor_info=[info]))
        frame = batch(source)
        return xyzlut(frame)

    n_points = points()
    n = len(frames[0])
    return {"sdk, packets -> frame": (decode, n, n_points),
            "sdk + points": (points, n, n_points),
            "sdk, pcap -> frame": (from_file, n, n_points)}


def run(seconds: float) -> dict[str, object]:
    data = find_data("ouster")
    results: dict[str, object] = {}
    for label, pcap, meta in RECORDINGS:
        cases = our_cases(data / pcap, data / meta)
        try:
            cases.update(sdk_cases(data / pcap, data / meta))
        except ImportError:
            print("ouster-sdk not installed: only our side is measured", file=sys.stderr)
        rows: dict[str, dict[str, float]] = {}
        for name, (fn, n_packets, n_points) in cases.items():
            t = measure(fn, seconds, min_runs=20, warmup=3)
            med = statistics.median(t)
            rows[name] = {"runs": len(t), "median_s": med, "best_s": min(t),
                          "packets": n_packets, "points": n_points,
                          "packets_per_s": n_packets / med, "points_per_s": n_points / med,
                          "ms_per_frame": med * 1e3}
        # (row that shows it, ours, theirs): the SDK rows show ours against them; the numpy
        # row shows itself against the SDK's dense image.
        for at, ours, theirs in (
                ("sdk, packets -> frame", "ours, packets -> frame", "sdk, packets -> frame"),
                ("sdk + points", "ours, packets -> frame", "sdk + points"),
                ("sdk, pcap -> frame", "ours, pcap -> frame", "sdk, pcap -> frame"),
                ("ours numpy, pkts -> frame", "ours numpy, pkts -> frame",
                 "sdk, packets -> frame")):
            if theirs in rows and ours in rows:
                rows[at]["ratio_ours_over_theirs"] = (rows[theirs]["median_s"]
                                                      / rows[ours]["median_s"])
        results[label] = rows
    return results


def table(results: dict[str, dict[str, dict[str, float]]]) -> str:
    head = (f"{'recording':34s} {'case':24s} {'packets/s':>10s} {'points/s':>12s} "
            f"{'ms/frame':>9s} {'ours/sdk':>9s}")
    lines = [head, "-" * len(head)]
    for label, rows in results.items():
        for i, (name, r) in enumerate(rows.items()):
            ratio = r.get("ratio_ours_over_theirs")
            lines.append(f"{label if i == 0 else '':34s} {name:24s} {r['packets_per_s']:10,.0f} "
                         f"{r['points_per_s']:12,.0f} {r['ms_per_frame']:9.3f} "
                         f"{'' if ratio is None else f'{ratio:8.2f}x':>9s}")
    return "\n".join(lines)




def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="time per case")
    args = parser.parse_args()
    logging.disable(logging.WARNING)  # the captures' power-on clocks warn once per decoder
    warnings.simplefilter("ignore", FutureWarning)
    core = pin_one_core()
    results = run(args.seconds)
    try:
        sdk_version = importlib.metadata.version("ouster-sdk")
    except importlib.metadata.PackageNotFoundError:
        sdk_version = None
    report = {"machine": {"cpu": cpu_model(), "cores_visible": os.cpu_count(),
                          "loadavg": os.getloadavg(), "numba": kernels.AVAILABLE,
                          "pinned_core": core, "python": platform.python_version(),
                          "numpy": np.__version__, "ouster_sdk": sdk_version,
                          "platform": platform.platform()},
              "results": results}
    print(table(results))  # type: ignore[arg-type]
    print("\nours/sdk: the SDK's time over ours for the same frame (above 1: we are faster).")
    print("'sdk, packets -> frame' gives an (H, W, 3) image; 'sdk + points' also picks the")
    print("valid returns and their times, as our PointCloud carries them. 'ours' runs the")
    print("compiled kernel when numba is installed; 'ours numpy' is the pure-numpy fallback")
    print("(its ratio: against 'sdk, packets -> frame'). Both sides cycle through the same 8")
    print("frames of packets.")
    out_dir = REPO / "bench" / "out"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "ouster_decode.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out_dir / 'ouster_decode.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
