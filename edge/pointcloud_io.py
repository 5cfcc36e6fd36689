"""Point cloud files any viewer opens: PCD (binary) and PLY (binary little endian).

Files follow the viewers' convention, ROS REP 103 (x forward, y left, z up), so
CloudCompare, Open3D, PCL, Foxglove and RViz show the scene the right way up: the writers
turn the appliance's FRD axes (x forward, y right, z down) by 180 deg about x (y -> -y,
z -> -z, handedness kept). ``axes="frd"`` writes the FRD coordinates unchanged. The frame
(the cloud's ``frame``: the sensor's own, or the vessel body after the mount) and the axes
are named in the header comment. Metres, one record per point, fields ``x y z intensity``
as float32, and with ``extra`` also ``t`` (uint32 ns after the frame stamp, which the
header carries in a comment) and ``channel`` (uint16 laser index), like the vendors'
command-line tools write them. The small readers are for tests and tools; they read what
these writers write (and ASCII PCD) and return the file's coordinates as they are.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from edge.messages import Frame, PointCloud

_BASE = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]
_EXTRA = [("t", "<u4"), ("channel", "<u2")]
_PCD_TYPES = {"F": "f", "U": "u", "I": "i"}
_PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
              "uint": "<u4", "uint32": "<u4", "int": "<i4", "int32": "<i4",
              "ushort": "<u2", "uint16": "<u2", "short": "<i2", "int16": "<i2",
              "uchar": "u1", "uint8": "u1", "char": "i1", "int8": "i1"}
_PLY_NAMES = {"<f4": "float", "<u4": "uint", "<u2": "ushort"}
# axes -> (the sign FRD y and z take in the file, what the header says)
AXES = {"flu": (-1.0, "x forward, y left, z up (ROS REP 103)"),
        "frd": (1.0, "x forward, y right, z down (FRD)")}
_FRAME_WORDS = {Frame.SENSOR: "the sensor's own frame", Frame.BODY: "the vessel body frame"}


def _axes(axes: str) -> tuple[float, str]:
    try:
        return AXES[axes]
    except KeyError:
        raise ValueError(f"axes {axes!r}: expected one of {', '.join(AXES)}") from None


def _comments(cloud: PointCloud, axes: str) -> tuple[str, str]:
    """The header's two comment lines: the keys tools parse, then the same for a person."""
    return (f"sensor {cloud.sensor} frame {cloud.frame.value} axes {axes.upper()} "
            f"stamp_ns {cloud.stamp_ns} frame_id {cloud.frame_id}",
            f"metres in {_FRAME_WORDS.get(cloud.frame, cloud.frame.value)}, "
            f"{_axes(axes)[1]}")


def _records(cloud: PointCloud, extra: bool, axes: str) -> np.ndarray:
    sign = _axes(axes)[0]
    dtype = np.dtype(_BASE + (_EXTRA if extra else []))
    rec = np.empty(len(cloud), dtype=dtype)
    rec["x"] = cloud.xyz[:, 0]
    rec["y"] = cloud.xyz[:, 1] * np.float32(sign)  # x1 and x-1 are exact in float32
    rec["z"] = cloud.xyz[:, 2] * np.float32(sign)
    rec["intensity"] = cloud.intensity
    if extra:
        rec["t"] = np.clip(cloud.t_ns - cloud.stamp_ns, 0, 0xFFFFFFFF)
        rec["channel"] = cloud.channel
    return rec


def write_pcd(path: str | Path, cloud: PointCloud, *, extra: bool = False,
              axes: str = "flu") -> Path:
    """Write one frame as a binary PCD v0.7 file; returns the path."""
    rec = _records(cloud, extra, axes)
    names = rec.dtype.names or ()
    sizes = " ".join(str(rec.dtype[n].itemsize) for n in names)
    types = " ".join("F" if rec.dtype[n].kind == "f" else "U" for n in names)
    comments = "".join(f"# {line}\n" for line in _comments(cloud, axes))
    header = (
        f"# .PCD v0.7 - Point Cloud Data file format\n{comments}"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(names)}\n"
        f"SIZE {sizes}\n"
        f"TYPE {types}\n"
        f"COUNT {' '.join('1' for _ in names)}\n"
        f"WIDTH {len(rec)}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {len(rec)}\n"
        "DATA binary\n")
    p = Path(path)
    with open(p, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())
    return p


