"""The fixed-budget frame scheduler: one tick per master frame, latest wins, quality levels.

Each master-sensor frame starts a tick. The numeric work (the pipeline's ``run_tick``) runs
on one worker thread, so the event loop keeps serving sockets. A tick cannot be cancelled
once it runs (GPU and numpy calls in a thread cannot be interrupted), so the budget is held
by dropping frames, not by cancelling work: while a tick runs, only the newest frame that
arrives is kept pending and every older one is counted as dropped. Nothing is ever queued.

Every tick records its plan (the quality level), its measured cost per stage and in total,
and whether it missed the deadline (cost above the budget). An EWMA of the cost drives the
quality level through :func:`choose_quality`, with the load of the work a strategy runs off
the tick for it (``StageClock.background``: a camera worker that cannot keep up with its
camera turns a fusing level into LiDAR-only ticks while the tick itself stays cheap).
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from typing import Any, Protocol

from edge.channel import Latest
from edge.messages import Bundle, ImageFrame, NavState, PointCloud, PoseFn, TargetReport
from edge.strategy import StageClock
from edge.tick_plan import PlannedTick, TickPlan

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class Profile:
    """A target board: the frame budget the pipeline gets and why."""

    name: str
    budget_ms: float
    notes: str


# Budgets are for a 10 Hz master LiDAR (a 100 ms frame period). The rest of the period is
# left to the event loop, which decodes packets in Python on the same CPU; the weaker the
# CPU, the more of the period that takes. Starting points to be measured on each board.
PROFILES: dict[str, Profile] = {p.name: p for p in (
    Profile("generic_x86", 90.0, "desktop/server x86-64, optional discrete GPU; "
            "90 of 100 ms, packet decoding costs little here"),
    Profile("agx_orin", 85.0, "Jetson AGX Orin: 12 Cortex-A78AE cores, 2048-core Ampere "
            "GPU, 2 DLA; 85 of 100 ms"),
    Profile("orin_nx_16gb", 80.0, "Jetson Orin NX 16 GB: 8 Cortex-A78AE cores, 1024-core "
            "Ampere GPU, 2 DLA; 80 of 100 ms"),
    Profile("orin_nano_8gb", 70.0, "Jetson Orin Nano 8 GB: 6 Cortex-A78AE cores, 1024-core "
            "Ampere GPU, no DLA, shared 8 GB; 70 of 100 ms, expect the lower quality levels"),
)}


IMAGES_KEPT = 4  # per camera stream: 133 ms of a 30 Hz camera


class TickPipeline(Protocol):
    quality_levels: tuple[str, ...]

    def run_tick(self, bundle: Bundle, quality: int, clock: StageClock) -> TargetReport: ...


@dataclass(frozen=True)
class _Trigger:
    """What starts a tick: a master LiDAR frame, or (while the master is silent) a camera
    image of one of the strategy's ``tick_streams`` (``cloud`` None)."""

    cloud: PointCloud | None
    t_ns: int
    arrived: float


QualityPolicy = Callable[[Mapping[str, float], float, Sequence[str], int], int]


def choose_quality(ewma_costs: Mapping[str, float], budget_s: float, levels: Sequence[str],
                   current: int, headroom: float = 0.6, background_limit: float = 1.0) -> int:
    """The quality level (index into ``levels``, 0 best) for the next ticks.

    First version: ``ewma_costs["total"]`` is the smoothed cost measured at ``current``. Over
    the budget: one level down (cheaper). Under ``headroom`` of the budget: one level back
    up, unless ``ewma_costs["above"]`` (what the better level would cost now: its cost when
    it last ran, scaled by how much this level's cost changed since) is over the budget. In
    between: stay. Together
    with the scheduler's dwell (several ticks at a level before it is judged again) the gap
    between ``headroom`` and 1 is the hysteresis.

    The work a level runs off the tick counts too: ``ewma_costs["background"]`` (a ratio,
    not seconds: the strategy's background load at ``current``, its worker's seconds per
    camera frame over the frame interval) over ``background_limit`` is a level down, as a
    cost over the budget is; ``ewma_costs["background_above"]`` (the better level's load
    when it last ran, scaled as ``above`` is) over the limit keeps it from going back up.
    """
    total = ewma_costs.get("total")
    if total is None or not levels:
        return current
    background = ewma_costs.get("background")
    over = total > budget_s or (background is not None and background > background_limit)
    if over:
        return min(current + 1, len(levels) - 1)
    # the better level's cost as the scheduler expects it now (see Scheduler._adapt): no use
    # going back up to a level that would be over the budget again (it would flap)
    above = ewma_costs.get("above")
    above_bg = ewma_costs.get("background_above")
    if total < headroom * budget_s and current > 0 and (above is None or above <= budget_s) \
            and (above_bg is None or above_bg <= background_limit):
        return current - 1
    return current


