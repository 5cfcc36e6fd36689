"""``edge demo``: the built-in scenario's simulators and the daemon together, with a live table.

The simulators run in their own process (``edge simulate``), as a real sensor would be a
separate box: the daemon meets them only on loopback UDP, and the demo is the same code path
as the boat.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from edge.hookspecs import hookimpl
from edge.messages import TargetReport

SCENARIOS = Path(__file__).resolve().parent / "scenarios"
DEMO_SCENARIO = SCENARIOS / "harbour.yaml"
DEMO_CONFIG = SCENARIOS / "harbour.edge.yaml"


@hookimpl
def edge_register_commands(catalog: Any) -> None:
    catalog.add("demo", add_demo_command,
                summary="simulators + daemon on the built-in harbour scenario")


def add_demo_command(subparsers: Any) -> Callable[[argparse.Namespace], int]:
    p = subparsers.add_parser(
        "demo", help="run the simulated harbour and the daemon; NMEA to 127.0.0.1:10110")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    p.add_argument("--truth", type=Path, default=None,
                   help="write the scenario ground truth (target id, time, lat, lon) as JSONL")
    p.add_argument("--quiet", action="store_true", help="no live table")
    p.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="also record every sensor's raw packets (MCAP) for `edge replay`")
    return run_demo


def format_sensors(sensors: dict[str, Any]) -> str:
    """One line: each sensor's state and message count (the daemon status' sensors block)."""
    return "sensors: " + ", ".join(f"{name} {info.get('state', '?')} {info.get('messages', 0)}"
                                   for name, info in sensors.items())


def format_table(report: TargetReport) -> str:
    """The live target table: id, class, range, bearing, lat, lon."""
    lines = [f"{'id':>4} {'no':>3} {'class':<12} {'range m':>8} {'brg deg':>8} "
             f"{'lat':>12} {'lon':>12} {'st':>2}"]
    for t in sorted(report.targets, key=lambda t: t.range_m):
        lines.append(f"{t.track_id:>4} {t.number:>3} {t.class_name:<12} {t.range_m:>8.1f} "
                     f"{math.degrees(t.bearing_rad):>8.1f} {t.lat_deg:>12.6f} "
                     f"{t.lon_deg:>12.6f} {t.status:>2}")
    own = report.own
    head = "own ship: unknown" if own is None else (
        f"own ship {own.lat_deg:.6f} {own.lon_deg:.6f} hdg {math.degrees(own.heading_rad):.1f}")
    return "\n".join([head, *lines])


def _start_simulator(seconds: float | None, truth: Path | None) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "edge.cli", "--log-level", "WARNING", "simulate",
           str(DEMO_SCENARIO), "--realtime"]
    if seconds is not None:
        cmd += ["--seconds", str(seconds + 2.0)]
    if truth is not None:
        cmd += ["--truth", str(truth)]
    return subprocess.Popen(cmd)


def run_demo(args: argparse.Namespace) -> int:
    from edge.config import load_config
    from edge.daemon import Daemon
    from edge.plugins import build_registry

    registry = getattr(args, "registry", None) or build_registry()
    config = load_config(DEMO_CONFIG, registry)
    sim = _start_simulator(args.seconds, args.truth)
    last_print = [0.0]

    def on_report(report: TargetReport) -> None:
        now = time.monotonic()
        if args.quiet or now - last_print[0] < 1.0:
            return
        last_print[0] = now
        sys.stdout.write("\x1b[2J\x1b[H" if sys.stdout.isatty() else "\n")
        sys.stdout.write(format_table(report) + "\n"
                         + format_sensors(daemon.status()["sensors"]) + "\n")
        sys.stdout.flush()

    recorder = None
    if args.record is not None:
        from edge.recording import Recorder

        recorder = Recorder.from_config(config, directory=args.record)
    daemon = Daemon(config, registry, on_report=on_report, recorder=recorder)

    async def main() -> int:
        loop = asyncio.get_running_loop()
        if args.seconds is not None:
            loop.call_later(args.seconds, daemon.request_shutdown, "demo time is up")
        return await daemon.run(handle_signals=True)

    try:
        code = asyncio.run(main())
    finally:
        if sim.poll() is None:
            sim.send_signal(signal.SIGINT if os.name == "posix" else signal.SIGTERM)
            try:
                sim.wait(timeout=5)
            except subprocess.TimeoutExpired:
                sim.kill()
    return code
