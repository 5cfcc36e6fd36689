"""The simulated XT32's side channels: the 512-byte GPS packet and a PTC (TCP) server.

Written from ``shared/reference/lidar-formats.md`` sections 2.3 and 2.4 only (the simulator
and the driver meet on the wire, never in code): GPS packet header 0xFF 0xEE, ASCII date and time with the units digit first,
the NMEA sentence at byte 18, positioning status at 506 and the PPS lock flag at 507; PTC
frames ``0x47 0x74 | cmd | return code | u32 BE length | payload``, big-endian fields, the
XT32 get_config_info and get_lidar_status layouts.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
import time
from collections import Counter
from collections.abc import Callable

from edge.messages import NavState
from edge.outputs.nmea import rmc
from simulators.clock import SimClock
from simulators.device import UdpSender
from simulators.world import World

_LOG = logging.getLogger(__name__)
NS = 1_000_000_000
GPS_SIZE = 512
PTC_MAGIC = b"\x47\x74"
PTC_MAX_REQUEST = 4096

# PTC return codes (Hesai / nebula): 0 ok, 1 invalid parameter, 5 unsupported command.
OK, INVALID_PARAMETER, UNSUPPORTED = 0, 1, 5
# set_return_mode numbers the simulator can render (3..5 need a first-return model).
PTC_RETURN_MODES = {0: "last", 1: "strongest", 2: "dual"}


def _units_first(a: int, b: int, c: int) -> bytes:
    return "".join(f"{v % 100:02d}"[::-1] for v in (a, b, c)).encode("ascii")


def encode_gps_packet(t_ns: int, nmea: str, locked: bool, status: str = "A") -> bytes:
    """One GPS packet for the whole UTC second of ``t_ns``; ``nmea`` without CR LF."""
    tm = time.gmtime(t_ns // NS)
    body = nmea.encode("ascii") + b"\r\n"
    if len(body) > 100:
        raise ValueError(f"NMEA sentence of {len(body)} bytes does not fit 100")
    out = bytearray(b"\xdf" * GPS_SIZE)
    out[0:2] = b"\xff\xee"
    out[2:8] = _units_first(tm.tm_year, tm.tm_mon, tm.tm_mday)
    out[8:14] = _units_first(tm.tm_sec, tm.tm_min, tm.tm_hour)
    out[14:18] = bytes(4)
    out[18:118] = body.ljust(100, b"\x00")
    out[506] = ord(status)
    out[507] = 1 if locked else 0
    out[508:512] = bytes(4)
    return bytes(out)


def gps_packet(world: World, t_ns: int, locked: bool) -> bytes:
    """The GPS packet for the second starting at ``t_ns``: a $GPRMC of the own ship."""
    pose = world.own_pose(t_ns)
    nav = NavState(t_ns, pose.lat, pose.lon, pose.alt, pose.heading_rad,
                   sog_mps=pose.sog_mps, cog_rad=pose.cog_rad)
    return encode_gps_packet(t_ns, rmc(nav, t_ns), locked, "A")


async def send_gps_packets(world: World, clock: SimClock, target: tuple[str, int],
                           locked: Callable[[], bool], counters: Counter[str]) -> None:
    """One GPS packet per second, sent on the PPS edge and labelled with it, until cancelled."""
    sender = UdpSender(target, Counter())
    await sender.open()
    t = (clock.now_ns() // NS + 1) * NS
    try:
        while True:
            await clock.sleep_until(t)
            sender.send([gps_packet(world, t, locked())])
            counters["gps_packets"] += 1
            t += NS
    finally:
        sender.close()


def calibration_csv(elevation: list[float], azimuth: list[float]) -> str:
    """An angle-correction file in the nominal file's format."""
    pairs = zip(elevation, azimuth, strict=True)
    rows = [f"{ch},{e:g},{a:g}" for ch, (e, a) in enumerate(pairs, start=1)]
    return "Channel,Elevation,Azimuth\n" + "\n".join(rows) + "\n"


def _ip(text: str) -> bytes:
    parts = [int(p) for p in text.split(".")]
    if len(parts) != 4 or not all(0 <= p < 256 for p in parts):
        parts = [0, 0, 0, 0]
    return bytes(parts)


def encode_config(*, ip: str, dest_ip: str, lidar_port: int, gps_port: int, rpm: int,
                  sync: int, sync_angle: int, clock_source: int, return_mode: int,
                  standby: bool) -> bytes:
    """get_config_info (0x08) reply: the 38 common bytes and the XT tail (9 bytes)."""
    return (_ip(ip) + _ip("255.255.255.0") + _ip("192.168.1.1") + _ip(dest_ip)
            + struct.pack(">HHHBHHHBBBBBBBH", lidar_port, gps_port, rpm, sync, sync_angle,
                          0, 3600, clock_source, 1, 0, return_mode, int(standby), 0, 0, 0)
            + bytes([0, 0, 0]) + bytes(6))


def encode_status(*, uptime_s: int, rpm: int, pps_locked: bool, gprmc_ok: bool,
                  temperature_c: float = 41.5) -> bytes:
    """get_lidar_status (0x09) reply (54 bytes)."""
    temps = [round((temperature_c + i * 0.25) * 100) for i in range(8)]
    return struct.pack(">IH8iBBiiB", uptime_s, rpm, *temps, int(pps_locked), int(gprmc_ok), 1,
                       uptime_s // 60, 0) + bytes(5)


def parse_listen(text: str) -> tuple[str, int]:
    """``host:port`` where port 0 means "any free port"."""
    host, sep, port = text.strip().rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"{text!r}: expected host:port (port 0..65535)")
    return host.strip("[]") or "127.0.0.1", int(port)


