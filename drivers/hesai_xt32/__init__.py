"""Hesai Pandar XT32 LiDAR driver plugin (UDP point-cloud protocol 6.1)."""

from __future__ import annotations

from typing import Any

from drivers.hesai_xt32.driver import FrameAssembler, Xt32Driver, Xt32Options, replay_pcap
from edge.hookspecs import hookimpl

__all__ = ["FrameAssembler", "Xt32Driver", "Xt32Options", "replay_pcap"]


@hookimpl
def edge_register_drivers(catalog: Any) -> None:
    catalog.add("hesai_xt32", Xt32Driver, options=Xt32Options,
                summary="Hesai Pandar XT32 LiDAR, UDP point-cloud packets (protocol 6.1)")
