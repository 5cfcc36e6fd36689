"""The "late" strategy on one simulated world: the XT32's returns and the bow camera's render
of the same instant, the shipped detector on the image. Every target in view comes out fused
with its class and LiDAR position; without the LiDAR the boxes come out camera-only at about
the right range; bad images and missing detectors degrade, never raise; ``edge check-config``
names bad references in the late options."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pytest

from edge.config import Mount, PerceptionConfig, StrategySpec, VesselConfig, validate_config
from edge.errors import ConfigError
from edge.messages import Bundle, ImageFrame, NavState, PointCloud
from edge.perception.camera_model import CameraModel
from edge.perception.camera_rig import mono_rig
from edge.perception.detection2d import DEFAULT_DETECTOR_MODEL
from edge.plugins import build_registry
from edge.strategy import StageClock
from plugins.detectors.onnx_detector import make_detector
from plugins.strategies.late import LateOptions, LateStrategy
from simulators.camera import CameraSim, CameraSimOptions
from simulators.clock import NS, SimClock
from simulators.device import SimDeviceSpec
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
from simulators.runner import parse_scenario
from simulators.world import World, attitude_matrix

pytestmark = pytest.mark.skipif(not DEFAULT_DETECTOR_MODEL.is_file(),
                                reason="the shipped detector model is not in this checkout")

LIDAR_MOUNT = Mount(x=2.0, z=-2.5)
CAM_MOUNT = Mount(x=1.5, y=0.3, z=-3.0, yaw=-5.0)
FX, W, H = 640.0, 640, 480
SCENARIO = {
    "origin": {"lat": 54.0, "lon": 10.0},
    "own_ship": {"speed_mps": 0.0, "heading_deg": 0.0},
    "water": {"wave_height_m": 0.0},
    "targets": [
        {"id": "boat", "class": "motor_boat", "position": {"north": 35.0, "east": -6.0},
         "course_deg": 70.0},
        {"id": "yacht", "class": "sailing_boat", "position": {"north": 60.0, "east": 12.0},
         "course_deg": 200.0},
        {"id": "ship", "class": "ship", "position": {"north": 95.0, "east": -20.0},
         "course_deg": 100.0, "size": {"length": 40.0, "width": 7.0, "height": 12.0}},
    ],
}


class CountingDetector:
    """The shipped detector, counting its runs."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.runs = inner, 0

    def detect(self, image: np.ndarray) -> Any:
        self.runs += 1
        return self.inner.detect(image)


@pytest.fixture(scope="module")
def scene() -> dict[str, Any]:
    clock = SimClock(1_750_000_000 * NS, speed=0)
    world = World(parse_scenario(SCENARIO), clock.start_ns)
    lidar = HesaiXt32Sim(SimDeviceSpec("lidar_bow", "hesai_xt32", LIDAR_MOUNT, None,
                                       Xt32SimOptions(rpm=600, return_mode="last")),
                         world, clock)
    xyz, refl, _ = lidar.labelled_points(lidar.render_frame(1))  # body frame
    t = lidar.rev_start_ns(1) + 50_000_000
    cam = CameraSim(SimDeviceSpec("eo", "camera", CAM_MOUNT, None,
                                  CameraSimOptions(width=W, height=H, fx=FX, fy=FX)), world, clock)
    view = cam.render(t)[0]
    st = world.own_state(t)
    rot = attitude_matrix(st["heading"], st["pitch"], st["roll"])
    ned = world.target_ned(t).reshape(-1, 2)
    truth = np.c_[ned - st["ned"][:2], np.zeros(len(ned))] @ rot  # NED -> body
    n = len(xyz)
    cloud = PointCloud("lidar_bow", t, xyz, np.full(n, t, np.int64), refl.astype(np.float32),
                       np.zeros(n, np.uint16), np.zeros(n, np.uint8))
    model = CameraModel(np.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]]), np.zeros(5),
                        W, H, "eo")
    return {"t": t, "cloud": cloud, "image": ImageFrame("eo", t, view.image, "bgr8", frame_id=7),
            "rig": mono_rig("eo", CAM_MOUNT, model), "truth": truth,
            "classes": [tg["class"] for tg in SCENARIO["targets"]],
            "detector": make_detector({"providers": ["CPUExecutionProvider"]})}


