"""The simulated cameras' calibration files (simulators/scenarios/calibration/) describe the
simulated lenses: each file's intrinsics are its sim block's (harbour.yaml), and a target the
simulator renders lands where the camera driver's rig (``CameraOptions.camera_rig``, read
from harbour.edge.yaml's sensor block) projects it, the stereo pair's right eye included."""

from __future__ import annotations

import numpy as np
import pytest

from edge.config import read_yaml, validate_config
from edge.perception.projection import project_points
from edge.plugins import build_registry
from simulators.camera_render import box_corners, target_boxes
from simulators.clock import SimClock
from simulators.runner import device_specs, parse_scenario
from simulators.world import World, attitude_matrix
from tests.test_integration import REPO

SCENARIO = REPO / "simulators" / "scenarios" / "harbour.yaml"
CONFIG = REPO / "simulators" / "scenarios" / "harbour.edge.yaml"
T0 = 1_750_000_000 * 1_000_000_000


@pytest.fixture(scope="module")
def registry():
    return build_registry(load_entry_points=False)


@pytest.fixture(scope="module")
def rigs(registry):
    """Each camera's rig, as the daemon builds it from harbour.edge.yaml (paths from the
    repository root, as that file says)."""
    mp = pytest.MonkeyPatch()
    mp.chdir(REPO)
    try:
        cfg = validate_config(read_yaml(CONFIG), registry, source=str(CONFIG))
        return {n: cfg.sensors[n].options.camera_rig(n, cfg.sensors[n].mount)  # type: ignore
                for n in ("camera_bow", "thermal_bow", "stereo_bow")}
    finally:
        mp.undo()


def _sim(registry, quay: dict) -> tuple[World, dict]:
    """A calm sea with one quay face (a single box) and the harbour's own camera devices."""
    devices = [d for d in read_yaml(SCENARIO)["devices"] if d["sim"] == "camera"]
    sc = parse_scenario({"origin": {"lat": 63.44, "lon": 10.4}, "seed": 1,
                         "own_ship": {"heading_deg": 0.0, "speed_mps": 0.0},
                         "targets": [{"id": "quay", "class": "quay", **quay}],
                         "devices": devices})
    clock = SimClock(T0)
    world = World(sc, clock.start_ns)
    sims = {s.name: registry.simulators.get(s.sim).factory(s, world, clock)
            for s in device_specs(sc, registry.simulators)}
    return world, sims


def _top_corners_body(world: World) -> np.ndarray:
    """The quay's four top corners in the own ship's body frame at T0."""
    centre, half, yaw, _ = target_boxes(world.scene(T0))[0]
    corners, _ = box_corners(np.asarray(centre), np.asarray(half), yaw)
    top = corners[corners[:, 2] < centre[2]]  # z down: the deck of the quay
    st = world.own_state(T0)
    att = attitude_matrix(st["heading"], st["pitch"], st["roll"])
    return (top - st["ned"]) @ att  # att.T @ (p - ned), row-wise


def _extent(mask: np.ndarray) -> tuple[int, int, int]:
    cols = np.flatnonzero((mask >= 0).any(axis=0))
    rows = np.flatnonzero((mask >= 0).any(axis=1))
    return int(cols[0]), int(cols[-1]), int(rows[0])


def _expected(uv: np.ndarray) -> tuple[float, float, float]:
    """The silhouette's first and last covered column and its top row: pixels whose centres
    lie inside the projected outline."""
    return (np.ceil(uv[:, 0].min()), np.floor(uv[:, 0].max()), np.ceil(uv[:, 1].min()))


