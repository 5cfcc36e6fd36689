"""What the live scheduler did with each master frame, recorded so that a replay does the same.

A daemon under load drops frames (latest wins), steps its quality down to stay in budget and
sees sensors go missing by its own clock; a replay on an idle desk would take every frame at
full quality with every sensor present, and so track something else than the boat did. The
recorder writes one record per tick on the ``/edge/ticks`` channel: the tick's time (its
master frame's stamp), the quality level the budget chose, the sensors the bundle named
missing, and when (host UTC) the bundle was made: a loaded daemon makes it late, with the
GNSS fixes and images that came in meanwhile, and a replay holds the frame back until it
has fed the packets received by then. ``edge replay`` follows them unless told ``--replan``: a frame the live daemon never
ticked is skipped, every other one runs at its recorded level with its recorded sensors
missing. Frames after the last record (a crash or a cut file lost the records of the last
ticks, which are written after their frames) are the replay scheduler's own to decide.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import NamedTuple

TOPIC = "/edge/ticks"
CHANNEL_METADATA = {"edge": "ticks"}
ENCODING = "application/json"


class PlannedTick(NamedTuple):
    quality: str  # the quality level's name (the strategy's rung)
    missing: tuple[str, ...]  # sensors the bundle named missing
    made_ns: int | None = None  # host UTC (the packets' receive-time scale) of the bundle


def encode(t_ns: int, quality: str, missing: Iterable[str], made_ns: int | None = None
           ) -> bytes:
    rec: dict[str, object] = {"t_ns": int(t_ns), "quality": quality, "missing": sorted(missing)}
    if made_ns is not None:
        rec["made_ns"] = int(made_ns)
    return json.dumps(rec, separators=(",", ":")).encode()


def decode(data: bytes) -> tuple[int, PlannedTick]:
    """One record; ValueError (with what was wrong) for anything else."""
    try:
        rec = json.loads(data)
        t_ns, quality, missing = int(rec["t_ns"]), str(rec["quality"]), rec.get("missing", [])
        made = rec.get("made_ns")
        made_ns = None if made is None else int(made)
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"not a tick record ({err})") from err
    if not isinstance(missing, list) or not all(isinstance(m, str) for m in missing):
        raise ValueError("not a tick record (missing is not a list of sensor names)")
    return t_ns, PlannedTick(quality, tuple(missing), made_ns)


class TickPlan:
    """The recorded ticks by frame time."""

    def __init__(self, ticks: Mapping[int, PlannedTick]) -> None:
        self._ticks = dict(ticks)
        self.last_ns = max(self._ticks, default=-1)

    def __len__(self) -> int:
        return len(self._ticks)

    def get(self, t_ns: int) -> PlannedTick | None:
        return self._ticks.get(t_ns)

    def skips(self, t_ns: int) -> bool:
        """A frame up to the last record that the live daemon did not tick (the recording
        starts with the daemon, so a frame before the first record was not ticked either)."""
        return t_ns <= self.last_ns and t_ns not in self._ticks
