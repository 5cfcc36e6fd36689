"""The plugin manager: built-ins plus entry points, factories looked up by name."""

from __future__ import annotations

import importlib
import logging
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import pluggy
from pydantic import BaseModel, ConfigDict

from edge.errors import DuplicateNameError, UnknownNameError
from edge.hookspecs import PROJECT, EdgeSpecs

_LOG = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "edge.plugins"
# Built-in plugin modules, registered by name (like pytest's default_plugins).
BUILTIN_PLUGINS: tuple[str, ...] = (
    "drivers.hesai_xt32",
    "drivers.camera",
    "drivers.nmea_gnss",
    "drivers.ouster",
    "drivers.sbg",
    "drivers.mavlink",
    "drivers.pps",
    "drivers.gpsd",
    "drivers.ais",
    "plugins.strategies.lidar",
    "plugins.strategies.late",
    "plugins.strategies.mid",
    "plugins.strategies.early",
    "plugins.tools.bench_command",
    "plugins.sinks.nmea_udp",
    "plugins.sinks.mavlink",
    "plugins.tools.feed_score",
    "plugins.detectors.onnx_detector",
    "plugins.detectors.thermal_hotspot",
    "plugins.tools.train_classifier",
    "plugins.tools.train_detector",
    "simulators.plugin",
    "simulators.demo",
    "simulators.sbg_ellipse",
    "simulators.mavlink_autopilot",
    "simulators.pps",
    "simulators.gpsd",
    "simulators.nmea_heading",
    "simulators.ais_transponder",
)
# Comma-separated entry-point names to skip, like TOX_DISABLED_EXTERNAL_PLUGINS.
DISABLE_ENV = "EDGE_DISABLED_PLUGINS"

F = TypeVar("F", bound=Callable[..., Any])


class NoOptions(BaseModel):
    """Options model for a factory that takes none."""

    model_config = ConfigDict(extra="forbid")


@dataclass(frozen=True)
class Entry(Generic[F]):
    """A named factory and the pydantic model of its options."""

    name: str
    factory: F
    options: type[BaseModel]
    plugin: str
    summary: str


class Catalog(Generic[F]):
    """Named factories of one kind (drivers, strategies, sinks, simulators, commands)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, Entry[F]] = {}
        self._current_plugin = "?"

    def add(
        self,
        name: str,
        factory: F,
        options: type[BaseModel] = NoOptions,
        summary: str = "",
    ) -> None:
        """Register ``factory`` under ``name``; a name already taken is an error."""
        if name in self._entries:
            other = self._entries[name].plugin
            raise DuplicateNameError(
                f"{self.kind} {name!r} registered twice: by {other} and by {self._current_plugin}"
            )
        self._entries[name] = Entry(name, factory, options, self._current_plugin, summary)

    def get(self, name: str) -> Entry[F]:
        """The entry called ``name``; an unknown name lists the known ones."""
        try:
            return self._entries[name]
        except KeyError:
            raise UnknownNameError(self.kind, name, self.names()) from None

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[Entry[F]]:
        return iter([self._entries[n] for n in self.names()])


@dataclass
class Registry:
    """Every factory contributed by every plugin, built once at start-up."""

    drivers: Catalog[Any]
    strategies: Catalog[Any]
    sinks: Catalog[Any]
    detectors: Catalog[Any]
    simulators: Catalog[Any]
    commands: Catalog[Any]
    plugin_names: list[str]


def _plugin_name(pm: pluggy.PluginManager, plugin: object) -> str:
    return str(pm.get_name(plugin) or getattr(plugin, "__name__", repr(plugin)))


def build_registry(
    extra_plugins: Iterable[object] = (),
    load_entry_points: bool = True,
    builtins: Iterable[str] = BUILTIN_PLUGINS,
) -> Registry:
    """Register built-ins, entry-point plugins and ``extra_plugins``; collect their factories.

    ``extra_plugins`` are modules or objects with hookimpls, or dotted module names.
    """
    pm = pluggy.PluginManager(PROJECT)
    pm.add_hookspecs(EdgeSpecs)
    for modname in builtins:
        pm.register(importlib.import_module(modname), name=modname)
    if load_entry_points:
        for blocked in filter(None, os.environ.get(DISABLE_ENV, "").split(",")):
            pm.set_blocked(blocked.strip())
        pm.load_setuptools_entrypoints(ENTRY_POINT_GROUP)
    for plugin in extra_plugins:
        obj = importlib.import_module(plugin) if isinstance(plugin, str) else plugin
        pm.register(obj, name=plugin if isinstance(plugin, str) else None)
    pm.check_pending()

    kinds = {"drivers": "driver", "strategies": "strategy", "sinks": "sink",
             "detectors": "detector", "simulators": "simulator", "commands": "command"}
    catalogs = {key: Catalog[Any](kind) for key, kind in kinds.items()}
    hooks = {
        "drivers": pm.hook.edge_register_drivers,
        "strategies": pm.hook.edge_register_strategies,
        "sinks": pm.hook.edge_register_sinks,
        "detectors": pm.hook.edge_register_detectors,
        "simulators": pm.hook.edge_register_simulators,
        "commands": pm.hook.edge_register_commands,
    }
    # Call each plugin's hookimpl on its own so duplicates name the plugin that collided.
    for key, hook in hooks.items():
        catalog = catalogs[key]
        for impl in reversed(hook.get_hookimpls()):
            catalog._current_plugin = _plugin_name(pm, impl.plugin)
            impl.function(catalog=catalog)
    names = [_plugin_name(pm, p) for p in pm.get_plugins()]
    _LOG.debug("plugins: %s", names)
    return Registry(plugin_names=sorted(names), **catalogs)
