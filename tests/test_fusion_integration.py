"""Fusion end to end through the real drivers on loopback: the harbour's simulators run in
this process (so one device can be powered down and up mid-run), the daemon (``edge run``)
in its own, as on the boat; its NMEA feed is captured as a plotter hears it and scored both
ways in time against the simulator's truth (plugins/tools/feed_score.py), and the level each
tick ran is read from the daemon's status.

- each strategy (lidar, late, mid) puts the harbour's targets on the feed, at its own level;
- the camera lost mid-run drops ``late`` to ``lidar`` and the LiDAR's targets continue; the
  camera back restores ``late``;
- the LiDAR lost leaves camera-only targets (TTM/TLL names ``CAM...``) on the feed;
- and the daemon never restarts its pipeline through any of it.
"""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
import yaml

from edge.config import read_yaml
from edge.plugins import build_registry
from plugins.tools.feed_score import DAY_NS, footprint_distance, load_truth, parse_feed, score
from simulators.demo import DEMO_CONFIG, DEMO_SCENARIO, ROOT, absolute_calibrations, with_strategy
from simulators.runner import Simulation, parse_scenario
from tests.conftest import free_udp_port

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[1]
NS = 1_000_000_000


class Boat:
    """The harbour's simulators in a thread of this process, the daemon in its own; the
    stereo pair and the thermal camera only for the strategies that read them (mid, early)."""

    def __init__(self, tmp: Path, strategy: str) -> None:
        self.tmp = tmp
        self.stereo = strategy == "mid"
        self.thermal = strategy == "early"
        lidar, gps, gnss, nmea, mav = (free_udp_port() for _ in range(5))
        # free numbers for the cameras' HTTP
        cam, st, th = free_udp_port(), free_udp_port(), free_udp_port()
        scen = read_yaml(DEMO_SCENARIO)
        # the autopilot's attitude levels the camera-only ranges (without it they are dropped
        # past ~30 m: a degree of pitch is tens of metres at 100 m)
        keep = {"lidar_bow", "gnss", "camera_bow", "autopilot"} | \
            ({"stereo_bow"} if self.stereo else set()) | \
            ({"thermal_bow"} if self.thermal else set())
        scen["devices"] = [d for d in scen["devices"] if d["name"] in keep]
        for d in scen["devices"]:
            d.update({"lidar_bow": {"target": f"127.0.0.1:{lidar}",
                                    "gps_target": f"127.0.0.1:{gps}"},
                      "gnss": {"target": f"127.0.0.1:{gnss}"},
                      "autopilot": {"target": f"127.0.0.1:{mav}"},
                      "camera_bow": {"listen": f"127.0.0.1:{cam}"},
                      "thermal_bow": {"listen": f"127.0.0.1:{th}"},
                      # 5 Hz, not 10: a 2-core box renders the pair and runs the daemon
                      "stereo_bow": {"listen": f"127.0.0.1:{st}", "fps": 5}}[d["name"]])
        cfg = read_yaml(DEMO_CONFIG)
        absolute_calibrations(cfg, ROOT)
        registry = build_registry()
        cfg = with_strategy(cfg, strategy, registry.strategies.names())
        sensors = cfg["sensors"]
        sensors["autopilot"]["listen"] = f"127.0.0.1:{mav}"
        if not self.stereo:
            sensors.pop("stereo_bow")
        else:
            sensors["stereo_bow"].update(url=f"http://127.0.0.1:{st}/stream", fps=5,
                                         trigger={"rate_hz": 5, "latency_ms": 30,
                                                  "max_error_ms": 80})
        if not self.thermal:
            sensors.pop("thermal_bow")
        else:
            sensors["thermal_bow"]["url"] = f"http://127.0.0.1:{th}/stream"
        sensors["lidar_bow"].update(listen=f"127.0.0.1:{lidar}", gps_listen=f"127.0.0.1:{gps}")
        sensors["gnss"]["listen"] = f"127.0.0.1:{gnss}"
        sensors["camera_bow"]["url"] = f"http://127.0.0.1:{cam}/stream"
        sensors.pop("ais", None)  # no AIS transponder here (tests/test_ais_integration.py):
        # a silent receiver bound to the demo's fixed port 10113
        cfg["outputs"][0].update(target=f"127.0.0.1:{nmea}", target_rate_hz=2.0,
                                 own_ship_rate_hz=2.0)
        self.status_file = tmp / "status.json"
        cfg["status"] = {"file": str(self.status_file), "interval_s": 0.25,
                         "sensor_timeout_s": 0.5}
        cfg["supervisor"] = {"backoff_max_s": 2.0}  # a camera back is read again soon
        # the levels here are the sensors' doing: a loaded 2-core box running the simulators
        # too must not step the budget down (tests/test_scheduler.py covers that)
        cfg["fusion"]["budget_ms"] = 5000.0
        self.config = tmp / "edge.yaml"
        self.config.write_text(yaml.safe_dump(cfg))
        self.truth = tmp / "truth.jsonl"
        self.feed = tmp / "feed.nmea"
        self.sim = Simulation(parse_scenario(scen), registry.simulators)
        self.loop = asyncio.new_event_loop()
        self._stop = asyncio.Event()
        self._thread = threading.Thread(target=self._run_sim, daemon=True)
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.bind(("127.0.0.1", nmea))
        self.rx.settimeout(0.1)
        self._feed = self.feed.open("w")
        self.levels: list[tuple[int, str | None]] = []  # (host ns, level in the status)
        self.daemon: subprocess.Popen[bytes] | None = None

    def _run_sim(self) -> None:
        self.loop.run_until_complete(self.sim.run(self._stop, truth_path=self.truth))

    def start(self) -> None:
        self._thread.start()
        log = (self.tmp / "daemon.log").open("ab")
        self.daemon = subprocess.Popen(
            [sys.executable, "-m", "edge.cli", "--log-level", "INFO", "run", "-c",
             str(self.config)], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)

    def on_sim(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` (a coroutine function or a plain one) on the simulator's loop."""
        async def call() -> Any:
            out = fn(*args)
            return await out if asyncio.iscoroutine(out) else out
        return asyncio.run_coroutine_threadsafe(call(), self.loop).result(timeout=10)

    def status(self) -> dict[str, Any]:
        try:
            return json.loads(self.status_file.read_text())
        except (OSError, ValueError):
            return {}

    @staticmethod
    def level(st: dict[str, Any]) -> str | None:
        return st.get("pipeline", {}).get("strategy", {}).get("level")

    def run_until(self, pred: Any, timeout: float, at_least: float = 0.0) -> dict[str, Any]:
        """Capture the feed and the levels until ``pred(status)`` holds (after ``at_least``
        seconds); AssertionError after ``timeout``."""
        t0 = time.monotonic()
        next_status, st = 0.0, {}
        while True:
            try:
                data = self.rx.recv(65535)
                rx = time.time_ns()
                for line in data.decode("ascii", "replace").splitlines():
                    if line.strip():
                        self._feed.write(f"{rx} {line.strip()}\n")
            except TimeoutError:
                pass
            now = time.monotonic()
            if now >= next_status:
                next_status = now + 0.25
                st = self.status()
                self.levels.append((time.time_ns(), self.level(st)))
                if now - t0 >= at_least and st and pred(st):
                    self._feed.flush()
                    return st
            assert self.daemon is not None
            assert self.daemon.poll() is None, self.logs()
            if now - t0 > timeout:
                raise AssertionError(f"status never matched in {timeout} s; level "
                                     f"{self.level(st)}; {json.dumps(st)[:1500]}\n{self.logs()}")

    def reports(self, since_ns: int = 0) -> list[Any]:
        """The TLL reports received since host time ``since_ns``."""
        self._feed.flush()
        truth = load_truth(self.truth)
        t0 = int(min(t[0] for t in truth.t_ns.values()))
        lines = [ln for ln in self.feed.read_text().splitlines()
                 if int(ln.partition(" ")[0]) >= since_ns]
        return parse_feed(lines, t0 - t0 % DAY_NS)[0]

    def score(self, since_ns: int, until_ns: int, **kw: Any) -> Any:
        reps = self.reports(since_ns)
        truth = load_truth(self.truth)
        return score(reps, truth, window=(since_ns, until_ns), **kw)

    def ttm_names(self, since_ns: int) -> list[str]:
        self._feed.flush()
        out = []
        for ln in self.feed.read_text().splitlines():
            rx, _, s = ln.partition(" ")
            if int(rx) >= since_ns and s[3:6] == "TTM":
                out.append(s.split("*")[0].split(",")[11])
        return out

    def assert_no_restart(self) -> None:
        st = self.status()
        sup = st["pipeline"]["supervisor"]
        assert sup.get("restarts", 0) == 0, sup
        assert self.daemon is not None
        assert self.daemon.poll() is None

    def close(self) -> None:
        if self.daemon is not None and self.daemon.poll() is None:
            self.daemon.terminate()
            try:
                self.daemon.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.daemon.kill()
        if self._thread.is_alive():
            self.loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(timeout=10)
        for d in self.sim.devices:
            close = getattr(d, "close", None)
            if callable(close):
                close()
        self.rx.close()
        self._feed.close()

    def logs(self) -> str:
        return "\n".join(f"--- {f.name}\n{f.read_text(errors='replace')[-4000:]}"
                         for f in self.tmp.glob("*.log"))


@pytest.fixture
def boat(request, tmp_path):
    b = Boat(tmp_path, request.param)
    b.start()
    yield b
    b.close()


def _targets(st: dict[str, Any]) -> bool:
    return bool(st.get("targets"))


@pytest.mark.parametrize(("boat", "best"), [("lidar", "full"), ("late", "late"),
                                            ("mid", "mid")], indirect=["boat"])
def test_each_strategy_reaches_the_plotter(boat, best):
    boat.run_until(lambda st: _targets(st) and Boat.level(st) == best, timeout=40)
    t0 = time.time_ns()
    boat.run_until(lambda st: True, timeout=30, at_least=12.0)
    t1 = time.time_ns()
    # 5 m, as tests/test_attitude_sources.py: the harbour's targets reach 140 m, where a
    # stereo-placed hull's 3-4 % of range is past a fixed 3 m
    s = boat.score(t0, t1, match_m=5.0)
    assert s.recall >= 0.75, s.table()
    assert s.phantom_tracks <= 1, (s.table(), s.phantoms)
    ran = Counter(lv for t, lv in boat.levels if t >= t0)
    if best == "full":  # the LiDAR strategy's levels are the budget's (full, coarse)
        assert set(ran) <= {"full", "coarse"}, ran
    else:
        assert ran.most_common(1)[0][0] == best, ran
    boat.assert_no_restart()


@pytest.mark.parametrize("boat", ["late"], indirect=True)
def test_camera_lost_drops_late_to_lidar_and_back(boat):
    boat.run_until(lambda st: _targets(st) and Boat.level(st) == "late", timeout=40)
    camera = boat.sim.device("camera_bow")
    boat.on_sim(camera.close)  # the camera's HTTP server gone: its streams end
    boat.run_until(lambda st: Boat.level(st) == "lidar", timeout=15)
    t0 = time.time_ns()
    boat.run_until(lambda st: True, timeout=20, at_least=6.0)
    s = boat.score(t0, time.time_ns())
    assert s.recall >= 0.75, s.table()  # the LiDAR's targets go on
    assert s.phantom_tracks <= 1, (s.table(), s.phantoms)
    boat.on_sim(camera.serve)  # back on the same address
    boat.run_until(lambda st: Boat.level(st) == "late", timeout=25)
    boat.assert_no_restart()


@pytest.mark.parametrize("boat", ["late"], indirect=True)
def test_lidar_lost_leaves_camera_only_targets(boat):
    boat.run_until(lambda st: _targets(st) and Boat.level(st) == "late", timeout=40)
    boat.on_sim(boat.sim.stop_device, "lidar_bow")
    boat.run_until(lambda st: Boat.level(st) == "camera", timeout=15)
    t0 = time.time_ns()
    boat.run_until(lambda st: True, timeout=25, at_least=8.0)
    names = boat.ttm_names(t0)
    cam = [n for n in names if n.startswith("CAM")]
    assert cam, names
    # every camera-only report near a real target: the flat-sea range from a camera 3.2 m up
    # is within a fifth out to 100 m; beyond, a pixel of box bottom is 10+ m (the ship at
    # 140 m): within half its range there
    truth = load_truth(boat.truth)
    reps = [r for r in boat.reports(t0) if r.name.startswith("CAM")]
    assert reps
    near = 0
    for r in reps:
        fits = [got for tid in truth.ids
                if (got := footprint_distance(truth, tid, r.t_ns, r.lat, r.lon)) is not None]
        near += any(d <= (max(5.0, 0.2 * rng) if rng <= 100.0 else 0.5 * rng)
                    for d, rng in fits)
    assert near / len(reps) >= 0.8, (near, len(reps))
    boat.on_sim(boat.sim.start_device, "lidar_bow")
    boat.run_until(lambda st: Boat.level(st) == "late", timeout=25)
    boat.assert_no_restart()
