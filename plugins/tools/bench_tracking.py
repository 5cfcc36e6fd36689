"""``edge bench tracking``: the Kalman tracker against the tracker it replaced, on the same
detections of the fusion harness's scenarios (own ship under way, in waves), of crossing
and overtaking traffic, and of manoeuvring boats (a 90-degree turn, a tack, a boat slowing
down: :func:`manoeuvre_scenarios`, 55 s each whatever the tick count asked for).

Each scenario's simulated Hesai XT32 is rendered through the real driver's decoder and the
``lidar`` strategy (the detections every strategy starts from), geolocated with the true nav
state as the pipeline does it, and cached (``bench/out/tracking_cache``): the trackers then
run on identical detection streams. Scored against the world's truth, matched in time (a
report belongs to the truth target whose hull footprint lies within 3 m or 5 % of its range,
one to one by optimal assignment):

- speed and course error of targets faster than 1 m/s (at that instant) within 200 m once
  they have been tracked (by the same track) for 20 s, running straight: p50 and p95 (the
  issue's bar: 0.3 m/s, 5 deg);
- the same errors of a manoeuvring target while it turns or changes speed, and in the 20 s
  after (the track settling on its new course), for tracks that have held it for 10 s: the
  constant-velocity filter's lag, where a manoeuvre model (IMM, coordinated turn) should pay;
- identity swaps (a truth target held by a new track: matched to it 10 times running, 1 s)
  per hour of traffic, and per hour of the crossing and overtaking scenes alone;
- recall within 150 m, and false reports (matched to no target) per minute: both ways.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import pickle
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from plugins.tools import fusion_scenes as fs

NS = 1_000_000_000
TRACKED_S = 20.0  # the "after 20 s of tracking"
FAST_MPS = 1.0
WITHIN_M = 200.0
RECALL_M = 150.0
STABLE_MATCHES = 10  # a track holds a target once matched to it this many times running
MANOEUVRE_TRACKED_S = 10.0  # a track scored in a manoeuvre has held the target this long
AFTER_S = 20.0  # "after the manoeuvre": this long past its end
MANOEUVRE_SCENE_S = 55.0


# --- scenarios --------------------------------------------------------------------------------

def _lidar_only(scenario: dict[str, Any]) -> dict[str, Any]:
    sc = dict(scenario)
    sc["devices"] = [d for d in scenario["devices"] if d["sim"] == "hesai_xt32"]
    return sc


def _boat(tid: str, cls: str, north: float, east: float, course: float, speed: float,
          length: float, manoeuvres: list[dict[str, float]] | None = None) -> dict[str, Any]:
    width = length * (0.35 if cls != "ship" else 0.16)
    height = {"motor_boat": 2.0, "sailing_boat": length * 1.3, "ship": 8.0}[cls]
    out = {"id": tid, "class": cls, "position": {"north": north, "east": east},
           "course_deg": course, "speed_mps": speed,
           "size": {"length": length, "width": round(width, 2), "height": round(height, 2)}}
    if manoeuvres:
        out["manoeuvres"] = manoeuvres
    return out


def traffic_scenarios() -> list[dict[str, Any]]:
    """Two crossings and two overtakings ahead of an own ship doing 3 m/s north: boats whose
    paths (and, seen from the own ship, silhouettes) cross, the situations where a tracker
    swaps identities."""
    rng = np.random.default_rng(7)
    base = fs.random_scenario(rng, "open_water", "clear", seed=7)
    own = {"heading_deg": 0.0, "speed_mps": 3.0, "turn_rate_deg_s": 0.0}
    scenes = [
        ("crossing_x", [_boat("a", "motor_boat", 110.0, -60.0, 90.0, 4.0, 8.0),
                        _boat("b", "motor_boat", 110.0, 60.0, 270.0, 4.0, 9.0),
                        _boat("c", "sailing_boat", 160.0, 40.0, 200.0, 2.5, 10.0)]),
        ("crossing_y", [_boat("a", "motor_boat", 70.0, -45.0, 60.0, 5.0, 7.0),
                        _boat("b", "ship", 150.0, 50.0, 250.0, 3.0, 40.0),
                        _boat("c", "motor_boat", 40.0, 35.0, 300.0, 3.5, 6.0)]),
        ("overtaking_x", [_boat("slow", "sailing_boat", 80.0, 30.0, 0.0, 2.5, 10.0),
                          _boat("fast", "motor_boat", 40.0, 42.0, 0.0, 6.0, 8.0),
                          _boat("far", "ship", 170.0, -50.0, 180.0, 4.0, 50.0)]),
        ("overtaking_y", [_boat("slow", "motor_boat", 60.0, -25.0, 20.0, 3.0, 7.0),
                          _boat("fast", "motor_boat", 30.0, -40.0, 20.0, 6.5, 9.0),
                          _boat("own_lane", "motor_boat", 40.0, 0.0, 0.0, 2.0, 6.0)]),
    ]
    out = []
    for name, targets in scenes:
        sc = dict(base, own_ship=own, targets=targets, name=name, seed=int(rng.integers(10**9)))
        out.append(_lidar_only(sc))
    return out


def manoeuvre_scenarios() -> list[dict[str, Any]]:
    """Boats that turn and change speed 70-130 m ahead of the own ship doing 3 m/s north,
    each beside one running straight: a motor boat crossing ahead from port turns 90 degrees
    to port at 6 deg/s (15 s, radius 48 m) and runs away north of us; a sailing boat
    tacks (slows from 2.5 to 1.5 m/s, turns 90 degrees to starboard in 10 s, picks up speed
    again); a motor boat slows from 6 to 2 m/s (8 s) and is overtaken. The manoeuvres start
    at 12-15 s and end by 32 s, so the 20 s after each fit in the scene's 55 s."""
    rng = np.random.default_rng(8)
    base = fs.random_scenario(rng, "open_water", "clear", seed=8)
    own = {"heading_deg": 0.0, "speed_mps": 3.0, "turn_rate_deg_s": 0.0}
    scenes = [
        ("manoeuvre_turn", [
            _boat("turner", "motor_boat", 100.0, -60.0, 90.0, 5.0, 8.0,
                  [{"at_s": 12.0, "turn_rate_deg_s": -6.0, "duration_s": 15.0}]),
            _boat("straight", "motor_boat", 60.0, 70.0, 330.0, 3.0, 7.0)]),
        ("manoeuvre_tack", [
            _boat("tacker", "sailing_boat", 120.0, 40.0, 320.0, 2.5, 10.0,
                  [{"at_s": 15.0, "speed_mps": 1.5, "accel_mps2": 0.5},
                   {"at_s": 17.0, "turn_rate_deg_s": 9.0, "duration_s": 10.0},
                   {"at_s": 27.0, "speed_mps": 2.5, "accel_mps2": 0.2}]),
            _boat("reach", "sailing_boat", 90.0, -60.0, 60.0, 2.0, 9.0)]),
        ("manoeuvre_slow", [
            _boat("slower", "motor_boat", 60.0, -30.0, 20.0, 6.0, 8.0,
                  [{"at_s": 15.0, "speed_mps": 2.0, "accel_mps2": 0.5}]),
            _boat("ship", "ship", 220.0, -70.0, 180.0, 4.0, 45.0)]),
    ]
    out = []
    for name, targets in scenes:
        sc = dict(base, own_ship=own, targets=targets, name=name, seed=int(rng.integers(10**9)),
                  duration_s=MANOEUVRE_SCENE_S)
        out.append(_lidar_only(sc))
    return out


