"""``edge score-feed``: an NMEA target feed, as a chart plotter received it, scored against truth.

The feed is what went over the wire: TLL sentences (target number, WGS84 position, UTC time),
one per line, optionally preceded by the receive time in integer ns (the demo's ``--feed`` file
writes them so). The truth is the simulator's JSONL (``edge simulate/demo --truth``): every
target's waterline centre, course and size, many times a second.

Every report is matched in time: the truth is interpolated to the report's own UTC time, and
its distance is taken to each target's footprint (the hull's rectangle, turned to its course),
not to its centre, so a detection of a 60 m ship's bow is not an error.

- A *track* is one target number on the feed, from its first report to a gap longer than
  ``gap_s`` (a number reused later is a new track, as a plotter sees it).
- A track is a *phantom* when most of its reports lie more than ``match_m`` from every target's
  footprint at the report's instant.
- *Recall* within ``recall_range_m``: for each target and each whole second it was that near the
  own ship, whether some report within ``window_s`` of that second (one report period of a
  1 Hz feed: reports follow the LiDAR frames, so their times wander against whole seconds)
  lay within ``match_m`` of its footprint.
- *Error*: for each report matched to a target, its distance to the footprint, also as a share
  of the target's range.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge.geo import geodetic_to_ned, ned_to_geodetic
from edge.hookspecs import hookimpl

NS = 1_000_000_000
DAY_NS = 86_400 * NS


@dataclass(frozen=True)
class Report:
    number: int
    t_ns: int  # the sentence's UTC time, on the truth's day
    lat: float
    lon: float
    name: str


@dataclass
class Truth:
    """Every target's track: times, lat/lon of the waterline centre, course, size, range."""

    ids: list[str]
    t_ns: dict[str, np.ndarray]
    lat: dict[str, np.ndarray]
    lon: dict[str, np.ndarray]
    range_m: dict[str, np.ndarray]
    course_rad: dict[str, np.ndarray]  # per truth time, unwrapped (a target may turn)
    size: dict[str, tuple[float, float]]  # length, width
    own: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # t, lat, lon of the own ship

    def at(self, target: str, t_ns: int) -> tuple[float, float, float] | None:
        """(lat, lon, range) at ``t_ns``; None outside the truth's time span."""
        t = self.t_ns[target]
        if t_ns < t[0] or t_ns > t[-1]:
            return None
        return (float(np.interp(t_ns, t, self.lat[target])),
                float(np.interp(t_ns, t, self.lon[target])),
                float(np.interp(t_ns, t, self.range_m[target])))

    def course(self, target: str, t_ns: int) -> float:
        """The target's course (rad) at ``t_ns``, between its truth records."""
        return float(np.interp(t_ns, self.t_ns[target], self.course_rad[target]))


def load_truth(path: Path) -> Truth:
    rows: dict[str, list[tuple[int, float, float, float, float]]] = defaultdict(list)
    own: dict[int, tuple[float, float]] = {}
    size: dict[str, tuple[float, float]] = {}
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        rows[r["id"]].append((int(r["t_ns"]), r["lat"], r["lon"], r["range_m"],
                              math.radians(r.get("course_deg", 0.0))))
        size[r["id"]] = (float(r.get("length_m", 0.0)), float(r.get("width_m", 0.0)))
        if "north_m" in r and int(r["t_ns"]) not in own:  # the own ship: target minus offset
            la, lo, _ = ned_to_geodetic(np.array([[-r["north_m"], -r["east_m"], 0.0]]),
                                        r["lat"], r["lon"], 0.0)
            own[int(r["t_ns"])] = (float(la[0]), float(lo[0]))
    if not rows:
        raise ValueError(f"{path}: no truth records")
    arrays = {k: np.array(sorted(v)) for k, v in rows.items()}
    return Truth(ids=sorted(arrays), t_ns={k: a[:, 0].astype(np.int64) for k, a in arrays.items()},
                 lat={k: a[:, 1] for k, a in arrays.items()},
                 lon={k: a[:, 2] for k, a in arrays.items()},
                 range_m={k: a[:, 3] for k, a in arrays.items()},
                 course_rad={k: np.unwrap(a[:, 4]) for k, a in arrays.items()}, size=size,
                 own=None if not own else tuple(np.array(v) for v in zip(
                     *sorted((t, a, o) for t, (a, o) in own.items()), strict=True)))


