"""The camera worker: a tick never waits in ``threaded`` mode (a frame that comes while the
worker is busy is skipped and counted), ``previous`` mode is deterministic (the result of the
frame an earlier tick started), a result older than the bound is not used, a result may serve
several ticks of a slower camera, and a failing job loses its frame, not the ticks."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import pytest

from edge.camera_worker import CameraWorker
from edge.strategy import StageClock

MS = 1_000_000
T0 = 1_750_000_000_000_000_000


class Gate:
    """A job that doubles its payload once the test lets it through (an Event per frame), so
    the test, not the machine's load, decides when the worker finishes."""

    def __init__(self) -> None:
        self.open: dict[int, threading.Event] = {}
        self.ran: list[int] = []

    def release(self, payload: int) -> None:
        self.open.setdefault(payload, threading.Event()).set()

    def __call__(self, payload: int, clock: StageClock) -> int:
        with clock.stage("work"):
            assert self.open.setdefault(payload, threading.Event()).wait(30.0)
            if payload < 0:
                raise RuntimeError(f"frame {payload} cannot be read")
            self.ran.append(payload)
            return 2 * payload


def frame(k: int, period_ms: int = 100) -> tuple[int, int]:
    """Frame k's (key, image time)."""
    return k, T0 + k * period_ms * MS


def test_threaded_never_waits_and_skips_frames_while_busy() -> None:
    gate = Gate()
    w = CameraWorker(gate, "threaded")
    try:
        key, t = frame(0)
        assert w.take("cam", key, t, 0, t) is None  # started, not finished: no wait
        key, t = frame(1)
        assert w.take("cam", key, t, 1, t) is None  # frame 0 still running: 1 is skipped
        assert w.counters["camera_frames_skipped_busy"] == 1
        gate.release(0)
        w.wait_idle(30.0)
        key, t = frame(2)
        res = w.take("cam", key, t, 2, t)  # frame 0's result, 200 ms old: too old
        assert res is None
        assert w.counters["camera_results_too_old"] == 1
        gate.release(2)
        w.wait_idle(30.0)
        key, t = frame(3)
        res = w.take("cam", key, t, 3, t)
        assert res is not None
        assert (res.key, res.t_ns, res.value) == (2, frame(2)[1], 4)
        assert "work" in res.stages
        assert gate.ran == [0, 2]  # frame 1 never ran
        assert w.counters["camera_results_used"] == 1
        assert w.counters["camera_results_pending"] == 2
        assert len(w.costs_s) == 2
    finally:
        for k in range(5):
            gate.release(k)
        w.close()


