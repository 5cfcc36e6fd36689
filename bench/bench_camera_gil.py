"""Does the camera worker's work leave the GIL to the tick? The camera worker is only worth a
thread if the shipped detector (onnxruntime) and SGBM (OpenCV) release the GIL while they run.

A worker thread runs one job in a loop for a few seconds while the main thread runs short
numpy calls (each needs the GIL between them); each thread's CPU time over the same window.
A job that holds the GIL starves the main thread (the control, ``sum(range(...))``, one C
call that never lets go); a job that releases it leaves the main thread as much CPU as it
gets itself. ``sum/wall`` above 1 says two cores ran at once (only on a box with a core free).

    .venv/bin/python bench/bench_camera_gil.py [--seconds 4]
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import cpu_model  # noqa: E402


def share(job: Callable[[], object], seconds: float) -> dict[str, float]:
    """Worker and main thread CPU seconds over ``seconds`` of wall time."""
    job()  # warm
    stop = threading.Event()
    got: dict[str, float] = {}

    def work() -> None:
        c0, n = time.thread_time(), 0
        while not stop.is_set():
            job()
            n += 1
        got["worker_cpu_s"], got["runs"] = time.thread_time() - c0, n

    w0 = time.perf_counter()
    thread = threading.Thread(target=work, name="bench-camera-gil")
    thread.start()
    c0 = time.thread_time()
    a = np.random.default_rng(1).random(20000)
    while time.perf_counter() - w0 < seconds:
        for _ in range(50):
            a = np.sort(a) * 1.0000001
    got["main_cpu_s"] = time.thread_time() - c0
    stop.set()
    thread.join()
    got["wall_s"] = time.perf_counter() - w0
    return got


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    args = ap.parse_args()
    import cv2

    from plugins.detectors.onnx_detector import make_detector

    cv2.setNumThreads(1)  # SGBM's work on the worker's own thread
    det = make_detector({"providers": ["CPUExecutionProvider"]})
    img = (np.random.default_rng(0).random((480, 640, 3)) * 255).astype(np.uint8)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    right = np.roll(grey, 4, axis=1)
    sgbm = cv2.StereoSGBM_create(0, 64, 5)
    jobs: dict[str, Callable[[], object]] = {
        "control (holds the GIL)": lambda: sum(range(3_000_000)),
        "onnx detector 640x480": lambda: det.detect(img),
        "SGBM 640x480, 64 disp": lambda: sgbm.compute(grey, right),
    }
    print(f"{cpu_model()}; {args.seconds:g} s each")
    print(f"{'worker job':<26}{'runs':>6}{'worker cpu':>12}{'main cpu':>10}{'main/worker':>13}"
          f"{'sum/wall':>10}")
    for name, job in jobs.items():
        r = share(job, args.seconds)
        print(f"{name:<26}{int(r['runs']):>6d}{r['worker_cpu_s']:>11.2f}s{r['main_cpu_s']:>9.2f}s"
              f"{r['main_cpu_s'] / r['worker_cpu_s']:>13.2f}"
              f"{(r['worker_cpu_s'] + r['main_cpu_s']) / r['wall_s']:>10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
