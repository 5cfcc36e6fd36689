"""The fusion strategy interface: numeric work that turns a bundle into detections."""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from time import perf_counter

import numpy as np

from edge.config import StrategySpec
from edge.messages import Bundle, Detection

_LOG = logging.getLogger(__name__)


class StageClock:
    """Wall time of each named stage of one tick, in seconds, and ``background``: the load of
    work the strategy runs off the tick for it (a camera worker's seconds per camera frame
    over the frame interval, smoothed; None when the tick used none). Over 1 the background
    work cannot keep up with its camera, whatever the tick's own cost; the frame budget
    steps down for it as for a tick over the budget (:func:`edge.scheduler.choose_quality`).
    """

    def __init__(self) -> None:
        self.costs: dict[str, float] = {}
        self.background: float | None = None

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = perf_counter()
        try:
            yield
        finally:
            self.costs[name] = self.costs.get(name, 0.0) + perf_counter() - t0


@dataclass(frozen=True)
class Level:
    """One way a strategy can run a tick, and the sensors it needs for it: ``needs`` are
    sensor names that must have fresh, usable data in the bundle (a LiDAR's frame, a
    camera's image, both images of a stereo pair)."""

    name: str
    needs: frozenset[str] = frozenset()
    # a rung the frame budget may step down to; False for a fallback only the sensors
    # force (camera-only detections when the LiDAR is dead are not a cheaper LiDAR tick)
    budget: bool = True


class Strategy(ABC):
    """Runs in a worker thread, never on the event loop.

    ``levels`` lists what the strategy can do, best first, each with the sensors it needs
    (simple strategies declare only the names, as ``quality_levels``, and need nothing
    beyond the master's frame). For each tick the pipeline asks :meth:`select_level` for the
    best level at or below the budget's cap that the bundle's sensors allow, and passes its
    index to :meth:`process`. ``unavailable`` holds levels that cannot run at all (a
    detector that failed to load), with the reason, for the status. ``tick_streams`` are
    camera streams whose images drive ticks while the master LiDAR is silent (so camera-only
    detections continue without it); empty for a strategy that needs the LiDAR.
    """

    quality_levels: tuple[str, ...] = ("full",)

    def __init__(self, spec: StrategySpec) -> None:
        self.spec = spec
        self.levels: tuple[Level, ...] = tuple(Level(n) for n in type(self).quality_levels)
        self.unavailable: dict[str, str] = {}
        self.tick_streams: tuple[str, ...] = ()

    def set_levels(self, levels: Iterable[Level]) -> None:
        """Declare the levels (best first); ``quality_levels``, the rungs the budget steps
        through, are the leading levels with ``budget`` set (the fallbacks come last)."""
        self.levels = tuple(levels)
        n = next((i for i, lv in enumerate(self.levels) if not lv.budget), len(self.levels))
        if any(lv.budget for lv in self.levels[n:]):
            raise ValueError("levels the budget may choose (budget=True) must come before "
                             "the sensor-only fallbacks")
        self.quality_levels = tuple(lv.name for lv in self.levels[:n])

    def present(self, bundle: Bundle) -> set[str]:
        """The sensors with usable data in this bundle: every LiDAR frame, every camera with
        its image (a stereo camera with both of its images). Override to refuse data the
        strategy cannot use (an image of the wrong size for its calibration)."""
        have = set(bundle.clouds)
        streams = set(bundle.images)
        for stream in streams:
            base, sep, side = stream.rpartition("/")
            if not sep:
                have.add(stream)
            elif side == "left" and f"{base}/right" in streams:
                have.add(base)
        return have

    def select_level(self, bundle: Bundle, cap: int = 0) -> int:
        """The best level at index ``cap`` or below (cheaper) whose sensors are all present;
        the last level when none fits (it then works with whatever the bundle has).

        The pipeline calls it once per tick, just before :meth:`process` with the same
        bundle, and the report names the level it returns: a strategy whose level depends on
        more than the sensors (a camera result computed off the tick, fresh or not)
        overrides it so that this is the level that runs."""
        have = self.present(bundle)
        cap = min(max(0, cap), max(len(self.quality_levels) - 1, 0))
        for i in range(cap, len(self.levels)):
            lv = self.levels[i]
            if lv.name not in self.unavailable and lv.needs <= have:
                return i
        return len(self.levels) - 1

    def obstacle_cloud(self) -> np.ndarray | None:
        """The obstacle points (water, own vessel and clutter removed) of the latest
        :meth:`process` call, (N, 3) body FRD metres at the bundle's time, for the
        autopilot's proximity sectors (:func:`edge.occupancy.sector_ranges`); None when the
        strategy has no LiDAR points (the sectors then come from the tracks alone)."""
        return None

    @abstractmethod
    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Detection]:
        """Detections in the body frame for one bundle, timing each stage on ``clock``.
        ``quality`` is the index into ``levels`` that :meth:`select_level` chose."""
