"""Benchmark: the LiDAR pipeline per stage on a 64 x 1024 harbour frame, against the same
pipeline built from Open3D (voxel grid + statistical outlier removal) and scikit-learn
DBSCAN, in the same run, on one core.

The frames are real packets: the simulated Ouster OS1-64 1024x10 of the harbour scenario
renders them and the Ouster driver's decoder decodes them, so the clouds are what the boat
would see. Stages (ours): filter (range, hull, water, spray), voxel 0.2 m, SOR (k = 1.5),
clustering (each method), detections (box fit), features (the 19 of paper 001, with and
without Moran/Geary) and classification (the shipped Random Forest, ONNX). Peer: Open3D
``voxel_down_sample`` + ``remove_statistical_outlier`` and scikit-learn ``DBSCAN``.

Writes bench/out/lidar_pipeline.json. Run: ``python bench/bench_lidar_pipeline.py``
(``make bench`` installs the bench extra: Open3D).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from bench.common import cpu_model, measure, pin_one_core  # noqa: E402
from drivers.ouster.driver import OusterDecoder, OusterOptions  # noqa: E402
from drivers.ouster.metadata import parse_metadata  # noqa: E402
from edge.config import ClusterConfig, LidarPerceptionConfig, VesselConfig  # noqa: E402
from edge.perception.classifier import ClusterClassifier  # noqa: E402
from edge.perception.clustering import cluster  # noqa: E402
from edge.perception.features import batch_features  # noqa: E402
from edge.perception.lidar_pipeline import (  # noqa: E402
    detections_from,
    merge_to_body,
    segment,
)
from edge.perception.sor import sor_mask  # noqa: E402
from edge.perception.voxel import voxel_downsample  # noqa: E402
from edge.plugins import build_registry  # noqa: E402
from edge.strategy import StageClock  # noqa: E402
from simulators.ouster_http import metadata_document  # noqa: E402
from simulators.runner import Simulation, load_scenario  # noqa: E402

VESSEL = VesselConfig(hull_box={"min": (-6.0, -2.0, -4.0), "max": (3.0, 2.0, 0.5)})
BASE = LidarPerceptionConfig(min_range_m=3.0, max_range_m=200.0)


def harbour_frames(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` body-frame clouds of the OS1-64 harbour scenario, decoded by the driver."""
    registry = build_registry(load_entry_points=False)
    sim = Simulation(load_scenario("harbour_ouster"), registry.simulators, speed=0)
    dev = next(d for d in sim.devices if d.spec.sim == "ouster")
    snap = dev.snapshot()
    doc = metadata_document(dev.model, snap.params, snap.init_id, dev.prod_sn, dev.firmware)
    decoder = OusterDecoder("lidar_bow", parse_metadata(doc), OusterOptions(max_range_m=200.0,
                                                                             sensor_host="sim"))
    frames = []
    k = dev.first_frame(snap)
    while len(frames) < n:
        f = dev.render_frame(k, snap)
        for p, t in zip(f.packets, f.ready_ns, strict=True):
            for cloud in decoder.feed("lidar", bytes(p), int(t)):
                if cloud.complete:
                    frames.append(merge_to_body([cloud], {"lidar_bow": dev.spec.mount}))
        k += 3  # frames 0.3 s apart: different views
    return frames[:n]


def recorded_frame() -> list[tuple[np.ndarray, np.ndarray]]:
    """The real OS-2-128 capture (one frame, ~120k points), for a dense workload."""
    from bench.common import find_data
    from drivers.ouster.driver import replay_pcap

    data = find_data("ouster")
    clouds = list(replay_pcap(data / "OS-2-128-U1_v2.3.0_1024x10.pcap",
                              data / "OS-2-128-U1_v2.3.0_1024x10.json"))
    return [merge_to_body([c], {}) for c in clouds[:1]]


def stats(times: list[float]) -> dict[str, float]:
    return {"median_ms": statistics.median(times) * 1e3,
            "p90_ms": float(np.percentile(times, 90)) * 1e3, "runs": len(times)}


def cycling(items: list):
    """A function returning the next item each call, round robin."""
    state = {"i": -1}

    def nxt():
        state["i"] = (state["i"] + 1) % len(items)
        return items[state["i"]]

    return nxt


