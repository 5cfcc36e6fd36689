"""Fusion levels: the best level the present sensors allow, camera-driven ticks while the LiDAR
is silent, level changes counted and logged once; the strategy's references checked by
``edge check-config`` and built once at start-up (edge.equip)."""

from __future__ import annotations

import asyncio
import logging
from typing import Any, ClassVar

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict

from edge.config import StrategySpec, validate_config
from edge.equip import DetectorRef, equip
from edge.errors import ConfigError
from edge.hookspecs import hookimpl
from edge.messages import Bundle, Detection, ImageFrame, PointCloud, TargetReport
from edge.pipeline import Pipeline
from edge.plugins import build_registry
from edge.scheduler import Scheduler
from edge.strategy import Level, StageClock, Strategy

T0 = 1_700_000_000_000_000_000
MS = 1_000_000


def cloud(sensor: str = "lidar", t_ns: int = T0) -> PointCloud:
    n = 3
    return PointCloud(sensor, t_ns, np.zeros((n, 3), np.float32), np.full(n, t_ns, np.int64),
                      np.zeros(n, np.float32), np.zeros(n, np.uint16), np.zeros(n, np.uint8))


def image(stream: str, t_ns: int, frame_id: int = 0, size: tuple[int, int] = (8, 6)
          ) -> ImageFrame:
    return ImageFrame(stream, t_ns, np.zeros((size[1], size[0], 3), np.uint8), "bgr8",
                      frame_id=frame_id)


class FusionOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    CAMERA_FIELDS: ClassVar[dict[str, str]] = {"cameras": "camera", "stereo": "stereo",
                                               "thermal": "thermal"}
    DETECTOR_FIELDS: ClassVar[tuple[str, ...]] = ("detector",)

    cameras: list[str] = []
    stereo: str | None = None
    thermal: str | None = None
    detector: DetectorRef | None = None


class FourLevels(Strategy):
    """mid (LiDAR + stereo), late (LiDAR + camera), lidar, camera: each tick says which."""

    def __init__(self, spec: StrategySpec) -> None:
        super().__init__(spec)
        self.set_levels([Level("mid", frozenset({"lidar", "stereo"})),
                         Level("late", frozenset({"lidar", "cam"})),
                         Level("lidar", frozenset({"lidar"})), Level("camera", budget=False)])
        self.tick_streams = ("cam",)
        self.ran: list[str] = []

    def process(self, bundle: Bundle, quality: int, clock: StageClock) -> list[Detection]:
        self.ran.append(self.levels[quality].name)
        return []


class _Plugin:
    @hookimpl
    def edge_register_strategies(self, catalog: Any) -> None:
        catalog.add("four_levels", FourLevels, options=FusionOptions)


@pytest.fixture(scope="module")
def registry() -> Any:
    return build_registry(extra_plugins=[_Plugin()], load_entry_points=False)


def spec() -> StrategySpec:
    cfg = validate_config({"sensors": {"lidar": {"driver": "hesai_xt32"}}},
                          build_registry(load_entry_points=False))
    return cfg.strategy


def bundle(clouds: tuple[str, ...] = ("lidar",), images: tuple[str, ...] = ()) -> Bundle:
    return Bundle(T0, {c: cloud(c) for c in clouds}, None,
                  images={s: image(s, T0) for s in images})


def test_the_best_level_the_present_sensors_allow_runs() -> None:
    st = FourLevels(spec())
    both = bundle(images=("cam", "stereo/left", "stereo/right"))
    assert st.levels[st.select_level(both)].name == "mid"
    assert st.levels[st.select_level(both, cap=1)].name == "late"  # the budget's cap
    half_pair = bundle(images=("cam", "stereo/left"))  # a pair is both eyes or nothing
    assert st.levels[st.select_level(half_pair)].name == "late"
    assert st.levels[st.select_level(bundle())].name == "lidar"
    assert st.levels[st.select_level(bundle((), ("cam",)))].name == "camera"
    st.unavailable["mid"] = "detector failed to load"
    assert st.levels[st.select_level(both)].name == "late"
    # the budget steps through mid, late, lidar; camera-only is for a dead LiDAR, never a
    # cheaper tick of a live one
    assert st.quality_levels == ("mid", "late", "lidar")
    assert st.levels[st.select_level(both, cap=5)].name == "lidar"
    assert st.levels[st.select_level(bundle((), ("cam",)), cap=2)].name == "camera"
    with pytest.raises(ValueError, match="budget"):
        st.set_levels([Level("camera", budget=False), Level("lidar")])


