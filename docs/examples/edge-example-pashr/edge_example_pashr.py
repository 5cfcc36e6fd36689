"""An attitude sensor speaking ``$PASHR`` over UDP (driver "pashr"): an example edge driver.

``$PASHR`` is the attitude sentence of the Applanix POS MV and of most marine motion
reference units and GNSS/INS boxes that emulate it (Hemisphere, SBG, Xsens, ...)::

    $PASHR,085335.000,224.19,T,-01.26,+00.83,+00.00,0.101,0.113,0.267,1,0*06
           time of day, heading, T (true), roll, pitch, heave, roll/pitch/heading accuracy,
           aiding status, IMU status

Roll is positive port side up and pitch positive bow up, the signs of the vessel's FRD body
frame, so the angles go into :class:`edge.messages.Attitude` unchanged (in radians); the
daemon feeds them to the navigation history, where they place targets and level the
antenna's lever arm. pynmea2 parses the sentence (its ``ASHRATT`` type). A sentence with no
or a bad checksum, no true heading, or an angle out of range is counted and dropped.

The sentence carries only a time of day: the date is the host's (the nearest midnight to
the receive time), and the result is judged against the host clock like every other
sensor's time (:func:`edge.timebase.judge_sensor_clock`).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
import math
from collections import Counter
from typing import Any, ClassVar

import pynmea2
from pydantic import BaseModel, ConfigDict, Field, field_validator
from pynmea2.types.proprietary.ash import ASHRATT

from edge.config import SensorSpec
from edge.driver import Driver, Publish
from edge.errors import DeviceOpenError
from edge.hookspecs import hookimpl
from edge.messages import Attitude, Message
from edge.timebase import judge_sensor_clock
from edge.udp import open_receiver, parse_hostport

_LOG = logging.getLogger(__name__)

NS = 1_000_000_000
DAY_NS = 86_400 * NS
STREAM = "nmea"


class PashrOptions(BaseModel):
    """The sensor block's own keys (besides ``driver``, ``mount`` and ``enabled``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    # Not one of the roles the daemon acts on (lidar, camera, gnss): attitude messages are
    # routed by their type. It says what the sensor is in the status and to config checks.
    ROLE: ClassVar[str] = "attitude"

    listen: str = Field(description="UDP host:port the unit sends to, e.g. 0.0.0.0:5602")
    rate_hz: float = Field(10.0, gt=0, le=200,
                           description="the unit's configured output rate; silent for 1.5 "
                                       "periods, the sensor is reported missing")
    clock_tolerance_s: float = Field(86_400.0, gt=0,
                                     description="a time this far from the host's is not "
                                                 "trusted (host receive time instead)")

    @field_validator("listen")
    @classmethod
    def _hostport(cls, v: str) -> str:
        parse_hostport(v)  # "host:port", the port required
        return v


def _time_of_day_ns(t: dt.time) -> int:
    return ((t.hour * 60 + t.minute) * 60 + t.second) * NS + t.microsecond * 1000


def _nearest_day(tod_ns: int, rx_ns: int) -> int:
    """The UTC instant with time of day ``tod_ns`` nearest the receive time."""
    utc = rx_ns - rx_ns % DAY_NS + tod_ns
    if utc - rx_ns > DAY_NS // 2:
        utc -= DAY_NS
    elif rx_ns - utc > DAY_NS // 2:
        utc += DAY_NS
    return utc


