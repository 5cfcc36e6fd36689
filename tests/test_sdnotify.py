"""sd_notify against real bound datagram sockets standing in for systemd's NOTIFY_SOCKET."""

from __future__ import annotations

import os
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from edge.sdnotify import Notifier, watchdog_interval_s


def _recv_all(sock: socket.socket) -> list[str]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


@pytest.fixture
def abstract_socket() -> Iterator[tuple[str, socket.socket]]:
    name = f"edge-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.setblocking(False)
    yield "@" + name, sock
    sock.close()


def test_abstract_socket_receives_one_datagram_per_notification(abstract_socket):
    address, sock = abstract_socket
    n = Notifier(env={"NOTIFY_SOCKET": address})
    assert n.enabled
    assert n.ready("drivers up: 2/2")
    assert n.status("ticks 5, targets 1")
    assert n.watchdog()
    assert n.stopping()
    assert _recv_all(sock) == ["READY=1\nSTATUS=drivers up: 2/2", "STATUS=ticks 5, targets 1",
                               "WATCHDOG=1", "STOPPING=1"]
    assert n.sent == 4
    assert n.failed == 0


def test_path_socket(tmp_path: Path):
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.setblocking(False)
    try:
        n = Notifier(env={"NOTIFY_SOCKET": str(path)})
        n.ready()
        assert _recv_all(sock) == ["READY=1"]
    finally:
        sock.close()


def test_status_is_kept_to_one_line(abstract_socket):
    address, sock = abstract_socket
    Notifier(address).status("line one\nREADY=1")
    assert _recv_all(sock) == ["STATUS=line one READY=1"]


def test_unset_socket_is_a_noop():
    n = Notifier(env={})
    assert not n.enabled
    assert n.ready("x") is False
    assert n.watchdog() is False
    assert n.sent == 0
    assert n.failed == 0


def test_errors_are_swallowed_and_counted(tmp_path: Path):
    n = Notifier(env={"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert n.enabled
    assert n.watchdog() is False  # ENOENT, not an exception
    assert n.failed == 1


def test_unsupported_address_disables():
    assert not Notifier(env={"NOTIFY_SOCKET": "vsock:2:1234"}).enabled


def test_environment_is_read_by_default(abstract_socket, monkeypatch):
    address, sock = abstract_socket
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    Notifier().stopping()
    assert _recv_all(sock) == ["STOPPING=1"]


def test_socket_is_close_on_exec_and_nonblocking(abstract_socket, monkeypatch):
    # Python sockets are non-inheritable anyway (PEP 446); the flags make it explicit and
    # keep a slow reader from blocking the event loop.
    types: list[int] = []
    real = socket.socket

    def spy(family: int = -1, type: int = -1, *args: object, **kwargs: object) -> socket.socket:
        types.append(type)
        return real(family, type, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(socket, "socket", spy)
    address, sock = abstract_socket
    assert Notifier(address).watchdog()
    assert len(types) == 1
    assert types[0] & socket.SOCK_CLOEXEC
    assert types[0] & socket.SOCK_NONBLOCK
    assert types[0] & 0xF == socket.SOCK_DGRAM
    assert _recv_all(sock) == ["WATCHDOG=1"]


@pytest.mark.parametrize(("env", "expected"), [
    ({"WATCHDOG_USEC": "10000000"}, 10.0),
    ({"WATCHDOG_USEC": "2500000", "WATCHDOG_PID": str(os.getpid())}, 2.5),
    ({"WATCHDOG_USEC": "2500000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
    ({"WATCHDOG_USEC": "0"}, None),
    ({"WATCHDOG_USEC": "soon"}, None),
    ({}, None),
])
def test_watchdog_interval(env, expected):
    assert watchdog_interval_s(env) == expected
    assert Notifier(env=env).watchdog_interval_s() == expected
