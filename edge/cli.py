"""The ``edge`` command line: run, check-config, plugins, record, replay, and plugins' commands."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from edge.config import Config, Mount, load_config, validate_config
from edge.errors import ConfigError, PluginError
from edge.messages import Frame, Message, PointCloud, TargetReport
from edge.plugins import Registry, build_registry
from edge.status import json_safe, report_targets

EXIT_CONFIG = 2

Handler = Callable[[argparse.Namespace], int]


def _load(path: str, registry: Registry) -> Config | None:
    """The validated configuration, or None after printing every problem."""
    try:
        return load_config(path, registry)
    except ConfigError as err:
        print(err, file=sys.stderr)
        return None


def _log_warnings(cfg: Config) -> None:
    """What validation found doubtful, logged once as the daemon starts."""
    for warning in cfg.warnings:
        logging.getLogger("edge.config").warning("configuration: %s", warning)


def _check_config(args: argparse.Namespace, registry: Registry) -> int:
    cfg = _load(args.file, registry)
    if cfg is None:
        return EXIT_CONFIG
    for warning in cfg.warnings:
        print(f"{args.file}: warning: {warning}", file=sys.stderr)
    sensors = ", ".join(f"{n} ({s.driver})" for n, s in cfg.sensors.items())
    sinks = ", ".join(o.sink for o in cfg.outputs) or "none"
    print(f"{args.file}: OK; sensors: {sensors}; master: {cfg.master}; "
          f"strategy: {cfg.strategy.name}; outputs: {sinks}")
    return 0


def _run(args: argparse.Namespace, registry: Registry) -> int:
    from edge.daemon import run_daemon

    cfg = _load(args.config, registry)
    if cfg is None:
        return EXIT_CONFIG
    _log_warnings(cfg)
    return run_daemon(cfg, registry)


class _ReportLog:
    """``--targets``: every TargetReport as one JSON line."""

    def __init__(self, path: str | None) -> None:
        # line-buffered: a killed process leaves whole lines
        self._f = open(path, "w", encoding="utf-8", buffering=1) if path else None  # noqa: SIM115

    def __call__(self, report: TargetReport) -> None:
        if self._f is not None:
            own = dataclasses.asdict(report.own) if report.own is not None else None
            line = {"t_ns": report.t_ns, "own": own, "targets": report_targets(report)}
            self._f.write(json.dumps(json_safe(line)) + "\n")  # NaN (no HDOP...) -> null

    def close(self) -> None:
        if self._f is not None:
            self._f.close()


def _daemon_main(daemon: Any, seconds: float | None = None) -> int:
    from edge.daemon import EXIT_INTERRUPTED

    async def main() -> int:
        if seconds is not None:
            asyncio.get_running_loop().call_later(seconds, daemon.request_shutdown,
                                                  "time is up")
        return int(await daemon.run(handle_signals=True))

    try:
        return asyncio.run(main())
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


def _record(args: argparse.Namespace, registry: Registry) -> int:
    from edge.daemon import Daemon

    cfg = _load(args.config, registry)
    if cfg is None:
        return EXIT_CONFIG
    _log_warnings(cfg)
    settings = cfg.raw.recording.model_copy(update={"enabled": True, "dir": Path(args.output)})
    cfg = dataclasses.replace(cfg, raw=cfg.raw.model_copy(update={"recording": settings}))
    log = _ReportLog(args.targets)
    try:
        daemon = Daemon(cfg, registry, on_report=log)
        code = _daemon_main(daemon, args.seconds)
    finally:
        log.close()
    rec = daemon.recorder
    if rec is not None:
        print(f"recorded {rec.counters['messages']} packets ({rec.counters['dropped']} "
              f"dropped) to {len(rec.files)} file(s) in {rec.directory}")
    return code


def _replay_config(args: argparse.Namespace, registry: Registry, files: list[Path],
                   workdir: Path) -> Config | None:
    """-c, else the recording's own, else one sensor from --driver (pcaps)."""
    from edge.replay import config_from_recording

    if args.config is not None:
        cfg = _load(args.config, registry)
        if cfg is not None and args.no_outputs:
            cfg = dataclasses.replace(cfg, outputs=[])
        return cfg
    try:
        cfg = config_from_recording(files, registry, workdir, outputs=not args.no_outputs)
        if cfg is not None:
            return cfg
        if args.driver is None:
            return _guessed_config(args, registry, files)
        block: dict[str, Any] = {"driver": args.driver}
        if args.metadata is not None:
            fields = registry.drivers.get(args.driver).options.model_fields
            key = next((k for k in ("metadata", "calibration") if k in fields), None)
            if key is None:
                print(f"edge replay: driver {args.driver} takes no metadata file",
                      file=sys.stderr)
                return None
            block[key] = args.metadata
        return validate_config({"sensors": {args.driver: block}}, registry,
                               source="--driver")
    except (ConfigError, PluginError) as err:
        print(err, file=sys.stderr)
        return None


