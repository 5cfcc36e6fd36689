"""The range image of one spinning-LiDAR frame and the clustering on it: pixels of known
points, the azimuth wrapping around, the column count from the data, one point per pixel,
depth_clustering's angle criterion on synthetic hulls, and the same detections as today's
``grid`` path on the simulated harbour frames and the recorded OS-2-128 frame."""

from __future__ import annotations

import numpy as np
import pytest

from edge.config import ClusterConfig, LidarPerceptionConfig, VesselConfig
from edge.perception.clustering import range_image_labels
from edge.perception.grid_clusters import grid_labels
from edge.perception.lidar_pipeline import (
    FIT_POINTS,
    detections_from,
    merge_to_body,
    obstacle_mask,
    segment,
)
from edge.perception.range_image import RangeImager, estimate_columns
from edge.strategy import StageClock

COLS = 1024
ELEV = np.radians(np.linspace(11.25, -11.25, 64))  # 64 beams, top first (OS1-64 like)
RI = ClusterConfig(method="range_image", min_points=5)


def ray_points(col: np.ndarray, row: np.ndarray, rng: np.ndarray) -> np.ndarray:
    """Sensor-frame FRD points of the pixel centres (row, col) at ranges ``rng``."""
    az = (col + 0.5) * 2 * np.pi / COLS - np.pi
    el = ELEV[row]
    return np.stack([rng * np.cos(el) * np.cos(az), rng * np.cos(el) * np.sin(az),
                     -rng * np.sin(el)], axis=1).astype(np.float32)


