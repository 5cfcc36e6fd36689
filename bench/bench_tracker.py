"""Benchmark: one tracker update with 200 tracks and 300 detections on one core (goal < 2 ms).

200 boats (10 m hulls) on straight courses over a 3 x 3 km square, each seen every scan with
0.5 m of jitter, and 100 more detections per scan: case ``fragments``, half the boats also
seen as a second, 4 m piece of their hull (what LiDAR clusters do; no new tracks: 200
tracks, 300 detections, the issue's case); case ``clutter``, 100 detections at random places
(each starts a tentative track that M-of-N drops: about 500 tracks). The update after 30
scans is timed, from the same state each time. Contenders on the same
detections: the Kalman tracker (edge/tracking.py) with the constant-velocity model and with
the IMM (its default: three models per track), the alpha-beta tracker it replaced
(plugins/tools/tracker_baseline.py), and filterpy's KalmanFilter (one object per track,
predict + update in a Python loop, with the same dense gating and scipy's assignment):
what "use filterpy if a benchmark shows it is fast enough for 200 tracks" measures.

Writes bench/out/tracker.json. Run: ``PYTHONPATH=. python bench/bench_tracker.py``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import REPO, cpu_model, pin_one_core  # noqa: E402
from edge.config import TrackerConfig  # noqa: E402
from edge.geo import geodetic_to_ned, ned_to_geodetic  # noqa: E402
from edge.messages import NavState  # noqa: E402
from edge.tracking import GeoDetection, KalmanTracker  # noqa: E402

OWN = NavState(t_ns=0, lat_deg=63.44, lon_deg=10.40, alt_m=0.0, heading_rad=0.0)
N_TRACKS, N_CLUTTER, WARM_SCANS = 200, 100, 30


def scans(n_scans: int, case: str = "fragments", seed: int = 1
          ) -> list[tuple[int, list[GeoDetection]]]:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-1500, 1500, (N_TRACKS, 2))
    vel = rng.uniform(-5, 5, (N_TRACKS, 2))
    course = np.arctan2(vel[:, 1], vel[:, 0])
    out = []
    for k in range(n_scans):
        boats = pos + vel * k * 0.1 + rng.normal(0, 0.5, (N_TRACKS, 2))
        if case == "fragments":  # the bow 3 m ahead of the centre of every other boat
            half = np.arange(0, N_TRACKS, 2)[:N_CLUTTER]
            extra = boats[half] + 3.0 * np.stack([np.cos(course[half]), np.sin(course[half])], 1)
        else:
            extra = rng.uniform(-1500, 1500, (N_CLUTTER, 2))
        p = np.vstack([boats, extra])
        lengths = [10.0] * N_TRACKS + [4.0] * N_CLUTTER
        la, lo, _ = ned_to_geodetic(np.c_[p, np.zeros(len(p))], OWN.lat_deg, OWN.lon_deg, 0.0)
        out.append((k * 100_000_000, [GeoDetection(float(a), float(b), 50, "motor_boat", ln,
                                                   0.8, width_m=3.0)
                                      for a, b, ln in zip(la, lo, lengths, strict=True)]))
    return out


class FilterpyTracker:
    """filterpy's KalmanFilter per track, the same model, dense Mahalanobis gating and
    scipy's assignment: the library peer (tracks start on unmatched detections)."""

    def __init__(self, cfg: TrackerConfig) -> None:
        from filterpy.common import Q_continuous_white_noise
        from filterpy.kalman import KalmanFilter

        self.cfg, self._kf, self._q = cfg, KalmanFilter, Q_continuous_white_noise
        self.tracks: list[Any] = []
        self.t: int | None = None

    def update(self, t_ns: int, own: NavState, dets: list[GeoDetection]) -> list[Any]:
        ned = np.asarray(geodetic_to_ned(np.array([d.lat_deg for d in dets]),
                                         np.array([d.lon_deg for d in dets]),
                                         np.zeros(len(dets)), own.lat_deg, own.lon_deg, 0.0))
        z = ned[:, :2]
        dt = 0.0 if self.t is None else (t_ns - self.t) * 1e-9
        self.t = t_ns
        F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        Q = self._q(2, max(dt, 1e-6), self.cfg.accel_sigma_mps2 ** 2, block_size=2,
                    order_by_dim=False)
        cost = np.full((len(self.tracks), len(z)), 1e9)
        for i, kf in enumerate(self.tracks):
            kf.F, kf.Q = F, Q
            kf.predict()
            S = kf.H @ kf.P @ kf.H.T + kf.R
            y = z - kf.x[:2]
            d2 = np.einsum("ki,ij,kj->k", y, np.linalg.inv(S), y)
            cost[i] = np.where(d2 <= self.cfg.gate_chi2, d2, 1e9)
        used = set()
        if len(self.tracks):
            for r, c in zip(*linear_sum_assignment(cost), strict=True):
                if cost[r, c] < 1e9:
                    self.tracks[r].update(z[c])
                    self.tracks[r].hits += 1
                    self.tracks[r].seen = t_ns
                    used.add(int(c))
        for kf in self.tracks:
            kf.scans += 1
        # the same life as the Kalman tracker's: M of N, then lost after max_age_s unseen
        m, n = self.cfg.confirm_hits, self.cfg.window
        self.tracks = [kf for kf in self.tracks
                       if (kf.hits >= m or kf.hits + max(n - kf.scans, 0) >= m)
                       and (t_ns - kf.seen) * 1e-9 <= self.cfg.max_age_s]
        for j in range(len(z)):
            if j not in used:
                kf = self._kf(dim_x=4, dim_z=2)
                kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
                kf.R = np.eye(2) * self.cfg.lidar_sigma_m ** 2
                kf.x = np.array([*z[j], 0.0, 0.0])
                kf.P = np.diag([0.49, 0.49, 25.0, 25.0])
                kf.hits, kf.scans, kf.seen = 1, 0, t_ns
                self.tracks.append(kf)
        return self.tracks


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out")
    args = ap.parse_args()
    core = pin_one_core()
    cfg = TrackerConfig(gate_m=8.0, max_age_s=3.0, confirm_hits=3, confirm_frames=5)
    from plugins.tools.tracker_baseline import NearestTracker

    cv = cfg.model_copy(update={"motion_model": "cv"})
    imm = cfg.model_copy(update={"motion_model": "imm"})
    contenders = {"kalman cv": lambda: KalmanTracker(cv),
                  "kalman imm (default)": lambda: KalmanTracker(imm),
                  "alpha-beta (before)": lambda: NearestTracker(cfg),
                  "filterpy per track": lambda: FilterpyTracker(cfg)}
    rows: dict[str, dict[str, Any]] = {}
    for case in ("fragments", "clutter"):
        data = scans(WARM_SCANS + 1, case)
        for name, make in contenders.items():
            tracker = make()
            for t, dets in data[:WARM_SCANS]:
                tracker.update(t, OWN, dets)
            t_last, last = data[WARM_SCANS]
            n_tracks = len(tracker) if hasattr(tracker, "__len__") else len(
                getattr(tracker, "tracks", getattr(tracker, "_tracks", [])))
            times = timed_updates(tracker, t_last, last, args.seconds)
            rows[f"{case}: {name}"] = {
                "case": case, "tracker": name, "median_ms": statistics.median(times) * 1e3,
                "p90_ms": float(np.percentile(times, 90)) * 1e3, "runs": len(times),
                "tracks_before": n_tracks}
    print(f"tracker update, {N_TRACKS} boats + {N_CLUTTER} more detections, after "
          f"{WARM_SCANS} scans; {cpu_model()}, core {core}")
    print(f"{'case':<11}{'tracker':<26}{'median ms':>11}{'p90 ms':>9}{'tracks':>8}"
          f"{'x kalman cv':>12}")
    for r in rows.values():
        ref = rows[f"{r['case']}: kalman cv"]["median_ms"]
        print(f"{r['case']:<11}{r['tracker']:<26}{r['median_ms']:>11.2f}{r['p90_ms']:>9.2f}"
              f"{r['tracks_before']:>8}{r['median_ms'] / ref:>12.1f}")
    for name in ("kalman cv", "kalman imm (default)"):
        ms = rows[f"fragments: {name}"]["median_ms"]
        print(f"goal (200 tracks, 300 detections): under 2 ms -> {name}: "
              f"{'met' if ms < 2.0 else 'NOT met'} ({ms:.2f} ms)")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tracker.json").write_text(json.dumps(
        {"cpu": cpu_model(), "core": core, "rows": rows}, indent=1))
    return 0


def timed_updates(tracker: Any, t_ns: int, dets: list[GeoDetection], seconds: float
                  ) -> list[float]:
    """Wall times of the same update from the same state (a fresh copy each, untimed)."""
    import copy
    import time

    times: list[float] = []
    end = time.perf_counter() + seconds
    while len(times) < 5 or time.perf_counter() < end:
        fresh = copy.deepcopy(tracker)
        t0 = time.perf_counter()
        fresh.update(t_ns, OWN, dets)
        times.append(time.perf_counter() - t0)
    return times


if __name__ == "__main__":
    raise SystemExit(main())
