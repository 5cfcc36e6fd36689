"""Stereo depth: semi-global matching, the left-right consistency check, paper 000's C_s.

Disparities are in pixels (float32) on rectified images; 0 marks "no disparity". The right
view's disparities come from the same matcher run on the horizontally flipped, swapped pair
(``cv2.ximgproc`` is not in the headless wheel), so every disparity stays positive.

Note that SGBM already applies its own cheap left-right check (``disp12MaxDiff`` <= 0 is
treated as 1 inside OpenCV); the explicit check here is a full second pass and stricter.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from edge.perception.camera_model import StereoCamera

_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
          "hh": cv2.STEREO_SGBM_MODE_HH}


class SgbmParams(BaseModel):
    """StereoSGBM settings. P1/P2 are ``p1_factor * block_size**2`` (grey input)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_disparity: int = 0
    num_disparities: int = Field(64, gt=0, multiple_of=16)
    block_size: int = Field(5, ge=1, le=11)
    p1_factor: int = Field(8, ge=0)
    p2_factor: int = Field(32, ge=0)
    uniqueness_ratio: int = Field(10, ge=0, le=100)
    speckle_window: int = Field(0, ge=0)
    speckle_range: int = Field(2, ge=0)
    disp12_max_diff: int = 1
    mode: Literal["sgbm", "3way", "hh"] = "3way"
    downscale: Literal[1, 2] = 1  # match at half resolution, upsample the disparity
    lr_check: bool = True
    lr_tolerance_px: float = Field(1.0, gt=0)
    # after the LR check: consistent blobs under this many pixels whose disparities stay
    # within one (downscaled) pixel of each other are dropped too (0: off); see
    # ``speckle_inconsistent``
    lr_speckle_px: int = Field(0, ge=0)


PROFILES: dict[str, SgbmParams] = {
    "jetson_fast": SgbmParams(num_disparities=64, block_size=5, mode="3way", downscale=2),
    "balanced": SgbmParams(num_disparities=128, block_size=5, mode="3way",
                           lr_speckle_px=100),
    "quality": SgbmParams(num_disparities=192, block_size=7, mode="sgbm", uniqueness_ratio=5,
                          speckle_window=100),
}


def profile(name: str) -> SgbmParams:
    try:
        return PROFILES[name]
    except KeyError:
        raise KeyError(f"unknown stereo profile {name!r}; known: {sorted(PROFILES)}") from None


@dataclass
class StereoResult:
    disparity: np.ndarray  # (H, W) float32 px, 0 where none
    valid: np.ndarray  # (H, W) bool: a disparity, and consistent when the LR check ran
    inconsistent: np.ndarray | None  # (H, W) bool: failed the LR check (occluded / mismatched)
    depth: np.ndarray | None  # (H, W) float32 metres, NaN where not valid


