"""Benchmark: Hesai XT32 decoding on one core, against the sensor's own data rate.

Decodes nebula's real dual-return capture (2000 packets, 4 rotations) many times and prints
packets/s, points/s, milliseconds per rotation and the multiple of the sensor's line rate:
640,000 points/s in single return (32 channels x 2000 firings x 10 Hz) and 1,280,000
returns/s in dual return, i.e. 5,000 packets/s at 600 rpm. The goal is >= 50x.
Writes bench/out/xt32_decode.json. Run: ``PYTHONPATH=. python bench/bench_xt32_decode.py``.

glibc returns freed heap tops to the kernel, so a process that allocates and frees
megabytes per frame pays page faults on every rotation. The benchmark reruns itself once with
``MALLOC_TOP_PAD_`` set to show what that costs on this machine.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from bench.common import cpu_model, find_data, measure, pin_one_core  # noqa: E402
from drivers.hesai_xt32 import kernels  # noqa: E402
from drivers.hesai_xt32.calibration import Xt32Calibration  # noqa: E402
from drivers.hesai_xt32.driver import FrameAssembler, replay_pcap  # noqa: E402
from drivers.hesai_xt32.protocol import block_azimuths, decode_packets  # noqa: E402
from edge.pcap import read_udp  # noqa: E402

SINGLE_LINE_RATE = 640_000  # points/s, single return, 600 rpm
DUAL_LINE_RATE = 1_280_000  # returns/s, dual return
DUAL_PACKET_RATE = 5_000  # packets/s, dual return, 600 rpm
TOP_PAD = str(64 * 1024 * 1024)








def run_cases(seconds: float) -> dict[str, object]:
    data = find_data("hesai/nebula_xt32_dual")
    payloads = [p.payload for p in read_udp(data / "xt32_dual_4scans.pcap", dst_port=2368)]
    times_ns = [p.t_ns for p in read_udp(data / "xt32_dual_4scans.pcap", dst_port=2368)]
    calib = Xt32Calibration.load(data / "PandarXT32.csv")

    # One rotation as the assembler decodes it: from the packet that opened it to the one
    # that closed it (rotation 3, nebula's ground-truth cloud).
    last = [block_azimuths(p)[-1] for p in payloads]
    wraps = [i for i in range(1, len(payloads)) if last[i] < last[i - 1] - 18000]
    start, stop = wraps[-2], wraps[-1]
    rotation = b"".join(payloads[start:stop + 1])
    prev_az = last[start - 1]
    n_rot_packets = stop - start
    rot_points = len(decode_packets(rotation, calib, prev_azimuth=prev_az, only_turn=-2))
    everything = b"".join(payloads)
    all_points = len(decode_packets(everything, calib))

    def assembler(compiled: bool | None) -> Callable[[], None]:
        def assemble() -> None:
            asm = FrameAssembler("bench", calib, compiled=compiled)
            for p, t in zip(payloads, times_ns, strict=True):
                asm.feed(p, t)
        return assemble

    assemble = assembler(None)

    asm_probe = FrameAssembler("bench", calib)
    asm_frames = [f for p, t in zip(payloads, times_ns, strict=True)
                  if (f := asm_probe.feed(p, t)) is not None]
    asm_points = sum(len(f) for f in asm_frames)

    cases = {
        "decode one rotation (500 pkt)": (
            lambda: decode_packets(rotation, calib, prev_azimuth=prev_az, only_turn=-2),
            n_rot_packets, rot_points, 1),
        "decode whole capture (2000 pkt)": (
            lambda: decode_packets(everything, calib), len(payloads), all_points, 4),
        "FrameAssembler.feed, packet by packet": (
            assemble, len(payloads), asm_points, len(asm_frames)),
    }
    if kernels.AVAILABLE:  # the same with the pure-numpy fallback
        cases["decode one rotation, numpy path"] = (
            lambda: decode_packets(rotation, calib, prev_azimuth=prev_az, only_turn=-2,
                                   compiled=False), n_rot_packets, rot_points, 1)
        cases["FrameAssembler.feed, numpy path"] = (
            assembler(False), len(payloads), asm_points, len(asm_frames))
    cases |= {
        "replay_pcap: file -> frames": (
            lambda: list(replay_pcap(data / "xt32_dual_4scans.pcap", calibration=calib)),
            len(payloads), asm_points, len(asm_frames)),
    }
    results: dict[str, object] = {}
    for name, (fn, n_packets, n_points, n_frames) in cases.items():
        t = measure(fn, seconds, min_runs=5, warmup=1)
        med, best = statistics.median(t), min(t)
        results[name] = {
            "runs": len(t), "median_s": med, "best_s": best, "packets": n_packets,
            "points": n_points, "frames": n_frames,
            "packets_per_s": n_packets / med, "points_per_s": n_points / med,
            "ms_per_frame": med / n_frames * 1e3,
            "x_single_line_rate": n_points / med / SINGLE_LINE_RATE,
            "x_dual_real_time": n_packets / med / DUAL_PACKET_RATE,
        }
    return {"cases": results, "malloc_top_pad": os.environ.get("MALLOC_TOP_PAD_"),
            "numba": kernels.AVAILABLE, "loadavg": os.getloadavg()}


def table(results: dict[str, dict[str, float]], title: str) -> str:
    head = (f"{'case':40s} {'packets/s':>10s} {'points/s':>12s} {'ms/frame':>9s} "
            f"{'x 640k pt/s':>11s} {'x dual rt':>9s}")
    lines = [title, head, "-" * len(head)]
    for name, r in results.items():
        lines.append(f"{name:40s} {r['packets_per_s']:10,.0f} {r['points_per_s']:12,.0f} "
                     f"{r['ms_per_frame']:9.2f} {r['x_single_line_rate']:10.1f}x "
                     f"{r['x_dual_real_time']:8.1f}x")
    return "\n".join(lines)




def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="time per case")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    logging.disable(logging.WARNING)  # the capture's 2019 sensor clock warns once per run
    core = pin_one_core()
    out = run_cases(args.seconds)
    if args.child:
        print(json.dumps(out))
        return 0

    report: dict[str, object] = {
        "machine": {"cpu": cpu_model(), "cores_visible": os.cpu_count(), "pinned_core": core,
                    "python": platform.python_version(), "numpy": np.__version__,
                    "platform": platform.platform()},
        "reference_rates": {"single_return_points_per_s": SINGLE_LINE_RATE,
                            "dual_return_returns_per_s": DUAL_LINE_RATE,
                            "dual_return_packets_per_s": DUAL_PACKET_RATE},
        "default_malloc": out["cases"],
    }
    print(table(out["cases"], "XT32 decode, one core, default malloc"))  # type: ignore[arg-type]
    if "MALLOC_TOP_PAD_" not in os.environ:
        env = dict(os.environ, MALLOC_TOP_PAD_=TOP_PAD)
        proc = subprocess.run([sys.executable, __file__, "--child", "--seconds",
                               str(args.seconds)], env=env, capture_output=True, text=True,
                              check=True)
        tuned = json.loads(proc.stdout.strip().splitlines()[-1])["cases"]
        report["malloc_top_pad_64mib"] = tuned
        print()
        print(table(tuned, "same, with MALLOC_TOP_PAD_=64MiB"))
    print("\nx 640k pt/s: decoded points/s over the single-return line rate (640,000 points/s).")
    print("x dual rt: packets/s over the dual-return packet rate (5,000/s = 1,280,000 returns/s).")
    print("The decode runs the compiled kernel when numba is installed (numba: "
          f"{kernels.AVAILABLE}); the 'numpy path' rows are the pure-numpy fallback.")
    out_dir = REPO / "bench" / "out"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "xt32_decode.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out_dir / 'xt32_decode.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