def strategy(scene: dict[str, Any], detector: Any = "shipped", **opts: Any) -> LateStrategy:
    dets = {} if detector is None else {
        "detector": scene["detector"] if detector == "shipped" else detector}
    problems = {} if detector is not None else {
        "fusion.options.detector": "detector onnx failed to load: test"}
    opts = {"pipeline": "inline", **opts}  # whatever the daemon's default
    spec = StrategySpec("late", LateOptions(cameras=["eo"], **opts), PerceptionConfig(),
                        VesselConfig(), {"lidar_bow": Mount()}, cameras={"eo": scene["rig"]},
                        detectors=dets, problems=problems)
    return LateStrategy(spec)


def run(s: LateStrategy, bundle: Bundle) -> tuple[str, list[Any]]:
    q = s.select_level(bundle)
    return s.levels[q].name, s.process(bundle, q, StageClock())


def nearest_truth(scene: dict[str, Any], p: np.ndarray) -> tuple[int, float]:
    d = np.hypot(*(scene["truth"][:, :2] - p[:2]).T)
    return int(np.argmin(d)), float(d.min())


def test_every_target_in_view_comes_out_fused_with_its_class_and_lidar_position(scene) -> None:
    s = strategy(scene)
    level, dets = run(s, Bundle(scene["t"], {"lidar_bow": scene["cloud"]}, None,
                                images={"eo": scene["image"]}))
    assert level == "late"
    fused = [d for d in dets if d.source == "fused"]
    found = {}
    for d in fused:
        i, err = nearest_truth(scene, d.position)
        rng = float(np.hypot(*scene["truth"][i, :2]))
        # the yacht's LiDAR fit sees the near half of its hull: 1.8 % of range
        assert err < 0.02 * rng, f"{scene['classes'][i]}: {err:.2f} m off at {rng:.0f} m"
        assert d.class_name == scene["classes"][i]
        assert d.camera == "eo"
        assert d.sigma_m == 0.0
        found[i] = d
    assert sorted(found) == [0, 1, 2]
    assert len(fused) == 3
    # nothing false: no camera-only or leftover LiDAR detection beside them (the yacht's
    # hull and mast, two clusters, are one fused target)
    assert len(dets) == 3


def test_without_the_lidar_the_boxes_come_out_camera_only_at_about_the_range(scene) -> None:
    s = strategy(scene)
    # the own ship's roll and pitch measured (level here): camera-only ranges need them
    nav = NavState(scene["t"], 63.44, 10.40, 0.0, 0.0, attitude_sensor="ins")
    level, dets = run(s, Bundle(scene["t"], {}, nav, images={"eo": scene["image"]}))
    assert level == "camera"
    assert len(dets) == 3
    seen = set()
    for d in dets:
        assert d.source == "camera"
        assert d.sigma_m > 0.0
        i, err = nearest_truth(scene, d.position)
        rng = float(np.hypot(*scene["truth"][i, :2]))
        # from a camera 3.2 m above the sea one pixel of box bottom is ~4 m of range at 90 m:
        # the ship's box (the one past 80 m) ends ~6 px short of its waterline and its point
        # lies a quarter of its ~40 m box width behind that edge; the near hulls' boxes sit on
        # their waterlines
        assert err < (0.5 if rng > 80.0 else 0.1) * rng
        assert err < 2.0 * d.sigma_m + 3.0
        seen.add(i)
    assert seen == {0, 1, 2}
    assert s.tick_streams == ("eo",)


def test_the_detector_runs_once_per_image(scene) -> None:
    counting = CountingDetector(scene["detector"])
    s = strategy(scene, detector=counting)
    bundle = Bundle(scene["t"], {"lidar_bow": scene["cloud"]}, None,
                    images={"eo": scene["image"]})
    run(s, bundle)
    run(s, bundle)
    assert counting.runs == 1
    img = scene["image"]
    nxt = ImageFrame("eo", img.t_ns + 100_000_000, img.image, "bgr8", frame_id=8)
    run(s, Bundle(scene["t"], {}, None, images={"eo": nxt}))
    assert counting.runs == 2


