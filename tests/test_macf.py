"""Paper 000's M-ACF maths (edge/perception/macf.py): crops, C_L, C_S, alpha and the fused
depth on hand-checked numbers, back-projection against projection, the crop-band stereo
against the full-image stereo, and the per-object depths on a rendered stereo + XT32 scene."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.config import Mount
from edge.perception import macf
from edge.perception.camera_model import CameraModel, StereoCamera
from edge.perception.camera_rig import stereo_rig
from edge.perception.detection2d import Box2D
from edge.perception.projection import project_points, sparse_depth_image
from edge.perception.stereo import StereoMatcher

FX, W, H, B = 750.0, 640, 480, 0.75
CAM_MOUNT = Mount(x=2.0, y=-0.4, z=-3.0)
LIDAR_MOUNT = Mount(x=2.0, z=-2.5)


def _rig(mount: Mount = CAM_MOUNT):
    K = np.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]])
    eye = CameraModel(K, np.zeros(5), W, H, "eye")
    return stereo_rig("stereo_bow", mount, StereoCamera(eye, eye, R=np.eye(3), T=[-B, 0, 0]))


# --- crops and the formulas ---------------------------------------------------------------------
def test_object_crop_grows_by_the_margin_and_clips() -> None:
    w = macf.object_crop(Box2D(100, 50, 200, 90, 0.9, 0, "ship"), 0.1, W, H)
    assert (w.x0, w.y0, w.x1, w.y1) == (90, 46, 210, 94)
    edge = macf.object_crop((5.5, 2.0, 639.2, 470.0), 0.2, W, H)
    assert (edge.x0, edge.y0, edge.x1, edge.y1) == (0, 0, W, H)
    with pytest.raises(ValueError, match="margin"):
        macf.object_crop((0, 0, 1, 1), -0.1, W, H)


def test_confidences_alpha_and_fused_depth_follow_the_paper() -> None:
    # C_S: 3 of 12 pixels fail the left-right check -> 1 - 3/12 = 0.75
    inconsistent = np.zeros((3, 4), bool)
    inconsistent[0, :3] = True
    d_l = np.full((3, 4), np.nan, np.float32)
    d_l[1, 1], d_l[2, 3] = 40.0, 44.0  # two LiDAR pixels
    d_s = np.full((3, 4), 42.0, np.float32)
    d_s[inconsistent] = np.nan
    d_s[2, 3] = np.nan  # LiDAR only there
    c_s = 1.0 - inconsistent.sum() / inconsistent.size
    c_l = 6 / 8  # 6 voxels kept of 8 raw returns
    alpha = macf.fusion_weight(c_l, c_s)
    assert alpha == pytest.approx(0.75 / 1.5)
    f = macf.fuse_depth(d_l, d_s, c_l, c_s)
    assert f[1, 1] == pytest.approx(0.5 * 40.0 + 0.5 * 42.0)  # both: Eq. 8
    assert f[2, 3] == pytest.approx(44.0)  # LiDAR only
    assert f[1, 0] == pytest.approx(42.0)  # stereo only
    assert np.isnan(f[0, 0])  # neither
    # a LiDAR-heavy crop leans on the LiDAR: C_L 0.9, C_S 0.3 -> alpha 0.75
    assert macf.fuse_depth(np.float32([[40.0]]), np.float32([[44.0]]), 0.9, 0.3)[0, 0] == \
        pytest.approx(0.75 * 40 + 0.25 * 44)
    assert macf.fusion_weight(0.0, 0.0) == 0.5


def test_lidar_depth_counts_raw_returns_and_kept_voxels() -> None:
    """C_L = N_filtered / N_raw (paper 000, Eq. 10): 200 returns on a 1 m^2 patch at 30 m
    thin to 25 voxels of 0.2 m, plus one of a spray return far off the patch, which SOR
    removes: 25 of the 26 voxels kept, however many returns each voxel holds."""
    rig = _rig(Mount())
    rng = np.random.default_rng(1)
    patch = np.column_stack([np.full(200, 30.0), rng.uniform(0.0, 1.0, 200),
                             rng.uniform(0.0, 1.0, 200)]).astype(np.float32)
    patch[:, 1:] = np.floor(patch[:, 1:] / 0.2) * 0.2 + 0.1  # 25 distinct voxels
    spray = np.array([[30.0, 3.1, 2.9]], np.float32)  # a lone return beside the patch
    pts = np.vstack([patch, spray])
    view = macf.lidar_view(pts, None, 0, rig, 0, None)
    win = macf.Window(0, 0, W, H)
    ld = macf.lidar_depth(view, win)
    assert ld.n_raw == 201
    assert ld.n_voxels == 26
    assert ld.n_filtered == 25
    assert ld.confidence == pytest.approx(25 / 26)
    assert np.nanmin(ld.depth) == pytest.approx(30.0, abs=1e-3)
    assert np.count_nonzero(np.isfinite(ld.depth)) == 25


def test_backprojection_inverts_projection() -> None:
    rig = _rig(Mount(x=1.5, y=0.3, z=-2.0, yaw=7.0, pitch=-3.0, roll=2.0))
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(15, 120, 300), rng.uniform(-20, 20, 300),
                           rng.uniform(-6, 1, 300)])
    proj = project_points(pts, rig.model, rig.pose)
    depth = sparse_depth_image(proj)
    depth[depth == 0] = np.nan
    back, flat = macf.backproject(depth, macf.Window(0, 0, W, H), rig.model, rig.pose)
    assert len(back) >= 250
    # each pixel's back-projected point lies on the ray of the point that landed there, at
    # its depth: within the pixel's footprint of the original point
    u = proj.uv[proj.mask].astype(int)
    src = pts[proj.mask]
    at = {int(v * W + x): i for i, (x, v) in enumerate(u)}
    for p, f in zip(back[:50], flat[:50], strict=True):
        q = src[at[int(f)]]
        assert np.linalg.norm(p - q) < 2.0 * np.linalg.norm(q) / FX


def test_crop_band_stereo_equals_full_image_stereo_inside_the_crop() -> None:
    rng = np.random.default_rng(3)
    tex = rng.integers(0, 256, size=(H, W + 64)).astype(np.float32)
    tex = np.clip(cv2.GaussianBlur(tex, (0, 0), 0.8) * 1.5 - 64, 0, 255).astype(np.uint8)
    left, right = tex[:, :W].copy(), tex[:, 20:20 + W].copy()  # background at 20 px
    fg = tex[100:160, 300:420].copy()
    left[200:260, 300:420] = fg  # a box at 36 px
    right[200:260, 264:384] = fg
    matcher = StereoMatcher("balanced")
    full = matcher.compute(left, right)
    win = macf.object_crop((300, 200, 420, 260), 0.1, W, H)
    crop = macf.stereo_depth(left, right, win, matcher, FX, B)
    d_full = full.disparity[win.slices]
    v_full = full.valid[win.slices]
    v_crop = np.isfinite(crop.depth)
    assert (v_full == v_crop).mean() > 0.95
    both = v_full & v_crop
    assert both.mean() > 0.6
    assert np.mean(np.abs(d_full[both] - crop.disparity[both]) <= 0.25) > 0.97
    assert crop.confidence == pytest.approx(1.0 - (~v_full).mean(), abs=0.05)
    inner = crop.disparity[win.height // 2, win.width // 2]
    assert inner == pytest.approx(36.0, abs=0.5)
    # a band, not the image: its rows and columns stop short of the image
    band = macf.stereo_band(win, matcher, W, H)
    assert band.height < H // 2
    assert band.width < W


def test_nearest_mode_takes_the_boat_not_the_sea_in_front_nor_the_quay_behind() -> None:
    rng = np.random.default_rng(4)
    sea = rng.uniform(20, 39, 300)  # a thin spread in front
    boat = rng.normal(40.0, 0.3, 1500)
    quay = rng.normal(70.0, 0.5, 2500)  # more pixels than the boat
    z = np.concatenate([sea, boat, quay])
    m = macf.nearest_mode(z)
    assert m[300:1800].mean() > 0.95
    assert not m[1800:].any()
    assert m[:300].mean() < 0.2
    assert macf.robust_depth(z) == pytest.approx(40.0, abs=0.1)


def test_stereo_error_model() -> None:
    assert macf.stereo_sigma_m(50.0, FX, B, 0.25) == pytest.approx(2500 * 0.25 / (FX * B))


# --- rendered: the simulated stereo pair and XT32 -----------------------------------------------
TARGETS = [
    {"id": "near", "class": "motor_boat", "position": {"range": 30.0, "bearing_deg": -15},
     "course_deg": 90.0},
    {"id": "mid", "class": "motor_boat", "position": {"range": 60.0, "bearing_deg": 12},
     "course_deg": 30.0},
    {"id": "far", "class": "ship", "position": {"range": 100.0, "bearing_deg": -1},
     "course_deg": 80.0, "size": {"length": 20.0, "width": 5.0, "height": 8.0}},
]


def render_scene(targets: list[dict], rpm: int = 600) -> dict:
    """One XT32 revolution (simulator points in the body frame) and the side-by-side stereo
    pair rendered at its middle instant, with the truth centres in the body frame."""
    from simulators.camera import CameraSim, CameraSimOptions
    from simulators.clock import NS, SimClock
    from simulators.device import SimDeviceSpec
    from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
    from simulators.runner import parse_scenario
    from simulators.world import World, attitude_matrix

    scenario = {"origin": {"lat": 54.0, "lon": 10.0},
                "own_ship": {"speed_mps": 0.0, "heading_deg": 0.0},
                "water": {"wave_height_m": 0.0}, "targets": targets}
    clock = SimClock(1_750_000_000 * NS, speed=0)
    world = World(parse_scenario(scenario), clock.start_ns)
    lidar = HesaiXt32Sim(SimDeviceSpec("lidar_bow", "hesai_xt32", LIDAR_MOUNT, None,
                                       Xt32SimOptions(rpm=rpm, return_mode="last")),
                         world, clock)
    xyz, refl, label = lidar.labelled_points(lidar.render_frame(1))
    t_mid = lidar.rev_start_ns(1) + int(30e9 / rpm)
    cam = CameraSim(SimDeviceSpec("stereo_bow", "camera", CAM_MOUNT, None, CameraSimOptions(
        width=W, height=H, fx=FX, fy=FX, side_by_side=True, baseline_m=B, glare=False)),
        world, clock)
    left, right = cam.render(t_mid)
    st = world.own_state(t_mid)
    rot = attitude_matrix(st["heading"], st["pitch"], st["roll"])
    ned = world.target_ned(t_mid).reshape(-1, 2)
    centres = np.c_[ned - st["ned"][:2], np.full(len(ned), -st["ned"][2])] @ rot
    return {"xyz": xyz, "refl": refl, "label": label, "t_ns": t_mid, "left": left,
            "right": right, "centres": centres}


@pytest.fixture(scope="module")
def scene() -> dict:
    return render_scene(TARGETS)


def _truth_boxes(render) -> list[tuple[int, int, int, int]]:
    out = []
    for i in range(len(TARGETS)):
        ys, xs = np.nonzero(render.mask == i)
        out.append((int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1))
    return out


def test_object_depths_on_rendered_stereo_and_lidar(scene) -> None:
    rig = _rig()
    left, right = scene["left"], scene["right"]
    view = macf.lidar_view(scene["xyz"], None, scene["t_ns"], rig, scene["t_ns"], None)
    boxes = _truth_boxes(left)
    depths = macf.object_depths(boxes, left.image, right.image, view, rig,
                                StereoMatcher("jetson_fast"))
    for i, d in enumerate(depths):
        truth = float(np.median(left.depth[left.mask == i]))  # the visible surface
        assert abs(d.lidar - truth) < 0.01 * truth, (TARGETS[i]["id"], d, truth)
        assert abs(d.stereo - truth) < 0.04 * truth, (TARGETS[i]["id"], d, truth)
        assert abs(d.fused - truth) < 0.04 * truth, (TARGETS[i]["id"], d, truth)
        assert 0.0 < d.alpha < 1.0
        assert d.c_lidar > 0.3
        assert d.c_stereo > 0.3


def test_object_position_on_rendered_data_prefers_the_box_fit(scene) -> None:
    """The fused crop back-projected and through Algorithm 1, each position against the
    target's centre: the box fit is the closest, the PC1 extremity (the hull's nearest end,
    by design) the furthest."""
    rig = _rig()
    left, right = scene["left"], scene["right"]
    view = macf.lidar_view(scene["xyz"], None, scene["t_ns"], rig, scene["t_ns"], None)
    matcher = StereoMatcher("jetson_fast")
    errs = {"box": [], "centroid": [], "extremity": []}
    for i, box in enumerate(_truth_boxes(left)):
        win, inner = macf.object_crop(box, 0.1, W, H), macf.box_window(box, W, H)
        ld = macf.lidar_depth(view, win)
        sd = macf.stereo_depth(left.image, right.image, win, matcher, rig.focal_px,
                               rig.baseline_m)
        pts = macf.object_points(macf.fuse_depth(ld.depth, sd.depth, ld.confidence,
                                                 sd.confidence), win, inner, rig)
        truth = scene["centres"][i]
        rng = float(np.hypot(truth[0], truth[1]))
        for how in errs:
            found = macf.object_position(pts, how)  # type: ignore[arg-type]
            assert found is not None
            errs[how].append(float(np.hypot(*(found[0][:2] - truth[:2]))) / rng)
    # broadside (near, far): within 3 % of range; the 60 m boat is seen end-on (from
    # astern), so every sensor sees only its near end, half a hull short of its centre
    assert errs["box"][0] < 0.03, errs
    assert errs["box"][2] < 0.03, errs
    assert errs["box"][1] < 0.08, errs
    assert np.mean(errs["box"]) < np.mean(errs["centroid"]) < np.mean(errs["extremity"])


def test_object_cloud_thins_the_pixels_and_keeps_the_position(scene) -> None:
    """Algorithm 1 and the box fit on the pixels' 0.2 m voxel centroids, weighted by their
    pixels: the same centroid and PC1 extremity, a box fit as close to the truth, from a
    fraction of the points."""
    rig = _rig()
    left, right = scene["left"], scene["right"]
    view = macf.lidar_view(scene["xyz"], None, scene["t_ns"], rig, scene["t_ns"], None)
    matcher = StereoMatcher("jetson_fast")
    for i, box in enumerate(_truth_boxes(left)):
        win, inner = macf.object_crop(box, 0.1, W, H), macf.box_window(box, W, H)
        ld = macf.lidar_depth(view, win)
        sd = macf.stereo_depth(left.image, right.image, win, matcher, rig.focal_px,
                               rig.baseline_m)
        pts = macf.object_points(macf.fuse_depth(ld.depth, sd.depth, ld.confidence,
                                                 sd.confidence), win, inner, rig)
        cloud = macf.object_cloud(pts)
        assert cloud.n_pixels == len(pts)
        assert int(cloud.weights.sum()) == len(pts)
        assert len(cloud.xyz) < 0.6 * len(pts), TARGETS[i]["id"]
        truth = scene["centres"][i]
        for how in ("centroid", "extremity"):
            a = macf.object_fit(pts, how)
            b = macf.object_fit(cloud.xyz, how, cloud.weights)
            assert a is not None
            assert b is not None
            assert np.linalg.norm(a.position - b.position) < macf.VOXEL_M, (how, i)
        a = macf.object_fit(pts, "box")
        b = macf.object_fit(cloud.xyz, "box", cloud.weights)
        assert a is not None
        assert b is not None
        err_all = float(np.hypot(*(a.position[:2] - truth[:2])))
        err_thin = float(np.hypot(*(b.position[:2] - truth[:2])))
        assert err_thin < err_all + macf.VOXEL_M, (TARGETS[i]["id"], err_all, err_thin)
        assert b.shape.n_points == len(pts)


def test_crops_sharing_rows_are_matched_in_one_band_with_the_same_depths(scene) -> None:
    """stereo_depths runs SGBM once over the crops whose bands overlap in rows: each crop's
    depth and C_S as its own band gives them."""
    rig = _rig()
    left, right = scene["left"].image, scene["right"].image
    matcher = StereoMatcher("jetson_fast")
    wins = [macf.object_crop(b, 0.1, W, H) for b in _truth_boxes(scene["left"])]
    wins.append(macf.Window(10, 10, 10, 40))  # an empty crop keeps its place
    together = macf.stereo_depths(left, right, wins, matcher, rig.focal_px, rig.baseline_m)
    assert len(together) == len(wins)
    assert together[-1].confidence == 0.0
    for win, got in zip(wins[:-1], together[:-1], strict=True):
        alone = macf.stereo_depth(left, right, win, matcher, rig.focal_px, rig.baseline_m)
        assert got.depth.shape == alone.depth.shape
        assert got.confidence == pytest.approx(alone.confidence, abs=0.03)
        both = np.isfinite(got.depth) & np.isfinite(alone.depth)
        assert both.mean() > 0.5 * np.isfinite(alone.depth).mean()
        # SGBM's path costs see more of the image in the wider band: a pixel's disparity
        # can move by a fraction of a pixel, the object's depth does not
        assert np.mean(np.abs(got.disparity[both] - alone.disparity[both]) <= 1.0) > 0.9
    for i, (win, got) in enumerate(zip(wins[:-1], together[:-1], strict=True)):
        inner = macf.box_window(_truth_boxes(scene["left"])[i], W, H)
        truth = float(np.median(scene["left"].depth[scene["left"].mask == i]))
        depth = macf.robust_depth(macf._inner(got.depth, win, inner))
        assert abs(depth - truth) < 0.04 * truth, (TARGETS[i]["id"], depth, truth)


# --- what keeps mid's fused objects where the LiDAR measured them -------------------------------
def test_fused_depth_keeps_the_lidar_where_the_stereo_saw_another_surface() -> None:
    """A block-matched edge of a nearer boat (30 m) over LiDAR pixels of a ship at 95 m:
    Eq. 8 would put 62.5 m there, where nothing is; past ``max_gap`` the LiDAR's stays."""
    d_l = np.float32([[95.0, 95.0, np.nan]])
    d_s = np.float32([[30.0, 96.0, 30.0]])
    plain = macf.fuse_depth(d_l, d_s, 0.5, 0.5)
    assert plain[0, 0] == pytest.approx(62.5)  # the paper's blend, unguarded
    f = macf.fuse_depth(d_l, d_s, 0.5, 0.5, max_gap=3.0)
    assert f[0, 0] == pytest.approx(95.0)  # disagreeing: the LiDAR's
    assert f[0, 1] == pytest.approx(95.5)  # agreeing: Eq. 8
    assert f[0, 2] == pytest.approx(30.0)  # stereo alone where there is no LiDAR


