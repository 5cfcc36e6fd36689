"""AIS receiver (driver "ais"): ``!AIVDM`` / ``!AIVDO`` over UDP or serial, decoded with pyais
into a per-MMSI picture of the vessels around (``edge.messages.AisPicture``)."""

from __future__ import annotations

from typing import Any

from drivers.ais.decoder import AisDecoder, position_of, report_time, static_of
from drivers.ais.driver import AisDriver
from drivers.ais.options import AisOptions
from edge.hookspecs import hookimpl

__all__ = ["AisDecoder", "AisDriver", "AisOptions", "edge_register_drivers", "position_of",
           "report_time", "static_of"]


@hookimpl
def edge_register_drivers(catalog: Any) -> None:
    catalog.add("ais", AisDriver, options=AisOptions,
                summary="AIS receiver: !AIVDM/!AIVDO over UDP or serial (pyais)")
