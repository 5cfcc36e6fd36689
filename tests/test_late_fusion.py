"""Late fusion's maths on constructed data: the nearest dense range mode in a box, the
camera-only position from a box's bottom edge on the sea, and the class rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.config import Mount
from edge.geo import rotation_zyx
from edge.messages import NavState
from edge.perception.camera_model import CameraModel
from edge.perception.camera_rig import mono_rig
from edge.perception.detection2d import Box2D
from edge.perception.late_fusion import (
    camera_only_position,
    contained_clusters,
    fuse_class,
    nearest_dense_mode,
)
from edge.perception.projection import project_points

W, H, F = 640, 480, 700.0
DIST = (-0.1, 0.03, 0.0005, -0.0004, 0.0)
HEIGHT = 3.0  # camera above the sea
MOUNT = Mount(x=1.5, y=0.3, z=-HEIGHT, pitch=-1.5)


def rig():
    model = CameraModel(np.array([[F, 0, 322.0], [0, F, 236.0], [0, 0, 1]]), np.array(DIST),
                        W, H, "eo")
    return mono_rig("eo", MOUNT, model)


def nav(roll_deg: float = 0.0, pitch_deg: float = 0.0, sensor: str = "imu") -> NavState:
    return NavState(0, 54.0, 10.0, 0.0, 0.0, math.radians(roll_deg), math.radians(pitch_deg),
                    attitude_sensor=sensor)


# -- the nearest dense mode ----------------------------------------------------------------------

def boat_between_water_and_quay(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    water = rng.uniform(15.0, 45.0, 8)  # scattered wave returns in front
    boat = rng.normal(50.0, 0.6, 60)  # the hull, a metre deep
    quay = rng.uniform(56.0, 62.0, 150)  # the quay behind it: more points than the boat
    ranges = np.concatenate([water, boat, quay])
    truth = np.r_[np.zeros(8, bool), np.ones(60, bool), np.zeros(150, bool)]
    return ranges, truth


def test_mode_keeps_the_boat_not_the_water_in_front_nor_the_quay_behind() -> None:
    rng = np.random.default_rng(3)
    ranges, truth = boat_between_water_and_quay(rng)
    mask = nearest_dense_mode(ranges)
    assert mask[truth].mean() >= 0.95
    assert not mask[~truth].any()
    assert abs(ranges[mask].mean() - 50.0) < 0.5
    assert abs(ranges.mean() - 50.0) > 3.0  # the paper's mean would be pulled off


def test_mode_far_out_and_with_too_few_points() -> None:
    rng = np.random.default_rng(4)
    # at 140 m a 1 m bin: a buoy's 12 points ahead of a shore line behind
    ranges = np.r_[rng.normal(140.0, 0.4, 12), rng.uniform(150.0, 170.0, 40)]
    mask = nearest_dense_mode(ranges)
    assert mask[:12].all()
    assert not mask[12:].any()
    assert not nearest_dense_mode(np.array([30.0, 31.0])).any()
    assert not nearest_dense_mode(np.array([np.nan, -1.0, 0.0, 40.0])).any()
    assert nearest_dense_mode(np.empty(0)).shape == (0,)


def test_contained_clusters_are_those_wholly_inside_the_box() -> None:
    image = np.r_[np.zeros(50, int), np.ones(40, int), np.full(200, 2), np.full(5, -1)]
    box = np.r_[np.zeros(50, int), np.ones(38, int), np.full(30, 2), np.full(5, -1)]
    assert contained_clusters(box, image, 3).tolist() == [True, True, False]


# -- camera-only position from the bottom edge ---------------------------------------------------

def box_on_sea(point_body: np.ndarray, cam=None, half_width_px: float = 2.0) -> Box2D:
    """A narrow box whose bottom-centre is where the sea point is seen: the projection is
    in the model's pixel centres, a box's coordinates are pixel edges (half a pixel on)."""
    p = project_points(point_body.reshape(1, 3), (cam or rig()).model, MOUNT)
    assert p.mask[0]
    u, v = (float(x) + 0.5 for x in p.uv[0])
    return Box2D(u - half_width_px, v - 30.0, u + half_width_px, v, 0.9, 0, "motor_boat")


@pytest.mark.parametrize("range_m", [30.0, 60.0, 100.0, 150.0])
@pytest.mark.parametrize("bearing_deg", [-15.0, 0.0, 12.0])
def test_camera_only_range_from_the_bottom_edge(range_m: float, bearing_deg: float) -> None:
    b = math.radians(bearing_deg)
    sea = np.array([MOUNT.x + range_m * math.cos(b), MOUNT.y + range_m * math.sin(b), 0.0])
    found = camera_only_position(box_on_sea(sea), rig(), None, 0.0)
    assert found is not None
    p, sigma = found
    err = float(np.hypot(*(p - sea)[:2]))
    assert err < 0.02 * range_m, f"{err:.2f} m off at {range_m} m"
    assert abs(p[2]) < 1e-6
    assert sigma > 0.0


def test_camera_only_sigma_grows_as_range_squared_over_height() -> None:
    sig = {}
    for r in (30.0, 120.0):
        sea = np.array([MOUNT.x + r, MOUNT.y, 0.0])
        found = camera_only_position(box_on_sea(sea), rig(), None, 0.0)
        assert found is not None
        sig[r] = found[1]
    assert 12.0 < sig[120.0] / sig[30.0] < 17.0  # (120/30)^2 = 16, less the cross term
    sea = np.array([MOUNT.x + 60.0, MOUNT.y, 0.0])
    measured = camera_only_position(box_on_sea(sea), rig(), nav(), 0.0)
    assumed = camera_only_position(box_on_sea(sea), rig(), None, 0.0)
    assert measured is not None
    assert assumed is not None
    assert measured[1] < assumed[1]  # a measured attitude is worth less error


def test_camera_only_none_at_or_above_the_horizon_and_beyond_max_range() -> None:
    cam = rig()
    horizon = Box2D(300.0, 150.0, 340.0, 200.0, 0.9, 0, "ship")  # bottom above the horizon
    assert camera_only_position(horizon, cam, None, 0.0) is None
    sea = np.array([MOUNT.x + 250.0, MOUNT.y, 0.0])
    assert camera_only_position(box_on_sea(sea), cam, None, 0.0, max_range_m=200.0) is None


def test_camera_only_uses_the_measured_roll_and_pitch() -> None:
    roll, pitch = 6.0, 2.5
    level_to_body = rotation_zyx(0.0, math.radians(pitch), math.radians(roll)).T
    sea_level = np.array([MOUNT.x + 60.0, 8.0, 0.0])  # on the sea, levelled frame
    sea_body = level_to_body @ sea_level
    box = box_on_sea(sea_body)
    found = camera_only_position(box, rig(), nav(roll, pitch), 0.0)
    assert found is not None
    assert np.hypot(*(found[0] - sea_body)[:2]) < 0.02 * 60.0
    # the same box with the attitude unknown (assumed level) lands well off
    wrong = camera_only_position(box, rig(), nav(roll, pitch, sensor=""), 0.0)
    assert wrong is None or np.hypot(*(wrong[0] - sea_body)[:2]) > 0.1 * 60.0


# -- the class rule ------------------------------------------------------------------------------

def test_agreement_raises_confidence_above_either_source() -> None:
    name, prob = fuse_class("motor_boat", 0.7, 300, "motor_boat", 0.7, 40.0)
    assert name == "motor_boat"
    assert prob > 0.7


def test_no_lidar_class_leaves_the_camera_class() -> None:
    assert fuse_class("unknown", 0.0, 200, "buoy", 0.6, 40.0) == ("buoy", pytest.approx(0.6))


def test_a_sparse_cluster_yields_to_a_near_confident_camera() -> None:
    assert fuse_class("quay", 0.6, 8, "motor_boat", 0.9, 30.0)[0] == "motor_boat"


def test_a_dense_confident_cluster_beats_a_weak_far_camera() -> None:
    assert fuse_class("ship", 0.95, 2000, "motor_boat", 0.3, 400.0)[0] == "ship"


def test_class_names_are_one_spelling() -> None:
    name, prob = fuse_class("Motor boat", 0.8, 300, "motor_boat", 0.8, 40.0)
    assert name == "motor_boat"
    assert prob > 0.8


def test_the_mode_of_a_box_whose_ranges_fill_one_or_two_bins() -> None:
    # two histogram bins used to break the neighbour sum (np.convolve "same" gave 3 values)
    assert nearest_dense_mode(np.array([50.0, 50.0, 50.6])).all()
    assert nearest_dense_mode(np.array([50.0, 50.1, 50.2])).all()


def _footprint_distance(p: np.ndarray, centre: np.ndarray, yaw: float, length: float,
                        width: float) -> float:
    d = p[:2] - centre[:2]
    c, s = math.cos(yaw), math.sin(yaw)
    along, across = d[0] * c + d[1] * s, -d[0] * s + d[1] * c
    return math.hypot(max(abs(along) - length / 2, 0.0), max(abs(across) - width / 2, 0.0))


@pytest.mark.parametrize("range_m", [40.0, 90.0])
@pytest.mark.parametrize("heading_deg", [0.0, 20.0, 45.0, 70.0, 90.0, 120.0, 150.0])
def test_camera_only_places_a_hull_seen_at_an_angle_inside_its_footprint(
        range_m: float, heading_deg: float) -> None:
    """A 12 x 4 m hull's box: its bottom edge is the nearest corner, its centre column the
    middle of its extent; the point must land on the hull, not in front of its middle."""
    cam = rig()
    length, width = 12.0, 4.0
    centre = np.array([MOUNT.x + range_m * math.cos(0.1), range_m * math.sin(0.1), 0.0])
    yaw = math.radians(heading_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[a * length / 2, b * width / 2] for a in (-1, 1) for b in (-1, 1)])
    ne = centre[:2] + corners @ np.array([[c, s], [-s, c]])
    water = np.c_[ne, np.zeros(4)]
    deck = np.c_[ne, np.full(4, -1.5)]
    p = project_points(np.r_[water, deck], cam.model, MOUNT)
    assert p.mask.all()
    uv = p.uv + 0.5  # pixel centres -> pixel edges, as a detector's box is given
    box = Box2D(float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()),
                float(uv[:4, 1].max()), 0.9, 0, "motor_boat")
    found = camera_only_position(box, cam, None, 0.0)
    assert found is not None
    assert _footprint_distance(found[0], centre, yaw, length, width) < 0.005 * range_m
