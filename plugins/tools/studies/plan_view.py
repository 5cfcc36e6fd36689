"""Plan views of the clusters the LiDAR pipeline finds on the real recordings.

Every Ouster capture in ``tests/data/ouster`` (with its metadata JSON) and the Hesai XT32
dual-return capture (with its ``PandarXT32.csv`` calibration) is replayed through its
driver, put in the body frame with the sensor 2 m above the waterline (``MOUNT``: the
recordings are from land, and their mounts are unknown), and run through ``segment`` and
``detections_from`` with the shipped classifier and the default ``LidarPerceptionConfig``.
One PNG per recording (its first complete frame, else its first frame): points grey,
clusters coloured, each detection's oriented box and class label; the view is the body
frame from above, forward up and starboard right. A simulated harbour frame is drawn the
same way with the truth target centres marked. ``plan_view.json`` sums it up.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from edge.config import LidarPerceptionConfig, Mount, VesselConfig
from edge.messages import Detection, PointCloud
from edge.perception.cluster import Cluster
from edge.perception.lidar_pipeline import detections_from, merge_to_body, segment
from edge.strategy import StageClock

DATA = Path(__file__).resolve().parents[3] / "tests" / "data"  # the recordings the repo carries
MOUNT = Mount(z=-2.0)
OUSTER = (("OS-1-64_1024x10_fw20.pcap", "OS-1-64_sensor_config_reduced.json"),
          ("OS-1-32-G_v2.1.1_1024x10.pcap", "OS-1-32-G_v2.1.1_1024x10.json"),
          ("OS-2-128-U1_v2.3.0_1024x10.pcap", "OS-2-128-U1_v2.3.0_1024x10.json"),
          ("shot_limiting_test.pcap", "shot_limiting_test.json"))
LABELS = 25  # class labels drawn for this many of the largest clusters
HESAI = ("nebula_xt32_dual/xt32_dual_4scans.pcap", "nebula_xt32_dual/PandarXT32.csv")


def recordings(data: Path = DATA) -> list[tuple[str, Path, Path]]:
    """(name, pcap, metadata or calibration) of every recording present."""
    out = [(p.split("_")[0], data / "ouster" / p, data / "ouster" / j) for p, j in OUSTER]
    out.append(("xt32_dual", data / "hesai" / HESAI[0], data / "hesai" / HESAI[1]))
    return [r for r in out if r[1].exists() and r[2].exists()]


def replay(pcap: Path, meta: Path) -> Iterator[PointCloud]:
    """The recording's frames through its own driver (partial frames included)."""
    if meta.suffix == ".csv":
        from drivers.hesai_xt32 import Xt32Options, replay_pcap

        yield from replay_pcap(pcap, Xt32Options(calibration=str(meta)), include_partial=True)
    else:
        from drivers.ouster.driver import replay_pcap as ouster_replay

        yield from ouster_replay(pcap, meta, include_partial=True)


