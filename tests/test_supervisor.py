"""Supervision in virtual time: backoff, jitter, stable reset, restart intensity, cancellation."""

from __future__ import annotations

import asyncio
import logging
import random

import pytest

from edge.config import SupervisorConfig
from edge.errors import DriverError, EscalationError
from edge.supervisor import ChildState, Supervised, VirtualClock, backoff_delay, supervise


def policy(**kw: float) -> SupervisorConfig:
    base = {"backoff_initial_s": 0.5, "backoff_max_s": 4.0, "stable_after_s": 30.0,
            "max_restarts": 100, "restart_window_s": 60.0}
    return SupervisorConfig(**{**base, **kw})


class Child:
    """A child that runs ``up_s`` of virtual time, then fails (``fail`` times, then blocks)."""

    def __init__(self, clock: VirtualClock, up_s: float = 0.0, fail: int = 10**9,
                 returns: bool = False) -> None:
        self.clock, self.up_s, self.fail, self.returns = clock, up_s, fail, returns
        self.starts = 0
        self.start_times: list[float] = []

    async def __call__(self) -> None:
        self.starts += 1
        self.start_times.append(self.clock.now)
        if self.starts > self.fail:
            await asyncio.Event().wait()  # healthy from now on
        if self.up_s:
            await self.clock.sleep(self.up_s)
        if self.returns:
            return
        raise DriverError(f"socket gone (start {self.starts})")


async def _until(pred, limit: int = 100_000) -> None:
    for _ in range(limit):
        if pred():
            return
        await asyncio.sleep(0)
    raise AssertionError("condition never became true")


def test_backoff_delay_formula():
    assert backoff_delay(0, 0.5, 30, 0.0) == 0.25
    assert backoff_delay(0, 0.5, 30, 1.0) == 0.5
    assert backoff_delay(3, 0.5, 30, 1.0) == 4.0
    assert backoff_delay(10, 0.5, 30, 1.0) == 30.0  # capped
    assert backoff_delay(10_000, 0.5, 30, 0.5) == 22.5  # no overflow


def test_exponential_backoff_schedule_then_escalation():
    clock = VirtualClock()
    child = Child(clock)
    sup = Supervised("lidar", child, policy(max_restarts=6, restart_window_s=1e6),
                     monotonic=clock.monotonic, sleep=clock.sleep, rng=lambda: 1.0)
    with pytest.raises(EscalationError, match="lidar: more than 6 restarts") as info:
        asyncio.run(sup.run())
    assert clock.sleeps == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    assert child.starts == 7
    assert sup.starts == 7
    assert sup.restarts == 6
    assert sup.state is ChildState.FAILED
    assert isinstance(info.value.__cause__, DriverError)
    assert "socket gone (start 7)" in (sup.last_error or "")


def test_jitter_stays_within_half_to_full_delay():
    clock = VirtualClock()
    sup = Supervised("gnss", Child(clock), policy(max_restarts=8, restart_window_s=1e6),
                     monotonic=clock.monotonic, sleep=clock.sleep,
                     rng=random.Random(7).random)
    with pytest.raises(EscalationError):
        asyncio.run(sup.run())
    bases = [0.5, 1.0, 2.0, 4.0, 4.0, 4.0, 4.0, 4.0]
    assert len(clock.sleeps) == len(bases)
    for got, base in zip(clock.sleeps, bases, strict=True):
        assert base * 0.5 <= got <= base
    assert len(set(clock.sleeps[3:])) > 1  # jittered, not a fixed schedule


def test_attempt_resets_after_a_stable_run():
    clock = VirtualClock()
    child = Child(clock, up_s=40.0, fail=10)  # up longer than stable_after_s each time
    sup = Supervised("lidar", child, policy(max_restarts=2), monotonic=clock.monotonic,
                     sleep=clock.sleep, rng=lambda: 1.0)

    async def main() -> None:
        task = asyncio.create_task(sup.run())
        await _until(lambda: child.starts == 11)
        assert sup.state is ChildState.RUNNING
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(main())
    assert sup.restarts == 10
    assert [s for s in clock.sleeps if s != 40.0] == [0.5] * 10  # always attempt 0
    assert sup.state is ChildState.STOPPED


