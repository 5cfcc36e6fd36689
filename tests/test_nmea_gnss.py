"""The NMEA GNSS driver on real receiver logs (gpsd corpus), fuzz, UDP loopback and a pty."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import math
import os
import random
import socket

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from drivers.nmea_gnss import NmeaGnssDriver, NmeaGnssOptions, NmeaStreamParser
from edge.config import Mount, SensorSpec
from edge.messages import Attitude, GnssFix, Message, TimeQuality, Velocity
from edge.outputs.nmea import checksum, sentence
from edge.plugins import build_registry
from tests.conftest import RECORDINGS

DATA = RECORDINGS / "nmea"
NS = 1_000_000_000


def load(rel: str) -> bytes:
    """A gpsd test log without its ``#`` comment lines (they are not part of the stream)."""
    lines = (DATA / rel).read_bytes().splitlines(keepends=True)
    return b"".join(line for line in lines if not line.startswith(b"#"))


def utc_ns(text: str) -> int:
    t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    return int(t.timestamp()) * NS + t.microsecond * 1000


def host_ns(y: int, mo: int, d: int, h: int = 12, mi: int = 0, s: int = 0) -> int:
    return int(dt.datetime(y, mo, d, h, mi, s, tzinfo=dt.timezone.utc).timestamp()) * NS


def parse_all(data: bytes, host: int, **kw: object) -> tuple[list[Message], NmeaStreamParser]:
    p = NmeaStreamParser("gnss", **kw)  # type: ignore[arg-type]
    return p.feed(data, host, final=True), p


# --- options and registration -----------------------------------------------------------

def test_options_need_exactly_one_source() -> None:
    assert NmeaGnssOptions(listen="0.0.0.0:10111").port is None
    assert NmeaGnssOptions(port="/dev/ttyACM0", baud=9600, pps="/dev/pps0").baud == 9600
    for kw in ({}, {"listen": "127.0.0.1:10111", "port": "/dev/ttyACM0"}):
        with pytest.raises(ValidationError) as info:
            NmeaGnssOptions(**kw)
        text = str(info.value)
        assert "'listen'" in text
        assert "'port'" in text
    with pytest.raises(ValidationError):
        NmeaGnssOptions(listen="host:notaport")
    with pytest.raises(ValidationError):
        NmeaGnssOptions(listen="0.0.0.0:10111", bogus=1)
    assert NmeaGnssOptions(listen=":10111", talkers=["gp", "GN"]).talkers == ["GP", "GN"]


def test_registered_as_nmea_gnss() -> None:
    reg = build_registry(builtins=("drivers.nmea_gnss",), load_entry_points=False)
    entry = reg.drivers.get("nmea_gnss")
    assert entry.options is NmeaGnssOptions
    assert entry.factory is NmeaGnssDriver


# --- real logs ----------------------------------------------------------------------------

@pytest.mark.parametrize("log", ["gnss/ublox-zed-f9p-nmea.log", "gnss/ublox-neo-m9n-nmea.log",
                                 "gnss/st-teseo-liv4f.log"])
def test_fixes_match_gpsd_tpv(log: str) -> None:
    tpv = [json.loads(line) for line in (DATA / (log + ".chk.tpv")).read_text().splitlines()]
    tpv = [t for t in tpv if "lat" in t and "time" in t]
    expected = {(utc_ns(t["time"]), round(t["lat"], 7), round(t["lon"], 7)) for t in tpv}
    out, p = parse_all(load(log), utc_ns(tpv[0]["time"]))
    fixes = [m for m in out if isinstance(m, GnssFix)]
    got = {(m.t_ns, round(m.lat_deg, 7), round(m.lon_deg, 7)) for m in fixes}
    assert got == expected
    assert all(m.time_quality == TimeQuality.SENSOR for m in fixes)
    assert p.counters["parse_error"] == 0
    # Spot-check the first epoch against the raw GGA of the u-blox F9P (Dunedin).
    if "f9p" in log:
        first = fixes[0]
        assert first.lat_deg == pytest.approx(-(45 + 52.65403 / 60), abs=1e-9)
        assert first.lon_deg == pytest.approx(170 + 30.00668 / 60, abs=1e-9)
        gga = [m for m in fixes if m.num_sats]
        assert gga[0].alt_m == pytest.approx(14.2)
        assert gga[0].num_sats == 12
        assert gga[0].hdop == pytest.approx(0.64)
        vel = [m for m in out if isinstance(m, Velocity)]
        assert vel[0].sog_mps == pytest.approx(0.025 * 1852 / 3600)
    if "liv4f" in log:
        assert p.counters["bad_checksum"] == 1  # the one GSV the file's notes mention


