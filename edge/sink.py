"""The output sink interface."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import Counter

from edge.channel import Latest
from edge.config import SinkSpec
from edge.messages import TargetReport


class Sink(ABC):
    """Sends target reports somewhere (a chart plotter, an autopilot, a log).

    ``run`` awaits reports from its own latest-value channel and runs until cancelled; it
    raises only when it cannot go on (the supervisor restarts it).
    """

    def __init__(self, spec: SinkSpec) -> None:
        self.spec = spec
        self.counters: Counter[str] = Counter()

    @abstractmethod
    async def run(self, reports: Latest[TargetReport]) -> None:
        """Send every report taken from ``reports``."""
