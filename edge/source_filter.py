"""A driver takes only its sensor's packets: which UDP source is the sensor.

Anything on the LAN (or a process on the same host) can send to a LiDAR's port. The
:class:`SourceFilter` admits datagrams from one source only: the configured host (and port,
when given), or, when the port or both are unset, the first source that *proves* to be a
sensor stream: ``learn_after`` packets in a row whose stream key (the sensor's own time stamp,
given by the driver's ``key`` function; None for a packet that does not even parse) moves
forward by at most ``max_step_ns`` each time. Random bytes do not parse, and copies of one
packet do not move forward, so neither can be learned. Until a source is learned nothing is
admitted; the learned source's packets that proved it are then handed over (``backlog``), so
the sensor loses nothing. Another source is counted
(``foreign_source``) and dropped; when the learned source has been silent for
``relearn_after_s`` (the sensor rebooted onto another port, a replay from another host), the
next stream is learned again (``source_relearns``). The source is reported in ``notes``.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections import Counter
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, Field, field_validator

from edge.decode_guard import DEFAULT_MAX_CONSECUTIVE
from edge.errors import DriverError
from edge.udp import Source, parse_hostport

_LOG = logging.getLogger(__name__)
Key = Callable[[bytes], "int | None"]

MAX_TRACKED = 64  # candidate sources remembered while learning (a flood of spoofed ports)


class PacketSourceOptions(BaseModel):
    """The options every UDP LiDAR driver shares: whose packets it takes, when it gives up."""

    sensor_address: str | None = Field(
        None, description="host or host:port the sensor sends from; datagrams from anywhere "
                          "else are dropped. Unset: the sensor's configured host (ptc_host, "
                          "sensor_host), the port learned; else learned from the stream "
                          "(reported in the status)")
    max_decode_exceptions: int = Field(
        DEFAULT_MAX_CONSECUTIVE, ge=1, description="decoder exceptions in a row that fail "
                                                   "the driver (the supervisor restarts it)")

    @field_validator("sensor_address")
    @classmethod
    def _sensor_address(cls, value: str | None) -> str | None:
        if value is not None:
            parse_hostport(value, 0)
        return value


class SourceFilter:
    """Admits the sensor's datagrams; counts and drops everyone else's."""

    def __init__(self, sensor: str, key: Key, counters: Counter[str], notes: dict[str, Any],
                 *, host: str | None = None, port: int | None = None, learn_after: int = 20,
                 max_step_ns: int = 100_000_000, relearn_after_s: float = 2.0) -> None:
        self.sensor = sensor
        self.key = key
        self.counters = counters
        self.notes = notes
        self.host = host
        self.port = port
        self.learn_after = learn_after
        self.max_step_ns = max_step_ns
        self.relearn_after_ns = int(relearn_after_s * 1e9)
        self.source: Source | None = (host, port) if host is not None and port is not None \
            else None
        self._last_rx = 0
        # source -> (last key, its run of forward steps, the run's (payload, rx_ns))
        self._candidates: dict[Source, tuple[int, int, list[tuple[bytes, int]]]] = {}
        self.backlog: list[tuple[bytes, int]] = []  # for the driver: decode these first
        self._note("configured" if self.source is not None else "learning")

    def _note(self, mode: str) -> None:
        where = (f"{self.source[0]}:{self.source[1]}" if self.source is not None else
                 self.host if self.host is not None else None)
        self.notes["source"] = {"address": where, "mode": mode}

    def admit(self, payload: bytes, source: Source, rx_ns: int) -> bool:
        """Whether this datagram is the sensor's (call before decoding it)."""
        if source == self.source:
            self._last_rx = rx_ns
            return True
        if self.host is not None and source[0] != self.host:
            self.counters["foreign_source"] += 1
            return False
        if self.source is not None:
            if self.port is not None or rx_ns - self._last_rx <= self.relearn_after_ns:
                self.counters["foreign_source"] += 1
                return False
            # learned, but silent for long: learn again
            self.counters["source_relearns"] += 1
            _LOG.warning("%s: %s:%d silent for %.1f s; learning the sensor's address again",
                         self.sensor, *self.source, (rx_ns - self._last_rx) / 1e9)
            self.source = None
            self._note("learning")
        return self._learn(payload, source, rx_ns)

    def take_backlog(self) -> list[tuple[bytes, int]]:
        """The packets that proved the source just learned (oldest first), once."""
        out, self.backlog = self.backlog, []
        return out

    def same_host(self, source: Source) -> bool:
        """For the sensor's auxiliary streams (GPS, IMU): from the sensor's host, once known."""
        host = self.source[0] if self.source is not None else self.host
        if host is None or source[0] == host:
            return True
        self.counters["foreign_source"] += 1
        return False

    def _learn(self, payload: bytes, source: Source, rx_ns: int) -> bool:
        self.counters["source_learning"] += 1
        key = self.key(payload)
        if key is None:
            self._candidates.pop(source, None)
            return False
        seen = self._candidates.get(source)
        if seen is None and len(self._candidates) >= MAX_TRACKED:
            self._candidates.clear()
        if seen is None or not 0 < key - seen[0] <= self.max_step_ns:
            self._candidates[source] = (key, 1, [(payload, rx_ns)])
            return False
        run, packets = seen[1] + 1, seen[2]
        if run < self.learn_after:
            packets.append((payload, rx_ns))
            self._candidates[source] = (key, run, packets)
            return False
        self.source, self._last_rx = source, rx_ns
        self.backlog = packets
        self._candidates.clear()
        self._note("learned")
        _LOG.info("%s: sensor stream from %s:%d (learned)", self.sensor, *source)
        return True


async def resolve_source(text: str) -> tuple[str, int | None]:
    """``"host"`` or ``"host:port"`` of a sensor as (IP address, port or None); a name is
    looked up without blocking the loop. Raises DriverError when it cannot be resolved."""
    host, port = parse_hostport(text, 0)
    loop = asyncio.get_running_loop()
    try:
        infos = await loop.getaddrinfo(host, None, type=socket.SOCK_DGRAM)
    except OSError as err:
        raise DriverError(f"cannot resolve the sensor address {text!r}: {err}") from err
    return str(infos[0][4][0]), port or None
