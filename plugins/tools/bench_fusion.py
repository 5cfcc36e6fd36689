"""``edge bench fusion``: the accuracy of each fusion strategy, every sensor alive and each dead.

Seeded random scenarios (``plugins.tools.fusion_scenes``) are rendered once, offline through
the real decoders, and the same frames go through each registered strategy of ``lidar``,
``late`` and ``mid`` (found in the registry by name; one not registered yet is skipped, and
the table says so) via :class:`edge.pipeline.Pipeline` (strategy, geolocation, tracker: what
the feed would show), in four cases: ``all`` sensors, ``no_lidar`` (no cloud, the LiDAR in
``bundle.missing``: ticks come from the strategy's ``tick_streams`` cameras, as in the
daemon; a strategy without any ticks not at all), ``no_camera`` (the mono camera's images
absent) and ``no_stereo`` (the stereo pair's absent). ``plugins.tools.fusion_score`` scores
each run against the truth at each report's instant, over all targets and over those inside
some configured camera's image (``plugins.tools.fusion_view``: ``recall_R_in_view``), and
per scenario condition (``by_condition``: clear, fog, night, glare). ``--strategies`` and
``--cases`` (comma-separated) run a part of the matrix.

Ticks are timed with ``perf_counter`` around ``run_tick`` with the process pinned to one
core (OpenCV told to use one thread). Paper 000's depth table (per-object depth RMSE of
LiDAR alone, stereo alone and fused, by range bin) comes from
``edge.perception.macf.object_depths`` when it exists.

Writes ``fusion.json``, ``fusion_error_vs_range.png`` and ``fusion_recall.png`` to ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.config import Config, validate_config
from edge.equip import equip
from edge.errors import EdgeError, UnknownNameError
from edge.messages import Bundle, TargetReport
from edge.perception.camera_rig import CameraRig
from edge.pipeline import Pipeline
from edge.scheduler import PROFILES
from edge.strategy import StageClock
from plugins.tools import fusion_scenes as fs
from plugins.tools.fusion_depth import DEPTH_BINS_M, DepthTable
from plugins.tools.fusion_score import Reported, Samples, TickReport
from plugins.tools.fusion_view import configured_rigs, in_view

_LOG = logging.getLogger(__name__)
STRATEGIES: tuple[str, ...] = ("lidar", "late", "mid", "early")
CASES: tuple[str, ...] = ("all", "no_lidar", "no_camera", "no_stereo", "no_visual", "no_thermal")
# cases of the failure table (--failures), and the conditions it adds, each scored on the
# scenes of that condition with every sensor alive (the "all" run)
FAILURE_CASES: tuple[str, ...] = ("all", "no_lidar", "no_visual", "no_thermal")
CONDITION_CASES: tuple[str, ...] = ("night", "fog", "glare")
KEYS: tuple[str, ...] = ("recall_50", "recall_100", "recall_200", "recall_100_in_view",
                         "by_condition", "precision",
                         "position_p95_m", "position_p95_pct", "bearing_p95_deg",
                         "class_accuracy", "tick_ms_p50", "tick_ms_p99")
CONDITION_KEYS: tuple[str, ...] = ("recall_50", "recall_100", "recall_200",
                                   "recall_100_in_view", "samples_100", "samples_100_in_view",
                                   "precision", "false_per_min", "position_p95_m",
                                   "position_p95_pct")
DETECTOR = {"plugin": "onnx"}
BUDGET = PROFILES["generic_x86"]  # the profile the bench config runs under


def strategy_options(name: str) -> dict[str, Any]:
    """What each built-in strategy is pointed at: the bow camera, the stereo pair, the
    shipped detector."""
    if name == "late":
        return {"cameras": [fs.CAMERA], "thermal": fs.THERMAL, "detector": DETECTOR,
                "pipeline": "inline"}
    if name == "mid":
        return {"cameras": [fs.CAMERA], "stereo": fs.STEREO, "thermal": fs.THERMAL,
                "detector": DETECTOR, "pipeline": "inline"}
    if name == "early":  # its own detector: the shipped camera_yolo_early.onnx
        return {"cameras": [fs.CAMERA], "thermal": fs.THERMAL}
    return {}


def edge_config(strategy: str, calibrations: dict[str, Path]) -> dict[str, Any]:
    """The daemon configuration of the simulated boat running ``strategy``."""
    return {
        "vessel": {"name": "bench vessel", "waterline_z": 0.0,
                   "hull_box": {"min": [-6.0, -2.0, -4.0], "max": [3.0, 2.0, 0.5]}},
        "sensors": fs.sensor_blocks(calibrations),
        "fusion": {"strategy": strategy, "master": fs.LIDAR,
                   "options": strategy_options(strategy)},
        "perception": {"lidar": {"min_range_m": 3.0, "max_range_m": 200.0, "voxel_m": 0.2,
                                 "cluster": {"cell_m": 1.0, "min_points": 8}}},
        "tracker": {"gate_m": 8.0, "max_age_s": 3.0, "confirm_hits": 3, "confirm_frames": 5},
        "scheduler": {"profile": "generic_x86"},
    }


class Contender:
    """One strategy, configured and equipped once (detectors loaded once)."""

    def __init__(self, name: str, registry: Any, calibrations: dict[str, Path]) -> None:
        self.name = name
        self.entry = registry.strategies.get(name)  # UnknownNameError: not registered
        self.config: Config = validate_config(edge_config(name, calibrations), registry,
                                              f"bench fusion ({name})")
        self.spec = equip(self.config, registry)

    def pipeline(self) -> Pipeline:
        return Pipeline(self.config, self.entry.factory(self.spec))


def case_bundle(scene: fs.RenderedScene, tick: fs.Tick, case: str,
                tick_streams: tuple[str, ...]) -> Bundle | None:
    """The bundle of ``tick`` with the case's sensor dead; None when no tick would run."""
    images = dict(tick.images)
    clouds = {fs.LIDAR: tick.cloud} if tick.cloud is not None else {}
    missing: list[str] = [] if clouds else [fs.LIDAR]
    t = tick.t_ns
    if case == "no_lidar":
        clouds, missing = {}, [fs.LIDAR]
        driver = next((images[s] for s in tick_streams if s in images), None)
        if driver is None:
            return None  # the daemon ticks on the master LiDAR, or on these cameras
        t = driver.t_ns
    elif case == "no_camera":
        images.pop(fs.CAMERA, None)
        missing.append(fs.CAMERA)
    elif case == "no_stereo":
        for s in (f"{fs.STEREO}/left", f"{fs.STEREO}/right"):
            images.pop(s, None)
        missing.append(fs.STEREO)
    elif case == "no_visual":  # every visual camera: the bow camera and the stereo pair
        for s in (fs.CAMERA, f"{fs.STEREO}/left", f"{fs.STEREO}/right"):
            images.pop(s, None)
        missing += [fs.CAMERA, fs.STEREO]
    elif case == "no_thermal":
        images.pop(fs.THERMAL, None)
        missing.append(fs.THERMAL)
    if not clouds and case != "no_lidar":
        return None  # a rotation the decoder did not complete: no master frame, no tick
    return Bundle(t_ns=t, clouds=clouds, nav=fs.nav_at(scene.world, t),
                  missing=tuple(sorted(missing)), images=images, poses=scene.poses)