def all_scenarios(n_random: int, seed: int, traffic: bool = True) -> list[dict[str, Any]]:
    out = [_lidar_only(s) for s in fs.random_scenarios(n_random, seed)]
    return out + (traffic_scenarios() + manoeuvre_scenarios() if traffic else [])


def scene_ticks(scenario: dict[str, Any], ticks: int) -> int:
    """A scene with a ``duration_s`` (the manoeuvres) is rendered whole; the others ``ticks``."""
    d = scenario.get("duration_s")
    return int(round(d * 10)) if d else ticks


# --- rendering and detections -----------------------------------------------------------------

@dataclass
class DetectionStream:
    """One scenario as the tracker sees it: per tick the time, the nav state and the
    geolocated detections; and the truth per tick (with each instant's speed; ``speeds``,
    the targets' initial speeds, stand in for truth without it), and the manoeuvres as
    (target index, start ns, end ns)."""

    name: str
    ticks: list[tuple[int, Any, list[Any]]] = field(default_factory=list)
    truth: list[fs.TickTruth] = field(default_factory=list)
    speeds: np.ndarray = field(default_factory=lambda: np.zeros(0))
    manoeuvres: tuple[tuple[int, int, int], ...] = ()

    @property
    def traffic(self) -> bool:
        return self.name.startswith(("crossing", "overtaking"))