def test_hemisphere_headings_match_gpsd_att() -> None:
    lines = (DATA / "marine/hemi.log.chk").read_text().splitlines()
    att = [json.loads(line) for line in lines if line.startswith("{")]
    headings = [a["heading"] for a in att if a.get("class") == "ATT"]
    out, p = parse_all(load("marine/hemi.log"), host_ns(2018, 9, 7, 19, 40))
    ours = [math.degrees(m.heading_rad) for m in out if isinstance(m, Attitude)]
    assert ours == pytest.approx(headings, abs=1e-9)
    assert p.counters["no_heading"] > 100  # the empty $GPHDT,,T before the compass settles
    assert p.counters["no_fix"] > 100  # GGA quality 0 before the fix
    fixes = [m for m in out if isinstance(m, GnssFix)]
    assert fixes
    assert fixes[0].t_ns == host_ns(2018, 9, 7, 19, 40, 50)  # date from ZDA
    assert fixes[0].lat_deg == pytest.approx(42 + 21.8237733 / 60, abs=1e-9)
    assert fixes[0].lon_deg == pytest.approx(-(71 + 1.9411707 / 60), abs=1e-9)
    assert fixes[0].alt_m == pytest.approx(10.835)
    # HDT carries no time: it takes the epoch's time (that of the ZDA just before it).
    first_att = next(m for m in out if isinstance(m, Attitude))
    assert first_att.time_quality == TimeQuality.SENSOR
    assert first_att.t_ns == host_ns(2018, 9, 7, 19, 40, 58)


def test_coldboot_log_survives_and_counts_damage() -> None:
    out, p = parse_all(load("gnss/gp-320fw-2019-04-07-coldboot.log"), host_ns(2019, 4, 7))
    c = p.counters
    assert c["bad_checksum"] > 20
    assert c["missing_checksum"] > 0
    assert c["no_fix"] > 10  # void RMCs and GGA quality 0 give nothing
    fixes = [m for m in out if isinstance(m, GnssFix)]
    assert fixes
    for f in fixes:  # only the real fixes near Munich, never a 0,0 from a void sentence
        assert f.lat_deg == pytest.approx(48.14999, abs=1e-4)
        assert f.lon_deg == pytest.approx(11.58466, abs=1e-4)


def test_gps_week_rollover_date_falls_back_to_host_time() -> None:
    # After the cold boot the receiver says 1999-08-22: judged implausible, host time used.
    body = "GPRMC,000425.00,A,4808.9993,N,01135.0798,E,000.1,000.0,220899,003.0,E,A"
    host = host_ns(2019, 4, 7, 0, 4, 25)
    out, _ = parse_all((sentence(body) + "\r\n").encode(), host)
    fix = next(m for m in out if isinstance(m, GnssFix))
    assert fix.time_quality == TimeQuality.HOST
    assert fix.t_ns == host


@pytest.mark.parametrize("log", ["gnss/gp-320fw-2019-04-07-coldboot.log",
                                 "gnss/st-teseo-liv4f.log", "gnss/nmea-rtk.log",
                                 "marine/hemi.log", "ais/saab-r4.log"])
def test_any_split_of_the_stream_gives_the_same_messages(log: str) -> None:
    data = load(log)
    host = host_ns(2019, 4, 7)
    whole, _ = parse_all(data, host)
    rnd = random.Random(log)
    for _ in range(5):
        p = NmeaStreamParser("gnss")
        got: list[Message] = []
        i = 0
        while i < len(data):
            n = rnd.choice([1, 2, 3, 7, 50, 300])
            got += p.feed(data[i:i + n], host)
            i += n
        got += p.feed(b"", host, final=True)
        assert got == whole


# --- framing, checksums, time -------------------------------------------------------------

