"""Own-ship poses per LiDAR firing through 1 ms knots (simulators.scan_pose) against the
world's exact state, and the per-firing rotation of a scan's rays."""

from __future__ import annotations

import numpy as np

from simulators import scan_pose
from simulators.runner import parse_scenario
from simulators.world import World, attitude_matrix

T0 = 1_700_000_000_000_000_000


def test_interpolated_poses_match_the_world_at_sea_state_5_while_turning_through_north() -> None:
    w = World(parse_scenario({"origin": {"lat": 63.44, "lon": 10.4}, "seed": 4,
                              "sea": {"sea_state": 5},
                              "own_ship": {"heading_deg": 359.9, "speed_mps": 4.0,
                                           "turn_rate_deg_s": 3.0}}), T0)
    t = T0 + 1_234_567 + np.arange(2000, dtype=np.int64) * 50_000  # one XT32 revolution
    exact, fast = w.own_state(t), scan_pose.own_states(w, t)
    assert np.ptp(np.unwrap(exact["heading"])) > 0.004  # it turns ...
    assert exact["heading"].min() < 0.01  # ... across north
    assert exact["heading"].max() > 6.27
    for key in ("roll", "pitch"):
        assert np.abs(fast[key] - exact[key]).max() < 1e-6  # rad
    assert np.abs(fast["heave"] - exact["heave"]).max() < 1e-5  # m
    assert np.abs(fast["ned"] - exact["ned"]).max() < 1e-5
    wrap = np.angle(np.exp(1j * (fast["heading"] - exact["heading"])))
    assert np.abs(wrap).max() < 1e-9
    assert (fast["heading"] >= 0).all()
    assert (fast["heading"] < 2 * np.pi).all()
    # no more instants than knots: the exact state itself
    few = t[[0, 1500]]
    np.testing.assert_array_equal(scan_pose.own_states(w, few)["roll"], w.own_state(few)["roll"])


def test_rotate_turns_each_firings_rays_by_its_own_attitude() -> None:
    gen = np.random.default_rng(3)
    r = attitude_matrix(gen.uniform(0, 6.3, 50), gen.uniform(-0.3, 0.3, 50),
                        gen.uniform(-0.3, 0.3, 50))
    d = gen.normal(size=(50, 32, 3))
    np.testing.assert_allclose(scan_pose.rotate(r, d), np.einsum("nij,nmj->nmi", r, d),
                               rtol=0, atol=1e-12)
