"""Paper 000's depth table: per-object depth RMSE of LiDAR alone, stereo alone and M-ACF fused,
by range bin.

Each object is a target the stereo left eye sees, not hidden by a nearer one (its box from
the renderer's mask, so the table measures depth, not the detector); its true depth is the
renderer's depth map over its pixels through the same robust estimator
(``fusion_scenes.seen_objects``). The simulated pair is ideal (no distortion, parallel eyes),
so rectification is the identity and the rendered boxes are the rectified image's (checked).
The estimates are ``edge.perception.macf.object_depths`` on the tick's rectified pair and
its LiDAR points after the LiDAR path's own filters (range, hull, water, spray), the way the
``mid`` strategy sees them. Each source's RMSE is over the objects it gave a depth for
(``<source>_coverage`` says what share); that compares different object sets (the LiDAR's
are the near, well-lit ones), so ``same_<source>`` is each source's RMSE over the objects
all three gave a depth for (``same_objects`` of them) and ``same_ratio`` is fused over
LiDAR there: the goal's ratio. ``fused`` is the object-level rule, ``fused_eq8`` the
paper's per-pixel map (``macf.object_depths``). ``lidar_<N>plus`` / ``lidar_under<N>``
split the LiDAR's RMSE by the pixels its depth rests on (``LIDAR_SUPPORT``): what its own
noise gives against stray returns of something else in the box. Without
``object_depths`` the table stays empty and says why.
"""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np

from edge.config import Config, Mount
from plugins.tools import fusion_scenes as fs
from plugins.tools.fusion_score import rmse

DEPTH_BINS_M: tuple[float, ...] = (0.0, 25.0, 50.0, 100.0, 150.0, 200.0, 300.0)
SOURCES: tuple[str, ...] = ("lidar", "stereo", "fused", "fused_eq8")
SAME: tuple[str, ...] = ("lidar", "stereo", "fused")  # the sources that must all exist
LIDAR_SUPPORT = 10  # LiDAR pixels (voxels) under which an object's LiDAR depth is "few points"


def _bin_names() -> list[str]:
    return [f"{int(a)}-{int(b)}" for a, b in zip(DEPTH_BINS_M, DEPTH_BINS_M[1:], strict=False)]


def obstacle_mask(xyz: np.ndarray, intensity: np.ndarray, config: Config, nav: Any) -> np.ndarray:
    """The LiDAR path's filters: the points an obstacle can be made of."""
    from edge.perception.lidar_pipeline import obstacle_mask as mask

    return mask(xyz, intensity, config.strategy.perception.lidar, config.strategy.vessel, nav)


