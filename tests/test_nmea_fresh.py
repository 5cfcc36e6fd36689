"""The NMEA feed describes the send instant; CPA/TCPA, status and AIS names in TTM/TLL;
AIS relayed once; synthetic AIS out decoded by pyais (and gpsd's gpsdecode where installed)."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import subprocess

import pynmea2
import pytest
from pyais import decode
from pydantic import ValidationError

from edge import target_motion
from edge.config import SinkSpec
from edge.messages import AisVessel, Target, TargetReport
from edge.outputs import ais_out, nmea
from plugins.sinks.nmea_udp import NmeaUdpOptions, NmeaUdpSink
from tests.test_target_motion import OWN, T, target

NM = 1852.0


def make_sink(now: int, **opts: object) -> tuple[NmeaUdpSink, list[str]]:
    sink = NmeaUdpSink(SinkSpec("nmea_udp#0", "nmea_udp", NmeaUdpOptions(**opts)))
    sink.utc_now = lambda: now
    out: list[str] = []
    sink._send = out.append  # type: ignore[method-assign]
    return sink, out


def parsed(lines: list[str], kind: str) -> list[pynmea2.NMEASentence]:
    return [pynmea2.parse(s, check=True) for s in lines if s[3:6] == kind]


def test_burst_describes_the_send_instant() -> None:
    """Report at T, sent at T + 0.4 s: the target 0.4 s further along its course, range and
    bearing from where own ship is then, every UTC field the send instant."""
    now = T + 400_000_000
    sink, out = make_sink(now, own_ship=["GGA", "RMC"])
    tgt = target(5, (200.0, 0.0), course_deg=270.0, speed=7.7)  # 15 kn westward
    report = TargetReport(T, OWN, (tgt,))
    sink.send_own_ship(report)
    sink.send_targets(report)
    (gga,), (rmc,) = parsed(out, "GGA"), parsed(out, "RMC")
    (ttm,), (tll,) = parsed(out, "TTM"), parsed(out, "TLL")
    stamp = nmea.utc_hms(now)
    assert stamp == "120000.40"
    assert (gga.data[0], rmc.data[0], ttm.data[13], tll.data[6]) == (stamp,) * 4
    olat, olon = target_motion.own_at(OWN, now)  # own ship 1.2 m east
    assert gga.latitude == pytest.approx(olat, abs=1e-7)
    assert gga.longitude == pytest.approx(olon, abs=1e-7)
    moved = target_motion.at(tgt, OWN, now)
    assert pynmea2.dm_to_sd(tll.data[3]) == pytest.approx(moved.lon_deg, abs=2e-7)
    n, e = 200.0, -7.7 * 0.4 - 3.0 * 0.4  # relative to own ship at the send instant
    assert float(ttm.data[1]) * NM == pytest.approx(math.hypot(n, e), abs=1.0)
    assert float(ttm.data[2]) == pytest.approx(math.degrees(math.atan2(e, n)) % 360, abs=0.02)


def test_cpa_tcpa_fields_and_status() -> None:
    """Head-on at 1000 m, 5 m/s closing with own ship's 3: CPA 0, TCPA 125 s; one passed
    (TCPA negative); a lost one (empty fields, status L); one acquiring (Q)."""
    sink, out = make_sink(T)
    own = dataclasses.replace(OWN, sog_mps=3.0, cog_rad=0.0)
    coming = target(1, (1000.0, 0.0), course_deg=180.0, speed=5.0)
    passed = target(2, (-100.0, 50.0), course_deg=180.0, speed=5.0)
    lost = target(3, (300.0, 300.0), status="L")
    acquiring = target(4, (50.0, 50.0), status="Q")
    sink.send_targets(TargetReport(T, own, (coming, passed, lost, acquiring)))
    ttm = {int(m.data[0]): m for m in parsed(out, "TTM")}
    tll = {int(m.data[0]): m for m in parsed(out, "TLL")}
    assert float(ttm[1].data[7]) == pytest.approx(0.0, abs=0.001)
    assert float(ttm[1].data[8]) == pytest.approx(125.0 / 60.0, abs=0.01)
    assert float(ttm[1].data[7]) * NM < 1.0
    assert ttm[1].data[11] == "T"
    assert float(ttm[2].data[8]) < 0.0  # moving apart: negative once past
    assert float(ttm[2].data[7]) * NM == pytest.approx(50.0, abs=2.0)
    assert (ttm[3].data[7], ttm[3].data[8], ttm[3].data[11]) == ("", "", "L")
    assert ttm[4].data[11] == "Q"
    assert tll[4].data[7] == "Q"
    assert tll[3].data[7] == "L"
    for m in ttm.values():
        assert m.data[9] == "N"
        assert len(str(m)) + 2 <= 82


def test_risk_limits_from_options_or_the_tracker() -> None:
    sink, _ = make_sink(T)
    assert sink.limits() == (100.0, 300.0)
    sink.risk_limits = (50.0, 60.0)  # the daemon hands over the tracker's
    assert sink.limits() == (50.0, 60.0)
    sink2, _ = make_sink(T, risk_cpa_m=500.0)
    sink2.risk_limits = (50.0, 60.0)
    assert sink2.limits() == (500.0, 60.0)


def test_ais_identity_names_the_target() -> None:
    named = target(7, (100.0, 0.0), mmsi=257123450, ship_name="m/s ÆGIR, *the* one@@@",
                   ais="matched")
    nameless = target(8, (100.0, 10.0), mmsi=257123451, ship_name="@@@@")
    cam = target(9, (100.0, 20.0), source="camera")
    assert nmea.target_name(named) == "M/S GIR THE ONE"
    assert nmea.target_name(nameless) == "MOTORBOAT8"
    assert nmea.target_name(cam) == "CAMMOTORBOAT9"
    long = target(10, (1.0, 1.0), mmsi=1, ship_name="A" * 30)
    assert nmea.target_name(long) == "A" * 20
    for t in (named, long):
        s = nmea.ttm(t, T)
        assert pynmea2.parse(s, check=True).data[10] == nmea.target_name(t)


def test_ais_only_vessels_are_relayed_once_each() -> None:
    sink, out = make_sink(T)
    pos = "!AIVDM,1,1,,A,15M67FC000G?ufbE`FepT@3n00Sa,0*5C"
    static = "!AIVDM,1,1,,B,H5M67FC<DhU@TLhU8T4pN1<F0000,0*33"
    vessel = AisVessel(366053209, T, 37.8, -122.4, sentences=(pos, static))
    report = TargetReport(T, OWN, (), ais=(vessel,))
    for _ in range(3):  # three bursts of the same report
        sink.send_targets(report)
    assert out == [pos, static]
    newer = "!AIVDM,1,1,,A,15M67FC000G?ufbE`FepT@3n00Sb,0*5F"
    bad = "!AIVDM,1,1,,A,\x00garbage" + "x" * 90
    sink.send_targets(TargetReport(T, OWN, (), ais=(
        dataclasses.replace(vessel, sentences=(newer, static, bad)),)))
    assert out == [pos, static, newer]
    assert sink.counters["ais_relay_rejected"] == 1
    sink2, out2 = make_sink(T, forward_ais=False)
    sink2.send_targets(report)
    assert out2 == []


def _ais_targets() -> tuple[Target, ...]:
    return (target(12, (150.0, -80.0), course_deg=123.4, speed=4.6),
            target(13, (-60.0, 220.0), course_deg=359.96, speed=0.7, class_name="ship"),
            target(14, (30.0, 30.0), status="Q"),  # acquiring: not on AIS yet
            target(15, (30.0, 40.0), status="L"),
            target(16, (90.0, 40.0), course_deg=10.0, speed=3.0, mmsi=257000001,
                   ship_name="REAL AIS"))  # its own AIS is on the air already


@pytest.mark.parametrize("msg_type", [18, 1])
def test_ais_out_decoded_by_pyais(msg_type: int) -> None:
    now = T + 1_730_000_000  # second 01 of the minute
    sink, out = make_sink(now, ais_out=True, ais_type=msg_type, ais_static_interval_s=10.0)
    targets = _ais_targets()
    report = TargetReport(T, OWN, targets)
    sink.send_ais(report)
    moved = {t.track_id: target_motion.at(t, OWN, now) for t in targets}
    msgs = [decode(s).asdict() for s in out]
    positions = [m for m in msgs if m["msg_type"] == msg_type]
    names = [m for m in msgs if m["msg_type"] == 24 and m["partno"] == 0]
    parts_b = {m["mmsi"]: m for m in msgs if m["msg_type"] == 24 and m["partno"] == 1}
    assert parts_b[199500012]["ship_type"] == 37  # pleasure craft: a motor boat
    assert parts_b[199500013]["ship_type"] == 70
    assert all(s.startswith("!AIVDM,1,1,,A,") for s in out)
    assert sorted(m["mmsi"] for m in positions) == [199500012, 199500013]
    for m in positions:
        t = moved[m["mmsi"] - 199500000]
        assert m["lat"] == pytest.approx(t.lat_deg, abs=0.51e-4 / 60)  # 1/10000 minute
        assert m["lon"] == pytest.approx(t.lon_deg, abs=0.51e-4 / 60)
        assert m["speed"] == pytest.approx(t.speed_mps / nmea.KNOT, abs=0.051)
        want = round(math.degrees(t.course_rad) % 360, 1) % 360.0
        assert m["course"] == pytest.approx(want, abs=0.051)
        assert (m["heading"], m["second"], m["repeat"]) == (511, 1, 0)
        if msg_type == 1:
            assert (m["status"], m["turn"], m["maneuver"]) == (15, -128, 0)
        else:
            assert m["cs"] == 1
    assert {m["mmsi"]: m["shipname"] for m in names} == {199500012: "MOTORBOAT12",
                                                         199500013: "SHIP13"}
    out.clear()
    sink.send_ais(report)  # the names again only after ais_static_interval_s
    assert [decode(s).asdict()["msg_type"] for s in out] == [msg_type, msg_type]
    assert sink.counters["ais_static_out"] == 4
    out.clear()
    sink.send_ais(TargetReport(T, dataclasses.replace(OWN, valid=False), targets))
    assert out == []  # no valid own position: no absolute positions


def test_ais_out_mmsi_block_is_checked() -> None:
    assert NmeaUdpOptions().ais_out is False  # off by default
    assert ais_out.mmsi_for(123456) == 199_500_000 + 23456
    for base in (970_000_000, 992_000_000, 111_000_000, 99_999_999, 999_990_000):
        with pytest.raises(ValidationError):
            NmeaUdpOptions(ais_mmsi_base=base)
    NmeaUdpOptions(ais_mmsi_base=199_000_000, ais_mmsi_block=1000)


@pytest.mark.skipif(shutil.which("gpsdecode") is None, reason="gpsd-clients not installed")
def test_ais_out_decoded_by_gpsdecode() -> None:
    now = T + 1_730_000_000
    lines = []
    for msg_type in (18, 1):
        sink, out = make_sink(now, ais_out=True, ais_type=msg_type)
        sink.send_ais(TargetReport(T, OWN, _ais_targets()))
        lines += out
    res = subprocess.run(["gpsdecode"], input="\n".join(lines) + "\n", capture_output=True,
                         text=True, timeout=30, check=True)
    got = [json.loads(x) for x in res.stdout.splitlines() if x.strip()]
    pos = [g for g in got if g["type"] in (1, 18)]
    assert len(pos) == 4
    ref = {(m["msg_type"], m["mmsi"]): m for m in (decode(s).asdict() for s in lines)}
    for g in pos:
        r = ref[g["type"], g["mmsi"]]
        assert g["lat"] == pytest.approx(r["lat"], abs=1e-6)
        assert g["lon"] == pytest.approx(r["lon"], abs=1e-6)
        assert g["speed"] == pytest.approx(r["speed"], abs=0.051)
        assert g["course"] == pytest.approx(r["course"], abs=0.051)
    assert {g["shipname"] for g in got if g["type"] == 24} == {"MOTORBOAT12", "SHIP13"}
