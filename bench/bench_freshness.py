"""Benchmark: how fresh the NMEA feed is, and what blocks the event loop meanwhile.

Runs the built-in demo (harbour scenario, the simulators in their own process, the daemon in
this one) with the NMEA sink at ``--rate`` Hz sending to a receiver in a separate process,
which stamps every datagram on arrival. Reports:

- TTM lag: arrival minus the instant the TTM says it describes (its UTC field, hhmmss.ss on
  the arrival's day), p50/p99/max. DESIGN "Outputs": every report describes the world at
  the instant it leaves, so this should be the wire's latency alone. Issue 13's bar: within
  50 ms at p99.
- TTM error: the TTM's range and bearing against the simulator's ground truth interpolated
  at that same instant (the target nearest in range/bearing), p50/p95.
- Event-loop lag: a probe that sleeps 10 ms and records how late it wakes, p50/p99/max.
- Slow callbacks: every event-loop callback over ``--slow-ms`` (default 20), by what it is
  (a driver's datagram handler, a task's coroutine), count, total and worst time.

Run: ``python bench/bench_freshness.py [--seconds 30] [--rate 10]`` from the repository root
(the demo's fixed loopback ports must be free). Writes bench/out/freshness.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import cpu_model  # noqa: E402
from plugins.tools.feed_score import range_bearing_truth  # noqa: E402

NM = 1852.0
RECEIVER = r"""
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
with open(sys.argv[1], "w") as out:
    while True:
        data = s.recv(65535)
        rx = time.time_ns()
        for line in data.decode("ascii", "replace").splitlines():
            if line.strip():
                out.write(f"{rx} {line.strip()}\n")
        out.flush()
