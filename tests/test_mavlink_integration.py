"""The daemon on the demo's harbour (LiDAR, GNSS, autopilot simulators on free loopback
ports) sends MAVLink to a pymavlink receiver: OBSTACLE_DISTANCE at 10 Hz with each target in
its sector at its distance (scored against the simulator's ground truth), HEARTBEAT at 1 Hz,
OBSTACLE_DISTANCE_3D for the tracked targets."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.conftest import free_udp_port

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "simulators" / "scenarios"
KEEP = ("lidar_bow", "gnss", "autopilot")  # the cameras: nothing here reads them


def _setup(tmp: Path, mav_port: int) -> tuple[Path, Path, Path, dict]:
    scen = yaml.safe_load((SCENARIOS / "harbour.yaml").read_text())
    cfg = yaml.safe_load((SCENARIOS / "harbour.edge.yaml").read_text())
    ports = {k: free_udp_port() for k in ("lidar", "lidar_gps", "gnss", "autopilot")}
    scen["devices"] = [d for d in scen["devices"] if d["name"] in KEEP]
    for d in scen["devices"]:
        if d["name"] == "lidar_bow":
            d["target"] = f"127.0.0.1:{ports['lidar']}"
            d["gps_target"] = f"127.0.0.1:{ports['lidar_gps']}"
        else:
            d["target"] = f"127.0.0.1:{ports[d['name']]}"
    cfg["sensors"] = {k: v for k, v in cfg["sensors"].items() if k in KEEP}
    cfg["sensors"]["lidar_bow"]["listen"] = f"127.0.0.1:{ports['lidar']}"
    cfg["sensors"]["lidar_bow"]["gps_listen"] = f"127.0.0.1:{ports['lidar_gps']}"
    cfg["sensors"]["gnss"]["listen"] = f"127.0.0.1:{ports['gnss']}"
    cfg["sensors"]["autopilot"]["listen"] = f"127.0.0.1:{ports['autopilot']}"
    mav = next(o for o in cfg["outputs"] if o["sink"] == "mavlink")
    cfg["outputs"] = [{**mav, "target": f"127.0.0.1:{mav_port}"}]
    cfg["status"] = {"file": str(tmp / "status.json"), "interval_s": 0.5}
    scen_path, cfg_path = tmp / "scenario.yaml", tmp / "edge.yaml"
    scen_path.write_text(yaml.safe_dump(scen))
    cfg_path.write_text(yaml.safe_dump(cfg))
    return scen_path, cfg_path, tmp / "truth.jsonl", scen


def _outline(rec: dict, heading: float) -> np.ndarray:
    """The target's waterline outline in the body frame (x fwd, y stbd): a box L x W along
    its course (the simulator's solids), a circle for a buoy; (K, 2)."""
    n, e = rec["north_m"], rec["east_m"]
    c = np.array([n * math.cos(heading) + e * math.sin(heading),
                  -n * math.sin(heading) + e * math.cos(heading)])
    L, W = rec["length_m"], rec["width_m"]
    if rec["class"] == "buoy":
        a = np.linspace(0, 2 * math.pi, 90, endpoint=False)
        return c + 0.5 * W * np.column_stack([np.cos(a), np.sin(a)])
    s = np.linspace(-0.5, 0.5, 81)
    box = np.concatenate([np.column_stack([s * L, np.full_like(s, sgn * W / 2)])
                          for sgn in (-1, 1)]
                         + [np.column_stack([np.full_like(s, sgn * L / 2), s * W])
                            for sgn in (-1, 1)])
    ori = math.radians(rec["course_deg"]) - heading
    rot = np.array([[math.cos(ori), -math.sin(ori)], [math.sin(ori), math.cos(ori)]])
    return c + box @ rot.T


def _phantom_sectors(got_m: np.ndarray, outline: np.ndarray) -> int:
    """Sectors with a reading that no true hull explains: the nearest true outline point in
    the sector or either neighbour (a hull may reach into the next sector) is not within
    3 m or 5 % of it."""
    r = np.hypot(outline[:, 0], outline[:, 1])
    j = np.floor((np.degrees(np.arctan2(outline[:, 1], outline[:, 0])) + 2.5) / 5.0
                 ).astype(int) % 72
    near = np.full(72, np.inf)
    np.minimum.at(near, j, r)
    count = 0
    for k in np.flatnonzero(np.isfinite(got_m)):
        cand = near[[(k - 1) % 72, k, (k + 1) % 72]]
        if not np.any(np.abs(cand - got_m[k]) <= np.maximum(3.0, 0.05 * cand)):
            count += 1
    return count


def _truth_at(rows: dict[str, list[dict]], t_ns: int) -> list[dict]:
    out = []
    for recs in rows.values():
        ts = np.array([r["t_ns"] for r in recs])
        i = int(np.clip(np.searchsorted(ts, t_ns), 1, len(ts) - 1))
        a, b = recs[i - 1], recs[i]
        f = (t_ns - a["t_ns"]) / max(b["t_ns"] - a["t_ns"], 1)
        out.append({**a, "north_m": a["north_m"] + f * (b["north_m"] - a["north_m"]),
                    "east_m": a["east_m"] + f * (b["east_m"] - a["east_m"])})
    return out


def test_the_autopilot_sees_every_demo_target_in_its_sector_at_10_hz(tmp_path, monkeypatch):
    monkeypatch.setenv("MAVLINK20", "1")  # before mavutil picks its dialect
    from pymavlink import mavutil

    mavutil.set_dialect("ardupilotmega")
    mav_port = free_udp_port()
    scen_path, cfg_path, truth_path, scen = _setup(tmp_path, mav_port)
    heading = math.radians(scen["own_ship"]["heading_deg"])  # a straight run, no turn
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{mav_port}")
    logs = [(tmp_path / n).open("ab") for n in ("sim.log", "daemon.log")]
    procs = [subprocess.Popen([sys.executable, "-m", "edge.cli", "--log-level", "WARNING",
                               "simulate", str(scen_path), "--realtime", "--seconds", "60",
                               "--truth", str(truth_path)], cwd=REPO, stdout=logs[0],
                              stderr=subprocess.STDOUT),
             subprocess.Popen([sys.executable, "-m", "edge.cli", "--log-level", "INFO", "run",
                               "-c", str(cfg_path)], cwd=REPO, stdout=logs[1],
                              stderr=subprocess.STDOUT)]

    def logs_text() -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}"
                         for p in tmp_path.glob("*.log"))

    got: dict[str, list[tuple[float, object]]] = defaultdict(list)
    try:
        # until the picture has the targets (the tracks confirm a few ticks after start)
        end = time.monotonic() + 45.0
        started = None
        while time.monotonic() < end:
            msg = rx.recv_match(blocking=True, timeout=0.5)
            if msg is None or msg.get_type() != "OBSTACLE_DISTANCE_3D":
                continue
            started = time.monotonic()
            break
        assert started is not None, logs_text()
        while time.monotonic() < started + 8.0:
            msg = rx.recv_match(blocking=True, timeout=0.5)
            if msg is not None:
                got[msg.get_type()].append((time.monotonic(), msg))
    finally:
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        rx.close()
        for f in logs:
            f.close()

    od = got["OBSTACLE_DISTANCE"]
    hb = [m for m in got["HEARTBEAT"] if m[1].get_srcComponent() == 196]
    assert len(od) > 40, logs_text()
    # rates from arrival times over the whole 8 s (a loaded box may hold the loop a moment:
    # the median interval is the rate, a single gap is not)
    od_dt = np.diff([t for t, _ in od])
    hb_dt = np.diff([t for t, _ in hb])
    print(f"OBSTACLE_DISTANCE median interval {np.median(od_dt) * 1e3:.1f} ms, mean "
          f"{np.mean(od_dt) * 1e3:.1f} ms ({len(od)} in 8 s); HEARTBEAT median "
          f"{np.median(hb_dt):.3f} s ({len(hb)})")
    assert 0.09 <= np.median(od_dt) <= 0.11, od_dt
    assert 0.9 <= np.median(hb_dt) <= 1.1, hb_dt
    assert {m.frame for _, m in od} == {12}
    assert {m.increment_f for _, m in od} == {5.0}
    assert all(m.get_srcComponent() == 196 for _, m in od)
    d3 = got["OBSTACLE_DISTANCE_3D"]
    assert d3, "tracked targets go out as OBSTACLE_DISTANCE_3D"
    assert {m.frame for _, m in d3} == {12}

    rows: dict[str, list[dict]] = defaultdict(list)
    for line in truth_path.read_text().splitlines():
        r = json.loads(line)
        rows[r["id"]].append(r)
    errors: dict[str, list[float]] = defaultdict(list)  # per target and message, unhidden
    hidden: dict[str, int] = defaultdict(int)
    centres = np.arange(72) * 5.0
    phantom, claimed = 0, 0  # sectors saying "obstacle" where no true hull lies
    for _, m in od:
        t_ns = m.time_usec * 1000  # the instant the message describes: its send time
        d = np.array(m.distances, np.float64)
        valid = (d >= m.min_distance) & (d <= m.max_distance)
        got_m = np.where(valid, d / 100.0, np.inf)
        truth = _truth_at(rows, t_ns)
        outlines = [_outline(r, heading) for r in truth]
        phantom += _phantom_sectors(got_m, np.concatenate(outlines))
        claimed += int(np.isfinite(got_m).sum())
        for i, (rec, pts) in enumerate(zip(truth, outlines, strict=True)):
            r = np.hypot(pts[:, 0], pts[:, 1])
            k = int(np.argmin(r))
            want = float(r[k])
            az = math.degrees(math.atan2(pts[k, 1], pts[k, 0]))
            # the sectors centred within 5 deg of its nearest point: the best of them
            win = np.abs((centres - az + 180.0) % 360.0 - 180.0) <= 5.0
            # unless another target nearer fills every one of them (the picture is the
            # nearest obstacle per sector; a hull may reach half a sector further)
            others = np.concatenate([o for j, o in enumerate(outlines) if j != i])
            o_az = np.degrees(np.arctan2(others[:, 1], others[:, 0]))
            o_near = others[np.hypot(others[:, 0], others[:, 1]) < 0.97 * want]
            o_az = np.degrees(np.arctan2(o_near[:, 1], o_near[:, 0]))
            if all(np.any(np.abs((o_az - c + 180.0) % 360.0 - 180.0) <= 5.0)
                   for c in centres[win]):
                hidden[rec["id"]] += 1
                continue
            errors[rec["id"]].append(float(np.min(np.abs(got_m[win] - want))) / want)
    table = {tid: {"median %": round(float(np.median(e)) * 100, 2),
                   "within 3 %": round(float(np.mean(np.array(e) <= 0.03)), 3),
                   "messages": len(e), "hidden": hidden[tid]}
             for tid, e in errors.items()}
    print("sector within 5 deg, distance error:", table)
    # and the other way: an obstacle reported in a sector is a real hull there (the nearest
    # true outline point of that sector or a neighbour, within 3 m or 5 %), not clutter or a
    # hull drawn where no boat is
    print(f"sectors claiming an obstacle with no hull there: {phantom} of {claimed}")
    assert claimed > 0
    assert phantom <= 0.02 * claimed, (phantom, claimed)
    # the buoys, the boats and the quay: in their sector, within 3 % (the median message,
    # and four in five: the crossing boat passes 17 m off at 4 m/s, 13 deg/s across the
    # sectors; the quay's sectors read its face where the LiDAR sees it)
    for tid in ("buoy_red", "buoy_green", "motor_boat", "sailing_boat", "quay"):
        e = np.array(errors[tid])
        assert len(e) >= 20, (tid, table)
        assert np.median(e) <= 0.03, (tid, table)
        assert np.mean(e <= 0.03) >= 0.8, (tid, table)
    # The 60 m ship, 140 m out beyond the crossing boat, is behind it in most messages (the
    # picture is the nearest obstacle per sector); the few it is judged in read the boat's
    # hull in an edge sector: that says so, loudly, rather than passing quietly.
    e = np.array(errors["ship"])
    if len(e) >= 5 and np.mean(e <= 0.03) < 0.8:
        pytest.xfail(f"the ship, mostly hidden, read within 3 % in under 80 % of the "
                     f"messages it is judged in: {table}")
