"""The AIS driver against gpsd's regression logs (tests/data/ais, BSD-2-Clause, see its
LICENSE-NOTE.md) and gpsd's own decodes of them, field by field; multi-part assembly; lost
parts, garbage and bad checksums counted; a UDP round trip through the real driver."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import random
import socket
from collections import defaultdict, deque
from pathlib import Path
from typing import Any

import pyais
import pytest

from drivers.ais import AisDecoder, AisDriver, AisOptions, position_of, report_time, static_of
from edge.config import Mount, SensorSpec
from edge.messages import AisPicture
from tests.conftest import free_udp_port

DATA = Path(__file__).resolve().parent / "data" / "ais"
LOGS = ("ais-18-27.log", "ais-raw-messages.log", "ait250.log", "saab-r4.log")
NS = 1_000_000_000
KNOT = 1852.0 / 3600.0
T0 = 1_750_000_020 * NS  # on a whole minute
POSITION = (1, 2, 3, 18, 19, 27)


def _lines(path: Path) -> list[bytes]:
    return [line for line in path.read_bytes().splitlines(keepends=True)
            if line.strip() and not line.startswith(b"#")]


def _decode_all(path: Path, **kw: Any) -> tuple[AisDecoder, list[tuple[Any, tuple[str, ...]]]]:
    dec = AisDecoder("ais", **kw)
    got: list[tuple[Any, tuple[str, ...]]] = []
    dec.on_decoded = lambda msg, sentences, rx: got.append((msg, sentences))
    for i, line in enumerate(_lines(path)):
        dec.feed("nmea", line, T0 + i * 10_000_000)
    return dec, got


def _gpsd_json(path: Path) -> dict[tuple[int, int], deque[dict[str, Any]]]:
    """gpsd's AIS records in order, per (type, MMSI): gpsd writes a record after later
    sentences at times, so the order per vessel is what lines them up; its regression output
    repeats some records, so a run of equal records counts once."""
    out: dict[tuple[int, int], deque[dict[str, Any]]] = defaultdict(deque)
    for line in path.read_text().splitlines():
        if line.startswith("{"):
            rec = json.loads(line)
            if rec.get("class") == "AIS":
                q = out[rec["type"], rec["mmsi"]]
                if not q or q[-1] != rec:
                    q.append(rec)
    return out


def _check_position(msg: Any, gpsd: dict[str, Any]) -> None:
    """Our SI mapping of a position report against gpsd's unscaled fields."""
    assert gpsd["scaled"] is False
    pos = position_of(msg)
    t = gpsd["type"]
    scale = 600.0 if t == 27 else 600_000.0  # 1/10 min (type 27) or 1/10000 min
    if gpsd["lat"] == 91 * scale or gpsd["lon"] == 181 * scale:
        assert pos is None
        return
    assert pos is not None
    # pyais rounds degrees to 6 decimals (0.1 m; the field's step is 1/10000 min, 0.19 m)
    assert pos.lat_deg == pytest.approx(gpsd["lat"] / scale, abs=5.1e-7)
    assert pos.lon_deg == pytest.approx(gpsd["lon"] / scale, abs=5.1e-7)
    if t == 27:
        speed = math.nan if gpsd["speed"] == 63 else gpsd["speed"] * KNOT
        course = math.nan if gpsd["course"] == 511 else math.radians(gpsd["course"])
    else:
        speed = math.nan if gpsd["speed"] == 1023 else gpsd["speed"] / 10 * KNOT
        course = math.nan if gpsd["course"] == 3600 else math.radians(gpsd["course"] / 10)
        # 511: not available; 360-510 are no heading either (gpsd passes them on as sent)
        heading = math.nan if gpsd["heading"] >= 360 else math.radians(gpsd["heading"])
        assert pos.heading_rad == pytest.approx(heading, abs=1e-9, nan_ok=True)
        assert pos.second == gpsd["second"]
    assert pos.sog_mps == pytest.approx(speed, abs=1e-6, nan_ok=True)
    assert pos.cog_rad == pytest.approx(course, abs=1e-6, nan_ok=True)
    if "status" in gpsd:
        assert pos.nav_status == gpsd["status"]


