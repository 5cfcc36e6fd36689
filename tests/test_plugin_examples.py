"""The example plugins of docs/ (a driver, a strategy, a sink), installed as a third party would.

``pip install --target`` (offline: no index, no build isolation, no dependencies) builds each
example from a copy of its folder, the temp site directory goes on ``sys.path``, and
``importlib.metadata`` finds their ``edge.plugins`` entry points: nothing in ``edge`` names
them. Then each runs for real: the $PASHR driver on loopback UDP, the range-gate strategy on
a frame of the real Hesai capture, the JSON-lines sink to a loopback socket, and all three in
the daemon replaying a capture of that Hesai stream beside GGA and $PASHR datagrams.
"""

from __future__ import annotations

import asyncio
import importlib
import json
import math
import re
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from edge.channel import Latest
from edge.config import (
    LidarPerceptionConfig,
    Mount,
    PerceptionConfig,
    SensorSpec,
    SinkSpec,
    StrategySpec,
    VesselConfig,
    validate_config,
)
from edge.daemon import EXIT_OK, Daemon
from edge.errors import ConfigError
from edge.messages import (
    Attitude,
    Bundle,
    NavState,
    PointCloud,
    Target,
    TargetReport,
    TimeQuality,
)
from edge.outputs.nmea import checksum
from edge.pcap import read_udp, write_pcap
from edge.plugins import build_registry
from edge.replay import ReplaySource, stream_ports
from edge.strategy import StageClock
from edge.target_motion import at, own_at
from tests.conftest import free_udp_port

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"
PACKAGES = {"edge-example-pashr": "edge_example_pashr",
            "edge-example-range-gate": "edge_example_range_gate",
            "edge-example-jsonl-udp": "edge_example_jsonl_udp"}
