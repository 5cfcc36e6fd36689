"""The ``edge`` command line: run, check-config, plugins, and the commands plugins add."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any

from edge.config import Config, load_config
from edge.errors import ConfigError, PluginError
from edge.plugins import Registry, build_registry

EXIT_CONFIG = 2

Handler = Callable[[argparse.Namespace], int]


def _load(path: str, registry: Registry) -> Config | None:
    """The validated configuration, or None after printing every problem."""
    try:
        return load_config(path, registry)
    except ConfigError as err:
        print(err, file=sys.stderr)
        return None


def _check_config(args: argparse.Namespace, registry: Registry) -> int:
    cfg = _load(args.file, registry)
    if cfg is None:
        return EXIT_CONFIG
    sensors = ", ".join(f"{n} ({s.driver})" for n, s in cfg.sensors.items())
    sinks = ", ".join(o.sink for o in cfg.outputs) or "none"
    print(f"{args.file}: OK; sensors: {sensors}; master: {cfg.master}; "
          f"strategy: {cfg.strategy.name}; outputs: {sinks}")
    return 0


def _run(args: argparse.Namespace, registry: Registry) -> int:
    from edge.daemon import run_daemon

    cfg = _load(args.config, registry)
    return EXIT_CONFIG if cfg is None else run_daemon(cfg, registry)


def _plugins(args: argparse.Namespace, registry: Registry) -> int:
    for title, catalog in (("drivers", registry.drivers), ("strategies", registry.strategies),
                           ("sinks", registry.sinks), ("simulators", registry.simulators),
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