def test_object_points_within_the_lidar_span_ignore_a_denser_nearer_surface() -> None:
    """Most of a box's fused pixels are a nearer boat's stereo depths (20 m); the LiDAR put
    the object at 60 m with a few pixels. The fused map's own nearest mode is the near boat;
    within the LiDAR's span the object is the LiDAR's."""
    rig = _rig()
    win = macf.Window(300, 200, 340, 240)
    crop = np.full((40, 40), 20.0, np.float32)
    d_l = np.full((40, 40), np.nan, np.float32)
    d_l[10:30:4, 10:30:4] = 60.0  # 25 LiDAR pixels
    crop[np.isfinite(d_l)] = 60.0
    span = macf.depth_span(d_l, win, win)
    assert span == (60.0, 60.0)
    free = macf.object_points(crop, win, win, rig)
    anchored = macf.object_points(crop, win, win, rig, (55.0, 65.0))
    near = np.asarray(rig.pose[1])
    assert np.median(np.linalg.norm(free - near, axis=1)) < 25.0  # the nearer boat
    assert len(anchored) == 25
    assert np.linalg.norm(anchored - near, axis=1) == pytest.approx(60.0, rel=0.01)
    assert macf.depth_span(np.full((4, 4), np.nan, np.float32), macf.Window(0, 0, 4, 4),
                           macf.Window(0, 0, 4, 4)) is None