class DepthTable:
    """Collects (true depth, LiDAR, stereo, fused) per object and tick."""

    def __init__(self, config: Config | None = None, profile: str = "balanced") -> None:
        self.rows: list[tuple[float, ...]] = []  # truth, SOURCES..., LiDAR pixels
        self.note = ""
        self._macf: Any = None
        self.config = config
        self.rig: Any = None
        self.matcher: Any = None
        try:
            self._macf = importlib.import_module("edge.perception.macf")
        except ImportError as err:
            self.note = f"no depth table: edge.perception.macf is not there ({err})"
            return
        if not hasattr(self._macf, "object_depths"):
            self.note = "no depth table: edge.perception.macf has no object_depths"
            self._macf = None
            return
        if config is None:
            self.note = "no depth table: no configuration"
            self._macf = None
            return
        from edge.perception.stereo import StereoMatcher

        sensor = config.sensors[fs.STEREO]
        self.rig = sensor.options.camera_rig(fs.STEREO, sensor.mount)  # type: ignore[attr-defined]
        self.matcher = StereoMatcher(profile, focal_px=self.rig.focal_px,
                                     baseline_m=self.rig.baseline_m)
        lens = fs.STEREO_LENS
        if not (np.allclose(self.rig.rectify_r, np.eye(3), atol=1e-9)
                and np.isclose(self.rig.focal_px, lens["fx"])):
            self.note = ("no depth table: the rectified stereo image is not the rendered one, "
                         "so the renderer's boxes do not fit it")
            self._macf = None
            return
        self.note = (f"objects in the stereo left view (truth boxes), SGBM '{profile}' with "
                     "the LR check, LiDAR after the LiDAR path's filters; RMSE of the "
                     "optical-axis depth")

    @property
    def available(self) -> bool:
        return self._macf is not None

    def add(self, scene: fs.RenderedScene, tick: fs.Tick) -> None:
        """The objects of one tick (every sensor alive)."""
        left = tick.images.get(f"{fs.STEREO}/left")
        right = tick.images.get(f"{fs.STEREO}/right")
        if not self.available or tick.cloud is None or left is None or right is None \
                or not tick.seen:
            return
        from edge.perception.motion import merge_to_body_at

        assert self.config is not None
        mounts = {fs.LIDAR: Mount(**fs.LIDAR_MOUNT)}
        xyz, inten = merge_to_body_at([tick.cloud], mounts, tick.t_ns, scene.poses)
        keep = obstacle_mask(xyz, inten, self.config, tick.nav)
        view = self._macf.lidar_view(xyz, keep, tick.t_ns, self.rig, left.t_ns, scene.poses)
        depths = self._macf.object_depths([o.box for o in tick.seen], left.image, right.image,
                                          view, self.rig, self.matcher)
        for obj, d in zip(tick.seen, depths, strict=True):
            self.rows.append((obj.depth_m, d.lidar, d.stereo, d.fused, d.fused_eq8,
                              float(d.n_lidar)))

    def table(self) -> dict[str, dict[str, float | None]]:
        """{source: {bin: RMSE}} per source over the objects it gave a depth for, with each
        bin's object count under ``objects`` and each source's share under
        ``<source>_coverage``; ``same_<source>`` over the objects all of ``SAME`` gave a
        depth for (``same_objects``), ``same_ratio`` fused / LiDAR there; the LiDAR's RMSE
        with at least and under ``LIDAR_SUPPORT`` pixels."""
        names = _bin_names()
        few, many = f"lidar_under{LIDAR_SUPPORT}", f"lidar_{LIDAR_SUPPORT}plus"
        keys = [*SOURCES, "objects", *(f"{s}_coverage" for s in SOURCES), "same_objects",
                *(f"same_{s}" for s in SOURCES), "same_ratio", many, few]
        out: dict[str, dict[str, float | None]] = {k: {} for k in keys}
        if not self.rows:
            return out
        a = np.array(self.rows, dtype=np.float64)
        truth, n_lidar = a[:, 0], a[:, -1]
        col = {s: a[:, j] for j, s in enumerate(SOURCES, start=1)}
        which = np.digitize(truth, DEPTH_BINS_M[1:-1])
        inside = (truth >= DEPTH_BINS_M[0]) & (truth < DEPTH_BINS_M[-1])
        same = np.logical_and.reduce([np.isfinite(col[s]) for s in SAME])
        for k, name in enumerate(names):
            sel = inside & (which == k)
            out["objects"][name] = int(sel.sum())
            for s in SOURCES:
                est = col[s][sel]
                out[s][name] = rmse(est - truth[sel])
                out[f"{s}_coverage"][name] = (float(np.isfinite(est).mean()) if est.size
                                              else None)
            both = sel & same
            out["same_objects"][name] = int(both.sum())
            for s in SOURCES:
                out[f"same_{s}"][name] = rmse(col[s][both] - truth[both])
            lid, fus = out["same_lidar"][name], out["same_fused"][name]
            out["same_ratio"][name] = (round(fus / lid, 3) if lid and fus is not None
                                       else None)
            has = sel & np.isfinite(col["lidar"])
            out[many][name] = rmse(col["lidar"][has & (n_lidar >= LIDAR_SUPPORT)]
                                   - truth[has & (n_lidar >= LIDAR_SUPPORT)])
            out[few][name] = rmse(col["lidar"][has & (n_lidar < LIDAR_SUPPORT)]
                                  - truth[has & (n_lidar < LIDAR_SUPPORT)])
        return out