def _config(registry: Any) -> Any:
    from edge.config import validate_config
    from plugins.tools.bench_fusion import edge_config

    cfg = edge_config("lidar", _NO_CALIBRATION)
    cfg["sensors"] = {fs.LIDAR: fs.sensor_blocks(_NO_CALIBRATION)[fs.LIDAR]}
    return validate_config(cfg, registry, "bench tracking")


# the cameras' blocks are dropped: the LiDAR alone is rendered
_NO_CALIBRATION = {fs.CAMERA: Path("-"), fs.STEREO: Path("-"), fs.THERMAL: Path("-")}


def detect(scenario: dict[str, Any], ticks: int, registry: Any,
           progress: Callable[[str], None] | None = None) -> DetectionStream:
    """Render the scenario's LiDAR, run the lidar strategy and geolocate its detections."""
    from edge.equip import equip
    from edge.messages import Bundle, PointCloud
    from edge.pipeline import geolocate
    from edge.strategy import StageClock
    from simulators.clock import SimClock
    from simulators.runner import parse_scenario
    from simulators.world import World

    config = _config(registry)
    strategy = registry.strategies.get("lidar").factory(equip(config, registry))
    body = {k: v for k, v in scenario.items() if k != "name"}
    world = World(parse_scenario(body), fs.START_NS)
    clock = SimClock(fs.START_NS, speed=0)
    sim = fs._sims(body, world, clock)[fs.LIDAR]
    decoder = fs._decoders(registry, {fs.LIDAR: fs.sensor_blocks(_NO_CALIBRATION)[fs.LIDAR]}
                           )[fs.LIDAR]
    scene = fs.RenderedScene(str(scenario.get("name", "scenario")), scenario, world)
    stream = DetectionStream(scene.name, speeds=np.array([t.speed_mps for t in world.targets]),
                             manoeuvres=tuple((i, fs.START_NS + round(a * NS),
                                               fs.START_NS + round(b * NS))
                                              for i, t in enumerate(world.targets)
                                              for a, b, _, _ in t.segments()))
    pending: dict[int, PointCloud] = {}
    for rev in range(ticks + 2):
        frame = sim.render_frame(rev)
        for pkt, t in zip(frame.packets, frame.packet_times_ns + 100_000, strict=True):
            for m in decoder.feed("points", pkt.tobytes(), int(t)):
                if isinstance(m, PointCloud) and m.complete:
                    pending[int(round((m.stamp_ns - fs.START_NS) / sim.period_ns))] = m
        cloud = pending.pop(rev - 1, None) if rev >= 2 else None
        if cloud is None:
            continue
        nav = fs.nav_at(world, cloud.stamp_ns)
        bundle = Bundle(t_ns=cloud.stamp_ns, clouds={fs.LIDAR: cloud}, nav=nav,
                        poses=scene.poses)
        dets = strategy.process(bundle, 0, StageClock())
        stream.ticks.append((cloud.stamp_ns, nav, geolocate(dets, nav)))
        stream.truth.append(fs.truth_at(world, cloud.stamp_ns))
        if progress is not None and len(stream.ticks) % 50 == 0:
            progress(f"{scene.name}: {len(stream.ticks)}/{ticks} ticks")
    return stream


def cached_detect(scenario: dict[str, Any], ticks: int, registry: Any, cache: Path,
                  progress: Callable[[str], None] | None = None) -> DetectionStream:
    """:func:`detect`, kept on disk under a hash of the scenario, the tick count and the
    code that makes detections (the strategy's and the simulator's versions change it)."""
    key = hashlib.sha1(json.dumps([scenario, ticks, _code_version()], sort_keys=True)
                       .encode()).hexdigest()[:16]
    path = cache / f"{scenario.get('name', 'scenario')}_{key}.pkl"
    if path.exists():
        with path.open("rb") as f:
            return pickle.load(f)  # noqa: S301 - our own cache
    stream = detect(scenario, ticks, registry, progress)
    cache.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        pickle.dump(stream, f)
    return stream


