"""The simulated camera's renders against the pinhole model and the scenario's geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.config import Mount
from simulators.camera import CameraSim, CameraSimOptions
from simulators.clock import SimClock
from simulators.device import SimDeviceSpec
from simulators.runner import parse_scenario
from simulators.world import World

START = 1_700_000_000 * 1_000_000_000


def make_sim(yaw: float = 0.0, **opts: object) -> CameraSim:
    scen = parse_scenario({"origin": {"lat": 54.0, "lon": 10.0}, "targets": [
        {"id": "q", "class": "quay", "position": {"north": 30.0, "east": 0.0},
         "size": {"length": 6.0, "width": 4.0, "height": 3.0}}]})
    clock = SimClock(START, speed=0)
    spec = SimDeviceSpec("cam", "camera", Mount(z=-2.5, yaw=yaw), None,
                         CameraSimOptions(width=320, height=240, fx=300, fy=300, **opts))
    return CameraSim(spec, World(scen, START), clock)


def test_projected_centre_and_depth_follow_the_pinhole_model() -> None:
    yaw = 10.0
    view = make_sim(yaw).render(START)[0]
    ys, xs = np.nonzero(view.mask == 0)
    assert len(xs) > 100
    # near face: north 27, east -2..2, from d = -3 (top) to the waterline; camera at d = -2.5
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    fwd = 27.0 * c  # face centre (27, 0, -1.5) seen from (0, 0, -2.5), yawed 10 deg
    u = 160.0 + 300.0 * (-27.0 * s) / fwd
    v = 120.0 + 300.0 * 1.0 / fwd
    assert (xs.min() + xs.max()) / 2 == pytest.approx(u, abs=2.0)
    assert (ys.min() + ys.max()) / 2 == pytest.approx(v, abs=2.0)
    assert view.depth[round(v), round(u)] == pytest.approx(fwd, abs=0.1)


def test_depth_truth_at_the_target_is_its_range() -> None:
    view = make_sim().render(START)[0]
    assert view.mask[130, 160] == 0
    assert view.depth[130, 160] == pytest.approx(27.0, abs=1e-3)
    assert view.mask[5, 160] == -1
    assert np.isinf(view.depth[5, 160])
    sea_d = view.depth[230, 160]  # sea below: the ray reaches d = 0 at 2.5 * 300 / 110 m
    assert view.mask[230, 160] == -1
    assert sea_d == pytest.approx(2.5 * 300 / 110, rel=1e-3)


def test_fog_reduces_contrast() -> None:
    def contrast(view) -> float:  # type: ignore[no-untyped-def]
        img = view.image.astype(np.float64)
        sea = (view.mask == -1) & (view.depth > 20) & (view.depth < 27)  # sea beside it
        return float(np.linalg.norm(img[view.mask == 0].mean(0) - img[sea].mean(0)))

    clear = make_sim().render(START)[0]
    foggy = make_sim(fog_visibility_m=60.0).render(START)[0]
    assert np.array_equal(clear.mask, foggy.mask)
    assert contrast(foggy) < 0.6 * contrast(clear)
    assert foggy.image.std() < clear.image.std()


def test_side_by_side_renders_two_views_a_baseline_apart() -> None:
    left, right = make_sim(side_by_side=True, baseline_m=0.5).render(START)
    xl = np.nonzero(left.mask == 0)[1].mean()
    xr = np.nonzero(right.mask == 0)[1].mean()
    assert xl - xr == pytest.approx(300 * 0.5 / 27.0, abs=1.0)  # disparity f B / Z
