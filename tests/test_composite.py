"""Paper 003's composite on a rendered scene: the simulated XT32's points, a visual camera and
a thermal camera 0.3 m to starboard with its own lens (640x512, fx 800, barrel distortion),
all rendering one world. Each channel is checked against the renders' ground truth (target
masks and depths of the visual view), not against the function itself.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.config import Mount
from edge.messages import ImageFrame
from edge.perception.camera_model import CameraModel
from edge.perception.camera_rig import mono_rig
from edge.perception.composite import (
    CompositeBuilder,
    CompositeOptions,
    composite_image,
    parallax_px,
)
from edge.perception.projection import body_to_optical, project_points
from simulators.camera import CameraSim, CameraSimOptions
from simulators.clock import NS, SimClock
from simulators.device import SimDeviceSpec
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
from simulators.runner import parse_scenario
from simulators.world import World, attitude_matrix

LIDAR_MOUNT = Mount(x=2.0, z=-2.5)
VISUAL_MOUNT = Mount(x=2.2, z=-3.2)  # the harbour's bow camera
THERMAL_MOUNT = Mount(x=2.2, y=0.3, z=-3.2)  # beside it, 0.3 m to starboard
W, H, FX = 640, 480, 500.0
TW, TH, TFX = 640, 512, 800.0
TDIST = (-0.1, 0.02, 0.0, 0.0, 0.0)
D_MAX = 200.0

SCENARIO = {
    "origin": {"lat": 54.0, "lon": 10.0},
    "own_ship": {"speed_mps": 0.0, "heading_deg": 0.0},
    "water": {"wave_height_m": 0.0, "return_probability": 0.0},
    "targets": [
        {"id": "near", "class": "motor_boat", "position": {"north": 18.0, "east": -1.0},
         "course_deg": 30.0},
        {"id": "mid", "class": "sailing_boat", "position": {"north": 40.0, "east": 4.0},
         "course_deg": 0.0},
        {"id": "far", "class": "ship", "position": {"north": 120.0, "east": 10.0},
         "course_deg": 90.0, "size": {"length": 40.0, "width": 7.0, "height": 12.0}},
    ],
}


@pytest.fixture(scope="module")
def scene():
    clock = SimClock(1_750_000_000 * NS, speed=0)
    world = World(parse_scenario(SCENARIO), clock.start_ns)
    lidar = HesaiXt32Sim(SimDeviceSpec("lidar_bow", "hesai_xt32", LIDAR_MOUNT, None,
                                       Xt32SimOptions(rpm=600, return_mode="last",
                                                      range_noise_m=0.0)), world, clock)
    xyz, _, label = lidar.labelled_points(lidar.render_frame(1))
    t = lidar.rev_start_ns(1)

    def render(name, mount, **opts):
        cam = CameraSim(SimDeviceSpec(name, "camera", mount, None, CameraSimOptions(**opts)),
                        world, clock)
        return cam.render(t)[0]

    visual = render("eo", VISUAL_MOUNT, width=W, height=H, fx=FX, fy=FX, glare=False)
    lens = dict(zip(("k1", "k2", "p1", "p2", "k3"), TDIST, strict=True))
    raw = render("ir", THERMAL_MOUNT, mode="thermal16", **lens)
    # a fixed AGC span around the scene (an AGC stretches the scene's histogram)
    agc = render("ir", THERMAL_MOUNT, mode="thermal8", thermal8_low_k=275.0,
                 thermal8_high_k=300.0, **lens)
    ref = mono_rig("eo", VISUAL_MOUNT, CameraModel(
        [[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]], np.zeros(5), W, H, "eo"))
    ir = mono_rig("ir", THERMAL_MOUNT, CameraModel(
        [[TFX, 0, TW / 2], [0, TFX, TH / 2], [0, 0, 1]], np.array(TDIST), TW, TH, "ir"),
        kind="thermal")
    return {"xyz": xyz[label >= 0], "label": label[label >= 0], "t": t, "visual": visual,
            "raw": raw, "agc": agc, "ref": ref, "ir": ir, "world": world}


def frames(s, thermal="raw"):
    vis = ImageFrame("eo", s["t"], s["visual"].image, "bgr8")
    if thermal == "raw":
        th = ImageFrame("ir", s["t"], s["raw"].image, "mono16", radiometric=(0.01, 0.0))
    else:
        th = ImageFrame("ir", s["t"], s["agc"].image, "mono8")
    return vis, th


def build(s, thermal="raw", options=None, points=True):
    vis, th = frames(s, thermal)
    return CompositeBuilder(s["ref"], s["ir"], options)(
        vis, thermal=th, points_body=s["xyz"] if points else None, points_t_ns=s["t"])


def test_lidar_channel_on_each_target_with_depth_order(scene):
    comp = build(scene)
    r = comp.channel("lidar").astype(float)
    mask, depth = scene["visual"].mask, scene["visual"].depth
    seen = []
    for i, target in enumerate(scene["world"].targets):
        core = cv2.erode((mask == i).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert core.sum() > 30, target.id
        on = core & (r > 0)
        # (the far ship's 12 m at 114 m: a handful of beams 1 degree apart)
        share = on.mean() / core.mean()
        assert share > (0.9 if i < 2 else 0.6), f"{target.id}: R covers {share:.0%} of it"
        # R read back as depth agrees with the render's depth of the target's own pixels
        d = D_MAX * (1.0 - np.median(r[on]) / 255.0)
        truth = float(np.median(depth[core]))
        assert abs(d - truth) < 0.05 * truth + 1.0, (target.id, d, truth)
        seen.append(np.median(r[on]))
    assert seen[0] > seen[1] > seen[2]  # near is bright
    # the sky well away from every target gets no LiDAR
    far_from = cv2.dilate((mask >= 0).astype(np.uint8), np.ones((41, 41), np.uint8)) == 0
    sky = far_from & np.isinf(depth)
    assert sky.sum() > 10000
    assert not r[sky].any()


def _shift_px(g: np.ndarray, mask: np.ndarray, i: int) -> int:
    """The horizontal shift (px) that best lays target ``i``'s visual mask onto the hot
    pixels around it (other targets' pixels left out)."""
    own = mask == i
    around = cv2.dilate(own.astype(np.uint8), np.ones((1, 61), np.uint8)) > 0
    around &= ~(cv2.dilate(((mask >= 0) & ~own).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    hot = (g > 0) & around
    def iou(s: int) -> float:
        moved = np.roll(own, s, axis=1) & around
        return (moved & hot).sum() / max((moved | hot).sum(), 1)
    return max(range(-20, 21), key=iou)


def test_thermal_channel_lands_on_warm_hulls_after_reprojection(scene):
    comp = build(scene)
    g = comp.channel("thermal")
    assert set(np.unique(g)) <= {0, 255}
    mask = scene["visual"].mask
    near = mask == 0
    # hot pixels around the near boat (not on the others) are the boat's, within 2 px of its
    # visual mask, and cover it
    around = cv2.dilate(near.astype(np.uint8), np.ones((41, 41), np.uint8)) > 0
    around &= ~(cv2.dilate((mask > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    grown = cv2.dilate(near.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    hot = (g > 0) & around
    assert hot.sum() > 100
    assert (hot & grown).sum() / hot.sum() > 0.95
    core = cv2.erode(near.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert (g[core] > 0).mean() > 0.8
    assert abs(_shift_px(g, mask, 0)) <= 1
    # the mid hull too (the ship far out is in the thermal view's edge and cooler: not asserted)
    mid_core = cv2.erode((mask == 1).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert (g[mid_core] > 0).mean() > 0.6


def test_plane_only_warp_misregisters_the_near_boat_by_its_parallax(scene):
    """Without the LiDAR's depth the 12 m boat is warped as if at 50 m: its thermal image sits
    the parallax to port (the thermal camera is to starboard), which the depth-aware warp
    removes."""
    g = build(scene, points=False).channel("thermal")
    near = scene["visual"].mask == 0
    off = _shift_px(g, scene["visual"].mask, 0)
    depth = float(np.median(scene["visual"].depth[near]))
    expected = FX * 0.3 * (1 / depth - 1 / 50.0)
    assert off == pytest.approx(-expected, abs=1.5)
    assert expected > 6.0
    assert float(parallax_px(scene["ref"], scene["ir"], depth, 50.0)[0, 0]) == \
        pytest.approx(expected, rel=0.05)


def test_agc_thermal_binarised_at_128(scene):
    comp = build(scene, thermal="agc")
    g = comp.channel("thermal")
    assert "thermal" in comp.present
    assert "p > 128" in comp.notes["thermal"]
    near = scene["visual"].mask == 0
    core = cv2.erode(near.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert (g[core] > 0).mean() > 0.8
    # the sea below the horizon, away from the targets, is under 128 in this AGC span
    sea = np.isfinite(scene["visual"].depth) & (scene["visual"].mask < 0)
    sea &= cv2.dilate((scene["visual"].mask >= 0).astype(np.uint8),
                      np.ones((41, 41), np.uint8)) == 0
    assert (g[sea] > 0).mean() < 0.01
    # and a higher threshold keeps only the hottest (the engine) pixels
    hotter = build(scene, thermal="agc", options=CompositeOptions(agc_threshold=250))
    h = hotter.channel("thermal") > 0
    assert 0 < h.sum() < (g > 0).sum() / 2
    assert (h & (g == 0)).sum() == 0


def test_visual_channel_is_the_grey_image(scene):
    comp = build(scene)
    grey = cv2.cvtColor(scene["visual"].image, cv2.COLOR_BGR2GRAY)
    assert np.array_equal(comp.channel("visual"), grey)
    assert np.array_equal(comp.image[:, :, 0], grey)  # B plane in OpenCV's BGR order
    assert comp.present == ("lidar", "thermal", "visual")


def test_dead_channels_are_blanked_and_reported(scene):
    vis, th = frames(scene)
    b = CompositeBuilder(scene["ref"], scene["ir"])
    full = b(vis, thermal=th, points_body=scene["xyz"], points_t_ns=scene["t"])
    no_th = b(vis, points_body=scene["xyz"], points_t_ns=scene["t"])
    assert no_th.present == ("lidar", "visual")
    assert no_th.notes["thermal"] == "no image"
    assert not no_th.channel("thermal").any()
    assert np.array_equal(no_th.channel("lidar"), full.channel("lidar"))
    no_vis = b(None, thermal=th, points_body=scene["xyz"], points_t_ns=scene["t"],
               t_ns=scene["t"])
    assert no_vis.present == ("lidar", "thermal")
    assert not no_vis.channel("visual").any()
    assert np.array_equal(no_vis.channel("thermal"), full.channel("thermal"))
    no_lidar = b(vis, thermal=th)
    assert no_lidar.present == ("thermal", "visual")
    assert not no_lidar.channel("lidar").any()
    assert no_lidar.notes["lidar"] == "no points"
    assert no_lidar.problems == {}
    alone = composite_image(scene["ref"], vis)
    assert alone.present == ("visual",)
    assert alone.notes["thermal"] == "no thermal camera"


def test_wrong_size_image_is_refused_naming_the_camera(scene):
    vis, th = frames(scene)
    small = ImageFrame("eo", vis.t_ns, cv2.resize(vis.image, (320, 240)), "bgr8")
    comp = CompositeBuilder(scene["ref"], scene["ir"])(small, thermal=th)
    assert "visual" not in comp.present
    assert not comp.channel("visual").any()
    assert "camera eo" in comp.problems["visual"]
    assert "320x240" in comp.problems["visual"]
    assert "thermal" in comp.present  # the others carry on
    # a thermal frame of the visual camera's size does not fit the thermal rig
    wrong = ImageFrame("ir", th.t_ns, th.image[:480], "mono16", radiometric=(0.01, 0.0))
    comp = CompositeBuilder(scene["ref"], scene["ir"])(vis, thermal=wrong)
    assert "camera ir" in comp.problems["thermal"]
    assert "640x480" in comp.problems["thermal"]
    assert "thermal" not in comp.present
    assert not comp.channel("thermal").any()


def test_radiometric_without_mapping_is_a_reported_blank(scene):
    vis, th = frames(scene)
    bare = ImageFrame("ir", th.t_ns, th.image, "mono16")  # radiometric: false in the driver
    comp = CompositeBuilder(scene["ref"], scene["ir"])(vis, thermal=bare)
    assert comp.present == ("visual",)
    assert "kelvin mapping" in comp.problems["thermal"]
    assert "ir" in comp.problems["thermal"]
    for mapping in ((0.0, 0.0), (float("nan"), 0.0), (0.01,), ("x", 0.0)):
        nonsense = ImageFrame("ir", th.t_ns, th.image, "mono16", radiometric=mapping)
        assert "not usable" in CompositeBuilder(scene["ref"], scene["ir"])(
            vis, thermal=nonsense).problems["thermal"]


def test_radiometric_threshold_follows_the_water_temperature(scene):
    estimated = build(scene)
    assert "median" in estimated.notes["thermal"]
    water = float(estimated.notes["thermal"].split("water ")[1].split(" K")[0])
    assert 280.0 < water < 287.0  # the sim's sea skin is 286.15 K, the sky it mirrors colder
    # a sea temperature above the hulls' leaves nothing warm
    warm_sea = build(scene, options=CompositeOptions(water_k=320.0, warm_margin_k=1.0))
    assert 0 < (warm_sea.channel("thermal") > 0).sum() < \
        (estimated.channel("thermal") > 0).sum() / 5


def test_parallax_table_shape_and_values(scene):
    err = parallax_px(scene["ref"], scene["ir"], [10.0, 50.0, 200.0], 50.0)
    assert err.shape == (3, 1)
    # a lateral baseline b: f b |1/z - 1/plane|
    for z, e in zip((10.0, 50.0, 200.0), err[:, 0], strict=True):
        assert e == pytest.approx(FX * 0.3 * abs(1 / z - 1 / 50.0), rel=0.02, abs=0.01)


def test_own_ship_turn_between_the_exposures_is_compensated():
    """The own ship turns 8 deg/s and the thermal frame is 80 ms after the visual one: 0.64 deg,
    about 5.6 reference px. With the nav poses the warp folds that in."""
    scenario = {**SCENARIO, "own_ship": {"speed_mps": 0.0, "heading_deg": 0.0,
                                         "turn_rate_deg_s": 8.0},
                "targets": [{"id": "yacht", "class": "sailing_boat",
                             "position": {"north": 35.0, "east": 0.0}, "course_deg": 90.0}]}
    clock = SimClock(1_750_000_000 * NS, speed=0)
    world = World(parse_scenario(scenario), clock.start_ns)
    t_vis = clock.start_ns + NS
    t_ir = t_vis + 80_000_000
    vis_view = CameraSim(SimDeviceSpec("eo", "camera", VISUAL_MOUNT, None, CameraSimOptions(
        width=W, height=H, fx=FX, fy=FX, glare=False)), world, clock).render(t_vis)[0]
    lens = dict(zip(("k1", "k2", "p1", "p2", "k3"), TDIST, strict=True))
    ir_view = CameraSim(SimDeviceSpec("ir", "camera", THERMAL_MOUNT, None, CameraSimOptions(
        mode="thermal16", **lens)), world, clock).render(t_ir)[0]

    def poses(t_ns):
        st = world.own_state(np.asarray(t_ns, np.int64))
        rot = np.stack([attitude_matrix(h, p, r) for h, p, r in
                        zip(st["heading"], st["pitch"], st["roll"], strict=True)])
        return rot, st["ned"]

    yacht = vis_view.mask == 0
    depth = float(np.median(vis_view.depth[yacht]))
    ref = mono_rig("eo", VISUAL_MOUNT, CameraModel(
        [[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]], np.zeros(5), W, H, "eo"))
    ir = mono_rig("ir", THERMAL_MOUNT, CameraModel(
        [[TFX, 0, TW / 2], [0, TFX, TH / 2], [0, 0, 1]], np.array(TDIST), TW, TH, "ir"),
        kind="thermal")
    b = CompositeBuilder(ref, ir, CompositeOptions(plane_m=depth))  # no parallax left
    vis = ImageFrame("eo", t_vis, vis_view.image, "bgr8")
    th = ImageFrame("ir", t_ir, ir_view.image, "mono16", radiometric=(0.01, 0.0))
    still = b(vis, thermal=th).channel("thermal")
    moved = b(vis, thermal=th, poses=poses).channel("thermal")
    assert (moved[yacht] > 0).mean() > 0.6
    assert abs(_shift_px(moved, vis_view.mask, 0)) <= 1
    turn_px = FX * np.radians(8.0 * 0.08)
    assert _shift_px(still, vis_view.mask, 0) == pytest.approx(-turn_px, abs=1.5)


def test_malformed_points_are_a_reported_blank(scene):
    vis, th = frames(scene)
    comp = CompositeBuilder(scene["ref"], scene["ir"])(
        vis, thermal=th, points_body=np.zeros((10, 4), np.float32), points_t_ns=scene["t"])
    assert comp.present == ("thermal", "visual")
    assert "(N, 3)" in comp.problems["lidar"]
    nan = np.full((5, 3), np.nan, np.float32)
    comp = CompositeBuilder(scene["ref"], scene["ir"])(vis, points_body=nan)
    assert "lidar" in comp.present
    assert not comp.channel("lidar").any()
    assert comp.notes["lidar"] == "5 points, 0 in view"


def test_thermal_field_of_view_in_the_reference_image(scene):
    """With every thermal pixel hot, G is set exactly where a reference pixel's ray meets the
    thermal image (the narrower 44 deg thermal view inside the 65 deg visual one): checked
    with project_points through the thermal rig's mount and lens."""
    vis, th = frames(scene)
    comp = CompositeBuilder(scene["ref"], scene["ir"], CompositeOptions(
        water_k=100.0, warm_margin_k=0.0))(vis, thermal=th)
    g = comp.channel("thermal") > 0
    v, u = np.mgrid[0:H, 0:W]
    ray = np.stack([(u.ravel() - W / 2) / FX, (v.ravel() - H / 2) / FX, np.ones(H * W)], 1)
    r, t = body_to_optical(VISUAL_MOUNT)
    body = (ray * 50.0 - t) @ r  # R^T (p - t), row-wise
    seen = project_points(body, scene["ir"].model, THERMAL_MOUNT).mask.reshape(H, W)
    assert 0.4 < seen.mean() < 0.8  # the thermal view covers part of the visual one
    assert (g != seen).mean() < 0.005
