"""``edge bench REPORT``: the studies of issue 4 as reports with JSON and PNG output.

Each report is ``"module:function"``, imported only when it runs, so a report whose module or
dependencies (scikit-learn, matplotlib) are missing fails on its own and says why, and
``edge --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from edge.hookspecs import hookimpl

REPORTS: dict[str, tuple[str, str]] = {
    "rfe": ("plugins.tools.studies.rfe:main",
            "recursive feature elimination: features vs accuracy vs extraction time"),
    "truncation": ("plugins.tools.studies.truncation:main",
                   "accuracy of the shipped classifier as clusters are cut along PC1"),
    "clustering": ("plugins.tools.studies.clustering:main",
                   "clustering benchmark as paper 000's Tables 2 and 3"),
    "plan-view": ("plugins.tools.studies.plan_view:main",
                  "plan view PNG of the clusters found in the recordings"),
    "fusion": ("plugins.tools.bench_fusion:main",
               "accuracy of each fusion strategy with every sensor alive and with each one dead"),
    "tracking": ("plugins.tools.bench_tracking:main",
                 "Kalman tracker against the one before: speed/course after 20 s, swaps"),
}


@hookimpl
def edge_register_commands(catalog: Any) -> None:
    catalog.add("bench", add_bench_command,
                summary="perception studies and benchmarks (" + ", ".join(REPORTS) + ")")


def add_bench_command(subparsers: Any) -> Callable[[argparse.Namespace], int]:
    p = subparsers.add_parser(
        "bench", help="run a perception study; writes REPORT.json and REPORT.png",
        description="\n".join(f"  {k:<11} {v[1]}" for k, v in REPORTS.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("report", metavar="REPORT", choices=sorted(REPORTS),
                   help="one of: " + ", ".join(REPORTS))
    p.add_argument("--out", type=Path, default=Path("bench/out"), help="output directory")
    p.add_argument("--quick", action="store_true", help="a small, fast run")
    p.add_argument("--scenarios", type=int, default=None,
                   help="simulated scenarios to render (default: the report's)")
    p.add_argument("--frames-per-scenario", type=int, default=None,
                   help="revolutions kept per scenario (default: the report's)")
    p.add_argument("--seed", type=int, default=None, help="seed of the random scenarios")
    p.add_argument("--jobs", type=int, default=None, help="worker processes")
    p.add_argument("--strategies", default=None, help="fusion: strategies to run, "
                   "comma-separated (default lidar,late,mid,early)")
    p.add_argument("--cases", default=None, help="fusion: cases to run, comma-separated "
                   "(default all,no_lidar,no_camera,no_stereo,no_visual,no_thermal)")
    p.add_argument("--failures", action="store_true",
                   help="fusion: the failure and condition table (cases all, no_lidar, "
                        "no_visual, no_thermal, and night, fog, glare from the all run) with "
                        "detector mAP, and its heat map fusion_failures.png")
    p.add_argument("--trees", type=_int_list, default=None,
                   help="rfe: forest sizes to score, comma-separated (default 64,128)")
    p.add_argument("--model", type=Path, default=None,
                   help="truncation: classifier model (default: the shipped one)")
    return run_bench


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of integers: {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"need positive integers: {text!r}")
    return values


def load_report(name: str) -> Callable[[argparse.Namespace], int]:
    """The report's ``main``; ``ImportError`` (with the reason) when it cannot be loaded."""
    target, _ = REPORTS[name]
    modname, func = target.split(":")
    try:
        module = importlib.import_module(modname)
    except ImportError as err:
        raise ImportError(f"report {name!r} is not available: cannot import {modname} "
                          f"({err})") from err
    main = getattr(module, func, None)
    if not callable(main):
        raise ImportError(f"report {name!r} is not available: {modname} has no {func}()")
    return main  # type: ignore[no-any-return]


def run_bench(args: argparse.Namespace) -> int:
    try:
        main = load_report(args.report)
    except ImportError as err:
        print(f"edge bench: {err}", file=sys.stderr)
        return 2
    return int(main(args))
