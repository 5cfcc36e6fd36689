"""Scoring a run of the pipeline against the simulator's truth, both ways, matched in time.

Each report (the confirmed tracks, status ``T``, of one tick's TargetReport: what the feed
would show) is compared with the truth at the report's own instant. Distances are taken to
each target's footprint (its hull rectangle turned to its course, as
``plugins/tools/feed_score.py`` does), so a detection of a 60 m ship's bow is no error.

- A report *matches* a target when it lies within the gate of its footprint: ``gate_m``, or
  ``gate_pct`` of the target's range when that is larger (a camera-only range from the sea's
  edge is a few per cent good at 200 m; a fixed 3 m gate would call it a phantom).
- *Recall* within R: of the target-ticks with the target within R of the own ship, the share
  with a matching report. *Precision*: matched reports over all reports.
- *False targets per minute*: tracks (by track id) most of whose reports match nothing.
- *Position error*: the footprint distance of each matched report, in metres and in % of the
  target's range; *bearing error*: between the bearing of the report and that of the
  footprint's nearest point, from the own ship.
- *Class accuracy*: of the matched reports, the share whose class is the target's.
- *Recall in view* within R (``recall_R_in_view``): recall over the target-ticks whose
  truth says the target was inside some camera's image (``TickTruth.in_view``): what a rig
  of forward cameras can do, against the all-round ``recall_R``. None when no truth carries
  the flag.

Everything is per tick and per target as numpy arrays; :class:`Samples` adds runs together.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from plugins.tools.fusion_scenes import TickTruth

RANGE_BINS_M: tuple[float, ...] = (50.0, 100.0, 200.0)
SOURCES: tuple[str, ...] = ("lidar", "fused", "camera")


@dataclass(frozen=True)
class Reported:
    """One confirmed track in one report, placed in the scenario's tangent plane."""

    track_id: int
    ne: tuple[float, float]
    class_name: str = "unknown"
    source: str = "lidar"


@dataclass(frozen=True)
class TickReport:
    t_ns: int
    tracks: tuple[Reported, ...] = ()
    tick_ms: float | None = None  # None: no tick ran at this instant
    level: str = ""


