"""Benchmark: the LiDAR pipeline per stage on harbour frames (64 and 128 x 1024), against the same
pipeline built from Open3D (voxel grid + statistical outlier removal) and scikit-learn
DBSCAN, in the same run, on one core.

The frames are real packets: the simulated Ouster OS1-64 1024x10 of the harbour scenario
renders them and the Ouster driver's decoder decodes them, so the clouds are what the boat
would see. Stages (ours): filter (range, hull, water, spray), voxel 0.2 m, SOR (k = 1.5),
clustering (each method), detections (box fit), features (the 19 of paper 001, with and
without Moran/Geary) and classification (the shipped Random Forest, ONNX); then the range
image path (``ClusterConfig.method = "range_image"``): the image build, its clustering, the
detections of its raw-point clusters and the whole pipeline with it. Peer: Open3D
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
from edge.config import ClusterConfig, LidarPerceptionConfig, Mount, VesselConfig  # noqa: E402
from edge.messages import PointCloud  # noqa: E402
from edge.perception.classifier import ClusterClassifier  # noqa: E402
from edge.perception.clustering import cluster, range_image_labels  # noqa: E402
from edge.perception.features import batch_features  # noqa: E402
from edge.perception.lidar_pipeline import (  # noqa: E402
    FIT_POINTS,
    detect_obstacles,
    detections_from,
    merge_to_body,
    obstacle_mask,
    segment,
)
from edge.perception.range_image import RangeImager  # noqa: E402
from edge.perception.sor import sor_mask  # noqa: E402
from edge.perception.voxel import voxel_downsample  # noqa: E402
from edge.plugins import build_registry  # noqa: E402
from edge.strategy import StageClock  # noqa: E402
from simulators.ouster_http import metadata_document  # noqa: E402
from simulators.runner import Simulation, load_scenario  # noqa: E402

VESSEL = VesselConfig(hull_box={"min": (-6.0, -2.0, -4.0), "max": (3.0, 2.0, 0.5)})
BASE = LidarPerceptionConfig(min_range_m=3.0, max_range_m=200.0)


def harbour_clouds(n: int, scenario: str = "harbour_ouster"
                   ) -> tuple[list[PointCloud], dict[str, Mount]]:
    """``n`` sensor-frame clouds of a harbour scenario's Ouster (the OS1-64 harbour, or
    ``harbour_dense``'s OS1-128), decoded by the driver, and the mounts that take them to
    the body frame."""
    registry = build_registry(load_entry_points=False)
    sim = Simulation(load_scenario(scenario), registry.simulators, speed=0)
    dev = next(d for d in sim.devices if d.spec.sim == "ouster")
    snap = dev.snapshot()
    doc = metadata_document(dev.model, snap.params, snap.init_id, dev.prod_sn, dev.firmware)
    decoder = OusterDecoder("lidar_bow", parse_metadata(doc), OusterOptions(max_range_m=200.0,
                                                                             sensor_host="sim"))
    clouds: list[PointCloud] = []
    k = dev.first_frame(snap)
    while len(clouds) < n:
        f = dev.render_frame(k, snap)
        for p, t in zip(f.packets, f.ready_ns, strict=True):
            clouds.extend(c for c in decoder.feed("lidar", bytes(p), int(t)) if c.complete)
        k += 3  # frames 0.3 s apart: different views
    return clouds[:n], {"lidar_bow": dev.spec.mount}


def harbour_frames(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` body-frame clouds of the OS1-64 harbour scenario, decoded by the driver."""
    clouds, mounts = harbour_clouds(n)
    return [merge_to_body([c], mounts) for c in clouds]


def recorded_clouds() -> list[PointCloud]:
    """The real OS-2-128 capture (one frame, ~120k points, sensor frame), a dense workload."""
    from bench.common import find_data
    from drivers.ouster.driver import replay_pcap

    data = find_data("ouster")
    clouds = list(replay_pcap(data / "OS-2-128-U1_v2.3.0_1024x10.pcap",
                              data / "OS-2-128-U1_v2.3.0_1024x10.json"))
    return clouds[:1]


def recorded_frame() -> list[tuple[np.ndarray, np.ndarray]]:
    """The real OS-2-128 capture in the body frame (its mount: none)."""
    return [merge_to_body([c], {}) for c in recorded_clouds()]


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


WHOLE = "ours: whole pipeline (grid, default RF)"
WHOLE_IMAGE = "ours: whole pipeline (range image, default RF)"
PEER = "peer whole: filters + Open3D voxel/SOR + DBSCAN"


