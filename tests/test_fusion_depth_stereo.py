"""Stereo's gross errors in the depth table: the small blobs of disparity that pass the
left-right check where SGBM had nothing to match (``stereo.speckle_inconsistent``), by hand
and on the harness's rendered night harbour."""

from __future__ import annotations

import numpy as np
import pytest

from edge.perception import macf
from edge.perception.stereo import StereoMatcher, profile, speckle_inconsistent


def test_speckle_inconsistent_drops_small_islands_keeps_surfaces() -> None:
    d = np.full((40, 60), 10.0, np.float32)  # a surface: one region of 2400 px
    d[5:9, 5:9] = 30.0  # a 16 px island at another disparity
    bad = np.zeros(d.shape, bool)
    bad[20:, :] = True  # the LR check failed the lower half...
    d[30:33, 40:43] = 12.0
    bad[30:33, 40:43] = False  # ...but for a 9 px patch
    out = speckle_inconsistent(d, bad, 100)
    assert out[5:9, 5:9].all()  # the island
    assert out[30:33, 40:43].all()  # the patch alone among failed pixels
    assert not out[:20][d[:20] == 10.0].any()  # the surface stays
    assert out[bad].all()  # nothing the LR check failed comes back
    # disparities within one pixel of their neighbours are one region, however they vary
    ramp = np.tile(np.linspace(5.0, 20.0, 60, dtype=np.float32), (40, 1))
    assert not speckle_inconsistent(ramp, np.zeros(ramp.shape, bool), 100).any()
    assert speckle_inconsistent(d, bad, 0) is bad  # off


def test_balanced_profile_filters_after_the_lr_check() -> None:
    assert profile("balanced").lr_speckle_px > 0
    assert profile("jetson_fast").lr_speckle_px == 0  # the mid strategy's: unchanged


@pytest.fixture(scope="module")
def night_harbour(tmp_path_factory):
    """The full harness's night harbour (seed 11, scenario 4), its first tick."""
    from edge.plugins import build_registry
    from plugins.tools import fusion_scenes as fs

    spec = fs.random_scenarios(5, 11)[4]
    assert spec["name"] == "04_harbour_night"
    cal = fs.write_calibrations(tmp_path_factory.mktemp("cal"))
    return fs.render(spec, 1, cal, build_registry()).ticks[0]


def test_night_quay_gets_no_stereo_depth_from_chance_matches(night_harbour) -> None:
    """The quay at 160 m (true disparity 1.75 px) in the dark: SGBM's chance matches that
    pass the LR check gave it 2-3 m, a hundredth of its distance. Now no stereo depth at all
    (the depth table's stereo column is silent there rather than 158 m off); the hulls the
    stereo does see keep theirs."""
    from plugins.tools import fusion_scenes as fs

    left = night_harbour.images[f"{fs.STEREO}/left"].image
    right = night_harbour.images[f"{fs.STEREO}/right"].image
    h, w = left.shape[:2]
    matcher = StereoMatcher("balanced")
    fb = fs.STEREO_LENS["fx"] * fs.STEREO_BASELINE_M
    far = [o for o in night_harbour.seen if o.depth_m > 150.0]
    assert far, "the quay is in view"
    for obj in night_harbour.seen:
        win = macf.object_crop(obj.box, macf.DEFAULT_MARGIN, w, h)
        sd = macf.stereo_depth(left, right, win, matcher, fs.STEREO_LENS["fx"],
                               fs.STEREO_BASELINE_M)
        z = macf.robust_depth(macf._inner(sd.depth, win, macf.box_window(obj.box, w, h)))
        if obj.depth_m > 150.0:
            assert not z < 0.5 * obj.depth_m, (obj, z)
        elif np.isfinite(z):  # a nearer hull: within 3 sigma of a 1 px disparity error
            assert abs(z - obj.depth_m) < 3.0 * obj.depth_m ** 2 / fb, (obj, z)
