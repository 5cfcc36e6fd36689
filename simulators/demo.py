"""``edge demo``: the built-in scenario's simulators and the daemon together, with a live table.

The simulators run in their own process (``edge simulate``), as a real sensor would be a
separate box: the daemon meets them only on loopback UDP, and the demo is the same code path
as the boat.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

from edge.errors import ConfigError, ConfigProblem
from edge.hookspecs import hookimpl
from edge.messages import TargetReport

SCENARIOS = Path(__file__).resolve().parent / "scenarios"
DEMO_SCENARIO = SCENARIOS / "harbour.yaml"
DEMO_CONFIG = SCENARIOS / "harbour.edge.yaml"
ROOT = Path(__file__).resolve().parents[1]  # what the built-in config's relative paths are from
CALIBRATION_KEYS = ("calibration", "calibration_left", "calibration_right")
# `--strategy` for the built-in harbour: the fusion options each one reads (others: none)
STRATEGY_OPTIONS: dict[str, dict[str, Any]] = {
    "lidar": {},
    "late": {"cameras": ["camera_bow"]},
    "mid": {"cameras": ["camera_bow"], "stereo": "stereo_bow"},
    "early": {"cameras": ["camera_bow"], "thermal": "thermal_bow"},
}
# `--night`: every camera simulator's light (as plugins/tools/fusion_scenes.py makes night):
# no sun, the targets' navigation lights (simulators/camera_lights.py), deck floods; thermal
# cameras see the hulls' own warmth and no solar gain
NIGHT: dict[str, Any] = {"light": "night", "deck_lights": True, "sun_elevation_deg": -5.0}
START_WAIT_S = 30.0  # --seconds count from the first target report, or from this long after start


@hookimpl
def edge_register_commands(catalog: Any) -> None:
    catalog.add("demo", add_demo_command,
                summary="simulators + daemon on the built-in harbour scenario")


def add_demo_command(subparsers: Any) -> Callable[[argparse.Namespace], int]:
    p = subparsers.add_parser(
        "demo", help="run the simulated harbour and the daemon; NMEA to 127.0.0.1:10110")
    p.add_argument("--seconds", type=float, default=None,
                   help="stop after this long (counted from the daemon's first report)")
    p.add_argument("--truth", type=Path, default=None,
                   help="write the scenario ground truth (target id, time, lat, lon) as JSONL")
    p.add_argument("--quiet", action="store_true", help="no live table")
    p.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="also record every sensor's raw packets (MCAP) for `edge replay`")
    p.add_argument("--feed", type=Path, default=None, metavar="FILE",
                   help="also capture the NMEA feed as a plotter receives it (one sentence a "
                        "line after its receive time in ns) for `edge score-feed`")
    p.add_argument("--scenario", default=None, metavar="NAME|FILE",
                   help="another scenario (a file, or a built-in name: harbour, harbour_sea4)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="another daemon configuration (default: the harbour's)")
    p.add_argument("--drop-sensor", action="append", default=[], metavar="NAME",
                   help="leave this sensor out of the daemon's configuration (repeatable): "
                        "e.g. run without the attitude source")
    p.add_argument("--strategy", default=None, metavar="NAME",
                   help="the fusion strategy: lidar, late (the bow camera's detections), mid "
                        "(with the stereo pair), early (one detector on the LiDAR, thermal "
                        "and bow camera composite) or another registered one")
    p.add_argument("--night", action="store_true",
                   help="the scenario at night: no sun, navigation and deck lights in the "
                        "cameras, warm hulls without solar gain in the thermal camera")
    return run_demo


def format_sensors(sensors: dict[str, Any]) -> str:
    """One line: each sensor's state and message count (the daemon status' sensors block)."""
    return "sensors: " + ", ".join(f"{name} {info.get('state', '?')} {info.get('messages', 0)}"
                                   for name, info in sensors.items())


def with_strategy(data: dict[str, Any], name: str, known: list[str]) -> dict[str, Any]:
    """The configuration with its fusion block set to strategy ``name`` (the built-in
    harbour's cameras for late and mid); ConfigError listing ``known`` for any other name."""
    if name not in known:
        raise ConfigError([ConfigProblem("--strategy", name, "one of the registered "
                                         f"strategies: {', '.join(known)}")], "edge demo")
    fusion = {k: v for k, v in data.get("fusion", {}).items() if k != "options"}
    options = STRATEGY_OPTIONS.get(name, {})
    return {**data, "fusion": {**fusion, "strategy": name, **({"options": options}
                                                              if options else {})}}


def named_cameras(fusion: dict[str, Any]) -> set[str]:
    """Every sensor name the fusion options mention (a name or a list of names)."""
    names: set[str] = set()
    for value in (fusion.get("options") or {}).values():
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, str):
                names.add(v)
    return names