def test_previous_uses_the_frame_an_earlier_tick_started_and_serves_a_slow_camera() -> None:
    gate = Gate()
    for k in range(6):
        gate.release(k)
    w = CameraWorker(gate, "previous")
    try:
        # a 5 Hz camera read by 10 Hz ticks: frames 0 0 1 1 2 2 (200 ms apart)
        got = []
        for tick in range(6):
            key, t = frame(tick // 2, period_ms=200)
            res = w.take("cam", key, t, tick // 2, T0 + tick * 100 * MS)
            got.append(None if res is None else res.value)
        # tick 1 takes frame 0 (started at tick 0); frame 1 at tick 2 still serves from
        # frame 0 (100 ms old at tick 2, 200 ms at tick 3: within 1.5 frame intervals)
        assert got == [None, 0, 0, 2, 2, 4]
        assert w.counters["camera_frames_skipped_busy"] == 0
        assert w.counters["camera_results_used"] == 5
        assert w.interval_ns("cam") == 200 * MS
    finally:
        w.close()


def test_a_result_older_than_the_bound_is_not_used() -> None:
    gate = Gate()
    for k in range(20):
        gate.release(k)
    w = CameraWorker(gate, "previous", max_age_frames=1.5)
    try:
        for k in range(3):
            key, t = frame(k)
            w.take("cam", key, t, k, t)
        # the camera stalls: frame 9 comes 700 ms after frame 2, whose result it would use
        key, t = frame(9)
        assert w.take("cam", key, t, 9, t) is None
        assert w.counters["camera_results_too_old"] == 1
        # the next frame uses frame 9's result (100 ms: the median interval is still 100 ms)
        key, t = frame(10)
        res = w.take("cam", key, t, 10, t)
        assert res is not None
        assert res.value == 18
    finally:
        w.close()


def test_a_failing_job_loses_its_frame_not_the_ticks(caplog: pytest.LogCaptureFixture) -> None:
    gate = Gate()
    for k in (-1, -2, -3, 4, 5):
        gate.release(k)
    w = CameraWorker(gate, "previous", name="eo")
    try:
        with caplog.at_level(logging.ERROR, logger="edge.camera_worker"):
            for i, payload in enumerate((-1, -2, -3, 4, 5)):
                key, t = frame(i)
                res = w.take("cam", key, t, payload, t)
                assert (res is None) == (i < 4)
        assert res is not None
        assert res.value == 8
        assert w.counters["camera_worker_errors"] == 3
        errors = [r for r in caplog.records if "failed" in r.getMessage()]
        assert len(errors) == 1  # logged once, counted always
        assert "eo worker" in errors[0].getMessage()
        assert "cannot be read" in errors[0].getMessage()
    finally:
        w.close()


def test_streams_have_their_own_slots() -> None:
    gate = Gate()
    w = CameraWorker(gate, "threaded")
    try:
        w.take("a", *frame(0), 0, frame(0)[1])
        w.take("b", *frame(0), 1, frame(0)[1])  # a's job is running: b starts its own
        assert w.counters["camera_frames_skipped_busy"] == 0
        gate.release(0)
        gate.release(1)
        w.wait_idle(30.0)
        assert sorted(gate.ran) == [0, 1]
    finally:
        w.close()


def test_inline_is_not_a_worker_mode() -> None:
    with pytest.raises(ValueError, match="previous or threaded"):
        CameraWorker(Gate(), "inline")


class Costly:
    """A job whose frame ``k`` costs ``cost(k)`` seconds on a fake clock (the worker's timer):
    the test, not the machine, decides what each frame costs."""

    def __init__(self, cost: Callable[[int], float]) -> None:
        self.now = 0.0
        self.cost = cost

    def timer(self) -> float:
        return self.now

    def __call__(self, payload: int, clock: StageClock) -> int:
        self.now += self.cost(payload)
        return payload


def test_load_is_the_jobs_time_over_the_frame_interval_robustly_per_stream() -> None:
    # 150 ms a frame of a 10 Hz camera (it cannot keep up) but for frame 1's 2 s (the first
    # inference warming the detector up), 50 ms from frame 6, after a pause 120 ms; the 5 Hz
    # "slow" stream's frames (100 + k) 120 ms
    job = Costly(lambda k: 2.0 if k == 1 else 0.12 if k >= 20 else 0.05 if k >= 6 else 0.15)
    w = CameraWorker(job, "previous", timer=job.timer)
    try:
        loads = []
        for k in range(6):
            key, t = frame(k)
            w.take("cam", key, t, k, t)
            loads.append(w.load(["cam"]))
        # none until three jobs had an interval to measure; one slow job is not the load
        assert loads[:4] == [None] * 4
        assert loads[4:] == [pytest.approx(1.5)] * 2
        for k in range(6, 12):  # the load goes
            key, t = frame(k)
            w.take("cam", key, t, k, t)
        assert w.load(["cam"]) == pytest.approx(0.5)
        # the stream unused for a while (a cheaper level ran): its old load is forgotten
        for k in (20, 21):
            key, t = frame(k)
            w.take("cam", key, t, k, t)
        assert w.load(["cam"]) is None
        for k in (22, 23):
            key, t = frame(k)
            w.take("cam", key, t, k, t)
        assert w.load(["cam"]) == pytest.approx(1.2)
        # each stream its own; the load asked for is the worst of the streams named
        for k in range(5):
            key, t = frame(k, period_ms=200)
            w.take("slow", 100 + k, t, 100 + k, t)
        assert w.load(["slow"]) == pytest.approx(0.6)
        assert w.load(["slow", "cam"]) == pytest.approx(1.2)
        assert w.load(["nothing"]) is None
    finally:
        w.close()