def _guessed_config(args: argparse.Namespace, registry: Registry, files: list[Path]
                    ) -> Config | None:
    """No -c, no --driver: the drivers say whose capture it is (``edge.sensor_guess``)."""
    from edge.replay import is_mcap
    from edge.sensor_guess import GuessError, guess_sensor_block

    capture = next((f for f in files if not is_mcap(f)), None)
    if capture is None:
        print("edge replay: this file holds no configuration; give -c CONFIG "
              "(or, for one LiDAR's capture, --driver NAME [--metadata FILE])",
              file=sys.stderr)
        return None
    metadata = Path(args.metadata) if args.metadata is not None else None
    if metadata is not None and not metadata.is_file():
        print(f"edge replay: no such file: {metadata}", file=sys.stderr)
        return None
    try:
        name, block, guess = guess_sensor_block(capture, registry, metadata)
    except GuessError as err:
        print(err, file=sys.stderr)
        return None
    print(f"replay: guessed driver {guess.driver} from {guess.reason}")
    return validate_config({"sensors": {name: block}}, registry,
                           source=f"the guess for {capture.name}")


def _in_body_frame(cloud: PointCloud, mount: Mount) -> PointCloud:
    """``--frame body``: the sensor's points through its mount, as the pipeline merges them."""
    if cloud.frame == Frame.BODY:
        return cloud
    from edge.geo import transform_points

    return dataclasses.replace(cloud, frame=Frame.BODY,
                               xyz=transform_points(cloud.xyz, mount.rotation(),
                                                    mount.translation()))


def _replay(args: argparse.Namespace, registry: Registry) -> int:
    from edge.daemon import Daemon
    from edge.pointcloud_io import write_cloud
    from edge.replay import ReplaySource, expand

    if not args.fast and args.speed <= 0:
        print("edge replay: --speed must be positive (or --fast)", file=sys.stderr)
        return EXIT_CONFIG
    files = expand(args.files)
    missing = [str(f) for f in files if not f.is_file()]
    if missing or not files:
        print(f"edge replay: no such file: {', '.join(missing) or ' '.join(args.files)}",
              file=sys.stderr)
        return EXIT_CONFIG
    saved = [0]
    mounts: dict[str, Mount] = {}
    axes = "frd" if args.frame == "frd" else "flu"

    def save(msg: Message) -> None:
        if not isinstance(msg, PointCloud):
            return
        if args.frame == "body":
            msg = _in_body_frame(msg, mounts.get(msg.sensor, Mount()))
        path = Path(pattern.format(n=saved[0], sensor=msg.sensor, frame_id=msg.frame_id,
                                   stamp_ns=msg.stamp_ns))
        path.parent.mkdir(parents=True, exist_ok=True)
        write_cloud(path, msg, extra=args.extra_fields, axes=axes)
        saved[0] += 1

    pattern = args.save or ""
    if args.save is not None:
        if Path(pattern).suffix.lower() not in (".pcd", ".ply"):
            print("edge replay: --save needs a .pcd or .ply file name", file=sys.stderr)
            return EXIT_CONFIG
        if "{" not in pattern:
            p = Path(pattern)
            pattern = str(p.with_name(p.stem + "_{n:05d}" + p.suffix))
    with tempfile.TemporaryDirectory(prefix="edge-replay-") as tmp:
        cfg = _replay_config(args, registry, files, Path(tmp))
        if cfg is None:
            return EXIT_CONFIG
        mounts.update({name: s.mount for name, s in cfg.sensors.items()})
        source = ReplaySource(files, speed=None if args.fast else args.speed,
                              on_message=save if args.save else None, sensors=args.sensor,
                              follow_ticks=not args.replan)
        log = _ReportLog(args.targets)
        try:
            code = _daemon_main(Daemon(cfg, registry, replay=source, on_report=log))
        finally:
            log.close()
    c = source.counters
    print(f"replayed {c['packets']} packets from {c['files']} file(s): {c['messages']} "
          f"messages" + (f", {saved[0]} frames saved" if args.save else "")
          + (f"; {c['truncated']} file(s) cut short, read up to the cut"
             if c["truncated"] else "")
          + (f"; followed {c['planned_ticks']} recorded ticks" if c["planned_ticks"] else ""))
    unmapped = {k[len("unmapped_port_"):]: v for k, v in c.items()
                if k.startswith("unmapped_port_")}
    if unmapped:
        print("datagrams to ports no sensor listens on (set the sensors' listen ports with "
              "-c): " + ", ".join(f"{port} ({n})" for port, n in sorted(unmapped.items())))
    return code


