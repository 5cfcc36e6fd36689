"""The "mid" strategy (paper 000, M-ACF) on a rendered stereo pair and XT32 frame, through
the shipped ONNX detector: fused detections where the targets are, stereo-only depth when
the LiDAR has nothing, and check-config's refusal of a stereo field on a mono camera."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from edge.config import Mount, PerceptionConfig, StrategySpec, VesselConfig, validate_config
from edge.errors import ConfigError
from edge.messages import Bundle, ImageFrame, NavState, PointCloud
from edge.perception.detection2d import Box2D
from edge.plugins import build_registry
from edge.strategy import StageClock
from plugins.detectors.onnx_detector import make_detector
from plugins.strategies.mid import MidOptions, MidStrategy
from tests.test_macf import CAM_MOUNT, LIDAR_MOUNT, TARGETS, _rig, render_scene


@pytest.fixture(scope="module")
def scene() -> dict:
    return render_scene(TARGETS)


@pytest.fixture(scope="module")
def strategy() -> MidStrategy:
    rig = _rig()
    spec = StrategySpec("mid", MidOptions(stereo="stereo_bow", classify=False,
                                          pipeline="inline"),
                        PerceptionConfig(), VesselConfig(), {"lidar_bow": LIDAR_MOUNT},
                        cameras={"stereo_bow": rig}, detectors={"detector": make_detector({})})
    return MidStrategy(spec)


def _bundle(scene: dict, with_lidar: bool = True) -> Bundle:
    t = scene["t_ns"]
    xyz = (scene["xyz"] - LIDAR_MOUNT.translation()).astype(np.float32)  # body -> sensor
    n = len(xyz)
    clouds = {"lidar_bow": PointCloud("lidar_bow", t, xyz, np.full(n, t, np.int64),
                                      np.asarray(scene["refl"], np.float32),
                                      np.zeros(n, np.uint16), np.zeros(n, np.uint8))}
    images = {f"stereo_bow/{side}": ImageFrame(f"stereo_bow/{side}", t, scene[side].image,
                                               "bgr8", frame_id=1)
              for side in ("left", "right")}
    return Bundle(t, clouds if with_lidar else {}, None, images=images)


def _match(dets: list, centres: np.ndarray) -> dict[int, Any]:
    """The detection nearest each truth centre (within 15 % of its range)."""
    out = {}
    for i, c in enumerate(centres):
        rng = float(np.hypot(c[0], c[1]))
        near = [d for d in dets if np.hypot(*(d.position[:2] - c[:2])) < 0.15 * rng]
        if near:
            out[i] = min(near, key=lambda d: np.hypot(*(d.position[:2] - c[:2])))
    return out


def test_mid_level_fuses_each_target_at_its_place(scene: dict, strategy: MidStrategy) -> None:
    bundle = _bundle(scene)
    q = strategy.select_level(bundle)
    assert strategy.levels[q].name == "mid"
    clock = StageClock()
    dets = strategy.process(bundle, q, clock)
    assert {"detect", "lidar_depth", "stereo", "fuse", "cluster"} <= set(clock.costs)
    found = _match(dets, scene["centres"])
    assert set(found) == {0, 1, 2}, dets
    for i, d in found.items():
        truth = scene["centres"][i]
        rng = float(np.hypot(truth[0], truth[1]))
        assert d.source == "fused", (TARGETS[i]["id"], d)
        assert d.camera == "stereo_bow"
        # the 60 m boat is seen end-on: half its hull hidden behind its near end
        tol = 0.08 if TARGETS[i]["id"] == "mid" else 0.03
        assert np.hypot(*(d.position[:2] - truth[:2])) < tol * rng, (TARGETS[i]["id"], d)
        assert d.sigma_m < 0.05 * rng
    # nothing false: every detection is one of the three targets
    assert len(dets) == len(found), dets


def test_without_lidar_points_the_depth_is_the_stereo_alone(scene: dict,
                                                            strategy: MidStrategy) -> None:
    bundle = _bundle(scene)
    empty = Bundle(bundle.t_ns, {"lidar_bow": _empty_cloud(bundle)}, None,
                   images=bundle.images)
    q = strategy.select_level(empty)
    assert strategy.levels[q].name == "mid"
    dets = strategy.process(empty, q, StageClock())
    found = _match(dets, scene["centres"])
    assert set(found) == {0, 1, 2}, dets
    for i, d in found.items():
        truth = scene["centres"][i]
        rng = float(np.hypot(truth[0], truth[1]))
        assert d.source == "fused"
        # the stereo error model at the object's distance from the camera
        z = float(np.linalg.norm(d.centroid - np.asarray(strategy.stereo.pose[1])))
        expect = z ** 2 * 0.25 / (strategy.stereo.focal_px * strategy.stereo.baseline_m)
        assert d.sigma_m == pytest.approx(expect, rel=0.1)
        # stereo alone is looser: at 30 m the near boat's box takes in textured sea, whose
        # depths pull the mode off the hull's centre (2.5 m across, seen)
        assert np.hypot(*(d.position[:2] - truth[:2])) < 0.1 * rng, (TARGETS[i]["id"], d)


def _empty_cloud(bundle: Bundle) -> PointCloud:
    z = np.zeros(0)
    return PointCloud("lidar_bow", bundle.t_ns, z.reshape(0, 3).astype(np.float32),
                      z.astype(np.int64), z.astype(np.float32), z.astype(np.uint16),
                      z.astype(np.uint8))


def test_without_the_stereo_pair_the_level_drops(scene: dict, strategy: MidStrategy) -> None:
    bundle = _bundle(scene)
    del bundle.images["stereo_bow/right"]
    assert strategy.levels[strategy.select_level(bundle)].name != "mid"


CAMINFO = """image_width: 640
image_height: 480
camera_name: eo
camera_matrix: {rows: 3, cols: 3, data: [750, 0, 320, 0, 750, 240, 0, 0, 1]}
distortion_model: plumb_bob
distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}
"""


def test_check_config_rejects_stereo_pointed_at_a_mono_camera(tmp_path: Any) -> None:
    cal = tmp_path / "eo.yaml"
    cal.write_text(CAMINFO)
    data = {"sensors": {"lidar_bow": {"driver": "hesai_xt32"},
                        "eo": {"driver": "camera", "url": "http://127.0.0.1:1/s",
                               "calibration": str(cal)}},
            "fusion": {"strategy": "mid", "master": "lidar_bow",
                       "options": {"stereo": "eo", "detector": {"plugin": "onnx"}}}}
    with pytest.raises(ConfigError) as err:
        validate_config(data, build_registry())
    paths = {p.path: p.expected for p in err.value.problems}
    assert "mono camera" in paths["fusion.options.stereo"]


def _with_mono(scene: dict, threads: int) -> tuple[MidStrategy, Bundle]:
    """A mid strategy with a mono detection camera beside the pair (the left eye's view,
    its own stream), and a bundle holding all three images."""
    from edge.perception.camera_rig import mono_rig

    pair = _rig()
    mono = mono_rig("eo_bow", CAM_MOUNT, pair.model)
    spec = StrategySpec("mid", MidOptions(stereo="stereo_bow", cameras=["eo_bow"],
                                          classify=False, threads=threads,
                                          pipeline="inline"),
                        PerceptionConfig(), VesselConfig(), {"lidar_bow": LIDAR_MOUNT},
                        cameras={"stereo_bow": pair, "eo_bow": mono},
                        detectors={"detector": make_detector({})})
    bundle = _bundle(scene)
    bundle.images["eo_bow"] = ImageFrame("eo_bow", bundle.t_ns, scene["left"].image, "bgr8",
                                         frame_id=1)
    return MidStrategy(spec), bundle


def test_a_mono_camera_seeing_what_the_pair_sees_is_not_detected_at_mid(scene: dict) -> None:
    """The mono camera has the left eye's view: no LiDAR point lies in it outside the pair's
    image, so a box of it could add nothing and its detector does not run."""
    strategy, bundle = _with_mono(scene, threads=1)
    q = strategy.select_level(bundle)
    assert strategy.levels[q].name == "mid"
    dets = strategy.process(bundle, q, StageClock())
    assert set(strategy._box_cache) == {"stereo_bow/left"}
    assert {d.camera for d in dets} == {"stereo_bow"}
    assert len(dets) == 3, dets
    # without the pair the mono camera serves the late level
    del bundle.images["stereo_bow/right"]
    q = strategy.select_level(bundle)
    assert strategy.levels[q].name == "late"
    dets = strategy.process(bundle, q, StageClock())
    assert "eo_bow" in strategy._box_cache
    assert "eo_bow" in {d.camera for d in dets}


def test_threads_run_the_detector_beside_the_lidar_with_the_same_result(scene: dict) -> None:
    serial, bundle = _with_mono(scene, threads=1)
    pooled, _ = _with_mono(scene, threads=2)
    for name in ("mid", "late"):
        if name == "late":
            del bundle.images["stereo_bow/right"]
        got = {}
        for s in (serial, pooled):
            q = s.select_level(bundle)
            assert s.levels[q].name == name
            clock = StageClock()
            got[s.options.threads] = sorted(tuple(np.round(d.position, 3))
                                            for d in s.process(bundle, q, clock))
            # the detector timed in its own thread; the tick's wait for it beside it
            assert "detect" in clock.costs
            assert ("detect_wait" in clock.costs) == (s.options.threads > 1), clock.costs
        assert got[1], name
        assert got[1] == got[2], name


def test_a_second_box_on_an_object_another_box_claimed_adds_nothing(
        scene: dict, strategy: MidStrategy) -> None:
    """Two boxes on the 60 m boat (the detector's box and a looser, weaker one): the first
    claims its LiDAR cluster, the second is a duplicate and reports nothing (as late fusion
    drops it), neither beside it nor as a camera-only target."""
    from tests.test_macf import _truth_boxes

    bundle = _bundle(scene)
    frame = strategy.lidar_frame(bundle, StageClock())
    x0, y0, x1, y1 = _truth_boxes(scene["left"])[1]
    tight = Box2D(x0, y0, x1, y1, 0.9, 0, "motor_boat")
    loose = Box2D(x0 - 4, y0 - 3, x1 + 4, y1 + 3, 0.5, 0, "motor_boat")
    dets, used, none = strategy.fuse_stereo(bundle, frame, strategy.stereo, [tight, loose],
                                            StageClock())
    assert len(dets) == 1, dets
    assert used
    assert not none
    centre = scene["centres"][1]
    assert np.hypot(*(dets[0].position[:2] - centre[:2])) < 0.08 * 60.0


FAR = [{"id": "far_ship", "class": "ship", "position": {"range": 150.0, "bearing_deg": 0},
        "course_deg": 80.0, "size": {"length": 30.0, "width": 8.0, "height": 10.0}}]


def test_past_the_stereo_floor_a_box_without_lidar_is_camera_only() -> None:
    """A ship at 150 m on the 0.75 m x 750 px pair is 3.75 px of disparity, under the
    5 px floor of a 5 % depth error at sigma_d 0.25 px: with no LiDAR point on it mid does
    not report a stereo depth as a fused target; its box is a camera-only one."""
    far = render_scene(FAR)
    rig = _rig()
    # camera-only ranges at 150 m from 3.4 m up are +-50 m even with the attitude measured:
    # allowed here, where the point is what mid does past its stereo floor
    spec = StrategySpec("mid", MidOptions(stereo="stereo_bow", classify=False,
                                          camera_only_max_error=1.0, pipeline="inline"),
                        PerceptionConfig(), VesselConfig(), {"lidar_bow": LIDAR_MOUNT},
                        cameras={"stereo_bow": rig}, detectors={"detector": make_detector({})})
    strategy = MidStrategy(spec)
    bundle = _bundle(far)
    nav = NavState(bundle.t_ns, 63.44, 10.40, 0.0, 0.0, attitude_sensor="ins")
    empty = Bundle(bundle.t_ns, {"lidar_bow": _empty_cloud(bundle)}, nav,
                   images=bundle.images)
    q = strategy.select_level(empty)
    assert strategy.levels[q].name == "mid"
    boxes = strategy.boxes(empty, rig, StageClock())
    assert boxes, "the detector sees the ship"
    dets = strategy.process(empty, q, StageClock())
    assert dets, "the box still reports the ship, camera-only"
    assert {d.source for d in dets} == {"camera"}, dets


def test_a_box_on_part_of_a_hull_is_placed_with_the_lidar_object_it_claims(
        scene: dict, strategy: MidStrategy) -> None:
    """The detector boxed the left half of the 20 m ship at 100 m (a long hull is often
    boxed in parts): its fused pixels are half the hull, the LiDAR cluster it claims is the
    whole; the position is the whole object's (a half-hull's centre moves from tick to tick
    with the box, and its track never confirms)."""
    from tests.test_macf import _truth_boxes

    bundle = _bundle(scene)
    frame = strategy.lidar_frame(bundle, StageClock())
    x0, y0, x1, y1 = _truth_boxes(scene["left"])[2]
    half = Box2D(x0, y0, (x0 + x1) / 2, y1, 0.9, 0, "ship")
    dets, used, _ = strategy.fuse_stereo(bundle, frame, strategy.stereo, [half], StageClock())
    assert len(dets) == 1
    assert used
    whole = frame.detections[next(iter(used))]
    centre = scene["centres"][2]
    err = float(np.hypot(*(dets[0].position[:2] - centre[:2])))
    assert err < np.hypot(*(whole.position[:2] - centre[:2])) + 1.0, (err, whole.position)
    assert err < 2.0, dets[0].position


def _pipelined(pipeline: str) -> MidStrategy:
    spec = StrategySpec("mid", MidOptions(stereo="stereo_bow", classify=False,
                                          pipeline=pipeline),
                        PerceptionConfig(), VesselConfig(), {"lidar_bow": LIDAR_MOUNT},
                        cameras={"stereo_bow": _rig()}, detectors={"detector": make_detector({})})
    return MidStrategy(spec)


def _later(bundle: Bundle, k: int) -> Bundle:
    """The bundle's frames k ticks (100 ms each) later: the same LiDAR frame and pair, new
    frame ids (a still scene, no poses)."""
    dt = k * 100_000_000
    images = {s: ImageFrame(s, f.t_ns + dt, f.image, "bgr8", frame_id=f.frame_id + k)
              for s, f in bundle.images.items()}
    return Bundle(bundle.t_ns + dt, bundle.clouds, None, images=images)


def _positions(dets: list) -> list[tuple[float, ...]]:
    return sorted(tuple(np.round(d.position, 3)) for d in dets if d.source == "fused")


@pytest.mark.parametrize("pipeline", ["previous", "threaded"])
def test_pipelined_mid_fuses_the_previous_pairs_crops_off_the_tick(
        scene: dict, strategy: MidStrategy, pipeline: str) -> None:
    """The detector and the crops' SGBM leave the tick: the tick after the pair's fuses the
    same detections inline mode gives, and its own stages hold neither."""
    bundle = _bundle(scene)
    want = _positions(strategy.process(bundle, strategy.select_level(bundle), StageClock()))
    assert len(want) == 3
    s = _pipelined(pipeline)
    q = s.select_level(bundle)
    first = s.process(bundle, q, StageClock())
    assert all(d.source == "lidar" for d in first)  # no finished camera result yet
    assert s.levels[q].name == "lidar"  # and the tick says what ran
    if pipeline == "threaded":
        s.camera_worker.wait_idle(60.0)  # a tick never waits: let the worker finish here
    clock = StageClock()
    later = _later(bundle, 1)
    q = s.select_level(later)
    assert s.levels[q].name == "mid"
    got = s.process(later, q, clock)
    assert _positions(got) == want
    assert len(got) == 3  # nothing beside the three fused targets
    assert not {"detect", "detect_wait", "stereo"} & set(clock.costs), clock.costs
    assert {"lidar_depth", "fuse", "cluster"} <= set(clock.costs)
    assert s.status()["camera_results_used"] == 1
    s.camera_worker.wait_idle(60.0)
    s.camera_worker.close()


def test_a_pipelined_mid_tick_names_what_its_fresh_results_allow() -> None:
    s = _pipelined("previous")
    rig, fresh = s.stereo, object()  # a finished result (the rule reads only its presence)
    assert s.level_ran("mid", [(rig, "stereo", fresh), (rig, "boxes", None)]) == "mid"
    # no fresh crops: only the thermal camera's hot spots are fused beside the LiDAR
    assert s.level_ran("mid", [(rig, "stereo", None), (rig, "boxes", fresh)]) == "late"
    assert s.level_ran("mid", [(rig, "stereo", None), (rig, "boxes", None)]) == "lidar"
    assert s.level_ran("late", [(rig, "boxes", None)]) == "lidar"
    s.camera_worker.close()


def test_a_box_past_the_stereo_floor_keeps_the_lidars_error_not_the_stereos(
        scene: dict) -> None:
    """With the stereo floor at 12.5 px (2 % at sigma_d 0.25 px: none past 45 m on this
    pair) the 60 m and 100 m boats' boxes have no stereo depth: their positions are the
    LiDAR's, so is their error (LiDAR-grade, 0), not the stereo model's. The tracker widens
    its gate and fragment reach by 3 sigma: a stereo sigma of metres on them (5 m at
    100 m in the harness's fog) made a boat beside one a "fragment" with no track of its
    own."""
    spec = StrategySpec("mid", MidOptions(stereo="stereo_bow", classify=False,
                                          stereo_max_error=0.02, pipeline="inline"),
                        PerceptionConfig(), VesselConfig(), {"lidar_bow": LIDAR_MOUNT},
                        cameras={"stereo_bow": _rig()},
                        detectors={"detector": make_detector({})})
    strategy = MidStrategy(spec)
    bundle = _bundle(scene)
    q = strategy.select_level(bundle)
    assert strategy.levels[q].name == "mid"
    found = _match(strategy.process(bundle, q, StageClock()), scene["centres"])
    assert {1, 2} <= set(found)
    for i in (1, 2):
        d = found[i]
        assert d.source == "fused", (TARGETS[i]["id"], d)
        assert d.sigma_m == 0.0, (TARGETS[i]["id"], d.sigma_m)
    # the near boat, inside the floor, keeps its stereo share of the error
    assert 0.0 < found[0].sigma_m < 0.05 * 30.0


WIDE = [{"id": "beside", "class": "motor_boat", "position": {"range": 35.0, "bearing_deg": 32},
         "course_deg": 0.0},
        {"id": "ahead", "class": "motor_boat", "position": {"range": 45.0, "bearing_deg": -3},
         "course_deg": 90.0}]
WIDE_FX = 400.0  # the mono camera's: 77 deg across, the pair's 46
MONO_MOUNT = Mount(x=2.2, z=-3.2)


def _mono_view(targets: list[dict], t_ns: int) -> Any:
    """The mono bow camera's view of ``render_scene``'s world at ``t_ns``."""
    from simulators.camera import CameraSim, CameraSimOptions
    from simulators.clock import NS, SimClock
    from simulators.device import SimDeviceSpec
    from simulators.runner import parse_scenario
    from simulators.world import World

    scenario = {"origin": {"lat": 54.0, "lon": 10.0},
                "own_ship": {"speed_mps": 0.0, "heading_deg": 0.0},
                "water": {"wave_height_m": 0.0}, "targets": targets}
    clock = SimClock(1_750_000_000 * NS, speed=0)
    world = World(parse_scenario(scenario), clock.start_ns)
    cam = CameraSim(SimDeviceSpec("eo_bow", "camera", MONO_MOUNT, None, CameraSimOptions(
        width=640, height=480, fx=WIDE_FX, fy=WIDE_FX, glare=False)), world, clock)
    return cam.render(t_ns)[0]


def test_at_mid_a_wider_mono_camera_fuses_the_boat_the_pair_does_not_see() -> None:
    """A boat at 32 deg to starboard is inside the 77 deg bow camera but outside the 46 deg
    pair, and (as fog leaves a boat in the harness's 06_harbour_fog) only 4 of its returns
    reach the LiDAR: too few for a cluster, enough for a box. At level mid its box is fused
    late with them (as the late strategy does); before, nothing found it for 50 ticks. The
    boat ahead, inside both views, is the pair's alone (the mono box on it adds nothing)."""
    from edge.perception.camera_model import CameraModel
    from edge.perception.camera_rig import mono_rig

    scene = render_scene(WIDE)
    beside = np.flatnonzero(scene["label"] == 0)
    assert len(beside) > 20
    keep = np.ones(len(scene["xyz"]), bool)
    keep[beside] = False
    keep[beside[len(beside) // 2:len(beside) // 2 + 4]] = True  # 4 adjacent returns
    scene = {**scene, "xyz": scene["xyz"][keep], "refl": np.asarray(scene["refl"])[keep]}
    mono_img = _mono_view(WIDE, scene["t_ns"])
    K = np.array([[WIDE_FX, 0, 320], [0, WIDE_FX, 240], [0, 0, 1]])
    mono = mono_rig("eo_bow", MONO_MOUNT, CameraModel(K, np.zeros(5), 640, 480, "eo"))
    pair = _rig()
    spec = StrategySpec("mid", MidOptions(stereo="stereo_bow", cameras=["eo_bow"],
                                          classify=False, pipeline="inline"),
                        PerceptionConfig(), VesselConfig(), {"lidar_bow": LIDAR_MOUNT},
                        cameras={"stereo_bow": pair, "eo_bow": mono},
                        detectors={"detector": make_detector({})})
    strategy = MidStrategy(spec)
    bundle = _bundle(scene)
    bundle.images["eo_bow"] = ImageFrame("eo_bow", bundle.t_ns, mono_img.image, "bgr8",
                                         frame_id=1)
    q = strategy.select_level(bundle)
    assert strategy.levels[q].name == "mid"
    assert len(strategy.boxes(bundle, mono, StageClock())) == 2  # both in the wide view
    dets = strategy.process(bundle, q, StageClock())
    found = _match(dets, scene["centres"])
    assert set(found) == {0, 1}, dets
    assert (found[0].source, found[0].camera) == ("fused", "eo_bow"), found[0]
    assert (found[1].source, found[1].camera) == ("fused", "stereo_bow"), found[1]
    assert len(dets) == 2, dets  # no second report of the boat ahead


def test_outside_view_keeps_the_mono_boxes_past_the_pairs_image() -> None:
    """The 77 deg camera's boxes at 0 deg and 20 deg off its axis are inside the 46 deg
    pair's image, one at 30 deg is not (nor one far above the horizon)."""
    from edge.perception.camera_model import CameraModel
    from edge.perception.camera_rig import mono_rig
    from plugins.strategies.mid import outside_view

    K = np.array([[WIDE_FX, 0, 320], [0, WIDE_FX, 240], [0, 0, 1]])
    mono = mono_rig("eo_bow", MONO_MOUNT, CameraModel(K, np.zeros(5), 640, 480, "eo"))

    def box(deg: float, v: float = 240.0) -> Box2D:
        u = 320 + WIDE_FX * np.tan(np.radians(deg))
        return Box2D(u - 5, v - 5, u + 5, v + 5, 0.9, 0, "motor_boat")

    boxes = [box(0), box(20), box(-20), box(30), box(-30), box(0, 5.0)]
    assert outside_view(boxes, mono, _rig()) == [boxes[3], boxes[4], boxes[5]]
    assert outside_view([], mono, _rig()) == []
