"""Camera work off the tick's critical path: each camera frame's job (the 2D detector, a stereo
pair's crop depths) runs on a worker thread as soon as a tick's bundle holds the frame, and a
tick fuses its LiDAR frame with the freshest *finished* result.

One slot per stream, one daemon thread per stream (:class:`edge.scheduler.WorkerThread`:
onnxruntime and OpenCV's SGBM release the GIL, so the job runs on the other core while the
tick does its LiDAR stage). Modes (``CameraMode``):

- ``threaded``: a tick never waits. It starts the job of its frame when the stream's slot is
  free (a frame that comes while the previous one's job runs is skipped, latest wins, as the
  scheduler drops frames), and uses the newest result already finished.
- ``previous``: deterministic, for the harness and the tests: a tick uses the result of the
  newest frame an *earlier* tick started, waiting for it (it had a whole tick), then starts
  its own frame's job. No frame is skipped.

Either way a result whose image is older than ``max_age_frames`` camera frame intervals
(measured from the stream's frames, as the ticks see them) is not used; a fresh one may serve
several ticks (a camera slower than the LiDAR). ``counters`` say what happened:
``camera_results_used``, ``camera_results_too_old``, ``camera_results_pending`` (no result
yet), ``camera_frames_skipped_busy``, ``camera_worker_errors``.

:meth:`CameraWorker.load` is each stream's background load: a finished job's wall time over
the stream's frame interval, the median of its last few jobs (a first inference that warms
the detector up, a pause of the machine, is one job, not the load). Over 1 the worker cannot keep up with its camera (in
``threaded`` mode it skips frames and its results go stale; in ``previous`` mode the ticks
wait for it); the strategy hands it to the frame budget (``StageClock.background``).
"""

from __future__ import annotations

import logging
import statistics
from collections import Counter, deque
from collections.abc import Callable, Hashable, Iterable
from concurrent.futures import Future
from dataclasses import dataclass, field
from time import perf_counter, thread_time
from typing import Any, Generic, Literal, TypeVar

from edge.scheduler import WorkerThread
from edge.strategy import StageClock

_LOG = logging.getLogger(__name__)

CameraMode = Literal["inline", "previous", "threaded"]
T = TypeVar("T")
INTERVALS_KEPT = 9  # frame times kept per stream to measure its interval (median of 8)
LOAD_JOBS = 5  # a stream's load: the median of its last jobs' loads ...
LOAD_MIN_JOBS = 3  # ... once this many have one (none yet: no load)
# a result this many frame intervals after the stream's previous one restarts its load: the
# stream was not used meanwhile (a cheaper level ran), its old load says nothing of now
LOAD_RESTART_FRAMES = 4.0


@dataclass(frozen=True)
class CameraResult(Generic[T]):
    """One frame's finished job: ``key`` names the frame, ``t_ns`` is the image's own time
    (project the LiDAR into the image at this time), ``stages`` the job's own stage costs
    (seconds), ``cost_s`` its wall time on the worker and ``cpu_s`` the worker thread's CPU
    time for it (what it costs a free core, whatever else loads the machine)."""

    key: Hashable
    t_ns: int
    value: T
    cost_s: float
    stages: dict[str, float] = field(default_factory=dict)
    cpu_s: float = 0.0


@dataclass
class _Job(Generic[T]):
    key: Hashable
    t_ns: int
    future: Future[CameraResult[T]]


@dataclass
class _Slot(Generic[T]):
    worker: WorkerThread
    running: _Job[T] | None = None
    done: CameraResult[T] | None = None
    times: deque[int] = field(default_factory=lambda: deque(maxlen=INTERVALS_KEPT))
    loads: deque[float] = field(default_factory=lambda: deque(maxlen=LOAD_JOBS))


