"""The SBG Ellipse driver ("sbg_ellipse"): sbgECom over a serial port or UDP."""

from __future__ import annotations

import asyncio
from typing import ClassVar

from pydantic import ConfigDict, Field

from drivers.sbg.decoder import STREAM, SbgDecoder
from edge.config import SensorSpec
from edge.decode_guard import DEFAULT_MAX_CONSECUTIVE, DecodeGuard
from edge.driver import Driver, Publish
from edge.errors import DriverError
from edge.serial_port import fail_once, serial_reader
from edge.udp import ListenOrPort, udp_listener

DEFAULT_UDP_PORT = 1234  # the Ellipse-E's default UDP output port


class SbgEllipseOptions(ListenOrPort):
    """Exactly one of ``port`` (serial) or ``listen`` (UDP: the Ethernet Ellipse-E, or a
    serial-to-UDP bridge). The device must output the EKF_EULER, EKF_NAV, IMU_DATA and
    UTC_TIME logs (sbgCenter, or the sbgECom output commands)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    UDP_PORT: ClassVar[int | None] = DEFAULT_UDP_PORT
    ROLE: ClassVar[str] = "gnss"  # it gives positions (EKF_NAV) besides attitude

    port: str | None = Field(None, description="serial device, e.g. /dev/ttyUSB0")
    baud: int = Field(115200, gt=0)
    listen: str | None = Field(None, description="UDP host:port to receive on, e.g. "
                                                 "0.0.0.0:1234")
    rate_hz: float = Field(50.0, gt=0, le=1000, description="EKF_EULER output rate, for the "
                                                             "staleness watch")
    clock_tolerance_s: float = Field(86_400.0, gt=0, description="device UTC this far from "
                                                                 "the host's is not trusted")
    max_decode_exceptions: int = Field(DEFAULT_MAX_CONSECUTIVE, ge=1)



class SbgEllipseDriver(Driver):
    """Publishes an SBG Ellipse's attitude, IMU samples, position and velocity."""

    streams = (STREAM,)

    def __init__(self, spec: SensorSpec) -> None:
        super().__init__(spec)
        opts = spec.options
        assert isinstance(opts, SbgEllipseOptions)
        self.options = opts
        self.decoder = self.make_decoder()
        self._guard = DecodeGuard(self.name, self.counters,
                                  max_consecutive=opts.max_decode_exceptions)

    @property
    def expected_period_s(self) -> float:
        return 1.0 / self.options.rate_hz

    def make_decoder(self) -> SbgDecoder:
        """A fresh decoder (counting into this driver's counters), for live use and replay."""
        return SbgDecoder(self.name, self.counters, self.spec.mount,
                          self.options.clock_tolerance_s)

    async def run(self, publish: Publish) -> None:
        self.decoder = self.make_decoder()  # a restart starts from a clean stream
        self.decoder.clock.timebase = self.timebase
        loop = asyncio.get_running_loop()
        failed: asyncio.Future[None] = loop.create_future()

        def fatal(err: DriverError) -> None:
            if not failed.done():
                failed.set_exception(err)

        self._guard.arm(fatal)
        if self.options.listen is not None:
            await self._run_udp(publish, self.options.listen, failed)
        else:
            assert self.options.port is not None
            await self._run_serial(publish, self.options.port, failed)

    def _deliver(self, data: bytes, rx_ns: int, publish: Publish) -> None:
        self.raw(STREAM, data, rx_ns)
        msgs = self._guard.call(self.decoder.feed, STREAM, data, rx_ns)
        for msg in msgs or ():
            publish(msg)
            self.mark_published()

    async def _run_udp(self, publish: Publish, listen: str, failed: asyncio.Future[None]) -> None:
        async with udp_listener(self.name, listen, DEFAULT_UDP_PORT,
                                lambda data, t: self._deliver(data, t, publish),
                                self.counters, self.notes, rcvbuf=256 * 1024):
            await failed

    async def _run_serial(self, publish: Publish, port: str, failed: asyncio.Future[None]) -> None:
        with serial_reader(self.name, port, self.options.baud,
                           lambda data, t: self._deliver(data, t, publish), fail_once(failed)):
            self.notes["port"] = port
            await failed