def _reported(scene: fs.RenderedScene, report: TargetReport) -> tuple[Reported, ...]:
    shown = [t for t in report.targets if t.status != "L"]
    if not shown:
        return ()
    ne = scene.to_ne(np.array([t.lat_deg for t in shown]), np.array([t.lon_deg for t in shown]))
    return tuple(Reported(t.track_id, (float(p[0]), float(p[1])), t.class_name, t.source)
                 for t, p in zip(shown, ne.reshape(-1, 2), strict=True))


class RunResult:
    def __init__(self) -> None:
        self.samples = Samples()
        self.by_condition: dict[str, Samples] = {}
        self.errors = 0
        self.stages: dict[str, list[float]] = {}
        # the boxes the strategy's detector found in the bow camera's geometry, per tick,
        # with that tick's true boxes and condition (detector mAP where a detector runs)
        self.boxes: list[tuple[Any, Any, str]] = []

    def detector_map(self, condition: str | None = None) -> float | None:
        """mAP@0.5 of those boxes (at the detector's own score threshold), or None."""
        from edge.perception.detection_metrics import evaluate
        from plugins.tools.detector_dataset import CLASSES

        rows = [(d, t) for d, t, c in self.boxes if condition is None or c == condition]
        if not rows:
            return None
        rep = evaluate([d for d, _ in rows], [t for _, t in rows], CLASSES)
        return None if np.isnan(rep.mean_ap) else round(float(rep.mean_ap), 4)


