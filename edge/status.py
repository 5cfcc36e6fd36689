"""The daemon's status: sensor health, the one-line summary, and the JSON status file.

The status itself is a plain dict (JSON-ready) that the daemon assembles from its parts:

    {"state", "uptime_s", "time_utc_ns", "master",
     "sensors":  {name: {"state": starting|ok|missing, "age_s", "messages", "driver",
                         "counters", "supervisor": {...}}},
     "missing":  [names],
     "pipeline": {"supervisor": {...}, "scheduler": {... "recent": [tick records]}},
     "sinks":    {name: {"sink", "counters", "reports", "dropped", "supervisor": {...}}},
     "nav": {"mode": gnss|dead reckoning, "position_error_m", "valid", "last_fix_age_s",
             "position", "velocity", "heading", "attitude" (the sensor feeding each),
             "heading_note", "attitude_note", "heading_disagreements": [...], the NavState},
     "targets": [{...}], "notify": {...}}

Targets are shown as they are at the status's instant (``time_utc_ns``, the daemon's UTC:
:func:`edge.target_motion.at_many`), each with ``age_s``, the age of the measurement under it
(now minus ``seen_t_ns``), its CPA/TCPA and collision-risk flag, position and velocity
sigma, and its AIS identity (``mmsi``, ``name``, ``ais``). ``risk`` at the top level lists
the track ids at risk.

:class:`StatusWriter` writes the file off the event loop (the JSON of a full status takes
milliseconds, tens of them on a loaded core).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import enum
import json
import logging
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from edge.messages import Target, TargetReport
from edge.target_motion import at_many

_LOG = logging.getLogger(__name__)


class SensorState(str, enum.Enum):
    STARTING = "starting"  # not heard from yet, still within the timeout after start
    OK = "ok"
    MISSING = "missing"  # silent for longer than the timeout


WARN_EVERY_S = 60.0  # at most one "missing" warning per sensor this often


class SensorHealth:
    """Tracks which sensors publish, from each driver's last publish time (monotonic)."""

    def __init__(self, names: Iterable[str], timeout_s: float, started_mono: float) -> None:
        self.timeout_s = timeout_s
        self.started_mono = started_mono
        self.states: dict[str, SensorState] = {n: SensorState.STARTING for n in names}
        self.ages: dict[str, float | None] = {n: None for n in self.states}
        self.dropouts: dict[str, int] = {n: 0 for n in self.states}  # times it went missing
        self._warned: dict[str, tuple[float, int]] = {}  # last warning: (when, dropouts then)

    def update(self, last_seen: Mapping[str, float | None], now: float,
               timeouts: Mapping[str, float] | None = None) -> dict[str, SensorState]:
        """Recompute every sensor's state; log each change.

        ``timeouts`` overrides the silence allowed per sensor (a LiDAR's is about its frame
        period, so a dead one is reported within a frame, not after a second).
        """
        for name, old in self.states.items():
            seen = last_seen.get(name)
            age = None if seen is None else max(0.0, now - seen)
            self.ages[name] = age
            limit = self.timeout_s if timeouts is None else timeouts.get(name, self.timeout_s)
            if age is not None and age <= limit:
                new = SensorState.OK
            elif seen is None and now - self.started_mono <= self.timeout_s:
                new = SensorState.STARTING
            else:
                new = SensorState.MISSING
            if new is not old:
                if new is SensorState.MISSING:
                    self._warn_missing(name, age, now)
                elif new is SensorState.OK and old is SensorState.MISSING:
                    _LOG.debug("sensor %s is back", name)
                self.states[name] = new
        return dict(self.states)

    def _warn_missing(self, name: str, age: float | None, now: float) -> None:
        """One warning per sensor per ``WARN_EVERY_S``: a sensor that drops out for a frame
        now and then (a loaded sender, a lossy link) must not flood the log; the count of
        dropouts in between goes with the next warning and into the status."""
        self.dropouts[name] += 1
        last, count = self._warned.get(name, (-math.inf, 0))
        if now - last < WARN_EVERY_S:
            return
        since = self.dropouts[name] - count - 1
        _LOG.warning("sensor %s missing: nothing for %s%s", name,
                     "ever" if age is None else f"{age:.1f} s",
                     f" ({since} more dropouts in the last {now - last:.0f} s)" if since > 0
                     else "")
        self._warned[name] = (now, self.dropouts[name])

    def missing(self) -> list[str]:
        return [n for n, s in self.states.items() if s is SensorState.MISSING]


def _r(value: float, digits: int) -> float | None:
    """Rounded; None (JSON's null) where not known (a NaN CPA: a lost target, no own ship)."""
    return round(value, digits) if math.isfinite(value) else None


def target_dict(t: Target) -> dict[str, Any]:
    """A target as the status file and the CLI table show it (degrees for angles), JSON as
    it is (what is not known, a lost target's CPA, is None); ``age_s`` is how old its
    latest measurement is at ``t_ns``."""
    seen = t.seen_t_ns or t.t_ns
    return {"id": t.track_id, "number": t.number, "status": t.status, "class": t.class_name,
            "lat_deg": round(t.lat_deg, 7), "lon_deg": round(t.lon_deg, 7),
            "range_m": round(t.range_m, 2),
            "bearing_deg": round(math.degrees(t.bearing_rad) % 360.0, 2),
            "course_deg": round(math.degrees(t.course_rad) % 360.0, 2),
            "speed_mps": round(t.speed_mps, 2), "points": t.n_points, "t_ns": t.t_ns,
            "seen_t_ns": seen, "age_s": round((t.t_ns - seen) / 1e9, 3),
            "cpa_m": _r(t.cpa_m, 1), "tcpa_s": _r(t.tcpa_s, 1), "risk": bool(t.risk),
            "sigma_pos_m": _r(t.sigma_pos_m, 2), "sigma_vel_mps": _r(t.sigma_vel_mps, 3),
            "length_m": _r(t.length_m, 2), "width_m": _r(t.width_m, 2),
            "source": t.source, "mmsi": t.mmsi, "name": t.ship_name, "ais": t.ais}