class CameraWorker(Generic[T]):
    """Runs ``work(payload, clock)`` for camera frames off the tick (see the module doc).

    Call :meth:`take` once per tick and stream, from the tick's thread.
    """

    def __init__(self, work: Callable[[Any, StageClock], T], mode: CameraMode,
                 max_age_frames: float = 1.5, name: str = "camera",
                 timer: Callable[[], float] = perf_counter) -> None:
        if mode not in ("previous", "threaded"):
            raise ValueError(f"camera worker mode must be previous or threaded, not {mode!r}")
        if max_age_frames <= 0:
            raise ValueError("max_age_frames must be positive")
        self.work, self.mode, self.max_age_frames, self.name = work, mode, max_age_frames, name
        self._timer = timer  # a job's wall time (injectable for the tests)
        self.counters: Counter[str] = Counter()
        self.costs_s: deque[float] = deque(maxlen=1000)  # worker wall time per finished job
        self.cpu_s: deque[float] = deque(maxlen=1000)  # and its thread's CPU time
        self._slots: dict[str, _Slot[T]] = {}

    def take(self, stream: str, key: Hashable, t_ns: int, payload: Any, now_ns: int
             ) -> CameraResult[T] | None:
        """The result this tick (of time ``now_ns``) fuses for ``stream``, or None; starts the
        job of the tick's frame (``key``, image time ``t_ns``) when it is new."""
        slot = self._slots.get(stream)
        if slot is None:
            slot = self._slots[stream] = _Slot(WorkerThread(f"{self.name}-{stream}"))
        if self.mode == "previous" and slot.running is not None:
            self._finish(slot, wait=True)
        elif slot.running is not None and slot.running.future.done():
            self._finish(slot, wait=False)
        seen = {j.key for j in (slot.running, slot.done) if j is not None}
        if key not in seen:
            if not slot.times or t_ns > slot.times[-1]:
                slot.times.append(t_ns)
            if slot.running is None:
                fut = slot.worker.submit(self._run, payload, key, t_ns)
                slot.running = _Job(key, t_ns, fut)
            else:
                self.counters["camera_frames_skipped_busy"] += 1
        res = slot.done
        if res is None:
            self.counters["camera_results_pending"] += 1
            return None
        if not self._fresh(slot, res, key, now_ns):
            self.counters["camera_results_too_old"] += 1
            return None
        self.counters["camera_results_used"] += 1
        return res

    def interval_ns(self, stream: str) -> int | None:
        """The stream's frame interval as the ticks see it (median of the last gaps)."""
        slot = self._slots.get(stream)
        return _interval(slot.times) if slot is not None else None

    def load(self, streams: Iterable[str]) -> float | None:
        """The highest load of ``streams`` (job wall time over the frame interval, the
        median of the last ``LOAD_JOBS`` jobs), None while none has ``LOAD_MIN_JOBS``."""
        loads = [statistics.median(s.loads) for n in streams
                 if (s := self._slots.get(n)) is not None and len(s.loads) >= LOAD_MIN_JOBS]
        return max(loads) if loads else None

    def wait_idle(self, timeout_s: float | None = None) -> None:
        """Wait for every running job (the bench and the tests; a tick never calls it)."""
        for slot in list(self._slots.values()):
            if slot.running is not None:
                slot.running.future.exception(timeout_s)

    def close(self) -> None:
        """Stop the worker threads (a running job finishes; its result is dropped)."""
        for slot in self._slots.values():
            slot.worker.shutdown(wait=False, cancel_futures=True)
        self._slots.clear()

    def _run(self, payload: Any, key: Hashable, t_ns: int) -> CameraResult[T]:
        clock = StageClock()
        t0, c0 = self._timer(), thread_time()
        value = self.work(payload, clock)
        return CameraResult(key, t_ns, value, self._timer() - t0, dict(clock.costs),
                            thread_time() - c0)

    def _finish(self, slot: _Slot[T], wait: bool) -> None:
        job, slot.running = slot.running, None
        assert job is not None
        try:
            res = job.future.result() if wait else job.future.result(0)
        except Exception as exc:  # noqa: BLE001 - a failed frame must not stop the ticks
            n = self.counters["camera_worker_errors"] = self.counters["camera_worker_errors"] + 1
            if n == 1 or n % 1000 == 0:
                _LOG.error("%s worker: a frame's job failed (%d so far): %s: %s",
                           self.name, n, type(exc).__name__, exc)
            return
        self.costs_s.append(res.cost_s)
        self.cpu_s.append(res.cpu_s)
        interval = _interval(slot.times)
        if interval:
            last = slot.done
            if last is None or res.t_ns - last.t_ns > LOAD_RESTART_FRAMES * interval:
                slot.loads.clear()
            slot.loads.append(res.cost_s * 1e9 / interval)
        slot.done = res

    def _fresh(self, slot: _Slot[T], res: CameraResult[T], key: Hashable, now_ns: int) -> bool:
        """Within ``max_age_frames`` frame intervals of the tick; with no interval known yet
        (one frame seen) only the tick's own frame's result."""
        if res.key == key:
            return True
        interval = _interval(slot.times)
        return interval is not None and abs(now_ns - res.t_ns) <= self.max_age_frames * interval


def _interval(times: deque[int]) -> int | None:
    if len(times) < 2:
        return None
    t = list(times)
    return int(statistics.median(b - a for a, b in zip(t, t[1:], strict=False)))
