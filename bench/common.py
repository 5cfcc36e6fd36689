"""What every benchmark here shares: finding the real recordings, one pinned core, timing, the CPU."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def find_data(relative: str) -> Path:
    """``tests/data/<relative>``: the real recordings the repository carries."""
    path = REPO / "tests" / "data" / relative
    if not path.exists():
        raise SystemExit(f"{path} not found (the real recordings live in tests/data/)")
    return path


def pin_one_core() -> int | None:
    """Run on one core only (the goals are per core); the core's number, if it could."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def measure(fn: Callable[[], object], seconds: float, min_runs: int = 5,
            warmup: int = 1) -> list[float]:
    """Wall times of repeated calls for about ``seconds``, after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()  # warm caches, tables, scratch buffers and the allocator
    times: list[float] = []
    end = time.perf_counter() + seconds
    while len(times) < min_runs or time.perf_counter() < end:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