def test_an_image_of_the_wrong_size_is_refused_and_logged_once(scene, caplog) -> None:
    s = strategy(scene)
    with caplog.at_level(logging.ERROR):
        for k in range(3):
            small = ImageFrame("eo", scene["t"], scene["image"].image[::2, ::2].copy(), "bgr8",
                               frame_id=k)
            bundle = Bundle(scene["t"], {"lidar_bow": scene["cloud"]}, None,
                            images={"eo": small})
            level, dets = run(s, bundle)
            assert level == "lidar"
            assert all(d.source == "lidar" for d in dets)
    assert s.refused == {"eo": 3}
    assert sum("320x240" in r.getMessage() for r in caplog.records) == 1


def test_without_its_detector_late_cannot_run_and_the_lidar_carries_on(scene) -> None:
    s = strategy(scene, detector=None)
    assert "failed to load" in s.unavailable["late"]
    level, dets = run(s, Bundle(scene["t"], {"lidar_bow": scene["cloud"]}, None,
                                images={"eo": scene["image"]}))
    assert level == "lidar"
    assert dets
    assert all(d.source == "lidar" for d in dets)
    level, dets = run(s, Bundle(scene["t"], {}, None, images={"eo": scene["image"]}))
    assert (level, dets) == ("camera", [])


def test_detector_failure_on_an_image_loses_the_boxes_not_the_tick(scene, caplog) -> None:
    class Broken:
        def detect(self, image: np.ndarray) -> Any:
            raise RuntimeError("CUDA error: an illegal memory access")

    s = strategy(scene, detector=Broken())
    with caplog.at_level(logging.ERROR):
        for k in range(3):
            img = ImageFrame("eo", scene["t"], scene["image"].image, "bgr8", frame_id=k)
            level, dets = run(s, Bundle(scene["t"], {"lidar_bow": scene["cloud"]}, None,
                                        images={"eo": img}))
            assert level == "late"
            assert dets
            assert all(d.source == "lidar" for d in dets)
    assert s.detector_failures == {"eo": 3}
    assert sum("illegal memory" in r.getMessage() for r in caplog.records) == 1


# -- the camera work pipelined (pipeline: previous | threaded) ---------------------------------

YAW_DEG = 5.0  # the own ship turns this much between two ticks 100 ms apart


