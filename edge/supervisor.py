"""Restart supervision for the daemon's asyncio children (drivers, pipeline, sinks).

Erlang's one_for_one supervisor, in asyncio: each child is a coroutine factory. When the
child raises (anything but ``CancelledError``) it is logged and restarted after an
exponential backoff with jitter: ``min(initial * 2**attempt, max) * U(0.5, 1)``. A child
that stayed up ``stable_after_s`` before failing starts again from attempt 0. More than
``max_restarts`` restarts within ``restart_window_s`` (restart intensity) raises
:class:`edge.errors.EscalationError`: the daemon then stops everything and exits non-zero,
and systemd's ``Restart=on-failure`` takes over.

Children are *permanent* by default: a driver, the pipeline and a sink are meant to run until
cancelled, so one that returns has stopped doing its job and is restarted like a crash
(it counts towards the restart intensity too). A *transient* child (``permanent=False``) that
returns normally is done and is not restarted.

Time is injected (``monotonic`` and ``sleep``) so tests run in virtual time with
:class:`VirtualClock`, modelled on trio's ``MockClock``.
"""

from __future__ import annotations

import asyncio
import enum
import logging
import random
import time
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Any

from edge.config import SupervisorConfig
from edge.errors import EscalationError

_LOG = logging.getLogger(__name__)

Start = Callable[[], Awaitable[None]]
Sleep = Callable[[float], Awaitable[Any]]


class ChildState(str, enum.Enum):
    STARTING = "starting"
    RUNNING = "running"
    BACKING_OFF = "backing_off"
    FAILED = "failed"  # restart intensity exceeded: escalated
    STOPPED = "stopped"  # cancelled, or a transient child that finished


class ChildReturned(Exception):
    """A permanent child returned instead of running until cancelled."""


def backoff_delay(attempt: int, initial_s: float, max_s: float, u: float) -> float:
    """``min(initial * 2**attempt, max) * (0.5 + 0.5*u)`` for ``u`` in [0, 1)."""
    base = max_s if attempt >= 64 else min(initial_s * 2.0 ** attempt, max_s)
    return base * (0.5 + 0.5 * u)


class VirtualClock:
    """Virtual time for tests: ``sleep`` advances the clock at once instead of waiting.

    Like trio's autojumping ``MockClock`` for the simple case of one sleeper at a time (a
    supervisor and its child): every ``await clock.sleep(d)`` moves time forward by ``d`` and
    yields to the event loop once, so backoff schedules run instantly and deterministically.
    """

    def __init__(self, start: float = 0.0) -> None:
        self.now = start
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        return self.now

    async def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += max(0.0, seconds)
        await asyncio.sleep(0)


class Supervised:
    """One supervised child: its restart loop, counters and state for the status."""

    def __init__(
        self,
        name: str,
        start: Start,
        policy: SupervisorConfig,
        *,
        permanent: bool = True,
        monotonic: Callable[[], float] = time.monotonic,
        sleep: Sleep = asyncio.sleep,
        rng: Callable[[], float] = random.random,
    ) -> None:
        self.name = name
        self._start = start
        self.policy = policy
        self.permanent = permanent
        self._mono = monotonic
        self._sleep = sleep
        self._rng = rng
        self.state = ChildState.STARTING
        self.starts = 0
        self.restarts = 0
        self.attempt = 0  # consecutive failures since the child last ran stably
        self.last_error: str | None = None
        self.last_error_mono: float | None = None
        self.started_mono: float | None = None
        self.restart_at_mono: float | None = None  # while backing off
        self._recent: deque[float] = deque()  # restart times inside the intensity window

    def snapshot(self) -> dict[str, Any]:
        """Plain data for the status file."""
        now = self._mono()
        up = now - self.started_mono if (self.state is ChildState.RUNNING
                                         and self.started_mono is not None) else None
        wait = (max(0.0, self.restart_at_mono - now)
                if self.state is ChildState.BACKING_OFF and self.restart_at_mono else None)
        return {"state": self.state.value, "starts": self.starts, "restarts": self.restarts,
                "attempt": self.attempt, "last_error": self.last_error,
                "uptime_s": up, "restart_in_s": wait}

    async def run(self) -> None:
        """Run the child until cancelled; raise EscalationError past the restart limit."""
        try:
            while True:
                self.state = ChildState.RUNNING
                self.starts += 1
                self.started_mono = self._mono()
                try:
                    await self._start()
                except asyncio.CancelledError:
                    raise
                except Exception as exc:  # noqa: BLE001 - the whole point of a supervisor
                    failure: Exception = exc
                else:
                    if not self.permanent:
                        self.state = ChildState.STOPPED
                        return
                    failure = ChildReturned(f"{self.name} returned; it should run until cancelled")
                await self._after_failure(failure)
        except asyncio.CancelledError:
            self.state = ChildState.STOPPED
            raise

    async def _after_failure(self, exc: Exception) -> None:
        now = self._mono()
        up = now - (self.started_mono if self.started_mono is not None else now)
        if up >= self.policy.stable_after_s:
            self.attempt = 0
        self.last_error = f"{type(exc).__name__}: {exc}"
        self.last_error_mono = now
        window = self.policy.restart_window_s
        while self._recent and self._recent[0] <= now - window:
            self._recent.popleft()
        if len(self._recent) >= self.policy.max_restarts:
            self.state = ChildState.FAILED
            _LOG.error("%s failed again (%s) after %d restarts in %.0f s: escalating",
                       self.name, self.last_error, len(self._recent), window)
            raise EscalationError(
                f"{self.name}: more than {self.policy.max_restarts} restarts in {window:g} s "
                f"(last error: {self.last_error})") from exc
        delay = backoff_delay(self.attempt, self.policy.backoff_initial_s,
                              self.policy.backoff_max_s, self._rng())
        if self.attempt == 0:  # the first failure of a streak gets the traceback
            _LOG.error("%s failed after %.1f s: %s; restarting in %.2f s", self.name, up,
                       self.last_error, delay, exc_info=exc)
        else:  # a flapping child must not flood the journal
            _LOG.warning("%s failed again (%s); restart #%d in %.2f s", self.name,
                         self.last_error, self.restarts + 1, delay)
        self.attempt += 1
        self._recent.append(now)
        self.state = ChildState.BACKING_OFF
        self.restart_at_mono = now + delay
        await self._sleep(delay)
        self.restart_at_mono = None
        self.restarts += 1


async def supervise(name: str, start: Start, policy: SupervisorConfig, **kwargs: Any) -> None:
    """Run ``start()`` under supervision until cancelled (see :class:`Supervised`)."""
    await Supervised(name, start, policy, **kwargs).run()
