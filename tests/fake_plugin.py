"""A plugin used by tests: a fake driver, sink and strategy registered through the hooks."""

from __future__ import annotations

import asyncio
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict

from edge.config import SensorSpec, SinkSpec
from edge.driver import Driver, Publish
from edge.hookspecs import hookimpl
from edge.messages import PointCloud
from edge.sink import Sink


class FakeLidarOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    ROLE: ClassVar[str] = "lidar"
    rate_hz: float = 10.0
    points: int = 100


class FakeLidar(Driver):
    async def run(self, publish: Publish) -> None:
        opts: Any = self.spec.options
        i = 0
        while True:
            n = opts.points
            publish(PointCloud(self.name, 1_700_000_000_000_000_000 + i, np.zeros((n, 3), np.float32),
                               np.zeros(n, np.int64), np.zeros(n, np.float32),
                               np.zeros(n, np.uint16), np.zeros(n, np.uint8), frame_id=i))
            self.mark_published()
            i += 1
            await asyncio.sleep(1 / opts.rate_hz)


class ListSinkOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    label: str = "x"


class ListSink(Sink):
    received: ClassVar[list[Any]] = []

    def __init__(self, spec: SinkSpec) -> None:
        super().__init__(spec)

    async def run(self, reports: Any) -> None:
        while True:
            ListSink.received.append(await reports.get())


@hookimpl
def edge_register_drivers(catalog: Any) -> None:
    catalog.add("fake_lidar", lambda spec: FakeLidar(spec), options=FakeLidarOptions)


@hookimpl
def edge_register_sinks(catalog: Any) -> None:
    catalog.add("list_sink", ListSink, options=ListSinkOptions)


def make_spec(name: str = "lidar") -> SensorSpec:
    from edge.config import Mount

    return SensorSpec(name, "fake_lidar", Mount(), FakeLidarOptions())