def range_bearing_truth(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per target id of a simulator truth file: times (ns), range (m) and unwrapped bearing
    (deg) from the own ship, for scoring what a TTM says against what was there."""
    rows: dict[str, list[tuple[int, float, float]]] = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        rows.setdefault(r["id"], []).append((r["t_ns"], r["range_m"], r["bearing_deg"]))
    out = {}
    for tid, rs in rows.items():
        a = np.array(sorted(rs), dtype=np.float64)
        out[tid] = (a[:, 0], a[:, 1], np.degrees(np.unwrap(np.radians(a[:, 2]))))
    return out


def _dm(value: str, hemi: str) -> float:
    deg_len = 2 if hemi in "NS" else 3
    v = int(value[:deg_len]) + float(value[deg_len:]) / 60.0
    return -v if hemi in "SW" else v


def _tod_ns(hms: str) -> int:
    return (int(hms[0:2]) * 3600 + int(hms[2:4]) * 60 + int(hms[4:6])) * NS + \
        round(float("0" + hms[6:]) * NS)


def parse_feed(lines: Iterable[str], day_ns: int) -> tuple[list[Report], int]:
    """The TLL reports of a feed (the UTC time of day put on the day starting ``day_ns``,
    within 12 h of it) and the count of lines that were not valid sentences."""
    import pynmea2

    reports, bad = [], 0
    for raw in lines:
        line = raw.strip()
        if not line:
            continue
        if line[0] not in "$!":  # "<rx ns> $..."
            line = line.partition(" ")[2]
        if not line.startswith("$") or "TLL," not in line[:7]:
            continue
        try:
            msg = pynmea2.parse(line, check=True)
            d = msg.data
            tod = _tod_ns(d[6])
            t = day_ns + tod
            reports.append(Report(int(d[0]), t, _dm(d[1], d[2]), _dm(d[3], d[4]), d[5]))
        except (pynmea2.ParseError, ValueError, IndexError):
            bad += 1
    return reports, bad


def parse_targets_jsonl(lines: Iterable[str]) -> list[Report]:
    """Reports from a daemon's ``--targets`` JSONL (``edge replay --targets``): every target
    in status T of every report, at the report's time."""
    out = []
    for line in lines:
        if not line.strip():
            continue
        rec = json.loads(line)
        for t in rec.get("targets", ()):
            if t.get("status") in ("T", "Q"):
                out.append(Report(int(t["number"]), int(t.get("t_ns", rec["t_ns"])),
                                  float(t["lat_deg"]), float(t["lon_deg"]), t.get("class_name", "")))
    return out


def footprint_distance(truth: Truth, target: str, t_ns: int, lat: float,
                       lon: float) -> tuple[float, float] | None:
    """(distance from the report to the target's hull rectangle, target range); None when the
    truth does not cover ``t_ns``."""
    at = truth.at(target, t_ns)
    if at is None:
        return None
    tlat, tlon, rng = at
    ned = np.asarray(geodetic_to_ned(np.array([lat]), np.array([lon]), np.zeros(1),
                                     tlat, tlon, 0.0)).reshape(3)
    c = truth.course(target, t_ns)
    along = ned[0] * math.cos(c) + ned[1] * math.sin(c)
    across = -ned[0] * math.sin(c) + ned[1] * math.cos(c)
    length, width = truth.size[target]
    dx = max(abs(along) - length / 2, 0.0)
    dy = max(abs(across) - width / 2, 0.0)
    return math.hypot(dx, dy), rng


@dataclass
class Score:
    duration_s: float
    reports: int
    tracks: int
    phantom_tracks: int
    phantoms_per_min: float
    phantom_reports: int
    recall: float  # within recall_range_m
    recall_samples: int
    error_p95_m: float
    error_p95_pct_range: float
    bad_lines: int
    per_target: dict[str, dict[str, float]] = field(default_factory=dict)
    phantoms: list[dict[str, Any]] = field(default_factory=list)

    def table(self) -> str:
        rows = [("duration", f"{self.duration_s:.0f} s"), ("TLL reports", str(self.reports)),
                ("track numbers (tracks)", str(self.tracks)),
                ("phantom tracks", f"{self.phantom_tracks} ({self.phantoms_per_min:.2f}/min)"),
                ("phantom reports", f"{self.phantom_reports} "
                 f"({100 * self.phantom_reports / max(self.reports, 1):.1f} %)"),
                ("recall", f"{self.recall:.3f} of {self.recall_samples} target-seconds"),
                ("error p95", f"{self.error_p95_m:.2f} m, {self.error_p95_pct_range:.2f} % of "
                 "range")]
        w = max(len(k) for k, _ in rows)
        out = [f"{k:<{w}}  {v}" for k, v in rows]
        out.append("per target: " + ", ".join(
            f"{k} recall {v['recall']:.2f} p95 {v['error_p95_m']:.2f} m "
            f"(centre {v['centre_error_p95_m']:.2f} m)"
            for k, v in sorted(self.per_target.items()) if v["samples"]))
        return "\n".join(out)


def score(reports: Sequence[Report], truth: Truth, *, match_m: float = 3.0,
          recall_range_m: float = 100.0, gap_s: float = 10.0, window_s: float = 1.0,
          window: tuple[int, int] | None = None) -> Score:
    """Score the reports (see the module docstring). ``window`` limits the scored time span
    (UTC ns); by default it is the feed's first to last report."""
    reports = sorted(reports, key=lambda r: r.t_ns)
    if window is None:
        window = (reports[0].t_ns, reports[-1].t_ns) if reports else (0, 0)
    reports = [r for r in reports if window[0] <= r.t_ns <= window[1]]
    # distance of every report to every target's footprint at its own instant
    dist = np.full((len(reports), len(truth.ids)), np.inf)
    rng = np.full((len(reports), len(truth.ids)), np.inf)
    for i, r in enumerate(reports):
        for j, tid in enumerate(truth.ids):
            d = footprint_distance(truth, tid, r.t_ns, r.lat, r.lon)
            if d is not None:
                dist[i, j], rng[i, j] = d
    near = dist.min(axis=1) <= match_m if len(reports) else np.zeros(0, bool)
    # tracks: a number's reports, split at gaps
    by_number: dict[int, list[int]] = defaultdict(list)
    for i, r in enumerate(reports):
        by_number[r.number].append(i)
    tracks: list[list[int]] = []
    for idx in by_number.values():
        cur = [idx[0]]
        for a, b in zip(idx, idx[1:], strict=False):
            if reports[b].t_ns - reports[a].t_ns > gap_s * NS:
                tracks.append(cur)
                cur = []
            cur.append(b)
        tracks.append(cur)
    phantoms = [tr for tr in tracks if np.mean(~near[tr]) > 0.5]
    duration = (window[1] - window[0]) / NS
    # recall: target-seconds within range that have a matching report near that second
    per_target: dict[str, dict[str, float]] = {}
    hit_total = samples_total = 0
    t_rep = np.array([r.t_ns for r in reports], dtype=np.int64)
    first_s = -(-window[0] // NS)
    for j, tid in enumerate(truth.ids):
        hits = samples = 0
        for s in range(first_s, window[1] // NS + 1):
            t = s * NS
            at = truth.at(tid, t)
            if at is None or at[2] > recall_range_m:
                continue
            samples += 1
            half = round(window_s * NS)
            lo, hi = np.searchsorted(t_rep, [t - half, t + half], side="left")
            hits += bool(np.any(dist[lo:hi, j] <= match_m))
        mine = near & (dist.argmin(axis=1) == j) if len(reports) else np.zeros(0, bool)
        e = dist[mine, j]
        centre = np.array([_centre_distance(truth, tid, reports[i])
                           for i in np.flatnonzero(mine)])
        per_target[tid] = {"recall": hits / samples if samples else float("nan"),
                           "samples": samples,
                           "error_p95_m": float(np.percentile(e, 95)) if e.size else float("nan"),
                           "error_p95_pct_range": float(np.percentile(
                               100 * e / np.maximum(rng[mine, j], 1.0), 95)) if e.size
                           else float("nan"),
                           "centre_error_p95_m": float(np.percentile(centre, 95))
                           if centre.size else float("nan")}
        hit_total += hits
        samples_total += samples
    best = dist.argmin(axis=1) if len(reports) else np.zeros(0, int)
    err = dist[np.arange(len(reports)), best][near] if len(reports) else np.zeros(0)
    err_pct = (100 * err / np.maximum(rng[np.arange(len(reports)), best][near], 1.0)
               if len(reports) else np.zeros(0))
    return Score(
        duration_s=duration, reports=len(reports), tracks=len(tracks),
        phantom_tracks=len(phantoms),
        phantoms_per_min=len(phantoms) / (duration / 60) if duration > 0 else 0.0,
        phantom_reports=int(sum(len(tr) for tr in phantoms)),
        recall=hit_total / samples_total if samples_total else float("nan"),
        recall_samples=samples_total,
        error_p95_m=float(np.percentile(err, 95)) if err.size else float("nan"),
        error_p95_pct_range=float(np.percentile(err_pct, 95)) if err.size else float("nan"),
        bad_lines=0, per_target=per_target,
        phantoms=[{"number": reports[tr[0]].number, "reports": len(tr),
                   "first_utc": _iso(reports[tr[0]].t_ns),
                   "nearest_m": float(np.min(dist[tr])),
                   "range_m": _own_range(reports, tr, truth)} for tr in phantoms])


def _centre_distance(truth: Truth, target: str, r: Report) -> float:
    """The report's distance to the target's waterline centre (for small targets, buoys, the
    error itself; for hulls it includes where on the hull the detection saw it)."""
    at = truth.at(target, r.t_ns)
    if at is None:
        return float("nan")
    ned = geodetic_to_ned(np.array([r.lat]), np.array([r.lon]), np.zeros(1), at[0], at[1], 0.0)
    return float(np.hypot(*np.asarray(ned).reshape(3)[:2]))


def _iso(t_ns: int) -> str:
    return dt.datetime.fromtimestamp(t_ns / NS, dt.timezone.utc).strftime("%H:%M:%S.%f")[:-4]


def _own_range(reports: Sequence[Report], track: list[int], truth: Truth) -> float:
    """The phantom's first report's distance from the own ship."""
    r = reports[track[0]]
    if truth.own is None or not (truth.own[0][0] <= r.t_ns <= truth.own[0][-1]):
        return float("nan")
    t, lat, lon = truth.own
    ned = geodetic_to_ned(np.array([r.lat]), np.array([r.lon]), np.zeros(1),
                          float(np.interp(r.t_ns, t, lat)), float(np.interp(r.t_ns, t, lon)), 0.0)
    return float(np.hypot(*np.asarray(ned).reshape(3)[:2]))


def score_files(feed: Path, truth_path: Path, **kwargs: Any) -> Score:
    """Score a feed capture, or a ``--targets`` JSONL file (by its ``.jsonl`` suffix)."""
    truth = load_truth(truth_path)
    if feed.suffix == ".jsonl":
        s = score(parse_targets_jsonl(feed.read_text().splitlines()), truth, **kwargs)
        return s
    t0 = int(min(t[0] for t in truth.t_ns.values()))
    day = t0 - t0 % DAY_NS
    reports, bad = parse_feed(feed.read_text(errors="replace").splitlines(), day)
    # a report's time of day put on the truth's day, within 12 h of the truth's start
    reports = [Report(r.number, r.t_ns + DAY_NS if r.t_ns < t0 - DAY_NS // 2 else r.t_ns,
                      r.lat, r.lon, r.name) for r in reports]
    s = score(reports, truth, **kwargs)
    s.bad_lines = bad
    return s


@hookimpl
def edge_register_commands(catalog: Any) -> None:
    catalog.add("score-feed", add_score_command,
                summary="score a captured NMEA target feed against simulator truth")


def add_score_command(subparsers: Any) -> Callable[[argparse.Namespace], int]:
    p = subparsers.add_parser("score-feed", help="phantom tracks, recall and error of an NMEA "
                                                 "TLL feed against the simulator's truth JSONL")
    p.add_argument("feed", type=Path, help="the captured feed (edge demo --feed FILE), or a "
                                           "targets JSONL (edge replay --targets FILE.jsonl)")
    p.add_argument("--truth", type=Path, required=True, help="truth JSONL (edge demo --truth)")
    p.add_argument("--match-m", type=float, default=3.0)
    p.add_argument("--recall-range-m", type=float, default=100.0)
    p.add_argument("--json", type=Path, default=None, help="also write the score as JSON")
    return run_score


def run_score(args: argparse.Namespace) -> int:
    s = score_files(args.feed, args.truth, match_m=args.match_m,
                    recall_range_m=args.recall_range_m)
    print(s.table())
    if args.json is not None:
        args.json.write_text(json.dumps(asdict(s), indent=1))
    return 0