class WorkerThread(Executor):
    """One daemon thread that runs the numeric work in order.

    Unlike ThreadPoolExecutor, a call that hangs (a wedged GPU driver) cannot keep the
    process from exiting after SIGTERM: the thread is a daemon thread, never joined.
    """

    def __init__(self, name: str = "edge-pipeline") -> None:
        self._name = name
        self._jobs: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._lock = threading.Lock()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        fut: Future[Any] = Future()
        with self._lock:
            if self._closed:
                raise RuntimeError("worker thread is shut down")
            if self._thread is None:
                self._thread = threading.Thread(target=self._work, name=self._name, daemon=True)
                self._thread.start()
            self._jobs.put((fut, fn, args, kwargs))
        return fut

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fut, fn, args, kwargs = job
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(*args, **kwargs))
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting side
                fut.set_exception(exc)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._lock:
            self._closed = True
            thread = self._thread
        if cancel_futures:
            while True:
                try:
                    job = self._jobs.get_nowait()
                except queue.Empty:
                    break
                if job is not None:
                    job[0].cancel()
        self._jobs.put(None)
        if wait and thread is not None:
            thread.join()


@dataclass(frozen=True)
class TickRecord:
    """What one tick planned, cost and achieved."""

    seq: int
    t_ns: int
    quality: int
    level: str
    cost_s: float
    stages: dict[str, float] = field(default_factory=dict)
    missed: bool = False
    targets: int = 0
    missing: tuple[str, ...] = ()
    error: str | None = None
    ran: str = ""  # the level the strategy ran (the report's), at or below ``level``

    def to_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "t_ns": self.t_ns, "quality": self.quality,
                "level": self.level, "ran": self.ran, "cost_ms": round(self.cost_s * 1e3, 3),
                "stages_ms": {k: round(v * 1e3, 3) for k, v in self.stages.items()},
                "missed": self.missed, "targets": self.targets,
                "missing": list(self.missing), "error": self.error}


