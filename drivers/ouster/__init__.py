"""Ouster OS0/OS1/OS2 LiDAR driver plugin (UDP lidar + IMU packets, fw 2.x/3.x)."""

from __future__ import annotations

from typing import Any

from drivers.ouster.driver import (
    FrameAssembler,
    OusterDecoder,
    OusterDriver,
    OusterOptions,
    replay_pcap,
)
from drivers.ouster.metadata import SensorInfo, fetch_metadata, load_metadata, parse_metadata
from edge.hookspecs import hookimpl

__all__ = ["FrameAssembler", "OusterDecoder", "OusterDriver", "OusterOptions", "SensorInfo",
           "fetch_metadata", "load_metadata", "parse_metadata", "replay_pcap"]


@hookimpl
def edge_register_drivers(catalog: Any) -> None:
    catalog.add("ouster", OusterDriver, options=OusterOptions,
                summary="Ouster OS0/OS1/OS2 LiDAR, UDP lidar + IMU packets (LEGACY, RNG19)")