def test_the_pipeline_reports_the_level_it_ran() -> None:
    reg = build_registry(load_entry_points=False)
    cfg = validate_config({"sensors": {"lidar": {"driver": "hesai_xt32"}}}, reg)
    st = FourLevels(cfg.strategy)
    pipe = Pipeline(cfg, st)
    report = pipe.run_tick(bundle(images=("cam",)), 0, StageClock())
    assert report.level == "late"
    assert st.ran == ["late"]


class Recorder:
    """A pipeline that reports the level its strategy would run for each bundle."""

    def __init__(self) -> None:
        self.strategy = FourLevels(spec())
        self.quality_levels = self.strategy.quality_levels
        self.bundles: list[Bundle] = []

    def run_tick(self, b: Bundle, quality: int, clock: StageClock) -> TargetReport:
        self.bundles.append(b)
        lv = self.strategy.select_level(b, quality)
        return TargetReport(b.t_ns, None, (), level=self.strategy.levels[lv].name)


class Mono:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_camera_images_drive_ticks_while_the_lidar_is_silent(caplog: Any) -> None:
    caplog.set_level(logging.INFO, logger="edge.scheduler")
    pipe, mono = Recorder(), Mono()
    reports: asyncio.Queue[TargetReport] = asyncio.Queue()
    sched = Scheduler(pipe, 0.1, reports.put_nowait, master="lidar", tick_streams=("cam",),
                      cameras=("cam",), master_timeout_s=0.5, monotonic=mono, dwell_ticks=3)

    async def main() -> list[str]:
        task = asyncio.create_task(sched.run())
        levels = []
        t = T0

        async def both(n: int) -> None:
            nonlocal t
            for _ in range(n):  # LiDAR and camera together: LiDAR frames drive the ticks
                sched.on_master_frame(cloud("lidar", t))
                sched.on_image(image("cam", t))  # in the bundle: the tick starts later
                levels.append((await asyncio.wait_for(reports.get(), 5)).level)
                t += 100 * MS
                mono.now += 0.1

        await both(3)
        mono.now += 1.0  # the LiDAR dies: after the timeout each camera image is a tick
        for _ in range(4):
            sched.on_image(image("cam", t))
            levels.append((await asyncio.wait_for(reports.get(), 5)).level)
            t += 200 * MS
            mono.now += 0.2
        await both(1)  # one LiDAR frame with no image in its bundle: a flicker, not a change
        await both(3)
        sched.on_image(image("cam", t + 50 * MS))  # a camera image no longer starts a tick
        await asyncio.sleep(0.05)
        assert reports.empty()
        task.cancel()
        return levels

    levels = asyncio.run(main())
    assert levels == ["late"] * 3 + ["camera"] * 4 + ["late"] * 4
    camera_bundles = pipe.bundles[3:7]
    assert all(b.clouds == {} and "lidar" in b.missing for b in camera_bundles)
    snap = sched.snapshot()
    assert snap["camera_ticks"] == 4
    assert snap["level_changes"] == 2
    assert snap["ran"] == "late"
    changes = [r.getMessage() for r in caplog.records if r.getMessage().startswith("level ")]
    assert changes == ["level late -> camera (missing: lidar)",
                       "level camera -> late (every sensor present)"]


def test_a_one_tick_gap_is_a_flicker_not_a_level_change(caplog: Any) -> None:
    caplog.set_level(logging.INFO, logger="edge.scheduler")
    pipe, mono = Recorder(), Mono()
    reports: asyncio.Queue[TargetReport] = asyncio.Queue()
    sched = Scheduler(pipe, 0.1, reports.put_nowait, master="lidar", cameras=("cam",),
                      monotonic=mono, dwell_ticks=3)

    async def main() -> list[str]:
        task = asyncio.create_task(sched.run())
        out = []
        t = T0
        for k in range(12):  # the camera's image misses every fourth bundle (far too old)
            if k % 4 != 3:
                sched.on_image(image("cam", t))
            sched.on_master_frame(cloud("lidar", t + (400 * MS if k % 4 == 3 else 0)))
            out.append((await asyncio.wait_for(reports.get(), 5)).level)
            t += 100 * MS
        task.cancel()
        return out

    levels = asyncio.run(main())
    assert levels.count("lidar") == 3
    snap = sched.snapshot()
    assert snap["level_changes"] == 0
    assert snap["level_flickers"] == 3
    assert snap["ran"] == "late"
    assert not [r for r in caplog.records if r.getMessage().startswith("level ")]


def test_a_camera_image_never_starts_a_tick_while_the_lidar_runs() -> None:
    pipe, mono = Recorder(), Mono()
    reports: asyncio.Queue[TargetReport] = asyncio.Queue()
    sched = Scheduler(pipe, 0.1, reports.put_nowait, master="lidar", tick_streams=("cam",),
                      master_timeout_s=0.5, monotonic=mono)
    sched.on_master_frame(cloud("lidar"))
    mono.now += 0.3
    sched.on_image(image("cam", T0 + 300 * MS))
    assert sched.counters["camera_ticks"] == 0