def plan_png(path: Path, title: str, xyz: np.ndarray, clusters: list[Cluster],
             dets: list[Detection], truth: np.ndarray | None = None,
             truth_ids: list[str] | None = None) -> None:
    """Body frame from above: y (starboard) to the right, x (forward) up."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 9))
    step = max(1, len(xyz) // 60000)
    ax.scatter(xyz[::step, 1], xyz[::step, 0], s=0.3, c="0.65", lw=0, label="points")
    cmap = plt.get_cmap("tab20")
    labelled = set(np.argsort([-d.n_points for d in dets])[:LABELS].tolist())
    for i, (c, d) in enumerate(zip(clusters, dets, strict=True)):
        col = cmap(i % 20)
        ax.scatter(c.xyz[:, 1], c.xyz[:, 0], s=1.5, color=col, lw=0)
        L, W = float(d.extent[0]), float(d.extent[1])
        a = float(d.orientation_rad)
        u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
        corners = np.array([d.position[:2] + sx * L / 2 * u + sy * W / 2 * v
                            for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1), (1, 1))])
        ax.plot(corners[:, 1], corners[:, 0], color=col, lw=1.2)
        if i in labelled:
            ax.annotate(f"{d.class_name} {d.class_prob:.2f}", (d.position[1], d.position[0]),
                        xytext=(4, 4), textcoords="offset points", fontsize=7, color=col)
    if truth is not None:
        ax.scatter(truth[:, 1], truth[:, 0], marker="x", s=60, c="k", label="truth centre")
        for tid, t in zip(truth_ids or [], truth, strict=False):
            ax.annotate(tid, (t[1], t[0]), xytext=(4, -10), textcoords="offset points",
                        fontsize=7)
    ax.scatter([0], [0], marker="^", s=80, c="r", label="own vessel")
    ax.set_aspect("equal")
    ax.set_xlabel("starboard y (m)")
    ax.set_ylabel("forward x (m)")
    ax.set_title(f"{title}: {len(dets)} clusters"
                 + (f" (the {LABELS} largest labelled)" if len(dets) > LABELS else ""))
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], ls="", marker=".", color="0.65", label="points"),
               Line2D([], [], color="C0", label="cluster box, class, probability"),
               Line2D([], [], ls="", marker="^", color="r", label="own vessel")]
    if truth is not None:
        handles.append(Line2D([], [], ls="", marker="x", color="k", label="truth centre"))
    ax.legend(handles=handles, loc="lower right", fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def detect(xyz: np.ndarray, inten: np.ndarray, t_ns: int, sensor: str, classifier: Any,
           cfg: LidarPerceptionConfig) -> tuple[list[Cluster], list[Detection]]:
    """``segment`` then ``detections_from``, one detection per cluster (no extent limit, so
    the two lists stay in step)."""
    clusters = segment(xyz, inten, cfg, VesselConfig(), None, StageClock())
    return clusters, detections_from(clusters, t_ns, sensor, classifier)


def run_recording(name: str, pcap: Path, meta: Path, out: Path, classifier: Any,
                  cfg: LidarPerceptionConfig) -> dict[str, Any]:
    frames = list(replay(pcap, meta))
    summary: dict[str, Any] = {"name": name, "pcap": str(pcap), "meta": str(meta),
                               "frames": [], "png": None}
    if not frames:
        return summary
    shown = next((f for f in frames if f.complete), frames[0])
    for f in frames:
        xyz, inten = merge_to_body([f], {f.sensor: MOUNT})
        clusters, dets = detect(xyz, inten, f.stamp_ns, f.sensor, classifier, cfg)
        summary["frames"].append({
            "frame_id": f.frame_id, "complete": f.complete, "points": len(f.xyz),
            "clusters": len(dets), "classes": sorted({d.class_name for d in dets})})
        if f is shown:
            png = out / f"plan_{name}.png"
            plan_png(png, f"{name} frame {f.frame_id}", xyz, clusters, dets)
            summary["png"] = str(png)
            summary["shown"] = [{"class": d.class_name, "prob": round(d.class_prob, 3),
                                 "x": round(float(d.position[0]), 2),
                                 "y": round(float(d.position[1]), 2),
                                 "n_points": d.n_points} for d in dets]
    return summary


def simulated(out: Path, classifier: Any, cfg: LidarPerceptionConfig) -> dict[str, Any]:
    """The harbour scenario's bow XT32, one revolution, with the truth centres marked."""
    from plugins.tools.studies.clustering import SCENARIOS, render_xt32

    xyz, inten, _, centres, world = render_xt32(SCENARIOS[0], 0)
    clusters, dets = detect(xyz, inten, 0, "sim", classifier, cfg)
    png = out / "plan_sim_harbour.png"
    plan_png(png, "simulated harbour (XT32)", xyz, clusters, dets, centres,
             [t.id for t in world.targets])
    return {"name": "sim_harbour", "png": str(png), "clusters": len(dets),
            "classes": [d.class_name for d in dets]}


def main(args: argparse.Namespace) -> int:
    """``edge bench plan-view``: plan_<name>.png per recording and plan_view.json."""
    from edge.perception.classifier import ClusterClassifier

    out = Path(getattr(args, "out", None) or "bench/out")
    out.mkdir(parents=True, exist_ok=True)
    data = Path(getattr(args, "data", None) or DATA)
    classifier = ClusterClassifier()
    cfg = LidarPerceptionConfig()
    results = []
    for name, pcap, meta in recordings(data):
        r = run_recording(name, pcap, meta, out, classifier, cfg)
        n = [fr["clusters"] for fr in r["frames"]]
        print(f"plan-view: {name}: {len(r['frames'])} frames, clusters per frame {n} -> "
              f"{r['png']}", flush=True)
        results.append(r)
    sim = simulated(out, classifier, cfg)
    print(f"plan-view: simulated harbour: {sim['clusters']} clusters -> {sim['png']}")
    doc = {"mount": MOUNT.model_dump(), "config": cfg.model_dump(), "recordings": results,
           "simulated": sim}
    (out / "plan_view.json").write_text(json.dumps(doc, indent=2, default=str))
    return 0
