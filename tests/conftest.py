"""Shared test fixtures."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

# The real sensor recordings (Hesai, Ouster, gpsd's NMEA corpus) with their licence notes;
# they live in the repository so a clone alone runs every test.
RECORDINGS = Path(__file__).resolve().parent / "data"


@pytest.fixture(scope="session")
def recordings() -> Path:
    return RECORDINGS


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    """A TCP port nothing listens on or connects from now (a simulator's HTTP server): the
    UDP space says nothing of the TCP one, where clients' ephemeral ports live."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def udp_port() -> int:
    return free_udp_port()


def drain_into(rx: socket.socket, got: list[bytes]):
    """A loop reader callback that moves every waiting datagram of ``rx`` into ``got``."""

    def drain() -> None:
        while True:
            try:
                got.append(rx.recv(65535))
            except BlockingIOError:
                return

    return drain
