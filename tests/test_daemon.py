"""The daemon with fake drivers, sinks and pipeline, registered through a real plugin Catalog.

systemd is played by a bound abstract datagram socket (the fake NOTIFY_SOCKET). Waits are
on conditions with generous limits; nothing asserts how long anything took.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict

from edge.config import Config, SensorSpec, SinkSpec, validate_config
from edge.daemon import EXIT_CONFIG, EXIT_ESCALATION, EXIT_OK, Daemon
from edge.driver import Driver, Publish
from edge.errors import DriverError
from edge.hookspecs import hookimpl
from edge.messages import (
    Attitude,
    Bundle,
    GnssFix,
    ImageFrame,
    NavState,
    PointCloud,
    Target,
    TargetReport,
)
from edge.plugins import build_registry
from edge.sdnotify import Notifier
from edge.sink import Sink
from edge.strategy import StageClock, Strategy


class LidarOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    ROLE: ClassVar[str] = "lidar"
    period_s: float = 0.01
    crash_after: int | None = None  # publish this many frames per start, then fail
    explode: bool = False  # the factory raises


class GnssOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    ROLE: ClassVar[str] = "gnss"
    period_s: float = 0.02


class CameraOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    ROLE: ClassVar[str] = "camera"
    period_s: float = 0.005
    stereo: bool = False


class FakeDriver(Driver):
    def __init__(self, spec: SensorSpec) -> None:
        super().__init__(spec)
        self.paused = False
        self.starts = 0
        self.closed = 0  # finally blocks run (sockets closed)

    def message(self) -> Any:
        n = 8
        t = time.time_ns()
        return PointCloud(self.name, t, np.ones((n, 3), np.float32), np.full(n, t, np.int64),
                          np.zeros(n, np.float32), np.zeros(n, np.uint16), np.zeros(n, np.uint8))

    async def run(self, publish: Publish) -> None:
        self.starts += 1
        opts: Any = self.spec.options
        sent = 0
        try:
            while True:
                if getattr(opts, "crash_after", None) is not None and sent >= opts.crash_after:
                    raise DriverError("cable cut")
                if not self.paused:
                    publish(self.message())
                    sent += 1
                await asyncio.sleep(opts.period_s)
        finally:
            self.closed += 1


class FakeGnss(FakeDriver):
    """Alternates position fixes and headings."""

    sent = 0

    def message(self) -> Any:
        self.sent += 1
        t = time.time_ns()
        return Attitude(self.name, t, 0.5) if self.sent % 2 == 0 else GnssFix(self.name, t, 59.9,
                                                                             10.7)


class FakeCamera(FakeDriver):
    """Images stamped now; a stereo camera sends its two sides with one frame id."""

    sent = 0

    def message(self) -> Any:
        raise NotImplementedError  # run() below publishes images itself

    async def run(self, publish: Publish) -> None:
        opts: Any = self.spec.options
        while True:
            self.sent += 1
            t = time.time_ns()
            img = np.zeros((4, 6, 3), np.uint8)
            sides = ("/left", "/right") if opts.stereo else ("",)
            for side in sides:
                publish(ImageFrame(self.name + side, t, img, "bgr8", frame_id=self.sent))
            await asyncio.sleep(opts.period_s)


class FakeSink(Sink):
    def __init__(self, spec: SinkSpec) -> None:
        super().__init__(spec)
        self.closed = 0

    async def run(self, reports: Any) -> None:
        try:
            while True:
                await reports.get()
                self.counters["sent"] += 1
        finally:
            self.closed += 1


class FakeStrategy(Strategy):
    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Any]:
        return []


class Plugin:
    """Hook implementations; keeps every object its factories built, for the assertions."""

    def __init__(self) -> None:
        self.drivers: dict[str, FakeDriver] = {}
        self.sinks: list[FakeSink] = []

    def _driver(self, cls: type[FakeDriver]) -> Callable[[SensorSpec], FakeDriver]:
        def factory(spec: SensorSpec) -> FakeDriver:
            if getattr(spec.options, "explode", False):
                raise RuntimeError("factory bug")
            self.drivers[spec.name] = d = cls(spec)
            return d
        return factory

    def _sink(self, spec: SinkSpec) -> FakeSink:
        s = FakeSink(spec)
        self.sinks.append(s)
        return s

    @hookimpl
    def edge_register_drivers(self, catalog: Any) -> None:
        catalog.add("fake_lidar", self._driver(FakeDriver), options=LidarOptions)
        catalog.add("fake_gnss", self._driver(FakeGnss), options=GnssOptions)
        catalog.add("fake_camera", self._driver(FakeCamera), options=CameraOptions)

    @hookimpl
    def edge_register_sinks(self, catalog: Any) -> None:
        catalog.add("fake_sink", self._sink)

    @hookimpl
    def edge_register_strategies(self, catalog: Any) -> None:
        catalog.add("fake", FakeStrategy)


class FakePipeline:
    quality_levels = ("full", "coarse")

    def __init__(self) -> None:
        self.bundles: list[Bundle] = []
        self.hold = threading.Event()  # while set, the next tick blocks until released
        self.release = threading.Event()
        self.blocked = threading.Event()

    def run_tick(self, bundle: Bundle, quality: int, clock: StageClock) -> TargetReport:
        self.bundles.append(bundle)
        if self.hold.is_set():
            self.blocked.set()
            self.release.wait(10)
        target = Target(7, 7, bundle.t_ns, 59.91, 10.71, 120.0, 0.3, status="T")
        return TargetReport(bundle.t_ns, bundle.nav, (target,))


class FakeNav:
    def __init__(self, antenna: np.ndarray) -> None:
        self.antenna = antenna
        self.pushed: list[Any] = []

    def push(self, msg: Any) -> bool:
        self.pushed.append(msg)
        return True

    def at(self, t_ns: int) -> NavState | None:
        return NavState(t_ns, 59.9, 10.7, 0.0, 0.5) if self.pushed else None

    def latest(self) -> NavState | None:
        return self.at(0)


class NotifySocket:
    """A fake systemd: a bound abstract datagram socket collecting every notification."""

    def __init__(self) -> None:
        self.name = f"edge-daemon-test-{uuid.uuid4().hex}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name)
        self.sock.setblocking(False)
        self.messages: list[str] = []

    @property
    def address(self) -> str:
        return "@" + self.name

    async def collect(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            self.messages.append((await loop.sock_recv(self.sock, 65536)).decode())

    def drain(self) -> list[str]:
        while True:
            try:
                self.messages.append(self.sock.recv(65536).decode())
            except BlockingIOError:
                return self.messages

    def count(self, prefix: str) -> int:
        return sum(m.startswith(prefix) for m in self.messages)


@pytest.fixture
def notify():
    ns = NotifySocket()
    yield ns
    ns.sock.close()


@pytest.fixture
def plugin() -> Plugin:
    return Plugin()


def make_config(plugin: Plugin, tmp_path: Path, sensors: dict[str, Any] | None = None,
                builtins: tuple[str, ...] = (), **sections: Any) -> Config:
    registry = build_registry(extra_plugins=[plugin], load_entry_points=False,
                              builtins=builtins)
    data = {
        "sensors": sensors or {"lidar": {"driver": "fake_lidar"}},
        "fusion": {"strategy": "fake", "master": "lidar"},
        "outputs": [{"sink": "fake_sink"}],
        "supervisor": {"backoff_initial_s": 0.01, "backoff_max_s": 0.04,
                       "max_restarts": 1000, "restart_window_s": 60},
        "status": {"file": str(tmp_path / "status.json"), "interval_s": 0.05,
                   "sensor_timeout_s": 0.3},
    }
    data.update(sections)
    cfg = validate_config(data, registry)
    cfg.__dict__["_registry"] = registry  # keep it with the config for make_daemon
    return cfg


def make_daemon(cfg: Config, build: bool = True, **kw: Any) -> Daemon:
    kw.setdefault("pipeline", FakePipeline())
    kw.setdefault("notifier", Notifier(env={}))
    daemon = Daemon(cfg, cfg.__dict__["_registry"], **kw)
    if build:
        daemon.build()  # run() builds too; doing it first lets the tests look at the parts
    return daemon


async def until(pred: Callable[[], bool], limit_s: float = 10.0) -> None:
    deadline = time.monotonic() + limit_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        await asyncio.sleep(0.01)


def read_status(tmp_path: Path) -> dict[str, Any]:
    return json.loads((tmp_path / "status.json").read_text())


TWO_LIDARS = {"lidar": {"driver": "fake_lidar"},
              "bad": {"driver": "fake_lidar", "crash_after": 1}}


def test_crashing_driver_restarts_with_backoff_while_others_keep_publishing(plugin, tmp_path):
    cfg = make_config(plugin, tmp_path, TWO_LIDARS)
    daemon = make_daemon(cfg)

    async def main() -> int:
        run = asyncio.create_task(daemon.run())
        await until(lambda: daemon.children["sensor:bad"].restarts >= 3)
        ticks = daemon.scheduler.counters["ticks"]  # type: ignore[union-attr]
        await until(lambda: daemon.scheduler.counters["ticks"] > ticks + 5)  # type: ignore[union-attr]
        daemon.request_shutdown()
        return await run

    assert asyncio.run(main()) == EXIT_OK
    good, bad = plugin.drivers["lidar"], plugin.drivers["bad"]
    assert good.starts == 1
    assert good.closed == 1
    assert bad.starts >= 4
    assert bad.closed == bad.starts
    st = read_status(tmp_path)
    assert st["state"] == "stopped"
    assert st["sensors"]["bad"]["supervisor"]["restarts"] >= 3
    assert st["sensors"]["bad"]["supervisor"]["last_error"] == "DriverError: cable cut"
    assert st["sensors"]["lidar"]["supervisor"]["restarts"] == 0
    assert plugin.sinks[0].counters["sent"] > 0
    assert plugin.sinks[0].closed == 1


def test_escalation_stops_everything_and_returns_nonzero(plugin, tmp_path, notify):
    cfg = make_config(plugin, tmp_path, TWO_LIDARS,
                      supervisor={"backoff_initial_s": 0.01, "max_restarts": 2,
                                  "restart_window_s": 60})
    daemon = make_daemon(cfg, notifier=Notifier(env={"NOTIFY_SOCKET": notify.address}))
    assert asyncio.run(asyncio.wait_for(daemon.run(), 20)) == EXIT_ESCALATION
    assert plugin.drivers["bad"].starts == 3
    assert plugin.drivers["lidar"].closed == 1  # the healthy sibling was cancelled
    st = read_status(tmp_path)
    assert st["state"] == "failed"
    assert "sensor:bad" in st["escalation"]
    assert st["sensors"]["bad"]["supervisor"]["state"] == "failed"
    assert notify.drain()[-1] == "STOPPING=1"


def test_sigterm_shuts_down_cleanly(plugin, tmp_path, notify):
    cfg = make_config(plugin, tmp_path)
    daemon = make_daemon(cfg, notifier=Notifier(env={"NOTIFY_SOCKET": notify.address}))

    async def main() -> int:
        collector = asyncio.create_task(notify.collect())
        run = asyncio.create_task(daemon.run(handle_signals=True))
        await until(lambda: notify.count("READY=1") == 1)
        await until(lambda: daemon.scheduler.counters["ticks"] > 3)  # type: ignore[union-attr]
        os.kill(os.getpid(), signal.SIGTERM)
        code = await asyncio.wait_for(run, 10)
        collector.cancel()
        return code

    assert asyncio.run(main()) == EXIT_OK
    msgs = notify.drain()
    assert msgs[0].startswith("READY=1\nSTATUS=ticks ")
    assert msgs[-1] == "STOPPING=1"
    assert plugin.drivers["lidar"].closed == 1
    assert plugin.sinks[0].closed == 1
    st = read_status(tmp_path)
    assert st["state"] == "stopped"
    assert st["pipeline"]["scheduler"]["ticks"] > 3
    assert st["targets"][0]["id"] == 7


def test_notify_sequence_and_watchdog_follows_pipeline_progress(plugin, tmp_path, notify):
    cfg = make_config(plugin, tmp_path)
    pipe = FakePipeline()
    env = {"NOTIFY_SOCKET": notify.address, "WATCHDOG_USEC": "200000"}  # pings every 0.1 s
    daemon = make_daemon(cfg, pipeline=pipe, notifier=Notifier(env=env))

    async def main() -> int:
        collector = asyncio.create_task(notify.collect())
        run = asyncio.create_task(daemon.run())
        await until(lambda: notify.count("WATCHDOG=1") >= 3)
        pipe.hold.set()  # the next tick wedges in the worker thread
        await until(pipe.blocked.is_set)
        wedged = time.monotonic()
        await until(lambda: time.monotonic() > wedged + 0.3)  # past the 0.2 s interval
        pings = notify.count("WATCHDOG=1")
        withheld = daemon.counters["watchdog_withheld"]
        await until(lambda: daemon.counters["watchdog_withheld"] >= withheld + 3)
        assert notify.count("WATCHDOG=1") == pings  # no ping while wedged
        pipe.hold.clear()
        pipe.release.set()
        await until(lambda: notify.count("WATCHDOG=1") > pings)  # progress again: pings resume
        daemon.request_shutdown()
        code = await run
        collector.cancel()
        return code

    assert asyncio.run(main()) == EXIT_OK
    msgs = notify.drain()
    assert msgs[0].startswith("READY=1")
    assert msgs[-1] == "STOPPING=1"
    assert msgs.count("STOPPING=1") == 1
    statuses = [m for m in msgs if m.startswith("STATUS=")]
    assert statuses
    assert all("\n" not in m for m in statuses)
    assert any("lidar ok" in m and "missing: none" in m and "q=full" in m for m in statuses)
    assert set(msgs[1:-1]) <= {"WATCHDOG=1"} | set(statuses)


def test_silent_sensor_is_reported_missing_and_recovers(plugin, tmp_path, notify):
    cfg = make_config(plugin, tmp_path, {"lidar": {"driver": "fake_lidar"},
                                         "gnss": {"driver": "fake_gnss"}})
    pipe = FakePipeline()
    daemon = make_daemon(cfg, pipeline=pipe,
                         notifier=Notifier(env={"NOTIFY_SOCKET": notify.address}))

    def state() -> str:
        return str(daemon.status()["sensors"]["gnss"]["state"])

    async def main() -> int:
        collector = asyncio.create_task(notify.collect())
        run = asyncio.create_task(daemon.run())
        await until(lambda: state() == "ok")
        plugin.drivers["gnss"].paused = True
        await until(lambda: state() == "missing")
        assert daemon.status()["missing"] == ["gnss"]
        await until(lambda: any("gnss missing, missing: gnss" in m for m in notify.messages))
        await until(lambda: bool(pipe.bundles) and pipe.bundles[-1].missing == ("gnss",))
        plugin.drivers["gnss"].paused = False
        await until(lambda: state() == "ok")
        assert daemon.status()["missing"] == []
        await until(lambda: "gnss ok, missing: none" in notify.messages[-1])
        daemon.request_shutdown()
        code = await run
        collector.cancel()
        return code

    assert asyncio.run(main()) == EXIT_OK
    assert plugin.drivers["gnss"].starts == 1  # a silent sensor is reported, not killed


def test_messages_are_routed_to_bundles_nav_and_sinks(plugin, tmp_path):
    sensors = {"lidar": {"driver": "fake_lidar"}, "lidar2": {"driver": "fake_lidar"},
               "gnss": {"driver": "fake_gnss", "mount": {"x": -1.0, "z": -3.2}}}
    cfg = make_config(plugin, tmp_path, sensors,
                      outputs=[{"sink": "fake_sink"}, {"sink": "fake_sink"}])
    pipe = FakePipeline()
    navs: list[FakeNav] = []
    hooked: list[TargetReport] = []

    def nav_factory(antenna: np.ndarray) -> FakeNav:
        navs.append(FakeNav(antenna))
        return navs[-1]

    daemon = make_daemon(cfg, pipeline=pipe, nav_factory=nav_factory, on_report=hooked.append)

    async def main() -> int:
        run = asyncio.create_task(daemon.run())
        await until(lambda: any("lidar2" in b.clouds and b.nav is not None
                                for b in pipe.bundles))
        await until(lambda: all(s.counters["sent"] > 0 for s in plugin.sinks))
        await until(lambda: len({type(m) for m in navs[-1].pushed}) == 2)
        daemon.request_shutdown()
        return await run

    assert asyncio.run(main()) == EXIT_OK
    assert len(navs) == 1
    assert navs[0].antenna.tolist() == [-1.0, 0.0, -3.2]
    kinds = {type(m) for m in navs[0].pushed}
    assert kinds == {GnssFix, Attitude}
    assert all(m.sensor == "gnss" for m in navs[0].pushed)
    assert all(set(b.clouds) <= {"lidar", "lidar2"} and "lidar" in b.clouds
               for b in pipe.bundles)
    assert hooked
    assert hooked[-1].targets[0].track_id == 7
    st = daemon.status()
    assert st["nav"]["source"] == "gnss"
    assert st["nav"]["lat_deg"] == 59.9
    assert sorted(st["sinks"]) == ["fake_sink#0", "fake_sink#1"]
    # the status shows each target as it is now: range and bearing from where the own ship
    # is (the fake nav's fix), the age of the measurement under it, CPA/TCPA and risk
    from edge.geo import range_bearing

    rng, brg = range_bearing(59.9, 10.7, 59.91, 10.71)
    tgt = st["targets"][0]
    assert tgt["bearing_deg"] == pytest.approx(math.degrees(brg), abs=0.01)
    assert tgt["range_m"] == pytest.approx(rng, abs=0.01)
    assert tgt["age_s"] >= 0.0
    assert tgt["status"] == "T"
    assert tgt["cpa_m"] == pytest.approx(rng, abs=0.1)  # neither moves: the CPA is now
    assert tgt["tcpa_s"] == 0.0
    assert tgt["risk"] is False
    assert {"sigma_pos_m", "sigma_vel_mps", "mmsi", "name", "ais"} <= tgt.keys()
    assert st["risk"] == []


def test_camera_images_reach_the_bundles_beside_the_lidar_frame(plugin, tmp_path):
    sensors = {"lidar": {"driver": "fake_lidar", "period_s": 0.05},
               "eo": {"driver": "fake_camera"},
               "stereo": {"driver": "fake_camera", "stereo": True},
               "thermal": {"driver": "fake_camera", "period_s": 3600.0}}  # one image, then none
    cfg = make_config(plugin, tmp_path, sensors)
    pipe = FakePipeline()
    daemon = make_daemon(cfg, pipeline=pipe)

    async def main() -> int:
        run = asyncio.create_task(daemon.run())
        await until(lambda: len(pipe.bundles) >= 5)
        daemon.request_shutdown()
        return await run

    assert asyncio.run(main()) == EXIT_OK
    late = pipe.bundles[-1]
    assert {"eo", "stereo/left", "stereo/right"} <= set(late.images)
    assert late.images["stereo/left"].frame_id == late.images["stereo/right"].frame_id
    assert all(abs(f.t_ns - late.t_ns) <= 150_000_000 for f in late.images.values())
    assert "thermal" in late.missing
    assert "eo" not in late.missing
    assert daemon.counters["unrouted"] == 0


def test_unplugged_and_dead_cameras_are_retried_while_the_lidar_carries_on(plugin, tmp_path):
    """The real camera driver: a V4L2 device that is not there and an HTTP camera nobody
    answers. Each is restarted with backoff, its error in the status; ticks go on."""
    with socket.socket() as s:  # a loopback port with nothing listening
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
    sensors = {"lidar": {"driver": "fake_lidar"},
               "usb": {"driver": "camera", "device": "/dev/video-unplugged"},
               "net": {"driver": "camera", "url": f"http://127.0.0.1:{dead}/stream"}}
    cfg = make_config(plugin, tmp_path, sensors, builtins=("drivers.camera",))
    daemon = make_daemon(cfg)

    async def main() -> int:
        run = asyncio.create_task(daemon.run())
        await until(lambda: min(daemon.children[f"sensor:{n}"].restarts for n in ("usb", "net"))
                    >= 2)
        ticks = daemon.scheduler.counters["ticks"]  # type: ignore[union-attr]
        await until(lambda: daemon.scheduler.counters["ticks"] > ticks + 5)  # type: ignore[union-attr]
        daemon.request_shutdown()
        return await run

    assert asyncio.run(main()) == EXIT_OK
    st = read_status(tmp_path)
    usb, net = st["sensors"]["usb"]["supervisor"], st["sensors"]["net"]["supervisor"]
    assert "/dev/video-unplugged does not exist" in usb["last_error"]
    assert "cannot open stream" in net["last_error"]
    assert st["sensors"]["lidar"]["supervisor"]["restarts"] == 0


def test_a_component_that_cannot_be_built_is_a_config_exit(plugin, tmp_path):
    cfg = make_config(plugin, tmp_path, {"lidar": {"driver": "fake_lidar", "explode": True}})
    assert asyncio.run(make_daemon(cfg, build=False).run()) == EXIT_CONFIG


def test_real_pipeline_and_nav_history(tmp_path):
    """No injected parts: the lidar strategy, edge.pipeline.Pipeline and edge.navstate."""
    plugin = Plugin()
    registry = build_registry(extra_plugins=[plugin], load_entry_points=False,
                              builtins=("plugins.strategies.lidar",))
    cfg = validate_config({
        "sensors": {"lidar": {"driver": "fake_lidar"}, "gnss": {"driver": "fake_gnss"}},
        "fusion": {"strategy": "lidar", "master": "lidar"},
        "status": {"file": str(tmp_path / "status.json"), "interval_s": 0.05},
    }, registry)
    daemon = Daemon(cfg, registry, notifier=Notifier(env={}))
    daemon.build()

    async def main() -> int:
        run = asyncio.create_task(daemon.run())
        await until(lambda: daemon.scheduler.counters["ticks"] >= 5  # type: ignore[union-attr]
                    and daemon.status()["nav"].get("lat_deg") is not None)
        daemon.request_shutdown()
        return await run

    assert asyncio.run(main()) == EXIT_OK
    st = read_status(tmp_path)
    assert st["pipeline"]["scheduler"]["errors"] == 0
    assert st["pipeline"]["scheduler"]["levels"] == ["full", "coarse"]
    assert st["nav"]["source"] == "gnss"
    assert st["nav"]["lat_deg"] == pytest.approx(59.9)


class ReceiverOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    ROLE: ClassVar[str] = "gnss"
    lat: float = 59.9
    quality: int = 1


class FakeReceiver(FakeDriver):
    """Fixes at its own latitude and quality, with satellites and HDOP."""

    def message(self) -> Any:
        opts: Any = self.spec.options
        return GnssFix(self.name, time.time_ns(), opts.lat, 10.7, quality=opts.quality,
                       num_sats=17, hdop=0.7)


class ReceiverPlugin(Plugin):
    @hookimpl
    def edge_register_drivers(self, catalog: Any) -> None:
        super().edge_register_drivers(catalog)
        catalog.add("fake_receiver", self._driver(FakeReceiver), options=ReceiverOptions)


def test_every_receiver_feeds_the_nav_state_and_the_preferred_one_wins(tmp_path):
    """Two receivers: the configured one places the bundles while it is heard; silenced, the
    other takes over at once (no restart, no fixes ignored), and the status names it."""
    plugin = ReceiverPlugin()
    sensors = {"lidar": {"driver": "fake_lidar"},
               "backup": {"driver": "fake_receiver", "lat": 59.8},
               "rtk": {"driver": "fake_receiver", "lat": 59.9, "quality": 4}}
    cfg = make_config(plugin, tmp_path, sensors, nav={"position": ["rtk"], "stale_s": 0.2})
    pipe = FakePipeline()
    daemon = make_daemon(cfg, pipeline=pipe)

    def placed_by(sensor: str) -> bool:
        b = pipe.bundles[-1] if pipe.bundles else None
        return b is not None and b.nav is not None and b.nav.fix is not None \
            and b.nav.fix.sensor == sensor

    async def main() -> int:
        run = asyncio.create_task(daemon.run())
        await until(lambda: placed_by("rtk"))
        assert pipe.bundles[-1].nav.fix.quality == 4  # type: ignore[union-attr]
        assert daemon.status()["nav"]["source"] == "rtk"
        plugin.drivers["rtk"].paused = True
        await until(lambda: placed_by("backup"))
        assert pipe.bundles[-1].nav.lat_deg == pytest.approx(59.8)  # type: ignore[union-attr]
        assert daemon.status()["nav"]["position"] == "backup"
        plugin.drivers["rtk"].paused = False
        await until(lambda: placed_by("rtk"))
        daemon.request_shutdown()
        return await run

    assert asyncio.run(main()) == EXIT_OK
    assert "fixes_ignored" not in daemon.counters
    st = read_status(tmp_path)
    assert st["nav"]["attitude_note"] == "no attitude source: roll and pitch assumed 0"
    assert st["nav"]["mode"] in ("gnss", "dead reckoning")


def test_summary_line_says_dead_reckoning_and_no_attitude():
    from edge.status import summary_line

    st = {"state": "running", "nav": {"mode": "dead reckoning", "position_error_m": 6.3,
                                      "attitude_note": "no attitude source: ..."}}
    assert summary_line(st).endswith("q=?, dead reckoning +-6.3 m, no attitude")
    assert "dead reckoning" not in summary_line({"nav": {"mode": "gnss"}})


def test_summary_line_says_the_clock_models_state():
    from edge.status import summary_line

    locked = {"clock": {"state": "locked", "error_bound_us": 3.2}}
    assert summary_line(locked).endswith("clock locked +-3 us")
    assert summary_line({"clock": {"state": "unlocked"}}).endswith("clock unlocked")
    assert "clock" not in summary_line({"clock": {"state": "replay"}})