def _plugins(args: argparse.Namespace, registry: Registry) -> int:
    for title, catalog in (("drivers", registry.drivers), ("strategies", registry.strategies),
                           ("sinks", registry.sinks), ("detectors", registry.detectors),
                           ("simulators", registry.simulators),
                           ("commands", registry.commands)):
        print(f"{title}:")
        for entry in catalog:
            print(f"  {entry.name:<16} {entry.summary}  [{entry.plugin}]")
    return 0


def build_parser(registry: Registry) -> tuple[argparse.ArgumentParser, dict[str, Handler]]:
    parser = argparse.ArgumentParser(
        prog="edge", description="Perception appliance for surface vessels.")
    parser.add_argument("--log-level", default="INFO",
                        choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = parser.add_subparsers(dest="command", required=True)
    handlers: dict[str, Handler] = {}

    p = sub.add_parser("run", help="run the daemon with a configuration file")
    p.add_argument("-c", "--config", required=True, help="YAML configuration file")
    handlers["run"] = lambda a: _run(a, registry)

    p = sub.add_parser("record", help="run the daemon and record every sensor's raw packets")
    p.add_argument("-c", "--config", required=True, help="YAML configuration file")
    p.add_argument("-o", "--output", required=True, help="directory for the MCAP files")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    p.add_argument("--targets", default=None, help="also write every TargetReport as JSONL")
    handlers["record"] = lambda a: _record(a, registry)

    p = sub.add_parser("replay", help="replay a recording or a pcap through the pipeline")
    p.add_argument("files", nargs="+", help="MCAP files, a directory of them, or pcap/pcapng")
    p.add_argument("-c", "--config", default=None,
                   help="configuration (default: the one stored in the recording)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="playback rate (1 = recorded)")
    pace.add_argument("--fast", action="store_true",
                      help="as fast as possible, no frame lost to the replay's own load")
    p.add_argument("--save", default=None, metavar="PATTERN",
                   help="write each decoded frame, e.g. out/frame_{n:05d}.pcd (or .ply); "
                        "fields {n} {sensor} {frame_id} {stamp_ns}")
    p.add_argument("--extra-fields", action="store_true",
                   help="--save also writes t (ns after the frame stamp) and channel")
    p.add_argument("--frame", choices=("sensor", "body", "frd"), default="sensor",
                   help="--save coordinates: sensor (default) or body (the vessel frame, the "
                        "sensor's mount applied), both z-up as viewers expect (ROS REP 103: "
                        "x forward, y left, z up); frd: the sensor frame as decoded "
                        "(x forward, y right, z down)")
    p.add_argument("--sensor", action="append", default=None,
                   help="replay only this sensor (repeatable)")
    p.add_argument("--driver", default=None,
                   help="for a pcap without -c: the driver to use (default: guessed from the "
                        "metadata beside the capture, its packet sizes and ports)")
    p.add_argument("--metadata", default=None,
                   help="the sensor's metadata / calibration file (Ouster JSON, Hesai CSV)")
    p.add_argument("--targets", default=None, help="write every TargetReport as JSONL")
    p.add_argument("--no-outputs", action="store_true", help="run without the configured sinks")
    p.add_argument("--replan", action="store_true",
                   help="decide each tick afresh (every frame, the budget's own quality) "
                        "instead of doing what the recording says the live daemon did: "
                        "the frames it ticked, at its quality, with its sensors missing")
    handlers["replay"] = lambda a: _replay(a, registry)

    p = sub.add_parser("check-config", help="validate a configuration file (exit 2 if invalid)")
    p.add_argument("file")
    handlers["check-config"] = lambda a: _check_config(a, registry)

    sub.add_parser("plugins", help="list the registered drivers, strategies, sinks, simulators")
    handlers["plugins"] = lambda a: _plugins(a, registry)

    for entry in registry.commands:
        handlers[entry.name] = entry.factory(sub)
    return parser, handlers


def main(argv: Sequence[str] | None = None) -> int:
    try:
        registry = build_registry()
    except PluginError as err:
        print(f"edge: plugin error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    parser, handlers = build_parser(registry)
    args: Any = parser.parse_args(argv)
    args.registry = registry  # commands from plugins use it rather than building their own
    logging.basicConfig(level=args.log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return handlers[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
