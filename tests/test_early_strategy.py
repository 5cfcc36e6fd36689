"""The "early" strategy on one simulated world: the XT32's returns, the bow camera's render
and the thermal camera's radiometric frame of the same instant, the shipped early model on
their composite. Every target comes out placed by the LiDAR with the detector's class; each
channel dead in turn leaves the targets found and the level naming the channel; a frozen
thermal stream, a thermal frame of the wrong size and a radiometric stream without its
kelvin mapping are blanked and counted, never raised."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from edge.config import Mount, PerceptionConfig, StrategySpec, VesselConfig
from edge.messages import Bundle, ImageFrame, NavState, PointCloud
from edge.perception.camera_model import CameraModel
from edge.perception.camera_rig import mono_rig
from edge.perception.detection2d import DEFAULT_EARLY_MODEL
from edge.strategy import StageClock
from plugins.detectors.onnx_detector import make_detector
from plugins.strategies.early import EarlyOptions, EarlyStrategy, level_name
from simulators.camera import CameraSim, CameraSimOptions
from simulators.clock import NS, SimClock
from simulators.device import SimDeviceSpec
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
from simulators.runner import parse_scenario
from simulators.world import World, attitude_matrix
from tests.test_late_strategy import SCENARIO as LATE_SCENARIO

pytestmark = pytest.mark.skipif(not DEFAULT_EARLY_MODEL.is_file(),
                                reason="the shipped early model is not in this checkout")

LIDAR_MOUNT = Mount(x=2.0, z=-2.5)
CAM_MOUNT = Mount(x=2.2, z=-3.2)
IR_MOUNT = Mount(x=2.2, y=0.3, z=-3.2)
FX, W, H = 500.0, 640, 480
TFX, TW, TH = 560.0, 640, 512
# the late strategy test's world: a boat at 35 m, a yacht at 60 m, a 40 m ship at 97 m
SCENARIO = LATE_SCENARIO


@pytest.fixture(scope="module")
def scene() -> dict[str, Any]:
    clock = SimClock(1_750_000_000 * NS, speed=0)
    world = World(parse_scenario(SCENARIO), clock.start_ns)
    lidar = HesaiXt32Sim(SimDeviceSpec("lidar_bow", "hesai_xt32", LIDAR_MOUNT, None,
                                       Xt32SimOptions(rpm=600, return_mode="strongest")),
                         world, clock)
    xyz, refl, _ = lidar.labelled_points(lidar.render_frame(1))
    t = lidar.rev_start_ns(1) + 50_000_000

    def render(name: str, mount: Mount, **opts: Any) -> Any:
        cam = CameraSim(SimDeviceSpec(name, "camera", mount, None, CameraSimOptions(**opts)),
                        world, clock)
        return cam.render(t)[0]

    visual = render("eo", CAM_MOUNT, width=W, height=H, fx=FX, fy=FX)
    thermal = render("ir", IR_MOUNT, mode="thermal16", width=TW, height=TH, fx=TFX, fy=TFX,
                     netd_k=0.05)
    st = world.own_state(t)
    rot = attitude_matrix(st["heading"], st["pitch"], st["roll"])
    ned = world.target_ned(t).reshape(-1, 2)
    n = len(xyz)
    cloud = PointCloud("lidar_bow", t, xyz, np.full(n, t, np.int64), refl.astype(np.float32),
                       np.zeros(n, np.uint16), np.zeros(n, np.uint8))
    eo = CameraModel(np.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]]), np.zeros(5), W, H,
                     "eo")
    ir = CameraModel(np.array([[TFX, 0, TW / 2], [0, TFX, TH / 2], [0, 0, 1]]), np.zeros(5),
                     TW, TH, "ir")
    return {"t": t, "cloud": cloud, "visual": visual.image, "thermal": thermal.image,
            "rigs": {"eo": mono_rig("eo", CAM_MOUNT, eo),
                     "ir": mono_rig("ir", IR_MOUNT, ir, kind="thermal")},
            "truth": np.c_[ned - st["ned"][:2], np.zeros(len(ned))] @ rot,
            "classes": [tg["class"] for tg in SCENARIO["targets"]],
            "detector": make_detector({"model": DEFAULT_EARLY_MODEL,
                                       "providers": ["CPUExecutionProvider"]})}


def strategy(scene: dict[str, Any], **opts: Any) -> EarlyStrategy:
    spec = StrategySpec("early", EarlyOptions(cameras=["eo"], thermal="ir", **opts),
                        PerceptionConfig(), VesselConfig(), {"lidar_bow": Mount()},
                        cameras=scene["rigs"], detectors={"detector": scene["detector"]})
    return EarlyStrategy(spec)


def images(scene: dict[str, Any], t_ns: int | None = None, frame_id: int = 7,
           thermal: np.ndarray | None = None, radiometric: Any = (0.01, 0.0)
           ) -> dict[str, ImageFrame]:
    t = scene["t"] if t_ns is None else t_ns
    th = scene["thermal"] if thermal is None else thermal
    return {"eo": ImageFrame("eo", t, scene["visual"], "bgr8", frame_id=frame_id),
            "ir": ImageFrame("ir", t, th, "mono16", frame_id=frame_id, radiometric=radiometric)}


def run(s: EarlyStrategy, bundle: Bundle) -> tuple[str, list[Any]]:
    q = s.select_level(bundle)
    return s.levels[q].name, s.process(bundle, q, StageClock())


def found(scene: dict[str, Any], dets: list[Any], share: float) -> dict[int, Any]:
    """The detections within ``share`` of their range of a true target, by target."""
    out = {}
    for d in dets:
        err = np.hypot(*(scene["truth"][:, :2] - d.position[:2]).T)
        i = int(np.argmin(err))
        if err[i] < share * float(np.hypot(*scene["truth"][i, :2])):
            out[i] = d
    return out


def test_the_level_names_the_missing_channel() -> None:
    assert level_name({"lidar", "visual", "thermal"}) == "early"
    assert level_name({"lidar", "visual"}) == "early_no_thermal"
    assert level_name({"visual", "thermal"}) == "early_no_lidar"
    assert level_name({"lidar"}) == "lidar"
    assert level_name({"thermal"}) == "early_thermal_only"
    assert level_name(set()) == "idle"


def test_every_target_is_placed_by_the_lidar_with_the_detectors_class(scene) -> None:
    s = strategy(scene)
    level, dets = run(s, Bundle(scene["t"], {"lidar_bow": scene["cloud"]}, None,
                                images=images(scene)))
    assert level == "early"
    assert s.last_composite is not None
    assert s.last_composite.present == ("lidar", "thermal", "visual")
    hits = found(scene, dets, 0.02)
    assert sorted(hits) == [0, 1, 2]
    for i, d in hits.items():
        assert d.class_name == scene["classes"][i], (d.source, d.class_name)
    # the boat and the yacht fused with their boxes (the ship behind the boat may be its
    # box's or, where the boat's nearer points win the box, the LiDAR's alone)
    fused = [i for i, d in hits.items() if d.source == "fused"]
    assert {0, 1} <= set(fused)
    assert all(hits[i].camera == "eo" for i in fused)
    # nothing false: every detection is one of the three
    assert len(dets) == 3


@pytest.mark.parametrize("dead", ["thermal", "visual"])
def test_a_dead_camera_is_blanked_and_the_targets_stay(scene, dead) -> None:
    s = strategy(scene)
    imgs = images(scene)
    imgs.pop("ir" if dead == "thermal" else "eo")
    level, dets = run(s, Bundle(scene["t"], {"lidar_bow": scene["cloud"]}, None, images=imgs,
                                missing=("ir" if dead == "thermal" else "eo",)))
    assert level == f"early_no_{dead}"
    assert s.last_composite is not None
    assert dead not in s.last_composite.present
    assert sorted(found(scene, dets, 0.02)) == [0, 1, 2]
    assert len(dets) == 3


def test_without_the_lidar_the_boxes_are_placed_by_the_camera(scene) -> None:
    s = strategy(scene)
    nav = NavState(scene["t"], 54.0, 10.0, 0.0, 0.0, attitude_sensor="ins")
    level, dets = run(s, Bundle(scene["t"], {}, nav, images=images(scene),
                                missing=("lidar_bow",)))
    assert level == "early_no_lidar"
    assert all(d.source == "camera" for d in dets)
    hits = found(scene, dets, 0.15)
    assert {0, 1} <= set(hits), [d.position for d in dets]
    # nothing false: every camera-only report lies near a true target (within its range error)
    assert len(dets) == len(hits), [d.position for d in dets]


def test_a_frozen_thermal_stream_is_blanked_and_counted_then_thaws(scene) -> None:
    s = strategy(scene, frozen_s=0.5)
    levels = []
    for k in range(8):  # the same radiometric picture, new frames 0.1 s apart
        t = scene["t"] + k * NS // 10
        imgs = images(scene, t, frame_id=k)
        visual = scene["visual"].copy()
        visual[0, 0, 0] ^= k + 1  # the visual camera's noise: its frames differ
        imgs["eo"] = ImageFrame("eo", t, visual, "bgr8", frame_id=k)
        level, _ = run(s, Bundle(t, {"lidar_bow": scene["cloud"]}, None, images=imgs))
        levels.append(level)
    assert levels[:5] == ["early"] * 5
    assert levels[5:] == ["early_no_thermal"] * 3
    assert s.status()["freezes"] == {"ir": 1}
    assert s.status()["frozen_frames"] == {"ir": 3}
    t = scene["t"] + 9 * NS // 10
    changed = scene["thermal"].copy()
    changed[0, 0] ^= 1
    level, _ = run(s, Bundle(t, {"lidar_bow": scene["cloud"]}, None,
                             images=images(scene, t, frame_id=9, thermal=changed)))
    assert level == "early"


def test_bad_thermal_frames_are_blanked_and_counted_never_raised(scene, caplog) -> None:
    s = strategy(scene)
    cloud = {"lidar_bow": scene["cloud"]}
    small = images(scene, thermal=scene["thermal"][::2, ::2])
    level, dets = run(s, Bundle(scene["t"], cloud, None, images=small))
    assert level == "early_no_thermal"
    assert s.status()["images_refused"] == {"ir": 1}
    unmapped = images(scene, frame_id=8, radiometric=None)
    for k in range(3):
        level, dets = run(s, Bundle(scene["t"] + k, cloud, None, images={
            n: ImageFrame(f.sensor, f.t_ns + k, f.image, f.encoding, frame_id=8 + k,
                          radiometric=f.radiometric) for n, f in unmapped.items()}))
        assert level == "early_no_thermal"
        assert len(found(scene, dets, 0.02)) == 3
    assert s.status()["composite_refused"] == {"thermal": 3}
    assert sum("kelvin mapping" in r.getMessage() for r in caplog.records) == 1
