"""The pluggy hook specifications: the only contract plugins see.

A plugin is a module (or object) with ``@edge.hookimpl`` functions named like the specs below.
Each hook receives one :class:`edge.plugins.Catalog` and calls ``catalog.add(name, factory,
options=Model)`` for every factory it contributes. Built-in plugins are registered explicitly;
third-party ones are found through the ``edge.plugins`` entry-point group.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import pluggy

if TYPE_CHECKING:
    from edge.plugins import Catalog

PROJECT = "edge"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


class EdgeSpecs:
    """Hook specifications (pluggy collects the methods below)."""

    @hookspec
    def edge_register_drivers(self, catalog: Catalog[Any]) -> None:
        """Add sensor driver factories: ``factory(spec: SensorSpec) -> Driver``.

        The options model declares what the sensor is with ``ROLE: ClassVar[str]``:
        ``"lidar"`` (point clouds; only a LiDAR can be ``fusion.master``), ``"gnss"`` (position
        fixes, which sinks with ``NEEDS_POSITIONS`` require), ``"camera"``. Its ``listen`` and
        ``*_listen`` fields, ``host:port``, are the UDP addresses it binds; validation warns
        when two sensors, or a sensor and an output, meet on one port.
        """

    @hookspec
    def edge_register_strategies(self, catalog: Catalog[Any]) -> None:
        """Add fusion strategy factories: ``factory(spec: StrategySpec) -> Strategy``."""

    @hookspec
    def edge_register_sinks(self, catalog: Catalog[Any]) -> None:
        """Add output sink factories: ``factory(spec: SinkSpec) -> Sink``."""

    @hookspec
    def edge_register_detectors(self, catalog: Catalog[Any]) -> None:
        """Add 2D image detector factories: ``factory(options) -> detector`` with
        ``detect(image) -> list[Box2D]``."""

    @hookspec
    def edge_register_simulators(self, catalog: Catalog[Any]) -> None:
        """Add simulated devices: ``factory(spec: SimDeviceSpec, world, clock) -> SimDevice``."""

    @hookspec
    def edge_register_commands(self, catalog: Catalog[Any]) -> None:
        """Add CLI sub-commands: ``factory(subparser) -> handler(args) -> int``."""
