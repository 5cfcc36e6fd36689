"""Hesai Pandar XT32 LiDAR driver plugin: point-cloud protocol 6.1, GPS packets, PTC control."""

from __future__ import annotations

from typing import Any

from drivers.hesai_xt32.assembler import Xt32Decoder
from drivers.hesai_xt32.driver import FrameAssembler, Xt32Driver, Xt32Options, replay_pcap
from drivers.hesai_xt32.gps import GpsDecoder, GpsPacket, decode_gps_packet
from drivers.hesai_xt32.ptc import PtcClient, PtcConfig, PtcError, PtcStatus
from edge.hookspecs import hookimpl

__all__ = ["FrameAssembler", "GpsDecoder", "GpsPacket", "PtcClient", "PtcConfig", "PtcError",
           "PtcStatus", "Xt32Decoder", "Xt32Driver", "Xt32Options", "decode_gps_packet",
           "replay_pcap"]


@hookimpl
def edge_register_drivers(catalog: Any) -> None:
    catalog.add("hesai_xt32", Xt32Driver, options=Xt32Options,
                summary="Hesai Pandar XT32 LiDAR: UDP point cloud (protocol 6.1) and GPS/PPS "
                        "packets, PTC (TCP 9347) for calibration and status")