def turning_poses(t0: int, t1: int) -> Any:
    """Own-ship poses turning YAW_DEG from ``t0`` to ``t1`` (level, at the origin)."""
    rate = np.radians(YAW_DEG) / (t1 - t0)

    def poses(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = (np.asarray(t_ns, np.int64) - t0) * rate
        c, s = np.cos(a), np.sin(a)
        rot = np.zeros((len(a), 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
        rot[:, 2, 2] = 1.0
        return rot, np.zeros((len(a), 3))

    return poses


def turned_tick(scene: dict[str, Any], t1: int, image: ImageFrame, poses: Any) -> Bundle:
    """The same world 100 ms later, seen from the own ship turned YAW_DEG: the LiDAR frame
    of ``t1`` (the scene's points in the turned body frame) and ``image``."""
    a = np.radians(YAW_DEG)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    c = scene["cloud"]
    xyz = (c.xyz.astype(np.float64) @ rz).astype(np.float32)  # body(t0) -> body(t1)
    n = len(xyz)
    cloud = PointCloud(c.sensor, t1, xyz, np.full(n, t1, np.int64), c.intensity, c.channel,
                       c.return_id)
    return Bundle(t1, {"lidar_bow": cloud}, None, images={"eo": image}, poses=poses)


def test_pipelined_late_fuses_the_previous_image_projected_at_its_own_time(scene) -> None:
    t0, t1 = scene["t"], scene["t"] + 100_000_000
    poses = turning_poses(t0, t1)
    first = Bundle(t0, {"lidar_bow": scene["cloud"]}, None, images={"eo": scene["image"]},
                   poses=poses)
    _, want = run(strategy(scene), first)
    s = strategy(scene, pipeline="previous")
    level, dets = run(s, first)
    # the first tick has no finished camera result: the LiDAR's detections, nothing fused,
    # and it says so (the report names the level that ran, not the one the sensors allow)
    assert level == "lidar"
    assert dets
    assert all(d.source == "lidar" for d in dets)
    # 100 ms later the camera sees black (no boxes): this tick fuses the previous image's
    # boxes, with the LiDAR points moved back to that image's time (5 deg of turn off)
    dark = ImageFrame("eo", t1, np.zeros_like(scene["image"].image), "bgr8", frame_id=8)
    level, dets = run(s, turned_tick(scene, t1, dark, poses))
    assert level == "late"
    a = np.radians(YAW_DEG)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    assert len(dets) == len(want) == 3
    for w in want:
        expect = w.position @ rz  # where the turned ship sees it
        d = min(dets, key=lambda d: float(np.linalg.norm(d.position - expect)))
        assert d.source == "fused"
        assert d.class_name == w.class_name
        assert np.linalg.norm(d.position[:2] - expect[:2]) < 0.01 * np.hypot(*expect[:2])
    # a box without LiDAR support from the earlier image: placed from that image, levelled
    # with its own tick's attitude, then moved to this tick's (turned) body frame
    nav = NavState(t0, 63.44, 10.40, 0.0, 0.0, attitude_sensor="ins")
    boxes = s.boxes(first, scene["rig"], StageClock())
    then = s.camera_only(first, scene["rig"], boxes, (t0, nav))
    now = s.camera_only(turned_tick(scene, t1, dark, poses), scene["rig"], boxes, (t0, nav))
    assert len(then) == len(now) == 3
    for a_, b_ in zip(then, now, strict=True):
        assert np.allclose(a_.position @ rz, b_.position, atol=1e-3)
        assert b_.t_ns == t1
    # the tick after uses the dark image's result: no box, the LiDAR alone (late fusion ran
    # on a fresh result that held no box)
    dark2 = ImageFrame("eo", t1 + 100_000_000, dark.image, "bgr8", frame_id=9)
    level, dets = run(s, Bundle(t1 + 100_000_000, {"lidar_bow": scene["cloud"]}, None,
                                images={"eo": dark2}))
    assert level == "late"
    assert all(d.source == "lidar" for d in dets)
    st = s.status()
    assert st["camera_results_used"] == 2
    assert st["camera_results_pending"] == 1


def test_pipelined_late_drops_a_stale_result_and_threaded_never_waits(scene) -> None:
    counting = CountingDetector(scene["detector"])
    s = strategy(scene, detector=counting, pipeline="threaded")
    t = scene["t"]
    for k in range(3):  # a 10 Hz camera, the worker let finish between the ticks
        img = ImageFrame("eo", t + k * 100_000_000, scene["image"].image, "bgr8", frame_id=k)
        run(s, Bundle(img.t_ns, {"lidar_bow": scene["cloud"]}, None, images={"eo": img}))
        s.camera_worker.wait_idle(60.0)
    _, dets = run(s, Bundle(t + 300_000_000, {"lidar_bow": scene["cloud"]}, None,
                            images={"eo": ImageFrame("eo", t + 300_000_000,
                                                     scene["image"].image, "bgr8",
                                                     frame_id=3)}))
    assert sum(d.source == "fused" for d in dets) == 3
    # the camera stalls 1 s: its last result (frame 3) is ten intervals old for this tick
    s.camera_worker.wait_idle(60.0)
    late = t + 1_300_000_000
    level, dets = run(s, Bundle(late, {"lidar_bow": scene["cloud"]}, None,
                                images={"eo": ImageFrame("eo", late, scene["image"].image,
                                                         "bgr8", frame_id=4)}))
    assert all(d.source == "lidar" for d in dets)
    assert level == "lidar"  # what ran: the stale boxes were not fused
    s.camera_worker.wait_idle(60.0)
    st = s.status()
    assert st["camera_results_too_old"] == 1
    assert st["camera_results_used"] == 3
    assert counting.runs == 5  # every frame detected once, on the worker
    assert st.get("camera_frames_skipped_busy", 0) == 0


# -- edge check-config on the late options ----------------------------------------------------

CAMINFO = """image_width: 640
image_height: 480
camera_name: {name}
camera_matrix: {{rows: 3, cols: 3, data: [640, 0, 320, 0, 640, 240, 0, 0, 1]}}
distortion_model: plumb_bob
distortion_coefficients: {{rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}}
"""


def config(tmp_path: Any, options: dict[str, Any]) -> dict[str, Any]:
    cal = tmp_path / "eo.yaml"
    cal.write_text(CAMINFO.format(name="eo"))
    return {"sensors": {
        "lidar_bow": {"driver": "hesai_xt32"},
        "eo": {"driver": "camera", "url": "http://127.0.0.1:1/s", "calibration": str(cal)},
        "gnss": {"driver": "nmea_gnss", "listen": "127.0.0.1:10111"}},
        "fusion": {"strategy": "late", "master": "lidar_bow", "options": options}}


def problems(data: dict[str, Any]) -> dict[str, str]:
    with pytest.raises(ConfigError) as err:
        validate_config(data, build_registry(load_entry_points=False))
    return {p.path: p.expected for p in err.value.problems}


def test_check_config_accepts_good_late_options(tmp_path: Any) -> None:
    cfg = validate_config(config(tmp_path, {"cameras": ["eo"]}),
                          build_registry(load_entry_points=False))
    assert isinstance(cfg.strategy.options, LateOptions)
    assert cfg.strategy.options.detector.plugin == "onnx"


def test_the_accuracy_harness_pins_the_camera_work_inline() -> None:
    from plugins.tools.bench_fusion import strategy_options

    # comparable across runs and machines whatever the daemon's default: in the tick
    assert strategy_options("late")["pipeline"] == strategy_options("mid")["pipeline"] == \
        "inline"


def test_check_config_names_bad_late_references(tmp_path: Any) -> None:
    bad = problems(config(tmp_path, {"cameras": ["eo", "bow_cam"], "thermal": "eo",
                                     "detector": {"plugin": "yolo9000"}}))
    assert "not a configured sensor" in bad["fusion.options.cameras.1"]
    assert "thermal camera" in bad["fusion.options.thermal"]
    assert "onnx" in bad["fusion.options.detector.plugin"]
    none = problems(config(tmp_path, {"cameras": []}))
    assert any("detection camera" in why for why in none.values())


def test_check_config_takes_the_camera_pipeline_and_names_a_bad_one(tmp_path: Any) -> None:
    cfg = validate_config(config(tmp_path, {"cameras": ["eo"], "pipeline": "threaded",
                                            "camera_max_age": 2.0}),
                          build_registry(load_entry_points=False))
    assert cfg.strategy.options.pipeline == "threaded"
    assert cfg.strategy.options.camera_max_age == 2.0
    bad = problems(config(tmp_path, {"cameras": ["eo"], "pipeline": "sometimes",
                                     "camera_max_age": 0}))
    assert "'inline', 'previous' or 'threaded'" in bad["fusion.options.pipeline"]
    assert "greater than 0" in bad["fusion.options.camera_max_age"]


def test_pipelined_ticks_hand_the_workers_load_to_the_frame_budget(scene) -> None:
    s = strategy(scene, pipeline="previous")
    inline = strategy(scene)
    t = scene["t"]
    loads = []
    for k in range(5):
        img = ImageFrame("eo", t + k * 100_000_000, scene["image"].image, "bgr8", frame_id=k)
        b = Bundle(img.t_ns, {"lidar_bow": scene["cloud"]}, None, images={"eo": img})
        clock = StageClock()
        s.process(b, s.select_level(b), clock)
        loads.append(clock.background)
        clock = StageClock()
        inline.process(b, inline.select_level(b), clock)
        assert clock.background is None  # no work off the tick
    # none until three jobs finished with the camera's interval known, then the worker's load
    assert loads[:4] == [None] * 4
    assert loads[4] is not None
    assert loads[4] > 0
    assert loads[4] == s.camera_worker.load(["boxes:eo"])
    s.camera_worker.close()
