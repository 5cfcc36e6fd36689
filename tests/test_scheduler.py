"""The frame scheduler with fake pipelines: latest wins, deadlines, quality levels, no blocking."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable

import numpy as np
import pytest

from edge.config import SchedulerConfig
from edge.messages import Bundle, ImageFrame, NavState, PointCloud, TargetReport
from edge.scheduler import PROFILES, Scheduler, WorkerThread, choose_quality
from edge.strategy import StageClock

T0 = 1_700_000_000_000_000_000
MS = 1_000_000


def cloud(sensor: str = "lidar", t_ns: int = T0, n: int = 4) -> PointCloud:
    return PointCloud(sensor, t_ns, np.zeros((n, 3), np.float32), np.full(n, t_ns, np.int64),
                      np.zeros(n, np.float32), np.zeros(n, np.uint16), np.zeros(n, np.uint8))


class FakeTimer:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class FakePipeline:
    """Costs come from ``cost(quality)`` on a fake timer; ``gate`` can hold a tick."""

    def __init__(self, timer: FakeTimer, cost: Callable[[int], float] = lambda q: 0.01,
                 levels: tuple[str, ...] = ("full", "half", "lidar_only")) -> None:
        self.timer = timer
        self.cost = cost
        self.quality_levels = levels
        self.gate: threading.Event | None = None
        self.entered = threading.Event()
        self.gate_timed_out = False
        self.calls: list[tuple[int, int]] = []  # (bundle t_ns, quality)
        self.bundles: list[Bundle] = []
        self.threads: set[str] = set()
        self.fail = False
        # the strategy's background load at a quality (a camera worker's), on the tick's clock
        self.background: Callable[[int], float | None] = lambda q: None

    def run_tick(self, bundle: Bundle, quality: int, clock: StageClock) -> TargetReport:
        self.threads.add(threading.current_thread().name)
        self.calls.append((bundle.t_ns, quality))
        self.bundles.append(bundle)
        self.entered.set()
        if self.gate is not None and not self.gate.wait(timeout=5):
            self.gate_timed_out = True
        if self.fail:
            raise ValueError("bad frame")
        with clock.stage("detect"):
            self.timer.now += self.cost(quality)
        clock.background = self.background(quality)
        return TargetReport(bundle.t_ns, bundle.nav, ())


def make(pipe: FakePipeline, timer: FakeTimer, budget_s: float = 0.1, **kw):
    reports: asyncio.Queue[TargetReport] = asyncio.Queue()
    sched = Scheduler(pipe, budget_s, reports.put_nowait, timer=timer, **kw)
    return sched, reports


async def drive(sched: Scheduler, reports: asyncio.Queue, n: int, start: int = 0) -> None:
    for i in range(start, start + n):
        sched.on_master_frame(cloud(t_ns=T0 + i * 100 * MS))
        await asyncio.wait_for(reports.get(), 5)


async def wait_thread_event(ev: threading.Event) -> None:
    assert await asyncio.get_running_loop().run_in_executor(None, ev.wait, 5)


def test_latest_frame_wins_and_drops_are_counted():
    async def main() -> tuple[Scheduler, FakePipeline]:
        timer = FakeTimer()
        pipe = FakePipeline(timer)
        pipe.gate = threading.Event()
        sched, reports = make(pipe, timer)
        task = asyncio.create_task(sched.run())
        sched.on_master_frame(cloud(t_ns=T0))
        await wait_thread_event(pipe.entered)  # tick 0 is running in the worker
        for i in range(1, 6):
            sched.on_master_frame(cloud(t_ns=T0 + i * MS))
        pipe.gate.set()
        await asyncio.wait_for(reports.get(), 5)
        await asyncio.wait_for(reports.get(), 5)
        await asyncio.sleep(0.01)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        sched.close()
        return sched, pipe

    sched, pipe = asyncio.run(main())
    assert [t for t, _ in pipe.calls] == [T0, T0 + 5 * MS]  # the newest, never a queue
    assert sched.dropped == 4
    snap = sched.snapshot()
    assert snap["frames"] == 6
    assert snap["ticks"] == 2
    assert snap["dropped"] == 4


def test_deadline_misses_are_counted_and_recorded():
    costs = iter([0.05, 0.2, 0.05, 0.101])

    async def main() -> Scheduler:
        timer = FakeTimer()
        pipe = FakePipeline(timer, cost=lambda q: next(costs))
        sched, reports = make(pipe, timer, dwell_ticks=100)
        task = asyncio.create_task(sched.run())
        await drive(sched, reports, 4)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        sched.close()
        return sched

    sched = asyncio.run(main())
    snap = sched.snapshot()
    assert snap["misses"] == 2
    assert snap["ticks"] == 4
    assert [r["missed"] for r in snap["recent"]] == [False, True, False, True]
    assert [r["cost_ms"] for r in snap["recent"]] == pytest.approx([50, 200, 50, 101])
    assert snap["recent"][1]["level"] == "full"
    assert "detect" in snap["recent"][1]["stages_ms"]
    assert sched.last_tick_mono is not None


def run_ticks(cost: Callable[[int], float], phases: list[int], **kw) -> list[int]:
    """Qualities the pipeline was asked for over ``phases`` (ticks per phase)."""
    phase = [0]

    async def main() -> list[int]:
        timer = FakeTimer()
        pipe = FakePipeline(timer, cost=lambda q: cost(q) if phase[0] == 0 else 0.02)
        sched, reports = make(pipe, timer, **kw)
        task = asyncio.create_task(sched.run())
        start = 0
        for i, n in enumerate(phases):
            phase[0] = i
            await drive(sched, reports, n, start)
            start += n
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        sched.close()
        return [q for _, q in pipe.calls]

    return asyncio.run(main())


def test_quality_steps_down_under_load_and_back_up_with_headroom():
    # Level 0 costs 150 ms of a 100 ms budget, level 1 costs 80 ms (fits, but not with the
    # 60 % headroom needed to step up again): down once, stay. Then the load goes (20 ms).
    qs = run_ticks({0: 0.15, 1: 0.08, 2: 0.03}.__getitem__, [20, 10], ewma_alpha=0.5,
                   dwell_ticks=5)
    # 5 ticks at full (dwell), down to half; tick 21 brings the EWMA at half to 50 ms < 60 ms.
    assert qs == [0] * 5 + [1] * 16 + [0] * 9


def test_quality_steps_one_level_at_a_time_with_dwell():
    qs = run_ticks(lambda q: 0.3, [20], ewma_alpha=0.2, dwell_ticks=5)
    assert qs == [0] * 5 + [1] * 5 + [2] * 10  # never below the last level


def test_quality_holds_between_headroom_and_budget():
    qs = run_ticks(lambda q: 0.07, [15], dwell_ticks=3)
    assert qs == [0] * 15


@pytest.mark.parametrize(("total", "current", "expected"), [
    (0.12, 0, 1), (0.12, 2, 2), (0.08, 1, 1), (0.059, 1, 0), (0.059, 0, 0), (None, 1, 1),
])
def test_choose_quality(total, current, expected):
    costs = {} if total is None else {"total": total, "detect": total}
    assert choose_quality(costs, 0.1, ("full", "half", "lidar_only"), current) == expected


def test_event_loop_keeps_running_while_the_worker_is_busy():
    async def main() -> FakePipeline:
        timer = FakeTimer()
        pipe = FakePipeline(timer)
        pipe.gate = threading.Event()
        sched, reports = make(pipe, timer)
        task = asyncio.create_task(sched.run())
        beats = 0
        fifty = asyncio.Event()

        async def heartbeat() -> None:
            nonlocal beats
            while True:
                beats += 1
                if beats == 50:
                    fifty.set()
                await asyncio.sleep(0)

        sched.on_master_frame(cloud())
        await wait_thread_event(pipe.entered)
        hb = asyncio.create_task(heartbeat())
        # The loop runs the heartbeat 50 times while run_tick is still inside the gate.
        await asyncio.wait_for(fifty.wait(), 5)
        assert pipe.calls
        assert not reports.qsize()
        pipe.gate.set()
        await asyncio.wait_for(reports.get(), 5)
        for t in (hb, task):
            t.cancel()
        await asyncio.gather(hb, task, return_exceptions=True)
        sched.close()
        return pipe

    pipe = asyncio.run(main())
    assert not pipe.gate_timed_out
    assert pipe.threads == {"edge-pipeline"}


def test_bundle_holds_synchronised_clouds_nav_and_missing():
    def nav(t: int) -> NavState:
        return NavState(t, 59.9, 10.7, 0.0, 0.0)

    async def main() -> FakePipeline:
        timer = FakeTimer()
        pipe = FakePipeline(timer)
        sched, reports = make(pipe, timer, nav=nav, lidars=["port", "stbd"],
                              missing=lambda: ["gnss"], sync_tolerance_s=0.05)
        task = asyncio.create_task(sched.run())
        sched.on_cloud(cloud("port", T0 + 30 * MS))
        sched.on_cloud(cloud("stbd", T0 - 80 * MS))  # too old for this frame
        sched.on_master_frame(cloud("bow", T0))
        await asyncio.wait_for(reports.get(), 5)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        sched.close()
        return pipe

    b = asyncio.run(main()).bundles[0]
    assert b.t_ns == T0
    assert sorted(b.clouds) == ["bow", "port"]
    assert b.clouds["port"].stamp_ns == T0 + 30 * MS
    assert b.nav is not None
    assert b.nav.t_ns == T0
    assert b.missing == ("gnss", "stbd")


def test_bundle_carries_the_pose_function_only_while_there_is_a_nav_state():
    def poses(t):
        return np.broadcast_to(np.eye(3), (len(t), 3, 3)), np.zeros((len(t), 3))

    def nav(t: int) -> NavState | None:
        return NavState(t, 59.9, 10.7, 0.0, 0.0) if t >= T0 + 100 * MS else None

    async def main(**kw) -> FakePipeline:
        timer = FakeTimer()
        pipe = FakePipeline(timer)
        sched, reports = make(pipe, timer, **kw)
        task = asyncio.create_task(sched.run())
        await drive(sched, reports, 2)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        sched.close()
        return pipe

    before, after = asyncio.run(main(nav=nav, poses=poses)).bundles
    assert before.nav is None
    assert before.poses is None  # no nav yet: no poses either
    assert after.nav is not None
    assert after.poses is poses
    assert all(b.poses is poses for b in asyncio.run(main(poses=poses)).bundles)
    assert all(b.poses is None for b in asyncio.run(main(nav=nav)).bundles)


def image(stream: str, t_ns: int, frame_id: int) -> ImageFrame:
    return ImageFrame(stream, t_ns, np.zeros((4, 6, 3), np.uint8), "bgr8", frame_id=frame_id)


def test_bundle_takes_each_camera_image_nearest_the_lidar_frame_and_stereo_as_pairs():
    async def main() -> tuple[FakePipeline, Scheduler]:
        timer = FakeTimer()
        pipe = FakePipeline(timer)
        sched, reports = make(pipe, timer, cameras=["eo", "stereo", "thermal", "dead"],
                              sync_tolerance_s=0.05)
        task = asyncio.create_task(sched.run())
        for k in range(-3, 3):  # a 30 Hz camera around the LiDAR frame's time
            sched.on_image(image("eo", T0 + k * 33 * MS + 4 * MS, k))
        sched.on_image(image("thermal", T0 - 120 * MS, 1))  # too old
        # stereo: the right image nearest in time belongs to another pair; the pair is kept
        sched.on_image(image("stereo/left", T0 + 2 * MS, 7))
        sched.on_image(image("stereo/right", T0 + 2 * MS, 7))
        sched.on_image(image("stereo/right", T0 + 1 * MS, 8))
        sched.on_master_frame(cloud("bow", T0))
        await asyncio.wait_for(reports.get(), 5)
        # a left image whose right partner never came: neither side is taken
        sched.on_image(image("stereo/left", T0 + 100 * MS, 9))
        sched.on_master_frame(cloud("bow", T0 + 100 * MS))
        await asyncio.wait_for(reports.get(), 5)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        sched.close()
        return pipe, sched

    pipe, sched = asyncio.run(main())
    first, second = pipe.bundles
    assert sorted(first.images) == ["eo", "stereo/left", "stereo/right"]
    assert first.images["eo"].frame_id == 0  # 4 ms away, the others 29 ms and more
    assert first.images["stereo/left"].frame_id == first.images["stereo/right"].frame_id == 7
    assert first.missing == ("dead", "thermal")
    assert "stereo/left" not in second.images
    assert "stereo/right" not in second.images
    assert "stereo" in second.missing
    assert sched.counters["stereo_unpaired"] == 1


def test_failing_ticks_are_counted_then_escalate_to_the_supervisor():
    async def main() -> tuple[Scheduler, BaseException | None]:
        timer = FakeTimer()
        pipe = FakePipeline(timer)
        pipe.fail = True
        sched, _ = make(pipe, timer, max_consecutive_errors=3)
        task = asyncio.create_task(sched.run())
        for i in range(3):
            sched.on_master_frame(cloud(t_ns=T0 + i))
            await wait_thread_event(pipe.entered)
            pipe.entered.clear()
        res = await asyncio.wait_for(asyncio.gather(task, return_exceptions=True), 5)
        sched.close()
        return sched, res[0]

    sched, exc = asyncio.run(main())
    assert isinstance(exc, ValueError)
    snap = sched.snapshot()
    assert snap["errors"] == 3
    assert snap["ticks"] == 0
    assert [r["error"] for r in snap["recent"]] == ["ValueError: bad frame"] * 3


def test_stalled_only_when_work_waits_without_progress():
    now = [100.0]

    async def main() -> None:
        timer = FakeTimer()
        pipe = FakePipeline(timer)
        pipe.gate = threading.Event()
        sched, reports = make(pipe, timer, monotonic=lambda: now[0])
        assert not sched.stalled(1.0)
        now[0] += 50  # idle for a long time: not a stall
        assert not sched.stalled(1.0)
        task = asyncio.create_task(sched.run())
        sched.on_master_frame(cloud())
        await wait_thread_event(pipe.entered)
        now[0] += 0.5
        assert not sched.stalled(1.0)
        now[0] += 1.0  # the tick has been in the worker for 1.5 s
        assert sched.stalled(1.0)
        pipe.gate.set()
        await asyncio.wait_for(reports.get(), 5)
        assert sched.last_tick_mono == now[0]
        assert not sched.stalled(1.0)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        sched.on_master_frame(cloud())  # nobody takes frames any more
        now[0] += 2.0
        assert sched.stalled(1.0)
        sched.close()

    asyncio.run(main())


def test_profiles_cover_every_configurable_board():
    names = SchedulerConfig.model_fields["profile"].annotation.__args__  # type: ignore[union-attr]
    assert set(PROFILES) == set(names)
    for p in PROFILES.values():
        assert 0 < p.budget_ms <= 100
        assert p.notes


def test_worker_thread_runs_in_order_and_cancels_on_shutdown():
    w = WorkerThread("t")
    hold, started = threading.Event(), threading.Event()
    order: list[int] = []

    def first() -> bool:
        started.set()
        return hold.wait(5)

    f1 = w.submit(first)
    assert started.wait(5)
    f2 = w.submit(order.append, 2)
    f3 = w.submit(order.append, 3)
    w.shutdown(wait=False, cancel_futures=True)
    hold.set()
    assert f1.result(5) is True
    assert f2.cancelled()
    assert f3.cancelled()
    assert order == []
    with pytest.raises(RuntimeError):
        w.submit(order.append, 4)


def test_quality_does_not_flap_back_to_a_level_that_stays_over_budget():
    # full costs 250 ms, half 40 ms (under the 60 % headroom): without memory it would step
    # back up every dwell and miss the deadline each time; it stays at half
    qs = run_ticks({0: 0.25, 1: 0.04, 2: 0.02}.__getitem__, [40], ewma_alpha=0.5,
                   dwell_ticks=5)
    assert qs == [0] * 5 + [1] * 35


def test_choose_quality_counts_the_background_load():
    levels = ("mid", "late", "lidar")
    cases = [
        ({"total": 0.03, "background": 1.3}, 0, 1),  # a cheap tick, a worker that cannot keep up
        ({"total": 0.03, "background": 1.3}, 2, 2),  # never below the last level, nor up
        ({"total": 0.03, "background": 0.9}, 1, 0),  # it keeps up: the tick cost decides
        ({"total": 0.03, "background_above": 1.2}, 1, 1),  # back up would be over again
        ({"total": 0.03, "background_above": 0.8}, 1, 0),
        ({"total": 0.08, "background": 0.5}, 1, 1),  # between headroom and budget: stay
    ]
    got = [choose_quality(costs, 0.1, levels, current) for costs, current, _ in cases]
    assert got == [want for *_, want in cases]


def test_quality_steps_down_for_a_worker_that_cannot_keep_up_and_back_when_it_can():
    # mid's tick costs 30 ms (well inside 100 ms) but its camera worker needs 1.4 frame
    # intervals a frame (its results go stale: the ticks would be LiDAR-only); late has no
    # worker here and costs 20 ms. Then the machine's load goes: late's tick halves, so mid's
    # worker is expected at 0.7 (its 1.4 scaled as the tick cost moved) and mid comes back.
    phase = [0]

    async def main() -> tuple[list[int], dict]:
        timer = FakeTimer()
        pipe = FakePipeline(timer, cost=lambda q: {0: 0.03, 1: 0.02 if phase[0] == 0 else 0.01,
                                                   2: 0.01}[q])
        pipe.background = lambda q: (1.4 if phase[0] == 0 else 0.7) if q == 0 else None
        sched, reports = make(pipe, timer, ewma_alpha=0.5, dwell_ticks=5)
        task = asyncio.create_task(sched.run())
        await drive(sched, reports, 30)
        snap = sched.snapshot()
        phase[0] = 1
        await drive(sched, reports, 15, 30)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        sched.close()
        return [q for _, q in pipe.calls], snap

    qs, snap = asyncio.run(main())
    # down after the dwell, held there (no flapping back to a worker still over), then up
    assert qs[:30] == [0] * 5 + [1] * 25
    assert qs[30:] == [1] * 2 + [0] * 13
    assert snap["quality_changes"] == 1
    assert snap["background_load"] is None  # late runs no worker


def test_ticks_are_told_and_a_recorded_plan_is_followed():
    """What each tick did goes to ``on_tick``; a plan of such records makes another scheduler
    tick the same frames at the same quality with the same sensors missing, whatever its own
    budget says (a replay on an idle desk doing what the loaded boat did)."""
    from edge.tick_plan import PlannedTick, TickPlan

    told: list[tuple[int, str, tuple[str, ...], int]] = []
    plan = TickPlan({T0 + 100 * MS: PlannedTick("half", ("port",)),
                     T0 + 300 * MS: PlannedTick("full", ()),
                     T0 + 400 * MS: PlannedTick("no such level", ())})

    async def main() -> tuple[Scheduler, FakePipeline]:
        timer = FakeTimer()
        pipe = FakePipeline(timer, cost=lambda q: 0.5)  # far over budget: would step down
        sched, reports = make(pipe, timer, lidars=["port"], missing=lambda: ["gnss"],
                              on_tick=lambda *a: told.append(a), plan=plan, dwell_ticks=1,
                              sync_tolerance_s=0.05)
        task = asyncio.create_task(sched.run())
        sched.on_cloud(cloud("port", T0 + 100 * MS))
        for i in range(7):  # frames 0 and 2 skipped (not ticked live), 5 and 6 after the plan
            sched.on_master_frame(cloud("bow", T0 + i * 100 * MS))
            await asyncio.sleep(0)
            if i not in (0, 2):
                await asyncio.wait_for(reports.get(), 5)
        await asyncio.sleep(0.01)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        sched.close()
        return sched, pipe

    sched, pipe = asyncio.run(main())
    ticked = [(t - T0) // (100 * MS) for t, _ in pipe.calls]
    assert ticked == [1, 3, 4, 5, 6]
    qualities = dict(zip(ticked, (q for _, q in pipe.calls), strict=True))
    assert qualities[1] == 1
    assert qualities[3] == 0
    assert sched.counters["skipped_as_recorded"] == 2
    assert sched.counters["plan_unknown_quality"] == 1
    bundles = {(b.t_ns - T0) // (100 * MS): b for b in pipe.bundles}
    assert bundles[1].missing == ("port",)
    assert "port" not in bundles[1].clouds
    assert bundles[6].missing == ("gnss", "port")  # its own health (port out of sync)
    assert [(t - T0) // (100 * MS) for t, *_ in told] == ticked
    assert told[0][1:3] == ("half", ("port",))
    assert {q for _, q, *_ in told} <= set(pipe.quality_levels)
    assert all(made > 0 for *_, made in told)  # host UTC when each bundle was made
