from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.perception.camera_model import CameraModel, StereoCamera
from edge.perception.stereo import (
    PROFILES,
    SgbmParams,
    StereoMatcher,
    disparity_to_depth,
    lr_inconsistent,
    profile,
    region_mask,
    stereo_confidence,
)

F_PX, B_M = 800.0, 0.3
W, H = 320, 240


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    t = rng.integers(0, 256, size=(h, w)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(t, (0, 0), 0.8) * 1.5 - 64, 0, 255).astype(np.uint8)


def render_pair(d_bg: int, box: tuple[int, int, int, int] | None = None, d_fg: int = 0,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A fronto-parallel textured background at disparity d_bg, optionally a box at d_fg.

    Left pixel x sees background texture column x; right pixel xr sees column xr + d_bg.
    The box occupies [x0, x1) in the left view and [x0 - d_fg, x1 - d_fg) in the right one.
    """
    rng = np.random.default_rng(seed)
    bg = _texture(rng, H, W + 128)
    left = bg[:, :W].copy()
    right = bg[:, d_bg:d_bg + W].copy()
    if box is not None:
        x0, y0, x1, y1 = box
        fg = _texture(rng, y1 - y0, x1 - x0)
        left[y0:y1, x0:x1] = fg
        right[y0:y1, x0 - d_fg:x1 - d_fg] = fg
    return left, right


def _camera() -> StereoCamera:
    K = np.array([[F_PX, 0, W / 2], [0, F_PX, H / 2], [0, 0, 1]])
    cam = CameraModel(K, np.zeros(5), W, H)
    return StereoCamera(cam, cam, R=np.eye(3), T=[-B_M, 0, 0])


def test_profiles_are_valid_and_lookup_errors() -> None:
    assert set(PROFILES) == {"jetson_fast", "balanced", "quality"}
    assert profile("balanced").num_disparities == 128
    with pytest.raises(KeyError, match="jetson_fast"):
        profile("nope")
    with pytest.raises(ValueError, match="multiple of 16"):
        SgbmParams(num_disparities=50)


def test_plane_at_20m_depth_within_5_percent() -> None:
    d = round(F_PX * B_M / 20.0)  # 12 px
    left, right = render_pair(d)
    cam = _camera()
    assert cam.rectified_baseline_m == pytest.approx(B_M)
    matcher = StereoMatcher(SgbmParams(num_disparities=64), camera=cam)
    res = matcher.compute(left, right)
    assert res.depth is not None
    assert res.inconsistent is not None
    inner = np.zeros((H, W), bool)
    inner[20:-20, 80:-20] = True  # away from the left band that has no match
    assert res.valid[inner].mean() > 0.9
    z = np.nanmedian(res.depth[inner & res.valid])
    assert abs(z - F_PX * B_M / d) / (F_PX * B_M / d) < 0.05
    assert abs(z - 20.0) / 20.0 < 0.05
    # Disparity itself is exact on most pixels.
    assert np.mean(np.abs(res.disparity[inner & res.valid] - d) <= 0.5) > 0.95
    # The leftmost columns have no match in the right image and are flagged.
    assert res.inconsistent[:, :d].all()


def test_lr_check_flags_occluded_band_left_of_box() -> None:
    d_bg, d_fg = 8, 32
    box = (150, 70, 230, 170)
    left, right = render_pair(d_bg, box, d_fg, seed=1)
    res = StereoMatcher(SgbmParams(num_disparities=64)).compute(left, right)
    assert res.inconsistent is not None
    x0, y0, x1, y1 = box
    band = (x0 - (d_fg - d_bg), y0 + 5, x0, y1 - 5)
    band_m = region_mask((H, W), band)
    # Shrink by 2 px at the band's edges: SGBM's block smears boundaries.
    core = region_mask((H, W), (band[0] + 2, band[1], band[2] - 2, band[3]))
    assert res.inconsistent[core].mean() > 0.9
    # The box itself and background away from the band are consistent.
    box_in = region_mask((H, W), (x0 + 4, y0 + 4, x1 - 4, y1 - 4))
    bg_far = region_mask((H, W), (80, 10, 300, 60))
    assert res.inconsistent[box_in].mean() < 0.05
    assert res.inconsistent[bg_far].mean() < 0.05
    assert np.median(res.disparity[box_in & res.valid]) == pytest.approx(d_fg, abs=0.5)
    # C_s over a region = 1 - occluded fraction.
    region = (band[0], band[1], x1, band[3])  # band + box
    frac = res.inconsistent[region_mask((H, W), region)].mean()
    assert stereo_confidence(res.inconsistent, region) == pytest.approx(1 - frac)
    expected = 1 - band_m.sum() / region_mask((H, W), region).sum()
    assert stereo_confidence(res.inconsistent, region) == pytest.approx(expected, abs=0.05)


def test_lr_inconsistent_known_answer() -> None:
    dl = np.array([[0, 2, 2, 2, 3]], np.float32)
    dr = np.array([[2, 2, 2, 5, 0]], np.float32)
    # x=0: no disparity; x=1: 1-2 < 0 off-image; x=2: dr[0]=2 ok; x=3: dr[1]=2 ok;
    # x=4: dr[1]=2, |3-2| = 1 ok (tolerance inclusive).
    assert lr_inconsistent(dl, dr).tolist() == [[True, True, False, False, False]]
    assert lr_inconsistent(dl, dr, tolerance_px=0.5).tolist() == [[True, True, False, False,
                                                                    True]]


def test_confidence_box_and_mask_and_depth() -> None:
    inc = np.zeros((10, 10), bool)
    inc[:, :3] = True
    assert stereo_confidence(inc) == pytest.approx(0.7)
    assert stereo_confidence(inc, (0, 0, 5, 10)) == pytest.approx(0.4)
    m = np.zeros((10, 10), bool)
    m[0, 0] = True
    assert stereo_confidence(inc, m) == 0.0
    assert stereo_confidence(inc, (3, 3, 3, 3)) == 0.0
    z = disparity_to_depth(np.array([[12.0, 0.0, 24.0]]), F_PX, B_M)
    assert z[0, 0] == pytest.approx(20.0)
    assert np.isnan(z[0, 1])
    assert z[0, 2] == pytest.approx(10)


def test_downscaled_profile_and_rectify_path() -> None:
    left, right = render_pair(16, seed=3)
    cam = _camera()
    res = StereoMatcher("jetson_fast", camera=cam).compute(left, right, rectify=True)
    assert res.depth is not None
    inner = region_mask((H, W), (100, 30, 300, 210)) & res.valid
    assert inner.sum() > 0.5 * 200 * 180
    assert np.nanmedian(res.depth[inner]) == pytest.approx(F_PX * B_M / 16, rel=0.05)
    with pytest.raises(ValueError, match="StereoCamera"):
        StereoMatcher("balanced").compute(left, right, rectify=True)
