"""The simulated GNSS: sentences parse with checksums, match the truth, arrive over UDP."""

from __future__ import annotations

import asyncio
import calendar
import math
import socket

import pydantic
import pynmea2
import pytest

from edge.config import Mount
from edge.outputs.nmea import checksum, format_lat, format_lon, sentence
from simulators.clock import NS, SimClock
from simulators.device import SimDeviceSpec
from simulators.nmea_gnss import LATLON_DECIMALS, NmeaGnssSim, NmeaGnssSimOptions
from simulators.runner import parse_scenario
from simulators.world import World
from tests.conftest import drain_into

T0 = 1_750_000_000 * NS


def make(own: dict | None = None, mount: Mount | None = None, target: str | None = None,
         speed: float = 0, **opts: object) -> NmeaGnssSim:
    sc = parse_scenario({"origin": {"lat": -41.29, "lon": 174.78, "alt": 25.0},
                         "own_ship": own or {}})
    clock = SimClock(T0, speed=speed)
    spec = SimDeviceSpec("gnss", "nmea_gnss", mount or Mount(x=1.0, y=-0.5, z=-3.0), target,
                         NmeaGnssSimOptions(**opts))
    return NmeaGnssSim(spec, World(sc, T0), clock)


def test_checksum_known_answer() -> None:
    # the crafted example from marine-outputs.md
    assert checksum("HCHDT,85.5,T") == "11"
    assert sentence("GPZDA,120000.00,01,06,2025,00,00") == \
        "$GPZDA,120000.00,01,06,2025,00,00*67"


def fmt_lat(lat: float) -> tuple[str, str]:
    return format_lat(lat, LATLON_DECIMALS)


def fmt_lon(lon: float) -> tuple[str, str]:
    return format_lon(lon, LATLON_DECIMALS)


def test_lat_lon_fields() -> None:
    assert fmt_lat(-0.5) == ("0030.000000", "S")
    assert fmt_lat(63.4399999999) == ("6326.400000", "N")  # rounds up into the next minute
    assert fmt_lon(-179.9999999999) == ("18000.000000", "W")
    assert fmt_lon(10.4) == ("01024.000000", "E")


def test_sentences_parse_and_match_truth() -> None:
    own = {"heading_deg": 135.0, "speed_mps": 3.0, "turn_rate_deg_s": 1.5,
           "waves": {"roll_amp_deg": 6.0, "pitch_amp_deg": 3.0, "heave_amp_m": 0.5,
                     "period_s": 5.0}}
    dev = make(own)
    for k in (0, 7, 123):
        t = dev.epoch_ns(k)
        lines = dev.sentences(t)
        assert [ln[3:6] for ln in lines] == ["GGA", "RMC", "ZDA", "HDT"]
        msgs = []
        for ln in lines:
            assert ln.endswith("\r\n")
            assert len(ln) <= 82, ln
            msgs.append(pynmea2.parse(ln.strip(), check=True))
        gga, rmc, zda, hdt = msgs
        truth = dev.world.point_ned(t, [1.0, -0.5, -3.0])
        for m in (gga, rmc):
            fix = dev.world.frame.geodetic_to_ned(m.latitude, m.longitude, 0.0)
            assert math.hypot(*(fix[:2] - truth[:2])) < 0.01
        assert gga.talker == "GP"
        assert hdt.talker == "HC"
        assert rmc.status == "A"
        # GGA altitude is MSL; by default the geoid sits at the origin's alt (the sea surface)
        assert float(gga.altitude) == pytest.approx(-truth[2], abs=0.01)
        assert float(gga.geo_sep) == pytest.approx(25.0)
        heading = math.degrees(float(dev.world.own_state(t)["heading"])) % 360
        assert float(hdt.heading) == pytest.approx(heading, abs=0.006)
        dt = zda.datetime
        assert calendar.timegm(dt.utctimetuple()) * NS + dt.microsecond * 1000 == t
        assert rmc.datestamp.strftime("%d%m%y") == zda.datetime.strftime("%d%m%y")
        # SOG/COG of the antenna: the ship's speed give or take the wave motion at the mast
        assert float(rmc.spd_over_grnd) / 1.943844 == pytest.approx(3.0, abs=0.8)


def test_straight_track_sog_cog_exact_without_waves() -> None:
    dev = make({"heading_deg": 250.0, "speed_mps": 4.0})
    rmc = pynmea2.parse(dev.sentences(dev.epoch_ns(42))[1].strip(), check=True)
    assert float(rmc.spd_over_grnd) == pytest.approx(4.0 * 3600 / 1852, abs=0.001)
    assert float(rmc.true_course) == pytest.approx(250.0, abs=0.01)


def test_epochs_on_the_centisecond_grid() -> None:
    dev = make(rate_hz=3)
    ts = [dev.epoch_ns(k) for k in range(7)]
    assert all(t % 10_000_000 == 0 for t in ts)
    assert ts[3] - ts[0] == NS


def test_options_are_checked() -> None:
    for bad in ({"rate_hz": 20}, {"rate_hz": 0.5}, {"sentences": []}, {"talker": "G"},
                {"bogus": 1}):
        with pytest.raises(pydantic.ValidationError):
            NmeaGnssSimOptions(**bad)


def test_device_delivers_sentences_over_udp(udp_port: int) -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", udp_port))
    rx.setblocking(False)
    got: list[bytes] = []

    async def main() -> None:
        dev = make({"speed_mps": 2.0}, target=f"127.0.0.1:{udp_port}", speed=20.0, rate_hz=10)
        loop = asyncio.get_running_loop()

        drain = drain_into(rx, got)
        loop.add_reader(rx.fileno(), drain)
        task = asyncio.ensure_future(dev.run())
        await dev.clock.sleep_until(T0 + 2 * NS)  # 0.1 s of wall time at speed 20
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await asyncio.sleep(0.02)
        drain()
        loop.remove_reader(rx.fileno())

    try:
        asyncio.run(main())
    finally:
        rx.close()
    assert len(got) >= 40  # about 20 epochs x 4 sentences
    for data in got:
        text = data.decode("ascii")
        assert text.startswith("$")
        assert text.endswith("\r\n")
        assert len(text) <= 82
        pynmea2.parse(text.strip(), check=True)
    ggas = [pynmea2.parse(d.decode().strip()) for d in got if d[3:6] == b"GGA"]
    assert len({g.timestamp for g in ggas}) == len(ggas)
