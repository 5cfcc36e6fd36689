"""Daemon + simulators on loopback, each in its own process, meeting only on the wire.

The simulated XT32 and GNSS (``edge simulate``) send their real packets and sentences; the
daemon (``edge run``) decodes them, finds the obstacles and sends TTM/TLL to a UDP port this
test listens on. Positions are scored against the simulator's ground truth file.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pynmea2
import pytest
import yaml

from edge.geo import range_bearing
from tests.conftest import free_tcp_port, free_udp_port

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "tests" / "scenarios" / "four_targets.yaml"
DEMO_CONFIG = REPO / "simulators" / "scenarios" / "harbour.edge.yaml"
NM = 1852.0


class Harness:
    """Writes a scenario and a daemon config on free loopback ports; runs both processes."""

    def __init__(self, tmp: Path, speed: float = 1.0, lidar: str = "hesai_xt32") -> None:
        tmp.mkdir(parents=True, exist_ok=True)
        self.tmp = tmp
        self.speed = speed
        self.lidar_port, self.gnss_port, self.nmea_port, self.aux_port = (
            free_udp_port() for _ in range(4))
        http_port = free_tcp_port()  # the Ouster's HTTP API
        scen = yaml.safe_load(SCENARIO.read_text())
        cfg = yaml.safe_load(DEMO_CONFIG.read_text())
        mount = cfg["sensors"]["lidar_bow"]["mount"]
        for dev in scen["devices"]:
            if dev["sim"] == "nmea_gnss":
                dev["target"] = f"127.0.0.1:{self.gnss_port}"
        lidar_dev = next(d for d in scen["devices"] if d["name"] == "lidar_bow")
        lidar_dev.clear()
        if lidar == "hesai_xt32":
            lidar_dev.update(name="lidar_bow", sim="hesai_xt32", mount=mount,
                             target=f"127.0.0.1:{self.lidar_port}",
                             gps_target=f"127.0.0.1:{self.aux_port}")
            block = {"driver": "hesai_xt32", "listen": f"127.0.0.1:{self.lidar_port}",
                     "gps_listen": f"127.0.0.1:{self.aux_port}"}
        else:  # a simulated OS1-64 1024x10; the driver reads its metadata over HTTP
            lidar_dev.update(name="lidar_bow", sim="ouster", mount=mount, model="OS1-64",
                             lidar_mode="1024x10", target=f"127.0.0.1:{self.lidar_port}",
                             imu_target=f"127.0.0.1:{self.aux_port}",
                             http=f"127.0.0.1:{http_port}",
                             timestamp_mode="TIME_FROM_SYNC_PULSE_IN")
            block = {"driver": "ouster", "sensor_host": f"127.0.0.1:{http_port}",
                     "lidar_listen": f"127.0.0.1:{self.lidar_port}",
                     "imu_listen": f"127.0.0.1:{self.aux_port}"}
        # the demo configuration's bow camera, served by a simulated one on a free port
        camera_port = self.camera_port = free_tcp_port()
        camera = {**cfg["sensors"]["camera_bow"],
                  "url": f"http://127.0.0.1:{camera_port}/stream"}
        scen["devices"] = [d for d in scen["devices"] if d["sim"] != "camera"] + [{
            "name": "camera_bow", "sim": "camera", "listen": f"127.0.0.1:{camera_port}",
            "mount": camera["mount"], "fps": camera["fps"], "width": 640, "height": 480,
            "fx": 500, "fy": 500, "trigger_aligned": True, "latency_ms": 30}]
        self.scenario = tmp / "scenario.yaml"
        self.scenario.write_text(yaml.safe_dump(scen))
        # The sensor block is the only thing that differs between LiDAR models.
        cfg["sensors"]["lidar_bow"] = {**block, "mount": mount, "max_range_m": 200.0}
        cfg["sensors"].pop("stereo_bow", None)  # nothing here reads the stereo pair
        cfg["sensors"].pop("thermal_bow", None)  # nor the thermal camera
        cfg["sensors"].pop("autopilot", None)  # the four-target boat has none (see
        # tests/test_attitude_sources.py for the attitude sources end to end)
        cfg["sensors"].pop("ais", None)  # nor an AIS receiver (tests/test_ais_integration.py)
        cfg["sensors"]["gnss"]["listen"] = f"127.0.0.1:{self.gnss_port}"
        cfg["sensors"]["camera_bow"] = camera
        cfg["outputs"][0]["target"] = f"127.0.0.1:{self.nmea_port}"
        cfg["outputs"][0]["target_rate_hz"] = 2.0
        cfg["outputs"][0]["own_ship_rate_hz"] = 2.0
        self.status_file = tmp / "status.json"
        cfg["status"] = {"file": str(self.status_file), "interval_s": 0.25,
                         "sensor_timeout_s": 0.5}
        self.config = tmp / "edge.yaml"
        self.config.write_text(yaml.safe_dump(cfg))
        self.truth = tmp / "truth.jsonl"
        self.procs: list[subprocess.Popen[bytes]] = []
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.bind(("127.0.0.1", self.nmea_port))
        self.rx.settimeout(0.2)

    def _spawn(self, *args: str, log: str) -> subprocess.Popen[bytes]:
        out = (self.tmp / log).open("ab")
        proc = subprocess.Popen([sys.executable, "-m", "edge.cli", "--log-level", "INFO", *args],
                                cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
        self.procs.append(proc)
        return proc

    def start_sim(self, seconds: float = 60.0) -> subprocess.Popen[bytes]:
        return self._spawn("simulate", str(self.scenario), "--speed", str(self.speed),
                           "--seconds", str(seconds), "--truth", str(self.truth),
                           log="sim.log")

    def wait_listening(self, port: int, timeout: float = 20.0) -> None:
        """Until the simulator's TCP server (the camera's HTTP) on ``port`` accepts."""
        end = time.monotonic() + timeout
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                return
            except OSError:
                if time.monotonic() > end:
                    raise AssertionError(f"nothing listens on {port}\n{self.logs()}") from None
                time.sleep(0.1)

    def start_daemon(self) -> subprocess.Popen[bytes]:
        return self._spawn("run", "-c", str(self.config), log="daemon.log")

    def collect(self, seconds: float) -> list[tuple[float, str]]:
        """(host time, sentence) for every NMEA sentence received for ``seconds``."""
        got: list[tuple[float, str]] = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data = self.rx.recv(4096)
            except TimeoutError:
                continue
            for line in data.decode("ascii", "replace").splitlines():
                if line.strip():
                    got.append((time.time(), line.strip()))
        return got

    def status(self) -> dict:
        return json.loads(self.status_file.read_text())

    def wait_status(self, pred, timeout: float) -> dict:
        end = time.monotonic() + timeout
        last: dict = {}
        while time.monotonic() < end:
            try:
                last = self.status()
                if pred(last):
                    return last
            except (OSError, ValueError):
                pass
            time.sleep(0.1)
        raise AssertionError(f"status never matched; last: {json.dumps(last)[:2000]}")

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        self.rx.close()

    def logs(self) -> str:
        return "\n".join(f"--- {f.name}\n{f.read_text()[-3000:]}"
                         for f in self.tmp.glob("*.log"))


@pytest.fixture
def harness(tmp_path):
    h = Harness(tmp_path)
    yield h
    h.close()


def _utc_ns(hhmmss: str, near_ns: int) -> int:
    """A time of day as UTC ns on the day nearest to ``near_ns``."""
    day = datetime.fromtimestamp(near_ns / 1e9, timezone.utc).replace(
        hour=0, minute=0, second=0, microsecond=0)
    h, m, s = int(hhmmss[:2]), int(hhmmss[2:4]), float(hhmmss[4:])
    t = int(day.timestamp()) * 10**9 + int(round((h * 3600 + m * 60 + s) * 1e9))
    return min((t + k * 86_400 * 10**9 for k in (-1, 0, 1)), key=lambda x: abs(x - near_ns))


def _truth_tracks(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rows: dict[str, list[tuple[int, float, float]]] = defaultdict(list)
    for line in path.read_text().splitlines():
        r = json.loads(line)
        rows[r["id"]].append((r["t_ns"], r["lat"], r["lon"]))
    out = {}
    for tid, rs in rows.items():
        a = np.array(rs, dtype=np.float64)
        out[tid] = (a[:, 0], a[:, 1], a[:, 2])
    return out


def _truth_at(tracks, tid: str, t_ns: int) -> tuple[float, float]:
    t, lat, lon = tracks[tid]
    return float(np.interp(t_ns, t, lat)), float(np.interp(t_ns, t, lon))


def check_plotter_feed(harness: Harness, seconds: float, classes: bool = False
                       ) -> dict[str, tuple[int, float]]:
    """Run simulator + daemon; every target in the feed within 3 m, one number each, TTM
    consistent with TLL and own ship. Returns {target: (reports, worst error m)}."""
    harness.start_sim(seconds=seconds + 20)
    # the camera restarting because it came up before its simulator served is not what the
    # restart count below is about
    harness.wait_listening(harness.camera_port)
    harness.start_daemon()
    sentences = harness.collect(seconds)
    assert sentences, harness.logs()
    parsed = []
    for rx_time, s in sentences:
        msg = pynmea2.parse(s, check=True)  # every sentence carries a valid checksum
        assert len(s) + 2 <= 82
        parsed.append((rx_time, msg))
    tracks = _truth_tracks(harness.truth)

    errors: dict[str, list[float]] = defaultdict(list)
    numbers: dict[str, set[int]] = defaultdict(set)
    names: dict[str, list[str]] = defaultdict(list)
    ttm_checked = 0
    own = None
    last_ttm: dict[int, pynmea2.TalkerSentence] = {}
    for rx_time, msg in parsed:
        kind = msg.sentence_type
        if kind == "GGA" and msg.gps_qual:
            own = (msg.latitude, msg.longitude)
        elif kind == "TTM":
            last_ttm[int(msg.data[0])] = msg
        elif kind == "TLL" and msg.data[7] in ("T", "Q"):
            num = int(msg.data[0])
            lat = pynmea2.dm_to_sd(msg.data[1]) * (1 if msg.data[2] == "N" else -1)
            lon = pynmea2.dm_to_sd(msg.data[3]) * (1 if msg.data[4] == "E" else -1)
            t_ns = _utc_ns(msg.data[6], int(rx_time * 1e9))
            dists = {}
            for tid in tracks:
                tlat, tlon = _truth_at(tracks, tid, t_ns)
                dists[tid] = range_bearing(tlat, tlon, lat, lon)[0]
            tid = min(dists, key=dists.get)
            errors[tid].append(dists[tid])
            numbers[tid].add(num)
            ttm = last_ttm.get(num)
            if ttm is not None and own is not None:
                rng, brg = range_bearing(own[0], own[1], lat, lon)
                assert float(ttm.data[1]) * NM == pytest.approx(rng, abs=2.0)
                d = (float(ttm.data[2]) - math.degrees(brg) + 180) % 360 - 180
                assert abs(d) < 2.0
                assert ttm.data[3] == "T"
                assert ttm.data[9] == "N"
                names[tid].append(ttm.data[10])
                ttm_checked += 1

    report = {tid: (len(e), round(float(np.max(e)), 2)) for tid, e in errors.items()}
    assert set(errors) == set(tracks), f"targets missing from the feed: {report}\n{harness.logs()}"
    for tid, e in errors.items():
        assert np.max(e) < 3.0, f"{tid} off by up to {np.max(e):.2f} m: {report}"
        assert len(numbers[tid]) == 1, f"{tid} changed target number: {numbers[tid]}"
    assert ttm_checked >= len(tracks)
    if classes:  # the Random Forest's class names the target on the plotter
        truth_class = {json.loads(line)["id"]: json.loads(line)["class"]
                       for line in harness.truth.read_text().splitlines()[:50]}
        for tid, seen in names.items():
            want = truth_class[tid].replace("_", "").upper()
            right = sum(n.startswith(want) for n in seen)
            assert right / len(seen) >= 0.7, f"{tid} named {seen}"
    gga = [m for _, m in parsed if m.sentence_type == "GGA"]
    assert gga, "own ship position must keep flowing to the plotter"
    return report


def test_every_target_reaches_the_plotter_within_3_m(harness):
    check_plotter_feed(harness, 16.0, classes=True)
    # the bow camera streamed beside it, its frames labelled with trigger instants
    st = harness.wait_status(lambda s: s["sensors"]["camera_bow"]["state"] == "ok", timeout=5)
    cam = st["sensors"]["camera_bow"]
    assert cam["messages"] >= 30, cam  # of 80 in 16 s at 5 fps: a loaded box starts it late
    assert cam["counters"].get("trigger_misses", 0) <= 0.1 * cam["messages"], cam
    assert cam["supervisor"]["restarts"] == 0, cam


def test_swapping_hesai_for_ouster_is_one_sensor_block(tmp_path):
    """The same scenario seen by a simulated OS1-64 1024x10: the same targets, in 3 m."""
    hesai = Harness(tmp_path / "hesai")
    ouster = Harness(tmp_path / "ouster", lidar="ouster")
    try:
        a = yaml.safe_load(hesai.config.read_text())
        b = yaml.safe_load(ouster.config.read_text())
        ports = ("outputs", "status")  # loopback ports and files differ per harness
        assert {k for k in a if a[k] != b[k]} - set(ports) == {"sensors"}
        assert a["sensors"]["gnss"].keys() == b["sensors"]["gnss"].keys()
        assert a["sensors"]["lidar_bow"]["driver"] == "hesai_xt32"
        assert b["sensors"]["lidar_bow"]["driver"] == "ouster"
        report = check_plotter_feed(ouster, 12.0)
        assert len(report) == 5
    finally:
        ouster.close()
        hesai.close()


def test_lidar_loss_flood_and_recovery(harness):
    sim = harness.start_sim(seconds=60)
    daemon = harness.start_daemon()
    harness.wait_status(lambda s: s["sensors"]["lidar_bow"]["state"] == "ok"
                        and s["targets"], timeout=20)

    # a flood of random datagrams at the LiDAR port: counted, dropped, nothing crashes
    rng = np.random.default_rng(3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for i in range(3000):
            size = 1080 if i % 3 == 0 else int(rng.integers(1, 1500))
            tx.sendto(rng.bytes(size), ("127.0.0.1", harness.lidar_port))
            if i % 200 == 0:
                time.sleep(0.01)

    # kill the simulated LiDAR (the whole simulator process): the daemon reports it missing
    sim.send_signal(signal.SIGKILL)
    sim.wait(timeout=5)
    st = harness.wait_status(lambda s: "lidar_bow" in s["missing"], timeout=10)
    assert daemon.poll() is None, harness.logs()
    counters = st["sensors"]["lidar_bow"]["counters"]
    assert sum(v for k, v in counters.items() if k != "packets" and "frame" not in k) > 0, \
        counters

    # the simulator comes back: the stream is picked up again without a daemon restart
    harness.start_sim(seconds=60)
    harness.wait_status(lambda s: s["sensors"]["lidar_bow"]["state"] == "ok"
                        and not s["missing"], timeout=20)
    before = harness.status()["pipeline"]["scheduler"]["ticks"]
    harness.wait_status(lambda s: s["pipeline"]["scheduler"]["ticks"] > before + 10, timeout=20)
    assert daemon.poll() is None

    daemon.send_signal(signal.SIGTERM)
    assert daemon.wait(timeout=15) == 0, harness.logs()
    assert harness.status()["state"] in ("stopped", "stopping"), harness.status()["state"]
    assert os.path.exists(harness.status_file)
