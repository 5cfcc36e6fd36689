"""The simulation clock: every simulated device stamps and paces its output with it.

``speed`` > 0: sim time runs at ``speed`` times wall time from ``start()`` (1.0 = real
time). ``speed`` = 0: as fast as possible, as a discrete-event clock. Sim time then stands
still while any participant task is busy and jumps to the earliest wake-up once every
participant waits in :meth:`SimClock.sleep_until`, so devices stay in time order with each
other however long each one computes. A task becomes a participant on its first
``sleep_until`` (or explicitly with :meth:`join`) and leaves when it finishes. Each wake-up
yields to the event loop, so receivers on the same loop get to read their sockets.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import time

NS = 1_000_000_000


def now_utc_ns(resolution_ns: int = 1_000_000) -> int:
    """Host UTC rounded down to ``resolution_ns``: only used to pick a start time."""
    t = time.time_ns()
    return t - t % resolution_ns


class SimClock:
    def __init__(self, start_ns: int | None = None, speed: float = 1.0) -> None:
        if speed < 0 or speed != speed:
            raise ValueError(f"speed must be >= 0 (0 = as fast as possible), got {speed}")
        self.start_ns = now_utc_ns() if start_ns is None else int(start_ns)
        self.speed = float(speed)
        self._mono0: int | None = None
        self._virtual = self.start_ns
        self._waiters: list[tuple[int, int, asyncio.Future[None]]] = []
        self._seq = itertools.count()
        self._participants: set[asyncio.Task[object]] = set()
        self._halted = False

    @property
    def fast(self) -> bool:
        return self.speed == 0

    def start(self) -> None:
        """Anchor sim time to the wall clock (idempotent); sim time is ``start_ns`` until then."""
        if self._mono0 is None:
            self._mono0 = time.monotonic_ns()

    def halt(self) -> None:
        """Stop sim time where it is: later sleepers wait until they are cancelled."""
        if not self._halted:
            self._virtual = self.now_ns()
            self._halted = True

    def now_ns(self) -> int:
        if self.fast or self._halted:
            return self._virtual
        if self._mono0 is None:
            return self.start_ns
        return self.start_ns + int((time.monotonic_ns() - self._mono0) * self.speed)

    def elapsed_s(self) -> float:
        return (self.now_ns() - self.start_ns) / NS

    def join(self) -> None:
        """Make the current task a participant (fast mode waits for it before advancing)."""
        task = asyncio.current_task()
        if task is not None and task not in self._participants:
            self._participants.add(task)
            task.add_done_callback(self._left)

    def _left(self, task: asyncio.Task[object]) -> None:
        self._participants.discard(task)
        self._waiters = [w for w in self._waiters if not w[2].done()]
        heapq.heapify(self._waiters)
        self._advance()

    async def sleep_until(self, t_ns: int) -> None:
        """Wait until sim time reaches ``t_ns`` (returns at once, after a yield, if it has)."""
        self.start()
        if not self.fast:
            while True:
                if self._halted:
                    await asyncio.get_running_loop().create_future()  # until cancelled
                ahead = t_ns - self.now_ns()
                if ahead <= 0:
                    await asyncio.sleep(0)
                    return
                await asyncio.sleep(ahead / NS / self.speed)
        self.join()
        await asyncio.sleep(0)  # let tasks started alongside this one join first
        if self._halted:
            await asyncio.get_running_loop().create_future()  # until cancelled
        if t_ns <= self._virtual:
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._waiters, (int(t_ns), next(self._seq), fut))
        self._advance()
        try:
            await fut
        except asyncio.CancelledError:
            self._waiters = [w for w in self._waiters if w[2] is not fut]
            heapq.heapify(self._waiters)
            raise

    async def sleep(self, seconds: float) -> None:
        await self.sleep_until(self.now_ns() + int(seconds * NS))

    def _advance(self) -> None:
        if self._halted:
            return
        while self._waiters and self._waiters[0][2].done():
            heapq.heappop(self._waiters)
        live = sum(1 for w in self._waiters if not w[2].done())
        if not self._waiters or live < len(self._participants):
            return
        t = self._waiters[0][0]
        self._virtual = max(self._virtual, t)
        while self._waiters and self._waiters[0][0] <= self._virtual:
            _, _, fut = heapq.heappop(self._waiters)
            if not fut.done():
                fut.set_result(None)
