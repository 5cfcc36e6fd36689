"""Built-in simulators and the ``edge simulate`` command, registered through the hooks."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from edge.errors import ConfigError, PluginError
from edge.hookspecs import hookimpl
from simulators.camera import CameraSimOptions, make_camera
from simulators.hesai_xt32 import Xt32SimOptions, make_hesai_xt32
from simulators.nmea_gnss import NmeaGnssSimOptions, make_nmea_gnss
from simulators.ouster import OusterSimOptions, make_ouster

_LOG = logging.getLogger(__name__)


@hookimpl
def edge_register_simulators(catalog: Any) -> None:
    catalog.add("camera", make_camera, options=CameraSimOptions,
                summary="camera: rendered world as an MJPEG stream over HTTP on loopback")
    catalog.add("hesai_xt32", make_hesai_xt32, options=Xt32SimOptions,
                summary="Hesai Pandar XT32, point-cloud protocol 6.1 over UDP")
    catalog.add("nmea_gnss", make_nmea_gnss, options=NmeaGnssSimOptions,
                summary="GNSS receiver: GGA, RMC, ZDA, HDT over UDP")
    catalog.add("ouster", make_ouster, options=OusterSimOptions,
                summary="Ouster OS1/OS2: lidar and IMU packets over UDP, HTTP API on loopback")


@hookimpl
def edge_register_commands(catalog: Any) -> None:
    catalog.add("simulate", add_simulate_command,
                summary="run a scenario's simulated sensors on their wire protocols")


def add_simulate_command(subparsers: Any) -> Callable[[argparse.Namespace], int]:
    p = subparsers.add_parser(
        "simulate", help="run a scenario's simulated sensors (UDP on their real protocols)")
    p.add_argument("scenario", help="scenario YAML file, or a built-in name (harbour)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--realtime", action="store_true", help="sim time = wall time (default)")
    pace.add_argument("--speed", type=float, default=None,
                      help="sim seconds per wall second; 0 = as fast as possible")
    p.add_argument("--seconds", type=float, default=None,
                   help="stop after this much sim time (default: the scenario's duration_s)")
    p.add_argument("--truth", type=Path, default=None,
                   help="write ground truth as JSON lines (target id, time, lat, lon, class)")
    p.add_argument("--truth-rate", type=float, default=10.0, help="truth records per second")
    return simulate


def simulate(args: argparse.Namespace) -> int:
    """The ``edge simulate`` handler: 0 on a clean stop, 2 on a bad scenario, 1 on failure."""
    from edge.plugins import build_registry
    from simulators.runner import Simulation, load_scenario

    speed = 1.0 if args.realtime or args.speed is None else float(args.speed)
    try:
        registry = getattr(args, "registry", None) or build_registry()
        scenario = load_scenario(args.scenario)
        sim = Simulation(scenario, registry.simulators, speed=speed)
    except (ConfigError, PluginError, ValueError) as err:
        print(f"edge simulate: {err}", file=sys.stderr)
        return 2

    async def main() -> dict[str, Any]:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):  # not main thread
                loop.add_signal_handler(sig, stop.set)
        for d in sim.devices:
            _LOG.info("simulating %s (%s) -> %s:%d", d.name, d.spec.sim, *d.address)
        try:
            return await sim.run(stop, args.seconds, args.truth, args.truth_rate,
                                 log_interval_s=5.0)
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.remove_signal_handler(sig)

    try:
        status = asyncio.run(main())
    except Exception as err:  # a device failed: say so, exit non-zero
        print(f"edge simulate: {err!r}", file=sys.stderr)
        return 1
    _LOG.info("simulate: stopped after %.1f s of sim time: %s", status["sim_time_s"],
              status["devices"])
    return 0