def _check_static(msg: Any, gpsd: dict[str, Any]) -> None:
    s = static_of(msg)
    assert s is not None
    if gpsd["type"] != 24:
        assert s.name == gpsd["shipname"].strip()
    if "shiptype" in gpsd and s.ship_type is not None:
        assert s.ship_type == gpsd["shiptype"]
        assert s.length_m == gpsd["to_bow"] + gpsd["to_stern"]
        assert s.width_m == gpsd["to_port"] + gpsd["to_starboard"]
        # the antenna's place, where both of its distances are known (0: not available)
        known_l = gpsd["to_bow"] and gpsd["to_stern"]
        assert s.to_bow_m == (gpsd["to_bow"] if known_l else None)
        assert s.to_port_m == (gpsd["to_port"] if gpsd["to_port"] and gpsd["to_starboard"]
                               else None)


@pytest.mark.parametrize("log", LOGS)
def test_gpsd_logs_decode_as_gpsd_decodes_them(log):
    dec, got = _decode_all(DATA / log)
    gpsd = _gpsd_json(DATA / f"{log}.chk")
    compared = 0
    last: dict[tuple[int, int], tuple[str, ...]] = {}
    for msg, sentences in got:
        t = int(msg.msg_type)
        key = (t, int(msg.mmsi))
        if last.get(key) == sentences:  # the same message again: one run, as gpsd's
            continue
        last[key] = sentences
        if t == 24:  # gpsd holds part A back until part B: compared in the table below
            continue
        queue = gpsd.get(key)
        assert queue, f"gpsd has no decode of {sentences}"
        rec = queue.popleft()
        if t in POSITION:
            _check_position(msg, rec)
            compared += 1
        if t in (5, 19):
            _check_static(msg, rec)
            compared += 1
    left = [r for q in gpsd.values() for r in q if r["type"] != 24]
    assert not left, f"gpsd decoded messages we did not: {left[:3]}"
    assert compared > 0
    # type 24: gpsd reports A and B together; our table merged the same name, type and size
    for q_rec in _gpsd_json(DATA / f"{log}.chk").values():
        for rec in q_rec:
            if rec["type"] == 24 and "shipname" in rec and rec["mmsi"] in dec.vessels:
                e = dec.vessels[rec["mmsi"]]
                assert e.name == rec["shipname"].strip()
                assert e.ship_type == rec["shiptype"]
                assert e.length_m == rec["to_bow"] + rec["to_stern"]
    assert dec.counters["bad_checksum"] == 0


def test_sample_aivdm_against_gpsdecode():
    """gpsd's canonical sample, every message type, against ``gpsdecode -c`` (pipe fields)."""
    dec, got = _decode_all(DATA / "sample.aivdm")
    ours = [(m, s) for m, s in got if int(m.msg_type) in (*POSITION, 5)
            and not s[0].startswith("!AIVDO")]
    rows = [r.split("|") for r in (DATA / "sample.aivdm.chk").read_text().splitlines()
            if r.split("|")[0] in {"1", "2", "3", "5", "18", "19", "27"}]
    assert [(int(r[0]), int(r[2])) for r in rows] == [
        (int(m.msg_type), int(m.mmsi)) for m, _ in ours]
    for (msg, _), r in zip(ours, rows, strict=True):
        t = int(r[0])
        if t in (1, 2, 3):
            rec = {"type": t, "scaled": False, "status": int(r[3]), "speed": int(r[5]),
                   "lon": int(r[7]), "lat": int(r[8]), "course": int(r[9]),
                   "heading": int(r[10]), "second": int(r[11])}
        elif t in (18, 19):
            rec = {"type": t, "scaled": False, "speed": int(r[4]), "lon": int(r[6]),
                   "lat": int(r[7]), "course": int(r[8]), "heading": int(r[9]),
                   "second": int(r[10])}
        elif t == 27:
            rec = {"type": t, "scaled": False, "status": int(r[3]), "lon": int(r[5]),
                   "lat": int(r[6]), "speed": int(r[7]), "course": int(r[8])}
        else:
            rec = {"type": 5}
        if t in POSITION:
            _check_position(msg, rec)
        if t == 19:
            _check_static(msg, {"type": 19, "shipname": r[12], "shiptype": int(r[13]),
                                "to_bow": int(r[14]), "to_stern": int(r[15]),
                                "to_port": int(r[16]), "to_starboard": int(r[17])})
        if t == 5:
            _check_static(msg, {"type": 5, "shipname": r[6], "shiptype": int(r[7]),
                                "to_bow": int(r[8]), "to_stern": int(r[9]),
                                "to_port": int(r[10]), "to_starboard": int(r[11])})
    # the two type 24 A+B pairs gpsdecode merged: the same name, type and size in our table
    for r in (DATA / "sample.aivdm.chk").read_text().splitlines():
        f = r.split("|")
        if f[0] == "24":
            e = dec.vessels[int(f[2])]
            assert (e.name, e.ship_type, e.length_m, e.width_m) == (
                f[3], int(f[4]), int(f[9]) + int(f[10]), int(f[11]) + int(f[12]))
    # the fragment without its first part and the garbled lines: counted, nothing raised
    assert dec.counters["garbage"] >= 1
    assert dec.counters["own_ship"] == 3


