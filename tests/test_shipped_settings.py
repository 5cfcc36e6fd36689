"""The settings we push to the sensors agree with the example configuration that reads them.

``firmware_configs/`` says what the XT32 sends and where; ``systemd/config.example.yaml`` says
where the driver listens and what it expects. When they drift, a boat set up from the two
files gets no GPS packets (or the NMEA output's own sentences on the GPS port) and a return
mode warning at every start.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.hesai_xt32.driver import DEFAULT_PORT
from drivers.hesai_xt32.gps import DEFAULT_GPS_PORT
from drivers.hesai_xt32.ptc import return_mode_name
from edge.config import load_config
from edge.plugins import build_registry
from edge.udp import parse_hostport
from firmware_configs.hesai_xt32.push import load_settings

REPO = Path(__file__).resolve().parents[1]
SETTINGS = REPO / "firmware_configs" / "hesai_xt32" / "settings.yaml"
EXAMPLE = REPO / "systemd" / "config.example.yaml"


@pytest.fixture(scope="module")
def shipped() -> dict:
    return load_settings(SETTINGS).wanted()


@pytest.fixture(scope="module")
def example():
    return load_config(EXAMPLE, build_registry(load_entry_points=False))


def _xt32(example):
    blocks = [s for s in example.sensors.values() if s.driver == "hesai_xt32"]
    assert blocks, "the example configuration has no hesai_xt32 block"
    return [b.options for b in blocks]


def test_ports_agree(shipped: dict, example) -> None:
    for opts in _xt32(example):
        assert parse_hostport(opts.listen, DEFAULT_PORT)[1] == shipped["dest_lidar_udp_port"]
        assert opts.gps_listen is not None
        assert parse_hostport(opts.gps_listen, DEFAULT_GPS_PORT)[1] == shipped["dest_gps_udp_port"]


def test_return_mode_and_spin_rate_agree(shipped: dict, example) -> None:
    for opts in _xt32(example):
        if opts.return_mode is not None:
            assert return_mode_name(opts.return_mode) == shipped["return_mode"]
        if opts.rpm is not None:
            assert opts.rpm == shipped["spin_rate"]


def test_gps_packets_stay_off_the_nmea_ports(shipped: dict, example) -> None:
    """The sensor's GPS packets must not land where NMEA 0183 is sent or received."""
    nmea_ports = {parse_hostport(s.options.target)[1] for s in example.outputs
                  if s.sink == "nmea_udp"}
    nmea_ports |= {parse_hostport(s.options.listen)[1] for s in example.sensors.values()
                   if s.driver == "nmea_gnss" and s.options.listen is not None}
    assert nmea_ports, "the example configuration sends no NMEA"
    assert shipped["dest_gps_udp_port"] not in nmea_ports
    assert shipped["dest_lidar_udp_port"] not in nmea_ports