class PashrDecoder:
    """The driver's :class:`edge.driver.Decoder`: one UDP datagram (one or more sentences)
    in, Attitude messages out; whatever is wrong with the bytes goes to ``counters``."""

    def __init__(self, sensor: str, counters: Counter[str], clock_tolerance_s: float) -> None:
        self.sensor = sensor
        self.counters = counters
        self.clock_tolerance_s = clock_tolerance_s

    def feed(self, stream: str, payload: bytes, rx_ns: int) -> list[Message]:
        if stream != STREAM:
            self.counters["unknown_stream"] += 1
            return []
        out: list[Message] = []
        for line in payload.splitlines():
            line = line.strip()
            if line:
                self._sentence(line, rx_ns, out)
        return out

    def _sentence(self, line: bytes, rx_ns: int, out: list[Message]) -> None:
        try:
            msg = pynmea2.parse(line.decode("ascii"), check=True)
        except (UnicodeDecodeError, pynmea2.ParseError):
            self.counters["malformed"] += 1
            return
        if not isinstance(msg, ASHRATT):
            self.counters["ignored"] += 1
            return
        try:
            att = self._attitude(msg, rx_ns)
        except (ValueError, TypeError, AttributeError) as err:  # a field pynmea2 cannot read
            self.counters["bad_fields"] += 1
            _LOG.debug("%s: %r: %s", self.sensor, line, err)
            return
        if att is not None:
            self.counters["sentences"] += 1
            out.append(att)

    def _attitude(self, msg: Any, rx_ns: int) -> Attitude | None:
        heading, roll, pitch = msg.true_heading, msg.roll, msg.pitch
        if msg.is_true_heading != "T" or heading is None or msg.timestamp is None:
            self.counters["no_true_heading"] += 1
            return None
        angles = (heading, roll or 0.0, pitch or 0.0)
        if not all(map(math.isfinite, angles)) or not 0.0 <= heading <= 360.0 \
                or abs(angles[1]) > 180.0 or abs(angles[2]) > 90.0:
            self.counters["out_of_range"] += 1
            return None
        utc = _nearest_day(_time_of_day_ns(msg.timestamp), rx_ns)
        verdict = judge_sensor_clock(utc, rx_ns, self.clock_tolerance_s)
        return Attitude(self.sensor, utc + verdict.offset_ns, math.radians(heading % 360.0),
                        None if roll is None else math.radians(roll),
                        None if pitch is None else math.radians(pitch),
                        time_quality=verdict.quality)


class PashrDriver(Driver):
    """Listens on UDP and publishes one Attitude per valid sentence."""

    streams = (STREAM,)  # recorded as <sensor>/nmea; ``listen`` is its port (replay)

    def __init__(self, spec: SensorSpec) -> None:
        super().__init__(spec)
        if not isinstance(spec.options, PashrOptions):
            raise TypeError(f"{spec.name}: expected PashrOptions, got {type(spec.options)}")
        self.options: PashrOptions = spec.options

    @property
    def expected_period_s(self) -> float:
        return 1.0 / self.options.rate_hz

    def make_decoder(self) -> PashrDecoder:
        return PashrDecoder(self.name, self.counters, self.options.clock_tolerance_s)

    async def run(self, publish: Publish) -> None:
        decoder = self.make_decoder()  # a restart starts clean
        host, port = parse_hostport(self.options.listen)

        def on_datagram(data: bytes, rx_ns: int) -> None:
            self.raw(STREAM, data, rx_ns)  # the recorder's copy, before decoding
            for msg in decoder.feed(STREAM, data, rx_ns):
                publish(msg)

        def on_error(exc: Exception) -> None:
            self.counters["socket_errors"] += 1

        try:
            transport, _, report = await open_receiver(host, port, on_datagram, on_error,
                                                       rcvbuf=256 * 1024)
        except OSError as err:  # the supervisor restarts us with backoff
            raise DeviceOpenError(f"{self.name}: cannot listen on {host}:{port}: {err}") from err
        self.notes["listen"] = f"{host}:{port}"
        self.notes["rcvbuf_granted"] = report.granted
        try:
            await asyncio.get_running_loop().create_future()  # until cancelled
        finally:
            transport.close()


@hookimpl
def edge_register_drivers(catalog: Any) -> None:
    catalog.add("pashr", PashrDriver, options=PashrOptions,
                summary="motion reference unit: $PASHR heading, roll, pitch over UDP")
