"""PCD and PLY writers: exact bytes for a known cloud, round trips, and the odd cases.

Files are z-up (ROS REP 103: x forward, y left, z up) unless ``axes="frd"`` asks for the
appliance's own axes; the header comment says which.
"""

from __future__ import annotations

import dataclasses
import struct

import numpy as np
import pytest

from edge.messages import Frame, PointCloud
from edge.pointcloud_io import read_cloud, read_pcd, read_ply, write_cloud, write_pcd, write_ply


def cloud(n: int, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    stamp = 1_700_000_000_000_000_000
    return PointCloud(
        "lidar", stamp, rng.normal(0, 50, (n, 3)).astype(np.float32),
        stamp + np.sort(rng.integers(0, 100_000_000, n)).astype(np.int64),
        rng.uniform(0, 255, n).astype(np.float32), rng.integers(0, 32, n).astype(np.uint16),
        np.zeros(n, np.uint8), frame_id=4)


def two_points() -> PointCloud:
    xyz = np.array([[1.5, -2.25, 3.0], [10.0, 0.5, -0.125]], np.float32)
    return PointCloud("bow", 1000, xyz, np.array([1000, 1250], np.int64),
                      np.array([7.0, 200.0], np.float32), np.array([3, 31], np.uint16),
                      np.zeros(2, np.uint8))


def test_pcd_bytes_are_the_standard_layout(tmp_path):
    path = write_pcd(tmp_path / "a.pcd", two_points())
    data = path.read_bytes()
    head, _, body = data.partition(b"DATA binary\n")
    lines = head.decode().splitlines()
    assert lines[0].startswith("# .PCD v0.7")
    assert "FIELDS x y z intensity" in lines
    assert "SIZE 4 4 4 4" in lines
    assert "TYPE F F F F" in lines
    assert "COUNT 1 1 1 1" in lines
    assert "WIDTH 2" in lines
    assert "HEIGHT 1" in lines
    assert "POINTS 2" in lines
    # FRD (1.5, -2.25, 3.0) is 1.5 m ahead, 2.25 m to port, 3 m below: y left, z up
    assert body == struct.pack("<8f", 1.5, 2.25, -3.0, 7.0, 10.0, -0.5, 0.125, 200.0)
    assert "# sensor bow frame sensor axes FLU stamp_ns 1000 frame_id 0" in lines
    assert ("# metres in the sensor's own frame, x forward, y left, z up (ROS REP 103)"
            in lines)


def test_frd_axes_keep_the_decoded_coordinates(tmp_path):
    path = write_pcd(tmp_path / "a.pcd", two_points(), axes="frd")
    head, _, body = path.read_bytes().partition(b"DATA binary\n")
    assert body == struct.pack("<8f", 1.5, -2.25, 3.0, 7.0, 10.0, 0.5, -0.125, 200.0)
    assert b"# sensor bow frame sensor axes FRD stamp_ns 1000" in head
    assert b"x forward, y right, z down (FRD)" in head
    with pytest.raises(ValueError, match="flu, frd"):
        write_pcd(tmp_path / "b.pcd", two_points(), axes="enu")


def test_header_names_the_body_frame(tmp_path):
    c = dataclasses.replace(two_points(), frame=Frame.BODY)
    head = write_ply(tmp_path / "a.ply", c).read_bytes().partition(b"end_header")[0].decode()
    assert "comment sensor bow frame body axes FLU stamp_ns 1000 frame_id 0" in head
    assert "comment metres in the vessel body frame, x forward, y left, z up" in head


def test_pcd_extra_fields_bytes(tmp_path):
    path = write_pcd(tmp_path / "a.pcd", two_points(), extra=True)
    head, _, body = path.read_bytes().partition(b"DATA binary\n")
    assert b"FIELDS x y z intensity t channel\n" in head
    assert b"SIZE 4 4 4 4 4 2\n" in head
    assert b"TYPE F F F F U U\n" in head
    rec = struct.Struct("<4fIH")
    assert body == (rec.pack(1.5, 2.25, -3.0, 7.0, 0, 3)
                    + rec.pack(10.0, -0.5, 0.125, 200.0, 250, 31))


def test_ply_bytes_are_binary_little_endian(tmp_path):
    path = write_ply(tmp_path / "a.ply", two_points(), extra=True)
    head, _, body = path.read_bytes().partition(b"end_header\n")
    lines = head.decode().splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    assert "element vertex 2" in lines
    assert [ln for ln in lines if ln.startswith("property")] == [
        "property float x", "property float y", "property float z",
        "property float intensity", "property uint t", "property ushort channel"]
    rec = struct.Struct("<4fIH")
    assert body == (rec.pack(1.5, 2.25, -3.0, 7.0, 0, 3)
                    + rec.pack(10.0, -0.5, 0.125, 200.0, 250, 31))
    assert "comment sensor bow frame sensor axes FLU stamp_ns 1000 frame_id 0" in lines


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
@pytest.mark.parametrize("extra", [False, True])
@pytest.mark.parametrize("axes", ["flu", "frd"])
def test_round_trip(tmp_path, suffix, extra, axes):
    c = cloud(5000, seed=3)
    path = write_cloud(tmp_path / f"f{suffix}", c, extra=extra, axes=axes)
    got = read_cloud(path)
    xyz = np.stack([got["x"], got["y"], got["z"]], axis=1)
    flip = np.array([1, -1, -1] if axes == "flu" else [1, 1, 1], np.float32)
    np.testing.assert_array_equal(xyz, c.xyz * flip)
    np.testing.assert_array_equal(got["intensity"], c.intensity)
    if extra:
        np.testing.assert_array_equal(got["t"].astype(np.int64), c.t_ns - c.stamp_ns)
        np.testing.assert_array_equal(got["channel"], c.channel)
    else:
        assert set(got) == {"x", "y", "z", "intensity"}


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_empty_frame(tmp_path, suffix):
    got = read_cloud(write_cloud(tmp_path / f"e{suffix}", cloud(0)))
    assert all(len(v) == 0 for v in got.values())


def test_unknown_suffix_is_refused(tmp_path):
    with pytest.raises(ValueError, match="pcd or .ply"):
        write_cloud(tmp_path / "x.xyz", cloud(3))


def test_reads_ascii_pcd(tmp_path):
    p = tmp_path / "ascii.pcd"
    p.write_text("# comment\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                 "WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n"
                 "1 2 3\n4.5 5 -6\n")
    got = read_pcd(p)
    np.testing.assert_array_equal(got["z"], np.array([3, -6], np.float32))


def test_ply_with_other_element_first_is_refused(tmp_path):
    p = tmp_path / "face.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement face 1\n"
                  b"property uchar n\nelement vertex 1\nproperty float x\nend_header\n")
    with pytest.raises(ValueError, match="vertex"):
        read_ply(p)
