"""The fusion strategy interface: numeric work that turns a bundle into detections."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from contextlib import contextmanager
from time import perf_counter

from edge.config import StrategySpec
from edge.messages import Bundle, Detection


class StageClock:
    """Wall time of each named stage of one tick, in seconds."""

    def __init__(self) -> None:
        self.costs: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = perf_counter()
        try:
            yield
        finally:
            self.costs[name] = self.costs.get(name, 0.0) + perf_counter() - t0


class Strategy(ABC):
    """Runs in a worker thread, never on the event loop.

    ``quality_levels`` lists what the strategy can do, best first; the scheduler passes the
    index of the level that fits the frame budget.
    """

    quality_levels: tuple[str, ...] = ("full",)

    def __init__(self, spec: StrategySpec) -> None:
        self.spec = spec

    @abstractmethod
    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Detection]:
        """Detections in the body frame for one bundle, timing each stage on ``clock``."""