def _code_version() -> str:
    import edge.perception.lidar_pipeline as lp
    import simulators.hesai_xt32 as xt

    h = hashlib.sha1()
    for mod in (lp, xt):
        h.update(Path(str(mod.__file__)).read_bytes())
    return h.hexdigest()[:12]


# --- scoring ----------------------------------------------------------------------------------

@dataclass
class Score:
    speed_err: list[float] = field(default_factory=list)  # running straight, after 20 s
    course_err: list[float] = field(default_factory=list)
    manoeuvre_speed_err: list[float] = field(default_factory=list)  # turning, changing speed
    manoeuvre_course_err: list[float] = field(default_factory=list)
    after_speed_err: list[float] = field(default_factory=list)  # the 20 s after a manoeuvre
    after_course_err: list[float] = field(default_factory=list)
    swaps: int = 0
    traffic_swaps: int = 0
    hours: float = 0.0
    traffic_hours: float = 0.0
    recall_hits: int = 0
    recall_total: int = 0
    false_reports: int = 0
    minutes: float = 0.0
    update_ms: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        def pct(v: list[float], q: float) -> float | None:
            return round(float(np.percentile(v, q)), 3) if v else None

        return {
            "speed_err_p50_mps": pct(self.speed_err, 50), "speed_err_p95_mps": pct(self.speed_err, 95),
            "course_err_p50_deg": pct(self.course_err, 50),
            "course_err_p95_deg": pct(self.course_err, 95),
            "samples_after_20s": len(self.speed_err),
            "swaps": self.swaps,
            "swaps_per_hour": round(self.swaps / self.hours, 1) if self.hours else None,
            "traffic_swaps_per_hour": (round(self.traffic_swaps / self.traffic_hours, 1)
                                       if self.traffic_hours else None),
            "recall_150m": (round(self.recall_hits / self.recall_total, 3)
                            if self.recall_total else None),
            "false_per_min": round(self.false_reports / self.minutes, 1) if self.minutes else None,
            "update_ms_p50": pct(self.update_ms, 50),
            "manoeuvre_speed_p95_mps": pct(self.manoeuvre_speed_err, 95),
            "manoeuvre_speed_p50_mps": pct(self.manoeuvre_speed_err, 50),
            "manoeuvre_course_p95_deg": pct(self.manoeuvre_course_err, 95),
            "manoeuvre_course_p50_deg": pct(self.manoeuvre_course_err, 50),
            "manoeuvre_samples": len(self.manoeuvre_speed_err),
            "after_speed_p95_mps": pct(self.after_speed_err, 95),
            "after_speed_p50_mps": pct(self.after_speed_err, 50),
            "after_course_p95_deg": pct(self.after_course_err, 95),
            "after_course_p50_deg": pct(self.after_course_err, 50),
            "after_samples": len(self.after_speed_err),
        }


def _phase(stream: DetectionStream, target: int, t_ns: int) -> str:
    """"manoeuvre" while the target turns or changes speed, "after" in the 20 s after one,
    else "straight"."""
    after = False
    for i, start, end in stream.manoeuvres:
        if i != target:
            continue
        if start <= t_ns <= end:
            return "manoeuvre"
        after = after or end < t_ns <= end + AFTER_S * NS
    return "after" if after else "straight"