def viewed_truth(scene: fs.RenderedScene, t_ns: int, rigs: Sequence[CameraRig]
                 ) -> fs.TickTruth:
    """The truth at ``t_ns`` with each target's in-view flag for ``rigs`` (none: no flag)."""
    tt = fs.truth_at(scene.world, t_ns)
    if not rigs:
        return tt
    return dataclasses.replace(tt, in_view=in_view(tt, rigs, scene.poses))


def run_case(contender: Contender, scene: fs.RenderedScene, case: str,
             result: RunResult, rigs: Sequence[CameraRig] = ()) -> None:
    """One scenario through one strategy with one case's sensor dead, into ``result``
    (and its condition's samples); ``rigs`` are the cameras whose view flags the truth."""
    pipe = contender.pipeline()
    streams = tuple(pipe.strategy.tick_streams)
    truth: list[fs.TickTruth] = []
    reports: list[TickReport] = []
    for tick in scene.ticks:
        bundle = case_bundle(scene, tick, case, streams)
        if bundle is None:
            truth.append(viewed_truth(scene, tick.truth.t_ns, rigs))
            reports.append(TickReport(tick.t_ns))
            continue
        clock = StageClock()
        t0 = time.perf_counter()
        try:
            report = pipe.run_tick(bundle, 0, clock)
        except Exception as err:  # noqa: BLE001 - a strategy's failure is a result here
            result.errors += 1
            if result.errors == 1:
                _LOG.error("%s/%s: tick failed: %s: %s", contender.name, case,
                           type(err).__name__, err)
            truth.append(viewed_truth(scene, bundle.t_ns, rigs))
            reports.append(TickReport(bundle.t_ns))
            continue
        ms = (time.perf_counter() - t0) * 1e3
        for stage, cost in clock.costs.items():
            result.stages.setdefault(stage, []).append(cost * 1e3)
        truth.append(viewed_truth(scene, report.t_ns, rigs))
        reports.append(TickReport(report.t_ns, _reported(scene, report), ms, report.level))
        found = _bow_boxes(pipe.strategy, tick, bundle)
        if found is not None:
            result.boxes.append((*found, scene.condition))
    result.samples.add_run(truth, reports)
    result.by_condition.setdefault(scene.condition, Samples()).add_run(truth, reports)


def _bow_boxes(strategy: Any, tick: fs.Tick, bundle: Bundle) -> tuple[Any, Any] | None:
    """The detections the strategy's detector made this tick in the bow camera's geometry
    (its image, or early's composite built in it) beside the tick's true boxes; None when
    no detector ran there this tick."""
    from edge.perception.detection_metrics import FrameDetections, FrameTruth

    got = getattr(strategy, "detected", {}).get(fs.CAMERA)
    if got is None or tick.camera_boxes is None:
        return None
    t_ns, boxes = got
    image = bundle.images.get(fs.CAMERA)
    if t_ns != (image.t_ns if image is not None else bundle.t_ns):
        return None
    dets = FrameDetections(np.array([[b.x0, b.y0, b.x1, b.y1] for b in boxes]).reshape(-1, 4),
                           np.array([b.score for b in boxes]),
                           np.array([b.class_id for b in boxes]))
    return dets, FrameTruth(*tick.camera_boxes)


