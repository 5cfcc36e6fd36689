"""The mavlink sink: OBSTACLE_DISTANCE / _3D / HEARTBEAT encoders, the picture at the send
instant, and the sink on loopback and on a serial port that vanishes."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import socket

import numpy as np
import pytest
from pydantic import ValidationError
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from edge import geo
from edge.channel import Latest
from edge.config import Mount, PerceptionConfig, SinkSpec, StrategySpec, VesselConfig
from edge.errors import DeviceOpenError, DriverError
from edge.messages import Bundle, NavState, PointCloud, SectorRanges, Target, TargetReport
from edge.occupancy import sector_ranges
from edge.outputs.mavlink import (
    UNKNOWN_CM,
    Encoder,
    blind_mask,
    compensate,
    cover,
    distances_cm,
    picture,
)
from edge.plugins import build_registry
from edge.strategy import StageClock
from plugins.sinks.mavlink import MavlinkSink, MavlinkSinkOptions

NS = 1_000_000_000
T = 1_748_779_200 * NS  # 2025-06-01T12:00:00Z
OWN = NavState(t_ns=T, lat_deg=63.44, lon_deg=10.40, alt_m=0.0, heading_rad=math.radians(90.0),
               sog_mps=0.0, cog_rad=math.radians(90.0))


def target(tid: int, body_deg: float, rng: float, own: NavState = OWN, status: str = "T",
           **kw: float) -> Target:
    """A target ``rng`` m away at ``body_deg`` clockwise from the bow of ``own``."""
    brg = own.heading_rad + math.radians(body_deg)
    la, lo, _ = geo.ned_to_geodetic(np.array([rng * math.cos(brg), rng * math.sin(brg), 0.0]),
                                    own.lat_deg, own.lon_deg)
    r, b = geo.range_bearing(own.lat_deg, own.lon_deg, float(la[0]), float(lo[0]))
    return Target(track_id=tid, number=tid % 100, t_ns=own.t_ns, lat_deg=float(la[0]),
                  lon_deg=float(lo[0]), range_m=r, bearing_rad=b, status=status,
                  **kw)  # type: ignore[arg-type]


def decode(frame: bytes) -> mavlink.MAVLink_message:
    msgs = mavlink.MAVLink(None).parse_buffer(frame)
    assert msgs is not None
    assert len(msgs) == 1
    return msgs[0]


def no_lidar(n: int = 72) -> SectorRanges:
    return SectorRanges(T, np.full(n, np.inf))


def hits(msg: mavlink.MAVLink_message) -> dict[int, int]:
    return {j: d for j, d in enumerate(msg.distances) if msg.min_distance <= d <= msg.max_distance}


# -- encoders -----------------------------------------------------------------------------

def test_a_target_lands_in_its_body_sector_in_cm_and_the_rest_reads_no_obstacle() -> None:
    rep = TargetReport(T, OWN, (target(1, 37.0, 42.0),), sectors=no_lidar())
    msg = decode(Encoder(1, 196).obstacle_distance(picture(rep, T)))
    assert msg.get_type() == "OBSTACLE_DISTANCE"
    assert msg.get_srcSystem() == 1
    assert msg.get_srcComponent() == 196
    assert msg.frame == 12 == mavlink.MAV_FRAME_BODY_FRD
    assert msg.increment_f == 5.0
    assert msg.increment == 5
    assert msg.angle_offset == 0.0
    assert msg.min_distance == 50
    assert msg.max_distance == 20000
    assert msg.time_usec == T // 1000  # UNIX epoch us of the send instant
    assert msg.sensor_type == mavlink.MAV_DISTANCE_SENSOR_LASER
    assert len(msg.distances) == 72
    assert hits(msg) == {7: 4199} or hits(msg) == {7: 4200}  # 37 deg: the sector of 35
    assert sum(d == 20001 for d in msg.distances) == 71  # max_distance + 1: nothing there


def test_without_lidar_sectors_only_the_tracks_are_known_and_blind_arcs_read_unknown() -> None:
    rep = TargetReport(T, OWN, (target(1, -90.0, 20.0),))  # no SectorRanges at all
    d = decode(Encoder().obstacle_distance(picture(rep, T))).distances
    assert d[54] == 2000
    assert sum(v == UNKNOWN_CM for v in d) == 71
    blind = blind_mask([(170.0, 190.0)])
    assert np.flatnonzero(blind).tolist() == [34, 35, 36, 37, 38]
    rep = TargetReport(T, OWN, (), sectors=no_lidar())
    d = decode(Encoder().obstacle_distance(picture(rep, T, blind))).distances
    assert [j for j, v in enumerate(d) if v == UNKNOWN_CM] == [34, 35, 36, 37, 38]
    assert blind_mask([(350.0, 10.0)]).nonzero()[0].tolist() == [0, 1, 2, 70, 71]


def test_ranges_are_clipped_to_the_sensor_limits_and_the_uint16() -> None:
    r = np.array([0.1, 0.5, 12.345, 199.99, 200.0, 250.0, np.inf, np.inf])
    seen = np.array([True] * 7 + [False])
    assert distances_cm(r, seen, 0.5, 200.0).tolist() == [50, 50, 1234, 19999, 20000, 20001,
                                                          20001, 65535]
    top = distances_cm(np.array([655.34, np.inf]), np.ones(2, bool), 1.0, 655.34)
    assert top.tolist() == [65534, 65535]  # max + 1 still fits; beyond it cannot
    with pytest.raises(ValueError, match="max_m"):
        distances_cm(r, seen, 1.0, 700.0)
    with pytest.raises(ValidationError, match="max_distance_m"):
        MavlinkSinkOptions(max_distance_m=700.0)


def test_a_hull_fills_the_sectors_it_crosses_at_its_own_distance_there() -> None:
    # a 40 m ship broadside on, 30 m off the starboard beam: the near side at 28 m abeam,
    # farther off in the sectors towards its bow and stern (the nearest of its side within
    # each sector, not the nearest point's 28 m everywhere)
    ship = target(5, 90.0, 30.0, length_m=40.0, width_m=4.0, orientation_rad=OWN.heading_rad)
    pic = picture(TargetReport(T, OWN, (ship,), sectors=no_lidar()), T)
    got = np.flatnonzero(np.isfinite(pic.ranges_m))
    span = math.degrees(math.atan2(20.0, 28.0))  # 35.5 deg either side of the beam
    want = [j for j in range(72) if abs(j * 5 - 90) - 2.5 < span]
    assert got.tolist() == want
    off = np.radians(np.maximum(np.abs(np.array(want) * 5.0 - 90.0) - 2.5, 0.0))
    assert np.allclose(pic.ranges_m[got], 28.0 / np.cos(off), atol=0.3)
    assert pic.ranges_m[18] == pytest.approx(28.0, abs=0.01)
    # an extent without a known axis: a square of its longer side
    odd = target(9, 90.0, 30.0, length_m=40.0, width_m=4.0, orientation_rad=math.nan)
    pic = picture(TargetReport(T, OWN, (odd,), sectors=no_lidar()), T)
    assert np.nanmin(pic.ranges_m) == pytest.approx(10.0, abs=0.01)
    # a camera-only target has no extent: one sector
    cam = target(6, -10.0, 80.0, source="camera")  # type: ignore[arg-type]
    pic = picture(TargetReport(T, OWN, (cam,), sectors=no_lidar()), T)
    assert np.flatnonzero(np.isfinite(pic.ranges_m)).tolist() == [70]
    # an acquiring track (velocity not settled yet) is an obstacle; a lost one is not
    rep = TargetReport(T, OWN, (target(7, 0.0, 50.0, status="Q"),
                                target(8, 20.0, 60.0, status="L")), sectors=no_lidar())
    pic = picture(rep, T)
    assert np.flatnonzero(np.isfinite(pic.ranges_m)).tolist() == [0]
    assert pic.ranges_m[0] == pytest.approx(50.0, abs=0.01)
    assert [t.track_id for t in pic.targets.targets] == [7]


def test_the_picture_is_the_nearer_of_the_lidar_sector_and_the_track() -> None:
    r = np.full(72, np.inf)
    r[7], r[20] = 30.0, 15.0  # the LiDAR: something at 35 deg, 30 m and at 100 deg, 15 m
    rep = TargetReport(T, OWN, (target(1, 35.0, 42.0), target(2, 100.0, 9.0)),
                       sectors=SectorRanges(T, r))
    pic = picture(rep, T)
    assert pic.ranges_m[7] == pytest.approx(30.0)
    assert pic.ranges_m[20] == pytest.approx(9.0, abs=0.01)
    assert np.isfinite(pic.ranges_m).sum() == 2


def test_obstacle_distance_3d_per_tracked_target_in_body_frd_with_one_stamp() -> None:
    ahead = target(70000, 0.0, 50.0)  # ids wrap in 16 bits
    stbd = target(2, 90.0, 20.0, length_m=10.0, width_m=2.0, orientation_rad=OWN.heading_rad)
    far = target(3, 180.0, 300.0)  # beyond max_distance: ArduPilot would drop it
    acquiring = target(4, 45.0, 30.0, status="Q")  # an obstacle before its velocity settles
    lost = target(5, 135.0, 10.0, status="L")  # no longer there
    rep = TargetReport(T, OWN, (ahead, stbd, far, acquiring, lost))
    frames = Encoder().obstacles_3d(picture(rep, T), 123_456, limit=20)
    msgs = [decode(f) for f in frames]
    assert [m.get_type() for m in msgs] == ["OBSTACLE_DISTANCE_3D"] * 3
    assert {m.time_boot_ms for m in msgs} == {123_456}
    assert all(m.frame == 12 for m in msgs)
    near, acq, fwd = msgs  # nearest first
    assert near.obstacle_id == 2
    assert acq.obstacle_id == 4
    assert math.hypot(acq.x, acq.y) == pytest.approx(30.0, abs=0.01)
    assert fwd.obstacle_id == 70000 % 0xFFFF
    assert (near.x, near.y, near.z) == pytest.approx((0.0, 19.0, 0.0), abs=0.01)  # its near side
    assert (fwd.x, fwd.y) == pytest.approx((50.0, 0.0), abs=0.01)
    assert (fwd.min_distance, fwd.max_distance) == (0.5, 200.0)
    assert len(Encoder().obstacles_3d(picture(rep, T), 1, limit=1)) == 1


def test_heartbeat_is_an_onboard_controller_without_an_autopilot() -> None:
    hb = decode(Encoder(3, 197).heartbeat())
    assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_INVALID
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (3, 197)
    assert Encoder().heartbeat()[0] == 253  # MAVLink 2 framing


# -- the send instant ---------------------------------------------------------------------

def test_lidar_sectors_are_moved_by_the_own_ship_travel_and_turn_since_the_frame() -> None:
    moving = dataclasses.replace(OWN, sog_mps=5.0, cog_rad=OWN.heading_rad)
    r = np.full(72, np.inf)
    r[0] = 40.0  # dead ahead
    got = cover(compensate(SectorRanges(T, r), moving, T + 400_000_000), min_overlap_deg=1.25)
    assert got[0] == pytest.approx(38.0, abs=0.05)  # 2 m nearer 0.4 s later
    assert np.isfinite(got).sum() == 1  # a little wider, not a sector more either side
    # the conservative cover (any overlap) does grow it
    assert np.isfinite(cover(compensate(SectorRanges(T, r), moving, T + 400_000_000))).sum() == 3
    # turning to starboard at 10 deg/s: a point at 30 deg is at 25 deg half a second on
    turning = dataclasses.replace(OWN, yaw_rate_rps=math.radians(10.0))
    r = np.full(72, np.inf)
    r[6] = 30.0
    got = cover(compensate(SectorRanges(T, r), turning, T + 500_000_000), min_overlap_deg=1.25)
    assert np.flatnonzero(np.isfinite(got)).tolist() == [5]
    assert got[5] == pytest.approx(30.0)
    # the whole report: a still world seen from a moving ship is where the LiDAR says
    pts = np.array([[60.0, -20.0, 0.0], [10.0, 25.0, -1.0]])
    sr = sector_ranges(pts, T)
    later = T + 300_000_000
    pic = picture(TargetReport(T, moving, sectors=sr), later)
    moved = pts[:, :2] - [1.5, 0.0]  # 5 m/s * 0.3 s along the bow
    for x, y in moved:
        j = round(math.degrees(math.atan2(y, x)) / 5.0) % 72
        assert pic.ranges_m[j] == pytest.approx(math.hypot(x, y), abs=0.05)


def test_targets_are_moved_to_the_send_instant_with_the_heading_then() -> None:
    own = dataclasses.replace(OWN, yaw_rate_rps=math.radians(5.0))
    # 100 m dead ahead, coming at us at 10 m/s: 1 s later 90 m, 5 deg to port
    tg = target(1, 0.0, 100.0, own, course_rad=own.heading_rad + math.pi, speed_mps=10.0)
    pic = picture(TargetReport(T, own, (tg,)), T + NS)
    j = np.flatnonzero(np.isfinite(pic.ranges_m)).tolist()
    assert j == [71]
    assert pic.ranges_m[71] == pytest.approx(90.0, abs=0.05)
    (x, y), = pic.targets.nearest
    assert math.degrees(math.atan2(y, x)) == pytest.approx(-5.0, abs=0.01)


# -- the sink -----------------------------------------------------------------------------

def make_sink(**opts: object) -> MavlinkSink:
    sink = MavlinkSink(SinkSpec("mavlink#1", "mavlink", MavlinkSinkOptions(**opts)))
    return sink


def test_options_registration_and_clear_errors() -> None:
    registry = build_registry(load_entry_points=False)
    entry = registry.sinks.get("mavlink")
    assert entry.options is MavlinkSinkOptions
    o = MavlinkSinkOptions()
    assert (o.target, o.port, o.rate_hz, o.heartbeat_hz) == ("127.0.0.1:14550", None, 10.0, 1.0)
    assert (o.system_id, o.component_id) == (1, 196)
    assert MavlinkSinkOptions(port="/dev/ttyUSB0").target is None
    with pytest.raises(ValidationError, match="connection"):
        MavlinkSinkOptions(connection="udpout:127.0.0.1:14550")  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="not both"):
        MavlinkSinkOptions(target="127.0.0.1:14550", port="/dev/ttyUSB0")
    with pytest.raises(ValidationError, match="target"):
        MavlinkSinkOptions(target="nowhere")
    with pytest.raises(ValidationError, match="min_distance_m"):
        MavlinkSinkOptions(min_distance_m=300.0)


def test_a_stale_report_sends_nothing_and_is_counted() -> None:
    sink = make_sink()
    rep = TargetReport(T, OWN, (target(1, 0.0, 50.0),), sectors=no_lidar())
    sink.utc_now = lambda: T + 300_000_000
    assert len(sink.burst(rep)) == 2
    assert sink.fresh
    sink.utc_now = lambda: T + 1_500_000_000  # older than stale_after_s (1 s)
    assert sink.burst(rep) == []
    assert sink.counters["stale"] == 1
    assert not sink.fresh
    assert decode(sink.heartbeat()).system_status == mavlink.MAV_STATE_STANDBY
    assert sink.burst(None) == []
    assert sink.counters["no_report"] == 1


async def _run_for(sink: MavlinkSink, seconds: float, report: TargetReport | None) -> None:
    reports: Latest[TargetReport] = Latest()
    task = asyncio.create_task(sink.run(reports))
    end = asyncio.get_running_loop().time() + seconds
    while asyncio.get_running_loop().time() < end and not task.done():
        if report is not None:
            reports.put(report)
        await asyncio.sleep(0.05)
    if task.done():
        task.result()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


def test_udp_bursts_and_heartbeats_reach_a_receiver_and_its_heartbeat_is_counted() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    sink = make_sink(target=f"127.0.0.1:{rx.getsockname()[1]}", rate_hz=20.0, heartbeat_hz=5.0)
    gcs = mavlink.MAVLink(None, 255, 190)
    got: list[mavlink.MAVLink_message] = []
    parser = mavlink.MAVLink(None)

    async def main() -> None:
        loop = asyncio.get_running_loop()

        def readable() -> None:
            while True:
                try:
                    data, src = rx.recvfrom(4096)
                except BlockingIOError:
                    return
                got.extend(parser.parse_buffer(data) or [])
                rx.sendto(gcs.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                               0, 0, 0).pack(gcs), src)

        loop.add_reader(rx.fileno(), readable)
        sink.utc_now = lambda: T + 100_000_000
        try:
            await _run_for(sink, 0.8, TargetReport(T, OWN, (target(1, 0.0, 50.0),),
                                                   sectors=no_lidar()))
        finally:
            loop.remove_reader(rx.fileno())

    asyncio.run(main())
    rx.close()
    kinds = [m.get_type() for m in got]
    assert kinds.count("OBSTACLE_DISTANCE") >= 8
    assert kinds.count("OBSTACLE_DISTANCE_3D") == kinds.count("OBSTACLE_DISTANCE")
    assert kinds.count("HEARTBEAT") >= 2
    assert sink.counters["rx_heartbeats"] >= 1
    assert sink.counters["link_errors"] == 0


def test_a_udp_peer_that_is_not_there_is_counted_logged_once_and_ridden_out(caplog) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    sink = make_sink(target=f"127.0.0.1:{port}", rate_hz=20.0)
    sink.utc_now = lambda: T
    with caplog.at_level("WARNING"):
        asyncio.run(_run_for(sink, 0.6, TargetReport(T, OWN, sectors=no_lidar())))
    assert sink.counters["link_errors"] >= 3  # ECONNREFUSED, every other datagram
    assert sink.counters["bursts"] >= 8  # and it kept going
    assert sum("ECONNREFUSED" in r.getMessage() or "refused" in r.getMessage()
               for r in caplog.records) == 1


def test_a_serial_port_that_vanishes_raises_for_the_supervisor_and_is_counted() -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    sink = make_sink(port=path, baud=115200, rate_hz=20.0)
    sink.utc_now = lambda: T
    got = bytearray()

    async def main() -> None:
        reports: Latest[TargetReport] = Latest()
        task = asyncio.create_task(sink.run(reports))
        loop = asyncio.get_running_loop()
        for _ in range(10):
            reports.put(TargetReport(T, OWN, sectors=no_lidar()))
            await asyncio.sleep(0.05)
            while True:  # drain what the sink wrote
                try:
                    os.set_blocking(master, False)
                    got.extend(os.read(master, 65536))
                except BlockingIOError:
                    break
        os.close(master)  # unplugged
        os.close(slave)
        end = loop.time() + 5.0
        while not task.done() and loop.time() < end:
            reports.put(TargetReport(T, OWN, sectors=no_lidar()))
            await asyncio.sleep(0.05)
        assert task.done(), "the sink should have failed"
        with pytest.raises((OSError, DriverError)):
            task.result()

    asyncio.run(main())
    msgs = mavlink.MAVLink(None).parse_buffer(bytes(got)) or []
    assert any(m.get_type() == "OBSTACLE_DISTANCE" for m in msgs)
    assert sink.counters["link_errors"] >= 1
    with pytest.raises(DeviceOpenError):  # the supervisor's next start: the port is gone
        asyncio.run(_run_for(sink, 0.2, None))


# -- the strategies' obstacle points -------------------------------------------------------

def _box_cloud(t_ns: int) -> PointCloud:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.5, 0.5, (2000, 3)) * [6.0, 3.0, 2.0] + [30.0, 15.0, -1.0]
    n = len(pts)
    return PointCloud("bow", t_ns, pts.astype(np.float32), np.full(n, t_ns, np.int64),
                      np.full(n, 60, np.float32), np.zeros(n, np.uint16), np.zeros(n, np.uint8))


@pytest.mark.parametrize("name", ["lidar", "late"])
def test_the_strategies_keep_the_obstacle_points_of_their_last_tick(name: str) -> None:
    from plugins.strategies.late import LateOptions, LateStrategy
    from plugins.strategies.lidar import LidarStrategy, LidarStrategyOptions

    if name == "lidar":
        s = LidarStrategy(StrategySpec("lidar", LidarStrategyOptions(classify=False),
                                       PerceptionConfig(), VesselConfig(), {"bow": Mount()}))
    else:
        s = LateStrategy(StrategySpec("late", LateOptions(cameras=["eo"], classify=False,
                                                  pipeline="inline"),
                                      PerceptionConfig(), VesselConfig(), {"bow": Mount()}))
    assert s.obstacle_cloud() is None
    b = Bundle(T, {"bow": _box_cloud(T)}, None)
    q = s.select_level(b)
    dets = s.process(b, q, StageClock())
    assert len(dets) == 1
    cloud = s.obstacle_cloud()
    assert cloud is not None
    assert len(cloud) > 1000
    sr = sector_ranges(cloud, T)
    near = math.hypot(27.0, 13.5)
    j = int(np.argmin(sr.ranges_m))
    assert sr.ranges_m[j] == pytest.approx(near, abs=1.0)
    empty = Bundle(T + NS, {}, None)
    s.process(empty, s.select_level(empty), StageClock())
    assert s.obstacle_cloud() is None  # no LiDAR this tick: no sectors, not the last ones


def test_targets_move_as_target_motion_at_moves_them_all_at_once() -> None:
    from edge.outputs.mavlink import body_targets
    from edge.target_motion import at

    own = dataclasses.replace(OWN, sog_mps=3.0, cog_rad=math.radians(80.0),
                              yaw_rate_rps=math.radians(2.0))
    rng = np.random.default_rng(4)
    tgs = [target(i, float(rng.uniform(-180, 180)), float(rng.uniform(5, 600)), own,
                  course_rad=float(rng.uniform(0, 6.28)), speed_mps=float(rng.uniform(0, 12)))
           for i in range(30)]
    now = T + 700_000_000
    body = body_targets(tgs, own, now)
    heading = own.heading_rad + own.yaw_rate_rps * 0.7
    for tg, (x, y) in zip(tgs, body.centre, strict=True):
        m = at(tg, own, now)
        b = m.bearing_rad - heading
        assert (x, y) == pytest.approx((m.range_m * math.cos(b), m.range_m * math.sin(b)),
                                       abs=0.01)


def test_a_still_hull_yields_to_the_lidar_where_the_lidar_sees_it() -> None:
    """A quay's track stands 3 m nearer than its face (its centre is that of the part the
    LiDAR saw): where the LiDAR sees the face, the sector reads the face; where the LiDAR saw
    nothing, or only something far behind, the hull counts. A moving boat's hull counts as
    moved, however far the tick's LiDAR put it."""
    quay = target(1, 90.0, 40.0, length_m=60.0, width_m=10.0,
                  orientation_rad=OWN.heading_rad)  # near side 35 m abeam
    r = np.full(72, np.inf)
    r[18] = 38.0  # the face, abeam
    r[20] = 150.0  # beyond the hull: the LiDAR missed the quay there this scan
    pic = picture(TargetReport(T, OWN, (quay,), sectors=SectorRanges(T, r)), T)
    assert pic.ranges_m[18] == pytest.approx(38.0)
    assert pic.ranges_m[20] < 40.0
    boat = target(2, 90.0, 40.0, speed_mps=3.0, length_m=6.0, width_m=2.0,
                  orientation_rad=OWN.heading_rad)
    r[18] = 42.0  # where the tick's LiDAR saw it, before it came nearer
    pic = picture(TargetReport(T, OWN, (boat,), sectors=SectorRanges(T, r)), T)
    assert pic.ranges_m[18] == pytest.approx(39.0, abs=0.05)  # its near side, as moved
