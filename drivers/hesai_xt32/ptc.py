"""Hesai PTC control protocol over TCP 9347: an asyncio client with typed helpers.

Framing (``shared/reference/lidar-formats.md`` section 2.4; Hesai SDK ``PTCHeader_1_0``,
nebula ``hesai_hw_interface.cpp``): every request is ``0x47 0x74 | cmd u8 | 0x00 | length u32
BE | payload``; the reply has the same header with byte 3 the return code (0 = OK) and the
reply payload after it. Multi-byte payload fields are big-endian. Reply layouts of
get_config_info (0x08) and get_lidar_status (0x09) are nebula's ``HesaiConfig_XT_40P_64_QT128``
and ``HesaiLidarStatus_XT_40p``.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import ipaddress
import struct
from dataclasses import dataclass, field
from typing import Any

from edge.errors import DriverError

PTC_PORT = 9347
MAGIC = b"\x47\x74"
HEADER = struct.Struct(">2sBBI")
MAX_REPLY = 1 << 20  # a calibration file is < 2 kB; anything near this is not a PTC reply


class Cmd(enum.IntEnum):
    GET_CALIBRATION = 0x05
    GET_INVENTORY = 0x07
    GET_CONFIG = 0x08
    GET_STATUS = 0x09
    SET_SPIN_RATE = 0x17
    SET_SYNC_ANGLE = 0x18
    SET_STANDBY = 0x1C
    SET_RETURN_MODE = 0x1E
    SET_CLOCK_SOURCE = 0x1F
    SET_DESTINATION = 0x20


ERROR_CODES = {  # nebula g_ptc_error_code_*
    1: "invalid input parameter", 2: "failure to connect to server", 3: "no valid data returned",
    4: "server does not have enough memory", 5: "server does not support this command",
    6: "server failed to communicate with the FPGA", 7: "other error"}

# XT32 return-mode numbers of set_return_mode / get_config_info (nebula int_from_return_mode_hesai)
# under the names protocol.RETURN_MODES gives the packets' return-mode byte.
RETURN_MODE_NAMES = {0: "last", 1: "strongest", 2: "last_strongest", 3: "first",
                     4: "first_last", 5: "first_strongest"}
RETURN_MODE_CODES = {name: code for code, name in RETURN_MODE_NAMES.items()}
RETURN_MODE_ALIASES = {"dual": "last_strongest"}
CLOCK_SOURCES = {0: "gps", 1: "ptp"}
PTP_STATES = {0: "free_run", 1: "tracking", 2: "locked", 3: "frozen"}
SPIN_RATES = (600, 1200)


class PtcError(DriverError):
    """A PTC exchange failed."""


class PtcConnectError(PtcError):
    """The sensor's PTC port could not be reached in time."""


class PtcProtocolError(PtcError):
    """The reply was short, malformed or not an answer to the request."""


class PtcCommandError(PtcError):
    """The sensor answered with a non-zero return code."""

    def __init__(self, cmd: int, code: int) -> None:
        self.cmd, self.code = cmd, code
        name = Cmd(cmd).name.lower() if cmd in Cmd._value2member_map_ else f"0x{cmd:02x}"
        what = ERROR_CODES.get(code, "unknown error")
        super().__init__(f"PTC {name} (0x{cmd:02x}) failed: return code 0x{code:02x} ({what})")


def encode_frame(cmd: int, payload: bytes = b"", code: int = 0) -> bytes:
    """One PTC frame: header (``code`` is 0 in requests) plus payload."""
    return HEADER.pack(MAGIC, cmd, code, len(payload)) + payload


def decode_header(header: bytes) -> tuple[int, int, int]:
    """(cmd, return code, payload length) of an 8-byte PTC header."""
    if len(header) != HEADER.size:
        raise PtcProtocolError(f"short reply: {len(header)} of {HEADER.size} header bytes")
    magic, cmd, code, length = HEADER.unpack(header)
    if magic != MAGIC:
        raise PtcProtocolError(f"reply does not start with 0x4774 (got 0x{magic.hex()})")
    return cmd, code, length


def return_mode_name(mode: str) -> str:
    """A canonical return-mode name (``dual`` is ``last_strongest``); ValueError if unknown."""
    name = RETURN_MODE_ALIASES.get(mode, mode)
    if name not in RETURN_MODE_CODES:
        raise ValueError(f"unknown return mode {mode!r}; expected one of "
                         f"{sorted([*RETURN_MODE_CODES, *RETURN_MODE_ALIASES])}")
    return name


def _ip(raw: bytes) -> str:
    return str(ipaddress.IPv4Address(raw))


