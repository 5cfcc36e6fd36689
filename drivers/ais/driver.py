"""The AIS receiver driver: a dAISy / Quark-elec / transponder NMEA output over UDP or serial."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

from drivers.ais.decoder import AisDecoder
from drivers.ais.options import DEFAULT_UDP_PORT, AisOptions
from edge.config import SensorSpec
from edge.driver import Driver, Publish
from edge.serial_port import fail_once, serial_reader
from edge.udp import udp_listener

POLL_S = 0.05  # the timer that expires fragments and vessels and sends held-back pictures


class AisDriver(Driver):
    """Publishes the receiver's whole AisPicture (``route="bundle"``: the latest rides in
    every bundle as ``extras["ais"][name]``)."""

    streams: tuple[str, ...] = ("nmea",)

    def __init__(self, spec: SensorSpec) -> None:
        super().__init__(spec)
        opts = spec.options
        assert isinstance(opts, AisOptions)
        self.options = opts
        self.decoder = self.make_decoder()

    def make_decoder(self) -> AisDecoder:
        """A fresh decoder counting into this driver's counters (replay uses it too)."""
        o = self.options
        return AisDecoder(self.name, self.counters, datagrams=o.listen is not None,
                          fragment_timeout_s=o.fragment_timeout_s, expire_s=o.expire_s,
                          expire_moving_s=o.expire_moving_s, moving_mps=o.moving_mps,
                          static_keep_s=o.static_keep_s, max_rate_hz=o.max_rate_hz,
                          idle_publish_s=o.idle_publish_s, silence_s=o.silence_s,
                          max_latency_s=o.max_latency_s, keep_own_ship=o.own_ship,
                          max_vessels=o.max_vessels)

    def status(self) -> dict[str, Any]:
        status = super().status()
        d = self.decoder
        status["vessels"] = sum(e.vessel is not None for e in d.vessels.values())
        status["fragments_pending"] = d.assembler.pending
        if d.own is not None:
            status["own_ship"] = {"mmsi": d.own.mmsi, "lat_deg": d.own.lat_deg,
                                  "lon_deg": d.own.lon_deg}
        return status

    def _out(self, msgs: list[Any], publish: Publish) -> None:
        for msg in msgs:
            publish(msg)
            self.mark_published()

    def _deliver(self, data: bytes, host_rx_ns: int, publish: Publish) -> None:
        self.raw("nmea", data, host_rx_ns)
        self._out(self.decoder.feed("nmea", data, host_rx_ns), publish)

    async def _poll(self, publish: Publish) -> None:
        while True:
            await asyncio.sleep(POLL_S)
            self._out(self.decoder.poll(time.time_ns()), publish)

    async def run(self, publish: Publish) -> None:
        self.decoder = self.make_decoder()  # a restart starts from a clean stream
        self.decoder.timebase = self.timebase
        poll = asyncio.create_task(self._poll(publish), name=f"{self.name}:poll")
        try:
            if self.options.listen is not None:
                async with udp_listener(self.name, self.options.listen, DEFAULT_UDP_PORT,
                                        lambda data, t: self._deliver(data, t, publish),
                                        self.counters, self.notes, rcvbuf=256 * 1024):
                    await asyncio.get_running_loop().create_future()  # until cancelled
            else:
                assert self.options.port is not None
                failed: asyncio.Future[None] = asyncio.get_running_loop().create_future()
                with serial_reader(self.name, self.options.port, self.options.baud,
                                   lambda data, t: self._deliver(data, t, publish),
                                   fail_once(failed)):
                    self.notes["port"] = self.options.port
                    await failed
        finally:
            poll.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await poll
