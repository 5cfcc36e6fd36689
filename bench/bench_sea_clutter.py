"""Benchmark: phantom tracks and recall of the demo's NMEA feed, scored in time against its truth.

Runs ``edge demo --seconds S --feed F --truth T`` for each case (the demo's harbour chop, the
harbour at sea state 4, and each without its attitude source) and scores the feed with
``edge score-feed``: phantom tracks per minute (a target number whose reports are mostly more
than 3 m from every target's footprint at the report's own instant), recall within 100 m,
p95 error. The issue's bar: at most 1 phantom a minute, recall at least 0.95.

Run: ``python bench/bench_sea_clutter.py [--seconds 120] [--cases demo,sea4,...]``; it takes
the demo's time per case (real time: the simulators pace themselves by the wall clock).
Writes bench/out/sea_clutter.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import cpu_model  # noqa: E402
from plugins.tools.feed_score import score_files  # noqa: E402

CASES = {
    "demo": [],
    "demo_no_attitude": ["--drop-sensor", "autopilot"],
    "sea4": ["--scenario", "harbour_sea4"],
    "sea4_no_attitude": ["--scenario", "harbour_sea4", "--drop-sensor", "autopilot"],
}


def run_case(name: str, extra: list[str], seconds: float, work: Path) -> dict:
    feed, truth = work / f"{name}.feed", work / f"{name}.truth.jsonl"
    cmd = [sys.executable, "-m", "edge.cli", "--log-level", "ERROR", "demo", "--seconds",
           str(seconds), "--quiet", "--feed", str(feed), "--truth", str(truth), *extra]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True,
                          timeout=seconds + 120)
    if proc.returncode != 0:
        raise SystemExit(f"{name}: demo failed ({proc.returncode}): {proc.stderr[-2000:]}")
    s = score_files(feed, truth)
    print(f"{name:18s} {s.duration_s:6.0f} s  {s.tracks:4d} tracks  {s.phantom_tracks:3d} phantom "
          f"({s.phantoms_per_min:5.2f}/min)  recall {s.recall:.3f}  "
          f"p95 {s.error_p95_m:.2f} m ({s.error_p95_pct_range:.2f} %)  "
          f"[{time.monotonic() - t0:.0f} s]", flush=True)
    return asdict(s)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--cases", default=",".join(CASES), help=f"of {', '.join(CASES)}")
    args = ap.parse_args()
    print(f"cpu: {cpu_model()}; {args.seconds:.0f} s per case")
    out = {"cpu": cpu_model(), "seconds": args.seconds, "cases": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases.split(","):
            out["cases"][name] = run_case(name, CASES[name], args.seconds, Path(tmp))
    dest = REPO / "bench" / "out" / "sea_clutter.json"
    dest.parent.mkdir(exist_ok=True)
    dest.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