"""


def utc_ns(hhmmss: str, near_ns: int) -> int:
    """A time of day (``hhmmss.ss``) as UTC ns on the day nearest to ``near_ns``."""
    day = datetime.fromtimestamp(near_ns / 1e9, timezone.utc).replace(
        hour=0, minute=0, second=0, microsecond=0)
    h, m, s = int(hhmmss[:2]), int(hhmmss[2:4]), float(hhmmss[4:])
    t = int(day.timestamp()) * 10**9 + int(round((h * 3600 + m * 60 + s) * 1e9))
    return min((t + k * 86_400 * 10**9 for k in (-1, 0, 1)), key=lambda x: abs(x - near_ns))


def read_feed(path: Path) -> list[tuple[int, str]]:
    out = []
    for line in path.read_text(encoding="ascii", errors="replace").splitlines():
        rx, _, text = line.partition(" ")
        if rx.isdigit():
            out.append((int(rx), text))
    return out


def ttm_rows(feed: list[tuple[int, str]]) -> list[tuple[int, int, float, float, str]]:
    """(arrival ns, described ns, range m, bearing deg, status) of every TTM with a range."""
    rows = []
    for rx, s in feed:
        body = s.split("*", 1)[0]
        f = body.split(",")
        if not f[0].endswith("TTM") or len(f) < 16 or not f[2] or not f[3]:
            continue
        rows.append((rx, utc_ns(f[14], rx), float(f[2]) * NM, float(f[3]), f[12]))
    return rows


def score(rows: list[tuple[int, int, float, float, str]],
          truth: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None
          ) -> dict[str, Any]:
    """Lag and (with truth) the range/bearing error at the described instant."""
    out: dict[str, Any] = {"ttm": len(rows)}
    if not rows:
        return out
    lag = np.array([(rx - t) / 1e6 for rx, t, *_ in rows])
    out.update(lag_p50_ms=float(np.percentile(lag, 50)), lag_p99_ms=float(np.percentile(lag, 99)),
               lag_max_ms=float(lag.max()), lag_min_ms=float(lag.min()),
               within_50ms=float(np.mean(np.abs(lag) <= 50.0)))
    if truth:
        rng_err, brg_err, cross = [], [], []
        for _, t, rng, brg, status in rows:
            if status == "L":
                continue
            best = None
            for tt, tr, tb in truth.values():
                if not tt[0] <= t <= tt[-1]:
                    continue
                r = float(np.interp(t, tt, tr))
                b = float(np.interp(t, tt, tb)) % 360.0
                db = (brg - b + 180.0) % 360.0 - 180.0
                d = math.hypot(rng - r, math.radians(db) * r)  # metres between the two
                if best is None or d < best[0]:
                    best = (d, rng - r, db)
            if best is not None and best[0] < 15.0:  # a target, not clutter or a phantom
                cross.append(best[0])
                rng_err.append(abs(best[1]))
                brg_err.append(abs(best[2]))
        if cross:
            out.update(matched=len(cross), pos_err_p50_m=float(np.percentile(cross, 50)),
                       pos_err_p95_m=float(np.percentile(cross, 95)),
                       range_err_p95_m=float(np.percentile(rng_err, 95)),
                       bearing_err_p95_deg=float(np.percentile(brg_err, 95)))
    return out


class CallbackTimer:
    """Times every event-loop callback (``asyncio.Handle._run``) and keeps the slow ones."""

    def __init__(self, slow_s: float) -> None:
        self.slow_s = slow_s
        self.slow: dict[str, list[float]] = defaultdict(list)
        self._orig = asyncio.events.Handle._run

    @staticmethod
    def describe(handle: asyncio.Handle) -> str:
        cb = getattr(handle, "_callback", None)
        owner = getattr(cb, "__self__", None)
        if isinstance(owner, asyncio.Task):
            coro = owner.get_coro()
            return f"task {getattr(coro, '__qualname__', '?')} [{owner.get_name()}]"
        proto = getattr(owner, "_protocol", None)
        if proto is not None:
            inner = getattr(proto, "_on_datagram", None) or getattr(proto, "_on_data", None)
            what = getattr(inner, "__qualname__", "") if inner is not None else ""
            return f"{type(proto).__qualname__} {what}".strip()
        return getattr(cb, "__qualname__", repr(cb))

    def install(self) -> None:
        orig, timer = self._orig, self

        def _run(handle: asyncio.Handle) -> None:
            t0 = time.perf_counter()
            orig(handle)
            dt = time.perf_counter() - t0
            if dt >= timer.slow_s:
                timer.slow[timer.describe(handle)].append(dt)

        asyncio.events.Handle._run = _run  # type: ignore[method-assign]

    def uninstall(self) -> None:
        asyncio.events.Handle._run = self._orig  # type: ignore[method-assign]

    def table(self) -> list[dict[str, Any]]:
        rows = [{"callback": k, "count": len(v), "total_s": round(sum(v), 3),
                 "max_ms": round(1e3 * max(v), 1)} for k, v in self.slow.items()]
        return sorted(rows, key=lambda r: -r["total_s"])


def run(seconds: float, rate_hz: float, slow_ms: float, work: Path,
        scenario: str | None) -> dict[str, Any]:
    from edge import daemon as daemon_mod
    from simulators import demo

    feed_path, truth_path = work / "feed.txt", work / "truth.jsonl"
    rx = subprocess.Popen([sys.executable, "-c", RECEIVER, str(feed_path)],
                          stdout=subprocess.PIPE, text=True)
    assert rx.stdout is not None
    port = int(rx.stdout.readline())
    data = yaml.safe_load(demo.DEMO_CONFIG.read_text())
    demo.absolute_calibrations(data, demo.ROOT)
    nmea = next(o for o in data["outputs"] if o.get("sink") == "nmea_udp")
    nmea.update(target=f"127.0.0.1:{port}", target_rate_hz=rate_hz)
    config = work / "edge.yaml"
    config.write_text(yaml.safe_dump(data))

    lags: list[float] = []
    orig_run = daemon_mod.Daemon.run

    async def probed(self: Any, *a: Any, **kw: Any) -> int:
        async def probe() -> None:
            loop = asyncio.get_running_loop()
            while True:
                t0 = loop.time()
                await asyncio.sleep(0.01)
                if self.last_report is not None:  # from the first report on
                    lags.append(loop.time() - t0 - 0.01)

        task = asyncio.ensure_future(probe())
        try:
            return await orig_run(self, *a, **kw)
        finally:
            task.cancel()

    timer = CallbackTimer(slow_ms / 1e3)
    args = argparse.Namespace(config=config, seconds=seconds, truth=truth_path, feed=None,
                              scenario=scenario, drop_sensor=[], quiet=True, record=None,
                              strategy=None, night=False, registry=None)
    daemon_mod.Daemon.run = probed  # type: ignore[method-assign]
    timer.install()
    try:
        code = demo.run_demo(args)
    finally:
        timer.uninstall()
        daemon_mod.Daemon.run = orig_run  # type: ignore[method-assign]
        time.sleep(0.2)
        rx.terminate()
        rx.wait(5)
    if code != 0:
        raise SystemExit(f"the demo exited {code}")
    truth = range_bearing_truth(truth_path) if truth_path.exists() else None
    out = score(ttm_rows(read_feed(feed_path)), truth)
    lag_ms = np.array(lags) * 1e3
    if len(lag_ms):
        out.update(loop_lag_p50_ms=float(np.percentile(lag_ms, 50)),
                   loop_lag_p99_ms=float(np.percentile(lag_ms, 99)),
                   loop_lag_max_ms=float(lag_ms.max()), loop_samples=len(lag_ms))
    out["slow_callbacks"] = timer.table()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=10.0, help="the NMEA sink's target_rate_hz")
    ap.add_argument("--slow-ms", type=float, default=20.0)
    ap.add_argument("--scenario", default=None)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "freshness.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="edge-fresh-") as tmp:
        res = run(args.seconds, args.rate, args.slow_ms, Path(tmp), args.scenario)
    res.update(cpu=cpu_model(), seconds=args.seconds, rate_hz=args.rate)
    print(f"{'metric':24s} value")
    for key in ("ttm", "lag_p50_ms", "lag_p99_ms", "lag_max_ms", "within_50ms", "matched",
                "pos_err_p50_m", "pos_err_p95_m", "range_err_p95_m", "bearing_err_p95_deg",
                "loop_lag_p50_ms", "loop_lag_p99_ms", "loop_lag_max_ms"):
        if key in res:
            v = res[key]
            print(f"{key:24s} {v:.3f}" if isinstance(v, float) else f"{key:24s} {v}")
    print(f"\nslow callbacks (>= {args.slow_ms:g} ms): count, total s, worst ms")
    for r in res["slow_callbacks"][:15]:
        print(f"  {r['count']:6d} {r['total_s']:8.3f} {r['max_ms']:8.1f}  {r['callback']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
