"""The ray caster's moving solids in 3-D and its many-component sea surface."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulators.lidar_physics import jitter_directions
from simulators.raycast import WATER, Scene, cast, may_meet_targets, ray_water


def test_a_heaving_box_is_hit_where_it_is_at_the_ray_time() -> None:
    # a box rising at 1 m/s (v_d = -1), its top face at d = -1 at t_ref
    box = [[20.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0, 0.0, 0.0, 0, -1.0]]
    down = np.tile([0.0, 0.0, 1.0], (2, 1))
    hits = cast([[20.0, 0.0, -10.0]] * 2, down, Scene.build(box, water=False),
                dt=np.array([0.0, 0.5]))
    assert hits.range == pytest.approx([9.0, 8.5])
    assert list(hits.label) == [0, 0]


def test_rows_without_v_d_still_build() -> None:
    s = Scene.build([[1.0, 2.0, 3.0, 1, 1, 1, 0.0, 0.5, 0.0, 4]],
                    [[5.0, 6.0, 0.0, 1.0, 0.3, 0.0, 0.0, 7]])
    assert s.boxes.shape == (1, 11)
    assert s.cylinders.shape == (1, 9)
    assert s.boxes[0, 10] == 0.0
    assert s.groups()[0][3] == pytest.approx([0.5, 0.0, 0.0])
    with pytest.raises(ValueError, match="wave_k"):
        Scene.build(wave_amp=[0.1, 0.2], wave_k=[[0.1, 0.0]])


def test_two_component_surface_is_met_exactly() -> None:
    scene = Scene.build(wave_amp=[0.4, 0.15], wave_k=[[0.2, 0.05], [-0.3, 0.6]],
                        wave_omega=[1.4, 2.3], wave_phase=[0.3, 2.0])
    el = np.radians(np.linspace(10.0, 80.0, 300))
    az = np.linspace(0.0, 2 * math.pi, 300)
    d = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    o = np.tile([0.0, 0.0, -3.0], (300, 1))
    dt = np.linspace(0.0, 0.1, 300)
    t = ray_water(o, d, scene, dt)
    p = o + t[:, None] * d
    eta = (0.4 * np.sin(0.2 * p[:, 0] + 0.05 * p[:, 1] - 1.4 * dt + 0.3)
           + 0.15 * np.sin(-0.3 * p[:, 0] + 0.6 * p[:, 1] - 2.3 * dt + 2.0))
    assert np.max(np.abs(p[:, 2] + eta)) < 5e-3
    assert np.all(cast(o, d, scene, dt).label == WATER)


def _scan(n_az: int, elev_deg: np.ndarray, heading: float) -> np.ndarray:
    az = np.radians(np.arange(n_az) * 360.0 / n_az)[:, None] + heading
    el = np.radians(elev_deg)[None, :]
    return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                        -np.sin(el)), axis=-1).reshape(-1, 3)


def test_the_beam_cull_keeps_every_ray_whose_cone_can_meet_a_target() -> None:
    """may_meet_targets, widened by a beam's half-angle, holds every ray whose cone reaches
    a target's bounding sphere (near, far, moving, heaving, tall and thin ones) and few
    others; cast told those are the only ones gives the same hits as a cast of all."""
    boxes = [[30.0, 5.0, -1.0, 3.0, 1.2, 1.5, 0.4, -2.0, 1.0, 0, 0.3],  # moving, heaving
             [90.0, -40.0, -3.0, 20.0, 5.0, 4.0, 1.2, 0.0, 0.0, 1, 0.0],
             [-6.0, 4.0, -0.5, 0.6, 0.6, 0.5, 0.0, 0.0, 0.0, 2, 0.0]]  # beside the sensor
    cylinders = [[40.0, -25.0, -6.0, 6.0, 0.08, 1.5, 0.0, 3, 0.0]]  # a mast
    scene = Scene.build(boxes, cylinders, water=False)
    d = _scan(2000, np.arange(15.0, -17.0, -1.0), heading=0.3)
    o = np.array([0.0, 0.0, -2.5])
    half = math.radians(1.0)
    near = may_meet_targets(o, d, scene, None, half)
    assert 0 < near.size < 0.2 * len(d)
    # the cone of a ray reaches a sphere when the angle to its centre is at most the
    # sphere's angular radius plus the half-angle
    want = np.zeros(len(d), bool)
    band = np.zeros(len(d), bool)
    for _, centre, radius, _, _ in scene.groups():
        q = centre - o
        dist = float(np.linalg.norm(q))
        ang = np.arccos(np.clip(d @ (q / dist), -1.0, 1.0))
        beta = math.asin(min(1.0, float(radius) / dist))
        want |= ang <= beta + half
        band |= (ang > beta) & (ang <= beta + half)
    assert band.sum() > 100  # rays only a turned direction of their cone can reach
    assert np.isin(np.flatnonzero(want), near).all()
    assert near.size < 1.5 * want.sum()
    # a cast told which rays can meet a target sees what a cast of every ray sees
    gen = np.random.default_rng(5)
    o_moving = o + gen.normal(0.0, 0.05, d.shape)
    dt = np.repeat(np.linspace(0.0, 0.1, 2000), 32)
    near = may_meet_targets(o_moving, d, scene, dt, half)
    for dirs in (d, jitter_directions(d, math.degrees(2 * half), gen)):
        full = cast(o_moving, dirs, scene, dt)
        culled = cast(o_moving, dirs, scene, dt, target_rays=near)
        assert (full.label >= 0).sum() > 200
        np.testing.assert_array_equal(full.label, culled.label)
        np.testing.assert_array_equal(full.range, culled.range)
        np.testing.assert_array_equal(full.cos_inc, culled.cos_inc)