# --- synthetic messages ----------------------------------------------------------------------

def _pos(mmsi: int = 257000001, lat: float = 63.44, lon: float = 10.4, speed: float = 8.0,
         course: float = 90.0, second: int = 20, msg_type: int = 1, **kw: Any) -> list[str]:
    data = {"msg_type": msg_type, "repeat": 0, "mmsi": mmsi, "status": 0, "turn": 0,
            "speed": speed, "accuracy": 1, "lon": lon, "lat": lat, "course": course,
            "heading": int(course) % 360, "second": second, "maneuver": 0, "raim": 0,
            "radio": 0, **kw}
    return pyais.encode_dict(data, sentence_type="VDM")


def _static5(mmsi: int = 257000001, name: str = "NORDLYS", seq: int = 3) -> list[str]:
    return pyais.encode_dict({"msg_type": 5, "repeat": 0, "mmsi": mmsi, "ais_version": 2,
                              "imo": 9000001, "callsign": "LAAA", "shipname": name,
                              "ship_type": 60, "to_bow": 80, "to_stern": 40, "to_port": 9,
                              "to_starboard": 11, "epfd": 1, "month": 1, "day": 1, "hour": 0,
                              "minute": 0, "draught": 5.0, "destination": "BERGEN", "dte": 0},
                             sentence_type="VDM", seq_id=seq)


def _feed(dec: AisDecoder, lines: list[str], t: int) -> list[Any]:
    return dec.feed("nmea", "".join(s + "\r\n" for s in lines).encode(), t)


def _last_picture(out: list[Any]) -> AisPicture:
    pics = [m for m in out if isinstance(m, AisPicture)]
    assert pics
    return pics[-1]


def test_position_and_static_make_one_named_vessel_in_si_units():
    dec = AisDecoder("ais")
    t = T0 + 25 * NS + 300_000_000  # second 25 of the minute, 0.3 s in
    parts = _static5()
    assert len(parts) == 2  # type 5 is a two-sentence message
    assert _feed(dec, parts, t) == []  # no position yet: nothing to publish
    pic = _last_picture(_feed(dec, _pos(second=23), t + 1))
    (v,) = pic.vessels
    assert v.mmsi == 257000001
    assert v.name == "NORDLYS"
    assert (v.length_m, v.width_m, v.ship_type) == (120.0, 20.0, 60)
    assert v.sog_mps == pytest.approx(8.0 * KNOT)
    assert v.cog_rad == pytest.approx(math.pi / 2)
    assert v.heading_rad == pytest.approx(math.pi / 2)
    assert v.t_ns == T0 + 23 * NS  # dated by its UTC second, 2.3 s before reception
    assert v.sentences[0].startswith("!AIVDM,1,1")
    assert v.sentences[1:] == tuple(parts)  # the static report forwarded as received
    assert pic.sensor == "ais"


def test_not_available_values_become_nan():
    dec = AisDecoder("ais")
    pic = _last_picture(_feed(dec, _pos(speed=102.3, course=360.0, heading=511, second=60),
                              T0))
    (v,) = pic.vessels
    assert math.isnan(v.sog_mps)
    assert math.isnan(v.cog_rad)
    assert math.isnan(v.heading_rad)
    assert v.t_ns == T0  # second 60: not available, dated at reception
    assert _feed(dec, _pos(mmsi=257000002, lat=91.0, lon=181.0), T0 + NS) == []
    assert dec.counters["no_position"] == 1