def unread_cameras(data: dict[str, Any]) -> list[str]:
    """The stereo and thermal cameras no fusion option names: nothing would read them, and
    simulating one (two rendered views a frame; a thermal render and its 16-bit PNG) costs
    as much CPU as the LiDAR. A visual mono camera stays (the status shows it streaming)."""
    named = named_cameras(data.get("fusion", {}))
    return [n for n, s in data.get("sensors", {}).items()
            if isinstance(s, dict) and s.get("driver") == "camera" and n not in named
            and (s.get("side_by_side") or s.get("right")
                 or str(s.get("mode", "visual")).startswith("thermal"))]


def absolute_calibrations(data: dict[str, Any], base: Path) -> None:
    """Calibration paths made absolute from ``base`` (the camera driver reads them from the
    working directory, and the demo may run anywhere)."""
    for sensor in data.get("sensors", {}).values():
        if not isinstance(sensor, dict):
            continue
        for key in CALIBRATION_KEYS:
            value = sensor.get(key)
            if isinstance(value, str) and not Path(value).is_absolute():
                sensor[key] = str(base / value)


def at_night(scen: dict[str, Any], source: str = "scenario") -> dict[str, Any]:
    """The scenario with every camera simulator at night (:data:`NIGHT`); ConfigError when
    it has no camera (nothing would show the night)."""
    devices = scen.get("devices") or []
    cameras = [d for d in devices if isinstance(d, dict) and d.get("sim") == "camera"]
    if not cameras:
        raise ConfigError([ConfigProblem("--night", source, "a scenario with a camera "
                                         "device (sim: camera)")], "edge demo")
    return {**scen, "devices": [{**d, **NIGHT} if d in cameras else d for d in devices]}


def scenario_for(path: Path, directory: Path, drop: Sequence[str] = (),
                 night: bool = False) -> Path:
    """The scenario file, or a copy in ``directory`` without the devices ``drop`` names and,
    with ``night``, at night."""
    if not drop and not night:
        return path
    from edge.config import read_yaml

    scen = read_yaml(path)
    scen["devices"] = [d for d in scen.get("devices", []) if d.get("name") not in drop]
    if night:
        scen = at_night(scen, str(path))
    out = directory / path.name
    out.write_text(yaml.safe_dump(scen, sort_keys=False))
    return out


def format_table(report: TargetReport) -> str:
    """The live target table: id, class, range, bearing, speed, CPA/TCPA (* at risk), AIS
    identity (name, or "dark" when the receiver hears nothing from it), status."""
    lines = [f"{'id':>4} {'no':>3} {'class':<12} {'range m':>8} {'brg deg':>8} "
             f"{'kn':>5} {'cpa m':>7} {'tcpa s':>7} {'ais':<16} {'st':>2}"]
    for t in sorted(report.targets, key=lambda t: t.range_m):
        ais = t.ship_name or (str(t.mmsi) if t.mmsi else t.ais)
        cpa = f"{t.cpa_m:7.0f}" if math.isfinite(t.cpa_m) else f"{'-':>7}"
        tcpa = f"{t.tcpa_s:7.0f}" if math.isfinite(t.tcpa_s) else f"{'-':>7}"
        lines.append(f"{t.track_id:>4} {t.number:>3} {t.class_name:<12} {t.range_m:>8.1f} "
                     f"{math.degrees(t.bearing_rad):>8.1f} {t.speed_mps / KNOT:>5.1f} {cpa} "
                     f"{tcpa} {ais[:16]:<16} {t.status:>1}{'*' if t.risk else ' '}")
    own = report.own
    head = "own ship: unknown" if own is None else (
        f"own ship {own.lat_deg:.6f} {own.lon_deg:.6f} hdg {math.degrees(own.heading_rad):.1f}")
    head += f"  level {report.level or '?'}"
    return "\n".join([head, *lines])


