"""Options of the AIS receiver driver ("ais"): where the sentences come from, and how long
vessels and half-received messages are kept."""

from __future__ import annotations

from typing import ClassVar

from pydantic import ConfigDict, Field

from edge.udp import ListenOrPort

DEFAULT_UDP_PORT = 10110  # the NMEA-over-UDP convention AIS receivers (dAISy, Quark-elec) use


class AisOptions(ListenOrPort):
    """Exactly one of ``listen`` (UDP) or ``port`` (serial).

    The expiry defaults follow ITU-R M.1371's reporting intervals: a class A ship at anchor or
    moored, and a class B below 2 kn, reports every 3 min; anything under way every 2-30 s.
    So a vessel is kept ``expire_s`` = 6 min (two of the slowest intervals: one lost report
    does not make a ship at anchor vanish) and a moving one (over ``moving_mps``)
    ``expire_moving_s`` = 90 s (three class B intervals: its dead-reckoned position is
    hundreds of metres uncertain by then).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    UDP_PORT: ClassVar[int | None] = DEFAULT_UDP_PORT
    ROLE: ClassVar[str] = "ais"

    listen: str | None = Field(None, description="UDP host:port the receiver's NMEA comes to, "
                                                 "e.g. 0.0.0.0:10110")
    port: str | None = Field(None, description="serial device, e.g. /dev/ttyUSB0")
    baud: int = Field(38400, gt=0, description="AIS receivers talk 38400 baud (IEC 61162-2)")
    fragment_timeout_s: float = Field(
        2.0, gt=0, description="parts of a multi-part message are sent in consecutive slots "
                               "(tens of ms apart): one still incomplete this long is dropped "
                               "and counted (fragments_lost)")
    expire_s: float = Field(360.0, gt=0, description="a vessel not heard this long leaves "
                                                    "the picture")
    expire_moving_s: float = Field(90.0, gt=0, description="... this long when its last "
                                                          "report was under way")
    moving_mps: float = Field(1.0, ge=0, description="speed over ground above which a "
                                                     "vessel counts as under way")
    static_keep_s: float = Field(1800.0, gt=0, description="a vessel's name and dimensions "
                                 "(type 5 / 24, sent every 6 min) are kept this long after its "
                                 "last report, so a vessel heard again is named at once")
    max_rate_hz: float = Field(5.0, gt=0, le=50, description="at most this many pictures a "
                               "second after position reports (latest wins)")
    idle_publish_s: float = Field(0.25, gt=0, description="while the receiver talks, a "
                                  "picture at least this often (expiry shows, the sensor is "
                                  "not reported missing on a quiet sea)")
    silence_s: float = Field(60.0, gt=0, description="no byte from the receiver this long: "
                                                    "the idle pictures stop and the sensor "
                                                    "is reported missing")
    max_latency_s: float = Field(10.0, gt=0, lt=60, description="a report's UTC second up to "
                                 "this far before its reception dates the position; further "
                                 "(clocks apart) the reception time does (second_implausible)")
    own_ship: bool = Field(False, description="keep the own ship's !AIVDO reports in the "
                                              "status (never a target)")
    max_vessels: int = Field(2000, gt=0, description="table size; the oldest go first")

