"""The simulated Ouster's metadata, configuration and HTTP API (loopback, a thread).

What a real sensor's HTTP server holds and serves (lidar-formats.md 1.5 and 1.7): the
hardware model (beams, transforms, identity) read from a flat or nested metadata JSON or
built in; the config parameters with the values the sensor accepts; the nested metadata
document (``GET /api/v1/sensor/metadata``); and the endpoints, fw 3.1+ (``sensor/config``
with staging) and older (``sensor/cmd/...``), that the SDK and our driver use. The server
runs ``http.server`` in its own thread, so a client that blocks its event loop on a request
still gets an answer; config changes go through the device's lock and take effect at its
next frame.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import parse_qs, urlsplit

import numpy as np

_LOG = logging.getLogger(__name__)
NS = 1_000_000_000
COLUMNS_PER_PACKET = 16
RNG19 = "RNG19_RFL8_SIG16_NIR16"
MODES = {"512x10": (512, 10), "512x20": (512, 20), "1024x10": (1024, 10),
         "1024x20": (1024, 20), "2048x10": (2048, 10), "4096x5": (4096, 5)}
TIMESTAMP_MODES = ("TIME_FROM_INTERNAL_OSC", "TIME_FROM_SYNC_PULSE_IN", "TIME_FROM_PTP_1588")
METADATA_PARTS = ("sensor_info", "beam_intrinsics", "lidar_intrinsics", "imu_intrinsics",
                  "lidar_data_format", "calibration_status", "config_params")

# Built-in beams: OS1-64 and OS1-32 from the real sample metadata in shared/data/ouster;
# OS2-128 a regular fan over its 22.5 deg field of view with the real unit's azimuth pattern;
# OS1-128 a regular fan over its 45 deg (datasheet: +-22.5 deg, 0.35 deg apart) with the OS1's
# four-column azimuth pattern.
_OS1_64_ALT = [16.46, 15.88, 15.32, 14.8, 14.29, 13.71, 13.17, 12.63, 12.15, 11.58, 11.05,
               10.52, 10.05, 9.49, 8.95, 8.43, 7.95, 7.41, 6.88, 6.34, 5.87, 5.33, 4.8, 4.27,
               3.79, 3.26, 2.72, 2.19, 1.71, 1.18, 0.65, 0.12, -0.36, -0.9, -1.43, -1.96,
               -2.44, -2.97, -3.51, -4.04, -4.52, -5.05, -5.58, -6.12, -6.61, -7.13, -7.67,
               -8.22, -8.7, -9.22, -9.76, -10.3, -10.8, -11.33, -11.86, -12.43, -12.91,
               -13.45, -14.0, -14.57, -15.07, -15.6, -16.17, -16.75]
_OS1_64_AZ = [3.12, 0.97, -1.18, -3.3, 3.09, 0.97, -1.15, -3.25, 3.09, 0.98, -1.12, -3.21,
              3.08, 0.99, -1.09, -3.17, 3.08, 1.0, -1.06, -3.15, 3.08, 1.02, -1.05, -3.12,
              3.1, 1.03, -1.04, -3.1, 3.11, 1.04, -1.03, -3.09, 3.12, 1.04, -1.01, -3.09,
              3.14, 1.07, -1.0, -3.08, 3.15, 1.07, -1.0, -3.08, 3.17, 1.08, -0.99, -3.1,
              3.19, 1.1, -0.98, -3.09, 3.23, 1.12, -0.99, -3.11, 3.24, 1.12, -1.0, -3.13,
              3.29, 1.14, -1.01, -3.17]
_OS1_32_ALT = [12.75, 10.03, 7.27, 4.47, 3.41, 2.35, 2.02, 1.65, 1.29, 0.93, 0.6, 0.23, -0.13,
               -0.49, -0.83, -1.17, -1.54, -1.88, -2.24, -2.6, -2.96, -3.65, -4.36, -5.06,
               -5.76, -7.17, -8.57, -9.95, -11.31, -12.66, -14.01, -15.32]
_OS1_32_AZ = [-4.22, -4.23, -4.24, -4.24, -1.43, 1.44, -1.42, -4.24, 4.27, 1.4, -1.41, -4.23,
              4.24, 1.37, -1.42, -4.23, 4.25, 1.41, -1.42, -4.24, 4.25, -1.43, 4.25, -1.42,
              4.26, 4.25, 4.25, 4.23, 4.24, 4.24, 4.24, 4.24]
_IMU_OS1 = (6.253, -11.775, 7.645)


def _transform(t: tuple[float, float, float], flip_xy: bool = False) -> np.ndarray:
    m = np.eye(4)
    if flip_xy:
        m[0, 0] = m[1, 1] = -1.0
    m[:3, 3] = t
    return m


@dataclass(frozen=True)
class SensorModel:
    """What the metadata says about the hardware: beams and transforms (mm), identity."""

    prod_line: str
    prod_pn: str
    altitude_deg: np.ndarray
    azimuth_deg: np.ndarray
    beam_to_lidar: np.ndarray
    lidar_to_sensor: np.ndarray
    imu_to_sensor: np.ndarray
    prod_sn: int | None = None
    init_id: int | None = None

    @property
    def h(self) -> int:
        return len(self.altitude_deg)


def builtin_model(name: str) -> SensorModel:
    """OS1-128, OS1-64, OS1-32 or OS2-128 with realistic beams and the SDK's default
    transforms."""
    alt: Any
    az: Any
    if name == "OS1-128":
        alt, az = np.linspace(22.5, -22.5, 128), np.tile([4.23, 1.41, -1.41, -4.23], 32)
        line, pn, n, z, imu = "OS-1-128", "840-103575-06", 15.806, 36.18, _IMU_OS1
    elif name == "OS2-128":
        alt, az = np.linspace(10.76, -11.09, 128), np.tile([2.07, 0.69, -0.70, -2.07], 32)
        line, pn, n, z = "OS-2-128", "840-103576-06", 13.762, 78.296
        imu = (6.253, -11.775, 11.645)
    elif name in ("OS1-64", "OS1-32"):
        alt, az = (_OS1_64_ALT, _OS1_64_AZ) if name == "OS1-64" else (_OS1_32_ALT, _OS1_32_AZ)
        line, pn, n, z, imu = f"OS-1-{name[4:]}", "840-102145-D", 15.806, 36.18, _IMU_OS1
    else:
        raise ValueError(f"unknown Ouster model {name!r}")
    return SensorModel(line, pn, np.asarray(alt, float), np.asarray(az, float),
                       _transform((n, 0, 0)), _transform((0, 0, z), flip_xy=True),
                       _transform(imu))


def load_model(path: str | Path) -> SensorModel:
    """Beams, transforms and identity from a metadata JSON, flat (legacy) or nested."""
    d = json.loads(Path(path).read_text(encoding="utf-8"))
    nested = "beam_intrinsics" in d
    bi = d["beam_intrinsics"] if nested else d
    si = d.get("sensor_info", {}) if nested else d
    li = d.get("lidar_intrinsics", {}) if nested else d
    ii = d.get("imu_intrinsics", {}) if nested else d
    line = str(si.get("prod_line", ""))
    default_n = next((v for p, v in (("OS-0-", 27.67), ("OS-1-", 15.806), ("OS-2-", 13.762))
                      if line.startswith(p)), 12.163)
    n = float(bi.get("lidar_origin_to_beam_origin_mm", default_n))
    b2l = bi.get("beam_to_lidar_transform")
    l2s = li.get("lidar_to_sensor_transform")
    i2s = ii.get("imu_to_sensor_transform")
    alt = np.asarray(bi["beam_altitude_angles"], float)
    az = np.asarray(bi["beam_azimuth_angles"], float)
    if alt.shape != az.shape or alt.ndim != 1 or not 16 <= len(alt) <= 128:
        raise ValueError(f"{path}: beam angle lists must have 16..128 equal entries")
    sn, iid = si.get("prod_sn"), si.get("initialization_id")
    return SensorModel(
        line or "OS-1-64", str(si.get("prod_pn", "")), alt, az,
        np.reshape(b2l, (4, 4)) if b2l else _transform((n, 0, 0)),
        np.reshape(l2s, (4, 4)) if l2s else _transform((0, 0, 36.18), flip_xy=True),
        np.reshape(i2s, (4, 4)) if i2s else _transform(_IMU_OS1),
        int(sn) if sn not in (None, "") else None, int(iid) if iid is not None else None)


def pixel_shift(model: SensorModel, w: int, fw_major: int) -> list[int]:
    """pixel_shift_by_row as the firmware reports it: signed on fw 3 (the v3.2 sample),
    shifted to start at zero on fw 2 (the v2.1.1 and v2.3.0 samples)."""
    az = model.azimuth_deg if fw_major >= 3 else model.azimuth_deg - model.azimuth_deg.min()
    return [int(v) for v in np.rint(az * w / 360.0)]


CHOICES: dict[str, tuple[str, ...]] = {
    "lidar_mode": tuple(MODES), "udp_profile_lidar": ("LEGACY", RNG19),
    "udp_profile_imu": ("LEGACY", "OFF"), "timestamp_mode": TIMESTAMP_MODES,
    "operating_mode": ("NORMAL", "STANDBY"), "nmea_baud_rate": ("BAUD_9600", "BAUD_115200"),
    "multipurpose_io_mode": ("OFF", "INPUT_NMEA_UART", "OUTPUT_FROM_INTERNAL_OSC",
                             "OUTPUT_FROM_SYNC_PULSE_IN", "OUTPUT_FROM_PTP_1588",
                             "OUTPUT_FROM_ENCODER_ANGLE"),
    **{k: ("ACTIVE_LOW", "ACTIVE_HIGH") for k in (
        "sync_pulse_in_polarity", "nmea_in_polarity", "sync_pulse_out_polarity")}}


def default_params(lidar_mode: str, profile: str, timestamp_mode: str, dest: str,
                   port_lidar: int, port_imu: int, imu: bool = True,
                   leap_seconds: int = 0) -> dict[str, Any]:
    """The sensor's config_params (``GET /api/v1/sensor/config``); with the sync pulse the
    multipurpose I/O takes the GNSS NMEA, as the Ouster GPS guide sets a sensor up."""
    sync = timestamp_mode == "TIME_FROM_SYNC_PULSE_IN"
    return {
        "azimuth_window": [0, 360000], "columns_per_packet": COLUMNS_PER_PACKET,
        "lidar_frame_azimuth_offset": 0, "lidar_mode": lidar_mode,
        "multipurpose_io_mode": "INPUT_NMEA_UART" if sync else "OFF",
        "nmea_baud_rate": "BAUD_9600", "nmea_ignore_valid_char": 0,
        "nmea_in_polarity": "ACTIVE_HIGH", "nmea_leap_seconds": leap_seconds,
        "operating_mode": "NORMAL", "phase_lock_enable": False, "phase_lock_offset": 0,
        "signal_multiplier": 1, "sync_pulse_in_polarity": "ACTIVE_HIGH",
        "sync_pulse_out_angle": 360, "sync_pulse_out_frequency": 1,
        "sync_pulse_out_polarity": "ACTIVE_HIGH", "sync_pulse_out_pulse_width": 10,
        "timestamp_mode": timestamp_mode, "udp_dest": dest, "udp_port_imu": port_imu,
        "udp_port_lidar": port_lidar, "udp_profile_imu": "LEGACY" if imu else "OFF",
        "udp_profile_lidar": profile}


def check_param(key: str, value: Any, current: dict[str, Any]) -> Any:
    """A config value as the sensor would take it; ValueError names what is wrong."""
    if key not in current:
        raise ValueError(f"unknown config parameter {key!r}")
    old = current[key]
    if type(value) is not type(old) or (isinstance(old, list) and len(value) != len(old)):
        raise ValueError(f"{key}: expected a value like {old!r}, got {value!r}")
    if key in CHOICES and value not in CHOICES[key]:
        raise ValueError(f"{key}: {value!r} is not one of {', '.join(CHOICES[key])}")
    if key == "columns_per_packet" and value != COLUMNS_PER_PACKET:
        raise ValueError("columns_per_packet is read-only")
    if key in ("udp_port_lidar", "udp_port_imu") and not 0 < value < 65536:
        raise ValueError(f"{key}: port must be 1..65535")
    if key == "udp_dest":
        try:
            socket.inet_pton(socket.AF_INET, value)
        except OSError:
            raise ValueError(f"udp_dest: {value!r} is not an IPv4 address") from None
    return value



# --- documents ---------------------------------------------------------------------------------

def fw_major(firmware: str) -> int:
    return int(firmware.lstrip("v").split(".")[0])


def image_rev(firmware: str) -> str:
    """What ``sensor_info.image_rev`` and ``system/firmware`` report (the SDK reads the
    version out of it)."""
    board = "bootes" if fw_major(firmware) >= 3 else "aries"
    return f"ousteros-image-prod-{board}-{firmware}+20240115100000"


def _flat(m: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(m, dtype=np.float64).ravel()]


def metadata_document(model: SensorModel, params: dict[str, Any], init_id: int, prod_sn: int,
                      firmware: str) -> dict[str, Any]:
    """The nested metadata (what ``GET /api/v1/sensor/metadata`` returns on fw 2.4+)."""
    w, fps = MODES[params["lidar_mode"]]
    running = "RUNNING" if params["operating_mode"] == "NORMAL" else "STANDBY"
    return {
        "sensor_info": {"build_date": "2024-01-15T10:00:00Z", "build_rev": firmware,
                        "image_rev": image_rev(firmware), "initialization_id": int(init_id),
                        "prod_line": model.prod_line, "prod_pn": model.prod_pn,
                        "prod_sn": str(prod_sn), "status": running},
        "beam_intrinsics": {
            "beam_altitude_angles": _flat(model.altitude_deg),
            "beam_azimuth_angles": _flat(model.azimuth_deg),
            "beam_to_lidar_transform": _flat(model.beam_to_lidar),
            "lidar_origin_to_beam_origin_mm": float(model.beam_to_lidar[0, 3])},
        "lidar_intrinsics": {"lidar_to_sensor_transform": _flat(model.lidar_to_sensor)},
        "imu_intrinsics": {"imu_to_sensor_transform": _flat(model.imu_to_sensor)},
        "lidar_data_format": {
            "column_window": [0, w - 1], "columns_per_frame": w,
            "columns_per_packet": COLUMNS_PER_PACKET, "fps": fps, "header_type": "STANDARD",
            "pixel_shift_by_row": pixel_shift(model, w, fw_major(firmware)),
            "pixels_per_column": model.h, "udp_profile_imu": params["udp_profile_imu"],
            "udp_profile_lidar": params["udp_profile_lidar"]},
        "calibration_status": {"reflectivity": {"timestamp": "2024-01-15T10:00:00",
                                                "valid": True}},
        "config_params": dict(params)}


class OusterApi(Protocol):
    """What the HTTP server needs of the device (simulators.ouster.OusterSim)."""

    model: SensorModel
    firmware: str
    prod_sn: int

    def snapshot(self) -> Any: ...  # .params, .init_id
    def staged_params(self) -> dict[str, Any]: ...
    def configure(self, changes: dict[str, Any], reinit: bool = True) -> None: ...
    def sensor_time_ns(self, params: dict[str, Any]) -> int: ...


def time_document(dev: OusterApi) -> dict[str, Any]:
    """``GET /api/v1/time``: the timestamp mode and clock, and which inputs are locked (the
    simulated boat's GNSS gives PPS and NMEA; a PTP grandmaster is there when used)."""
    p = dev.snapshot().params
    mode, mpio = p["timestamp_mode"], p["multipurpose_io_mode"]
    keys = ("internal_osc", "sync_pulse_in", "ptp_1588")
    options = {key: dev.sensor_time_ns(dict(p, timestamp_mode=m)) // NS
               for key, m in zip(keys, TIMESTAMP_MODES, strict=True)}
    return {
        "timestamp": {"time": dev.sensor_time_ns(p) / NS, "mode": mode,
                      "time_options": options},
        "sync_pulse_in": {"locked": int(mode == "TIME_FROM_SYNC_PULSE_IN"),
                          "polarity": p["sync_pulse_in_polarity"]},
        "multipurpose_io": {
            "mode": mpio,
            "nmea": {"locked": int(mpio == "INPUT_NMEA_UART"), "baud_rate": p["nmea_baud_rate"],
                     "leap_seconds": p["nmea_leap_seconds"], "polarity": p["nmea_in_polarity"],
                     "ignore_valid_char": p["nmea_ignore_valid_char"]},
            "sync_pulse_out": {"angle_deg": p["sync_pulse_out_angle"],
                               "frequency_hz": p["sync_pulse_out_frequency"],
                               "polarity": p["sync_pulse_out_polarity"],
                               "pulse_width_ms": p["sync_pulse_out_pulse_width"]}},
        "ptp": {"port_data_set": {"port_state": "SLAVE" if mode == "TIME_FROM_PTP_1588"
                                  else "LISTENING"}}}


# --- the server --------------------------------------------------------------------------------

def _value(text: str) -> Any:
    """A ``set_config_param`` value: JSON where it parses (numbers, booleans), else text."""
    try:
        return json.loads(text)
    except ValueError:
        return text


class _Handler(BaseHTTPRequestHandler):
    device: OusterApi
    server_version = "nginx"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the base's name)
        _LOG.debug("%s %s", self.address_string(), format % args)

    def _reply(self, code: int, body: Any = None) -> None:
        data = b"" if body is None else json.dumps(body).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def _route(self, method: str) -> None:
        url = urlsplit(self.path)
        path = url.path.rstrip("/")
        q = {k: v[-1] for k, v in parse_qs(url.query).items()}
        try:
            code, body = self._handle(method, path, q)
        except ValueError as err:  # bad JSON, an unknown key, a value out of range
            code, body = 400, {"error": str(err)}
        except Exception as err:  # noqa: BLE001 (a request must never take the server down)
            _LOG.exception("ouster http: %s %s failed", method, self.path)
            code, body = 500, {"error": repr(err)}
        self._reply(code, body)

    def _handle(self, method: str, path: str, q: dict[str, str]) -> tuple[int, Any]:
        dev = self.device
        if method == "POST":
            n = int(self.headers.get("Content-Length") or 0)
            raw = self.rfile.read(n) if n else b""
            if path == "/api/v1/sensor/config":
                body = json.loads(raw or b"{}")
                if not isinstance(body, dict):
                    raise ValueError("expected a JSON object of config parameters")
                if body.get("udp_dest") == "@auto":
                    body["udp_dest"] = self.client_address[0]
                dev.configure(body, reinit=q.get("reinit", "true").lower() != "false")
                return 204, None
            if path == "/api/v1/system/restart":
                dev.configure({}, reinit=True)
                return 204, None
            return 404, {"error": f"no such endpoint {path}"}
        snap = dev.snapshot()
        if path.startswith("/api/v1/sensor/metadata"):
            doc = metadata_document(dev.model, snap.params, snap.init_id, dev.prod_sn,
                                    dev.firmware)
            part = path[len("/api/v1/sensor/metadata"):].strip("/")
            if not part:
                return 200, doc
            return (200, doc[part]) if part in doc else (404, {"error": f"no part {part!r}"})
        if path == "/api/v1/sensor/config":
            staged = q.get("staging", "false").lower() == "true"
            return 200, dev.staged_params() if staged else snap.params
        if path == "/api/v1/time":
            return 200, time_document(dev)
        if path == "/api/v1/system/firmware":
            return 200, {"fw": image_rev(dev.firmware)}
        return self._legacy_cmd(path, q)

    def _legacy_cmd(self, path: str, q: dict[str, str]) -> tuple[int, Any]:
        """fw < 3.1: ``sensor/cmd/...`` (the SDK checks the exact replies)."""
        dev, cmd = self.device, path.rpartition("/")[2]
        if not path.startswith("/api/v1/sensor/cmd/"):
            return 404, {"error": f"no such endpoint {path}"}
        if cmd == "get_config_param":
            staged = q.get("args", "active") == "staged"
            return 200, dev.staged_params() if staged else dev.snapshot().params
        if cmd == "set_config_param":
            key, _, text = q.get("args", "").partition(" ")
            dev.configure({key: _value(text)}, reinit=False)
            return 200, "set_config_param"
        if cmd == "set_udp_dest_auto":
            dev.configure({"udp_dest": self.client_address[0]}, reinit=False)
        elif cmd == "reinitialize":
            dev.configure({}, reinit=True)
        elif cmd != "save_config_params":
            return 404, {"error": f"no such command {cmd}"}
        return 200, {}

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        self._route("GET")

    def do_POST(self) -> None:  # noqa: N802
        self._route("POST")


class OusterHttpServer:
    """The sensor's HTTP API for ``device`` on ``host:port`` (0 = any free port), served
    from a thread; bound on construction, so ``address`` is known before ``start``."""

    def __init__(self, device: OusterApi, host: str = "127.0.0.1", port: int = 0) -> None:
        handler = type("OusterHandler", (_Handler,), {"device": device})
        self._server = ThreadingHTTPServer((host, port), handler)
        self._server.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._server.server_address[:2]
        return str(host), int(port)

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._server.serve_forever,
                                            kwargs={"poll_interval": 0.05},
                                            name="ouster-http", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop serving and close the socket (waits at most one poll interval)."""
        if self._thread is not None:
            self._server.shutdown()
            self._thread.join()
            self._thread = None
        self._server.server_close()