def run_workload(frames: list[tuple[np.ndarray, np.ndarray]], seconds: float,
                 rf: ClusterClassifier) -> dict[str, dict[str, float]]:
    res: dict[str, dict[str, float]] = {}

    def case(name: str, fn, items: list) -> None:
        nxt = cycling(items)
        res[name] = stats(measure(lambda: fn(nxt()), seconds, min_runs=3 * len(items)))
        print(f"  {name:48s} {res[name]['median_ms']:9.3f} ms", flush=True)

    # what the filters keep (range, hull, water, spray), as the input of the later stages
    grid_all = BASE.model_copy(update={"voxel_m": 0.0,
                                       "cluster": ClusterConfig(method="grid", min_points=1)})
    pre = []
    for xyz, inten in frames:
        cl = segment(xyz, inten, grid_all, VESSEL, None, StageClock())
        pre.append((np.concatenate([c.xyz for c in cl]), np.concatenate([c.intensity for c in cl]))
                   if cl else (np.empty((0, 3), np.float32), np.empty(0, np.float32)))
    vox = [voxel_downsample(x, i, 0.2) for x, i in pre]
    print(f"  points: raw {int(np.median([len(f[0]) for f in frames]))}, after filters "
          f"{int(np.median([len(p[0]) for p in pre]))}, voxels "
          f"{int(np.median([len(v.xyz) for v in vox]))}")

    full = BASE.model_copy(update={"cluster": ClusterConfig(method="grid", min_points=8)})
    case("ours: filters (range, hull, water, spray)",
         lambda f: segment(f[0], f[1], grid_all.model_copy(update={"voxel_m": 0.0}), VESSEL,
                           None, StageClock()), frames)
    case("ours: voxel 0.2 m", lambda p: voxel_downsample(p[0], p[1], 0.2), pre)
    case("ours: SOR (k=20, 1.5 std)", lambda v: sor_mask(v.xyz, 20, 1.5), vox)
    for method in ("grid", "voxel_cc", "pca_kmeans", "dbscan"):
        cc = ClusterConfig(method=method, min_points=8, min_cluster_points=8)
        case(f"ours: cluster {method}", lambda v, cc=cc: cluster(v.xyz, cc, v.count), vox)
    clusters = [segment(x, i, full, VESSEL, None, StageClock()) for x, i in frames]
    flat = [c for cl in clusters for c in cl]
    if flat:
        n = len(flat)
        for spatial in (False, True):
            name = f"ours: features per cluster ({'with' if spatial else 'no'} Moran/Geary)"
            t = measure(lambda s=spatial: batch_features([(c.xyz, c.intensity) for c in flat],
                                                          spatial=s), seconds)
            res[name] = stats([x / n for x in t])
            print(f"  {name:48s} {res[name]['median_ms']:9.3f} ms")
        case("ours: RF classification of a frame's clusters", rf.predict,
             [cl for cl in clusters if cl])
    case("ours: whole pipeline (grid, 19 features, RF)",
         lambda f: detections_from(segment(f[0], f[1], full, VESSEL, None, StageClock()), 0,
                                   "l", classifier=rf), frames)
    try:
        import open3d as o3d
        from sklearn.cluster import DBSCAN
    except ImportError as err:
        print(f"  peer skipped: {err}")
        return res
    db = DBSCAN(eps=1.0, min_samples=5)

    def o3d_vox_sor(x: np.ndarray) -> np.ndarray:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x.astype(np.float64)))
        kept, _ = pc.voxel_down_sample(0.2).remove_statistical_outlier(nb_neighbors=20,
                                                                        std_ratio=1.5)
        return np.asarray(kept.points)

    case("open3d: voxel 0.2 m + SOR", lambda p: o3d_vox_sor(p[0]), pre)
    case("sklearn: DBSCAN (eps 1 m, 5) on the voxels", lambda v: db.fit_predict(v.xyz), vox)

    def peer(f) -> None:
        cl = segment(f[0], f[1], grid_all, VESSEL, None, StageClock())  # the same filters
        if cl:
            kept = o3d_vox_sor(np.concatenate([c.xyz for c in cl]))
            if len(kept) >= 5:
                db.fit_predict(kept)

    case("peer whole: filters + Open3D voxel/SOR + DBSCAN", peer, frames)
    return res


def run(n_frames: int, seconds: float) -> dict[str, object]:
    rf = ClusterClassifier()
    print("workload: simulated OS1-64 1024x10, harbour scenario")
    harbour = harbour_frames(n_frames)
    out = {"harbour_os1_64": run_workload(harbour, seconds, rf)}
    print("workload: recorded OS-2-128 frame (ouster-sdk sample, dense land scene)")
    out["recorded_os2_128"] = run_workload(recorded_frame(), seconds, rf)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=1.0, help="time per case")
    args = ap.parse_args()
    core = pin_one_core()
    t0 = time.time()
    report: dict[str, object] = {"results": run(args.frames, args.seconds)}
    for workload, res in report["results"].items():  # type: ignore[union-attr]
        ours = res["ours: whole pipeline (grid, 19 features, RF)"]["median_ms"]
        peer = res.get("peer whole: filters + Open3D voxel/SOR + DBSCAN", {}).get("median_ms")
        line = f"{workload}: whole pipeline {ours:.2f} ms median"
        if peer:
            line += f"; peer {peer:.2f} ms (peer/ours {peer / ours:.2f}x, without features/RF)"
        print(line)
    print("goal: whole pipeline < 10 ms median (paper 001: 9-12 ms with features + RF)")
    report["machine"] = {"cpu": cpu_model(), "cores_visible": os.cpu_count(),
                         "pinned_core": core, "wall_s": round(time.time() - t0, 1)}
    out = REPO / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    (out / "lidar_pipeline.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out / 'lidar_pipeline.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