def write_ply(path: str | Path, cloud: PointCloud, *, extra: bool = False,
              axes: str = "flu") -> Path:
    """Write one frame as a binary little-endian PLY file; returns the path."""
    rec = _records(cloud, extra, axes)
    names = rec.dtype.names or ()
    props = "".join(f"property {_PLY_NAMES[rec.dtype[n].str]} {n}\n" for n in names)
    comments = "".join(f"comment {line}\n" for line in _comments(cloud, axes))
    header = (f"ply\nformat binary_little_endian 1.0\n{comments}"
              f"element vertex {len(rec)}\n{props}end_header\n")
    p = Path(path)
    with open(p, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())
    return p


def write_cloud(path: str | Path, cloud: PointCloud, *, extra: bool = False,
                axes: str = "flu") -> Path:
    """PCD or PLY by the file's suffix."""
    suffix = Path(path).suffix.lower()
    if suffix == ".pcd":
        return write_pcd(path, cloud, extra=extra, axes=axes)
    if suffix == ".ply":
        return write_ply(path, cloud, extra=extra, axes=axes)
    raise ValueError(f"{path}: unknown point cloud format (use .pcd or .ply)")


def _header_lines(data: bytes, end_marker: bytes) -> tuple[list[str], int]:
    lines, pos = [], 0
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0:
            raise ValueError("header without an end")
        line = data[pos:nl].decode("ascii").strip()
        pos = nl + 1
        lines.append(line)
        if line.startswith(end_marker.decode()):
            return lines, pos


def read_pcd(path: str | Path) -> dict[str, npt.NDArray[np.generic]]:
    """The fields of a PCD file written as ``DATA binary`` or ``DATA ascii``."""
    data = Path(path).read_bytes()
    lines, pos = _header_lines(data, b"DATA")
    head: dict[str, list[str]] = {}
    for line in lines:
        if line and not line.startswith("#"):
            key, *values = line.split()
            head[key] = values
    names, sizes, types = head["FIELDS"], head["SIZE"], head["TYPE"]
    counts = head.get("COUNT", ["1"] * len(names))
    if any(c != "1" for c in counts):
        raise ValueError("only COUNT 1 fields are supported")
    dtype = np.dtype([(n, f"<{_PCD_TYPES[t]}{s}") for n, s, t in zip(names, sizes, types,
                                                                        strict=True)])
    n = int(head["POINTS"][0])
    kind = head["DATA"][0]
    if kind == "binary":
        rec = np.frombuffer(data, dtype=dtype, count=n, offset=pos)
    elif kind == "ascii":
        rows = np.loadtxt(data[pos:].decode("ascii").splitlines(), ndmin=2)
        rec = np.empty(n, dtype=dtype)
        for i, name in enumerate(names):
            rec[name] = rows[:n, i]
    else:
        raise ValueError(f"PCD DATA {kind} is not supported")
    return {name: rec[name].copy() for name in names}


def read_ply(path: str | Path) -> dict[str, npt.NDArray[np.generic]]:
    """The vertex properties of a binary little-endian PLY file."""
    data = Path(path).read_bytes()
    lines, pos = _header_lines(data, b"end_header")
    if lines[0] != "ply" or lines[1] != "format binary_little_endian 1.0":
        raise ValueError("not a binary little-endian PLY file")
    n, in_vertex = 0, False
    fields: list[tuple[str, str]] = []
    for line in lines[2:]:
        parts = line.split()
        if parts[:1] == ["element"]:
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                n = int(parts[2])
            elif not fields:
                raise ValueError("only files whose first element is the vertex are supported")
        elif parts[:1] == ["property"] and in_vertex:
            fields.append((parts[2], _PLY_TYPES[parts[1]]))
    rec = np.frombuffer(data, dtype=np.dtype(fields), count=n, offset=pos)
    return {name: rec[name].copy() for name, _ in fields}


def read_cloud(path: str | Path) -> dict[str, npt.NDArray[np.generic]]:
    """Fields of a PCD or PLY file, by suffix."""
    suffix = Path(path).suffix.lower()
    return read_pcd(path) if suffix == ".pcd" else read_ply(path)
