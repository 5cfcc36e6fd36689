"""Ouster metadata: the flat legacy and the nested layouts of the sample files, ouster-sdk's
defaults for missing keys (checked against the SDK itself where it is installed), clear errors,
and fetching it from a sensor's HTTP API (a loopback server standing in for the sensor).
"""

from __future__ import annotations

import json
import socket
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from drivers.ouster.metadata import (
    DEFAULT_IMU_TO_SENSOR,
    DEFAULT_LIDAR_TO_SENSOR,
    IMU_NMEA,
    LEGACY,
    RNG19,
    MetadataError,
    fetch_metadata,
    load_metadata,
    parse_fw_version,
    parse_metadata,
    sensor_url,
)

DATA = "ouster"
FILES = ["OS-1-64_sensor_config_reduced.json", "OS-1-32-G_v2.1.1_1024x10.json",
         "OS-2-128-U1_v2.3.0_1024x10.json", "shot_limiting_test.json"]


def test_reduced_flat_file_gets_the_sdk_defaults(recordings):
    info = load_metadata(recordings / DATA / "OS-1-64_sensor_config_reduced.json")
    assert info.channels == 64
    assert info.columns_per_frame == 1024
    assert info.fps == 10
    assert info.profile == LEGACY
    assert info.columns_per_packet == 16
    assert info.lidar_origin_to_beam_origin_mm == 12.163  # no prod_line: gen-1 value
    np.testing.assert_array_equal(info.lidar_to_sensor.ravel(), DEFAULT_LIDAR_TO_SENSOR)
    np.testing.assert_array_equal(info.imu_to_sensor.ravel(), DEFAULT_IMU_TO_SENSOR)
    assert info.pixel_shift_by_row.tolist() == [18, 12, 6, 0] * 16
    assert info.column_window == (0, 1023)
    assert info.fw_version is None
    assert info.timestamp_mode is None
    assert info.beam_altitude_deg[0] == 16.46
    assert info.beam_azimuth_deg[-1] == -3.17


def test_full_flat_files(recordings):
    info = load_metadata(recordings / DATA / "OS-1-32-G_v2.1.1_1024x10.json")
    assert (info.channels, info.profile, info.prod_line) == (32, LEGACY, "OS-1-32-G")
    assert info.fw_version == (2, 1, 1)
    assert info.prod_sn == "992101000280"
    assert info.lidar_origin_to_beam_origin_mm == 15.806
    assert info.pixel_shift_by_row[:8].tolist() == [0, 0, 0, 0, 8, 16, 8, 0]
    os2 = load_metadata(recordings / DATA / "OS-2-128-U1_v2.3.0_1024x10.json")
    assert (os2.channels, os2.profile, os2.fw_version) == (128, RNG19, (2, 3, 0))
    assert os2.initialization_id == 5431293
    assert os2.prod_sn == "992210000957"
    assert (os2.udp_port_lidar, os2.udp_port_imu) == (7502, 7503)
    assert os2.lidar_to_sensor[2, 3] == 78.296
    assert os2.pixel_shift_by_row[:4].tolist() == [12, 8, 4, 0]


def test_nested_file(recordings):
    info = load_metadata(recordings / DATA / "shot_limiting_test.json")
    assert (info.channels, info.profile, info.lidar_mode, info.fps) == (128, RNG19, "1024x20", 20)
    assert info.fw_version == (3, 2, 0)  # build_rev is a hash: the version is in image_rev
    assert info.timestamp_mode == "TIME_FROM_INTERNAL_OSC"
    assert info.lidar_origin_to_beam_origin_mm == 27.116
    assert info.beam_to_lidar[2, 3] == 0
    assert (info.udp_port_lidar, info.udp_port_imu) == (7702, 7703)
    assert info.imu_profile == IMU_NMEA
    assert info.imu_measurements_per_packet == 4
    assert info.initialization_id == 15109686
    assert info.prod_line == "OS-0-128"
    assert info.pixel_shift_by_row[:4].tolist() == [32, 11, -10, -30]
    assert "OS-0-128" in info.describe()
    assert "3.2.0" in info.describe()


