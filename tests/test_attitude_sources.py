"""A boat at 8 m/s turning 6 deg/s and rolling +-8 deg at 0.15 Hz, its attitude from the
autopilot (MAVLink), from an SBG Ellipse (sbgECom) and from the Ouster's own IMU, each in turn:
the daemon and the simulators in their own processes on loopback, the NMEA feed scored in time
against the truth. Every target out to 115 m (inside both LiDARs' 120 m instrument range)
within 1 % of its range at p95."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from plugins.tools.feed_score import load_truth, parse_feed, score
from tests.conftest import free_tcp_port, free_udp_port

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
DAY_NS = 86_400 * 10**9
SCORED_S = 14.0

TARGETS = [
    {"id": "buoy_near", "class": "buoy", "position": {"range": 30, "bearing_deg": 300}},
    {"id": "boat", "class": "motor_boat", "position": {"range": 65, "bearing_deg": 30}},
    {"id": "buoy_far", "class": "buoy", "position": {"range": 100, "bearing_deg": 60},
     "size": {"length": 2.0, "width": 2.0, "height": 3.5}, "reflectivity": 140},
    {"id": "ship", "class": "ship", "position": {"range": 95, "bearing_deg": 110},
     "course_deg": 20.0, "size": {"length": 30.0, "width": 6.0, "height": 10.0},
     "reflectivity": 70},  # inside both LiDARs' reach: OS1 120 m at 80 %, XT32 120 m
]


def _world(lidar_dev: dict, att_dev: dict | None, gnss_port: int) -> dict:
    devices = [lidar_dev, {"name": "gnss", "sim": "nmea_gnss", "target": f"127.0.0.1:{gnss_port}",
                           "mount": {"x": 0.0, "z": -3.0}, "rate_hz": 5}]
    if att_dev is not None:
        devices.append(att_dev)
    return {"seed": 21, "origin": {"lat": 63.44, "lon": 10.40},
            "own_ship": {"heading_deg": 0.0, "speed_mps": 8.0, "turn_rate_deg_s": 6.0,
                         "waves": {"roll_amp_deg": 8.0, "pitch_amp_deg": 2.0,
                                   "heave_amp_m": 0.3, "period_s": 6.667}},
            "targets": TARGETS,
            "water": {"return_probability": 0.5, "intensity": [1, 8], "wave_height_m": 0.3},
            "spray": {"points_per_frame": 20, "radius_m": 6.0},
            "devices": devices}


def setup(tmp: Path, source: str) -> tuple[Path, Path, int, str]:
    """(scenario, daemon config, NMEA port, the attitude sensor's name)."""
    lp, ap, gp, out, att_port = (free_udp_port() for _ in range(5))
    http = free_tcp_port()  # the Ouster's HTTP API
    mount = {"x": 2.0, "z": -2.5}
    if source == "ouster_imu":
        lidar_dev = {"name": "lidar", "sim": "ouster", "model": "OS1-64", "lidar_mode": "1024x10",
                     "target": f"127.0.0.1:{lp}", "imu_target": f"127.0.0.1:{ap}",
                     "http": f"127.0.0.1:{http}", "timestamp_mode": "TIME_FROM_SYNC_PULSE_IN",
                     "mount": mount}
        lidar = {"driver": "ouster", "sensor_host": f"127.0.0.1:{http}",
                 "lidar_listen": f"127.0.0.1:{lp}", "imu_listen": f"127.0.0.1:{ap}",
                 "mount": mount, "max_range_m": 200.0}
        att_dev, att, name = None, None, "lidar.imu"  # the roll/pitch filtered from its IMU
    else:
        lidar_dev = {"name": "lidar", "sim": "hesai_xt32", "target": f"127.0.0.1:{lp}",
                     "gps_target": f"127.0.0.1:{ap}", "mount": mount}
        lidar = {"driver": "hesai_xt32", "listen": f"127.0.0.1:{lp}",
                 "gps_listen": f"127.0.0.1:{ap}", "mount": mount, "max_range_m": 200.0}
        att_mount = {"x": -1.5, "y": 0.3, "z": -1.0}
        if source == "mavlink":
            att_dev = {"name": "autopilot", "sim": "mavlink_autopilot",
                       "target": f"127.0.0.1:{att_port}", "mount": att_mount}
            att = {"driver": "mavlink", "listen": f"127.0.0.1:{att_port}", "mount": att_mount}
        else:
            att_dev = {"name": "ins", "sim": "sbg_ellipse", "target": f"127.0.0.1:{att_port}",
                       "mount": att_mount}
            att = {"driver": "sbg_ellipse", "listen": f"127.0.0.1:{att_port}",
                   "mount": att_mount}
        name = att_dev["name"]
    scen = tmp / "scenario.yaml"
    scen.write_text(yaml.safe_dump(_world(lidar_dev, att_dev, gp)))
    sensors = {"lidar": lidar,
               "gnss": {"driver": "nmea_gnss", "listen": f"127.0.0.1:{gp}",
                        "mount": {"x": 0.0, "z": -3.0}}}
    if att is not None:
        sensors[name] = att
    cfg = {"vessel": {"waterline_z": 0.0,
                      "hull_box": {"min": [-6.0, -2.0, -4.0], "max": [3.0, 2.0, 0.5]}},
           "sensors": sensors,
           "fusion": {"strategy": "lidar", "master": "lidar"},
           "perception": {"lidar": {"min_range_m": 3.0, "max_range_m": 200.0, "voxel_m": 0.2,
                                    "cluster": {"cell_m": 1.0, "min_points": 8}}},
           "tracker": {"gate_m": 8.0, "max_age_s": 3.0, "confirm_hits": 3, "confirm_frames": 5},
           "outputs": [{"sink": "nmea_udp", "target": f"127.0.0.1:{out}",
                        "sentences": ["TTM", "TLL"], "own_ship": ["GGA"],
                        "target_rate_hz": 2.0}],
           "status": {"file": str(tmp / "status.json"), "interval_s": 0.5,
                      "sensor_timeout_s": 1.0}}
    config = tmp / "edge.yaml"
    config.write_text(yaml.safe_dump(cfg))
    return scen, config, out, name


def _spawn(tmp: Path, log: str, *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "edge.cli", "--log-level", "WARNING", *args],
                            cwd=REPO, stdout=(tmp / log).open("ab"), stderr=subprocess.STDOUT)


