"""Benchmark: paper 003's composite image on the harbour, and the parallax a plane leaves.

The built-in harbour has no thermal camera yet, so a plausible one is placed beside the bow
camera: the thermal simulator's default lens (640x512, fx 800: 44 deg across, the bow
camera's 500 px over 640 is 65 deg) at the bow camera's mount, 0.3 m to starboard
(``THERMAL_MOUNT``). The scene is the harbour one second in: the simulated XT32's
revolution (water returns and spray included), the bow camera's visual frame, the thermal
camera's radiometric frame, all of that instant.

Prints and writes (bench/out/composite.json):

- the registration error in reference pixels that the plane ``z = plane`` leaves on a
  thermal image of an object truly at 10, 50 and 200 m (``parallax_px``: the image centre),
  for planes at 10, 50 and 200 m, and where the LiDAR gives the depth (its error 5 cm);
- how far the builder's warp (the plane's map exact every 8 px, bilinear between, plus the
  inverse depth times its secant) is from the exact reprojection, for this rig and for a
  distorted thermal lens, also mounted 0.2 m ahead;
- the composite's build time at 640x480 on one pinned core with OpenCV on one thread: all
  channels with the raw cloud (its sea returns spread the depth-aware warp over the lower
  image) and with the obstacle points alone (what the water filter leaves, here taken by
  the simulator's labels), and each channel alone (only LiDAR, only thermal, only visual),
  wall and thread CPU time; the goal is under 5 ms.

Run: ``python bench/bench_composite.py [--seconds 3]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import cpu_model, measure, pin_one_core  # noqa: E402
from edge.config import Mount, read_yaml  # noqa: E402
from edge.messages import ImageFrame  # noqa: E402
from edge.perception.camera_model import CameraModel  # noqa: E402
from edge.perception.camera_rig import CameraRig, mono_rig  # noqa: E402
from edge.perception.composite import (  # noqa: E402
    CompositeBuilder,
    _rays,
    _to_pixels,
    parallax_px,
    reference_to_thermal,
)
from simulators.camera import THERMAL_DEFAULTS, CameraSim, CameraSimOptions  # noqa: E402
from simulators.clock import NS, SimClock  # noqa: E402
from simulators.device import SimDeviceSpec  # noqa: E402
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions  # noqa: E402
from simulators.runner import load_scenario, resolve_scenario  # noqa: E402
from simulators.world import World  # noqa: E402

THERMAL_OFFSET_M = 0.3  # to starboard of the bow camera
DEPTHS_M = (10.0, 50.0, 200.0)
LIDAR_DEPTH_ERROR_M = 0.05


def harbour_rigs() -> tuple[dict, CameraRig, CameraRig, Mount]:
    devices = {d["name"]: d for d in read_yaml(resolve_scenario("harbour"))["devices"]}
    cam = devices["camera_bow"]
    m = cam["mount"]
    visual_mount = Mount(**m)
    thermal_mount = Mount(**{**m, "y": m.get("y", 0.0) + THERMAL_OFFSET_M})
    w, h, f = cam["width"], cam["height"], float(cam["fx"])
    ref = mono_rig("camera_bow", visual_mount, CameraModel(
        [[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], np.zeros(5), w, h, "camera_bow"))
    tw, th, tf = THERMAL_DEFAULTS["width"], THERMAL_DEFAULTS["height"], THERMAL_DEFAULTS["fx"]
    ir = mono_rig("thermal_bow", thermal_mount, CameraModel(
        [[tf, 0, tw / 2], [0, tf, th / 2], [0, 0, 1]], np.zeros(5), int(tw), int(th),
        "thermal_bow"), kind="thermal")
    return devices, ref, ir, Mount(**devices["lidar_bow"]["mount"])


def parallax_table(ref: CameraRig, ir: CameraRig) -> list[dict]:
    rows = []
    for plane in DEPTHS_M:
        err = parallax_px(ref, ir, DEPTHS_M, plane)[:, 0]
        rows.append({"plane_m": plane, **{f"true_{z:g}m_px": round(float(e), 3)
                                          for z, e in zip(DEPTHS_M, err, strict=True)}})
    # depth-aware: the plane is the LiDAR's depth, off by its error
    aware = [float(parallax_px(ref, ir, z, z + LIDAR_DEPTH_ERROR_M)[0, 0]) for z in DEPTHS_M]
    rows.append({"plane_m": f"LiDAR depth +{LIDAR_DEPTH_ERROR_M} m",
                 **{f"true_{z:g}m_px": round(e, 4) for z, e in zip(DEPTHS_M, aware, strict=True)}})
    return rows


def warp_error(builder: CompositeBuilder, ref: CameraRig, ir: CameraRig) -> dict[str, float]:
    """Largest distance (thermal px) of the builder's warp (the plane's map on an 8 px grid,
    bilinear, plus the inverse depth times its secant) from the exact reprojection, over the
    reference pixels that land in the thermal image, for objects at several depths."""
    h, w = builder.size
    v, u = np.mgrid[0:h, 0:w]
    rays = _rays(ref.model, u.ravel().astype(np.float64), v.ravel().astype(np.float64))
    m, c = reference_to_thermal(ref, ir)
    out = {}
    for z in (5.0, 10.0, 20.0, 50.0, 200.0):
        approx = np.stack(builder._maps((m, c), np.full((h, w), z, np.float32)), -1)
        approx = approx.reshape(-1, 2)
        exact, seen = _to_pixels(m @ (rays * z) + c[:, None], ir.model, builder._th_radius)
        inside = seen & (exact[:, 0] >= 0) & (exact[:, 0] < ir.model.width - 1) & \
            (exact[:, 1] >= 0) & (exact[:, 1] < ir.model.height - 1)
        out[f"{z:g}m"] = float(np.max(np.hypot(*(approx[inside] - exact[inside]).T)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="timing per case")
    ap.add_argument("--out", default=str(REPO / "bench" / "out" / "composite.json"))
    args = ap.parse_args()
    devices, ref, ir, lidar_mount = harbour_rigs()
    scenario = load_scenario("harbour")
    clock = SimClock(1_750_000_000 * NS, speed=0)
    world = World(scenario, clock.start_ns)
    lidar = HesaiXt32Sim(SimDeviceSpec("lidar_bow", "hesai_xt32", lidar_mount, None,
                                       Xt32SimOptions(rpm=600)), world, clock)
    rev = 10  # one second in
    xyz, _, label = lidar.labelled_points(lidar.render_frame(rev))
    obstacles = xyz[label >= 0]  # what the water filter leaves (here by the sim's labels)
    t = lidar.rev_start_ns(rev)
    cam = devices["camera_bow"]
    vis_sim = CameraSim(SimDeviceSpec("camera_bow", "camera", ref.mount, None, CameraSimOptions(
        width=cam["width"], height=cam["height"], fx=cam["fx"], fy=cam["fy"])), world, clock)
    ir_sim = CameraSim(SimDeviceSpec("thermal_bow", "camera", ir.mount, None,
                                     CameraSimOptions(mode="thermal16")), world, clock)
    visual = ImageFrame("camera_bow", t, vis_sim.render(t)[0].image, "bgr8")
    thermal = ImageFrame("thermal_bow", t, ir_sim.render(t)[0].image, "mono16",
                         radiometric=(0.01, 0.0))

    table = parallax_table(ref, ir)
    print(f"parallax: thermal {THERMAL_OFFSET_M} m to starboard of the bow camera "
          f"(fx {ref.model.fx:g}), error in reference px at the image centre")
    print(f"{'plane':>22s} " + " ".join(f"{'true ' + format(z, 'g') + ' m':>10s}"
                                        for z in DEPTHS_M))
    for row in table:
        print(f"{str(row['plane_m']):>22s} " + " ".join(
            f"{row[f'true_{z:g}m_px']:10.3f}" for z in DEPTHS_M))

    core = pin_one_core()
    cv2.setNumThreads(1)  # OpenCV's own threads would share the one core
    builder = CompositeBuilder(ref, ir)
    # the harbour's rig, then the same with a barrel-distorted thermal lens, then that lens
    # also 0.2 m ahead of the bow camera (the warp is exactly linear in inverse depth only
    # for a sideways offset between undistorted cameras)
    barrel = CameraModel(ir.model.K, np.array([-0.1, 0.02, 0.0, 0.0, 0.0]), ir.model.width,
                         ir.model.height, "thermal_bow")
    ahead = Mount(**{**ir.mount.model_dump(), "x": ir.mount.x + 0.2})
    variants = {"harbour": ir, "barrel_lens": replace(ir, model=barrel),
                "barrel_lens_0.2m_ahead": replace(ir, model=barrel, mount=ahead)}
    map_err = {}
    print("warp vs exact reprojection, largest error (thermal px) by object depth:")
    for name, rig in variants.items():
        map_err[name] = warp_error(CompositeBuilder(ref, rig), ref, rig)
        print(f"  {name:24s} " + ", ".join(f"{k} {v:.3f}" for k, v in map_err[name].items()))
    cases = {
        "all": lambda: builder(visual, thermal=thermal, points_body=xyz, points_t_ns=t),
        "all_obstacles": lambda: builder(visual, thermal=thermal, points_body=obstacles,
                                         points_t_ns=t),
        "lidar_only": lambda: builder(None, points_body=xyz, points_t_ns=t, t_ns=t),
        "thermal_only": lambda: builder(None, thermal=thermal, t_ns=t),
        "visual_only": lambda: builder(visual),
    }
    comp = cases["all"]()
    timing = {}
    load = os.getloadavg()[0]
    print(f"composite {ref.model.width}x{ref.model.height}, {len(xyz)} LiDAR points, one core "
          f"({core}), {cpu_model()}, load average {load:.1f}; present {comp.present}")
    for name, fn in cases.items():
        cpu: list[float] = []

        def timed(fn=fn, cpu=cpu) -> None:
            c0 = time.thread_time()
            fn()
            cpu.append(time.thread_time() - c0)

        times = measure(timed, args.seconds)
        med, p95 = statistics.median(times) * 1e3, float(np.percentile(times, 95)) * 1e3
        cpu_med = statistics.median(cpu[1:]) * 1e3  # the warm-up call left out
        timing[name] = {"median_ms": round(med, 3), "p95_ms": round(p95, 3),
                        "min_ms": round(min(times) * 1e3, 3), "cpu_median_ms": round(cpu_med, 3),
                        "runs": len(times)}
        print(f"  {name:14s} median {med:6.2f} ms  p95 {p95:6.2f} ms  min {min(times) * 1e3:6.2f}"
              f" ms  CPU {cpu_med:6.2f} ms  ({len(times)} runs)")
    out = {"cpu": cpu_model(), "core": core, "thermal_offset_m": THERMAL_OFFSET_M,
           "reference": {"width": ref.model.width, "height": ref.model.height,
                         "fx": ref.model.fx},
           "thermal": {"width": ir.model.width, "height": ir.model.height, "fx": ir.model.fx},
           "warp_kernel_px": builder.warp_kernel_px, "kernel_px": builder.kernel_px,
           "parallax": table, "warp_max_error_px": map_err, "lidar_points": len(xyz), "obstacle_points": len(obstacles),
           "timing": timing, "goal_ms": 5.0, "load_average": load, "notes": comp.notes}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