_CONFIG = struct.Struct(">4s4s4s4sHHHBHHHBBBBBBBH")  # 38 bytes, then the XT tail
_STATUS = struct.Struct(">IH8iBBiiB")  # 49 bytes, then 5 reserved


@dataclass(frozen=True)
class PtcConfig:
    """get_config_info (0x08), in the vendor's field names."""

    ipaddr: str
    mask: str
    gateway: str
    dest_ipaddr: str
    dest_lidar_udp_port: int
    dest_gps_udp_port: int
    spin_rate: int  # rpm
    sync: bool
    sync_angle: int
    start_angle: int
    stop_angle: int
    clock_source: str  # "gps", "ptp" or "code N"
    udp_seq: int
    trigger_method: int
    return_mode: str  # a RETURN_MODE_NAMES value or "code N"
    standby_mode: bool
    motor_status: int
    vlan_flag: int
    vlan_id: int
    clock_data_fmt: int | None = None
    noise_filtering: int | None = None
    reflectivity_mapping: int | None = None

    @classmethod
    def from_bytes(cls, data: bytes) -> PtcConfig:
        if len(data) < _CONFIG.size:
            raise PtcProtocolError(f"short get_config_info reply: {len(data)} of "
                                   f"{_CONFIG.size} bytes")
        f = _CONFIG.unpack_from(data)
        tail: list[int | None] = list(data[_CONFIG.size:_CONFIG.size + 3])
        tail += [None] * (3 - len(tail))
        return cls(_ip(f[0]), _ip(f[1]), _ip(f[2]), _ip(f[3]), f[4], f[5], f[6], bool(f[7]),
                   f[8], f[9], f[10], CLOCK_SOURCES.get(f[11], f"code {f[11]}"), f[12], f[13],
                   RETURN_MODE_NAMES.get(f[14], f"code {f[14]}"), bool(f[15]), f[16], f[17],
                   f[18], *tail)


@dataclass(frozen=True)
class PtcStatus:
    """get_lidar_status (0x09)."""

    uptime_s: int
    motor_speed_rpm: int
    temperatures_c: tuple[float, ...]
    gps_pps_locked: bool
    gps_gprmc_ok: bool
    startup_times: int
    total_operation_min: int
    ptp_status: str

    @classmethod
    def from_bytes(cls, data: bytes) -> PtcStatus:
        if len(data) < _STATUS.size:
            raise PtcProtocolError(f"short get_lidar_status reply: {len(data)} of "
                                   f"{_STATUS.size} bytes")
        f = _STATUS.unpack_from(data)
        return cls(f[0], f[1], tuple(t / 100 for t in f[2:10]), f[10] == 1, f[11] == 1,
                   f[12], f[13], PTP_STATES.get(f[14], f"code {f[14]}"))


