"""ms per tick of the `lidar`, `late`, `mid` and `early` strategies on the same frames, stage by stage,
on one core (serial, ``threads: 1``), against the `generic_x86` frame budget; then the tick
on both cores with the 2D detector on its own thread (``threads: 2``, as the daemon runs it).

One seeded harbour scenario is rendered once (the simulated XT32's packets through the
`hesai_xt32` decoder, the bow camera's and the stereo pair's MJPEG parts through the `camera`
decoder, 640x480 per eye: `plugins.tools.fusion_scenes`), then every strategy runs the same
ticks through the pipeline (strategy + geolocation + tracker) pinned to one core with OpenCV
and onnxruntime on one thread each. Every camera image is new at every tick (10 Hz cameras:
the detector's per-image cache saves nothing here; with the demo's 5 Hz bow camera it runs
every other tick).

Then the camera work pipelined (``pipeline: threaded``, the never-waiting mode, and
``previous``, the deterministic one that waits for the earlier frame's result): the
detector, and for `mid` the crops' SGBM, on the camera worker's thread while the tick does
the LiDAR stage. These ticks are paced at 10 Hz on both cores (a tick that ends early waits for
the next frame's instant, as the daemon's ticks wait for the LiDAR), so the worker has the
frame interval to finish in; `lidar` runs paced in the same run for the ratios. Rows: the
tick's critical path (what the scheduler waits for), the worker's ms per frame, frames
dropped at 10 Hz, the worker's counters, CPU seconds per wall second (above 1: both cores
at work; onnxruntime and SGBM release the GIL), and the CPU time of the tick's thread and of
the worker's per frame: what each costs a free core, which a box loaded by other work does
not change much (each must stay under the frame interval for 10 Hz on two free cores).

"Sustains 10 Hz": the ticks replayed through the scheduler's rule (one tick at a time, latest
frame wins) with the measured costs and a frame every 100 ms: a frame that arrives while a
tick runs waits; a second one replaces it and the first is dropped. The daemon's event loop
(packet decoding) shares the machine, which is why the budget is 90 of the 100 ms.

    .venv/bin/python bench/bench_fusion_tick.py [--ticks 40] [--seed 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import REPO, cpu_model  # noqa: E402
from edge.pipeline import Pipeline  # noqa: E402
from edge.scheduler import PROFILES  # noqa: E402
from edge.strategy import StageClock  # noqa: E402

STRATEGIES = ("lidar", "late", "mid", "early")  # early has no camera worker: inline when paced
PERIOD_S = 0.1  # the 10 Hz master LiDAR
OUT = REPO / "bench" / "out" / "fusion_tick.json"


def dropped_at_rate(costs_s: list[float], period_s: float = PERIOD_S) -> int:
    """Frames dropped when ticks of these costs serve a frame every ``period_s``, by the
    scheduler's rule: one tick at a time, one frame may wait, a newer one replaces it."""
    free_at, dropped, pending = 0.0, 0, None  # pending: the waiting frame's tick cost
    for i, cost in enumerate(costs_s):
        arrival = i * period_s
        while pending is not None and free_at <= arrival:
            free_at, pending = free_at + pending, None
        if free_at <= arrival:
            free_at = arrival + cost
        else:
            dropped += pending is not None
            pending = cost
    return dropped


def time_ticks(scene: Any, contenders: dict[str, Any], case_bundle: Any, threads: int
               ) -> tuple[dict[str, dict[str, list[float]]], dict[str, list[float]],
                          dict[str, dict[str, int]]]:
    """Every contender over the scene's ticks: (stage costs, tick costs, levels run) by name,
    the fusion strategies with ``threads`` threads per tick."""
    stages: dict[str, dict[str, list[float]]] = {}
    totals: dict[str, list[float]] = {}
    levels: dict[str, dict[str, int]] = {}
    for name, c in contenders.items():
        spec = _with_option(c.spec, "threads", threads)

        def make(spec: Any = spec, c: Any = c) -> Pipeline:
            return Pipeline(c.config, c.entry.factory(spec))

        pipe = make()
        streams = tuple(pipe.strategy.tick_streams)
        # one untimed tick: models, tables and the allocator warm
        first = next(b for t in scene.ticks
                     if (b := case_bundle(scene, t, "all", streams)) is not None)
        pipe.run_tick(first, 0, StageClock())
        pipe = make()
        st: dict[str, list[float]] = {}
        tot: list[float] = []
        lv: dict[str, int] = {}
        for tick in scene.ticks:
            bundle = case_bundle(scene, tick, "all", streams)
            if bundle is None:
                continue
            clock = StageClock()
            t0 = time.perf_counter()
            report = pipe.run_tick(bundle, 0, clock)
            tot.append(time.perf_counter() - t0)
            lv[report.level] = lv.get(report.level, 0) + 1
            for k, v in clock.costs.items():
                st.setdefault(k, []).append(v)
        stages[name], totals[name], levels[name] = st, tot, lv
        print(f"{name} ({threads} thread{'s' if threads > 1 else ''}): {len(tot)} ticks, "
              f"levels {lv}", flush=True)
    return stages, totals, levels


