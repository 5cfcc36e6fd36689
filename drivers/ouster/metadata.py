"""Ouster sensor metadata: the flat legacy JSON (fw <= 2.3) and the nested one (newer fw, SDK).

What the decoder and the XYZ maths need, with ouster-sdk's defaults where keys are missing
(``shared/reference/lidar-formats.md`` section 1.5): a reduced file with only the beam angles and
``lidar_mode`` still decodes. Loads from a file or from the sensor's HTTP API
(``GET /api/v1/sensor/metadata``). Every problem raises :class:`MetadataError` naming the key.
"""

from __future__ import annotations

import json
import re
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge.errors import DriverError

LEGACY = "LEGACY"
RNG19 = "RNG19_RFL8_SIG16_NIR16"
PROFILES = (LEGACY, RNG19)
IMU_LEGACY = "LEGACY"
IMU_NMEA = "ACCEL32_GYRO32_NMEA"
IMU_PROFILES = (IMU_LEGACY, IMU_NMEA, "OFF")

TIMESTAMP_MODES = ("TIME_FROM_INTERNAL_OSC", "TIME_FROM_SYNC_PULSE_IN", "TIME_FROM_PTP_1588")

# sensor_info.cpp: default lidar_origin_to_beam_origin_mm by product line (gen-1 otherwise).
_BEAM_ORIGIN_MM = (("OS-0-", 27.67), ("OS-1-", 15.806), ("OS-2-", 13.762))
_GEN1_BEAM_ORIGIN_MM = 12.163
DEFAULT_LIDAR_TO_SENSOR = (-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 36.18, 0, 0, 0, 1)
DEFAULT_IMU_TO_SENSOR = (1, 0, 0, 6.253, 0, 1, 0, -11.775, 0, 0, 1, 7.645, 0, 0, 0, 1)
# data_format.cpp: the staggering of a mode's default data format, repeated over the rows.
_DEFAULT_SHIFT = {512: (9, 6, 3, 0), 1024: (18, 12, 6, 0), 2048: (36, 24, 12, 0),
                  4096: (72, 48, 24, 0)}
DEFAULT_IMU_MEASUREMENTS = 8
METADATA_PATH = "/api/v1/sensor/metadata"
CONFIG_PATH = "/api/v1/sensor/config"


class MetadataError(DriverError):
    """Sensor metadata that cannot be read or does not describe a decodable sensor."""


@dataclass(frozen=True, eq=False)
class SensorInfo:
    """One sensor's intrinsics and data format, from its metadata JSON."""

    beam_altitude_deg: npt.NDArray[np.float64]  # (N,)
    beam_azimuth_deg: npt.NDArray[np.float64]  # (N,)
    beam_to_lidar: npt.NDArray[np.float64]  # (4, 4), translation in mm
    lidar_to_sensor: npt.NDArray[np.float64]  # (4, 4), translation in mm
    imu_to_sensor: npt.NDArray[np.float64]  # (4, 4), translation in mm
    columns_per_frame: int
    columns_per_packet: int
    pixel_shift_by_row: npt.NDArray[np.int64]  # (N,)
    column_window: tuple[int, int]
    profile: str = LEGACY
    imu_profile: str = IMU_LEGACY
    header_type: str = "STANDARD"
    fps: int = 10
    lidar_mode: str | None = None
    imu_measurements_per_packet: int = DEFAULT_IMU_MEASUREMENTS
    prod_line: str = ""
    prod_sn: str = ""
    firmware: str = ""  # build_rev or image_rev as the sensor wrote it
    fw_version: tuple[int, int, int] | None = None
    initialization_id: int | None = None
    udp_port_lidar: int | None = None
    udp_port_imu: int | None = None
    config: dict[str, Any] = field(default_factory=dict)  # config_params, when present
    source: str = ""

    @property
    def channels(self) -> int:
        return int(self.beam_altitude_deg.shape[0])

    @property
    def packets_per_frame(self) -> int:
        return self.columns_per_frame // self.columns_per_packet

    @property
    def timestamp_mode(self) -> str | None:
        mode = self.config.get("timestamp_mode")
        return str(mode) if mode is not None else None

    @property
    def lidar_origin_to_beam_origin_mm(self) -> float:
        return float(self.beam_to_lidar[0, 3])

    def describe(self) -> str:
        mode = self.lidar_mode or f"{self.columns_per_frame}x{self.fps}"
        fw = "fw " + ".".join(map(str, self.fw_version)) if self.fw_version else "fw unknown"
        return (f"{self.prod_line or 'Ouster'} {self.prod_sn or ''} {self.channels} ch {mode} "
                f"{self.profile} {fw}".replace("  ", " "))


