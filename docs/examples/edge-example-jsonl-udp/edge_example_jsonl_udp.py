"""The "jsonl_udp" sink: own ship and every target as JSON lines over UDP.

An example edge sink. For each report it takes it sends one datagram per line, each line
one JSON object ending in a newline: first own ship (when the report has a navigation
state), then each target::

    {"type": "own", "t_ns": ..., "lat_deg": ..., "lon_deg": ..., "heading_deg": ..., ...}
    {"type": "target", "report_t_ns": ..., "id": 3, "lat_deg": ..., "range_m": ..., ...}

Like every sink it describes the world at the instant it sends (``self.utc_now()``, which
the daemon sets to its clock's UTC): own ship dead-reckoned there, each target moved there
with :func:`edge.target_motion.at_many` (range, bearing and CPA/TCPA from where own ship is
then), every line's ``t_ns`` that instant. Target fields are those of the daemon's status
file (:func:`edge.status.target_dict`; null where not known, such as a lost target's CPA).
One line per datagram keeps every datagram far under an Ethernet frame and lets
``socat -u UDP-RECV:10120 -`` or any log shipper read the stream as JSON lines. Send errors
(an unplugged network) are counted, logged once per kind and ridden out.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import socket
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, field_validator

from edge.channel import Latest
from edge.config import SinkSpec
from edge.hookspecs import hookimpl
from edge.messages import NavState, TargetReport
from edge.sink import Sink
from edge.status import target_dict
from edge.target_motion import at_many, own_at
from edge.udp import parse_hostport

_LOG = logging.getLogger(__name__)


class JsonlUdpOptions(BaseModel):
    """The output block's own keys (besides ``sink`` and ``enabled``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    # Targets and own ship are positions: check-config refuses this sink without a GNSS.
    NEEDS_POSITIONS: ClassVar[bool] = True

    target: str = Field(description="host:port to send to")
    own_ship: bool = Field(True, description="send an own-ship line before the targets")

    @field_validator("target")
    @classmethod
    def _hostport(cls, v: str) -> str:
        parse_hostport(v)
        return v


def own_line(nav: NavState) -> dict[str, Any]:
    return {"type": "own", "t_ns": nav.t_ns, "lat_deg": round(nav.lat_deg, 7),
            "lon_deg": round(nav.lon_deg, 7), "alt_m": round(nav.alt_m, 2),
            "heading_deg": round(math.degrees(nav.heading_rad) % 360.0, 2),
            "roll_deg": round(math.degrees(nav.roll_rad), 2),
            "pitch_deg": round(math.degrees(nav.pitch_rad), 2),
            "sog_mps": round(nav.sog_mps, 2),
            "cog_deg": round(math.degrees(nav.cog_rad) % 360.0, 2), "valid": nav.valid}


def report_lines(report: TargetReport, now_ns: int, own_ship: bool = True) -> list[bytes]:
    """The report as JSON lines, one per datagram, as it is at ``now_ns`` (UTC ns)."""
    rows: list[dict[str, Any]] = []
    own = report.own
    if own_ship and own is not None:
        lat, lon = own_at(own, now_ns)
        rows.append(own_line(dataclasses.replace(own, t_ns=now_ns, lat_deg=lat, lon_deg=lon)))
    rows += [{"type": "target", "report_t_ns": report.t_ns, **target_dict(t)}
             for t in at_many(report.targets, own, now_ns)]
    return [json.dumps(r, allow_nan=False, separators=(",", ":")).encode() + b"\n"
            for r in rows]


class JsonlUdpSink(Sink):
    def __init__(self, spec: SinkSpec) -> None:
        super().__init__(spec)
        if not isinstance(spec.options, JsonlUdpOptions):
            raise TypeError(f"{spec.name}: expected JsonlUdpOptions, got {type(spec.options)}")
        self.options: JsonlUdpOptions = spec.options
        self.host, self.port = parse_hostport(self.options.target)
        self._logged: set[str] = set()

    def _send(self, sock: socket.socket, addr: Any, line: bytes) -> None:
        try:
            sock.sendto(line, addr)
        except OSError as err:
            self.counters["send_errors"] += 1
            kind = type(err).__name__ if err.errno is None else f"errno {err.errno}"
            if kind not in self._logged:
                self._logged.add(kind)
                _LOG.warning("%s: sending to %s failed (%s); carrying on", self.spec.name,
                             self.options.target, err)
            return
        self.counters["sent"] += 1

    async def run(self, reports: Latest[TargetReport]) -> None:
        loop = asyncio.get_running_loop()
        infos = await loop.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        family, _, _, _, addr = infos[0]
        with socket.socket(family, socket.SOCK_DGRAM) as sock:
            sock.setblocking(False)
            while True:
                report = await reports.get()
                try:
                    lines = report_lines(report, self.utc_now(), self.options.own_ship)
                except ValueError:  # NaN in a field: JSON has no NaN; skip the report
                    self.counters["unencodable"] += 1
                    continue
                for line in lines:
                    self._send(sock, addr, line)
                self.counters["reports"] += 1


@hookimpl
def edge_register_sinks(catalog: Any) -> None:
    catalog.add("jsonl_udp", JsonlUdpSink, options=JsonlUdpOptions,
                summary="own ship and targets as JSON lines over UDP, one per datagram")