class PtcClient:
    """One TCP connection to a sensor's PTC port; requests go one at a time.

    Use as ``async with PtcClient(host) as ptc: text = await ptc.get_calibration()``. A
    timeout or malformed reply closes the connection (the byte stream can no longer be
    trusted to be in step); a non-zero return code does not.
    """

    def __init__(self, host: str, port: int = PTC_PORT, timeout_s: float = 3.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._lock = asyncio.Lock()

    async def connect(self) -> PtcClient:
        try:
            self._reader, self._writer = await asyncio.wait_for(
                asyncio.open_connection(self.host, self.port), self.timeout_s)
        except asyncio.TimeoutError:
            raise PtcConnectError(f"PTC {self.host}:{self.port}: no connection within "
                                  f"{self.timeout_s} s") from None
        except OSError as err:
            raise PtcConnectError(f"PTC {self.host}:{self.port}: {err}") from err
        return self

    async def close(self) -> None:
        writer, self._reader, self._writer = self._writer, None, None
        if writer is not None:
            writer.close()
            with contextlib.suppress(OSError, ConnectionError):
                await writer.wait_closed()

    async def __aenter__(self) -> PtcClient:
        return await self.connect()

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def request(self, cmd: int, payload: bytes = b"") -> bytes:
        """Send one command; the reply payload, or PtcError."""
        async with self._lock:
            if self._reader is None or self._writer is None:
                raise PtcError(f"PTC {self.host}:{self.port}: not connected")
            try:
                return await asyncio.wait_for(self._exchange(cmd, payload), self.timeout_s)
            except PtcCommandError:
                raise
            except asyncio.TimeoutError:
                await self.close()
                raise PtcProtocolError(f"PTC 0x{cmd:02x}: no complete reply within "
                                       f"{self.timeout_s} s") from None
            except (PtcError, OSError) as err:
                await self.close()
                if isinstance(err, PtcError):
                    raise
                raise PtcError(f"PTC 0x{cmd:02x}: {err}") from err

    async def _exchange(self, cmd: int, payload: bytes) -> bytes:
        assert self._reader is not None
        assert self._writer is not None
        self._writer.write(encode_frame(cmd, payload))
        await self._writer.drain()
        try:
            header = await self._reader.readexactly(HEADER.size)
        except asyncio.IncompleteReadError as err:
            raise PtcProtocolError(f"short reply to 0x{cmd:02x}: {len(err.partial)} of "
                                   f"{HEADER.size} header bytes") from None
        rcmd, code, length = decode_header(header)
        if rcmd != cmd:
            raise PtcProtocolError(f"reply to 0x{rcmd:02x} for request 0x{cmd:02x}")
        if length > MAX_REPLY:
            raise PtcProtocolError(f"reply to 0x{cmd:02x} announces {length} bytes")
        try:
            body = await self._reader.readexactly(length)
        except asyncio.IncompleteReadError as err:
            raise PtcProtocolError(f"short reply to 0x{cmd:02x}: {len(err.partial)} of "
                                   f"{length} payload bytes") from None
        if code:
            raise PtcCommandError(cmd, code)
        return body

    # -- typed helpers ---------------------------------------------------------------------

    async def get_calibration(self) -> str:
        """The sensor's angle-correction CSV (``Channel,Elevation,Azimuth``)."""
        data = await self.request(Cmd.GET_CALIBRATION)
        try:
            return data.decode("utf-8")
        except UnicodeDecodeError as err:
            raise PtcProtocolError(f"calibration reply is not UTF-8 text: {err}") from None

    async def get_config(self) -> PtcConfig:
        return PtcConfig.from_bytes(await self.request(Cmd.GET_CONFIG))

    async def get_status(self) -> PtcStatus:
        return PtcStatus.from_bytes(await self.request(Cmd.GET_STATUS))

    async def set_spin_rate(self, rpm: int) -> None:
        if rpm not in SPIN_RATES:
            raise ValueError(f"spin rate must be one of {SPIN_RATES} rpm, got {rpm}")
        await self.request(Cmd.SET_SPIN_RATE, struct.pack(">H", rpm))

    async def set_return_mode(self, mode: str) -> None:
        await self.request(Cmd.SET_RETURN_MODE,
                           bytes([RETURN_MODE_CODES[return_mode_name(mode)]]))

    async def set_clock_source(self, source: str) -> None:
        codes = {v: k for k, v in CLOCK_SOURCES.items()}
        if source not in codes:
            raise ValueError(f"clock source must be 'gps' or 'ptp', got {source!r}")
        await self.request(Cmd.SET_CLOCK_SOURCE, bytes([codes[source]]))

    async def set_standby(self, standby: bool) -> None:
        await self.request(Cmd.SET_STANDBY, bytes([1 if standby else 0]))

    async def set_sync_angle(self, enable: bool, angle_deg: int) -> None:
        if not 0 <= angle_deg < 360:
            raise ValueError(f"sync angle must be 0..359 deg, got {angle_deg}")
        await self.request(Cmd.SET_SYNC_ANGLE, struct.pack(">BH", int(enable), angle_deg))

    async def set_destination(self, ip: str, lidar_port: int, gps_port: int) -> None:
        packed = ipaddress.IPv4Address(ip).packed
        await self.request(Cmd.SET_DESTINATION, packed + struct.pack(">HH", lidar_port, gps_port))


@dataclass
class SensorInfo:
    """What a driver reads over PTC at start-up; each failed read leaves its error here."""

    calibration_csv: str | None = None
    config: PtcConfig | None = None
    status: PtcStatus | None = None
    errors: dict[str, str] = field(default_factory=dict)


async def read_sensor_info(host: str, port: int = PTC_PORT, timeout_s: float = 3.0,
                           calibration: bool = True) -> SensorInfo:
    """Calibration (when asked), config and status, each read on its own: one failing
    command does not lose the others. Never raises a PtcError."""
    info = SensorInfo()
    try:
        async with PtcClient(host, port, timeout_s) as ptc:
            if calibration:
                try:
                    info.calibration_csv = await ptc.get_calibration()
                except PtcError as err:
                    info.errors["calibration"] = str(err)
            for key in ("config", "status"):
                try:
                    value = await (ptc.get_config() if key == "config" else ptc.get_status())
                    setattr(info, key, value)
                except PtcError as err:
                    info.errors[key] = str(err)
    except PtcError as err:
        info.errors["connect"] = str(err)
    return info