def test_framing_edge_cases() -> None:
    gga = sentence("GPGGA,120000.00,6326.2062,N,01023.5290,E,1,12,0.8,2.1,M,40.5,M,,")
    good = gga.encode()
    stream = (b"\x00\xffjunk" + b"$" + good + b"\r\n"  # doubled start
              + good + good + b"\n"  # two run together
              + b"$GPGGA," + b"9" * 500 + b"\r\n"  # over-long
              + good[:-2] + b"00\r\n"  # bad checksum
              + good.split(b"*")[0] + b"\r\n")  # no checksum
    out, p = parse_all(stream, host_ns(2025, 6, 1))
    assert len(out) == 3
    assert all(isinstance(m, GnssFix) and m.num_sats == 12 for m in out)
    assert p.counters["bad_checksum"] == 1
    assert p.counters["missing_checksum"] == 1
    assert p.counters["overlong"] == 1
    assert p.counters["garbage_bytes"] >= 6
    lax, p2 = parse_all(stream, host_ns(2025, 6, 1), require_checksum=False)
    assert len(lax) == 4
    assert p2.counters["missing_checksum"] == 1


def test_over_long_tail_is_dropped_while_streaming() -> None:
    p = NmeaStreamParser("gnss")
    assert p.feed(b"$GPGGA", 0) == []
    for _ in range(100):
        assert p.feed(b"," * 50, 0) == []
    assert p.counters["overlong"] > 0
    assert len(p._tail) <= p.max_line


def test_date_from_host_then_rmc_and_midnight_rollover() -> None:
    host = host_ns(2025, 6, 1, 23, 59, 59)
    p = NmeaStreamParser("gnss", clock_tolerance_s=400 * 86400.0)

    def feed(body: str, h: int = host) -> list[Message]:
        return p.feed((sentence(body) + "\r\n").encode(), h)

    gga = "GPGGA,{},6326.2062,N,01023.5290,E,1,12,0.8,2.1,M,40.5,M,,"
    # Before any RMC/ZDA: the host's date; a time just after midnight belongs to the next day.
    (f,) = feed(gga.format("235959.50"))
    assert f.t_ns == host_ns(2025, 6, 1, 23, 59, 59) + NS // 2
    (f,) = feed(gga.format("000000.50"), host + NS)
    assert f.t_ns == host_ns(2025, 6, 2, 0, 0, 0) + NS // 2
    # The receiver's own date wins, then rolls over at its midnight.
    out = feed("GPRMC,235958.00,A,6326.2062,N,01023.5290,E,3.2,87.0,100325,,,A",
               host + 2 * NS)
    vel = next(m for m in out if isinstance(m, Velocity))
    assert vel.t_ns == host_ns(2025, 3, 10, 23, 59, 58)
    assert vel.time_quality == TimeQuality.SENSOR
    assert vel.cog_rad == pytest.approx(math.radians(87.0))
    assert vel.sog_mps == pytest.approx(3.2 * 1852 / 3600)
    (f,) = feed(gga.format("000001.00"), host + 5 * NS)
    assert f.t_ns == host_ns(2025, 3, 11, 0, 0, 1)
    p2 = NmeaStreamParser("gnss", clock_tolerance_s=400 * 86400.0)
    p2.feed((sentence("GPZDA,235959.00,31,12,2024,00,00") + "\r\n").encode(), host)
    (f,) = p2.feed((sentence(gga.format("000000.00")) + "\r\n").encode(), host + NS)
    assert f.t_ns == host_ns(2025, 1, 1, 0, 0, 0)
    assert f.time_quality == TimeQuality.SENSOR
    # With the default tolerance that date is implausible: host receive time instead.
    p3 = NmeaStreamParser("gnss")
    (f,) = p3.feed((sentence("GPRMC,235958.00,A,6326.2062,N,01023.5290,E,3.2,87.0,100325,,,A")
                    + "\r\n").encode(), host)[:1]
    assert f.time_quality == TimeQuality.HOST
    assert f.t_ns == host


def test_void_and_no_fix_sentences_give_nothing() -> None:
    bodies = ["GPRMC,235948.00,V,0000.0000,N,00000.0000,E,,,161206,,,N",
              "GPGGA,235952.00,0000.0000,N,00000.0000,E,0,00,0.0,,M,,M,,",
              "GNGNS,003956.00,4552.65403,S,17030.00668,E,NNNN,12,0.64,14.2,1.8,,,V",
              "GPVTG,,T,,M,,N,,K,N", "GPHDT,,T", "GPTHS,123.4,V", "GPZDA,,,,,,"]
    out, p = parse_all("".join(sentence(b) + "\r\n" for b in bodies).encode(), 0)
    assert out == []
    assert p.counters["parse_error"] == 0