def report_targets(report: TargetReport | None, now_ns: int | None = None,
                   cpa_limit_m: float = math.inf, tcpa_limit_s: float = math.inf
                   ) -> list[dict[str, Any]]:
    """The report's targets as :func:`target_dict`; with ``now_ns``, moved to that instant
    first (as a sink sends them), CPA/TCPA and risk judged with the limits."""
    if report is None:
        return []
    targets = report.targets
    if now_ns is not None:
        targets = tuple(at_many(targets, report.own, now_ns, cpa_limit_m, tcpa_limit_s))
    return [target_dict(t) for t in targets]


def summary_line(status: Mapping[str, Any]) -> str:
    """One line for systemd's STATUS=, e.g.
    ``ticks 1234, targets 5, lidar_bow ok, gnss ok, missing: none, drops 3, misses 0, q=full``,
    then ``dead reckoning +-4.2 m`` across a GNSS gap, ``no attitude`` when roll and pitch
    are assumed 0, and the clock model's state (``clock locked +-3 us``, ``clock unlocked``).
    """
    sched = status.get("pipeline", {}).get("scheduler", {})
    parts = [f"ticks {sched.get('ticks', 0)}", f"targets {len(status.get('targets', []))}"]
    parts += [f"{name} {s.get('state', '?')}" for name, s in status.get("sensors", {}).items()]
    missing = status.get("missing") or []
    parts.append(f"missing: {', '.join(missing) if missing else 'none'}")
    parts += [f"drops {sched.get('dropped', 0)}", f"misses {sched.get('misses', 0)}",
              f"q={sched.get('level', '?')}"]
    if sched.get("ran") and sched.get("ran") != sched.get("level"):
        parts.append(f"level {sched['ran']}")  # the sensors present allowed only this
    nav = status.get("nav") or {}
    if nav.get("mode") == "dead reckoning":
        parts.append(f"dead reckoning +-{nav.get('position_error_m', '?')} m")
    if nav.get("mode") is not None and nav.get("attitude_note"):
        parts.append("no attitude")
    clock = status.get("clock") or {}
    if clock.get("state") in ("locked", "holdover"):
        bound = clock.get("error_bound_us")
        parts.append(f"clock {clock['state']}" + (f" +-{bound:.0f} us" if bound is not None
                                                  else ""))
    elif clock.get("state") in ("unlocked", "free"):
        parts.append(f"clock {clock['state']}")
    if status.get("state") not in (None, "running"):
        parts.insert(0, str(status["state"]))
    return ", ".join(parts)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return obj.tolist()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    return repr(obj)


def to_json(status: Mapping[str, Any]) -> str:
    return json.dumps(json_safe(status), indent=2, default=_jsonable)


def json_safe(obj: Any) -> Any:
    """NaN and infinities become null: JSON has no spelling for them."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def write_status_text(path: str | Path, text: str) -> None:
    """Write ``text`` atomically: a temp file in the same folder, then rename."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text + "\n", encoding="utf-8")
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class StatusWriter:
    """Writes the status file on a thread of its own, so the event loop does not wait for
    the JSON or the disk: at most one write in flight, and a newer status replaces one
    still waiting (only the latest matters). The status is made JSON-safe (a copy of its
    containers) on the loop, before it is handed over, so the drivers may go on changing
    theirs. A failing write is logged once until one succeeds again."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="edge-status")
        self._pending: Any = None
        self._task: asyncio.Task[None] | None = None
        self.failed = False
        self.written = 0

    def submit(self, status: Mapping[str, Any]) -> None:
        """Queue ``status`` (on the event loop); returns at once."""
        self._pending = json_safe(status)
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._drain(),
                                                                name="status-writer")

    async def _drain(self) -> None:
        loop = asyncio.get_running_loop()
        while self._pending is not None:
            data, self._pending = self._pending, None
            try:
                await loop.run_in_executor(self._pool, self._write, data)
            except Exception as err:  # noqa: BLE001 - the status must never stop the daemon
                if not self.failed:
                    _LOG.warning("cannot write status file %s: %s", self.path, err)
                self.failed = True
            else:
                self.failed = False
                self.written += 1

    def _write(self, data: Any) -> None:
        write_status_text(self.path, json.dumps(data, indent=2, default=_jsonable))

    async def flush(self) -> None:
        """Until the queued status is written."""
        if self._task is not None:
            await asyncio.shield(self._task)

    def close(self) -> None:
        self._pool.shutdown(wait=True)


def write_status_file(path: str | Path, status: Mapping[str, Any]) -> None:
    """Write ``status`` as JSON atomically: a temp file in the same folder, then rename.

    A reader never sees a half-written file. Raises OSError (the caller logs it).
    """
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(to_json(status) + "\n", encoding="utf-8")
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