def _grey(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img


def lr_inconsistent(disp_left: np.ndarray, disp_right: np.ndarray,
                    tolerance_px: float = 1.0) -> np.ndarray:
    """Pixels of the left view that fail ``|dL(x) - dR(x - dL(x))| <= tol``.

    A pixel without a left disparity, or whose match falls off the right image or has no
    right disparity, also counts as inconsistent: none of them has a confirmed depth.
    """
    h, w = disp_left.shape
    xs = np.arange(w, dtype=np.float32)[None, :]
    xr = np.rint(xs - disp_left).astype(np.int32)
    inside = (xr >= 0) & (disp_left > 0)
    dr = np.take_along_axis(disp_right, np.clip(xr, 0, w - 1), axis=1)
    ok = inside & (dr > 0) & (np.abs(disp_left - dr) <= tolerance_px)
    out: np.ndarray = ~ok
    return out


def speckle_inconsistent(disparity: np.ndarray, inconsistent: np.ndarray, max_size: int,
                         max_diff_px: float = 1.0) -> np.ndarray:
    """``inconsistent`` plus the pixels of the small blobs the LR check left: 4-connected
    regions of consistent disparities (neighbours within ``max_diff_px``) of fewer than
    ``max_size`` pixels (OpenCV's ``filterSpeckles`` on the checked disparity).

    Where SGBM has nothing to match (a dark hull at night, a flat grey quay in fog) it
    still returns disparities, and a few patches of them pass the LR check by chance: on
    the harness's night harbour a quay at 160 m (true disparity 1.7 px) came out at 2-3 m
    from such patches. SGBM's own speckle filter runs before the LR check, on the raw
    disparity, where the mismatches are still joined to real surfaces; here they are
    islands."""
    if max_size <= 0:
        return inconsistent
    d16 = np.where(inconsistent, 0, np.rint(disparity * 16.0)).astype(np.int16)
    cv2.filterSpeckles(d16, 0, int(max_size), int(round(16 * max_diff_px)))
    out: np.ndarray = inconsistent | (d16 <= 0)
    return out


def disparity_to_depth(disparity: np.ndarray, focal_px: float, baseline_m: float,
                       valid: np.ndarray | None = None) -> np.ndarray:
    """``Z = f B / d`` (float32 metres); NaN where ``d <= 0`` or not ``valid``."""
    d = disparity.astype(np.float32, copy=False)
    ok = d > 0 if valid is None else (valid & (d > 0))
    z = np.full(d.shape, np.nan, dtype=np.float32)
    z[ok] = np.float32(focal_px * baseline_m) / d[ok]
    return z


def region_mask(shape: tuple[int, int], region: npt.ArrayLike | None) -> np.ndarray:
    """A bool mask from a box ``(x0, y0, x1, y1)`` in pixels (x1, y1 exclusive) or a mask."""
    h, w = shape
    if region is None:
        return np.ones((h, w), dtype=bool)
    arr = np.asarray(region)
    if arr.shape == (h, w):
        return arr.astype(bool)
    if arr.shape != (4,):
        raise ValueError("region must be a (x0, y0, x1, y1) box or an (H, W) mask")
    x0, y0 = int(np.clip(np.floor(arr[0]), 0, w)), int(np.clip(np.floor(arr[1]), 0, h))
    x1, y1 = int(np.clip(np.ceil(arr[2]), 0, w)), int(np.clip(np.ceil(arr[3]), 0, h))
    m = np.zeros((h, w), dtype=bool)
    m[y0:y1, x0:x1] = True
    return m


def stereo_confidence(inconsistent: np.ndarray, region: npt.ArrayLike | None = None) -> float:
    """Paper 000's ``C_s = 1 - N_occ / N_total`` over a region (a box or mask; all if None).

    An empty region has no evidence: its confidence is 0.
    """
    m = region_mask(inconsistent.shape, region)
    total = int(m.sum())
    if total == 0:
        return 0.0
    return 1.0 - float(np.count_nonzero(inconsistent & m)) / total


class StereoMatcher:
    """SGBM on a rectified pair, with optional LR check and depth from ``f`` and ``B``."""

    def __init__(self, params: SgbmParams | str = "balanced", focal_px: float | None = None,
                 baseline_m: float | None = None, camera: StereoCamera | None = None) -> None:
        self.params = profile(params) if isinstance(params, str) else params
        self.camera = camera
        if camera is not None and focal_px is None:
            focal_px, baseline_m = camera.rectified_focal_px, camera.rectified_baseline_m
        self.focal_px = focal_px
        self.baseline_m = baseline_m
        p = self.params
        self._sgbm = cv2.StereoSGBM_create(  # type: ignore[attr-defined]
            minDisparity=p.min_disparity, numDisparities=p.num_disparities,
            blockSize=p.block_size, P1=p.p1_factor * p.block_size ** 2,
            P2=p.p2_factor * p.block_size ** 2, disp12MaxDiff=p.disp12_max_diff,
            uniquenessRatio=p.uniqueness_ratio, speckleWindowSize=p.speckle_window,
            speckleRange=p.speckle_range, mode=_MODES[p.mode])

    def _match(self, a: np.ndarray, b: np.ndarray, pad: bool = False) -> np.ndarray:
        """SGBM of ``a`` against ``b``; ``pad`` widens both on the left first so the columns
        SGBM leaves without a disparity fall in the padding (used for the right view, whose
        right-edge pixels the LR check needs)."""
        s = self.params.downscale
        h, w = a.shape[:2]
        if s > 1:
            a = cv2.resize(a, (w // s, h // s), interpolation=cv2.INTER_AREA)
            b = cv2.resize(b, (w // s, h // s), interpolation=cv2.INTER_AREA)
        n_pad = self.params.min_disparity + self.params.num_disparities if pad else 0
        if n_pad:
            a = cv2.copyMakeBorder(a, 0, 0, n_pad, 0, cv2.BORDER_CONSTANT, value=0)
            b = cv2.copyMakeBorder(b, 0, 0, n_pad, 0, cv2.BORDER_CONSTANT, value=0)
        raw = self._sgbm.compute(a, b)[:, n_pad:]
        d = raw.astype(np.float32) * np.float32(1.0 / 16.0)
        d[raw < (self.params.min_disparity * 16)] = 0.0
        d[d < 0] = 0.0
        if s > 1:
            d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) * np.float32(s)
        return d

    def disparity_left(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return self._match(_grey(left), _grey(right))

    def disparity_right(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Right-view disparities (positive): right pixel x matches left pixel x + dR(x)."""
        d = self._match(cv2.flip(_grey(right), 1), cv2.flip(_grey(left), 1), pad=True)
        out: np.ndarray = cv2.flip(d, 1)
        return out

    def compute(self, left: np.ndarray, right: np.ndarray, rectify: bool = False
                ) -> StereoResult:
        """Disparity, validity, LR inconsistency and depth of one pair.

        ``rectify=True`` first remaps the raw pair with the camera's rectification maps.
        """
        if rectify:
            if self.camera is None:
                raise ValueError("rectify=True needs a StereoCamera")
            left, right = self.camera.rectify_pair(left, right)
        dl = self.disparity_left(left, right)
        inconsistent = None
        valid = dl > 0
        if self.params.lr_check:
            dr = self.disparity_right(left, right)
            inconsistent = lr_inconsistent(dl, dr, self.params.lr_tolerance_px)
            inconsistent = speckle_inconsistent(dl, inconsistent, self.params.lr_speckle_px,
                                                float(self.params.downscale))
            valid &= ~inconsistent
        depth = None
        if self.focal_px is not None and self.baseline_m is not None:
            depth = disparity_to_depth(dl, self.focal_px, self.baseline_m, valid)
        return StereoResult(disparity=dl, valid=valid, inconsistent=inconsistent, depth=depth)
