"""Benchmark: resident memory (RSS) of the daemon as it runs on the boat, case by case.

Each case runs the daemon in its own process, the simulators in another (real sensors are
other boxes; the daemon meets them on loopback), and samples the daemon's ``VmRSS`` (and
``VmHWM``, the peak) from ``/proc`` every second:

- ``idle``: the demo configuration with no simulator at all: drivers, models, pipeline and
  sinks loaded, every sensor silent;
- ``demo``: ``edge demo``'s harbour (XT32, bow, thermal and stereo cameras, GNSS, AIS, the
  autopilot; the lidar strategy);
- ``2x OS1-128 + stereo``: the harbour with two simulated OS1-128 1024x10 (bow and stern) in
  place of the XT32, the stereo pair and the bow camera, the ``mid`` strategy (the stereo
  depth and the camera detector);
- ``long``: the demo for ``--long-minutes`` (30 by default): whether memory grows.

Prints a table (MB after warm-up, at the end, the peak, and growth per 10 minutes after the
first minute) and writes ``bench/out/memory.json`` (the cases run replace their earlier
results, the others are kept) and ``bench/out/memory.png`` (RSS against time). On a 2-core box the simulators cannot render two OS1-128 at 10 Hz and skip frames
(the daemon then holds what a sensor at that rate would have it hold, a frame at a time).

Run: ``PYTHONPATH=. python bench/bench_memory.py [--seconds 60] [--long-minutes 30]
[--cases idle,demo,2x,long]``; ``--long-minutes 0`` skips the long case.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import cpu_model  # noqa: E402

SCENARIOS = REPO / "simulators" / "scenarios"
WARM_S = 20.0  # RSS "after warm-up" is read this long after the daemon started
OS1_128 = {"sim": "ouster", "model": "OS1-128", "lidar_mode": "1024x10",
           "udp_profile_lidar": "RNG19_RFL8_SIG16_NIR16", "firmware": "v3.1.0",
           "timestamp_mode": "TIME_FROM_SYNC_PULSE_IN"}


def _proc_kib(pid: int, key: str) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "edge.cli", "--log-level", "WARNING", *args],
                            cwd=REPO, stdout=log.open("ab"), stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def sample(pid: int, seconds: float, progress: Callable[[float, float], None]
           ) -> list[tuple[float, float]]:
    """(seconds since start, RSS MB) once a second while ``pid`` lives, for ``seconds``."""
    t0 = time.monotonic()
    out: list[tuple[float, float]] = []
    next_report = 60.0
    while (t := time.monotonic() - t0) < seconds:
        kib = _proc_kib(pid, "VmRSS")
        if kib is None:
            break
        out.append((t, kib / 1024.0))
        if t >= next_report:
            progress(t, kib / 1024.0)
            next_report += 60.0
        time.sleep(1.0)
    return out


def two_os1_128(tmp: Path) -> tuple[Path, Path]:
    """The harbour scenario and the demo configuration with two OS1-128 for the XT32, the
    stereo pair and the bow camera, the mid strategy."""
    scen = yaml.safe_load((SCENARIOS / "harbour.yaml").read_text())
    cfg = yaml.safe_load((SCENARIOS / "harbour.edge.yaml").read_text())
    devices = [d for d in scen["devices"]
               if d["name"] not in ("lidar_bow", "thermal_bow", "ais", "autopilot")]
    mounts = {"lidar_bow": {"x": 2.0, "z": -2.5}, "lidar_stern": {"x": -5.0, "z": -2.5,
                                                                  "yaw": 180.0}}
    for k, (name, mount) in enumerate(mounts.items()):
        lidar, imu, http = 7502 + 2 * k, 7503 + 2 * k, 18090 + k
        devices.append({**OS1_128, "name": name, "mount": mount,
                        "target": f"127.0.0.1:{lidar}", "imu_target": f"127.0.0.1:{imu}",
                        "http": f"127.0.0.1:{http}"})
        cfg["sensors"][name] = {"driver": "ouster", "sensor_host": f"127.0.0.1:{http}",
                                "lidar_listen": f"127.0.0.1:{lidar}",
                                "imu_listen": f"127.0.0.1:{imu}", "mount": mount,
                                "max_range_m": 200.0}
    scen["devices"] = devices
    for name in ("thermal_bow", "ais", "autopilot"):
        cfg["sensors"].pop(name)
    cfg["fusion"] = {"strategy": "mid", "master": "lidar_bow",
                     "options": {"cameras": ["camera_bow"], "stereo": "stereo_bow"}}
    scen_path, cfg_path = tmp / "scenario.yaml", tmp / "edge.yaml"
    scen_path.write_text(yaml.safe_dump(scen))
    cfg_path.write_text(yaml.safe_dump(cfg))
    return scen_path, cfg_path


def run_case(name: str, seconds: float, tmp: Path) -> dict[str, Any]:
    """One case: the daemon (and its simulators) for ``seconds``, its RSS sampled."""
    log = tmp / f"{name.split()[0]}.log"
    sim: subprocess.Popen[bytes] | None = None
    if name == "idle":
        daemon = _spawn(["run", "-c", str(SCENARIOS / "harbour.edge.yaml")], log)
    elif name.startswith("2x"):
        scen, cfg = two_os1_128(tmp)
        sim = _spawn(["simulate", str(scen), "--seconds", str(seconds + 30)], log)
        time.sleep(3.0)  # the Ousters' HTTP servers up before the driver asks for metadata
        daemon = _spawn(["run", "-c", str(cfg)], log)
    else:  # the demo: its daemon runs in the demo process, the simulators in a child
        daemon = _spawn(["demo", "--quiet", "--seconds", str(seconds + 30)], log)

    def progress(t: float, mb: float) -> None:
        print(f"  {name}: {t / 60:.0f} min, {mb:.0f} MB", flush=True)

    try:
        rss = sample(daemon.pid, seconds, progress)
        peak = (_proc_kib(daemon.pid, "VmHWM") or 0) / 1024.0
    finally:
        _stop(daemon)
        if sim is not None:
            _stop(sim)
    if not rss:
        raise RuntimeError(f"{name}: the daemon did not run; see {log}")
    warm = next((mb for t, mb in rss if t >= WARM_S), rss[-1][1])
    late = [(t, mb) for t, mb in rss if t >= 60.0]
    growth = None
    if len(late) >= 60:  # a least-squares slope over what came after the first minute
        ts = [t for t, _ in late]
        ms = [mb for _, mb in late]
        mt, mm = sum(ts) / len(ts), sum(ms) / len(ms)
        slope = sum((a - mt) * (b - mm) for a, b in zip(ts, ms, strict=True)) / sum(
            (a - mt) ** 2 for a in ts)
        growth = slope * 600.0
    return {"case": name, "seconds": round(rss[-1][0], 1), "warm_mb": round(warm, 1),
            "end_mb": round(rss[-1][1], 1), "peak_mb": round(peak, 1),
            "growth_mb_per_10min": None if growth is None else round(growth, 2),
            "samples": [(round(t, 1), round(mb, 1)) for t, mb in rss]}


def plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for r in results:
        t = [s[0] / 60 for s in r["samples"]]
        ax.plot(t, [s[1] for s in r["samples"]], label=r["case"])
    ax.set_xlabel("minutes since start")
    ax.set_ylabel("daemon RSS (MB)")
    ax.set_title("edge daemon resident memory")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the short cases")
    ap.add_argument("--long-minutes", type=float, default=30.0,
                    help="length of the long demo case (0: skip it)")
    ap.add_argument("--cases", default="idle,demo,2x,long",
                    help="which cases, comma-separated (default: all)")
    args = ap.parse_args()
    want = set(args.cases.split(","))
    cases = [(n, args.seconds) for n, key in (("idle", "idle"), ("demo", "demo"),
                                              ("2x OS1-128 + stereo", "2x")) if key in want]
    if args.long_minutes > 0 and "long" in want:
        cases.append((f"long ({args.long_minutes:g} min demo)", args.long_minutes * 60))
    results = []
    with tempfile.TemporaryDirectory(prefix="edge-bench-memory-") as tmp:
        for name, seconds in cases:
            print(f"{name}: {seconds:.0f} s", flush=True)
            case_dir = Path(tmp) / str(len(results))
            case_dir.mkdir()
            results.append(run_case(name, seconds, case_dir))
    print(f"\n{'case':28s} {'after 20 s':>10s} {'end':>8s} {'peak':>8s} {'MB/10 min':>10s}")
    for r in results:
        g = r["growth_mb_per_10min"]
        print(f"{r['case']:28s} {r['warm_mb']:10.1f} {r['end_mb']:8.1f} {r['peak_mb']:8.1f} "
              f"{'-' if g is None else f'{g:+.2f}':>10s}")
    out = REPO / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    machine = {"cpu": cpu_model(), "cores_visible": os.cpu_count(),
               "load": Path("/proc/loadavg").read_text().split()[:3]}
    for r in results:
        r["machine"] = machine
    path = out / "memory.json"
    try:  # the cases not run this time stay as an earlier run left them
        kept = [r for r in json.loads(path.read_text())["results"]
                if r["case"] not in {n for n, _ in cases}]
    except (OSError, ValueError, KeyError, TypeError):
        kept = []
    merged = kept + results
    path.write_text(json.dumps({"results": merged}, indent=1))
    plot(merged, out / "memory.png")
    print(f"wrote {out / 'memory.json'} and {out / 'memory.png'} ({machine['cpu']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