@pytest.mark.parametrize("name", FILES)
def test_sdk_reads_the_same_metadata(recordings, name):
    core = pytest.importorskip("ouster.sdk").core
    text = (recordings / DATA / name).read_text()
    sdk, ours = core.SensorInfo(text), load_metadata(recordings / DATA / name)
    np.testing.assert_array_equal(ours.beam_altitude_deg, sdk.beam_altitude_angles)
    np.testing.assert_array_equal(ours.beam_azimuth_deg, sdk.beam_azimuth_angles)
    np.testing.assert_array_equal(ours.beam_to_lidar, sdk.beam_to_lidar_transform)
    np.testing.assert_array_equal(ours.lidar_to_sensor, sdk.lidar_to_sensor_transform)
    np.testing.assert_array_equal(ours.imu_to_sensor, sdk.imu_to_sensor_transform)
    np.testing.assert_array_equal(ours.pixel_shift_by_row, sdk.format.pixel_shift_by_row)
    assert ours.lidar_origin_to_beam_origin_mm == sdk.lidar_origin_to_beam_origin_mm
    assert ours.columns_per_frame == sdk.format.columns_per_frame
    assert ours.fps == sdk.format.fps
    assert tuple(ours.column_window) == tuple(sdk.format.column_window)
    assert ours.profile == str(sdk.format.udp_profile_lidar)
    assert (ours.initialization_id or 0) == sdk.init_id


def _flat(**extra) -> dict:
    return {"beam_altitude_angles": [1.0] * 16, "beam_azimuth_angles": [0.0] * 16,
            "lidar_mode": "512x20", **extra}


def test_defaults_by_product_line_and_padding():
    for prod_line, mm in (("OS-0-128", 27.67), ("OS-1-64", 15.806), ("OS-2-32", 13.762),
                          ("OS1-16-gen1", 12.163)):
        assert parse_metadata(_flat(prod_line=prod_line)).lidar_origin_to_beam_origin_mm == mm
    info = parse_metadata(_flat())
    assert (info.columns_per_frame, info.fps) == (512, 20)
    assert info.pixel_shift_by_row.tolist() == [9, 6, 3, 0] * 4
    short = parse_metadata(_flat(data_format={"pixel_shift_by_row": [5, 4]}))
    assert short.pixel_shift_by_row.tolist() == [5, 4] + [0] * 14  # padded with zeros
    window = parse_metadata(_flat(data_format={"column_window": [500, 20]}))
    assert window.column_window == (500, 20)
    assert parse_metadata(json.dumps(_flat()).encode()).channels == 16


def test_fw_version_parsing():
    assert parse_fw_version("v2.3.0") == (2, 3, 0)
    assert parse_fw_version("abc123", "ousteros-image-prod-bootes-v3.2.0+2026") == (3, 2, 0)
    assert parse_fw_version("", "") is None
    assert parse_fw_version("2.3") is None


@pytest.mark.parametrize(("doc", "match"), [
    ({"beam_azimuth_angles": [0.0]}, "beam_altitude_angles and beam_azimuth_angles"),
    (_flat(beam_azimuth_angles=[0.0] * 15), "beam_azimuth_angles: got 15 numbers; expected 16"),
    (_flat(beam_altitude_angles=["up"] * 16), "beam_altitude_angles: .*list of numbers"),
    (_flat(lidar_mode="fast"), "lidar_mode: got 'fast'"),
    ({"beam_altitude_angles": [0.0], "beam_azimuth_angles": [0.0]},
     "columns_per_frame or lidar_mode"),
    (_flat(data_format={"udp_profile_lidar": "RNG15_RFL8_NIR8"}), "RNG15_RFL8_NIR8.*supported"),
    (_flat(data_format={"pixels_per_column": 32}), "pixels_per_column is 32 but there are 16"),
    (_flat(data_format={"columns_per_frame": 1000}), "not a positive multiple"),
    (_flat(data_format={"column_window": [0, 9999]}), "column_window"),
    ({"beam_intrinsics": {"beam_altitude_angles": [0.0], "beam_azimuth_angles": [0.0]},
      "lidar_data_format": {"columns_per_frame": 1024, "header_type": "FUSA"}}, "FUSA"),
    ([1, 2, 3], "expected a JSON object"),
    ("{not json", "not JSON"),
])
def test_bad_metadata_is_a_clear_error(doc, match):
    text = doc if isinstance(doc, str) else json.dumps(doc)
    with pytest.raises(MetadataError, match=match):
        parse_metadata(text, "sensor.json")


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(MetadataError, match=r"missing\.json: cannot read"):
        load_metadata(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"lidar_mode": "1024x10"}')
    with pytest.raises(MetadataError, match=r"bad\.json: beam_altitude_angles"):
        load_metadata(bad)