def test_an_object_past_the_disparity_floor_has_no_stereo_depth(scene) -> None:
    """The error model ``sigma_Z / Z = sigma_d / d`` gives the floor; an object past it (the
    100 m ship: 5.6 px on this 0.75 m x 750 px pair, under a 7 px floor) has no stereo depth
    at all, not the pixels that scatter over the floor; nearer ones keep theirs, and C_S
    (Eq. 11: left-right inconsistent pixels) does not change."""
    assert macf.disparity_floor(0.25, 0.05) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="max_rel_error"):
        macf.disparity_floor(0.25, 0.0)
    left, right = scene["left"], scene["right"]
    boxes = _truth_boxes(left)
    wins = [macf.object_crop(b, 0.1, W, H) for b in boxes]
    sds = macf.stereo_depths(left.image, right.image, wins, StereoMatcher("jetson_fast"),
                             FX, B)
    max_m = FX * B / macf.disparity_floor(0.25, 0.25 / 7.0)  # 80 m
    for i, (sd, win) in enumerate(zip(sds, wins, strict=True)):
        box = macf.box_window(boxes[i], W, H)
        cut = macf.stereo_within(sd, win, box, max_m)
        assert cut.confidence == sd.confidence
        before = macf.robust_depth(macf._inner(sd.depth, win, box))
        if TARGETS[i]["id"] == "far":
            assert before > 85.0  # it had one
            per_pixel = np.where(sd.depth <= max_m, sd.depth, np.nan)
            assert np.isfinite(macf.robust_depth(macf._inner(per_pixel, win, box)))
            assert not np.isfinite(cut.depth).any()
        else:
            assert cut is sd


