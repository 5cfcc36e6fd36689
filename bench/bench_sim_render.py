"""Benchmark: what one frame of each simulated sensor costs on one core, against older trees.

Cases, on the harbour scenarios: the Hesai XT32 (``render_frame``: ray cast, sensor physics
and the packets, as the device does each revolution), the Ouster OS1-64 1024x10, the bow
camera (640x480: render and JPEG, as the device does each frame) and the side-by-side
stereo pair (two 640x480 views and one 1280x480 JPEG). Every tree named runs in its own
child process (its own ``simulators`` and ``edge`` first on ``sys.path``), pinned to one
core with one OpenMP/OpenCV thread, in rounds that take every tree in turn; the table
gives the median ms per frame of each (wall and CPU: CPU time is what a busy box inflates
least) and the ratio of the first tree to this one.

The usual "before" is the code before the honest sensor models (0c6f31b~1)::

    git worktree add /tmp/simspeed-base 0c6f31b~1
    python bench/bench_sim_render.py --before /tmp/simspeed-base

Writes bench/out/sim_render.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CASES = ("xt32", "ouster", "camera_mono", "camera_stereo")
T0 = 1_750_000_000 * 1_000_000_000


def _child(tree: Path, frames: int) -> dict[str, dict[str, list[float]]]:
    """Time every case with the code of ``tree`` (runs in a fresh interpreter)."""
    sys.path.insert(0, str(REPO))
    from bench.common import pin_one_core  # before ``tree`` shadows the packages

    pin_one_core()
    sys.path.insert(0, str(tree))
    import cv2

    cv2.setNumThreads(1)
    from edge.config import read_yaml
    from edge.plugins import build_registry
    from simulators.runner import Simulation, parse_scenario

    registry = build_registry()

    def device(scenario: str, name: str) -> object:
        data = read_yaml(REPO / "simulators" / "scenarios" / f"{scenario}.yaml")
        run = Simulation(parse_scenario(data), registry.simulators, speed=0, start_ns=T0)
        return next(d for d in run.devices if d.spec.name == name)

    def camera(name: str, period_ns: int) -> object:
        dev = device("harbour", name)
        return lambda k: dev.encode(dev.render(T0 + k * period_ns))  # type: ignore[attr-defined]

    xt32, ouster = device("harbour", "lidar_bow"), device("harbour_ouster", "lidar_bow")
    jobs = {"xt32": xt32.render_frame, "ouster": ouster.render_frame,  # type: ignore[attr-defined]
            "camera_mono": camera("camera_bow", 200_000_000),
            "camera_stereo": camera("stereo_bow", 100_000_000)}
    out = {}
    for case, fn in jobs.items():
        fn(0)  # warm: cached rays, lens tables, noise bank
        wall, cpu = [], []
        for k in range(1, frames + 1):
            w0, c0 = time.perf_counter(), time.process_time()
            fn(k)
            wall.append(time.perf_counter() - w0)
            cpu.append(time.process_time() - c0)
        out[case] = {"wall_ms": [1e3 * x for x in wall], "cpu_ms": [1e3 * x for x in cpu]}
    return out


def measure(tree: Path, frames: int) -> dict[str, dict[str, list[float]]]:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    res = subprocess.run([sys.executable, __file__, "--child", str(tree), "--frames",
                          str(frames)], env=env, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"{tree}: the child failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, action="append", default=[],
                    help="an older checkout to time first (repeatable), e.g. a worktree")
    ap.add_argument("--frames", type=int, default=8, help="frames timed per case and round")
    ap.add_argument("--rounds", type=int, default=3,
                    help="rounds, each timing every tree in turn (a box whose load changes "
                         "then weighs on every tree alike)")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        print(json.dumps(_child(args.child.resolve(), args.frames)))
        return 0
    sys.path.insert(0, str(REPO))
    from bench.common import cpu_model

    trees = [*(p.resolve() for p in args.before), REPO]
    runs: dict[str, dict[str, dict[str, list[float]]]] = {
        str(t): {c: {"wall_ms": [], "cpu_ms": []} for c in CASES} for t in trees}
    for _ in range(args.rounds):
        for t in trees:
            for case, times in measure(t, args.frames).items():
                for key, values in times.items():
                    runs[str(t)][case][key] += values
    results = {t: {c: {k: statistics.median(v) for k, v in r.items()} for c, r in per.items()}
               for t, per in runs.items()}
    names = [t.name if t != REPO else "this tree" for t in trees]
    print(f"cpu: {cpu_model()}; one core, median of {args.rounds} x {args.frames} frames, "
          f"ms per frame (wall / CPU)")
    print(f"{'case':14s}" + "".join(f"{n[:20]:>22s}" for n in names)
          + ("   first/this (CPU)" if len(trees) > 1 else ""))
    for case in CASES:
        row = [results[str(t)][case] for t in trees]
        line = f"{case:14s}" + "".join(f"{r['wall_ms']:>12.1f} / {r['cpu_ms']:>6.1f}"
                                       for r in row)
        if len(trees) > 1:
            line += f"   {row[0]['cpu_ms'] / row[-1]['cpu_ms']:>8.2f}"
        print(line)
    dest = REPO / "bench" / "out" / "sim_render.json"
    dest.parent.mkdir(exist_ok=True)
    dest.write_text(json.dumps({"cpu": cpu_model(), "frames": args.frames,
                                "rounds": args.rounds, "ms_per_frame": results},
                               indent=2) + "\n")
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