def footprint(truth: TickTruth, ne: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point ``(m, 2)`` to each target's footprint ``(m, n)``, and the
    footprint's nearest point ``(m, n, 2)``."""
    d = np.asarray(ne, dtype=np.float64).reshape(-1, 1, 2) - truth.ne[None, :, :]
    c, s = np.cos(truth.course_rad), np.sin(truth.course_rad)
    along = d[..., 0] * c + d[..., 1] * s
    across = -d[..., 0] * s + d[..., 1] * c
    hl, hw = truth.length_m / 2, truth.width_m / 2
    dist = np.hypot(np.maximum(np.abs(along) - hl, 0.0), np.maximum(np.abs(across) - hw, 0.0))
    a, b = np.clip(along, -hl, hl), np.clip(across, -hw, hw)
    near = truth.ne[None, :, :] + np.stack([a * c - b * s, a * s + b * c], axis=-1)
    return dist, near


def _bearing(own: np.ndarray, ne: np.ndarray) -> np.ndarray:
    d = ne - own
    return np.degrees(np.arctan2(d[..., 1], d[..., 0]))


@dataclass
class Samples:
    """The raw outcome of one or more runs, which :meth:`summary` turns into the metrics."""

    bins: tuple[float, ...] = RANGE_BINS_M
    target_range: list[np.ndarray] = field(default_factory=list)  # per target-tick
    target_found: list[np.ndarray] = field(default_factory=list)
    target_in_view: list[np.ndarray] = field(default_factory=list)  # only truth with the flag
    view_found: list[np.ndarray] = field(default_factory=list)
    view_range: list[np.ndarray] = field(default_factory=list)
    reports: int = 0
    matched_reports: int = 0
    error_m: list[np.ndarray] = field(default_factory=list)  # per matched report
    error_range: list[np.ndarray] = field(default_factory=list)
    centre_m: list[np.ndarray] = field(default_factory=list)  # to the waterline centre
    bearing_err: list[np.ndarray] = field(default_factory=list)
    class_ok: list[np.ndarray] = field(default_factory=list)
    error_source: list[str] = field(default_factory=list)
    tracks: int = 0
    false_tracks: int = 0
    duration_s: float = 0.0
    tick_ms: list[float] = field(default_factory=list)
    levels: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def add_run(self, truth: Sequence[TickTruth], reports: Sequence[TickReport],
                period_s: float = 0.1, gate_m: float = 3.0, gate_pct: float = 5.0) -> None:
        """One run: the truth and the report of each tick, in the same order."""
        if len(truth) != len(reports):
            raise ValueError(f"{len(truth)} truth ticks but {len(reports)} reports")
        by_track: dict[int, list[bool]] = defaultdict(list)
        for tt, rep in zip(truth, reports, strict=True):
            if rep.tick_ms is not None:
                self.tick_ms.append(rep.tick_ms)
                self.levels[rep.level] += 1
            rng = tt.range_m
            n = len(rng)
            found = np.zeros(n, bool)
            if rep.tracks and n:
                ne = np.array([r.ne for r in rep.tracks], dtype=np.float64)
                dist, near = footprint(tt, ne)
                ok = dist <= np.maximum(gate_m, gate_pct / 100.0 * rng)[None, :]
                found = np.asarray(ok.any(axis=0), bool)
                best = np.argmin(np.where(ok, dist, np.inf), axis=1)
                hit = np.asarray(ok.any(axis=1), bool)
                rows = np.flatnonzero(hit)
                cols = best[hit]
                self.matched_reports += int(hit.sum())
                self.error_m.append(dist[rows, cols])
                self.error_range.append(rng[cols])
                self.centre_m.append(np.hypot(*(ne[rows] - tt.ne[cols]).T))
                err = _bearing(tt.own_ne, ne[rows]) - _bearing(tt.own_ne, near[rows, cols])
                self.bearing_err.append(np.abs((err + 180.0) % 360.0 - 180.0))
                self.class_ok.append(np.array([rep.tracks[i].class_name == tt.classes[j]
                                               for i, j in zip(rows, cols, strict=True)], bool))
                self.error_source += [rep.tracks[i].source for i in rows]
                for r, h in zip(rep.tracks, hit, strict=True):
                    by_track[r.track_id].append(bool(h))
            elif rep.tracks:
                for r in rep.tracks:
                    by_track[r.track_id].append(False)
            self.reports += len(rep.tracks)
            self.target_range.append(rng)
            self.target_found.append(found)
            if tt.in_view is not None:
                view = np.asarray(tt.in_view, bool)
                self.target_in_view.append(view)
                self.view_found.append(found)
                self.view_range.append(rng)
        self.tracks += len(by_track)
        self.false_tracks += sum(1 for h in by_track.values() if np.mean(h) < 0.5)
        self.duration_s += len(truth) * period_s

    def summary(self) -> dict[str, float | int | None]:
        rng = _cat(self.target_range)
        found = _cat(self.target_found).astype(bool)
        out: dict[str, float | int | None] = {}
        for b in self.bins:
            inside = rng <= b
            out[f"recall_{int(b)}"] = _share(found[inside])
            out[f"samples_{int(b)}"] = int(inside.sum())
        v_rng, v_found = _cat(self.view_range), _cat(self.view_found).astype(bool)
        view = _cat(self.target_in_view).astype(bool)
        for b in self.bins:
            inside = view & (v_rng <= b)
            out[f"recall_{int(b)}_in_view"] = _share(v_found[inside])
            out[f"samples_{int(b)}_in_view"] = int(inside.sum())
        err, er = _cat(self.error_m), _cat(self.error_range)
        pct = 100.0 * err / np.maximum(er, 1.0)
        ok = _cat(self.class_ok).astype(bool)
        out.update(
            precision=self.matched_reports / self.reports if self.reports else None,
            reports=self.reports, tracks=self.tracks, false_tracks=self.false_tracks,
            false_per_min=self.false_tracks / (self.duration_s / 60.0) if self.duration_s
            else None,
            position_p50_m=_pct(err, 50), position_p95_m=_pct(err, 95),
            position_p50_pct=_pct(pct, 50), position_p95_pct=_pct(pct, 95),
            centre_p95_m=_pct(_cat(self.centre_m), 95),
            bearing_p95_deg=_pct(_cat(self.bearing_err), 95),
            class_accuracy=_share(ok), class_accuracy_past_100=_share(ok[er > 100.0]),
            tick_ms_p50=_pct(np.array(self.tick_ms), 50),
            tick_ms_p99=_pct(np.array(self.tick_ms), 99),
            ticks=len(self.tick_ms), duration_s=round(self.duration_s, 3))
        src = np.array(self.error_source, dtype=object)
        for name in SOURCES:  # the goal "p95 within 1 % of range" is for fused targets
            mine = src == name if src.size == pct.size else np.zeros(pct.size, bool)
            out[f"matched_{name}"] = int(mine.sum())
            out[f"position_p95_pct_{name}"] = _pct(pct[mine], 95)
        return out

    def errors_by_range(self) -> tuple[np.ndarray, np.ndarray]:
        """(range, position error) of every matched report, for the error-vs-range plot."""
        return _cat(self.error_range), _cat(self.error_m)


def _cat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0)


def _share(flags: np.ndarray) -> float | None:
    return float(np.mean(flags)) if flags.size else None


def _pct(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if values.size else None


def rmse(errors: np.ndarray) -> float | None:
    e = np.asarray(errors, dtype=np.float64)
    e = e[np.isfinite(e)]
    return float(math.sqrt(np.mean(e * e))) if e.size else None