@pytest.mark.parametrize(("up_s", "escalates"), [(35.0, False), (20.0, True)])
def test_restart_window_slides(up_s: float, escalates: bool):
    # Never stable (stable_after 100 s), so the backoff keeps growing; whether the limit of
    # 2 restarts per 60 s is hit depends only on how far apart the failures are.
    clock = VirtualClock()
    child = Child(clock, up_s=up_s, fail=6)
    sup = Supervised("imu", child, policy(max_restarts=2, stable_after_s=100.0),
                     monotonic=clock.monotonic, sleep=clock.sleep, rng=lambda: 1.0)

    async def main() -> None:
        task = asyncio.create_task(sup.run())
        await _until(lambda: task.done() or child.starts == 7)
        if escalates:
            with pytest.raises(EscalationError):
                await task
        else:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

    asyncio.run(main())
    if escalates:  # failures at ~20, ~40.5, ~61.5: the third has two restarts in its window
        assert child.starts == 3
        assert sup.state is ChildState.FAILED
    else:
        assert child.starts == 7
        assert sup.restarts == 6
        assert [s for s in clock.sleeps if s != up_s] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]


def test_permanent_child_that_returns_is_restarted():
    clock = VirtualClock()
    child = Child(clock, returns=True, fail=2)

    async def main() -> Supervised:
        sup = Supervised("sink", child, policy(), monotonic=clock.monotonic, sleep=clock.sleep)
        task = asyncio.create_task(sup.run())
        await _until(lambda: child.starts == 3)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return sup

    sup = asyncio.run(main())
    assert sup.restarts == 2
    assert "returned" in (sup.last_error or "")


def test_transient_child_that_returns_is_done():
    clock = VirtualClock()
    child = Child(clock, returns=True)
    sup = Supervised("once", child, policy(), permanent=False, monotonic=clock.monotonic,
                     sleep=clock.sleep)
    asyncio.run(sup.run())
    assert child.starts == 1
    assert sup.state is ChildState.STOPPED
    assert clock.sleeps == []


def test_cancel_while_backing_off_stops_without_restart():
    clock = VirtualClock()
    child = Child(clock)

    async def forever(_: float) -> None:
        await asyncio.Event().wait()

    async def main() -> Supervised:
        sup = Supervised("cam", child, policy(), monotonic=clock.monotonic, sleep=forever,
                         rng=lambda: 0.0)
        task = asyncio.create_task(sup.run())
        await _until(lambda: sup.state is ChildState.BACKING_OFF)
        snap = sup.snapshot()
        assert snap["state"] == "backing_off"
        assert snap["restart_in_s"] == 0.25
        assert snap["last_error"] == "DriverError: socket gone (start 1)"
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return sup

    sup = asyncio.run(main())
    assert child.starts == 1
    assert sup.restarts == 0
    assert sup.state is ChildState.STOPPED


def test_cancelled_error_from_child_is_not_a_crash():
    async def child() -> None:
        raise asyncio.CancelledError

    sup = Supervised("x", child, policy())
    with pytest.raises(asyncio.CancelledError):
        asyncio.run(sup.run())
    assert sup.restarts == 0
    assert sup.state is ChildState.STOPPED


def test_first_failure_logs_traceback_then_quieter(caplog):
    clock = VirtualClock()
    caplog.set_level(logging.WARNING, logger="edge.supervisor")
    with pytest.raises(EscalationError):
        asyncio.run(supervise("gnss", Child(clock), policy(max_restarts=3),
                              monotonic=clock.monotonic, sleep=clock.sleep))
    levels = [(r.levelno, r.exc_info is not None) for r in caplog.records]
    assert levels[0] == (logging.ERROR, True)
    assert levels[1:3] == [(logging.WARNING, False)] * 2
    assert levels[-1][0] == logging.ERROR
    assert "escalating" in caplog.records[-1].getMessage()
