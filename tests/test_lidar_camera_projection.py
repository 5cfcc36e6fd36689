"""LiDAR meets camera in one simulated world: the simulated XT32's packets decoded by the real
driver's decoder, brought into the body frame through the LiDAR's mount and projected into
the simulated camera through its mount, intrinsics and distortion, land inside each
target's ground-truth mask in the camera's render of the same instant.

This is the geometry late fusion (paper 002) and early fusion (paper 003) stand on: a wrong
axis convention, mount composition or distortion model moves the points off the targets.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from edge.config import Mount, SensorSpec
from edge.messages import PointCloud
from edge.perception.camera_model import CameraModel
from edge.perception.lidar_pipeline import merge_to_body
from edge.perception.projection import depth_channel_u8, project_points, sparse_depth_image
from edge.plugins import build_registry
from simulators.camera import CameraSim, CameraSimOptions
from simulators.clock import NS, SimClock
from simulators.device import SimDeviceSpec
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
from simulators.runner import parse_scenario
from simulators.world import World

LIDAR_MOUNT = Mount(x=2.0, z=-2.5)
CAMERA_MOUNT = Mount(x=1.5, y=0.4, z=-3.0, yaw=-8.0, pitch=-2.0)  # a little left and down
FX, W, H = 700.0, 640, 480
DIST = (-0.12, 0.05, 0.001, -0.0008, 0.0)

SCENARIO = {
    "origin": {"lat": 54.0, "lon": 10.0},
    "own_ship": {"speed_mps": 0.0, "heading_deg": 0.0},
    # the camera renders the sea as its mean plane; waves would let the LiDAR see a hull's
    # few centimetres under mean level in a trough that the camera shows as sea
    "water": {"wave_height_m": 0.0},
    "targets": [
        {"id": "boat", "class": "motor_boat", "position": {"north": 22.0, "east": -4.0},
         "course_deg": 60.0},
        {"id": "yacht", "class": "sailing_boat", "position": {"north": 35.0, "east": 9.0},
         "course_deg": 200.0},
        {"id": "buoy", "class": "buoy", "position": {"north": 18.0, "east": 6.0}},
        {"id": "ship", "class": "ship", "position": {"north": 70.0, "east": -15.0},
         "course_deg": 100.0,
         "size": {"length": 40.0, "width": 7.0, "height": 12.0}},
    ],
}


def decoded_body_points(world: World, clock: SimClock) -> tuple[np.ndarray, np.ndarray, int]:
    """One XT32 revolution through the real decoder: body-frame points, the simulator's label
    of each (matched back by position), and the frame's middle time."""
    lidar = HesaiXt32Sim(SimDeviceSpec("lidar_bow", "hesai_xt32", LIDAR_MOUNT, None,
                                       Xt32SimOptions(rpm=600, return_mode="last",
                                                      range_noise_m=0.0)), world, clock)
    registry = build_registry()
    entry = registry.drivers.get("hesai_xt32")
    spec = SensorSpec("lidar_bow", "hesai_xt32", LIDAR_MOUNT,
                      entry.options(max_range_m=200.0))  # type: ignore[misc]
    decoder = entry.factory(spec).make_decoder()
    clouds: list[PointCloud] = []
    labelled = None
    for rev in range(3):  # a frame is cut when the next one starts
        frame = lidar.render_frame(rev)
        if rev == 1:
            labelled = lidar.labelled_points(frame)
        for i, pkt in enumerate(frame.packets):
            out = decoder.feed("points", pkt.tobytes(), int(frame.packet_times_ns[i]))
            clouds += [m for m in out if isinstance(m, PointCloud)]
    assert labelled is not None
    cloud = next(c for c in clouds if c.complete
                 and lidar.rev_start_ns(1) <= np.median(c.t_ns) < lidar.rev_start_ns(2))
    xyz, _ = merge_to_body([cloud], {"lidar_bow": LIDAR_MOUNT})
    truth_xyz, _, truth_label = labelled
    dist, idx = cKDTree(truth_xyz).query(xyz)
    assert np.percentile(dist, 99) < 0.01  # decoded points are the simulated ones
    return xyz, truth_label[idx], int(np.median(cloud.t_ns))


@pytest.fixture(scope="module")
def scene():
    clock = SimClock(1_750_000_000 * NS, speed=0)
    world = World(parse_scenario(SCENARIO), clock.start_ns)
    xyz, label, t_mid = decoded_body_points(world, clock)
    cam = CameraSim(SimDeviceSpec("eo", "camera", CAMERA_MOUNT, None, CameraSimOptions(
        width=W, height=H, fx=FX, fy=FX, k1=DIST[0], k2=DIST[1], p1=DIST[2], p2=DIST[3],
        k3=DIST[4])), world, clock)
    view = cam.render(t_mid)[0]
    model = CameraModel(np.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]]), np.array(DIST),
                        W, H, "eo")
    return xyz, label, view, model, world


def test_projected_points_of_each_target_land_inside_its_mask(scene):
    xyz, label, view, model, world = scene
    proj = project_points(xyz, model, CAMERA_MOUNT)
    # a point on a hull's edge may project onto the neighbouring pixel: one pixel of slack
    grown = {i: cv2.dilate((view.mask == i).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
             for i in range(len(world.targets))}
    for i, target in enumerate(world.targets):
        mine = (label == i) & proj.mask
        assert mine.sum() >= 20, f"{target.id}: {mine.sum()} points in the image"
        u = proj.uv[mine, 0].astype(int)
        v = proj.uv[mine, 1].astype(int)
        inside = grown[i][v, u]
        # points hidden behind a nearer target in the camera's view are not in its mask
        hidden = (view.mask[v, u] >= 0) & (view.mask[v, u] != i)
        share = inside[~hidden].mean()
        assert share >= 0.97, f"{target.id}: {share:.1%} of its points inside its mask"


def test_lidar_depth_agrees_with_the_rendered_depth(scene):
    xyz, label, view, model, _ = scene
    proj = project_points(xyz, model, CAMERA_MOUNT)
    on = (label >= 0) & proj.mask
    u, v = proj.uv[on, 0].astype(int), proj.uv[on, 1].astype(int)
    same = view.mask[v, u] == label[on]
    rel = np.abs(proj.depth[on][same] - view.depth[v, u][same]) / view.depth[v, u][same]
    assert np.median(rel) < 0.02
    sparse = sparse_depth_image(proj)
    channel = depth_channel_u8(sparse, 100.0, kernel_px=5)
    # paper 003's channel: near is bright; the 18 m buoy brighter than the 70 m ship
    assert channel.dtype == np.uint8
    buoy = view.mask == 2
    ship = view.mask == 3
    assert channel[buoy].max() > channel[ship].max()


def test_a_two_degree_mount_error_moves_the_points_off_the_targets(scene):
    """The check above can fail: the same cloud through a camera mount 2 degrees off in yaw."""
    xyz, label, view, model, world = scene
    wrong = CAMERA_MOUNT.model_copy(update={"yaw": CAMERA_MOUNT.yaw + 2.0})
    proj = project_points(xyz, model, wrong)
    shares = []
    for i in range(len(world.targets)):
        mine = (label == i) & proj.mask
        u, v = proj.uv[mine, 0].astype(int), proj.uv[mine, 1].astype(int)
        shares.append((view.mask[v, u] == i).mean())
    assert min(shares) < 0.8, shares