BUILTINS = ("drivers.hesai_xt32", "drivers.nmea_gnss", "plugins.strategies.lidar")
XT32 = ("hesai", "nebula_xt32_dual", "xt32_dual_4scans.pcap")
NS = 1_000_000_000


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The three examples pip-installed into a temp site directory on ``sys.path``."""
    src = tmp_path_factory.mktemp("src")
    target = tmp_path_factory.mktemp("site")
    for name in PACKAGES:  # build from copies: pip leaves build/ and *.egg-info behind
        shutil.copytree(EXAMPLES / name, src / name,
                        ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
         "--no-build-isolation", "--no-cache-dir", "--no-compile",
         "--disable-pip-version-check", "--target", str(target),
         *(str(src / name) for name in PACKAGES)],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    sys.path.insert(0, str(target))
    importlib.invalidate_caches()
    try:
        yield target
    finally:
        sys.path.remove(str(target))
        for module in PACKAGES.values():
            sys.modules.pop(module, None)


@pytest.fixture
def registry(site: Path) -> Any:
    return build_registry(builtins=BUILTINS)


def sentence(body: str) -> bytes:
    return f"${body}*{checksum(body)}\r\n".encode("ascii")


def time_of_day(t_ns: int) -> str:
    """``hhmmss.ss`` of a UTC instant (what NMEA sentences carry)."""
    s = t_ns // NS % 86_400
    return f"{s // 3600:02d}{s // 60 % 60:02d}{s % 60:02d}.{t_ns // 10_000_000 % 100:02d}"


def pashr(t_ns: int, heading: str, roll: str, pitch: str, true: str = "T") -> bytes:
    return sentence(f"PASHR,{time_of_day(t_ns)},{heading},{true},{roll},{pitch},+0.05,"
                    "0.021,0.020,0.051,2,1")


def test_the_contract_pages_link_only_to_files_that_exist():
    docs = EXAMPLES.parent
    pages = sorted(docs.glob("*.md"))
    assert {p.name for p in pages} >= {"plugins.md", "writing-a-driver.md",
                                       "writing-a-strategy.md", "writing-a-sink.md"}
    readme = (docs.parent / "README.md").read_text(encoding="utf-8")
    links = [(docs.parent, link) for link in re.findall(r"\]\((docs/[^)#]+)\)", readme)]
    for page in pages:
        links += [(docs, link) for link in re.findall(r"\]\(([^)#:]+)\)", page.read_text())]
    assert len(links) >= 10
    assert [link for base, link in links if not (base / link).exists()] == []


# -- registration and configuration ------------------------------------------------------------

def test_the_examples_are_found_through_their_entry_points(registry: Any,
                                                            monkeypatch: pytest.MonkeyPatch):
    assert registry.drivers.get("pashr").plugin == "pashr"
    assert registry.strategies.get("range_gate").plugin == "range_gate"
    assert registry.sinks.get("jsonl_udp").plugin == "jsonl_udp"
    assert {"pashr", "range_gate", "jsonl_udp"} <= set(registry.plugin_names)

    monkeypatch.setenv("EDGE_DISABLED_PLUGINS", "pashr,jsonl_udp")
    blocked = build_registry(builtins=BUILTINS)
    assert "pashr" not in blocked.drivers
    assert "jsonl_udp" not in blocked.sinks
    assert "range_gate" in blocked.strategies


def test_a_configuration_naming_the_examples_is_validated_by_their_models(registry: Any):
    cfg = validate_config({
        "sensors": {"lidar": {"driver": "hesai_xt32"},
                    "gnss": {"driver": "nmea_gnss", "listen": "0.0.0.0:10111"},
                    "mru": {"driver": "pashr", "listen": "0.0.0.0:5602", "rate_hz": 50,
                            "mount": {"x": 1.0, "z": -2.0}}},
        "fusion": {"strategy": "range_gate", "min_range_m": 6.0, "max_range_m": 150},
        "outputs": [{"sink": "jsonl_udp", "target": "127.0.0.1:10120"}]}, registry)
    assert cfg.master == "lidar"  # the options' ROLE "lidar" makes the Hesai the master
    assert type(cfg.sensors["mru"].options).ROLE == "attitude"
    assert cfg.sensors["mru"].options.rate_hz == 50  # type: ignore[attr-defined]
    assert cfg.strategy.options.max_range_m == 150  # type: ignore[attr-defined]
    assert cfg.outputs[0].name == "jsonl_udp#0"

    with pytest.raises(ConfigError) as err:
        validate_config({
            "sensors": {"mru": {"driver": "pashr", "rate": 50}},
            "fusion": {"strategy": "range_gate", "min_range_m": 20, "max_range_m": 10},
            "outputs": [{"sink": "jsonl_udp", "target": "127.0.0.1"}]}, registry)
    paths = {p.path for p in err.value.problems}
    assert {"sensors.mru.listen", "sensors.mru.rate", "fusion", "outputs.0.target"} <= paths


# -- the driver ----------------------------------------------------------------------------

def _mru(registry: Any, listen: str, **options: Any) -> Any:
    cfg = validate_config({"sensors": {"mru": {"driver": "pashr", "listen": listen,
                                               **options}}}, registry)
    spec = cfg.sensors["mru"]
    return registry.drivers.get(spec.driver).factory(spec)


async def _until(cond: Callable[[], bool], limit_s: float = 20.0) -> None:
    """Wait for ``cond`` (generous limit for a loaded machine; no timing is asserted)."""
    deadline = time.monotonic() + limit_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met"
        await asyncio.sleep(0.01)


def test_pashr_driver_publishes_attitude_from_loopback_udp(registry: Any):
    port = free_udp_port()
    driver = _mru(registry, f"127.0.0.1:{port}", rate_hz=25)
    assert driver.streams == ("nmea",)
    assert driver.expected_period_s == pytest.approx(0.04)
    assert stream_ports(driver) == {port: "nmea"}  # how replay finds its datagrams
    got: list[Any] = []
    tapped: list[tuple[str, str, bytes, int]] = []
    driver.tap = lambda *rec: tapped.append(rec)
    now = time.time_ns()
    good = pashr(now, "224.19", "-01.26", "+00.83") + pashr(now + NS // 10, "0.50", "+3.00",
                                                              "-2.50")
    bad = [b"\x00\xff\xfe not nmea at all", good[:40] + b"*00\r\n",
           b"$PASHR,085335.000,224.19,T,-01.26,+00.83,+00.00,0.1,0.1,0.2,1,0\r\n",
           pashr(now, "224.19", "-01.26", "+00.83", true=""), pashr(now, "400.0", "0", "0"),
           sentence("GPGGA,120000.00,5957.0,N,01043.0,E,1,08,0.9,5.0,M,39.0,M,,")]
    last = pashr(now, "90.00", "+0.00", "+0.00")

    async def main() -> None:
        task = asyncio.create_task(driver.run(got.append))
        try:
            await _until(lambda: "listen" in driver.notes or task.done())
            if task.done():
                task.result()  # it could not listen: say why
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                for payload in (good, *bad, last):
                    tx.sendto(payload, ("127.0.0.1", port))
                await _until(lambda: len(got) >= 3 or task.done())
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    asyncio.run(main())
    assert all(isinstance(m, Attitude) and m.sensor == "mru" for m in got)
    assert [round(math.degrees(m.heading_rad), 6) for m in got] == [224.19, 0.5, 90.0]
    assert [round(math.degrees(m.roll_rad), 6) for m in got] == [-1.26, 3.0, 0.0]
    assert [round(math.degrees(m.pitch_rad), 6) for m in got] == [0.83, -2.5, 0.0]
    stamp = now - now % 10_000_000  # the sentence's time of day, to 10 ms, on today's date
    assert [m.t_ns for m in got] == [stamp, stamp + NS // 10, stamp]
    assert all(m.time_quality is TimeQuality.SENSOR for m in got)
    c = driver.counters
    assert (c["sentences"], c["malformed"], c["no_true_heading"], c["out_of_range"],
            c["ignored"]) == (3, 3, 1, 1, 1)
    assert [rec[2] for rec in tapped] == [good, *bad, last]  # raw() saw every datagram
    assert {rec[:2] for rec in tapped} == {("mru", "nmea")}


def test_pashr_decoder_is_what_replay_feeds(registry: Any):
    driver = _mru(registry, "127.0.0.1:5602", clock_tolerance_s=60)
    decoder = driver.make_decoder()
    rx = 1_760_000_000 * NS
    msgs = decoder.feed("nmea", pashr(rx - NS // 2, "10.0", "1.0", "2.0"), rx)
    assert [(m.t_ns, m.time_quality) for m in msgs] == [(rx - NS // 2, TimeQuality.SENSOR)]
    # an hour off the host clock (tolerance 60 s): the host receive time, flagged
    msgs = decoder.feed("nmea", pashr(rx - 3600 * NS, "10.0", "1.0", "2.0"), rx)
    assert [(m.t_ns, m.time_quality) for m in msgs] == [(rx, TimeQuality.HOST)]
    # just after midnight UTC, a sentence from just before it keeps yesterday's date
    midnight = rx - rx % (86_400 * NS) + 86_400 * NS
    msgs = decoder.feed("nmea", pashr(midnight - NS, "10.0", "1.0", "2.0"), midnight + NS)
    assert [m.t_ns for m in msgs] == [midnight - NS]
    assert decoder.feed("imu", b"anything", rx) == []
    assert driver.counters["unknown_stream"] == 1


# -- the strategy ----------------------------------------------------------------------------

def _hesai_frames(recordings: Path, registry: Any) -> list[PointCloud]:
    spec = SensorSpec("lidar", "hesai_xt32", Mount(),
                      registry.drivers.get("hesai_xt32").options(gps_listen=None))
    decoder = registry.drivers.get("hesai_xt32").factory(spec).make_decoder()
    out: list[PointCloud] = []
    for pkt in read_udp(recordings.joinpath(*XT32), dst_port=2368):
        out += [m for m in decoder.feed("points", pkt.payload, pkt.t_ns)
                if isinstance(m, PointCloud)]
    return out


def _strategy(registry: Any, name: str, **options: Any) -> Any:
    entry = registry.strategies.get(name)
    # the recording is from land: its uneven ground is no sea for the water filter to measure
    spec = StrategySpec(name, entry.options(**options),
                        PerceptionConfig(lidar=LidarPerceptionConfig(water_fit=False)),
                        VesselConfig(), {"lidar": Mount()})
    return entry.factory(spec)


def test_range_gate_keeps_the_lidar_detections_within_its_band(registry: Any,
                                                                recordings: Path):
    frame = _hesai_frames(recordings, registry)[1]
    bundle = Bundle(frame.stamp_ns, {"lidar": frame}, nav=None)
    reference = _strategy(registry, "lidar", classify=False).process(bundle, 0, StageClock())

    def near(d: Any) -> float:
        return math.hypot(d.nearest[0], d.nearest[1])

    ranges = sorted(near(d) for d in reference)
    assert len(ranges) >= 3, ranges
    lo, hi = ranges[0] + 1e-3, ranges[-1] - 1e-3  # at least one cut off at either end
    clock = StageClock()
    got = _strategy(registry, "range_gate", min_range_m=lo, max_range_m=hi).process(
        bundle, 0, clock)
    want = [d for d in reference if lo <= near(d) <= hi]
    assert 0 < len(got) == len(want) < len(reference)
    assert [d.nearest.tolist() for d in got] == [d.nearest.tolist() for d in want]
    assert "range_gate" in clock.costs


# -- the sink --------------------------------------------------------------------------------

def _sink(registry: Any, port: int, **options: Any) -> Any:
    entry = registry.sinks.get("jsonl_udp")
    spec = SinkSpec("jsonl_udp#0", "jsonl_udp", entry.options(target=f"127.0.0.1:{port}",
                                                              **options))
    return entry.factory(spec)


def _drain(rx: socket.socket) -> list[dict[str, Any]]:
    out = []
    while True:
        try:
            data = rx.recv(65535)
        except BlockingIOError:
            return out
        assert data.endswith(b"\n")
        assert data.count(b"\n") == 1
        out.append(json.loads(data))


def test_jsonl_sink_sends_own_ship_and_each_target_to_loopback(registry: Any):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        sink = _sink(registry, rx.getsockname()[1])
        t = 1_760_000_000 * NS
        now = t + NS // 2  # sent half a second after the report's instant
        sink.utc_now = lambda: now
        own = NavState(t, 59.9, 10.7, 0.0, math.radians(45.0), pitch_rad=math.radians(2.0),
                       sog_mps=3.0, cog_rad=math.radians(50.0))
        targets = (Target(7, 7, t, 59.901, 10.7, 111.3, 0.0, speed_mps=1.5, class_name="ship"),
                   Target(9, 9, t, 59.9, 10.702, 111.5, math.radians(90.0), status="L"))
        reports: Latest[TargetReport] = Latest()
        got: list[dict[str, Any]] = []

        def received(n: int) -> bool:
            got.extend(_drain(rx))
            return len(got) >= n

        async def main() -> None:
            task = asyncio.create_task(sink.run(reports))
            try:
                reports.put(TargetReport(t, own, targets))
                await _until(lambda: received(3) or task.done())
                reports.put(TargetReport(t + NS, None, ()))  # no nav, no targets: nothing
                await _until(lambda: sink.counters["reports"] >= 2 or task.done())
            finally:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)

        asyncio.run(main())
        got += _drain(rx)
    assert [g["type"] for g in got] == ["own", "target", "target"]
    assert got[0]["heading_deg"] == 45.0
    assert got[0]["pitch_deg"] == 2.0
    assert (got[0]["sog_mps"], got[0]["cog_deg"]) == (3.0, 50.0)
    # every line describes the send instant: own ship dead-reckoned, targets moved there
    assert {g["t_ns"] for g in got} == {now}
    olat, olon = own_at(own, now)
    assert (got[0]["lat_deg"], got[0]["lon_deg"]) == (round(olat, 7), round(olon, 7))
    assert [(g["id"], g["status"], g["class"]) for g in got[1:]] == [(7, "T", "ship"),
                                                                      (9, "L", "unknown")]
    for g, tg in zip(got[1:], targets, strict=True):
        moved = at(tg, own, now)
        assert g["lat_deg"] == pytest.approx(moved.lat_deg, abs=1e-7)  # rounded to 7
        assert g["bearing_deg"] == pytest.approx(math.degrees(moved.bearing_rad), abs=0.005)
    assert got[1]["lat_deg"] > 59.901  # 0.75 m further north
    assert got[1]["cpa_m"] is not None
    assert got[2]["cpa_m"] is None  # a lost target has no CPA: null, not NaN
    assert got[1]["report_t_ns"] == t
    assert sink.counters["sent"] == 3


# -- all three in the daemon ------------------------------------------------------------------

def test_daemon_replays_a_capture_through_the_three_examples(registry: Any, recordings: Path,
                                                               tmp_path: Path):
    """The real XT32 capture, with a GNSS (GGA) and a motion unit ($PASHR) sending on their
    own ports beside it, replayed through the drivers into range_gate and jsonl_udp."""
    lidar = [(p.t_ns, 10000, p.dst_port, p.payload)
             for p in read_udp(recordings.joinpath(*XT32), dst_port=2368)]
    gnss_port, mru_port = 10111, 5602
    start, end = lidar[0][0] - NS // 2, lidar[-1][0] + NS // 5
    nav = []
    for i, t in enumerate(range(start, end, NS // 20)):
        nav.append((t, 10001, gnss_port, sentence(
            f"GPGGA,{time_of_day(t)},5957.0000,N,01043.0000,E,1,12,0.8,10.0,M,39.0,M,,")))
        nav.append((t + 1000, 10002, mru_port,
                    pashr(t, "123.40", f"{-1.5 + 0.01 * i:+.2f}", "+2.25")))
    capture = tmp_path / "boat.pcap"
    write_pcap(capture, sorted(lidar + nav))
    min_range = 8.0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        cfg = validate_config({
            "sensors": {
                "lidar": {"driver": "hesai_xt32", "listen": "127.0.0.1:2368", "gps_listen": None},
                "gnss": {"driver": "nmea_gnss", "listen": f"127.0.0.1:{gnss_port}"},
                "mru": {"driver": "pashr", "listen": f"127.0.0.1:{mru_port}", "rate_hz": 20}},
            "fusion": {"strategy": "range_gate", "min_range_m": min_range},
            "outputs": [{"sink": "jsonl_udp", "target": f"127.0.0.1:{rx.getsockname()[1]}"}]},
            registry)
        reports: list[TargetReport] = []
        daemon = Daemon(cfg, registry, replay=ReplaySource([capture], speed=None),
                        on_report=reports.append)
        assert asyncio.run(daemon.run()) == EXIT_OK
        lines = _drain(rx)
    status = daemon.status()
    assert status["replay"]["counters"]["datagrams"] == len(lidar) + len(nav)
    assert "unmapped_datagrams" not in status["replay"]["counters"]
    assert status["sensors"]["mru"]["messages"] == len(nav) // 2  # every $PASHR published
    assert status["sensors"]["mru"]["counters"] == {"sentences": len(nav) // 2}
    assert len(reports) >= 3
    assert all(r.own is not None and r.own.heading_rad == pytest.approx(math.radians(123.4))
               for r in reports)
    own = [g for g in lines if g["type"] == "own"]
    found = [g for g in lines if g["type"] == "target"]
    assert own
    assert all(g["heading_deg"] == 123.4 and g["pitch_deg"] == 2.25 for g in own)
    assert found, lines
    assert all(g["range_m"] >= min_range - 1.0 for g in found)