def test_report_time_uses_the_second_only_when_plausible():
    assert T0 % (60 * NS) == 0
    rx = T0 + 7 * NS + 500_000_000  # second 7.5 of the minute
    assert report_time(rx, 5, 10.0) == (rx - 2 * NS - 500_000_000, True)
    assert report_time(rx, 7, 10.0) == (rx - 500_000_000, True)
    assert report_time(rx, 50, 10.0) == (rx, False)  # 17 s back: clocks apart
    assert report_time(rx, 8, 10.0) == (rx, False)  # 59 s back, i.e. from the future
    assert report_time(rx, 58, 10.0) == (rx - 9 * NS - 500_000_000, True)  # over the minute
    assert report_time(rx, 60, 10.0) == (rx, False)


def test_multipart_assembly_by_count_id_and_channel():
    dec = AisDecoder("ais", datagrams=True)
    _feed(dec, _pos(), T0)
    a = _static5(name="ALFA", seq=1)
    b = _static5(mmsi=257000002, name="BRAVO", seq=2)
    # interleaved parts of two messages, each part in its own datagram
    for i, line in enumerate((a[0], b[0], b[1], a[1])):
        dec.feed("nmea", line.encode() + b"\r\n", T0 + (i + 1) * 1_000_000)
    assert dec.vessels[257000001].name == "ALFA"
    assert dec.vessels[257000002].name == "BRAVO"
    assert dec.counters["fragments_lost"] == 0


def test_parts_lost_halfway_are_dropped_and_counted_after_the_timeout():
    dec = AisDecoder("ais", fragment_timeout_s=2.0)
    a = _static5(name="ALFA", seq=1)
    _feed(dec, a[:1], T0)  # its second part never comes
    assert dec.assembler.pending == 1
    dec.poll(T0 + NS)
    assert dec.counters["fragments_lost"] == 0
    dec.poll(T0 + 3 * NS)
    assert dec.counters["fragments_lost"] == 1
    assert dec.assembler.pending == 0
    _feed(dec, a[1:], T0 + 4 * NS)  # a second part without its first
    assert dec.counters["fragments_lost"] == 2
    b = _static5(name="BRAVO", seq=1)
    _feed(dec, [a[0], *b], T0 + 5 * NS)  # a first part overtaken by a new message, same id
    assert dec.counters["fragments_lost"] == 3
    assert dec.vessels[257000001].name == "BRAVO"
    _feed(dec, _pos(), T0 + 6 * NS)
    assert dec.counters["position_reports"] == 1  # and the stream goes on


def test_garbage_bad_checksums_and_other_sentences_are_counted_once_logged(caplog):
    dec = AisDecoder("ais", datagrams=False)
    good = _pos()[0]
    bad = good[:-2] + ("00" if good[-2:] != "00" else "11")
    rng = random.Random(5)
    junk = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 120))) for _ in range(200)]
    with caplog.at_level(logging.WARNING, logger="drivers.ais.decoder"):
        for chunk in junk:
            dec.feed("nmea", chunk, T0)
        dec.feed("nmea", b"\r\n", T0)
        for _ in range(5):
            dec.feed("nmea", (bad + "\r\n").encode(), T0)
            dec.feed("nmea", (good[:good.rfind("*")] + "\r\n").encode(), T0)
            dec.feed("nmea", b"$GPRMC,194907.00,A,5241.99815,N,00517.56525,E,0.005,,010809,,,"
                             b"A*7B\r\n", T0)
            dec.feed("nmea", b"!AIVDM,1,1,,A,15M67F,0,0*00\r\n", T0)
            dec.feed("nmea", b"!AIVDM,1,1,,A,\xff\xfe,0*00\r\n", T0)
            dec.feed("nmea", b"!AIVDM,3,5,,A,15M67F,0*" + b"%02X\r\n" % 0, T0)
        dec.feed("nmea", (good + "\r\n").encode(), T0 + NS)
    c = dec.counters
    assert c["bad_checksum"] >= 5
    assert c["missing_checksum"] >= 5
    assert c["other_sentences"] >= 5
    assert c["malformed"] + c["bad_checksum"] >= 10
    assert c["garbage"] > 0
    assert c["position_reports"] >= 1  # the good one after all that
    assert 257000001 in dec.vessels
    kinds = [r.getMessage().split(":")[1].split("(")[0].strip() for r in caplog.records]
    assert len(kinds) == len(set(kinds)), kinds  # at most once per kind
    assert len(caplog.records) <= 8