def time_paced(scene: Any, contenders: dict[str, Any], case_bundle: Any, pipeline: str
               ) -> dict[str, dict[str, Any]]:
    """Every contender's ticks at the 10 Hz frame rate on both cores, the fusion strategies
    with ``pipeline``: tick costs (s), the camera worker's costs (s) and counters, CPU
    seconds per wall second over the run. OpenCV on one thread, so the SGBM's CPU time is the
    worker thread's own (onnxruntime runs on its caller's thread: ``intra_op_threads: 1``)."""
    import cv2

    saved = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _time_paced(scene, contenders, case_bundle, pipeline)
    finally:
        cv2.setNumThreads(saved)


def _with_option(spec: Any, key: str, value: Any) -> Any:
    """``spec`` with its strategy option ``key`` set, where the strategy has that option."""
    if key not in type(spec.options).model_fields:
        return spec
    return dataclasses.replace(spec, options=spec.options.model_copy(update={key: value}))


def _time_paced(scene: Any, contenders: dict[str, Any], case_bundle: Any, pipeline: str
                ) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for name, c in contenders.items():
        spec = _with_option(c.spec, "pipeline", pipeline)
        pipe = Pipeline(c.config, c.entry.factory(spec))
        streams = tuple(pipe.strategy.tick_streams)
        bundles = [b for t in scene.ticks if (b := case_bundle(scene, t, "all", streams))]
        pipe.run_tick(bundles[0], 0, StageClock())  # warm, as time_ticks does
        pipe = Pipeline(c.config, c.entry.factory(spec))
        worker = getattr(pipe.strategy, "camera_worker", None)
        tot: list[float] = []
        cpu_tick: list[float] = []
        lv: dict[str, int] = {}
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for i, bundle in enumerate(bundles):
            delay = wall0 + i * PERIOD_S - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            t0, c0 = time.perf_counter(), time.thread_time()
            report = pipe.run_tick(bundle, 0, StageClock())
            tot.append(time.perf_counter() - t0)
            cpu_tick.append(time.thread_time() - c0)
            lv[report.level] = lv.get(report.level, 0) + 1
        if worker is not None:
            worker.wait_idle(60.0)
        cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
        out[name] = {"ticks": tot, "tick_cpu": cpu_tick, "levels": lv, "cpu_per_wall": cpu,
                     "worker": list(worker.costs_s) if worker is not None else [],
                     "worker_cpu": list(worker.cpu_s) if worker is not None else [],
                     "counters": dict(worker.counters) if worker is not None else {}}
        if worker is not None:
            worker.close()
        print(f"{name} (paced 10 Hz, pipeline {pipeline}): {len(tot)} ticks, levels {lv}",
              flush=True)
    return out


