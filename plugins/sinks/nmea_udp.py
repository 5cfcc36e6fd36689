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

Fresh reports (DESIGN, "Outputs"): every burst reads ``self.utc_now()`` once and describes
the world at that instant: each target moved there (:func:`edge.target_motion.at`: range
and bearing from the own ship dead-reckoned to the same instant, CPA/TCPA and the risk flag
recomputed), own-ship GGA/RMC dead-reckoned to it too, and every sentence's UTC is that
instant. The risk limits are ``risk_cpa_m``/``risk_tcpa_s`` when set, else the tracker's
(the daemon hands them over as ``risk_limits``).

AIS: vessels the AIS receiver heard that no track matched (``report.ais``) are forwarded as
received (``forward_ais``), each sentence once. With ``ais_out`` the tracked targets (status
T, and not those that carry an AIS identity already: theirs is on the air) also go out as
synthetic AIS position reports (:mod:`edge.outputs.ais_out`) at ``ais_rate_hz``, with a type
24 A/B (name, type, size) every ``ais_static_interval_s``; only while own ship's position is
valid (as TLL).
"""

from __future__ import annotations

import asyncio
import dataclasses
import ipaddress
import logging
import math
import socket
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from edge import target_motion
from edge.channel import Latest
from edge.config import SinkSpec
from edge.hookspecs import hookimpl
from edge.messages import AisVessel, Target, TargetReport
from edge.outputs import ais_out as aisenc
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
    risk_cpa_m: float | None = Field(None, ge=0, description="collision risk: CPA within this "
                                     "(null: the tracker's risk_cpa_m)")
    risk_tcpa_s: float | None = Field(None, ge=0, description="...within this many seconds "
                                      "(null: the tracker's risk_tcpa_s)")
    forward_ais: bool = Field(True, description="relay AIS vessels no track matched, as heard")
    ais_out: bool = Field(False, description="tracked targets as synthetic AIS too")
    ais_type: Literal[1, 18] = Field(18, description="18 class B (no nav status), 1 class A")
    ais_rate_hz: float = Field(1.0, gt=0, le=10)
    ais_static_interval_s: float = Field(30.0, ge=0, description="type 24 A/B (name) this often "
                                         "per target (0: never)")
    ais_mmsi_base: int = Field(aisenc.DEFAULT_MMSI_BASE, description="first synthetic MMSI")
    ais_mmsi_block: int = Field(aisenc.DEFAULT_MMSI_BLOCK, ge=100, le=1_000_000)

    @field_validator("target")
    @classmethod
    def _hostport(cls, v: str) -> str:
        parse_hostport(v)
        return v

    @model_validator(mode="after")
    def _mmsi_block(self) -> NmeaUdpOptions:
        aisenc.check_mmsi_block(self.ais_mmsi_base, self.ais_mmsi_block)
        return self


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

    # (CPA m, TCPA s): the daemon sets the tracker's; the options override them
    risk_limits: tuple[float, float] = (100.0, 300.0)
    # at most this many AIS vessels remembered as relayed (a flood cannot grow it)
    MAX_RELAYED = 4096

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
        self._relayed: dict[int, frozenset[str]] = {}  # mmsi -> its sentences already relayed
        self._static_due: dict[int, int] = {}  # track id -> UTC ns its next 24A is due

    def limits(self) -> tuple[float, float]:
        """The collision-risk limits (CPA m, TCPA s) in force."""
        cpa, tcpa = self.risk_limits
        o = self.options
        return (cpa if o.risk_cpa_m is None else o.risk_cpa_m,
                tcpa if o.risk_tcpa_s is None else o.risk_tcpa_s)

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

    def send_own_ship(self, report: TargetReport, now: int | None = None) -> None:
        """GGA/RMC of own ship dead-reckoned to ``now`` (UTC ns; default ``utc_now()``) and
        stamped with it; HDT/OSD as the nav state has them."""
        nav = report.own
        if nav is None:
            return
        now = self.utc_now() if now is None else now
        lat, lon = target_motion.own_at(nav, now)
        moved = dataclasses.replace(nav, t_ns=now, lat_deg=lat, lon_deg=lon)
        talker = self.options.talker
        for kind in self.options.own_ship:
            if kind == "GGA":
                self._send(nmea.gga(moved, now))
            elif kind == "RMC":
                self._send(nmea.rmc(moved, now))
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

    def send_targets(self, report: TargetReport | None, now: int | None = None) -> None:
        """One burst: every target of ``report`` (None: none) moved to ``now`` (UTC ns;
        default ``utc_now()``), lost ones once with L; then the AIS vessels to relay."""
        now = self.utc_now() if now is None else now
        own = report.own if report is not None else None
        cpa, tcpa = self.limits()
        current = {t.track_id: t for t in report.targets} if report is not None else {}
        if report is not None:
            self._absolute = report.own is not None and report.own.valid
        gone = [dataclasses.replace(last, status="L") for tid, last in self._shown.items()
                if tid not in current]  # vanished without a goodbye: say it is lost
        send = [t for tid, t in current.items() if t.status != "L" or tid not in self._lost]
        moved = target_motion.at_many([*gone, *send], own, now, cpa, tcpa)  # all at once: cheap
        for target in moved[:len(gone)]:
            self._send_target(target)
            self.counters["lost_sent"] += 1
            del self._shown[target.track_id]
        self._lost &= current.keys()
        for target in moved[len(gone):]:
            tid = target.track_id
            if target.status == "L":
                self._shown.pop(tid, None)
                self._send_target(target)
                self.counters["lost_sent"] += 1
                self._lost.add(tid)
                continue
            self._lost.discard(tid)
            self._send_target(target)
            self._shown[tid] = current[tid]
        for tid, target in current.items():  # lost, already said so: not shown any more
            if target.status == "L":
                self._shown.pop(tid, None)
        if report is not None and self.options.forward_ais:
            self.relay_ais(report.ais)

    def relay_ais(self, vessels: tuple[AisVessel, ...]) -> None:
        """Each vessel's raw sentences that were not relayed before, as received (a sentence
        is relayed when it first appears among its vessel's latest ones). Anything that is
        not a sentence NMEA can carry (not ASCII, no ``!``, over 82 characters) is counted
        and dropped."""
        relayed: dict[int, frozenset[str]] = {}
        for v in vessels:
            before = self._relayed.get(v.mmsi, frozenset())
            now_set = frozenset(v.sentences)
            for line in v.sentences:
                if line in before:
                    continue
                text = line.strip()
                if not (text.startswith("!") and text.isascii() and text.isprintable()
                        and len(text) + 2 <= nmea.MAX_LEN):
                    self.counters["ais_relay_rejected"] += 1
                    continue
                self._send(text)
                self.counters["ais_relayed"] += 1
            if len(relayed) < self.MAX_RELAYED:
                relayed[v.mmsi] = now_set
        self._relayed = relayed

    def send_ais(self, report: TargetReport | None, now: int | None = None) -> None:
        """Synthetic AIS of the tracked targets (status T, no AIS identity of their own),
        moved to ``now``; a type 24A name when it is due. Only while own ship's position is
        valid: AIS positions are absolute."""
        if report is None or report.own is None or not report.own.valid:
            return
        now = self.utc_now() if now is None else now
        o = self.options
        cpa, tcpa = self.limits()
        alive: set[int] = set()
        chosen = [t for t in report.targets if t.status == "T" and not t.mmsi]
        for target, moved in zip(chosen, target_motion.at_many(chosen, report.own, now, cpa, tcpa),
                                 strict=True):
            alive.add(target.track_id)
            mmsi = aisenc.mmsi_for(target.track_id, o.ais_mmsi_base, o.ais_mmsi_block)
            for line in aisenc.position_report(moved, mmsi, now, o.ais_type):
                self._send(line)
                self.counters["ais_out"] += 1
            due = self._static_due.get(target.track_id, now)
            if o.ais_static_interval_s > 0 and now >= due:
                for line in aisenc.static_report(mmsi, nmea.target_name(target),
                                                 class_name=target.class_name,
                                                 length_m=target.length_m,
                                                 width_m=target.width_m):
                    self._send(line)
                    self.counters["ais_static_out"] += 1
                self._static_due[target.track_id] = now + int(o.ais_static_interval_s * 1e9)
        for tid in set(self._static_due) - alive:
            del self._static_due[tid]

    async def run(self, reports: Latest[TargetReport]) -> None:
        await self._open()
        loop = asyncio.get_running_loop()
        own_period = 1.0 / self.options.own_ship_rate_hz
        tgt_period = 1.0 / self.options.target_rate_hz
        ais_period = 1.0 / self.options.ais_rate_hz
        use_ais = self.options.ais_out
        report: TargetReport | None = None
        received = next_own = next_tgt = next_ais = loop.time()
        try:
            while True:
                now = loop.time()
                due = min(next_own, next_tgt, next_ais if use_ais else math.inf)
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
                utc = self.utc_now()  # one instant for everything this wake-up sends
                if now >= next_own:
                    self.send_own_ship(report, utc)
                    next_own = _next(next_own, own_period, now)
                if now >= next_tgt:
                    self.send_targets(report, utc)
                    self.counters["bursts"] += 1
                    next_tgt = _next(next_tgt, tgt_period, now)
                if use_ais and now >= next_ais:
                    self.send_ais(report, utc)
                    next_ais = _next(next_ais, ais_period, now)
        finally:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


@hookimpl
def edge_register_sinks(catalog: Any) -> None:
    catalog.add("nmea_udp", NmeaUdpSink, options=NmeaUdpOptions,
                summary="NMEA 0183 TTM/TLL targets and own-ship GGA/RMC/HDT over UDP")