@contextlib.contextmanager
def one_core() -> Iterator[str]:
    """Pin the process to one core and OpenCV to one thread for the timings; restored after."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    saved = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    note = "one core (affinity unavailable: one OpenCV thread)"
    if saved:
        core = min(saved)
        os.sched_setaffinity(0, {core})
        note = f"one core (cpu {core} of {len(saved)}), OpenCV 1 thread"
    try:
        yield note
    finally:
        cv2.setNumThreads(threads)
        if saved:
            os.sched_setaffinity(0, saved)


def _opt(args: argparse.Namespace, key: str, default: Any) -> Any:
    value = getattr(args, key, None)
    return default if value is None else value


def _choice(args: argparse.Namespace, key: str, known: tuple[str, ...]) -> tuple[str, ...]:
    """A comma-separated ``--strategies`` / ``--cases`` (all when not given), in the harness's
    order; ValueError naming the unknown ones."""
    value = getattr(args, key, None)
    if not value:
        return known
    asked = [v.strip() for v in str(value).split(",") if v.strip()]
    bad = [v for v in asked if v not in known]
    if bad or not asked:
        raise ValueError(f"--{key}: unknown {', '.join(bad) or repr(value)} "
                         f"(one or more of {', '.join(known)})")
    return tuple(k for k in known if k in asked)


def main(args: argparse.Namespace) -> int:
    from edge.plugins import build_registry

    try:
        names, cases = _choice(args, "strategies", STRATEGIES), _choice(args, "cases", CASES)
    except ValueError as err:
        print(f"fusion: {err}", file=sys.stderr)
        return 2
    failures = bool(getattr(args, "failures", False))
    if failures and not getattr(args, "cases", None):
        cases = FAILURE_CASES
    quick = bool(getattr(args, "quick", False))
    out = Path(_opt(args, "out", "bench/out"))
    n_sc = int(_opt(args, "scenarios", 2 if quick else 8))
    n_ticks = int(_opt(args, "frames_per_scenario", 30 if quick else 80))
    seed = int(_opt(args, "seed", 11))
    t_start = time.monotonic()
    registry = build_registry()
    calibrations = fs.write_calibrations(out / "fusion_calibration")
    contenders: dict[str, Contender] = {}
    skipped: dict[str, str] = {}
    for name in names:
        try:
            contenders[name] = Contender(name, registry, calibrations)
        except UnknownNameError:
            skipped[name] = "not registered (yet)"
        except EdgeError as err:
            skipped[name] = f"cannot be configured: {err}"
    for name, why in skipped.items():
        print(f"fusion: strategy {name} skipped: {why}", flush=True)
    specs = fs.random_scenarios(n_sc, seed)
    scenes = []
    for i, spec in enumerate(specs):
        print(f"fusion: rendering scenario {i + 1}/{n_sc} {spec['name']} "
              f"({len(spec['targets'])} targets, {n_ticks} ticks)", file=sys.stderr, flush=True)
        scenes.append(fs.render(spec, n_ticks, calibrations, registry,
                                lambda m: print(f"  {m}", file=sys.stderr, flush=True)))
    results = {(s, c): RunResult() for s in contenders for c in cases}
    bench_config = validate_config(edge_config("lidar", calibrations), registry)
    rigs = configured_rigs(bench_config)
    depth = DepthTable(bench_config)
    with one_core() as core_note:
        for scene in scenes:
            for name, contender in contenders.items():
                for case in cases:
                    print(f"fusion: {scene.name}: {name} / {case}", file=sys.stderr, flush=True)
                    run_case(contender, scene, case, results[(name, case)], rigs)
            for tick in scene.ticks:
                depth.add(scene, tick)
    report = build_report(results, skipped, depth, scenes, core_note, quick, seed,
                          time.monotonic() - t_start, [r.name for r in rigs])
    out.mkdir(parents=True, exist_ok=True)
    (out / "fusion.json").write_text(json.dumps(report, indent=1))
    print(format_table(report))
    if failures:
        print(failure_table(report))
    plot_errors(results, out / "fusion_error_vs_range.png")
    plot_recall(report, out / "fusion_recall.png")
    plot_heat_map(report, out / "fusion_failures.png")
    print(f"wrote {out / 'fusion.json'}, {out / 'fusion_error_vs_range.png'}, "
          f"{out / 'fusion_recall.png'} and {out / 'fusion_failures.png'} in "
          f"{time.monotonic() - t_start:.0f} s")
    return 0


def build_report(results: dict[tuple[str, str], RunResult], skipped: dict[str, str],
                 depth: DepthTable, scenes: list[fs.RenderedScene], core_note: str,
                 quick: bool, seed: int, wall_s: float, cameras: Sequence[str] = ()
                 ) -> dict[str, Any]:
    strategies: dict[str, Any] = {}
    for (name, case), res in results.items():
        summ: dict[str, Any] = dict(res.samples.summary())
        ms = np.array(res.samples.tick_ms)
        summ.update(errors=res.errors, levels=dict(res.samples.levels),
                    detector_map50=res.detector_map(),
                    ticks_over_budget=int(np.count_nonzero(ms > BUDGET.budget_ms)),
                    stages_ms_p50={k: round(float(np.median(v)), 3)
                                   for k, v in sorted(res.stages.items())},
                    by_condition={c: _condition_summary(res.by_condition[c])
                                  for c in (*fs.CONDITIONS, "unknown")
                                  if c in res.by_condition})
        strategies.setdefault(name, {})[case] = summ
        if case == "all":  # the conditions: the same run on each condition's scenes
            for cond in CONDITION_CASES:
                if cond in res.by_condition:
                    c_summ: dict[str, Any] = dict(res.by_condition[cond].summary())
                    c_summ.update(detector_map50=res.detector_map(cond), condition=cond)
                    strategies[name][cond] = c_summ
    for name, why in skipped.items():
        strategies[name] = {"skipped": why}
    table = depth.table()
    return {
        "strategies": strategies,
        "depth_rmse": table,
        "depth_rmse_note": depth.note,
        "depth_bins_m": list(DEPTH_BINS_M),
        "scenarios": [{"name": s.name, "targets": len(s.world.targets), "ticks": len(s.ticks),
                       **s.counters} for s in scenes],
        "timing": core_note,
        "budget_ms": BUDGET.budget_ms, "budget_profile": BUDGET.name, "navigation": "truth (the harness measures fusion, not navigation)",
        "gate": "3 m or 5 % of range from the footprint",
        "in_view": "recall_R_in_view: of the targets with a point of their waterline footprint "
                   f"inside the image of {', '.join(cameras) or 'no camera'}, any light or "
                   "weather",
        "quick": quick, "seed": seed,
        "wall_s": round(wall_s, 1),
    }


def _condition_summary(samples: Samples) -> dict[str, Any]:
    summ = samples.summary()
    return {k: summ.get(k) for k in CONDITION_KEYS}


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def format_table(report: dict[str, Any]) -> str:
    cols = ("recall_50", "recall_100", "recall_100_in_view", "recall_200", "precision",
            "false_per_min", "position_p50_m", "position_p95_m", "position_p95_pct",
            "bearing_p95_deg", "class_accuracy", "class_accuracy_past_100", "tick_ms_p50",
            "tick_ms_p99")
    heads = ("R50", "R100", "R100 view", "R200", "prec", "false/min", "p50 m", "p95 m",
             "p95 %", "brg95", "class", "class>100", "ms p50", "ms p99")
    lines = [f"{'strategy':<9}{'case':<11}" + "".join(f"{h:>10}" for h in heads)]
    for name, cases in report["strategies"].items():
        if "skipped" in cases:
            lines.append(f"{name:<9}skipped: {cases['skipped']}")
            continue
        for case, row in cases.items():
            if not row.get("ticks"):
                lines.append(f"{name:<9}{case:<11}no ticks: the strategy needs the sensor "
                             "that is dead here (the daemon would not tick it)")
                continue
            lines.append(f"{name:<9}{case:<11}" + "".join(f"{_fmt(row.get(c)):>10}"
                                                          for c in cols)
                         + (f"  ({row['errors']} ticks failed)" if row.get("errors") else ""))
    lines.append(f"ms per tick: {report['timing']}, against the {report['budget_profile']} "
                 f"budget of {report['budget_ms']:g} ms; navigation from the truth; "
                 "R100 view: of the targets inside a camera's image")
    lines += condition_table(report)
    lines.append("depth RMSE (m) by range bin: " + (report["depth_rmse_note"] or ""))
    for src, bins in report["depth_rmse"].items():
        lines.append(f"  {src:<16}" + "  ".join(f"{b}: {_fmt(v)}" for b, v in bins.items()))
    return "\n".join(lines)


def condition_table(report: dict[str, Any]) -> list[str]:
    """Recall within 100 m, all round / in a camera's view, per strategy, case and condition."""
    conds = [c for c in (*fs.CONDITIONS, "unknown")
             if any(c in row.get("by_condition", {}) for cases in report["strategies"].values()
                    if "skipped" not in cases for row in cases.values())]
    if not conds:
        return []
    lines = ["recall within 100 m by condition (all round / in view):",
             f"{'strategy':<9}{'case':<11}" + "".join(f"{c:>14}" for c in conds)]
    for name, cases in report["strategies"].items():
        if "skipped" in cases:
            continue
        for case, row in cases.items():
            if not row.get("ticks") or "condition" in row:  # a condition's own row
                continue
            by = row.get("by_condition", {})
            cells = [f"{_fmt(by[c].get('recall_100'))} / {_fmt(by[c].get('recall_100_in_view'))}"
                     if c in by else "-" for c in conds]
            lines.append(f"{name:<9}{case:<11}" + "".join(f"{v:>14}" for v in cells))
    return lines


