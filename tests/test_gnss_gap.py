"""A GNSS gap, end to end: the simulated receiver goes silent for 10 s mid-run (as under a
bridge) while the simulated XT32 keeps scanning; the daemon dead-reckons.

Daemon and simulator run as their own processes on loopback (the harness of
test_integration); this test listens as the chart plotter. Sentences are judged by the UTC
they carry (scenario time), never by when they arrived.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections import defaultdict

import pynmea2
import pytest
import yaml

from edge.geo import range_bearing
from tests.test_integration import NM, Harness, _truth_at, _truth_tracks, _utc_ns

pytestmark = pytest.mark.integration

GAP = (8.0, 18.0)  # scenario seconds the receiver is silent
RUN_S = 26.0
DR_LIMIT_M = 7.0  # with HDOP 0.8 at quality 1 (4 m), TLL stops ~6.8 s into the gap
# A frame placed within max_extrapolation_s (1 s) before the first fix after the gap is
# placed from that fix, when it is already in (a loaded LiDAR simulator runs late): GNSS.
DR_END = GAP[1] - 1.0


def _gap_harness(tmp) -> Harness:
    h = Harness(tmp)
    scen = yaml.safe_load(h.scenario.read_text())
    scen["own_ship"]["turn_rate_deg_s"] = 1.0  # a turn, so dead reckoning must follow an arc
    scen["targets"] = [t for t in scen["targets"] if t["id"] in ("buoy", "motor_boat")]
    scen["devices"] = [d for d in scen["devices"] if d["sim"] != "camera"]
    for dev in scen["devices"]:
        if dev["sim"] == "nmea_gnss":
            dev.update(outages=[list(GAP)], fix_quality=1, hdop=0.8, num_sats=12)
    h.scenario.write_text(yaml.safe_dump(scen))
    cfg = yaml.safe_load(h.config.read_text())
    del cfg["sensors"]["camera_bow"]
    cfg["nav"] = {"max_dead_reckoning_error_m": DR_LIMIT_M}
    h.config.write_text(yaml.safe_dump(cfg))
    return h


@pytest.fixture
def gap_harness(tmp_path):
    h = _gap_harness(tmp_path)
    yield h
    h.close()


def _start_ns(h: Harness) -> int | None:
    """The scenario's start (UTC ns): the simulator's first truth record."""
    try:
        return int(json.loads(h.truth.read_text().splitlines()[0])["t_ns"])
    except (OSError, ValueError, IndexError, KeyError):
        return None


def _collect(h: Harness, until_s: float, wall_limit_s: float = 240.0
             ) -> tuple[list[tuple[float, str]], list[dict]]:
    """NMEA sentences and status nav blocks until the feed's own-ship GGA, which carries the
    time of the LiDAR frame it was placed for, reaches scenario second ``until_s`` (a loaded
    machine's simulated LiDAR falls behind real time, so wall time would not do)."""
    got: list[tuple[float, str]] = []
    navs: list[dict] = []
    end = time.monotonic() + wall_limit_s
    next_status = 0.0
    start: int | None = None
    while time.monotonic() < end:
        if time.monotonic() >= next_status:
            next_status = time.monotonic() + 0.25
            with contextlib.suppress(OSError, ValueError, KeyError):
                navs.append(h.status()["nav"])
            start = start or _start_ns(h)
        try:
            data = h.rx.recv(4096)
        except TimeoutError:
            continue
        rx = time.time()
        lines = [line.strip() for line in data.decode("ascii", "replace").splitlines()]
        got += [(rx, line) for line in lines if line]
        last = next((line for line in reversed(lines) if line[3:6] == "GGA"), None)
        if last is not None and start is not None:
            t = _utc_ns(last.split(",")[1], int(rx * 1e9))
            if t - start >= until_s * 1e9:
                break
    return got, navs


def test_targets_stay_on_the_feed_across_a_gnss_gap(gap_harness):
    h = gap_harness
    h.start_daemon()  # running before the scenario starts: the gap is at a known time
    h.wait_status(lambda st: st["state"] == "running", timeout=120)
    h.start_sim(seconds=RUN_S + 120)  # ended by the harness
    sentences, navs = _collect(h, RUN_S)
    assert sentences, h.logs()
    start_ns = json.loads(h.truth.read_text().splitlines()[0])["t_ns"]
    tracks = _truth_tracks(h.truth)

    def scen_s(hhmmss: str, rx: float) -> tuple[int, float]:
        t = _utc_ns(hhmmss, int(rx * 1e9))
        return t, (t - start_ns) / 1e9

    ttm_at: dict[int, list[float]] = defaultdict(list)  # 2 s bins of scenario time
    tll_s: list[float] = []
    gga_in_gap: list[int] = []
    gga_outside: list[tuple[int, str, str]] = []
    errors_end_of_gap: list[float] = []
    own: tuple[float, float] | None = None
    for rx, text in sentences:
        msg = pynmea2.parse(text, check=True)
        kind = msg.sentence_type
        if kind == "GGA":
            t, s = scen_s(msg.data[0], rx)
            own = (msg.latitude, msg.longitude)
            if GAP[0] + 1.5 <= s < DR_END:
                gga_in_gap.append(int(msg.gps_qual))
            elif s < GAP[0] or s >= GAP[1] + 1.0:
                gga_outside.append((int(msg.gps_qual), msg.num_sats, msg.horizontal_dil))
        elif kind == "TTM" and msg.data[11] in ("T", "Q"):
            t, s = scen_s(msg.data[13], rx)
            ttm_at[int(s // 2)].append(s)
            if DR_END - 1.5 <= s < DR_END and own is not None:
                # where a plotter draws it: own ship's (dead-reckoned) GGA + range and bearing
                rng, brg = float(msg.data[1]) * NM, math.radians(float(msg.data[2]))
                dn, de = rng * math.cos(brg), rng * math.sin(brg)
                lat = own[0] + math.degrees(dn / 6_371_000.0)
                lon = own[1] + math.degrees(de / (6_371_000.0 * math.cos(math.radians(own[0]))))
                errors_end_of_gap.append(min(
                    float(range_bearing(*_truth_at(tracks, tid, t), lat, lon)[0])
                    for tid in tracks))
        elif kind == "TLL" and msg.data[7] in ("T", "Q"):
            tll_s.append(scen_s(msg.data[6], rx)[1])

    # TTM all through the gap: every 2 s of it has targets on the feed
    for b in range(int(GAP[0] // 2), int(GAP[1] // 2)):
        assert ttm_at.get(b), f"no TTM in scenario seconds [{2 * b}, {2 * b + 2}): " \
            f"{sorted(ttm_at)}\n{h.logs()}"
    # TLL while the bound holds (early in the gap), none once it is past the limit
    assert any(GAP[0] + 1.5 <= s < GAP[0] + 6.0 for s in tll_s), tll_s
    assert not [s for s in tll_s if GAP[0] + 7.0 <= s < DR_END], tll_s
    assert any(s >= GAP[1] + 1.5 for s in tll_s), "TLL must come back with the fixes"
    # own ship: quality 6 (estimated) in the gap, the receiver's own fix around it
    assert gga_in_gap
    assert set(gga_in_gap) == {6}, gga_in_gap
    assert gga_outside
    assert all(g == (1, "12", "0.8") for g in gga_outside), gga_outside[:5]
    # positions at the end of the gap within 2 m of the truth
    assert len(errors_end_of_gap) >= 2, errors_end_of_gap
    assert max(errors_end_of_gap) < 2.0, errors_end_of_gap

    # the status says so: dead reckoning with its bound during the gap, gnss after
    dr = [n for n in navs if n.get("mode") == "dead reckoning"]
    assert dr, navs[-5:]
    assert all(n["position_error_m"] > 4.0 and n["last_fix_age_s"] > 1.0 for n in dr), dr[:3]
    assert any(not n["valid"] for n in dr)
    assert dr[0]["position"] == "gnss"
    after = navs[navs.index(dr[-1]) + 1:]
    assert any(n.get("mode") == "gnss" and n["valid"] for n in after), after[-3:]