def parse_fw_version(*texts: str) -> tuple[int, int, int] | None:
    """(major, minor, patch) from a build_rev like ``v2.3.0`` or an image_rev with ``-v3.2.0+``."""
    for text in texts:
        m = re.search(r"(?:^|[^0-9A-Za-z])v(\d+)\.(\d+)\.(\d+)", text or "")
        if m:
            return int(m[1]), int(m[2]), int(m[3])
    return None


def parse_lidar_mode(mode: str) -> tuple[int, int]:
    """``"1024x10"`` -> (1024, 10)."""
    m = re.fullmatch(r"\s*(\d+)x(\d+)\s*", str(mode))
    if not m or int(m[1]) <= 0 or int(m[2]) <= 0:
        raise MetadataError(f"lidar_mode: got {mode!r}; expected columns x rate, e.g. '1024x10'")
    return int(m[1]), int(m[2])


def _is_nested(doc: dict[str, Any]) -> bool:
    """metadata.cpp: is_new_format -- the nested layout has these sections at the top."""
    return any(k in doc for k in ("sensor_info", "beam_intrinsics", "lidar_data_format"))


def _section(doc: dict[str, Any], key: str) -> dict[str, Any]:
    value = doc.get(key, {})
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise MetadataError(f"{key}: got {type(value).__name__}; expected an object")
    return value


def _floats(value: Any, key: str, n: int | None = None) -> npt.NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise MetadataError(f"{key}: got {value!r:.60}; expected a list of numbers") from None
    if n is not None and arr.shape[0] != n:
        raise MetadataError(f"{key}: got {arr.shape[0]} numbers; expected {n}")
    if not np.isfinite(arr).all():
        raise MetadataError(f"{key}: contains a non-finite number")
    return arr


