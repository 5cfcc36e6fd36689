"""Rules across the blocks of a configuration: what each block alone cannot say is wrong.

A file whose every block is valid can still never produce a target: a disabled or non-LiDAR
``fusion.master`` (nothing drives the ticks), or sinks that need positions without any position
source (the pipeline places detections in WGS84, so without a fix a report has no targets).
Those are errors. Port clashes are warnings: every receiver binds with SO_REUSEADDR, so two
sockets on one port both bind, but the kernel hands each unicast datagram to only one of them
(the last bound, or the one bound to the more specific address), and a sink's datagrams sent
to a local port a sensor listens on reach that sensor.

Roles and needs come from the plugins' options models, never from driver names:

- ``ROLE: ClassVar[str]`` on a driver's options: ``"lidar"`` makes point clouds (a master),
  ``"gnss"`` gives position fixes (a position source); ``"camera"`` and others neither.
- ``NEEDS_POSITIONS: ClassVar[bool]`` on a sink's options (see :mod:`edge.sink`).
- UDP endpoints by field name: a driver's ``listen`` or ``*_listen`` field is a local
  ``host:port`` it binds, a sink's ``target`` or ``*_target`` field a ``host:port`` it sends to.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from pydantic import BaseModel

from edge.errors import ConfigProblem
from edge.udp import parse_hostport

LIDAR = "lidar"  # ROLE of drivers whose point clouds can drive the ticks
GNSS = "gnss"  # ROLE of drivers that give position fixes


def role_of(options: type[BaseModel] | BaseModel) -> str | None:
    """The ``ROLE`` a driver's options model declares (None: it declares none)."""
    role = getattr(options, "ROLE", None)
    return role if isinstance(role, str) else None


def needs_positions(options: type[BaseModel] | BaseModel) -> bool:
    """Whether a sink's options model declares ``NEEDS_POSITIONS = True``."""
    return getattr(options, "NEEDS_POSITIONS", False) is True


@dataclass(frozen=True)
class SensorFacts:
    """What the rules need of one sensor block whose ``driver`` is registered."""

    driver: str
    enabled: bool
    role: str | None


@dataclass
class Findings:
    errors: list[ConfigProblem] = field(default_factory=list)
    warnings: list[ConfigProblem] = field(default_factory=list)


def _role_words(role: str | None) -> str:
    return f"role {role!r}" if role is not None else "no declared ROLE"


def check_master(master: str | None, names: Sequence[str], sensors: Mapping[str, SensorFacts],
                 has_outputs: bool, found: Findings) -> None:
    """``fusion.master`` names an enabled LiDAR; unset, some enabled sensor is one.

    ``names`` lists every key under ``sensors``; ``sensors`` only the blocks that parsed and
    whose driver is registered (the others are reported elsewhere).
    """
    lidars = [n for n, s in sensors.items() if s.enabled and s.role == LIDAR]
    choices = f"enabled LiDARs: {', '.join(lidars) or 'none'}"
    if master is not None:
        facts = sensors.get(master)
        if master not in names:
            found.errors.append(ConfigProblem("fusion.master", master,
                                              f"one of the configured sensors: "
                                              f"{', '.join(names)}"))
        elif facts is None:
            return
        elif not facts.enabled:
            found.errors.append(ConfigProblem(
                "fusion.master", master, f"an enabled sensor (sensors.{master}.enabled is "
                f"false, so nothing would drive the ticks); {choices}"))
        elif facts.role is None:
            found.warnings.append(ConfigProblem(
                "fusion.master", master, f"a LiDAR: driver {facts.driver} declares no ROLE; "
                "unless it publishes point clouds nothing drives the ticks"))
        elif facts.role != LIDAR:
            found.errors.append(ConfigProblem(
                "fusion.master", master, f"a LiDAR (a driver with ROLE {LIDAR!r}): driver "
                f"{facts.driver} has {_role_words(facts.role)} and makes no point clouds to "
                f"drive the ticks; {choices}"))
        return
    if lidars:
        return
    enabled = [s for s in sensors.values() if s.enabled]
    why = (f"no enabled sensor is a LiDAR (a driver with ROLE {LIDAR!r}), so nothing drives "
           "the ticks and no target report is made")
    if has_outputs and all(s.role is not None for s in enabled):
        found.errors.append(ConfigProblem("fusion.master", None,
                                          f"a LiDAR to feed the outputs: {why}"))
    else:
        found.warnings.append(ConfigProblem("fusion.master", None,
                                            f"a LiDAR (fine for recording only): {why}"))