def pipelined_rows(runs: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The table's numbers of :func:`time_paced`'s runs (ms)."""
    rows: dict[str, dict[str, Any]] = {}
    for n, r in runs.items():
        t = np.asarray(r["ticks"]) * 1e3
        w = np.asarray(r["worker"]) * 1e3
        wc = np.asarray(r["worker_cpu"]) * 1e3
        rows[n] = {"ticks": len(t), "tick_p50_ms": float(np.median(t)),
                   "tick_p99_ms": float(np.percentile(t, 99)),
                   "tick_cpu_p50_ms": float(np.median(r["tick_cpu"]) * 1e3),
                   "worker_p50_ms": float(np.median(w)) if len(w) else None,
                   "worker_p99_ms": float(np.percentile(w, 99)) if len(w) else None,
                   "worker_cpu_p50_ms": float(np.median(wc)) if len(wc) else None,
                   "dropped_at_10hz": dropped_at_rate(list(t / 1e3)),
                   "cpu_per_wall": round(float(r["cpu_per_wall"]), 2),
                   "levels": r["levels"], "counters": r["counters"]}
    return rows


def print_pipelined(label: str, rows: dict[str, dict[str, Any]]) -> None:
    names = list(rows)
    base = rows.get("lidar", {}).get("tick_p50_ms")

    def line(title: str, vals: list[Any], fmt: str) -> None:
        print(f"{title:<16}" + "".join(f"{v:>10{fmt}}" if v is not None else f"{'-':>10}"
                                       for v in vals))

    print(f"\n{label}")
    print(f"{'':<16}" + "".join(f"{n:>10}" for n in names))
    line("tick p50", [rows[n]["tick_p50_ms"] for n in names], ".1f")
    line("tick p99", [rows[n]["tick_p99_ms"] for n in names], ".1f")
    line("x lidar (p50)", [rows[n]["tick_p50_ms"] / base if base else None for n in names],
         ".2f")
    line("worker p50", [rows[n]["worker_p50_ms"] for n in names], ".1f")
    line("worker p99", [rows[n]["worker_p99_ms"] for n in names], ".1f")
    line("tick cpu p50", [rows[n]["tick_cpu_p50_ms"] for n in names], ".1f")
    line("worker cpu p50", [rows[n]["worker_cpu_p50_ms"] for n in names], ".1f")
    line("dropped @10 Hz", [rows[n]["dropped_at_10hz"] for n in names], "d")
    for key, title in (("camera_results_used", "results used"),
                       ("camera_results_too_old", "too old"),
                       ("camera_results_pending", "none yet"),
                       ("camera_frames_skipped_busy", "skipped busy")):
        line(title, [rows[n]["counters"].get(key, 0) if rows[n]["counters"] else None
                     for n in names], "d")
    line("cpu s / wall s", [rows[n]["cpu_per_wall"] for n in names], ".2f")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=40)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()

    import plugins.tools.fusion_scenes as fs
    from edge.plugins import build_registry
    from plugins.tools.bench_fusion import Contender, case_bundle, one_core

    registry = build_registry()
    rng = np.random.default_rng(args.seed)
    scenario = fs.random_scenario(rng, "harbour", "clear", seed=args.seed)
    scenario["name"] = f"harbour_clear_seed{args.seed}"
    with tempfile.TemporaryDirectory() as tmp:
        cal = fs.write_calibrations(Path(tmp))
        print(f"rendering {args.ticks} ticks of {scenario.get('name', 'harbour')} "
              f"({len(scenario['targets'])} targets) ...", flush=True)
        scene = fs.render(scenario, args.ticks, cal, registry,
                          progress=lambda m: print(m, flush=True))
        contenders = {}
        for name in STRATEGIES:
            try:
                contenders[name] = Contender(name, registry, cal)
            except Exception as err:  # noqa: BLE001 - an unregistered strategy is a line
                print(f"{name}: skipped ({err})")
        with one_core() as note:  # serial: the stage costs add up to the tick
            stages, totals, levels = time_ticks(scene, contenders, case_bundle, threads=1)
        # both cores, the detector on its own thread beside the LiDAR stage (as the daemon
        # runs it; there the event loop and, in the demo, the simulators share them too)
        _, wall2, _ = time_ticks(scene, contenders, case_bundle, threads=2)
        paced = {mode: pipelined_rows(time_paced(scene, contenders, case_bundle, mode))
                 for mode in ("threaded", "previous")}
    budget_ms = PROFILES["generic_x86"].budget_ms
    names = list(totals)
    order: list[str] = []
    for n in names:
        order += [k for k in stages[n] if k not in order]
    print(f"\nms per tick, median over {args.ticks} ticks, {note}; {cpu_model()}")
    print(f"{'stage':<16}" + "".join(f"{n:>10}" for n in names))
    for k in order:
        row = [np.median(stages[n][k]) * 1e3 if k in stages[n] else float("nan") for n in names]
        print(f"{k:<16}" + "".join(f"{v:>10.1f}" if v == v else f"{'-':>10}" for v in row))
    rows = {}
    for n in names:
        t = np.asarray(totals[n]) * 1e3
        rows[n] = {"ticks": len(t), "p50_ms": float(np.median(t)),
                   "p99_ms": float(np.percentile(t, 99)), "max_ms": float(t.max()),
                   "over_budget": int((t > budget_ms).sum()),
                   "dropped_at_10hz": dropped_at_rate(list(t / 1e3)),
                   "levels": levels[n],
                   "stages_ms": {k: float(np.median(v) * 1e3) for k, v in stages[n].items()}}
    base = rows.get("lidar", {}).get("p50_ms")
    for label, key in (("total p50", "p50_ms"), ("total p99", "p99_ms"), ("total max", "max_ms")):
        print(f"{label:<16}" + "".join(f"{rows[n][key]:>10.1f}" for n in names))
    print(f"{'x lidar (p50)':<16}" + "".join(
        f"{rows[n]['p50_ms'] / base:>10.2f}" if base else f"{'-':>10}" for n in names))
    print(f"{'over ' + format(budget_ms, 'g') + ' ms':<16}" + "".join(
        f"{rows[n]['over_budget']:>10d}" for n in names))
    print(f"{'dropped @10 Hz':<16}" + "".join(f"{rows[n]['dropped_at_10hz']:>10d}"
                                              for n in names))
    two = {}
    for n in names:
        t = np.asarray(wall2[n]) * 1e3
        two[n] = {"p50_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99)),
                  "dropped_at_10hz": dropped_at_rate(list(t / 1e3))}
    print("\nboth cores, threads: 2 (the detector beside the LiDAR stage)")
    for label, key in (("total p50", "p50_ms"), ("total p99", "p99_ms")):
        print(f"{label:<16}" + "".join(f"{two[n][key]:>10.1f}" for n in names))
    print(f"{'dropped @10 Hz':<16}" + "".join(f"{two[n]['dropped_at_10hz']:>10d}"
                                              for n in names))
    print_pipelined("both cores, paced at 10 Hz, pipeline: threaded (the tick never waits "
                    "for the camera worker)", paced["threaded"])
    print_pipelined("both cores, paced at 10 Hz, pipeline: previous (the tick waits for the "
                    "previous frame's result)", paced["previous"])
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"machine": cpu_model(), "note": note, "budget_ms": budget_ms,
                               "ticks": args.ticks, "seed": args.seed, "strategies": rows,
                               "two_cores": two, "pipelined": paced}, indent=1))
    print(f"\nwrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