def score_run(stream: DetectionStream, world_frame: Any, outputs: list[list[Any]],
              score: Score) -> None:
    """Match each tick's reported targets to the truth and add the errors to ``score``."""
    from plugins.tools.fusion_score import footprint

    first_match: dict[tuple[int, int], int] = {}  # (truth index, track id) -> first t_ns
    stable: dict[int, int] = {}  # truth index -> the track that holds it
    pending: dict[int, tuple[int, int]] = {}  # truth index -> (track, consecutive matches)
    period_s = 0.1
    for (t_ns, _nav, _dets), truth, targets in zip(stream.ticks, stream.truth, outputs,
                                                   strict=True):
        shown = [t for t in targets if t.status != "L"]
        rng = truth.range_m
        near = rng <= RECALL_M
        score.recall_total += int(near.sum())
        if not shown:
            continue
        ne = np.asarray(world_frame.geodetic_to_ned(np.array([t.lat_deg for t in shown]),
                                                   np.array([t.lon_deg for t in shown])))
        ne = ne.reshape(-1, 3)[:, :2] if ne.shape[-1] == 3 else ne.reshape(-1, 2)
        dist, _ = footprint(truth, ne)  # (reports, targets)
        gate = np.maximum(3.0, 0.05 * rng)[None, :]
        cost = np.where(dist <= gate, dist, 1e6)
        rows, cols = linear_sum_assignment(cost)
        ok = cost[rows, cols] < 1e6
        rows, cols = rows[ok], cols[ok]
        score.false_reports += len(shown) - len(rows)
        score.recall_hits += int(near[cols].sum())
        for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
            tgt = shown[r]
            tid = tgt.track_id
            # a swap is a new track holding the target for a second (while two hulls overlap
            # either report matches either target: that flicker is no swap)
            cand, n = pending.get(c, (tid, 0))
            cand, n = (cand, n + 1) if cand == tid else (tid, 1)
            pending[c] = (cand, n)
            if n == STABLE_MATCHES and stable.get(c, tid) != tid:
                score.swaps += 1
                if stream.traffic:
                    score.traffic_swaps += 1
            if n >= STABLE_MATCHES:
                stable[c] = tid
            since = first_match.setdefault((c, tid), t_ns)
            spd = float(stream.speeds[c] if truth.speed_mps is None else truth.speed_mps[c])
            if spd <= FAST_MPS or rng[c] > WITHIN_M:
                continue
            phase = _phase(stream, c, t_ns)
            held = (t_ns - since) / NS
            if held < (TRACKED_S if phase == "straight" else MANOEUVRE_TRACKED_S):
                continue
            d = (tgt.course_rad - truth.course_rad[c] + math.pi) % (2 * math.pi) - math.pi
            speed_err, course_err = {
                "straight": (score.speed_err, score.course_err),
                "manoeuvre": (score.manoeuvre_speed_err, score.manoeuvre_course_err),
                "after": (score.after_speed_err, score.after_course_err)}[phase]
            speed_err.append(abs(tgt.speed_mps - spd))
            course_err.append(abs(math.degrees(d)))
    dur_h = len(stream.ticks) * period_s / 3600.0
    score.hours += dur_h
    score.minutes += dur_h * 60.0
    if stream.traffic:
        score.traffic_hours += dur_h


def run_tracker(make: Callable[[], Any], stream: DetectionStream) -> tuple[list[list[Any]],
                                                                            list[float]]:
    tracker = make()
    outs, ms = [], []
    for t_ns, nav, dets in stream.ticks:
        t0 = time.perf_counter()
        outs.append(tracker.update(t_ns, nav, dets))
        ms.append((time.perf_counter() - t0) * 1e3)
    return outs, ms


def trackers(overrides: dict[str, Any] | None = None) -> dict[str, Callable[[], Any]]:
    """The contenders, with the bench configuration's tracker section (the daemon's)."""
    from edge.config import TrackerConfig
    from edge.tracking import KalmanTracker
    from plugins.tools.bench_fusion import edge_config
    from plugins.tools.tracker_baseline import NearestTracker

    base = edge_config("lidar", _NO_CALIBRATION)["tracker"]
    cfg = TrackerConfig(**{**base, **(overrides or {})})
    # the configured motion model, and the other beside it
    other = cfg.model_copy(update={"motion_model": "imm" if cfg.motion_model == "cv" else "cv"})
    return {"kalman": lambda: KalmanTracker(cfg),
            f"kalman {other.motion_model}": lambda: KalmanTracker(other),
            "alpha-beta (before)": lambda: NearestTracker(TrackerConfig(**base))}


