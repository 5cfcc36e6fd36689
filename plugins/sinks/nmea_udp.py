"""NMEA 0183 over UDP for chart plotters (sink "nmea_udp").

At steady rates it sends own ship (GGA, RMC, HDT, optionally OSD, relayed from the report's
nav state, since a plotter places TTM targets from its own fix; the GGA keeps the receiver's
fix quality, satellites and HDOP) and then, for each target,
TTM then TLL: one datagram per sentence, each ending CR LF. TTM (range, bearing, course and
speed relative to own ship) goes out whenever there are targets, dead reckoning included;
TLL (an absolute position) only while the report's nav state is ``valid``, i.e. while the
dead-reckoning bound stays within ``nav.max_dead_reckoning_error_m``. A track that turns lost is sent
once with status L; so is one that vanishes from the reports, so that plotters remove it
instead of freezing it. When reports stop coming for ``stale_after_s`` every target still
shown is sent once as lost, and nothing more until a new report arrives. Send errors (an
unplugged network: ENETUNREACH) are counted, logged once per kind, and ridden out.
"""

from __future__ import annotations

import asyncio
import dataclasses
import ipaddress
import logging
import socket
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from edge.channel import Latest
from edge.config import SinkSpec
from edge.hookspecs import hookimpl
from edge.messages import Target, TargetReport
from edge.outputs import nmea
from edge.sink import Sink
from edge.udp import parse_hostport

_LOG = logging.getLogger(__name__)


class NmeaUdpOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    NEEDS_POSITIONS: ClassVar[bool] = True  # TTM/TLL come from geolocated tracks; GGA relayed

    target: str = Field("127.0.0.1:10110", description="host:port, unicast or broadcast")
    sentences: list[Literal["TTM", "TLL"]] = ["TTM", "TLL"]
    own_ship: list[Literal["GGA", "RMC", "HDT", "OSD"]] = ["GGA", "RMC", "HDT"]
    target_rate_hz: float = Field(1.0, gt=0, le=50)
    own_ship_rate_hz: float = Field(1.0, gt=0, le=50)
    talker: str = Field("RA", pattern=r"^[A-Z]{2}$", description="talker of TTM/TLL/OSD")
    stale_after_s: float = Field(5.0, gt=0, description="reports older than this are dropped")

    @field_validator("target")
    @classmethod
    def _hostport(cls, v: str) -> str:
        parse_hostport(v)
        return v


def is_broadcast(host: str) -> bool:
    """255.255.255.255, or an IPv4 address ending in .255 (a subnet's broadcast)."""
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        return False
    return addr.version == 4 and addr.packed[-1] == 255


def _next(due: float, period: float, now: float) -> float:
    """The next due time on a steady grid; after a stall, one period from now (no catch-up)."""
    due += period
    return due if due > now else now + period


class NmeaUdpSink(Sink):
    """Sends TTM/TLL targets and own-ship sentences as UDP datagrams."""

    def __init__(self, spec: SinkSpec) -> None:
        super().__init__(spec)
        opts = spec.options
        assert isinstance(opts, NmeaUdpOptions)
        self.options = opts
        self.host, self.port = parse_hostport(opts.target)
        self._sock: socket.socket | None = None
        self._addr: Any = None
        self._logged: set[str] = set()
        self._shown: dict[int, Target] = {}  # track id -> last target sent as not lost
        self._lost: set[int] = set()  # track ids already sent once with status L
        self._absolute = True  # the last report's own position may place targets (TLL)

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        infos = await loop.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        family, _, _, _, addr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.setblocking(False)
        if family == socket.AF_INET and is_broadcast(str(addr[0])):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self._sock, self._addr = sock, addr

    def _send(self, text: str) -> None:
        assert self._sock is not None
        try:
            self._sock.sendto(text.encode("ascii") + b"\r\n", self._addr)
        except OSError as err:
            self.counters["send_errors"] += 1
            kind = type(err).__name__ if err.errno is None else f"errno {err.errno}"
            if kind not in self._logged:
                self._logged.add(kind)
                _LOG.warning("%s: sending to %s failed (%s); carrying on", self.spec.name,
                             self.options.target, err)
            return
        self.counters["sent"] += 1

    def send_own_ship(self, report: TargetReport) -> None:
        nav = report.own
        if nav is None:
            return
        talker = self.options.talker
        for kind in self.options.own_ship:
            if kind == "GGA":
                self._send(nmea.gga(nav, nav.t_ns))
            elif kind == "RMC":
                self._send(nmea.rmc(nav, nav.t_ns))
            elif kind == "HDT":
                self._send(nmea.hdt(nav))
            else:
                self._send(nmea.osd(nav, talker))

    def _send_target(self, target: Target) -> None:
        for kind in self.options.sentences:
            if kind == "TLL" and not self._absolute:
                self.counters["tll_withheld"] += 1
                continue
            encode = nmea.ttm if kind == "TTM" else nmea.tll
            self._send(encode(target, target.t_ns, self.options.talker))

    def send_targets(self, report: TargetReport | None) -> None:
        """One burst: every target of ``report`` (None: none), lost ones once with L."""
        current = {t.track_id: t for t in report.targets} if report is not None else {}
        if report is not None:
            self._absolute = report.own is not None and report.own.valid
        for tid, last in list(self._shown.items()):
            if tid not in current:  # vanished without a goodbye: say it is lost
                self._send_target(dataclasses.replace(last, status="L"))
                self.counters["lost_sent"] += 1
                del self._shown[tid]
        self._lost &= current.keys()
        for tid, target in current.items():
            if target.status == "L":
                self._shown.pop(tid, None)
                if tid not in self._lost:
                    self._send_target(target)
                    self.counters["lost_sent"] += 1
                    self._lost.add(tid)
                continue
            self._lost.discard(tid)
            self._send_target(target)
            self._shown[tid] = target

    async def run(self, reports: Latest[TargetReport]) -> None:
        await self._open()
        loop = asyncio.get_running_loop()
        own_period = 1.0 / self.options.own_ship_rate_hz
        tgt_period = 1.0 / self.options.target_rate_hz
        report: TargetReport | None = None
        received = next_own = next_tgt = loop.time()
        try:
            while True:
                now = loop.time()
                due = min(next_own, next_tgt)
                if report is None or now < due:
                    timeout = None if report is None else due - now
                    try:
                        report = await asyncio.wait_for(reports.get(), timeout)
                        received = loop.time()
                        continue
                    except asyncio.TimeoutError:
                        pass
                now = loop.time()
                if now - received > self.options.stale_after_s:
                    if self._shown:
                        self.send_targets(None)
                    report = None
                    self.counters["stale"] += 1
                    continue
                assert report is not None
                if now >= next_own:
                    self.send_own_ship(report)
                    next_own = _next(next_own, own_period, now)
                if now >= next_tgt:
                    self.send_targets(report)
                    self.counters["bursts"] += 1
                    next_tgt = _next(next_tgt, tgt_period, now)
        finally:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


@hookimpl
def edge_register_sinks(catalog: Any) -> None:
    catalog.add("nmea_udp", NmeaUdpSink, options=NmeaUdpOptions,
                summary="NMEA 0183 TTM/TLL targets and own-ship GGA/RMC/HDT over UDP")