def test_gns_ths_vtg_and_talker_filter() -> None:
    bodies = ["GNGNS,003956.00,4552.65403,S,17030.00668,E,RAN,12,0.64,14.2,1.8,,,V",
              "GNVTG,90.0,T,,M,10.0,N,18.5,K,A", "INTHS,271.25,A", "GPGGA,x"]
    data = "".join(sentence(b) + "\r\n" for b in bodies).encode()
    out, p = parse_all(data, host_ns(2019, 4, 12))
    fix, vel, att = out
    assert isinstance(fix, GnssFix)
    assert fix.quality == 4  # R: RTK fixed
    assert fix.lat_deg == pytest.approx(-45.8775671667, abs=1e-9)
    assert fix.alt_m == pytest.approx(14.2)
    assert isinstance(vel, Velocity)
    assert vel.cog_rad == pytest.approx(math.pi / 2)
    assert vel.t_ns == fix.t_ns  # untimed VTG takes the epoch's time
    assert isinstance(att, Attitude)
    assert math.degrees(att.heading_rad) == pytest.approx(271.25)
    assert p.counters["parse_error"] == 1  # the GGA with nothing in it
    only_gp, p2 = parse_all(data, host_ns(2019, 4, 12), talkers=["GP"])
    assert only_gp == []
    assert p2.counters["filtered"] == 3


def test_gga_and_gns_keep_geoid_and_differential_fields() -> None:
    host = host_ns(2020, 3, 18)
    rtk = b"$GNGGA,132819.60,4134.49795459,N,09345.03431408,W,4,10,0.9,278.161,M,-31.442,M,6.6,0133*6C\r\n"
    (f,) = parse_all(rtk, host)[0]
    assert isinstance(f, GnssFix)
    assert (f.quality, f.num_sats, f.hdop, f.alt_m) == (4, 10, 0.9, 278.161)
    assert (f.geoid_sep_m, f.diff_age_s, f.diff_station) == (-31.442, 6.6, "0133")
    gns = sentence("GNGNS,132819.70,4134.4979,N,09345.0343,W,RR,14,0.7,278.2,-31.4,1.2,0042,S")
    plain = sentence("GPGGA,132819.80,4134.4979,N,09345.0343,W,1,07,1.6,278.2,M,,M,,")
    odd = sentence("GPGGA,132819.90,4134.4979,N,09345.0343,W,2,07,1.6,278.2,M,-31.4,M,3,12a")
    out, p = parse_all(f"{gns}\r\n".encode(), host)
    (g,) = out
    assert (g.quality, g.num_sats, g.geoid_sep_m, g.diff_age_s, g.diff_station) == \
        (4, 14, -31.4, 1.2, "0042")
    (a,), _ = parse_all(f"{plain}\r\n".encode(), host)
    assert math.isnan(a.geoid_sep_m)
    assert math.isnan(a.diff_age_s)
    assert a.diff_station == ""
    (b,), p = parse_all(f"{odd}\r\n".encode(), host)
    assert (b.diff_age_s, b.diff_station) == (3.0, "")  # not a station id: left out
    assert p.counters["parse_error"] == 0


# --- fuzz -----------------------------------------------------------------------------------

_PIECES = [b"$", b"$$", b"!", b"*", b",", b"\r\n", b"\n", b"\x00", b"GPGGA", b"GPRMC",
           b"GNGNS", b"HEHDT", b"GPZDA", b"GPVTG", b"INTHS", b"A", b"V", b"N", b"E",
           b"4808.9993", b"01135.0798", b"000345.03", b"070419", b"1", b"0", b"*4E",
           b"999999999999", b"-", b".", b"\xff"]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400), st.integers(1, 64))
def test_random_bytes_never_raise(data: bytes, chunk: int) -> None:
    p = NmeaStreamParser("gnss", require_checksum=False)
    for i in range(0, len(data), chunk):
        for m in p.feed(data[i:i + chunk], host_ns(2019, 4, 7)):
            assert isinstance(m, (GnssFix, Velocity, Attitude))
    p.feed(b"", 0, final=True)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from(_PIECES), max_size=60), st.booleans())
