"""The systemd notification protocol (sd_notify), written against the man page, no library.

One AF_UNIX datagram per notification to ``$NOTIFY_SOCKET``: a path starting with ``/``, or
``@name`` for the Linux abstract namespace. The payload is newline-separated ``KEY=VALUE``
lines. Without ``NOTIFY_SOCKET`` every call is a no-op. Send failures are swallowed (logged
at debug), as the man page recommends: a notification is advice to the service manager, and
the daemon must never stall or die because of it. The socket is non-blocking, so a service
manager that is slow to read costs a lost notification, not a stalled event loop.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

_LOG = logging.getLogger(__name__)


def _address(value: str | None) -> str | None:
    """The socket address for ``value``, or None when there is none we can use."""
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    _LOG.debug("NOTIFY_SOCKET %r is not a unix socket address; notifications off", value)
    return None  # vsock:CID:PORT (VMs) is not supported


def watchdog_interval_s(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """The watchdog timeout systemd set for this process, in seconds; None when off.

    ``WATCHDOG_USEC`` holds the timeout; ``WATCHDOG_PID``, when set, names the process it
    applies to (a child that inherited the variables must not ping for its parent).
    """
    env = os.environ if env is None else env
    usec, wpid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
    try:
        if not usec or int(usec) <= 0:
            return None
        if wpid and int(wpid) != (os.getpid() if pid is None else pid):
            return None
        return int(usec) / 1e6
    except ValueError:
        _LOG.debug("unparseable WATCHDOG_USEC=%r WATCHDOG_PID=%r", usec, wpid)
        return None


class Notifier:
    """Sends READY/STATUS/WATCHDOG/STOPPING to the service manager (or nothing, if none)."""

    def __init__(self, address: str | None = None, env: Mapping[str, str] | None = None) -> None:
        self._env = os.environ if env is None else env
        raw = address if address is not None else self._env.get("NOTIFY_SOCKET")
        self.address = _address(raw)
        self.sent = 0
        self.failed = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, *fields: str) -> bool:
        """Send one datagram of ``KEY=VALUE`` lines; True when the kernel took it."""
        if self.address is None or not fields:
            return False
        payload = "\n".join(fields).encode("utf-8")
        try:
            with socket.socket(socket.AF_UNIX,
                               socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK) as s:
                s.sendto(payload, self.address)
        except OSError as err:
            self.failed += 1
            _LOG.debug("sd_notify %r failed: %s", fields, err)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """Start-up is finished (``READY=1``), optionally with a first status line."""
        fields = ["READY=1"]
        if status is not None:
            fields.append(_status_field(status))
        return self.send(*fields)

    def status(self, text: str) -> bool:
        """A one-line status that ``systemctl status`` shows."""
        return self.send(_status_field(text))

    def watchdog(self) -> bool:
        """The keep-alive ping; send it only while real work is progressing."""
        return self.send("WATCHDOG=1")

    def stopping(self) -> bool:
        """Shutdown has begun."""
        return self.send("STOPPING=1")

    def watchdog_interval_s(self) -> float | None:
        return watchdog_interval_s(self._env)


def _status_field(text: str) -> str:
    # A newline would start a new KEY=VALUE line: keep STATUS to one line.
    return "STATUS=" + " ".join(text.splitlines())