def check_positions(sensors: Mapping[str, SensorFacts], needing: Sequence[tuple[int, str]],
                    found: Findings) -> None:
    """Sinks that need positions have a position source (an enabled ``gnss`` sensor).

    ``needing`` holds (index, sink name) of the enabled outputs that declare the need.
    """
    if any(s.enabled and s.role == GNSS for s in sensors.values()):
        return
    off = [n for n, s in sensors.items() if not s.enabled and s.role == GNSS]
    why = ("no enabled sensor gives positions (a driver with ROLE "
           f"{GNSS!r}{'; disabled: ' + ', '.join(off) if off else ''})")
    for i, sink in needing:
        found.errors.append(ConfigProblem(
            f"outputs.{i}.sink", sink, f"a position source: {sink} sends what needs own-ship "
            f"positions (targets in WGS84, relayed fixes) and {why}"))
    if not needing:
        found.warnings.append(ConfigProblem(
            "sensors", None, f"a position source: {why}, so detections cannot be placed in "
            "WGS84 and the reports carry no targets"))


@dataclass(frozen=True)
class Endpoint:
    """A UDP address of the configuration: ``path`` is its key (``sensors.a.listen``)."""

    path: str
    text: str
    host: str
    port: int

    @property
    def v6(self) -> bool:
        return ":" in self.host

    @property
    def wildcard(self) -> bool:
        return self.host in ("0.0.0.0", "::")


def _endpoints(prefix: str, options: BaseModel, suffix: str) -> list[Endpoint]:
    """The ``host:port`` values of the fields called ``suffix`` or ending in ``_suffix``."""
    out = []
    for key in type(options).model_fields:
        value = getattr(options, key, None)
        if (key == suffix or key.endswith(f"_{suffix}")) and isinstance(value, str):
            try:
                host, port = parse_hostport(value)
            except ValueError:  # no port given (a driver default) or not an address
                continue
            host = "127.0.0.1" if host == "localhost" else host
            out.append(Endpoint(f"{prefix}.{key}", value, host, port))
    return out


def _reaches(dest: Endpoint, bound: Endpoint) -> bool:
    """Whether datagrams sent from this host to ``dest`` arrive at a socket bound to ``bound``."""
    if dest.port != bound.port or dest.v6 != bound.v6:
        return False
    if dest.host == bound.host:
        return True
    if not bound.wildcard:
        return False
    try:
        addr = ipaddress.ip_address(dest.host)
    except ValueError:
        return False  # a host name: not resolved here
    broadcast = addr.version == 4 and addr.packed[-1] == 255
    return addr.is_loopback or addr.is_unspecified or broadcast


def check_ports(sensors: Mapping[str, BaseModel], sinks: Sequence[tuple[int, BaseModel]],
                found: Findings) -> None:
    """Warn about receivers sharing a port and sinks sending to a port a sensor binds."""
    bound: list[Endpoint] = []
    for name, options in sensors.items():
        for ep in _endpoints(f"sensors.{name}", options, "listen"):
            for other in bound:
                if other.port != ep.port or other.v6 != ep.v6:
                    continue
                if other.host == ep.host:
                    found.warnings.append(ConfigProblem(ep.path, ep.text, (
                        f"a port not bound already: {other.path} binds {other.text} too, "
                        "and the kernel hands each unicast datagram to only one of the two "
                        "sockets (the last bound)")))
                elif other.wildcard or ep.wildcard:
                    specific = ep.host if other.wildcard else other.host
                    found.warnings.append(ConfigProblem(ep.path, ep.text, (
                        f"a port not bound already: {other.path} binds {other.text}, the "
                        f"same port; datagrams to {specific} reach only the socket bound "
                        "to that address")))
            bound.append(ep)
    for i, options in sinks:
        for dest in _endpoints(f"outputs.{i}", options, "target"):
            for ep in bound:
                if _reaches(dest, ep):
                    found.warnings.append(ConfigProblem(dest.path, dest.text, (
                        f"a port no sensor listens on: {ep.path} binds {ep.text}, so "
                        "what this output sends reaches that sensor's socket")))
