"""What every simulated device shares: its spec, counters, and a UDP sender.

A simulator factory has the signature ``factory(spec: SimDeviceSpec, world: World,
clock: SimClock) -> SimDevice``; it is registered with ``catalog.add(name, factory,
options=OptionsModel)`` in an ``edge_register_simulators`` hookimpl.
"""

from __future__ import annotations

import asyncio
import socket
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel

from edge.config import Mount
from edge.udp import parse_hostport
from simulators.clock import SimClock
from simulators.world import World


@dataclass(frozen=True)
class SimDeviceSpec:
    """A validated scenario device block: what a simulator factory receives."""

    name: str
    sim: str
    mount: Mount
    target: str | None  # "host:port"; None = the device's default
    options: BaseModel


class SimDevice(ABC):
    """Renders the world at its own rate and sends it the way the real device does.

    ``run`` runs until cancelled; all time stamps come from ``clock``.
    """

    default_target = "127.0.0.1:0"

    def __init__(self, spec: SimDeviceSpec, world: World, clock: SimClock) -> None:
        self.spec = spec
        self.world = world
        self.clock = clock
        self.counters: Counter[str] = Counter()
        self.address = parse_hostport(spec.target or self.default_target)

    @property
    def name(self) -> str:
        return self.spec.name

    @abstractmethod
    async def run(self) -> None:
        """Send until cancelled."""

    def status(self) -> dict[str, Any]:
        return {"sim": self.spec.sim, "target": f"{self.address[0]}:{self.address[1]}", **self.counters}


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, counters: Counter[str]) -> None:
        self.counters = counters

    def error_received(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable on loopback when nobody listens yet: not our problem
        self.counters["send_errors"] += 1


class UdpSender:
    """An unconnected, broadcast-capable UDP socket on the event loop."""

    def __init__(self, address: tuple[str, int], counters: Counter[str],
                 source_port: int = 0) -> None:
        self.address = address
        self.counters = counters
        self.source_port = source_port
        self._transport: asyncio.DatagramTransport | None = None

    async def open(self) -> None:
        family = socket.AF_INET6 if ":" in self.address[0] else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
        sock.bind(("::" if family == socket.AF_INET6 else "0.0.0.0", self.source_port))
        sock.setblocking(False)
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(self.counters), sock=sock)

    def send(self, datagrams: Iterable[bytes]) -> None:
        assert self._transport is not None, "open() first"
        n = nbytes = 0
        for data in datagrams:
            self._transport.sendto(data, self.address)
            n += 1
            nbytes += len(data)
        self.counters["datagrams"] += n
        self.counters["bytes"] += nbytes

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
