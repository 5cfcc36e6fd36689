"""One error tree for the appliance.

    EdgeError
    ├── ConfigError            the configuration file is invalid (carries every problem found)
    ├── PluginError
    │   ├── DuplicateNameError two plugins registered the same factory name
    │   └── UnknownNameError   a config names a factory nobody registered
    ├── DriverError            a sensor driver cannot run (the supervisor restarts it)
    │   ├── DeviceOpenError    the socket, serial port or file cannot be opened
    │   └── DecodeError        bytes from a device do not form a valid message
    └── EscalationError        a supervised task restarted too often; the daemon exits
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


class EdgeError(Exception):
    """Base of every error the appliance raises on purpose."""


@dataclass(frozen=True)
class ConfigProblem:
    """One thing wrong in a configuration file."""

    path: str  # dotted key path, e.g. "sensors.lidar_bow.listen"
    value: Any  # the offending value (or None when a key is missing)
    expected: str  # what was expected, in words

    def __str__(self) -> str:
        return f"{self.path}: got {self.value!r}; expected {self.expected}"


class ConfigError(EdgeError):
    """The configuration is invalid; ``problems`` lists every error found."""

    def __init__(self, problems: list[ConfigProblem], source: str = "config") -> None:
        self.problems = problems
        self.source = source
        lines = [f"{source}: {len(problems)} error(s)"] + [f"  {p}" for p in problems]
        super().__init__("\n".join(lines))


class PluginError(EdgeError):
    """A plugin registration or lookup failed."""


class DuplicateNameError(PluginError):
    """Two plugins registered a factory under the same name."""


class UnknownNameError(PluginError):
    """A configuration asked for a factory that no plugin registered."""

    def __init__(self, kind: str, name: str, known: list[str]) -> None:
        self.kind = kind
        self.name = name
        self.known = known
        listing = ", ".join(known) if known else "none"
        super().__init__(f"unknown {kind} {name!r} (known: {listing}; plugin not installed?)")


class DriverError(EdgeError):
    """A sensor driver failed; the supervisor restarts it with backoff."""


class DeviceOpenError(DriverError):
    """The device (socket, serial port, file) could not be opened."""


class DecodeError(DriverError):
    """Bytes from a device do not form a valid message. Drivers count and drop these."""


class EscalationError(EdgeError):
    """A supervised task restarted more often than its limit allows."""
