"""``edge train-classifier``: labelled clusters from simulated scenarios -> Random Forest -> ONNX.

The renderer lives here rather than in ``edge.perception.dataset`` because ``edge`` never
imports ``simulators``. It ray-casts each scenario with the Hesai XT32 simulator, reads the
returns back from the very packets the simulator would send (distance and reflectivity as
quantised on the wire), turns them into body-frame points with the simulator's beam angles
and the device block's mount, and keeps the simulator's per-return target label.
"""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from edge.hookspecs import hookimpl
from edge.perception.dataset import LabelledFrame

_LOG = logging.getLogger(__name__)
T0_NS = 1_750_000_000 * 1_000_000_000
FRAME_STEP = 12  # revolutions between the frames kept of one scenario (1.2 s at 10 Hz)
HOLDOUT_SEED = 424242  # the held-out scenarios' seed (the training default is 1)


@hookimpl
def edge_register_commands(catalog: Any) -> None:
    catalog.add("train-classifier", add_train_command,
                summary="train the LiDAR cluster classifier on simulated scenarios (ONNX)")


def render_xt32(scenario: dict[str, Any], frames: int) -> list[LabelledFrame]:
    """``frames`` revolutions of the scenario's first ``hesai_xt32`` device (default mount
    2 m forward, 2.5 m up), as body-frame points with their ground-truth target labels."""
    from edge.config import Mount
    from simulators.clock import SimClock
    from simulators.device import SimDeviceSpec
    from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
    from simulators.runner import parse_scenario
    from simulators.world import World

    data = dict(scenario)
    blocks = [d for d in data.pop("devices", []) if d.get("sim") == "hesai_xt32"]
    block = dict(blocks[0]) if blocks else {}
    mount = Mount(**block.pop("mount", {"x": 2.0, "z": -2.5}))
    for key in ("sim", "target", "name"):
        block.pop(key, None)
    block.update(gps_target=None, ptc_listen=None)
    sc = parse_scenario(data)
    clock = SimClock(T0_NS, speed=0)
    world = World(sc, clock.start_ns)
    sim = HesaiXt32Sim(SimDeviceSpec("lidar", "hesai_xt32", mount, None,
                                     Xt32SimOptions(**block)), world, clock)
    classes = tuple(t.cls for t in sc.targets)
    out = []
    for k in range(frames):
        xyz, refl, label = sim.labelled_points(sim.render_frame(k * FRAME_STEP))
        out.append(LabelledFrame(xyz, refl, label, classes))
    return out


def add_train_command(subparsers: Any) -> Callable[[argparse.Namespace], int]:
    from edge.perception.classifier import DEFAULT_MODEL, FULL_MODEL

    p = subparsers.add_parser(
        "train-classifier",
        help="build labelled clusters from random simulated scenarios, train the Random "
             "Forest (paper 001), report 5-fold accuracy and write the ONNX model")
    p.add_argument("--scenarios", type=int, default=3000, help="random scenarios to render")
    p.add_argument("--frames-per-scenario", type=int, default=2,
                   help="revolutions kept per scenario (1.2 s apart)")
    p.add_argument("--seed", type=int, default=1, help="seed of the random scenarios")
    p.add_argument("--features", choices=("light", "all"), default="light",
                   help="light: paper 001's features without Moran's I and Geary's C (as "
                        "accurate, 13x cheaper to extract; the shipped default); all: the 19")
    p.add_argument("--out", type=Path, default=None,
                   help=f"model file to write (default: {DEFAULT_MODEL.name} for light, "
                        f"{FULL_MODEL.name} for all, in {DEFAULT_MODEL.parent})")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="worker processes for rendering and features, and for the forest")
    p.add_argument("--folds", type=int, default=5, help="cross-validation folds")
    p.add_argument("--min-points", type=int, default=20, help="smallest cluster kept")
    p.add_argument("--holdout-scenarios", type=int, default=300,
                   help="random scenarios of --holdout-seed scored after training (0: none)")
    p.add_argument("--holdout-seed", type=int, default=HOLDOUT_SEED,
                   help="seed of the held-out scenarios (must differ from --seed)")
    p.add_argument("--compare", type=Path, default=None,
                   help="model scored on the same held-out set beside the new one "
                        "(default: the --out file as it was before training)")
    return run_train


def _previous(path: Path) -> Any:
    """The model to compare against, loaded before training overwrites it (None if absent
    or not loadable by this build: why is printed)."""
    from edge.perception.classifier import ClusterClassifier, ModelError

    if not path.exists():
        return None
    try:
        return ClusterClassifier(path)
    except ModelError as err:
        print(f"not comparing with {path}: {err}")
        return None


def run_train(args: argparse.Namespace) -> int:
    import numpy as np

    from edge.perception.classifier import DEFAULT_MODEL, FULL_MODEL
    from edge.perception.dataset import build_dataset
    from edge.perception.features import FEATURE_NAMES, LIGHT_FEATURES
    from edge.perception.training import (
        format_holdout,
        format_report,
        holdout_table,
        train_and_export,
    )

    features = LIGHT_FEATURES if args.features == "light" else FEATURE_NAMES
    if args.out is None:
        args.out = DEFAULT_MODEL if args.features == "light" else FULL_MODEL
    if args.holdout_scenarios > 0 and args.holdout_seed == args.seed:
        print(f"--holdout-seed {args.holdout_seed} is the training seed: the held-out "
              "scenarios would be the training ones")
        return 2
    previous = _previous(args.compare or args.out)
    print(f"rendering {args.scenarios} scenarios x {args.frames_per_scenario} frames "
          f"(seed {args.seed}, {args.jobs} jobs)", flush=True)
    data = build_dataset(args.scenarios, args.frames_per_scenario, args.seed, render_xt32,
                         jobs=args.jobs, min_points=args.min_points)
    if len(data) == 0:
        print("no clusters: nothing to train on")
        return 1
    holdout = None
    if args.holdout_scenarios > 0:
        print(f"rendering {args.holdout_scenarios} held-out scenarios "
              f"(seed {args.holdout_seed})", flush=True)
        holdout = build_dataset(args.holdout_scenarios, args.frames_per_scenario,
                                args.holdout_seed, render_xt32, jobs=args.jobs,
                                min_points=args.min_points)
    print(f"features: {len(features)} ({args.features})", flush=True)
    summary = train_and_export(data, args.out, folds=args.folds, jobs=args.jobs,
                               holdout=holdout, features=features)
    print(format_report(summary))
    if "holdout" in summary and holdout is not None:
        tables = {"new": summary["holdout"]}
        if previous is not None:
            prob = previous.predict_features(holdout.X)
            pred = np.asarray(previous.classes)[prob.argmax(axis=1)]
            tables = {"previous": holdout_table(holdout.y, pred, holdout.range_m), **tables}
        print(format_holdout(tables))
    print(f"model written to {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)")
    return 0