def _int(value: Any, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise MetadataError(f"{key}: got {value!r}; expected an integer")
    try:
        out = int(value)
    except ValueError:
        raise MetadataError(f"{key}: got {value!r}; expected an integer") from None
    if isinstance(value, float) and out != value:
        raise MetadataError(f"{key}: got {value!r}; expected an integer")
    return out


def _matrix(value: Any, key: str, default: tuple[float, ...]) -> npt.NDArray[np.float64]:
    return _floats(default if value is None else value, key, 16).reshape(4, 4)


def parse_metadata(doc: dict[str, Any] | str | bytes, source: str = "metadata") -> SensorInfo:
    """A :class:`SensorInfo` from the parsed (or raw) JSON of either layout."""
    if isinstance(doc, (str, bytes)):
        try:
            doc = json.loads(doc)
        except (ValueError, UnicodeDecodeError) as err:
            raise MetadataError(f"{source}: not JSON ({err})") from None
    if not isinstance(doc, dict):
        raise MetadataError(f"{source}: expected a JSON object at the top")
    try:
        return _parse(doc, source)
    except MetadataError as err:
        raise MetadataError(f"{source}: {err}") from None


def _parse(doc: dict[str, Any], source: str) -> SensorInfo:
    if _is_nested(doc):
        sinfo = _section(doc, "sensor_info")
        beams = _section(doc, "beam_intrinsics")
        fmt = _section(doc, "lidar_data_format")
        config = _section(doc, "config_params")
        lidar_to_sensor = _section(doc, "lidar_intrinsics").get("lidar_to_sensor_transform")
        imu_to_sensor = _section(doc, "imu_intrinsics").get("imu_to_sensor_transform")
        imu_fmt = _section(doc, "imu_data_format")
        beam_to_lidar = beams.get("beam_to_lidar_transform")
        prefix = "beam_intrinsics."
    else:
        sinfo = beams = doc
        fmt = _section(doc, "data_format")
        config = {k: doc[k] for k in ("timestamp_mode", "lidar_mode", "udp_port_lidar",
                                      "udp_port_imu") if k in doc}
        lidar_to_sensor = doc.get("lidar_to_sensor_transform")
        imu_to_sensor = doc.get("imu_to_sensor_transform")
        imu_fmt = {}
        beam_to_lidar = None
        prefix = ""

    if "beam_altitude_angles" not in beams or "beam_azimuth_angles" not in beams:
        raise MetadataError(f"{prefix}beam_altitude_angles and {prefix}beam_azimuth_angles "
                            "are required")
    alt = _floats(beams["beam_altitude_angles"], prefix + "beam_altitude_angles")
    az = _floats(beams["beam_azimuth_angles"], prefix + "beam_azimuth_angles", alt.shape[0])
    n = alt.shape[0]
    if not 1 <= n <= 256:
        raise MetadataError(f"{prefix}beam_altitude_angles: {n} beams; expected 1..256")

    prod_line = str(sinfo.get("prod_line") or "")
    origin = beams.get("lidar_origin_to_beam_origin_mm")
    if origin is None:
        origin = next((mm for p, mm in _BEAM_ORIGIN_MM if prod_line.startswith(p)),
                      _GEN1_BEAM_ORIGIN_MM)
    origin = float(_floats([origin], prefix + "lidar_origin_to_beam_origin_mm")[0])
    if beam_to_lidar is None:
        b2l = np.eye(4)
        b2l[0, 3] = origin
    else:
        b2l = _matrix(beam_to_lidar, prefix + "beam_to_lidar_transform", ())

    mode = config.get("lidar_mode", doc.get("lidar_mode"))
    mode_cols, mode_fps = parse_lidar_mode(mode) if mode is not None else (None, None)
    fmt_key = "lidar_data_format." if _is_nested(doc) else "data_format."
    cols = fmt.get("columns_per_frame", mode_cols)
    if cols is None:
        raise MetadataError(f"{fmt_key}columns_per_frame or lidar_mode is required")
    cols = _int(cols, fmt_key + "columns_per_frame")
    per_packet = _int(fmt.get("columns_per_packet", 16), fmt_key + "columns_per_packet")
    if per_packet <= 0 or cols <= 0 or cols % per_packet:
        raise MetadataError(f"{fmt_key}columns_per_frame {cols} is not a positive multiple of "
                            f"columns_per_packet {per_packet}")
    pixels = _int(fmt.get("pixels_per_column", n), fmt_key + "pixels_per_column")
    if pixels != n:
        raise MetadataError(f"{fmt_key}pixels_per_column is {pixels} but there are {n} beams")

    # The SDK builds the mode's default format first, then pads a short list with zeros.
    shift = np.zeros(n, dtype=np.int64)
    if mode_cols in _DEFAULT_SHIFT:
        shift[:] = np.resize(np.array(_DEFAULT_SHIFT[mode_cols]), n)
    if "pixel_shift_by_row" in fmt:
        given = _floats(fmt["pixel_shift_by_row"], fmt_key + "pixel_shift_by_row")
        shift[:] = 0
        shift[: min(n, given.shape[0])] = given[:n].astype(np.int64)
    window = fmt.get("column_window", (0, cols - 1))
    win = _floats(window, fmt_key + "column_window", 2).astype(int)
    if not (0 <= win[0] < cols and 0 <= win[1] < cols):
        raise MetadataError(f"{fmt_key}column_window {win.tolist()} outside 0..{cols - 1}")

    profile = str(fmt.get("udp_profile_lidar") or config.get("udp_profile_lidar") or LEGACY)
    if profile not in PROFILES:
        raise MetadataError(f"{fmt_key}udp_profile_lidar: {profile!r} is not supported; "
                            f"supported: {', '.join(PROFILES)}")
    imu_profile = str(fmt.get("udp_profile_imu") or config.get("udp_profile_imu") or IMU_LEGACY)
    if imu_profile not in IMU_PROFILES:
        raise MetadataError(f"{fmt_key}udp_profile_imu: {imu_profile!r} is not supported; "
                            f"supported: {', '.join(IMU_PROFILES)}")
    header_type = str(fmt.get("header_type") or config.get("header_type") or "STANDARD")
    if header_type != "STANDARD":
        raise MetadataError(f"{fmt_key}header_type: {header_type!r} is not supported "
                            "(only the STANDARD packet header of fw 2.x/3.x)")
    fps = fmt.get("fps", mode_fps if mode_fps is not None else 10)
    fps = _int(fps, fmt_key + "fps")
    if fps <= 0:
        raise MetadataError(f"{fmt_key}fps: got {fps}; expected a positive rate")
    imu_per_packet = _int(imu_fmt.get("imu_measurements_per_packet", DEFAULT_IMU_MEASUREMENTS),
                          "imu_data_format.imu_measurements_per_packet")

    build_rev = str(sinfo.get("build_rev") or "")
    image_rev = str(sinfo.get("image_rev") or "")
    init_id = sinfo.get("initialization_id")
    mode_text = mode if mode is not None else f"{cols}x{fps}"
    return SensorInfo(
        beam_altitude_deg=alt, beam_azimuth_deg=az, beam_to_lidar=b2l,
        lidar_to_sensor=_matrix(lidar_to_sensor, "lidar_to_sensor_transform",
                                DEFAULT_LIDAR_TO_SENSOR),
        imu_to_sensor=_matrix(imu_to_sensor, "imu_to_sensor_transform", DEFAULT_IMU_TO_SENSOR),
        columns_per_frame=cols, columns_per_packet=per_packet, pixel_shift_by_row=shift,
        column_window=(int(win[0]), int(win[1])), profile=profile, imu_profile=imu_profile,
        header_type=header_type, fps=fps, lidar_mode=str(mode_text),
        imu_measurements_per_packet=imu_per_packet, prod_line=prod_line,
        prod_sn=str(sinfo.get("prod_sn") or ""), firmware=build_rev or image_rev,
        fw_version=parse_fw_version(build_rev, image_rev),
        initialization_id=_int(init_id, "initialization_id") if init_id is not None else None,
        udp_port_lidar=_optional_port(config.get("udp_port_lidar", doc.get("udp_port_lidar"))),
        udp_port_imu=_optional_port(config.get("udp_port_imu", doc.get("udp_port_imu"))),
        config=dict(config), source=source)


def _optional_port(value: Any) -> int | None:
    try:
        return int(value) if value not in (None, "") else None
    except (TypeError, ValueError):
        return None


def load_metadata(path: str | Path) -> SensorInfo:
    """Read a metadata JSON file (either layout)."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as err:
        raise MetadataError(f"{path}: cannot read metadata ({err.strerror or err})") from None
    return parse_metadata(text, str(path))


def sensor_url(host: str, path: str) -> str:
    """``http://host[:port]`` + path; ``host`` may already carry a scheme."""
    base = host.strip().rstrip("/")
    if not base.startswith(("http://", "https://")):
        base = "http://" + base
    return base + path


def _get_json(url: str, timeout_s: float) -> Any:
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as reply:  # noqa: S310 (http only)
            body = reply.read()
    except urllib.error.HTTPError as err:
        raise MetadataError(f"GET {url}: HTTP {err.code} {err.reason}") from None
    except (urllib.error.URLError, OSError) as err:
        reason = getattr(err, "reason", err)
        raise MetadataError(f"GET {url}: sensor not reachable ({reason})") from None
    try:
        return json.loads(body)
    except (ValueError, UnicodeDecodeError):
        raise MetadataError(f"GET {url}: the reply is not JSON ({body[:60]!r})") from None


def fetch_metadata(host: str, timeout_s: float = 5.0) -> tuple[SensorInfo, bytes]:
    """Metadata from the sensor's HTTP API, and the JSON it was built from.

    When the reply has no ``config_params`` (the flat layout of older firmware), the active
    configuration is fetched too, for the timestamp mode; failing that is not an error.
    """
    url = sensor_url(host, METADATA_PATH)
    doc = _get_json(url, timeout_s)
    if not isinstance(doc, dict):
        raise MetadataError(f"GET {url}: expected a JSON object")
    if "config_params" not in doc:
        try:
            config = _get_json(sensor_url(host, CONFIG_PATH), timeout_s)
        except MetadataError:
            config = None
        if isinstance(config, dict):
            if _is_nested(doc):
                doc["config_params"] = config
            else:
                doc.setdefault("timestamp_mode", config.get("timestamp_mode"))
    raw = json.dumps(doc).encode()
    return parse_metadata(doc, url), raw
