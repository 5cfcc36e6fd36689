"""AIS end to end: the daemon (its own process) against the simulators (another), meeting only
on loopback. The simulated XT32 and GNSS as in test_integration, plus a simulated AIS receiver
for the motor boat (class A) and the sailing boat (class B); the ship and the buoys carry no
transponder. Each transmitting target's LiDAR track gets its MMSI within 2 s of both being
there (the track first reported and the AIS vessel first heard, whichever is later), every
other track is "dark", and no MMSI ever sits on another target's track."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from edge.geo import range_bearing
from tests.conftest import free_udp_port
from tests.test_integration import REPO, Harness, _truth_tracks

pytestmark = pytest.mark.integration

AIS = {"motor_boat": {"mmsi": 257000001, "name": "MOTOR BOAT", "class": "A"},
       "sailing_boat": {"mmsi": 257000002, "name": "SAILING BOAT", "class": "B"}}
NEAR_M = 6.0  # a track this near a target's truth is that target's
WRONG_M = 15.0  # an MMSI on a track farther than this from its vessel's truth is wrong

# The daemon with a report hook: every TargetReport's tracks with their AIS identity.
RUNNER = """
import asyncio, json, sys
from edge.config import load_config
from edge.daemon import Daemon
from edge.plugins import build_registry
registry = build_registry()
config = load_config(sys.argv[1], registry)
out = open(sys.argv[2], "w", encoding="utf-8", buffering=1)
def hook(r):
    out.write(json.dumps({"t_ns": r.t_ns, "only": [v.mmsi for v in r.ais], "targets": [
        [t.track_id, t.status, t.lat_deg, t.lon_deg, t.mmsi, t.ship_name, t.ais]
        for t in r.targets]}) + "\\n")
sys.exit(asyncio.run(Daemon(config, registry, on_report=hook).run(handle_signals=True)))
"""


@pytest.fixture
def ais_harness(tmp_path):
    h = Harness(tmp_path)
    h.ais_port = free_udp_port()
    scen = yaml.safe_load(h.scenario.read_text())
    for t in scen["targets"]:
        if t["id"] in AIS:
            t["ais"] = AIS[t["id"]]
    scen["devices"] = [d for d in scen["devices"] if d["sim"] != "camera"] + [{
        "name": "ais", "sim": "ais_transponder", "target": f"127.0.0.1:{h.ais_port}",
        "first_report_within_s": 3.0}]
    h.scenario.write_text(yaml.safe_dump(scen))
    cfg = yaml.safe_load(h.config.read_text())
    cfg["sensors"].pop("camera_bow")  # the LiDAR strategy reads no camera: less load
    cfg["sensors"]["ais"] = {"driver": "ais", "listen": f"127.0.0.1:{h.ais_port}"}
    h.config.write_text(yaml.safe_dump(cfg))
    yield h
    h.close()


def test_ais_targets_get_their_mmsi_within_2_s_and_the_rest_are_dark(ais_harness):
    h = ais_harness
    reports_path = h.tmp / "reports.jsonl"
    out = (h.tmp / "daemon.log").open("ab")
    h.procs.append(subprocess.Popen([sys.executable, "-c", RUNNER, str(h.config),
                                     str(reports_path)], cwd=REPO, stdout=out,
                                    stderr=subprocess.STDOUT))
    h.wait_status(lambda s: "ais" in s.get("sensors", {}), timeout=30)  # bound, listening
    h.start_sim(seconds=40)
    end = time.monotonic() + 60
    while time.monotonic() < end:  # until both AIS targets were matched for a while
        time.sleep(0.5)
        reports = [json.loads(x) for x in reports_path.read_text().splitlines()[:-1]]
        seen = {t[4] for r in reports for t in r["targets"] if t[4]}
        if seen >= {a["mmsi"] for a in AIS.values()} and len(reports) > 100:
            break
    reports = [json.loads(x) for x in reports_path.read_text().splitlines()[:-1]]
    truth = _truth_tracks(h.truth)
    assert reports, h.logs()

    def nearest(r, t) -> tuple[str, float]:
        """The target whose truth is nearest this track, and how near."""
        d = {tid: range_bearing(float(np.interp(r["t_ns"], *truth[tid][:2])),
                                float(np.interp(r["t_ns"], truth[tid][0], truth[tid][2])),
                                t[2], t[3])[0] for tid in truth}
        tid = min(d, key=d.get)
        return tid, float(d[tid])

    def whose(r, t) -> str | None:
        tid, d = nearest(r, t)
        return tid if d < NEAR_M else None

    first_track: dict[str, int] = {}
    first_heard: dict[int, int] = {}
    first_match: dict[str, int] = {}
    after_match: dict[str, list[bool]] = {tid: [] for tid in AIS}
    named = set()
    for r in reports:
        heard = set(r["only"]) | {t[4] for t in r["targets"] if t[4]}
        for m in heard:
            first_heard.setdefault(m, r["t_ns"])
        for t in r["targets"]:
            tid = whose(r, t)
            mmsi = t[4]
            if mmsi:  # no MMSI on the wrong track, ever
                owner, d = nearest(r, t)
                assert AIS.get(owner, {}).get("mmsi") == mmsi, (owner, d, t, r["t_ns"])
                assert d < WRONG_M, (owner, d, t, r["t_ns"])
                assert t[6] == "matched"
                assert t[5] in ("", AIS[owner]["name"])  # named once its static report came
                named.add(t[5])
            elif first_heard:
                assert t[6] == "dark", t  # a receiver is heard: every other track is dark
            if tid is None:
                continue
            first_track.setdefault(tid, r["t_ns"])
            if tid in AIS:
                if mmsi:
                    first_match.setdefault(tid, r["t_ns"])
                if tid in first_match:
                    after_match[tid].append(bool(mmsi))
            else:
                assert not mmsi
    assert set(first_match) == set(AIS), (first_match, first_heard, h.logs())
    assert {a["name"] for a in AIS.values()} <= named
    for tid, a in AIS.items():
        both = max(first_track[tid], first_heard[a["mmsi"]])
        latency = (first_match[tid] - both) / 1e9
        print(f"{tid}: MMSI on its track {latency:.2f} s after both were present")
        assert latency <= 2.0, (tid, latency)
        kept = np.mean(after_match[tid])
        assert kept >= 0.9, (tid, kept)  # sticky: the identity stays on
    dark_tracks = {tid for r in reports for t in r["targets"]
                   if (tid := whose(r, t)) is not None and tid not in AIS}
    assert {"ship", "buoy"} <= dark_tracks
    st = h.status()
    counters = st["sensors"]["ais"]["counters"]
    assert counters.get("position_reports", 0) >= 2, counters
    assert counters.get("fragments_lost", 0) == 0
