"""UDP plumbing shared by every network driver and sink: addresses, receive buffers, drops."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import sys
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from pydantic import BaseModel, field_validator, model_validator

from edge.errors import DeviceOpenError

_LOG = logging.getLogger(__name__)

DEFAULT_RCVBUF = 8 * 1024 * 1024


def one_source(listen: str | None, port: str | None) -> None:
    """The rule of every driver that reads either a UDP port (``listen``, host:port) or a
    serial device (``port``): exactly one of them; ValueError naming both otherwise."""
    if (listen is None) == (port is None):
        got = "both" if listen is not None else "neither"
        raise ValueError("set exactly one of 'listen' (UDP host:port) or 'port' "
                         f"(serial device); got {got}")


class ListenOrPort(BaseModel):
    """Options of a driver that reads either UDP or a serial device: the subclass declares
    ``listen`` (host:port, checked, ``UDP_PORT`` the port when only a host is given) and
    ``port``; exactly one of them must be set (:func:`one_source`)."""

    UDP_PORT: ClassVar[int | None] = None

    @field_validator("listen", check_fields=False)
    @classmethod
    def _hostport(cls, v: str | None) -> str | None:
        if v is not None:
            parse_hostport(v, cls.UDP_PORT)
        return v

    @model_validator(mode="after")
    def _one_source(self) -> ListenOrPort:
        one_source(getattr(self, "listen", None), getattr(self, "port", None))
        return self


def parse_hostport(text: str, default_port: int | None = None) -> tuple[str, int]:
    """``"host:port"`` (or ``"host"`` with a default port, or ``"[v6]:port"``) as a tuple."""
    text = text.strip()
    host, sep, port = text.rpartition(":")
    if text.startswith("[") and "]" in text:
        close = text.index("]")
        host, rest = text[1:close], text[close + 1:]
        sep, port = (":", rest[1:]) if rest.startswith(":") else ("", "")
    elif not sep:
        host, port = text, ""
    if not port:
        if default_port is None:
            raise ValueError(f"{text!r} has no port; expected host:port")
        return host or "0.0.0.0", default_port
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{text!r}: port must be 1..65535")
    return host or "0.0.0.0", int(port)


def validate_hostport(text: str) -> str:
    """Pydantic-friendly check; returns the text unchanged when it parses."""
    parse_hostport(text)
    return text


@dataclass
class BufferReport:
    requested: int
    granted: int  # what the kernel reports (Linux doubles the request for bookkeeping)
    clamped: bool


def _rmem_max() -> str:
    try:
        return Path("/proc/sys/net/core/rmem_max").read_text().strip()
    except OSError:
        return "unknown"


def set_rcvbuf(sock: socket.socket, size: int) -> BufferReport:
    """Ask for a receive buffer, read back what was granted, warn when rmem_max clamped it."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    # Linux doubles the request for its bookkeeping and reports the doubled value, so a
    # request it honoured reads back as 2 * size; anything less was clamped by rmem_max.
    clamped = granted < (2 * size if sys.platform.startswith("linux") else size)
    if clamped:
        _LOG.warning("UDP receive buffer: asked for %d bytes, the kernel granted %d usable "
                     "(net.core.rmem_max = %s); raise net.core.rmem_max", size,
                     granted // 2 if sys.platform.startswith("linux") else granted, _rmem_max())
    return BufferReport(size, granted, clamped)


def kernel_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped on this socket (the drops column of /proc/net/udp)."""
    try:
        inode = str(Path(f"/proc/self/fd/{sock.fileno()}").readlink()).strip("socket:[]")
    except OSError:
        return None
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) >= 13 and cols[9] == inode:
                return int(cols[12])
    return None


Source = tuple[str, int]  # (host, port) a datagram came from
OnDatagram = Callable[[bytes, int], None]  # (payload, host receive time ns)
OnSourcedDatagram = Callable[[bytes, int, Source], None]  # ... and where it came from


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: OnSourcedDatagram,
                 on_error: Callable[[Exception], None]) -> None:
        self._on_datagram = on_datagram
        self._on_error = on_error

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._on_datagram(data, time.time_ns(), (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:
        self._on_error(exc)


def open_socket(host: str, port: int, rcvbuf: int = DEFAULT_RCVBUF,
                broadcast: bool = True) -> tuple[socket.socket, BufferReport]:
    """A bound, non-blocking UDP socket with SO_REUSEADDR and a large receive buffer."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if broadcast:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        report = set_rcvbuf(sock, rcvbuf)
        sock.bind((host, port))
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock, report


async def open_receiver(
    host: str, port: int, on_datagram: OnDatagram,
    on_error: Callable[[Exception], None] = lambda exc: None,
    rcvbuf: int = DEFAULT_RCVBUF,
) -> tuple[asyncio.DatagramTransport, socket.socket, BufferReport]:
    """Bind a UDP receiver; ``on_datagram(payload, host_rx_ns)`` runs on the event loop."""
    return await open_sourced_receiver(host, port, lambda data, rx_ns, _src: on_datagram(
        data, rx_ns), on_error, rcvbuf)


async def open_sourced_receiver(
    host: str, port: int, on_datagram: OnSourcedDatagram,
    on_error: Callable[[Exception], None] = lambda exc: None,
    rcvbuf: int = DEFAULT_RCVBUF,
) -> tuple[asyncio.DatagramTransport, socket.socket, BufferReport]:
    """:func:`open_receiver` for drivers that judge senders: ``on_datagram(payload,
    host_rx_ns, (source_host, source_port))``."""
    sock, report = open_socket(host, port, rcvbuf)
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(
        lambda: _Protocol(on_datagram, on_error), sock=sock)
    return transport, sock, report


@contextlib.asynccontextmanager
async def udp_listener(name: str, listen: str, default_port: int, on_datagram: OnDatagram,
                       counters: Counter[str], notes: dict[str, Any], rcvbuf: int
                       ) -> AsyncIterator[asyncio.DatagramTransport]:
    """A driver's UDP receiver on ``listen`` (``host:port``) for the block's life: socket
    errors counted (``socket_errors``), the bound address and the granted buffer in ``notes``;
    DeviceOpenError when it cannot bind (the supervisor retries with backoff)."""
    host, port = parse_hostport(listen, default_port)

    def on_error(exc: Exception) -> None:
        counters["socket_errors"] += 1

    try:
        transport, _sock, report = await open_receiver(host, port, on_datagram, on_error,
                                                       rcvbuf=rcvbuf)
    except OSError as err:
        raise DeviceOpenError(f"{name}: cannot listen on {listen}: {err}") from err
    notes["listen"] = f"{host}:{port}"
    notes["rcvbuf_granted"] = report.granted
    try:
        yield transport
    finally:
        transport.close()