def test_each_calibration_file_holds_its_sim_lens(registry, rigs):
    specs = {s.name: s for s in device_specs(parse_scenario(read_yaml(SCENARIO)),
                                             registry.simulators)}
    cfg = read_yaml(CONFIG)["sensors"]
    mono = rigs["camera_bow"]
    lens = specs["camera_bow"].options.intrinsics()
    np.testing.assert_allclose(mono.model.K, lens.matrix)
    assert not np.any(mono.model.D)
    assert mono.model.size == (lens.width, lens.height) == (640, 480)

    thermal = rigs["thermal_bow"]
    o = specs["thermal_bow"].options
    assert (o.mode, cfg["thermal_bow"]["mode"]) == ("thermal16", "thermal16")
    assert thermal.kind == "thermal"
    np.testing.assert_allclose(thermal.model.K, o.intrinsics().matrix)
    assert not np.any(thermal.model.D)
    assert thermal.model.size == (o.width, o.height) == (640, 512)
    assert o.netd_k > 0  # a still scene's frames must not repeat bit for bit (frozen)
    assert cfg["thermal_bow"]["trigger"]["rate_hz"] == o.fps == specs["camera_bow"].options.fps
    assert o.trigger_aligned

    stereo = rigs["stereo_bow"]
    o = specs["stereo_bow"].options
    assert o.side_by_side
    assert cfg["stereo_bow"]["side_by_side"]
    for eye in (stereo.stereo.left, stereo.stereo.right):
        np.testing.assert_allclose(eye.K, o.intrinsics().matrix)
        assert eye.size == (o.width, o.height)
        assert not np.any(eye.D)
    # the right eye baseline_m to starboard: x_right = x_left - (B, 0, 0) in optical axes
    np.testing.assert_allclose(stereo.stereo.R, np.eye(3))
    np.testing.assert_allclose(stereo.stereo.T, [-o.baseline_m, 0.0, 0.0])
    assert stereo.baseline_m == pytest.approx(o.baseline_m, rel=1e-6)
    assert stereo.focal_px == pytest.approx(o.fx, rel=1e-6)
    assert stereo.streams == ("stereo_bow/left", "stereo_bow/right")
    # the daemon's mounts are the simulator's (the left eye for the pair)
    for name in ("camera_bow", "thermal_bow", "stereo_bow"):
        np.testing.assert_allclose(rigs[name].mount.translation(),
                                   specs[name].mount.translation(), atol=1e-9)
    assert cfg["stereo_bow"]["trigger"]["rate_hz"] == o.fps == 10
    assert o.trigger_aligned


@pytest.mark.parametrize("east", [-6.0, 0.0, 5.0])
def test_a_rendered_target_lands_where_the_calibration_projects_it(registry, rigs, east):
    world, sims = _sim(registry, {"position": {"north": 45.0, "east": east},
                                  "course_deg": 90.0,
                                  "size": {"length": 6.0, "width": 3.0, "height": 4.0}})
    top = _top_corners_body(world)

    mono = rigs["camera_bow"]
    view = sims["camera_bow"].render(T0)[0]
    proj = project_points(top, mono.model, mono.pose)
    assert proj.mask.all()
    assert np.abs(np.array(_extent(view.mask)) - _expected(proj.uv)).max() <= 1

    thermal = rigs["thermal_bow"]  # its own lens and mount, 0.3 m to starboard
    view = sims["thermal_bow"].render(T0)[0]
    proj = project_points(top, thermal.model, thermal.pose)
    assert proj.mask.all()
    assert np.abs(np.array(_extent(view.mask)) - _expected(proj.uv)).max() <= 1

    stereo = rigs["stereo_bow"]
    left, right = sims["stereo_bow"].render(T0)
    # the rectified frames the driver delivers are the rendered ones (parallel eyes)
    rect_l, rect_r = stereo.stereo.rectify_pair(left.image, right.image)
    assert np.abs(rect_l.astype(int) - left.image).mean() < 1.0
    assert np.abs(rect_r.astype(int) - right.image).mean() < 1.0
    proj = project_points(top, stereo.model, stereo.pose)
    assert proj.mask.all()
    assert np.abs(np.array(_extent(left.mask)) - _expected(proj.uv)).max() <= 1
    # the right eye through P2: the same rows, shifted left by the disparity f B / Z
    R, t = _optical(stereo.pose)
    p = top @ R.T + t
    uvw = np.column_stack([p, np.ones(len(p))]) @ stereo.stereo.P2.T
    uv_right = uvw[:, :2] / uvw[:, 2:]
    assert np.all(proj.uv[:, 0] - uv_right[:, 0] > 10.0)  # about 12.7 px at 45 m
    assert np.abs(np.array(_extent(right.mask)) - _expected(uv_right)).max() <= 1


def _optical(pose: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    from edge.perception.projection import body_to_optical

    return body_to_optical(pose)