def test_a_serial_stream_split_anywhere_decodes_the_same():
    data = b"".join(line for line in _lines(DATA / "ais-raw-messages.log"))
    whole, _ = _decode_all(DATA / "ais-raw-messages.log")
    dec = AisDecoder("ais", datagrams=False)
    rng = random.Random(1)
    i = 0
    while i < len(data):
        n = rng.randrange(1, 40)
        dec.feed("nmea", data[i:i + n], T0)
        i += n
    assert {m: e.name for m, e in dec.vessels.items()} == {
        m: e.name for m, e in whole.vessels.items()}
    assert dec.counters["position_reports"] == whole.counters["position_reports"]


def test_vessels_expire_by_motion_and_pictures_are_rate_limited():
    dec = AisDecoder("ais", expire_s=360.0, expire_moving_s=90.0, max_rate_hz=5.0)
    out = []
    for i in range(20):  # 20 reports in 0.1 s: one picture, the rest held back
        out += _feed(dec, _pos(mmsi=257000100 + i, second=60), T0 + i * 5_000_000)
    assert len(out) == 1
    later = dec.poll(T0 + 300_000_000)  # the held-back latest goes out at the next chance
    assert len(later) == 1
    assert len(later[0].vessels) == 20
    _feed(dec, _pos(mmsi=257000200, speed=0.0, second=60), T0 + NS)  # at anchor
    pic = _last_picture(dec.poll(T0 + 100 * NS) or [dec.picture(T0 + 100 * NS)])
    assert {v.mmsi for v in pic.vessels} == {257000200}  # the moving ones went after 90 s
    assert dec.counters["expired"] == 20
    dec.poll(T0 + 400 * NS)
    assert not any(e.vessel for e in dec.vessels.values())


def test_own_ship_vdo_is_counted_not_a_target():
    dec = AisDecoder("ais", keep_own_ship=True)
    vdo = pyais.encode_dict({"msg_type": 18, "mmsi": 257999999, "speed": 5.0, "lon": 10.4,
                             "lat": 63.44, "course": 10.0, "heading": 10, "second": 60},
                            sentence_type="VDO")
    out = _feed(dec, vdo, T0)
    assert not [v for m in out for v in m.vessels]
    assert dec.counters["own_ship"] == 1
    assert dec.own is not None
    assert dec.own.mmsi == 257999999


def test_options_need_exactly_one_source():
    with pytest.raises(ValueError, match="exactly one"):
        AisOptions()
    with pytest.raises(ValueError, match="exactly one"):
        AisOptions(listen="127.0.0.1:10110", port="/dev/ttyUSB0")
    with pytest.raises(ValueError, match="surprise"):
        AisOptions(listen="127.0.0.1:10110", surprise=1)


def test_registered_as_driver_ais():
    from edge.plugins import build_registry

    entry = build_registry(load_entry_points=False).drivers.get("ais")
    assert entry.options is AisOptions


def test_udp_round_trip_through_the_driver():
    port = free_udp_port()
    driver = AisDriver(SensorSpec("ais", "ais", Mount(),
                                  AisOptions(listen=f"127.0.0.1:{port}", idle_publish_s=5.0)))

    async def main() -> list[AisPicture]:
        got: list[AisPicture] = []
        task = asyncio.create_task(driver.run(got.append))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for _ in range(100):  # until it is bound
                await asyncio.sleep(0.02)
                if "listen" in driver.notes:
                    break
            part1, part2 = _static5(name="ROUND TRIP", seq=7)
            tx.sendto((part1 + "\r\n").encode(), ("127.0.0.1", port))
            tx.sendto((part2 + "\r\n").encode(), ("127.0.0.1", port))
            tx.sendto(b"\x00garbage\r\n", ("127.0.0.1", port))
            tx.sendto(("\r\n".join(_pos(second=60)) + "\r\n").encode(), ("127.0.0.1", port))
            for _ in range(200):
                await asyncio.sleep(0.02)
                if any(p.vessels for p in got):
                    break
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return got

    got = asyncio.run(main())
    (v,) = next(p for p in got if p.vessels).vessels
    assert (v.mmsi, v.name) == (257000001, "ROUND TRIP")
    st = driver.status()
    assert st["counters"]["garbage"] == 1
    assert st["vessels"] == 1