def scan(walls: list[tuple[tuple[float, float], tuple[float, float], float, float]]
         ) -> tuple[np.ndarray, np.ndarray]:
    """Every ray of the 64 x 1024 scan cast at vertical walls ((x0, y0), (x1, y1), z_top,
    z_bottom) in the sensor frame (FRD, z down); the nearest hit per ray. Points in firing
    order (column by column)."""
    col, row = np.meshgrid(np.arange(COLS), np.arange(64))
    col, row = col.T.ravel(), row.T.ravel()
    d = ray_points(col, row, np.ones(col.size)).astype(np.float64)
    best = np.full(col.size, np.inf)
    for (x0, y0), (x1, y1), top, bottom in walls:
        e = np.array([x1 - x0, y1 - y0])
        # p = t d (horizontal part) = (x0, y0) + s e  ->  solve for t, s
        det = d[:, 0] * -e[1] - d[:, 1] * -e[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (x0 * -e[1] - y0 * -e[0]) / det
            s = (d[:, 0] * y0 - d[:, 1] * x0) / det
        z = t * d[:, 2]
        hit = (t > 0) & (s >= 0) & (s <= 1) & (z >= top) & (z <= bottom)
        best = np.where(hit & (t < best), t, best)
    ok = np.isfinite(best)
    xyz = (d[ok] * best[ok, None]).astype(np.float32)
    return xyz, row[ok].astype(np.uint16)


def labels_of(xyz: np.ndarray, channel: np.ndarray, cfg: ClusterConfig = RI) -> np.ndarray:
    image = RangeImager(COLS).build(xyz, channel)
    assert image is not None
    return range_image_labels(image, cfg)


# -- the image ------------------------------------------------------------------------------------
def test_a_known_point_lands_in_its_pixel_and_the_azimuth_wraps():
    col = np.array([0, 512, 1023, 300])
    row = np.array([5, 0, 5, 63])
    xyz = ray_points(col, row, np.array([10.0, 20.0, 10.0, 30.0]))
    image = RangeImager(COLS).build(xyz, row.astype(np.uint16))
    assert image is not None
    assert (image.rows, image.cols) == (64, COLS)
    np.testing.assert_array_equal(image.row, row)
    np.testing.assert_array_equal(image.col, col)
    # straight ahead (FRD +x) is the middle column; -180 deg the first
    ahead = RangeImager(COLS).build(np.array([[5.0, 0.0, 0.0]], np.float32),
                                    np.zeros(1, np.uint16))
    assert ahead is not None
    assert int(ahead.col[0]) == COLS // 2
    index = image.index()
    assert index[5, 0] == 0
    assert index[5, 1023] == 2
    assert index[63, 300] == 3
    # columns 0 and 1023 are neighbours: a wall across the seam (behind the sensor) is one
    seam = ray_points(np.r_[np.arange(1014, 1024), np.arange(0, 10)], np.full(20, 30),
                      np.full(20, 10.0))
    seam[:, 0] = -10.0  # a flat wall at x = -10 m
    lab = labels_of(seam, np.full(20, 30, np.uint16))
    assert lab.min() == 0
    assert lab.max() == 0


def test_rows_follow_the_beams_elevation_not_the_channel_numbers():
    """A sensor numbering its lasers out of elevation order still gets the rows in order."""
    perm = np.random.default_rng(3).permutation(64)
    col = np.repeat(np.arange(100), 64)
    row = np.tile(np.arange(64), 100)
    xyz = ray_points(col, row, np.full(col.size, 20.0))
    image = RangeImager(COLS).build(xyz, perm[row].astype(np.uint16))
    assert image is not None
    np.testing.assert_array_equal(image.row, row)


@pytest.mark.parametrize("cols", [1024, 2048, 2000, 512])
def test_the_column_count_comes_from_the_data(cols):
    rng = np.random.default_rng(cols)
    kept = np.sort(rng.choice(cols, cols // 3, replace=False))  # two returns in three missed
    col = np.repeat(kept, 16)
    ch = np.tile(np.arange(16), kept.size).astype(np.uint16)
    az = (col + 0.5) * 2 * np.pi / cols - np.pi + rng.normal(0, 1e-5, col.size)
    assert estimate_columns(az, ch) == cols


def test_dual_returns_keep_the_first_in_the_pixel_and_join_it_when_close():
    wall, ch = scan([((10.0, -5.0), (10.0, 5.0), -2.0, 2.0)])
    n = len(wall)
    second = wall[:3] * np.float32(1.01)  # second returns just behind three pixels' points
    far = wall[3:4] * np.float32(3.0)  # and one far behind
    xyz = np.concatenate([wall, second, far])
    channel = np.concatenate([ch, ch[:3], ch[3:4]])
    rid = np.r_[np.zeros(n), np.ones(4)].astype(np.uint8)
    image = RangeImager(COLS).build(xyz, channel, rid)
    assert image is not None
    index = image.index()
    assert set(image.extras(index).tolist()) == {n, n + 1, n + 2, n + 3}
    assert (index.reshape(-1)[image.pixel[:n]] == np.arange(n)).all()
    lab = range_image_labels(image, RI)
    assert (lab[:n + 3] == 0).all()
    assert lab[n + 3] == -1


# -- the angle criterion ---------------------------------------------------------------------------
def test_two_boats_two_metres_apart_at_50_m_are_two_and_one_hull_is_one():
    # side by side: two 8 m hulls broadside at 50 m, 2 m of water between them
    xyz, ch = scan([((50.0, -9.0), (50.0, -1.0), -1.0, 2.4),
                    ((50.0, 1.0), (50.0, 9.0), -1.0, 2.4)])
    lab = labels_of(xyz, ch)
    assert lab.max() + 1 == 2
    assert (lab >= 0).all()
    # one behind the other: the far hull 2 m behind and overlapping in azimuth
    xyz, ch = scan([((50.0, -6.0), (50.0, 2.0), -1.0, 2.4),
                    ((52.0, -2.0), (52.0, 6.0), -3.0, 2.4)])
    lab = labels_of(xyz, ch)
    assert lab.max() + 1 == 2
    near = np.hypot(xyz[:, 0], xyz[:, 1]) < 51
    assert len(set(lab[near])) == 1
    assert len(set(lab[~near])) == 1
    # one hull seen bow-quarter on (30 deg to the line of sight), with its L-shaped stern
    xyz, ch = scan([((45.0, -2.0), (55.0, 3.8), -1.0, 2.4),
                    ((45.0, -2.0), (46.5, -4.6), -1.0, 2.4)])
    lab = labels_of(xyz, ch)
    assert lab.max() == 0
    assert (lab == 0).all()


def test_removed_points_break_adjacency_and_dropouts_are_bridged():
    xyz, ch = scan([((30.0, -5.0), (30.0, 5.0), -2.0, 2.0)])
    image = RangeImager(COLS).build(xyz, ch)
    assert image is not None
    col = image.col
    mid = int(np.median(col))
    one = col != mid  # one column lost: bridged
    assert range_image_labels(image, RI, one).max() == 0
    cut = np.abs(col - mid) > 4  # five columns removed (water, say): two pieces
    assert range_image_labels(image, RI, cut).max() == 1
    assert range_image_labels(image, RI.model_copy(update={"bridge_px": 0}), one).max() == 1


# -- the same detections as today's grid path --------------------------------------------------
VESSEL = VesselConfig(hull_box={"min": (-6.0, -2.0, -4.0), "max": (3.0, 2.0, 0.5)})
BASE = LidarPerceptionConfig(min_range_m=3.0, max_range_m=200.0)
GRID = BASE.model_copy(update={"cluster": ClusterConfig(method="grid", min_points=8)})
IMAGE = BASE.model_copy(update={"cluster": ClusterConfig(method="range_image", min_points=8)})
TARGET_POINTS = 20  # detections of at least this many points must have a partner


def matched(ours, theirs) -> bool:
    """Every detection of ``ours`` with enough points has one of ``theirs`` within 1 m or
    5 % of its range (box centres, horizontally)."""
    pos = np.array([d.position[:2] for d in theirs]).reshape(-1, 2)
    for d in ours:
        if d.n_points < TARGET_POINTS:
            continue
        tol = max(1.0, 0.05 * float(np.hypot(*d.position[:2])))
        if not len(pos) or np.hypot(*(pos - d.position[:2]).T).min() > tol:
            return False
    return True


def both_paths(cloud, mounts):
    image = RangeImager().build(cloud.xyz, cloud.channel, cloud.return_id)
    assert image is not None
    xyz, inten = merge_to_body([cloud], mounts)
    keep = obstacle_mask(xyz, inten, BASE, VESSEL, None)
    grid = detections_from(segment(xyz, inten, GRID, VESSEL, None, StageClock(), keep=keep),
                           0, "l")
    ours = detections_from(segment(xyz, inten, IMAGE, VESSEL, None, StageClock(), keep=keep,
                                   image=image), 0, "l", fit_points=FIT_POINTS)
    return image, xyz, keep, grid, ours


@pytest.fixture(scope="module")
def harbour():
    from bench.bench_lidar_pipeline import harbour_clouds

    return harbour_clouds(3)


def test_the_harbour_frames_give_the_grid_paths_detections(harbour):
    clouds, mounts = harbour
    for cloud in clouds:
        image, _, _, grid, ours = both_paths(cloud, mounts)
        assert image.cols == 1024
        assert image.rows == 64
        assert sum(d.n_points >= TARGET_POINTS for d in grid) >= 4  # the harbour's targets
        assert matched(grid, ours)
        assert matched(ours, grid)


def test_the_recorded_os2_frame_refines_the_grid_clusters(recordings):
    """A dense land scene: the grid joins everything within a cell or two in plan view (one
    cluster of 100,000 points), the image splits it at depth jumps. Each image cluster lies
    in one grid cluster, and the points both keep are the same."""
    from drivers.ouster.driver import replay_pcap

    base = recordings / "ouster"
    cloud = next(iter(replay_pcap(base / "OS-2-128-U1_v2.3.0_1024x10.pcap",
                                  base / "OS-2-128-U1_v2.3.0_1024x10.json")))
    image = RangeImager().build(cloud.xyz, cloud.channel, cloud.return_id)
    assert image is not None
    assert (image.rows, image.cols) == (128, 1024)
    xyz, inten = merge_to_body([cloud], {})
    keep = obstacle_mask(xyz, inten, BASE, VESSEL, None)
    ours = range_image_labels(image, IMAGE.cluster, keep)
    grid = np.full(len(xyz), -1, np.int64)
    grid[keep] = grid_labels(xyz[keep, :2], 1.0, None, 1)
    assert (ours[~keep] == -1).all()
    inside = ours >= 0
    pairs = np.unique(np.stack([ours[inside], grid[inside]]), axis=1)
    sizes = np.bincount(ours[inside])
    # an image cluster in two grid clusters: only where a far wall's sparse rings reach
    # across a grid cell (gap_beams); the points of such clusters are few
    split = np.bincount(pairs[0], minlength=sizes.size) > 1
    assert sizes[split].sum() <= 0.02 * inside.sum()
    clusters = segment(xyz, inten, IMAGE, VESSEL, None, StageClock(), keep=keep, image=image)
    assert all((c.weights == 1).all() for c in clusters)
    assert sum(c.n_points for c in clusters) == int(inside.sum())