def plot_errors(results: dict[tuple[str, str], RunResult], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    for (name, case), res in results.items():
        if case != "all":
            continue
        rng, err = res.samples.errors_by_range()
        ax.scatter(rng, err, s=6, alpha=0.5, label=name)
    ax.set_xlabel("target range (m)")
    ax.set_ylabel("position error to the footprint (m)")
    ax.set_title("position error vs range, every sensor alive")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_recall(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, c in report["strategies"].items() if "skipped" not in c]
    cases = [c for c in CASES if any(c in report["strategies"][n] for n in names)]
    fig, ax = plt.subplots(figsize=(8, 5))
    width = 0.8 / max(len(names), 1)
    for i, name in enumerate(names):
        vals = [report["strategies"][name].get(c, {}).get("recall_100") or 0.0 for c in cases]
        ax.bar(np.arange(len(cases)) + i * width, vals, width, label=name)
    ax.set_xticks(np.arange(len(cases)) + width * (len(names) - 1) / 2, cases)
    ax.set_ylabel("recall within 100 m")
    ax.set_ylim(0, 1.05)
    ax.set_title("recall per case")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def failure_table(report: dict[str, Any]) -> str:
    """Paper 003's table, our way: per strategy and case (a sensor dead, or a condition
    with every sensor alive) recall within 100 m, precision, detector mAP@0.5, position p95."""
    cases = [*FAILURE_CASES, *CONDITION_CASES]
    lines = ["failures and conditions: R100 / precision / mAP@0.5 / p95 m",
             f"{'strategy':<9}" + "".join(f"{c:>26}" for c in cases)]
    for name, rows in report["strategies"].items():
        if "skipped" in rows:
            continue
        cells = []
        for c in cases:
            r = rows.get(c)
            if not r or not r.get("ticks"):
                cells.append("-")
                continue
            cells.append(" / ".join(_fmt(r.get(k)) for k in (
                "recall_100", "precision", "detector_map50", "position_p95_m")))
        lines.append(f"{name:<9}" + "".join(f"{v:>26}" for v in cells))
    return "\n".join(lines)


def plot_heat_map(report: dict[str, Any], path: Path) -> None:
    """Recall within 100 m, strategy x case (failures, then conditions), as a heat map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, c in report["strategies"].items() if "skipped" not in c]
    cases = [c for c in (*CASES, *CONDITION_CASES)
             if any(c in report["strategies"][n] for n in names)]
    if not names or not cases:
        return
    grid = np.full((len(names), len(cases)), np.nan)
    for i, n in enumerate(names):
        for j, c in enumerate(cases):
            row = report["strategies"][n].get(c) or {}
            if row.get("ticks") and row.get("recall_100") is not None:
                grid[i, j] = row["recall_100"]
    fig, ax = plt.subplots(figsize=(1.3 * len(cases) + 2, 0.7 * len(names) + 1.8))
    im = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="RdYlGn", aspect="auto")
    for i in range(len(names)):
        for j in range(len(cases)):
            ax.text(j, i, "-" if np.isnan(grid[i, j]) else f"{grid[i, j]:.2f}", ha="center",
                    va="center", fontsize=9)
    ax.set_xticks(range(len(cases)), cases, rotation=30, ha="right")
    ax.set_yticks(range(len(names)), names)
    ax.set_title("recall within 100 m: a sensor dead, or a condition (all sensors)")
    fig.colorbar(im, ax=ax, fraction=0.03)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