def run_workload(clouds: list[PointCloud], mounts: dict[str, Mount], seconds: float,
                 rf: ClusterClassifier) -> dict[str, dict[str, float]]:
    res: dict[str, dict[str, float]] = {}
    frames = [merge_to_body([c], mounts) for c in clouds]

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
    case(WHOLE, lambda f: detections_from(segment(f[0], f[1], full, VESSEL, None,
                                                  StageClock()), 0, "l", classifier=rf),
         frames)
    run_range_image(clouds, mounts, frames, seconds, rf, case)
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

    case(PEER, peer, frames)
    return res


def run_range_image(clouds: list[PointCloud], mounts: dict[str, Mount],
                    frames: list[tuple[np.ndarray, np.ndarray]], seconds: float,
                    rf: ClusterClassifier, case) -> None:
    """The range-image path's stages: the image of each sensor-frame cloud, the clustering
    on it (the filters' mask applied in the image), the detections of its raw-point
    clusters, and the whole pipeline with it (the image, the move to the body frame, the
    filters, the clusters, box fit, features and RF)."""
    image_cfg = BASE.model_copy(update={"cluster": ClusterConfig(method="range_image",
                                                                 min_points=8)})
    imager = RangeImager()
    images = [imager.build(c.xyz, c.channel, c.return_id) for c in clouds]
    if any(im is None for im in images):
        print("  range image skipped: no column count fits")
        return
    keeps = [obstacle_mask(x, i, BASE, VESSEL, None) for x, i in frames]
    items = list(zip(clouds, frames, images, keeps, strict=True))
    case("ours: range image build", lambda it: imager.build(it[0].xyz, it[0].channel,
                                                             it[0].return_id), items)
    case("ours: cluster range_image (filters' mask)",
         lambda it: range_image_labels(it[2], image_cfg.cluster, it[3]), items)
    segs = [segment(f[0], f[1], image_cfg, VESSEL, None, StageClock(), keep=k, image=im)
            for _, f, im, k in items]
    print(f"  range image: {np.median([len(s) for s in segs]):.0f} clusters per frame, "
          f"{np.median([sum(c.n_points for c in s) for s in segs]):.0f} raw points in them")
    case("ours: detections, range image (box fit)",
         lambda sg: detections_from(sg, 0, "l", fit_points=FIT_POINTS), segs)
    case("ours: RF classification, range image clusters", rf.predict,
         [sg for sg in segs if sg] or [[]])
    def whole(c: PointCloud) -> None:
        image = imager.build(c.xyz, c.channel, c.return_id)
        xyz, inten = merge_to_body([c], mounts)
        detect_obstacles(xyz, inten, 0, "l", image_cfg, VESSEL, None, StageClock(),
                         classifier=rf, image=image)

    case(WHOLE_IMAGE, whole, clouds)


def run(n_frames: int, seconds: float) -> dict[str, object]:
    rf = ClusterClassifier()
    print("workload: simulated OS1-64 1024x10, harbour scenario")
    clouds, mounts = harbour_clouds(n_frames)
    out = {"harbour_os1_64": run_workload(clouds, mounts, seconds, rf)}
    print("workload: simulated OS1-128 1024x10, harbour_dense scenario (quays, cranes, "
          "pontoons, moored boats, a ship alongside)")
    clouds, mounts = harbour_clouds(max(2, n_frames // 2), "harbour_dense")
    out["harbour_dense_os1_128"] = run_workload(clouds, mounts, seconds, rf)
    print("workload: recorded OS-2-128 frame (ouster-sdk sample, dense land scene)")
    out["recorded_os2_128"] = run_workload(recorded_clouds(), {}, seconds, rf)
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
        ours = res[WHOLE]["median_ms"]
        image = res.get(WHOLE_IMAGE, {}).get("median_ms")
        peer = res.get(PEER, {}).get("median_ms")
        line = f"{workload}: whole pipeline {ours:.2f} ms median"
        if image:
            line += f", with the range image {image:.2f} ms"
        if peer:
            line += f"; peer {peer:.2f} ms (peer/ours {peer / ours:.2f}x"
            line += f", peer/range image {peer / image:.2f}x" if image else ""
            line += ", the peer without features/RF)"
        print(line)
    print("goals (issue 14): 128x1024 frame < 25 ms median with classification, >= 3x the "
          "peer; the sparse frame < 5 ms")
    report["machine"] = {"cpu": cpu_model(), "cores_visible": os.cpu_count(),
                         "pinned_core": core, "wall_s": round(time.time() - t0, 1)}
    out = REPO / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    (out / "lidar_pipeline.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out / 'lidar_pipeline.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