def test_nmea_like_garbage_never_raises(pieces: list[bytes], lax: bool) -> None:
    p = NmeaStreamParser("gnss", require_checksum=not lax)
    text = b"".join(pieces)
    # Also give some of them a correct checksum so they reach the field parsers.
    fixed = b"".join(f"${body}*{checksum(body)}\r\n".encode()
                     for body in (part.decode() for part in text.split(b"$")
                                  if part.isascii() and b"*" not in part))
    for m in p.feed(text + fixed, host_ns(2019, 4, 7), final=True):
        assert isinstance(m, (GnssFix, Velocity, Attitude))
        if isinstance(m, GnssFix):
            assert -90 <= m.lat_deg <= 90
            assert -180 <= m.lon_deg <= 180


# --- transports -------------------------------------------------------------------------------

def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_driver(**opts: object) -> NmeaGnssDriver:
    return NmeaGnssDriver(SensorSpec("gnss", "nmea_gnss", Mount(), NmeaGnssOptions(**opts)))


async def _collect(driver: NmeaGnssDriver, send: object, want: int) -> list[Message]:
    got: list[Message] = []
    done = asyncio.Event()

    def publish(m: Message) -> None:
        got.append(m)
        if len(got) >= want:
            done.set()

    task = asyncio.create_task(driver.run(publish))
    try:
        for _ in range(500):  # until the socket is bound or the port open
            if "listen" in driver.notes or "port" in driver.notes or task.done():
                break
            await asyncio.sleep(0.01)
        send()  # type: ignore[operator]
        await asyncio.wait_for(done.wait(), 5.0)
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    return got


EPOCH = [  # GGA first: the RMC's fix is then left out as a duplicate
    "GPGGA,{t},6326.2062,N,01023.5290,E,1,12,0.8,2.1,M,40.5,M,,",
    "GPRMC,{t},A,6326.2062,N,01023.5290,E,3.2,87.0,{d},,,A",
    "HCHDT,85.5,T",
]


def epoch_bytes() -> bytes:
    now = dt.datetime.now(dt.timezone.utc)
    t, d = now.strftime("%H%M%S.00"), now.strftime("%d%m%y")
    return "".join(sentence(b.format(t=t, d=d)) + "\r\n" for b in EPOCH).encode()


def test_udp_loopback() -> None:
    port = free_udp_port()
    driver = make_driver(listen=f"127.0.0.1:{port}")

    def send() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for line in epoch_bytes().splitlines(keepends=True):  # one sentence a datagram
                s.sendto(line, ("127.0.0.1", port))
            s.sendto(b"$GPHDT,90.0,T*00\r\n", ("127.0.0.1", port))  # bad checksum
            s.sendto(sentence("HCHDT,12.5,T").encode(), ("127.0.0.1", port))  # no CR LF

    got = asyncio.run(_collect(driver, send, 4))
    kinds = [type(m).__name__ for m in got]
    assert kinds == ["GnssFix", "Velocity", "Attitude", "Attitude"]
    assert got[0].time_quality == TimeQuality.SENSOR
    assert got[0].lat_deg == pytest.approx(63.43677, abs=1e-6)
    assert math.degrees(got[3].heading_rad) == pytest.approx(12.5)
    assert driver.counters["bad_checksum"] == 1
    assert driver.last_message_mono is not None
    assert driver.status()["counters"]["sentences"] == 4


def test_udp_port_in_use_is_a_device_error() -> None:
    from edge.errors import DeviceOpenError

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        # Not SO_REUSEADDR on this one, so a second bind fails.
        driver = make_driver(listen=f"127.0.0.1:{s.getsockname()[1]}")
        with pytest.raises(DeviceOpenError):
            asyncio.run(driver.run(lambda m: None))


def test_serial_over_a_pseudo_terminal() -> None:
    master, slave = os.openpty()
    try:
        driver = make_driver(port=os.ttyname(slave), baud=115200)
        data = epoch_bytes()

        def send() -> None:
            for i in range(0, len(data), 17):  # arrives in pieces, like a UART
                os.write(master, data[i:i + 17])

        got = asyncio.run(_collect(driver, send, 3))
        assert [type(m).__name__ for m in got] == ["GnssFix", "Velocity", "Attitude"]
        assert got[0].lon_deg == pytest.approx(10.39215, abs=1e-6)
    finally:
        os.close(master)
        os.close(slave)


def test_missing_serial_port_is_a_device_error() -> None:
    from edge.errors import DeviceOpenError

    driver = make_driver(port="/dev/does-not-exist-nmea")
    with pytest.raises(DeviceOpenError):
        asyncio.run(driver.run(lambda m: None))