KNOT = 1852.0 / 3600.0


def _start_simulator(truth: Path | None,
                     scenario: str | Path = DEMO_SCENARIO) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "edge.cli", "--log-level", "WARNING", "simulate",
           str(scenario), "--realtime"]
    if truth is not None:
        cmd += ["--truth", str(truth)]
    return subprocess.Popen(cmd)


class _FeedCapture:
    """Receives the NMEA feed on a loopback port of its own and writes every sentence to a
    file, after its receive time (integer ns), one a line."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.setblocking(False)
        self.address = f"127.0.0.1:{self._sock.getsockname()[1]}"
        path.parent.mkdir(parents=True, exist_ok=True)
        self._out = path.open("w", encoding="ascii", errors="replace")

    async def start(self) -> None:
        asyncio.get_running_loop().add_reader(self._sock.fileno(), self._read)

    def _read(self) -> None:
        while True:
            try:
                data = self._sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            rx = time.time_ns()
            for line in data.decode("ascii", "replace").splitlines():
                if line.strip():
                    self._out.write(f"{rx} {line.strip()}\n")
            self._out.flush()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            asyncio.get_event_loop().remove_reader(self._sock.fileno())
        self._sock.close()
        self._out.close()


def run_demo(args: argparse.Namespace) -> int:
    """The demo; exit 2 with every problem of its options or configuration."""
    try:
        return _run_demo(args)
    except ConfigError as err:
        print(err, file=sys.stderr)
        return 2


def _run_demo(args: argparse.Namespace) -> int:
    from edge.config import read_yaml, validate_config
    from edge.daemon import Daemon
    from edge.plugins import build_registry
    from simulators.runner import resolve_scenario

    registry = getattr(args, "registry", None) or build_registry()
    data = read_yaml(args.config or DEMO_CONFIG)
    if args.config is None:
        absolute_calibrations(data, ROOT)
    if getattr(args, "strategy", None) is not None:
        data = with_strategy(data, args.strategy, registry.strategies.names())
    unread = unread_cameras(data) if args.config is None else []
    for name in unread:
        del data["sensors"][name]
    for name in args.drop_sensor:
        if name not in data.get("sensors", {}):
            raise ConfigError([ConfigProblem("--drop-sensor", name, "one of the configured "
                                             f"sensors: {', '.join(data.get('sensors', {}))}")],
                              "edge demo")
        del data["sensors"][name]
    feed = _FeedCapture(args.feed) if args.feed is not None else None
    if feed is not None:  # a second NMEA output, to a port of our own, as a plotter hears it
        nmea = [o for o in data.get("outputs", []) if o.get("sink") == "nmea_udp"]
        data.setdefault("outputs", []).append(
            {**(nmea[0] if nmea else {"sink": "nmea_udp"}), "target": feed.address})
    config = validate_config(data, registry, source=str(args.config or DEMO_CONFIG))
    scenario = resolve_scenario(args.scenario) if args.scenario else DEMO_SCENARIO
    scratch = tempfile.TemporaryDirectory(prefix="edge-demo-")
    try:
        written = scenario_for(scenario, Path(scratch.name), unread,
                               night=getattr(args, "night", False))
    except BaseException:
        scratch.cleanup()
        raise
    sim = _start_simulator(args.truth, written)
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
        if feed is not None:
            await feed.start()
        if args.seconds is not None:  # counted from the first report: a loaded machine
            asyncio.ensure_future(_stop_after(args.seconds))  # takes seconds to start up
        return await daemon.run(handle_signals=True)

    async def _stop_after(seconds: float) -> None:
        waited = 0.0
        while daemon.last_report is None and waited < START_WAIT_S:
            await asyncio.sleep(0.1)
            waited += 0.1
        await asyncio.sleep(seconds)
        daemon.request_shutdown("demo time is up")

    try:
        code = asyncio.run(main())
    finally:
        if feed is not None:
            feed.close()
        if sim.poll() is None:
            sim.send_signal(signal.SIGINT if os.name == "posix" else signal.SIGTERM)
            try:
                sim.wait(timeout=5)
            except subprocess.TimeoutExpired:
                sim.kill()
        scratch.cleanup()
    return code