class Scheduler:
    """Turns master frames into pipeline ticks on one worker thread, within a budget.

    ``on_master_frame`` and ``on_cloud`` are called on the event loop by the daemon; ``run``
    is the supervised task that executes ticks. ``nav(t_ns)`` gives the own-ship state for a
    bundle, ``missing()`` the sensors the daemon currently reports missing, ``lidars`` the
    other LiDARs a bundle should hold, ``cameras`` the cameras it should hold (a camera's
    streams are named ``camera`` or ``camera/<side>``). ``on_report`` receives each
    TargetReport on the loop. ``poses`` (own-ship poses at any instants, for motion
    compensation) goes into every bundle that has a nav state; with no ``nav`` given, into
    every bundle.

    ``tick_streams`` are camera streams whose images start ticks while no frame of the master
    (``master``) came for ``master_timeout_s``: a dead LiDAR leaves the cameras' detections
    running (the bundle then has no clouds and names the master missing). The level each tick
    ran (``TargetReport.level``, chosen by the strategy from the sensors present) is recorded;
    a change is counted and logged once, with what was missing, never per tick.

    ``on_tick(t_ns, quality, missing, made_ns)`` hears what each tick did (the recorder
    keeps it; ``made_ns``: host UTC when the bundle was made, what it could hold);
    with a ``plan`` (``edge.tick_plan``, a replay of such a recording) the ticks do the same:
    a frame the plan's span holds but the plan does not is skipped, a planned one runs at its
    recorded quality with its recorded sensors missing.
    """

    def __init__(
        self,
        pipeline: TickPipeline,
        budget_s: float,
        on_report: Callable[[TargetReport], None],
        *,
        nav: Callable[[int], NavState | None] | None = None,
        poses: PoseFn | None = None,
        extras: Callable[[], dict[str, Any]] | None = None,
        lidars: Iterable[str] = (),
        cameras: Iterable[str] = (),
        missing: Callable[[], Iterable[str]] | None = None,
        master: str | None = None,
        tick_streams: Iterable[str] = (),
        master_timeout_s: float = 0.5,
        sync_tolerance_s: float = 0.15,
        ewma_alpha: float = 0.2,
        executor: Executor | None = None,
        policy: QualityPolicy = choose_quality,
        dwell_ticks: int = 5,
        max_consecutive_errors: int = 10,
        ring: int = 32,
        monotonic: Callable[[], float] = time.monotonic,
        timer: Callable[[], float] = time.perf_counter,
        on_tick: Callable[[int, str, tuple[str, ...], int], None] | None = None,
        plan: TickPlan | None = None,
    ) -> None:
        self._on_tick = on_tick
        self._plan = plan
        self.pipeline = pipeline
        self.levels: tuple[str, ...] = tuple(pipeline.quality_levels) or ("full",)
        self.budget_s = budget_s
        self._on_report = on_report
        self._nav = nav
        self._poses = poses
        self._extras = extras  # registered message kinds' latest messages (Bundle.extras)
        self._lidars = tuple(lidars)
        self._cameras = tuple(cameras)
        self._missing = missing
        self._master = master
        self._tick_streams = frozenset(tick_streams)
        self._master_timeout = master_timeout_s
        self._last_master: float | None = None
        self._started = monotonic()
        self.ran_level: str | None = None  # the level the ticks run (held dwell_ticks)
        self._level_candidate: str | None = None
        self._level_run = 0
        self._tol_ns = int(sync_tolerance_s * 1e9)
        self.alpha = ewma_alpha
        self._own_executor = executor is None
        self._executor = executor if executor is not None else WorkerThread()
        self._policy = policy
        self._dwell = max(1, dwell_ticks)
        self._max_errors = max_consecutive_errors
        self._mono = monotonic
        self._timer = timer
        self._pending: Latest[_Trigger] = Latest()
        self._pending_since: float | None = None
        self._busy_since: float | None = None
        self._clouds: dict[str, PointCloud] = {}
        self._images: dict[str, deque[ImageFrame]] = {}
        self.quality = 0
        self.ewma: dict[str, float] = {}  # per stage and "total", over all ticks (seconds)
        self._level_ewma: float | None = None  # total cost at the current level only
        self._level_bg: float | None = None  # the strategy's latest background load there
        self._at_level = 0
        # level left for a cheaper one -> [its cost then, the cheaper level's first cost,
        # its background load then]: the load may change, so the better level's cost (and
        # background load) now is guessed as then times how the cheaper level's cost moved
        # since (a load gone shows in both)
        self._left: dict[int, list[float | None]] = {}
        self._errors_in_row = 0
        self.counters: Counter[str] = Counter()
        self.recent: deque[TickRecord] = deque(maxlen=ring)
        self.last_tick_mono: float | None = None

    # -- called on the event loop by the daemon -------------------------------------------

    def on_master_frame(self, cloud: PointCloud) -> None:
        """A master frame arrived: it becomes the pending tick, replacing an unstarted one."""
        now = self._mono()
        self.counters["frames"] += 1
        self._last_master = now
        self._trigger(_Trigger(cloud, cloud.stamp_ns, now))

    def _trigger(self, trig: _Trigger) -> None:
        if self._pending.peek() is None:
            self._pending_since = trig.arrived
        self._pending.put(trig)

    def master_silent(self) -> bool:
        """No master frame for ``master_timeout_s`` (or none yet, that long after start)."""
        since = self._last_master if self._last_master is not None else self._started
        return self._mono() - since > self._master_timeout

    def on_cloud(self, cloud: PointCloud) -> None:
        """Another LiDAR's frame: kept as that sensor's latest, for the next bundle."""
        self._clouds[cloud.sensor] = cloud

    def on_image(self, frame: ImageFrame) -> None:
        """A camera image: kept among its stream's last few, for the bundle nearest in time.

        A few are kept, not one, because a camera at 30 Hz delivers several images while a
        10 Hz LiDAR frame completes; the tick takes the one closest to the LiDAR's time.
        """
        ring = self._images.get(frame.sensor)
        if ring is None:
            ring = self._images[frame.sensor] = deque(maxlen=IMAGES_KEPT)
        ring.append(frame)
        if frame.sensor in self._tick_streams and self.master_silent():
            self.counters["camera_ticks"] += 1
            self._trigger(_Trigger(None, frame.t_ns, self._mono()))

    @property
    def dropped(self) -> int:
        return self._pending.dropped

    def stalled(self, max_age_s: float) -> bool:
        """True when work is waiting or running and nothing finished for ``max_age_s``.

        A tick stuck in the worker, or frames piling up with no tick taking them, is a stall;
        an idle scheduler with no frames to work on is not (a missing sensor is reported in
        the status instead).
        """
        now = self._mono()
        since = [t for t in (self._busy_since, self._pending_since) if t is not None]
        if not since:
            return False
        last = self.last_tick_mono
        return now - max(min(since), last if last is not None else -1e300) > max_age_s

    # -- the supervised task ---------------------------------------------------------------

    async def run(self) -> None:
        """Execute ticks for pending frames until cancelled."""
        loop = asyncio.get_running_loop()
        self._errors_in_row = 0
        while True:
            trig = await self._pending.get()
            self._pending_since = None
            await self._tick(loop, trig)

    def _bundle(self, trig: _Trigger, planned: PlannedTick | None = None) -> Bundle:
        t, cloud = trig.t_ns, trig.cloud
        clouds = {cloud.sensor: cloud} if cloud is not None else {}
        # following a recorded tick: what the live tick had missing, this one has missing too
        gone = set(planned.missing) if planned is not None else set()
        if planned is not None:
            missing = set(gone)
        else:
            missing = set(self._missing()) if self._missing is not None else set()
        if cloud is None and self._master is not None:
            missing.add(self._master)
        for name in self._lidars:
            other = self._clouds.get(name)
            if other is None or abs(other.stamp_ns - t) > self._tol_ns:
                missing.add(name)
        for name, other in self._clouds.items():
            if name not in clouds and name not in gone and abs(other.stamp_ns - t) <= self._tol_ns:
                clouds[name] = other
                missing.discard(name)
        images = self._nearest_images(t)
        if gone:
            images = {k: v for k, v in images.items() if k.split("/")[0] not in gone}
        for name in self._cameras:
            if not any(s == name or s.startswith(name + "/") for s in images):
                missing.add(name)
        nav = self._nav(t) if self._nav is not None else None
        poses = self._poses if nav is not None or self._nav is None else None
        return Bundle(t_ns=t, clouds=clouds, nav=nav, missing=tuple(sorted(missing)),
                      images=images, poses=poses,
                      extras=self._extras() if self._extras is not None else {})

    def _nearest_images(self, t: int) -> dict[str, ImageFrame]:
        """Each stream's image nearest ``t``, if within the sync tolerance or, for a camera
        slower than that, within its own frame interval (a 5 Hz camera's freshest image can be
        200 ms from a 10 Hz LiDAR's frame; the strategies project at the image's own time).
        The two sides of a stereo camera (``<cam>/left``, ``<cam>/right``) are taken as one
        pair: the right image is the one with the chosen left image's frame id, or neither."""
        out: dict[str, ImageFrame] = {}
        for stream, ring in self._images.items():
            base, sep, side = stream.rpartition("/")
            if sep and side == "right" and f"{base}/left" in self._images:
                continue  # chosen with its left image below
            best = min(ring, key=lambda f: abs(f.t_ns - t))
            tol = self._tol_ns
            if len(ring) >= 2:
                tol = max(tol, int(1.1 * (ring[-1].t_ns - ring[-2].t_ns)))
            if abs(best.t_ns - t) > tol:
                continue
            if sep and side == "left":
                partner = next((f for f in self._images.get(f"{base}/right", ())
                                if f.frame_id == best.frame_id), None)
                if partner is None:
                    self.counters["stereo_unpaired"] += 1
                    continue
                out[f"{base}/right"] = partner
            out[stream] = best
        return out

    def _timed(self, bundle: Bundle, quality: int, clock: StageClock) -> tuple[TargetReport, float]:
        t0 = self._timer()
        report = self.pipeline.run_tick(bundle, quality, clock)
        return report, self._timer() - t0

    def _planned(self, t_ns: int) -> tuple[bool, PlannedTick | None]:
        """(skip this frame, the recorded tick to follow) under the plan."""
        if self._plan is None:
            return False, None
        planned = self._plan.get(t_ns)
        return planned is None and self._plan.skips(t_ns), planned

    async def _tick(self, loop: asyncio.AbstractEventLoop, trig: _Trigger) -> None:
        skip, planned = self._planned(trig.t_ns)
        if skip:
            self.counters["skipped_as_recorded"] += 1
            return
        seq = self.counters["ticks"] + self.counters["errors"]
        q = self.quality
        if planned is not None:
            if planned.quality in self.levels:
                q = self.levels.index(planned.quality)
            else:
                self.counters["plan_unknown_quality"] += 1
        clock = StageClock()
        self._busy_since = self._mono()
        try:
            made_ns = time.time_ns()
            bundle = self._bundle(trig, planned)
            report, cost = await loop.run_in_executor(self._executor, self._timed, bundle, q,
                                                      clock)
        except Exception as exc:
            self._errors_in_row += 1
            self.counters["errors"] += 1
            err = f"{type(exc).__name__}: {exc}"
            self.recent.append(TickRecord(seq, trig.t_ns, q, self.levels[q], 0.0,
                                          dict(clock.costs), error=err))
            if self._errors_in_row >= self._max_errors:
                raise  # the supervisor restarts us; a persistent fault escalates
            _LOG.warning("tick %d failed (%s); frame dropped", seq, err,
                         exc_info=self._errors_in_row == 1)
            return
        finally:
            self._busy_since = None
        self._errors_in_row = 0
        now = self._mono()
        self.last_tick_mono = now
        missed = cost > self.budget_s
        self.counters["ticks"] += 1
        self.counters["misses"] += missed
        self._observe(clock.costs, cost)
        if clock.background is not None:  # already smoothed by the strategy
            self._level_bg = float(clock.background)
        ran = getattr(report, "level", "") or self.levels[q]
        self.recent.append(TickRecord(seq, bundle.t_ns, q, self.levels[q], cost,
                                      dict(clock.costs), missed, len(report.targets),
                                      bundle.missing, ran=ran))
        self._note_level(ran, bundle.missing)
        self._adapt()
        if self._on_tick is not None:
            try:
                self._on_tick(bundle.t_ns, self.levels[q], bundle.missing, made_ns)
            except Exception:  # the recorder's bug must not stop the ticks
                self.counters["on_tick_errors"] += 1
                if self.counters["on_tick_errors"] == 1:
                    _LOG.exception("on_tick failed (counted from now on)")
        try:
            self._on_report(report)
        except Exception:  # a consumer's bug must not stop the ticks
            self.counters["report_errors"] += 1
            _LOG.exception("on_report failed")

    def _note_level(self, ran: str, missing: Sequence[str]) -> None:
        """Count and log a change of the level run, once per change: a level counts as
        changed once it has run ``dwell_ticks`` ticks in a row, so a camera image missing
        from one bundle is not a change (``level_flickers`` counts each run of ticks at
        another level than the one held, whether it came to hold or not)."""
        if self.ran_level is not None and ran != self.ran_level:
            self.counters["level_flickers"] += ran != self._level_candidate
        if ran == self._level_candidate:
            self._level_run += 1
        else:
            self._level_candidate, self._level_run = ran, 1
        old = self.ran_level
        if old == ran or (old is not None and self._level_run < self._dwell):
            return
        self.ran_level = ran
        if old is None:
            return
        self.counters["level_changes"] += 1
        why = f"missing: {', '.join(missing)}" if missing else "every sensor present"
        worse = old in self.levels and (ran not in self.levels or
                                         self.levels.index(ran) > self.levels.index(old))
        (_LOG.warning if worse else _LOG.info)("level %s -> %s (%s)", old, ran, why)

    def _observe(self, stages: Mapping[str, float], total: float) -> None:
        a = self.alpha
        for name, cost in (*stages.items(), ("total", total)):
            old = self.ewma.get(name)
            self.ewma[name] = cost if old is None else a * cost + (1 - a) * old
        lv = self._level_ewma
        self._level_ewma = total if lv is None else a * total + (1 - a) * lv
        self._at_level += 1

    def _adapt(self) -> None:
        if self._at_level < self._dwell or self._level_ewma is None:
            return
        costs = {**self.ewma, "total": self._level_ewma}
        if self._level_bg is not None:
            costs["background"] = self._level_bg
        above = self._left.get(self.quality - 1)
        if above is not None:
            if above[1] is None:
                above[1] = self._level_ewma  # this level's cost when it began
            if above[0] is not None and above[1]:
                costs["above"] = above[0] * self._level_ewma / above[1]
            if above[2] is not None and above[1]:
                costs["background_above"] = above[2] * self._level_ewma / above[1]
        new = self._policy(costs, self.budget_s, self.levels, self.quality)
        new = min(max(int(new), 0), len(self.levels) - 1)
        if new != self.quality:
            bg = "" if self._level_bg is None else f", background load {self._level_bg:.2f}"
            _LOG.info("quality %s -> %s (cost %.1f ms, budget %.1f ms%s)",
                      self.levels[self.quality], self.levels[new], self._level_ewma * 1e3,
                      self.budget_s * 1e3, bg)
            if new > self.quality:
                self._left[self.quality] = [self._level_ewma, None, self._level_bg]
            self.quality = new
            self.counters["quality_changes"] += 1
            self._level_ewma = None
            self._level_bg = None
            self._at_level = 0

    def snapshot(self, recent: int = 10) -> dict[str, Any]:
        """Counters, the current plan and the last ``recent`` ticks, for the status."""
        return {
            "budget_ms": round(self.budget_s * 1e3, 3),
            "quality": self.quality,
            "level": self.levels[self.quality],  # the budget's cap
            "ran": self.ran_level,  # the level the latest tick ran (sensors allowing)
            "levels": list(self.levels),
            "level_changes": self.counters["level_changes"],
            "level_flickers": self.counters["level_flickers"],
            "camera_ticks": self.counters["camera_ticks"],
            "frames": self.counters["frames"],
            "ticks": self.counters["ticks"],
            "dropped": self.dropped,
            "misses": self.counters["misses"],
            "errors": self.counters["errors"],
            "quality_changes": self.counters["quality_changes"],
            "ewma_ms": {k: round(v * 1e3, 3) for k, v in self.ewma.items()},
            # the strategy's off-tick load at this level (worker time per camera frame)
            "background_load": None if self._level_bg is None else round(self._level_bg, 3),
            "busy": self._busy_since is not None,
            "recent": [r.to_dict() for r in list(self.recent)[-recent:]],
        }

    def close(self) -> None:
        """Stop our worker thread (a tick still running is abandoned, not joined)."""
        if self._own_executor:
            self._executor.shutdown(wait=False, cancel_futures=True)