# -- over HTTP ----------------------------------------------------------------------------------

class FakeSensor:
    """A loopback HTTP server answering the two GETs the driver makes."""

    def __init__(self, routes: dict[str, tuple[int, bytes]]) -> None:
        self.routes = routes
        self.requests: list[str] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 (http.server's name)
                outer.requests.append(self.path)
                code, body = outer.routes.get(self.path, (404, b"not found"))
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.host = f"127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.02,), daemon=True)

    def __enter__(self) -> FakeSensor:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()


def test_fetch_nested_metadata(recordings):
    body = (recordings / DATA / "shot_limiting_test.json").read_bytes()
    with FakeSensor({"/api/v1/sensor/metadata": (200, body)}) as sensor:
        info, raw = fetch_metadata(sensor.host, timeout_s=2)
    assert sensor.requests == ["/api/v1/sensor/metadata"]  # config_params already there
    assert info.timestamp_mode == "TIME_FROM_INTERNAL_OSC"
    assert info.channels == 128
    assert info.source == f"http://{sensor.host}/api/v1/sensor/metadata"
    assert parse_metadata(raw).prod_sn == info.prod_sn


def test_fetch_flat_metadata_adds_the_timestamp_mode(recordings):
    body = (recordings / DATA / "OS-2-128-U1_v2.3.0_1024x10.json").read_bytes()
    config = json.dumps({"timestamp_mode": "TIME_FROM_PTP_1588"}).encode()
    with FakeSensor({"/api/v1/sensor/metadata": (200, body),
                     "/api/v1/sensor/config": (200, config)}) as sensor:
        info, _ = fetch_metadata("http://" + sensor.host + "/", timeout_s=2)
    assert sensor.requests == ["/api/v1/sensor/metadata", "/api/v1/sensor/config"]
    assert info.timestamp_mode == "TIME_FROM_PTP_1588"
    assert info.profile == RNG19
    with FakeSensor({"/api/v1/sensor/metadata": (200, body)}) as sensor:  # no config: fine
        assert fetch_metadata(sensor.host, timeout_s=2)[0].timestamp_mode is None


def test_fetch_errors_are_clear():
    with FakeSensor({}) as sensor, pytest.raises(MetadataError, match="HTTP 404"):
        fetch_metadata(sensor.host, timeout_s=2)
    with FakeSensor({"/api/v1/sensor/metadata": (200, b"<html>")}) as sensor, \
            pytest.raises(MetadataError, match="not JSON"):
        fetch_metadata(sensor.host, timeout_s=2)
    with FakeSensor({"/api/v1/sensor/metadata": (200, b'{"lidar_mode": "1024x10"}')}) as s, \
            pytest.raises(MetadataError, match="beam_altitude_angles"):
        fetch_metadata(s.host, timeout_s=2)
    with socket.socket() as closed:
        closed.bind(("127.0.0.1", 0))
        port = closed.getsockname()[1]
    with pytest.raises(MetadataError, match="not reachable"):
        fetch_metadata(f"127.0.0.1:{port}", timeout_s=2)


def test_fetch_times_out():
    with socket.socket() as silent:  # accepts the connection, never answers
        silent.bind(("127.0.0.1", 0))
        silent.listen(1)
        with pytest.raises(MetadataError, match="not reachable"):
            fetch_metadata(f"127.0.0.1:{silent.getsockname()[1]}", timeout_s=0.3)


def test_sensor_url():
    assert sensor_url("os-1.local", "/api/v1/time") == "http://os-1.local/api/v1/time"
    assert sensor_url("https://10.0.0.2:8443/", "/x") == "https://10.0.0.2:8443/x"