# --- the object-level fused depth (our deviation from the per-pixel Eq. 8) ------------------
def test_fuse_object_depth_weights_each_source_by_its_own_error() -> None:
    lidar = macf.SourceDepth(100.0, 0.1, 40)
    stereo = macf.SourceDepth(100.5, 0.3, 2000)
    # inverse variance: weights 100 and 11.1 -> 100 + 0.5 * 11.1 / 111.1
    assert macf.fuse_object_depth(lidar, stereo) == pytest.approx(100.05, abs=1e-9)
    # further apart than 3 combined sigmas: the LiDAR's, not a blend of two surfaces
    assert macf.fuse_object_depth(lidar, macf.SourceDepth(103.0, 0.3, 2000)) == 100.0
    # a stray return or two is no LiDAR depth: the stereo's
    assert macf.fuse_object_depth(macf.SourceDepth(60.0, 0.02, 2), stereo) == 100.5
    none = macf.SourceDepth(float("nan"), float("inf"), 0)
    assert macf.fuse_object_depth(lidar, none) == 100.0
    assert macf.fuse_object_depth(none, stereo) == 100.5
    assert np.isnan(macf.fuse_object_depth(none, none))


def test_source_depths_and_their_error_models() -> None:
    win, box = macf.Window(0, 0, 20, 10), macf.Window(2, 1, 18, 9)
    d_l = np.full((10, 20), np.nan, np.float32)
    d_l[2, 3:13] = np.linspace(39.0, 41.0, 10)  # ten voxels on a hull 2 m deep
    d_l[0, 0] = 5.0  # in the margin: not the object's
    lo = macf.lidar_object_depth(d_l, win, box)
    assert lo.n == 10
    assert lo.depth == pytest.approx(40.0, abs=1e-5)
    spread = 1.2533 * np.std(np.linspace(39.0, 41.0, 10)) / np.sqrt(10)
    assert lo.sigma == pytest.approx(np.hypot(spread, macf.LIDAR_RANGE_SIGMA_M), rel=1e-4)
    d_s = np.full((10, 20), 50.0, np.float32)
    so = macf.stereo_object_depth(d_s, win, box, FX, B, 0.25)
    assert so.n == box.width * box.height
    assert so.depth == pytest.approx(50.0)
    assert so.sigma == pytest.approx(2500 * 0.25 / (FX * B))  # not divided by the pixels
    empty = macf.lidar_object_depth(np.full((10, 20), np.nan, np.float32), win, box)
    assert empty.n == 0
    assert np.isnan(empty.depth)
    assert empty.sigma == np.inf


def test_object_depths_fused_is_object_level_and_keeps_the_papers_eq8(scene) -> None:
    """On the rendered pair + XT32: the object-level fused depth is within the LiDAR's 1 %,
    the per-pixel Eq. 8 map's (``fused_eq8``, the stereo's) within the stereo's 4 %."""
    rig = _rig()
    left, right = scene["left"], scene["right"]
    view = macf.lidar_view(scene["xyz"], None, scene["t_ns"], rig, scene["t_ns"], None)
    depths = macf.object_depths(_truth_boxes(left), left.image, right.image, view, rig,
                                StereoMatcher("jetson_fast"))
    for i, d in enumerate(depths):
        truth = float(np.median(left.depth[left.mask == i]))
        assert abs(d.fused - truth) < 0.01 * truth, (TARGETS[i]["id"], d, truth)
        assert abs(d.fused_eq8 - truth) < 0.04 * truth, (TARGETS[i]["id"], d, truth)
        assert d.n_lidar >= macf.MIN_LIDAR_POINTS
        assert d.sigma_lidar < d.sigma_stereo