@pytest.mark.parametrize("source", ["mavlink", "sbg", "ouster_imu"])
def test_targets_within_one_percent_of_range_with_each_attitude_source(tmp_path, source):
    scen, config, out_port, att_name = setup(tmp_path, source)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", out_port))
    rx.settimeout(0.2)
    truth = tmp_path / "truth.jsonl"
    procs = [_spawn(tmp_path, "sim.log", "simulate", str(scen), "--realtime", "--truth",
                    str(truth)),
             _spawn(tmp_path, "daemon.log", "run", "-c", str(config))]
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60.0
        first = None
        while time.monotonic() < deadline and (first is None or
                                               time.monotonic() - first < SCORED_S):
            try:
                data = rx.recv(65535)
            except TimeoutError:
                continue
            got = [ln for ln in data.decode("ascii", "replace").splitlines() if "TLL" in ln]
            if got and first is None:
                first = time.monotonic()
            lines += got
        status = json.loads((tmp_path / "status.json").read_text())
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        rx.close()
    logs = "\n".join(f"--- {f.name}\n{f.read_text()[-3000:]}" for f in tmp_path.glob("*.log"))
    assert lines, logs
    tr = load_truth(truth)
    t0 = int(min(t[0] for t in tr.t_ns.values()))
    reports, bad = parse_feed(lines, t0 - t0 % DAY_NS)
    assert bad == 0
    # the first seconds are the tracks' start: score once every target had its chance
    start = min(r.t_ns for r in reports) + 2 * 10**9
    s = score(reports, tr, match_m=5.0, recall_range_m=115.0,
              window=(start, max(r.t_ns for r in reports)))
    nav = status["nav"]
    assert nav.get("attitude_sensor") == att_name, nav
    # every target found, and most of the time: a loaded box's simulated LiDAR skips frames
    # (a 2 m buoy at 100 m is sparse for 64 beams), so recall is not what this test is about
    assert all(v["recall"] > 0 for v in s.per_target.values() if v["samples"]), s.table()
    assert s.recall >= 0.75, s.table()
    assert s.phantom_tracks == 0, (s.table(), s.phantoms)
    assert s.error_p95_pct_range <= 1.0, f"{s.table()}\n{json.dumps(nav, indent=1)}"
    assert np.isfinite(s.error_p95_m)
    print(f"{source}: {s.table()}")  # the figures, with -s
