"""The sensor driver interface: a tiny ABC (like httpx's BaseTransport) and its helpers."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable
from typing import Any

from edge.config import SensorSpec
from edge.messages import Message

Publish = Callable[[Message], None]


class Driver(ABC):
    """Owns one device's I/O and publishes decoded messages.

    ``run`` runs until cancelled. It raises on a failure it cannot ride out (socket gone,
    serial port unplugged); the supervisor then restarts it with backoff. Malformed input
    never raises: it is counted in ``counters`` and dropped.
    """

    def __init__(self, spec: SensorSpec) -> None:
        self.spec = spec
        self.counters: Counter[str] = Counter()
        self.last_message_mono: float | None = None  # time.monotonic() of the last publish
        self.notes: dict[str, Any] = {}  # one-off facts for the status (e.g. granted rcvbuf)

    @property
    def name(self) -> str:
        return self.spec.name

    @abstractmethod
    async def run(self, publish: Publish) -> None:
        """Read the device forever, calling ``publish`` for every decoded message."""

    def mark_published(self) -> None:
        self.last_message_mono = time.monotonic()

    def status(self) -> dict[str, Any]:
        """Counters and notes, for the daemon's status."""
        return {"driver": self.spec.driver, "counters": dict(self.counters), **self.notes}
