"""The simulated camera's sensor model: area-sampled small targets, and a stereo pair
rendered with the daylight noise floor whose depth error grows with range squared."""

from __future__ import annotations

import cv2
import numpy as np

from edge.perception.stereo import StereoMatcher
from simulators.camera_lens import Intrinsics
from simulators.camera_render import render_view
from simulators.runner import parse_scenario
from simulators.world import World

T0 = 1_700_000_000_000_000_000
K = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
CAM = np.array([0.0, 0.0, -3.0])  # 3 m above the sea, looking north, level
LEVEL = np.eye(3)  # camera FRD = NED


def world(targets: list[dict]) -> World:
    return World(parse_scenario({"origin": {"lat": 63.44, "lon": 10.4}, "targets": targets}),
                 T0)


def test_a_one_metre_buoy_at_250_m_covers_its_true_projected_area() -> None:
    w = world([{"id": "b", "class": "buoy", "position": {"north": 250.0, "east": 0.0},
                "size": {"length": 1.0, "width": 1.0, "height": 1.0}}])
    view = render_view(w, T0, CAM, LEVEL, K)
    assert view.coverage is not None
    near = 249.5  # the buoy's box face towards us
    true_area = (K.fx * 1.0 / near) * (K.fy * 1.0 / near)  # 4.0 px: 2 x 2
    area = float(view.coverage.sum())
    assert abs(area - true_area) < 0.15 * true_area, area
    assert 0 < view.coverage[view.coverage > 0].min() < 0.9  # edges cover part of a pixel
    # the picture carries it: the buoy's orange lifts the red channel by its coverage
    ys, xs = np.nonzero(view.coverage > 0)
    box = view.image[ys.min() - 2:ys.max() + 3, xs.min() - 2:xs.max() + 3, 2].astype(float)
    assert box.max() > 120


def stereo_depth_errors(ranges: list[float], baseline: float, frames: int
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Per range: the spread (m, half the 16-84 % interval) of the per-pixel stereo depth
    error over a boat's hull seen broadside, pooled over frames whose edges fall at new
    sub-pixel phases, each with its own sensor noise."""
    matcher = StereoMatcher("balanced", focal_px=K.fx, baseline_m=baseline)
    spread = []
    for z in ranges:
        err = []
        for i in range(frames):
            east = -1.5 + 3.0 * i / frames
            w = world([{"id": "m", "class": "motor_boat", "course_deg": 90.0,
                        "position": {"north": z + 1.5, "east": east}}])
            left = render_view(w, T0, CAM, LEVEL, K, seed=(i, 0))
            right = render_view(w, T0, CAM + [0.0, baseline, 0.0], LEVEL, K, seed=(i, 1))
            res = matcher.compute(left.image, right.image)
            assert res.depth is not None
            on = (left.mask == 0) & res.valid & np.isfinite(left.depth)
            err.append(res.depth[on] - left.depth[on])
        lo, hi = np.percentile(np.concatenate(err), [16, 84])
        spread.append(float(hi - lo) / 2)
    return np.asarray(ranges), np.asarray(spread)


def test_stereo_depth_error_on_rendered_pairs_grows_with_range_squared() -> None:
    baseline = 0.3
    z, rms = stereo_depth_errors([12.0, 20.0, 32.0, 50.0], baseline, frames=3)
    slope, _ = np.polyfit(np.log(z), np.log(rms), 1)
    assert 1.5 <= slope <= 2.5, (slope, rms)
    sigma_d = rms * K.fx * baseline / z ** 2  # sigma_Z = Z^2 sigma_d / (f B)
    assert 0.05 < float(np.median(sigma_d)) < 2.0, sigma_d


def test_a_small_targets_edges_are_area_sampled_and_nothing_around_it_changes() -> None:
    """Area sampling touches only the pixels a target's edge crosses: their coverage is what
    a render at twice the resolution gives, and the sea and sky beyond them are the very
    pixels of the same view without the target (no box of averaged sea around it)."""
    boat = [{"id": "s", "class": "sailing_boat", "course_deg": 45.0,
             "position": {"north": 70.0, "east": 0.0}}]
    view = render_view(world(boat), T0, CAM, LEVEL, K, seed=(1, 2))
    empty = render_view(world([]), T0, CAM, LEVEL, K, seed=(1, 2))
    assert view.coverage is not None
    ys, xs = np.nonzero(view.coverage > 0)
    assert 48 < max(np.ptp(ys), np.ptp(xs)) <= 160  # area-sampled at 2 x 2
    k2 = Intrinsics(2 * K.fx, 2 * K.fy, (K.cx + 0.5) * 2 - 0.5, (K.cy + 0.5) * 2 - 0.5,
                    2 * K.width, 2 * K.height)
    fine = render_view(world(boat), T0, CAM, LEVEL, k2).mask >= 0
    truth = fine.reshape(K.height, 2, K.width, 2).mean(axis=(1, 3))
    assert np.abs(view.coverage - truth).max() < 1e-6
    assert ((truth > 0) & (truth < 1)).sum() > 50  # plenty of mixed pixels were found
    near = cv2.dilate((truth > 0).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    diff = np.abs(view.image.astype(int) - empty.image.astype(int)).max(axis=2)
    assert diff[~near].max() <= 2, int((diff[~near] > 2).sum())
