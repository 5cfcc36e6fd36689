"""Latest-value channels: when a consumer is late, old values are dropped and counted."""

from __future__ import annotations

import asyncio
from typing import Generic, TypeVar

T = TypeVar("T")


class Latest(Generic[T]):
    """A one-slot asyncio channel. ``put`` never blocks; an unread value is overwritten."""

    def __init__(self) -> None:
        self._value: T | None = None
        self._has = False
        self._event = asyncio.Event()
        self.put_count = 0
        self.dropped = 0  # values overwritten before anyone took them

    def put(self, value: T) -> None:
        if self._has:
            self.dropped += 1
        self._value = value
        self._has = True
        self.put_count += 1
        self._event.set()

    def peek(self) -> T | None:
        """The unread value, if any, without taking it."""
        return self._value if self._has else None

    def take_nowait(self) -> T | None:
        if not self._has:
            return None
        value = self._value
        self._value, self._has = None, False
        self._event.clear()
        return value

    async def get(self) -> T:
        """Wait for a value newer than the last one taken, and take it."""
        while not self._has:
            self._event.clear()
            await self._event.wait()
        value = self._value
        self._value, self._has = None, False
        self._event.clear()
        return value  # type: ignore[return-value]