# -- configuration -----------------------------------------------------------------------------

CAMINFO = """image_width: 8
image_height: 6
camera_name: eo
camera_matrix: {rows: 3, cols: 3, data: [10, 0, 4, 0, 10, 3, 0, 0, 1]}
distortion_model: plumb_bob
distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}
"""


def config(tmp_path: Any, fusion: dict[str, Any], eo: dict[str, Any] | None = None
           ) -> dict[str, Any]:
    cal = tmp_path / "eo.yaml"
    cal.write_text(CAMINFO)
    eo_block = {"driver": "camera", "url": "http://127.0.0.1:1/s", "calibration": str(cal)}
    return {"sensors": {"lidar": {"driver": "hesai_xt32"},
                        "eo": {**eo_block, **(eo or {})},
                        "raw": {"driver": "camera", "url": "http://127.0.0.1:1/t"},
                        "gnss": {"driver": "nmea_gnss", "listen": "127.0.0.1:10111"}},
            "fusion": fusion}


def problems(registry: Any, data: dict[str, Any]) -> dict[str, str]:
    with pytest.raises(ConfigError) as err:
        validate_config(data, registry)
    return {p.path: p.expected for p in err.value.problems}


def test_check_config_names_each_bad_reference(registry: Any, tmp_path: Any) -> None:
    bad = problems(registry, config(tmp_path, {"strategy": "four_levels", "options": {
        "cameras": ["eo", "nope", "gnss"], "stereo": "eo", "thermal": "eo",
        "detector": {"plugin": "yolo9000"}}}))
    assert "not a configured sensor" in bad["fusion.options.cameras.1"]
    assert "cameras: eo, raw" in bad["fusion.options.cameras.2"]
    assert "mono camera" in bad["fusion.options.stereo"]
    assert "thermal camera" in bad["fusion.options.thermal"]
    assert "onnx" in bad["fusion.options.detector.plugin"]
    uncal = problems(registry, config(tmp_path, {"strategy": "four_levels",
                                                 "options": {"cameras": ["raw"]}}))
    assert "calibration file" in uncal["sensors.raw.calibration"]
    opts = problems(registry, config(tmp_path, {"strategy": "four_levels", "options": {
        "detector": {"plugin": "onnx", "score_threshold": 7}}}))
    assert "fusion.options.detector.score_threshold" in opts


def test_options_go_under_options_or_beside_strategy_not_both(registry: Any,
                                                              tmp_path: Any) -> None:
    flat = validate_config(config(tmp_path, {"strategy": "four_levels", "cameras": ["eo"]}),
                           registry)
    nested = validate_config(config(tmp_path, {"strategy": "four_levels",
                                               "options": {"cameras": ["eo"]}}), registry)
    assert flat.strategy.options == nested.strategy.options
    assert nested.strategy_prefix == "fusion.options"
    both = problems(registry, config(tmp_path, {"strategy": "four_levels", "cameras": ["eo"],
                                                "options": {"cameras": ["eo"]}}))
    assert "fusion.cameras" in both


def test_equip_builds_rigs_once_and_survives_a_detector_that_will_not_load(
        registry: Any, tmp_path: Any) -> None:
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not a model")
    cfg = validate_config(config(tmp_path, {"strategy": "four_levels", "options": {
        "cameras": ["eo"], "detector": {"plugin": "onnx", "model": str(broken)}}}), registry)
    spec = equip(cfg, registry)
    rig = spec.cameras["eo"]
    assert rig.model.size == (8, 6)
    assert rig.streams == ("eo",)
    assert not rig.is_stereo
    assert rig.size_problem(16, 12) is not None
    assert rig.size_problem(8, 6) is None
    assert "detector" not in spec.detectors
    assert "failed to load" in spec.problems["fusion.options.detector"]
    good = equip(validate_config(config(tmp_path, {"strategy": "four_levels", "options": {
        "cameras": ["eo"], "detector": {"plugin": "thermal_hotspot"}}}), registry), registry)
    assert callable(good.detectors["detector"].detect)
    assert not good.problems


def test_equip_stops_start_up_on_an_unreadable_calibration(registry: Any,
                                                           tmp_path: Any) -> None:
    data = config(tmp_path, {"strategy": "four_levels", "options": {"cameras": ["eo"]}})
    cfg = validate_config(data, registry)
    (tmp_path / "eo.yaml").write_text("image_width: 8\n")  # changed after the check
    with pytest.raises(ConfigError) as err:
        equip(cfg, registry)
    assert err.value.problems[0].path == "sensors.eo.calibration"
