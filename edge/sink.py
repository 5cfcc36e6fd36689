"""The output sink interface."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable
from typing import ClassVar

from edge.channel import Latest
from edge.config import SinkSpec
from edge.messages import TargetReport


class Sink(ABC):
    """Sends target reports somewhere (a chart plotter, an autopilot, a log).

    ``run`` awaits reports from its own latest-value channel and runs until cancelled; it
    raises only when it cannot go on (the supervisor restarts it).

    A sink whose output needs own-ship positions (targets, which the pipeline places in
    WGS84 and has none of without a fix; relayed GGA/RMC) says so on its options model with
    ``NEEDS_POSITIONS: ClassVar[bool] = True``: a configuration with such a sink and no
    enabled position source (a driver whose options declare ``ROLE = "gnss"``) is refused
    by ``edge check-config`` and ``edge run``. A ``target`` (or ``*_target``) option holding
    ``host:port`` is where the sink sends UDP; validation warns when a sensor listens there.

    Every output describes the world at the instant it is sent: a sink moves each target to
    ``self.utc_now()`` (UTC ns, read just before sending) with
    :func:`edge.target_motion.at`, and stamps its sentence or message with that instant.
    The daemon sets ``utc_now`` to its clock model's UTC (the host clock disciplined by PPS
    where there is one); the default is the host clock.

    A sink that reads ``TargetReport.sectors`` (the LiDAR's nearest obstacle per 5-deg
    sector, for an autopilot's proximity picture) says so with ``reads_sectors = True``: the
    pipeline computes them only while some sink does (a millisecond or two a tick).
    """

    reads_sectors: ClassVar[bool] = False

    def __init__(self, spec: SinkSpec) -> None:
        self.spec = spec
        self.counters: Counter[str] = Counter()
        self.utc_now: Callable[[], int] = time.time_ns

    @abstractmethod
    async def run(self, reports: Latest[TargetReport]) -> None:
        """Send every report taken from ``reports``."""