# What the status reply needs from the device: (uptime s, motor rpm, PPS locked, GPRMC ok).
StatusSource = Callable[[], tuple[int, int, bool, bool]]


class Xt32Control:
    """The settings a simulated XT32 is configured to, as PTC reads and writes them.

    ``rpm``, ``return_mode`` and ``standby`` are what was asked for; the device applies them
    at its next revolution. Commands the simulator does not model answer 0x05 (unsupported);
    bad arguments 0x01 (invalid parameter).
    """

    def __init__(self, rpm: int, return_mode: str, calibration: bytes,
                 destination: tuple[str, int, int], status: StatusSource,
                 ip: str = "127.0.0.1") -> None:
        self.rpm, self.return_mode, self.standby = rpm, return_mode, False
        self.clock_source = 0  # 0 GPS, 1 PTP
        self.sync = (0, 0)  # (enable, angle deg)
        self.destination = destination  # (ip, lidar port, gps port): kept and reported only
        self.calibration = calibration
        self.status = status
        self.ip = ip

    def command(self, cmd: int, payload: bytes) -> tuple[int, bytes]:
        """Answer one PTC command: (return code, reply payload)."""
        n = len(payload)
        if cmd == 0x05:
            return OK, self.calibration
        if cmd == 0x08:
            codes = {v: k for k, v in PTC_RETURN_MODES.items()}
            ip, lidar_port, gps_port = self.destination
            return OK, encode_config(
                ip=self.ip, dest_ip=ip, lidar_port=lidar_port, gps_port=gps_port, rpm=self.rpm,
                sync=self.sync[0], sync_angle=self.sync[1], clock_source=self.clock_source,
                return_mode=codes[self.return_mode], standby=self.standby)
        if cmd == 0x09:
            up, rpm, locked, gprmc = self.status()
            return OK, encode_status(uptime_s=up, rpm=rpm, pps_locked=locked, gprmc_ok=gprmc)
        if cmd == 0x17:
            rpm = struct.unpack(">H", payload)[0] if n == 2 else 0
            if rpm not in (600, 1200):
                return INVALID_PARAMETER, b""
            self.rpm = rpm
        elif cmd == 0x1E:
            if n != 1 or payload[0] not in PTC_RETURN_MODES:
                return INVALID_PARAMETER, b""
            self.return_mode = PTC_RETURN_MODES[payload[0]]
        elif cmd in (0x1F, 0x1C):
            if n != 1 or payload[0] > 1:
                return INVALID_PARAMETER, b""
            if cmd == 0x1F:
                self.clock_source = payload[0]
            else:
                self.standby = bool(payload[0])
        elif cmd == 0x18:
            if n != 3:
                return INVALID_PARAMETER, b""
            enable, angle = struct.unpack(">BH", payload)
            self.sync = (enable, angle)
        elif cmd == 0x20:
            if n != 8:
                return INVALID_PARAMETER, b""
            lidar_port, gps_port = struct.unpack(">HH", payload[4:])
            self.destination = (".".join(str(b) for b in payload[:4]), lidar_port, gps_port)
        else:
            return UNSUPPORTED, b""
        return OK, b""


Handler = Callable[[int, bytes], tuple[int, bytes]]


class PtcServer:
    """A TCP server speaking PTC framing; ``handler(cmd, payload) -> (code, reply)``.

    A request with a bad header or an absurd length closes that connection, as a sensor
    would; other connections are unaffected.
    """

    def __init__(self, handler: Handler, counters: Counter[str]) -> None:
        self.handler = handler
        self.counters = counters
        self.address: tuple[str, int] | None = None
        self._server: asyncio.base_events.Server | None = None
        self._clients: set[asyncio.Task[None]] = set()

    async def start(self, host: str, port: int) -> tuple[str, int]:
        self._server = await asyncio.start_server(self._client, host, port)
        sock = self._server.sockets[0].getsockname()
        self.address = (sock[0], int(sock[1]))
        return self.address

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            for task in list(self._clients):
                task.cancel()
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
            self._server = None

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._clients.add(task)
        try:
            while True:
                try:
                    header = await reader.readexactly(8)
                except (asyncio.IncompleteReadError, ConnectionError):
                    return
                magic, cmd, _, length = struct.unpack(">2sBBI", header)
                if magic != PTC_MAGIC or length > PTC_MAX_REQUEST:
                    self.counters["ptc_bad_requests"] += 1
                    return
                payload = await reader.readexactly(length)
                self.counters["ptc_requests"] += 1
                try:
                    code, reply = self.handler(cmd, payload)
                except Exception:  # a simulator bug answers "other error", as a sensor would
                    _LOG.exception("PTC command 0x%02x failed", cmd)
                    code, reply = 7, b""
                if code:
                    self.counters["ptc_errors"] += 1
                writer.write(struct.pack(">2sBBI", PTC_MAGIC, cmd, code, len(reply)) + reply)
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            return
        finally:
            if task is not None:
                self._clients.discard(task)
            writer.close()
