"""The daemon: drivers, pipeline and sinks as supervised asyncio tasks, watched by systemd.

Structure (Erlang-style, one level): every driver, the scheduler (the pipeline) and every
sink runs in its own :class:`edge.supervisor.Supervised` restart loop, so one driver's failure
never stops the others. A child that restarts too often escalates: the daemon cancels
everything, writes its last status and returns :data:`EXIT_ESCALATION`, and systemd's
``Restart=on-failure`` restarts the process. SIGTERM/SIGINT shut down cleanly (drivers are
cancelled and close their sockets in their ``finally`` blocks).

Message routing, on the event loop: a PointCloud from the master sensor starts a tick; one
from another LiDAR becomes that sensor's latest frame for the next bundle; GnssFix, Velocity
and Attitude from every sensor go into the NavHistory (one series per source, the best
chosen at query time: ``nav:`` in the config); an ImuSample goes through that IMU's attitude
filter (:mod:`edge.attitude_filter`) whose roll and pitch join the history as a low-ranked
source; a PpsEdge goes to the clock model. A message class a plugin registered with
:func:`edge.messages.register_kind` goes where it asked (the bundle's ``extras``, or the nav
state through its converter); anything else is counted as unrouted, logged once per class.

Recording: with ``recording.enabled`` (or a :class:`edge.recording.Recorder` passed in)
every driver's ``tap`` feeds the recorder, which writes on its own thread. Replay: with a
:class:`edge.replay.ReplaySource` the drivers are built but not run; the source feeds their
decoders and publishes into the same routing, and the daemon stops (exit 0) when it is done.

systemd: ``READY=1`` once the tasks run, ``STATUS=`` (the one-line summary) every status
interval, ``STOPPING=1`` at shutdown. ``WATCHDOG=1`` goes out every ``WATCHDOG_USEC/2`` only
while the pipeline is not stalled: a tick stuck in the worker thread, or frames waiting with
no tick finishing, for longer than the watchdog interval stops the pings and systemd kills and
restarts us. An idle pipeline (no master frames at all) keeps pinging on purpose: a missing
sensor is reported in the status and restarted by its supervisor, and a process restart
would not bring it back (but would stop everything else the daemon still does).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import logging
import math
import signal
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from edge.channel import Latest
from edge.config import Config
from edge.driver import Driver
from edge.messages import (
    Attitude,
    GnssFix,
    ImageFrame,
    ImuSample,
    Message,
    PointCloud,
    PpsEdge,
    TargetReport,
    TimeQuality,
    Velocity,
    kind_of,
)
from edge.plugins import Registry
from edge.scheduler import PROFILES, Scheduler, TickPipeline
from edge.sdnotify import Notifier
from edge.sink import Sink
from edge.status import (
    SensorHealth,
    SensorState,
    StatusWriter,
    report_targets,
    summary_line,
    write_status_file,
)
from edge.supervisor import Supervised

if TYPE_CHECKING:
    from edge.recording import Recorder
    from edge.replay import ReplaySource

_LOG = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_CONFIG = 2  # a component could not be built; systemd/edge.service does not restart on 2
EXIT_ESCALATION = 70  # EX_SOFTWARE: a child restarted too often
EXIT_INTERRUPTED = 130

ReportHook = Callable[[TargetReport], None]
IMU_SUFFIX = ".imu"  # the nav source name of roll/pitch filtered from a sensor's IMU samples


def _role(spec: Any) -> str | None:
    return getattr(spec.options, "ROLE", None)


class Daemon:
    """The running appliance; ``run()`` returns the process exit code."""

    def __init__(
        self,
        config: Config,
        registry: Registry,
        notifier: Notifier | None = None,
        pipeline: TickPipeline | None = None,
        *,
        on_report: ReportHook | None = None,
        nav_factory: Callable[[np.ndarray], Any] | None = None,
        stop_timeout_s: float = 5.0,
        recorder: Recorder | None = None,
        replay: ReplaySource | None = None,
    ) -> None:
        self.config = config
        self.registry = registry
        self.notifier = notifier if notifier is not None else Notifier()
        self._pipeline = pipeline
        self._on_report_hook = on_report
        self._nav_factory = nav_factory
        self.stop_timeout_s = stop_timeout_s
        self.recorder = recorder
        self.replay = replay
        self.publishers: dict[str, Callable[[Message], None]] = {}
        self.state = "created"
        self.escalation: str | None = None
        self.counters: Counter[str] = Counter()
        self.drivers: dict[str, Driver] = {}
        self.sinks: dict[str, tuple[Sink, Latest[TargetReport]]] = {}
        self.children: dict[str, Supervised] = {}
        self.scheduler: Scheduler | None = None
        self.strategy: Any = None  # the fusion strategy (None with an injected pipeline)
        self.nav: Any = None
        self.health: SensorHealth | None = None
        self.last_report: TargetReport | None = None
        self._messages: Counter[str] = Counter()
        self._nav_source: str | None = None
        self.clock: Any = None  # the clock model (edge.timebase), when the daemon has one
        self._imu_filters: dict[str, Any] = {}
        self._imu_motion: tuple[int, float, float] = (0, 0.0, 0.0)  # t_ns, speed, yaw rate
        self._extras: dict[str, dict[str, Any]] = {}
        self._unrouted_logged: set[str] = set()
        self._started_mono = time.monotonic()
        self._stop: asyncio.Event | None = None
        self._stop_requested = False
        self._built = False
        self._status_write_failed = False
        self._writer: StatusWriter | None = None

    # -- the send instant ----------------------------------------------------------------------

    def utc_now(self) -> int:
        """UTC ns now, what every sink stamps and moves its targets to: the clock model's
        UTC of the host clock while it is usable (locked to PPS, or in holdover), else the
        host clock; in a replay, "now" on the recording's time scale."""
        if self.replay is not None and self.clock is None:
            return self.replay.now_ns()
        host = time.time_ns()
        clock = self.clock
        if clock is not None and getattr(clock, "usable", False):
            return int(clock.to_utc(host))
        return host

    def risk_limits(self) -> tuple[float, float]:
        """The tracker's collision-risk limits (CPA m, TCPA s): 100 m / 300 s without."""
        tracker = getattr(self.config.raw, "tracker", None)
        return (float(getattr(tracker, "risk_cpa_m", 100.0)),
                float(getattr(tracker, "risk_tcpa_s", 300.0)))

    # -- construction ------------------------------------------------------------------------

    def build(self) -> None:
        """Create drivers, sinks, strategy, pipeline, nav history and scheduler."""
        if self._built:
            return
        cfg, reg = self.config, self.registry
        policy = cfg.raw.supervisor
        if self.replay is None and self.clock is None:  # replayed host times are not now
            from edge.timebase import ClockModel

            self.clock = ClockModel()
        for name, spec in cfg.sensors.items():
            drv: Driver = reg.drivers.get(spec.driver).factory(spec)
            drv.timebase = self.clock
            self.drivers[name] = drv
            publish = self.publishers[name] = self._publisher(name, drv)
            if self.replay is None:
                self.children[f"sensor:{name}"] = Supervised(
                    f"sensor:{name}", functools.partial(drv.run, publish), policy)
        if self.recorder is None and self.replay is None and cfg.raw.recording.enabled:
            from edge.recording import Recorder

            self.recorder = Recorder.from_config(
                cfg, channels={n: d.streams for n, d in self.drivers.items()})
        if self.recorder is not None:
            for drv in self.drivers.values():
                drv.tap = self.recorder.tap
        for sspec in cfg.outputs:
            sink: Sink = reg.sinks.get(sspec.sink).factory(sspec)
            sink.utc_now = self.utc_now
            if hasattr(sink, "risk_limits"):  # a sink that judges collision risk itself
                sink.risk_limits = self.risk_limits()  # type: ignore[attr-defined]
            channel: Latest[TargetReport] = Latest()
            self.sinks[sspec.name] = (sink, channel)
            self.children[f"sink:{sspec.name}"] = Supervised(
                f"sink:{sspec.name}", functools.partial(sink.run, channel), policy)
        pipeline = self._pipeline
        if pipeline is None:
            from edge.equip import equip
            from edge.pipeline import Pipeline

            # cameras' rigs and the detectors, built once (a detector that fails to load is
            # noted in the spec's problems and the strategy runs without it)
            self.strategy = reg.strategies.get(cfg.strategy.name).factory(equip(cfg, reg))
            pipeline = Pipeline(cfg, self.strategy)
        else:
            self.strategy = getattr(pipeline, "strategy", None)
        if hasattr(pipeline, "sectors"):  # computed only for a sink that reads them
            pipeline.sectors = any(s.reads_sectors for s, _ in self.sinks.values())
        gnss = [n for n, s in cfg.sensors.items() if _role(s) == "gnss"]
        self._nav_source = gnss[0] if gnss else None
        self.nav = self._make_nav(self._nav_source)
        fusion = cfg.fusion
        budget_ms = fusion.budget_ms or PROFILES[cfg.raw.scheduler.profile].budget_ms
        kwargs: dict[str, Any] = dict(
            nav=lambda t: self.nav.at(t),
            lidars=[n for n, s in cfg.sensors.items() if n != cfg.master and _role(s) == "lidar"],
            cameras=[n for n, s in cfg.sensors.items() if _role(s) == "camera"],
            missing=lambda: self.health.missing() if self.health else (),
            master=cfg.master,
            tick_streams=getattr(self.strategy, "tick_streams", ()),
            sync_tolerance_s=fusion.sync_tolerance_ms / 1e3,
            ewma_alpha=cfg.raw.scheduler.ewma_alpha)
        if callable(getattr(self.nav, "poses", None)):
            kwargs["poses"] = lambda t: self.nav.poses(t)
        # the daemon replaces its extras mapping (never mutates it): each bundle gets one
        # consistent snapshot, taken on the loop when the tick starts
        kwargs["extras"] = lambda: self._extras
        if self.recorder is not None:  # what each tick did, for a replay to do the same
            kwargs["on_tick"] = self.recorder.note_tick
        if self.replay is not None:
            kwargs["plan"] = self.replay.plan()
        self.scheduler = Scheduler(pipeline, budget_ms / 1e3, self._fan_out, **kwargs)
        self.children["pipeline"] = Supervised("pipeline", self.scheduler.run, policy)
        self._built = True

    def _make_nav(self, source: str | None) -> Any:
        """The nav history; every GNSS sensor's antenna lever arm is its mount position."""
        spec = self.config.sensors.get(source) if source else None
        antenna = spec.mount.translation() if spec is not None else np.zeros(3)
        if self._nav_factory is not None:
            return self._nav_factory(antenna)
        from edge.navstate import NavHistory

        sensors = self.config.sensors
        return NavHistory(antenna, settings=self.config.raw.nav,
                          antennas={n: s.mount.translation() for n, s in sensors.items()
                                    if _role(s) == "gnss"},
                          sensor_order=list(sensors))

    # -- routing (on the event loop, called by the drivers) ---------------------------------

    def _publisher(self, name: str, driver: Driver) -> Callable[[Message], None]:
        master = self.config.master

        def publish(msg: Message) -> None:
            driver.mark_published()
            self._messages[name] += 1
            try:
                if isinstance(msg, PointCloud):
                    assert self.scheduler is not None
                    if name == master:
                        self.scheduler.on_master_frame(msg)
                    else:
                        self.scheduler.on_cloud(msg)
                elif isinstance(msg, (GnssFix, Velocity, Attitude)):
                    self._push_nav(name, msg)
                elif isinstance(msg, ImageFrame):
                    assert self.scheduler is not None
                    self.scheduler.on_image(msg)
                elif isinstance(msg, ImuSample):
                    self._on_imu(name, msg)
                elif isinstance(msg, PpsEdge):
                    self._on_pps(msg)
                else:
                    self._route_kind(name, msg)
            except Exception:  # whatever a driver hands us must not crash the driver
                self.counters["route_errors"] += 1
                _LOG.debug("routing a message from %s failed", name, exc_info=True)

        return publish

    def _push_nav(self, sensor: str, msg: GnssFix | Velocity | Attitude) -> None:
        """Every source goes into the history, which keeps one series per sensor."""
        if isinstance(msg, GnssFix):
            if self._nav_source is None:
                self._nav_source = sensor  # for the status until the history says which
            if self.clock is not None and msg.time_quality != TimeQuality.HOST:
                self.clock.on_label(msg.t_ns, time.time_ns())  # names the second of a PPS edge
        if self.nav.push(msg) is False:
            self.counters["nav_rejected"] += 1

    def _on_imu(self, sensor: str, sample: ImuSample) -> None:
        """An IMU sample through that IMU's attitude filter; its roll/pitch into the history."""
        filt = self._imu_filters.get(sensor)
        if filt is None:
            try:
                from edge.attitude_filter import ImuAttitudeFilter
            except ImportError:
                self.counters["imu_unfiltered"] += 1
                return
            spec = self.config.sensors.get(sensor)
            rotation = spec.mount.rotation() if spec is not None else np.eye(3)
            lever = spec.mount.translation() if spec is not None else None
            filt = self._imu_filters[sensor] = ImuAttitudeFilter(rotation, lever_m=lever)
        t, speed, rate = self._imu_motion
        if abs(sample.t_ns - t) > 100_000_000:  # the ship's motion, refreshed at 10 Hz
            state = self.nav.at(sample.t_ns) if hasattr(self.nav, "at") else None
            speed, rate = (0.0, 0.0) if state is None else (state.sog_mps, state.yaw_rate_rps)
            self._imu_motion = (sample.t_ns, speed, rate)
        att = filt.update(sample, speed, rate)
        if att is not None:  # its own series: the same driver may send an EKF's attitude too
            self._push_nav(sensor, dataclasses.replace(att, sensor=f"{sensor}{IMU_SUFFIX}"))

    def _on_pps(self, edge: PpsEdge) -> None:
        """A PPS edge, for the clock model (counted until the daemon has one)."""
        self.counters["pps_edges"] += 1
        clock = self.clock
        if clock is not None and callable(getattr(clock, "on_edge", None)):
            clock.on_edge(edge)

    def _route_kind(self, sensor: str, msg: object) -> None:
        """A message class a plugin registered (edge.messages.register_kind), or unrouted."""
        kind = kind_of(msg)
        if kind is None:
            self.counters["unrouted"] += 1
            cls = type(msg).__name__
            if cls not in self._unrouted_logged:
                self._unrouted_logged.add(cls)
                _LOG.warning("%s publishes %s, a message kind nobody registered: dropped "
                             "(see edge.messages.register_kind)", sensor, cls)
            return
        self.counters[f"kind:{kind.name}"] += 1
        if kind.route == "bundle":
            per_sensor = {**self._extras.get(kind.name, {}), sensor: msg}
            self._extras = {**self._extras, kind.name: per_sensor}  # replaced, never mutated
        elif kind.route == "nav" and kind.to_nav is not None:
            for out in kind.to_nav(msg):
                if isinstance(out, (GnssFix, Velocity, Attitude)):
                    self._push_nav(sensor, out)
                else:
                    self.counters["nav_rejected"] += 1

    def _fan_out(self, report: TargetReport) -> None:
        self.last_report = report
        for _, channel in self.sinks.values():
            channel.put(report)
        if self._on_report_hook is not None:
            self._on_report_hook(report)

    # -- lifecycle ---------------------------------------------------------------------------

    def request_shutdown(self, reason: str = "requested") -> None:
        """Begin a clean shutdown (signal handlers call this on the loop)."""
        if not self._stop_requested:
            _LOG.info("shutting down (%s)", reason)
        self._stop_requested = True
        if self._stop is not None:
            self._stop.set()

    def _install_signals(self, loop: asyncio.AbstractEventLoop) -> list[signal.Signals]:
        done = []
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                loop.add_signal_handler(sig, self.request_shutdown, sig.name)
                done.append(sig)
            except (NotImplementedError, RuntimeError, ValueError) as err:
                _LOG.warning("cannot handle %s: %s", sig.name, err)
        return done

    async def run(self, *, handle_signals: bool = False) -> int:
        """Run until shutdown (0) or escalation (70); 2 when a component cannot be built."""
        loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        if self._stop_requested:
            self._stop.set()
        try:
            self.build()
            if self.recorder is not None:
                self.recorder.start()
        except Exception as err:
            _LOG.error("cannot start: %s", err, exc_info=True)
            self.state = "failed"
            return EXIT_CONFIG
        self._started_mono = time.monotonic()
        self.health = SensorHealth(self.drivers, self.config.raw.status.sensor_timeout_s,
                                   self._started_mono)
        signals = self._install_signals(loop) if handle_signals else []
        tasks: dict[asyncio.Task[None], Supervised] = {}
        aux: list[asyncio.Task[Any]] = []
        replay: asyncio.Task[None] | None = None
        code = EXIT_OK
        try:
            self.state = "starting"
            for child in self.children.values():
                tasks[asyncio.create_task(child.run(), name=child.name)] = child
            if self.replay is not None:
                replay = asyncio.create_task(
                    self.replay.run(self.drivers, self.publishers, self._settle), name="replay")
                aux.append(replay)
            await asyncio.sleep(0)  # let every task start before we say so
            self.state = "running"
            self.notifier.ready(summary_line(self.status()))
            aux.append(asyncio.create_task(self._status_loop(), name="status"))
            if self.replay is None:
                aux.append(asyncio.create_task(self._health_loop(), name="health"))
            interval = self.notifier.watchdog_interval_s()
            if interval is not None and self.notifier.enabled:
                aux.append(asyncio.create_task(self._watchdog_loop(interval), name="watchdog"))
            _LOG.info("running: %d sensors, %d sinks, master %s", len(self.drivers),
                      len(self.sinks), self.config.master)
            stop = asyncio.create_task(self._stop.wait(), name="stop")
            aux.append(stop)
            waits = [*tasks, stop, *([replay] if replay is not None else [])]
            done, _ = await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                if task is stop:
                    continue
                if task is replay and not task.cancelled() and task.exception() is None:
                    _LOG.info("replay done; stopping")
                    continue
                code = EXIT_ESCALATION
                why = None if task.cancelled() else task.exception()
                self.escalation = str(why) if why else f"{task.get_name()} stopped"
                _LOG.critical("escalation: %s; stopping everything", self.escalation)
        finally:
            await self._shutdown(tasks, aux, code)
            for sig in signals:
                loop.remove_signal_handler(sig)
        return code

    async def _shutdown(self, tasks: dict[asyncio.Task[None], Supervised],
                        aux: list[asyncio.Task[Any]], code: int) -> None:
        self.state = "stopping"
        self.notifier.stopping()
        everything = [*tasks, *aux]
        for task in everything:
            task.cancel()
        if everything:
            _, pending = await asyncio.wait(everything, timeout=self.stop_timeout_s)
            for task in pending:
                _LOG.warning("%s did not stop within %.1f s", task.get_name(),
                             self.stop_timeout_s)
        for task in everything:
            if task.done() and not task.cancelled():
                task.exception()  # retrieved: it was logged by its supervisor
        if self.scheduler is not None:
            self.scheduler.close()
        if self.recorder is not None:  # finish the file: index and summary, fsynced
            await asyncio.get_running_loop().run_in_executor(None, self.recorder.close)
        self.state = "failed" if code else "stopped"
        if self._writer is not None:  # the last status must not be overtaken by an older one
            with contextlib.suppress(Exception):  # a stuck disk: the write below still tries
                await asyncio.wait_for(self._writer.flush(), self.stop_timeout_s)
            self._writer.close()
            self._writer = None
        self._write(self.status())

    async def _settle(self) -> None:
        """Until the pipeline has taken every master frame published so far (fast replay)."""
        sc = self.scheduler
        pipeline = self.children.get("pipeline")
        while sc is not None:
            c = sc.counters
            if c["frames"] <= c["ticks"] + c["errors"] + c["skipped_as_recorded"] + sc.dropped:
                return
            if pipeline is not None and pipeline.state.value == "failed":
                return
            await asyncio.sleep(0.002)

    # A sensor that has a frame period is missing after this many periods of silence: the
    # first frame that does not come is noticed half a period after it was due.
    STALE_PERIODS = 1.5

    def _timeouts(self) -> dict[str, float]:
        default = self.config.raw.status.sensor_timeout_s
        out = {}
        for name, drv in self.drivers.items():
            period = getattr(drv, "expected_period_s", None)
            out[name] = min(default, self.STALE_PERIODS * period) if period else default
        return out

    def _update_health(self, now: float) -> dict[str, SensorState]:
        assert self.health is not None
        return self.health.update({n: d.last_message_mono for n, d in self.drivers.items()},
                                  now, self._timeouts())

    # A sensor flickering between ok and missing (a loaded box delivers a 10 Hz LiDAR's frame
    # a little late) must not rebuild and write the whole status at every flip: a change is
    # published at once, further ones at most this often (the latest state wins).
    HEALTH_PUBLISH_MIN_S = 0.5

    async def _health_loop(self) -> None:
        """Check sensor silence a few times per frame period; publish a change at once (then
        at most every ``HEALTH_PUBLISH_MIN_S``)."""
        last = -math.inf
        pending = False
        while True:
            timeouts = self._timeouts()
            await asyncio.sleep(max(0.01, min(timeouts.values(), default=1.0) / 4))
            if self.health is None:
                continue
            before = dict(self.health.states)
            now = time.monotonic()
            pending = self._update_health(now) != before or pending
            if pending and now - last >= self.HEALTH_PUBLISH_MIN_S:
                status = self.status()
                self.notifier.status(summary_line(status))
                self._write(status)
                last, pending = now, False

    async def _status_loop(self) -> None:
        interval = self.config.raw.status.interval_s
        while True:
            try:
                status = self.status()
                self.notifier.status(summary_line(status))
                self._write(status)
            except Exception:
                _LOG.exception("status refresh failed")
            await asyncio.sleep(interval)

    async def _watchdog_loop(self, interval_s: float) -> None:
        held = False
        while True:
            assert self.scheduler is not None
            if self.scheduler.stalled(interval_s):
                if not held:
                    _LOG.error("pipeline stalled for over %.1f s: watchdog pings withheld",
                               interval_s)
                held = True
                self.counters["watchdog_withheld"] += 1
            else:
                if held:
                    _LOG.warning("pipeline progressing again: watchdog pings resume")
                held = False
                self.notifier.watchdog()
                self.counters["watchdog_pings"] += 1
            await asyncio.sleep(interval_s / 2)

    def _write(self, status: dict[str, Any]) -> None:
        """The status file, written on the status writer's thread while the loop runs."""
        path = self.config.raw.status.file
        if path is None:
            return
        if self.state in ("running", "starting"):
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                loop = None
            if loop is not None:
                if self._writer is None:
                    self._writer = StatusWriter(path)
                self._writer.submit(status)
                return
        try:
            write_status_file(path, status)
            self._status_write_failed = False
        except OSError as err:
            if not self._status_write_failed:
                _LOG.warning("cannot write status file %s: %s", path, err)
            self._status_write_failed = True

    # -- status ------------------------------------------------------------------------------

    def _strategy_status(self) -> dict[str, Any]:
        """The strategy, its levels and what each needs, what cannot run and why, and the
        strategy's own counters (``status()``, when it has one)."""
        st = self.strategy
        if st is None:
            return {}
        out: dict[str, Any] = {
            "name": self.config.strategy.name,
            "level": self.scheduler.ran_level if self.scheduler is not None else None,
            "levels": [{"name": lv.name, "needs": sorted(lv.needs)}
                       for lv in getattr(st, "levels", ())],
            "unavailable": dict(getattr(st, "unavailable", {})),
            "problems": dict(getattr(getattr(st, "spec", None), "problems", {}) or {})}
        own = getattr(st, "status", None)
        if callable(own):
            try:
                out.update(own())
            except Exception as exc:  # a plugin's status must not break ours
                out["status_error"] = repr(exc)
        return out

    def status(self) -> dict[str, Any]:
        """A JSON-ready snapshot of everything (see edge.status for the layout)."""
        now = time.monotonic()
        states = {}
        if self.health is not None:
            states = self._update_health(now)
        sensors: dict[str, Any] = {}
        for name, drv in self.drivers.items():
            try:
                info = drv.status()
            except Exception as exc:  # a plugin's status must not break ours
                info = {"status_error": repr(exc)}
            age = self.health.ages.get(name) if self.health else None
            sensors[name] = {
                "state": states[name].value if name in states else "starting",
                "age_s": None if age is None else round(age, 3),
                "messages": self._messages[name],
                "dropouts": self.health.dropouts.get(name, 0) if self.health else 0, **info}
            child = self.children.get(f"sensor:{name}")
            if child is not None:
                sensors[name]["supervisor"] = child.snapshot()
        utc = self.utc_now()
        targets = report_targets(self.last_report, utc, *self.risk_limits())
        sinks = {name: {"sink": sink.spec.sink, "counters": dict(sink.counters),
                        "reports": ch.put_count, "dropped": ch.dropped,
                        "supervisor": self.children[f"sink:{name}"].snapshot()}
                 for name, (sink, ch) in self.sinks.items()}
        pipeline: dict[str, Any] = {}
        if self.scheduler is not None:
            pipeline = {"supervisor": self.children["pipeline"].snapshot(),
                        "scheduler": self.scheduler.snapshot(),
                        "strategy": self._strategy_status()}
        return {
            "state": self.state,
            "time_utc_ns": utc,
            "uptime_s": round(now - self._started_mono, 3),
            "master": self.config.master,
            "sensors": sensors,
            "missing": self.health.missing() if self.health else [],
            "pipeline": pipeline,
            "sinks": sinks,
            "nav": self._nav_status(),
            "clock": self.clock.status() if self.clock is not None else {"state": "replay"},
            "targets": targets,
            "risk": [t["id"] for t in targets if t["risk"]],
            "escalation": self.escalation,
            "counters": dict(self.counters),
            **({"recording": self.recorder.status()} if self.recorder is not None else {}),
            **({"replay": self.replay.status()} if self.replay is not None else {}),
            "notify": {"enabled": self.notifier.enabled, "sent": self.notifier.sent,
                       "failed": self.notifier.failed},
        }

    def _nav_status(self) -> dict[str, Any]:
        """The nav state now: mode ("dead reckoning"), its bound, the last fix's age, which
        sensor feeds each quantity, and the state itself."""
        out: dict[str, Any] = {"source": self._nav_source}
        try:
            now = self.nav.now_ns() if callable(getattr(self.nav, "now_ns", None)) else None
            if now is not None:
                state = self.nav.at(now)
            else:
                latest = getattr(self.nav, "latest", None)
                state = latest() if callable(latest) else None
            if dataclasses.is_dataclass(state) and not isinstance(state, type):
                out.update(dataclasses.asdict(state))
            if callable(getattr(self.nav, "status", None)):
                out.update(self.nav.status(now))
                out["source"] = out.get("position", self._nav_source)
        except Exception as exc:  # the status must not break on a nav plugin
            out["status_error"] = repr(exc)
        return out


def run_daemon(config: Config, registry: Registry, **kwargs: Any) -> int:
    """Run the daemon in a fresh event loop with SIGTERM/SIGINT handled (``edge run``)."""
    daemon = Daemon(config, registry, **kwargs)
    try:
        return asyncio.run(daemon.run(handle_signals=True))
    except KeyboardInterrupt:  # before the handlers were installed
        return EXIT_INTERRUPTED