def evaluate(streams: list[DetectionStream], worlds: list[Any],
             overrides: dict[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    out = {}
    for name, make in trackers(overrides).items():
        score = Score()
        for stream, frame in zip(streams, worlds, strict=True):
            outputs, ms = run_tracker(make, stream)
            score.update_ms += ms
            score_run(stream, frame, outputs, score)
        out[name] = score.summary()
    return out


def format_table(results: dict[str, dict[str, Any]]) -> str:
    cols = [("speed_err_p95_mps", "speed p95 m/s"), ("speed_err_p50_mps", "p50"),
            ("course_err_p95_deg", "course p95 deg"), ("course_err_p50_deg", "p50"),
            ("samples_after_20s", "n (>20 s)"), ("swaps_per_hour", "swaps/h"),
            ("traffic_swaps_per_hour", "swaps/h traffic"), ("recall_150m", "recall 150 m"),
            ("false_per_min", "false/min"), ("update_ms_p50", "update ms p50")]
    man = [("manoeuvre_speed_p95_mps", "speed p95 m/s"), ("manoeuvre_speed_p50_mps", "p50"),
           ("manoeuvre_course_p95_deg", "course p95 deg"), ("manoeuvre_course_p50_deg", "p50"),
           ("manoeuvre_samples", "n"), ("after_speed_p95_mps", "after speed p95"),
           ("after_speed_p50_mps", "p50"), ("after_course_p95_deg", "course p95"),
           ("after_course_p50_deg", "p50"), ("after_samples", "n")]
    lines: list[str] = []
    for title, table in (("", cols), ("in the manoeuvres, and the 20 s after them", man)):
        head = f"{'tracker':<22}" + "".join(f"{label:>16}" for _, label in table)
        lines += [title] if title else []
        lines += [head, "-" * len(head)]
        for name, r in results.items():
            lines.append(f"{name:<22}" + "".join(
                f"{'-' if r.get(k) is None else r[k]:>16}" for k, _ in table))
    return "\n".join(lines)


def plot(results: dict[str, dict[str, Any]], path: Path) -> None:
    """The p95 speed and course errors of both trackers beside the issue's bars (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for i, (name, r) in enumerate(results.items()):
        ax[0].bar(i, r["speed_err_p95_mps"] or 0.0, label=name)
        ax[1].bar(i, r["course_err_p95_deg"] or 0.0, label=name)
    ax[0].axhline(0.3, color="k", ls="--", lw=1)
    ax[1].axhline(5.0, color="k", ls="--", lw=1)
    ax[0].set_title("p95 speed error after 20 s (m/s)")
    ax[1].set_title("p95 course error after 20 s (deg)")
    for a in ax:
        a.set_xticks(range(len(results)), list(results), rotation=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    from edge.plugins import build_registry
    from simulators.runner import parse_scenario
    from simulators.world import World

    quick = bool(getattr(args, "quick", False))
    out = Path(getattr(args, "out", None) or "bench/out")
    n_random = int(getattr(args, "scenarios", None) or (2 if quick else 8))
    ticks = int(getattr(args, "frames_per_scenario", None) or (260 if quick else 450))
    seed = int(getattr(args, "seed", None) or 11)
    t0 = time.monotonic()
    registry = build_registry()
    specs = all_scenarios(n_random, seed, traffic=True)
    if quick:
        specs = specs[:n_random] + specs[n_random:n_random + 2]
    streams, frames = [], []
    for i, spec in enumerate(specs):
        print(f"tracking: scenario {i + 1}/{len(specs)} {spec['name']} "
              f"({len(spec['targets'])} targets, {scene_ticks(spec, ticks)} ticks)",
              file=sys.stderr, flush=True)
        streams.append(cached_detect(spec, scene_ticks(spec, ticks), registry,
                                     out / "tracking_cache",
                                     lambda m: print(f"  {m}", file=sys.stderr, flush=True)))
        body = {k: v for k, v in spec.items() if k != "name"}
        frames.append(World(parse_scenario(body), fs.START_NS).frame)
    results = evaluate(streams, frames)
    report = {"scenarios": [s["name"] for s in specs], "ticks": ticks, "seed": seed,
              "results": results, "seconds": round(time.monotonic() - t0, 1)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "tracking.json").write_text(json.dumps(report, indent=1))
    print(format_table(results))
    plot(results, out / "tracking.png")
    print(f"wrote {out / 'tracking.json'} and {out / 'tracking.png'} in "
          f"{time.monotonic() - t0:.0f} s")
    return 0
