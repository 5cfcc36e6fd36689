"""Is a bare capture an Ouster's? ``edge replay capture.pcap`` asks this without ``--driver``.

Evidence: a metadata JSON given with ``--metadata`` or beside the capture that parses as
Ouster metadata (flat or nested), and lidar datagrams of exactly the size that metadata's
profile, channel count and columns per packet give. Beside the capture, the same-stem JSON
is taken first, else the one JSON there whose packet size is in the capture (ouster-sdk's
folders hold several sensors' files). Packets of an Ouster size on 7502 with no metadata
are recognised, and the answer says the metadata is needed: it holds the beam angles.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from drivers.ouster.metadata import MetadataError, SensorInfo, load_metadata
from drivers.ouster.protocol import guess_layouts, imu_packet_size, layout_for
from edge.sensor_guess import CaptureSummary, ReplayGuess

LIDAR_PORT, IMU_PORT = 7502, 7503
MAX_METADATA_BYTES = 4 << 20


def _load(path: Path) -> SensorInfo | None:
    try:
        if path.stat().st_size > MAX_METADATA_BYTES:
            return None
        return load_metadata(path)
    except (OSError, MetadataError, ValueError):
        return None


def _ports_with(capture: CaptureSummary, size: int) -> list[int]:
    """Ports that received datagrams of ``size`` bytes, busiest first."""
    ports = [p for p, sizes in capture.ports.items() if sizes.get(size)]
    return sorted(ports, key=lambda p: -capture.count(p, size))


def _pick(capture: CaptureSummary) -> tuple[Path, SensorInfo, list[int]] | None:
    """(metadata file, its info, ports with its lidar packets) to replay with, if any."""
    parsed = [(p, info) for p in capture.candidates(".json") if (info := _load(p)) is not None]
    fits = [(p, info, _ports_with(capture, layout_for(info).size)) for p, info in parsed]
    if not fits:
        return None
    if capture.metadata is not None:
        return fits[0]
    same = [f for f in fits if f[0].stem == capture.path.stem]
    matching = [f for f in fits if f[2]]
    if same and (same[0][2] or not matching):
        return same[0]
    if len(matching) == 1:
        return matching[0]
    if len(fits) == 1:
        return fits[0]
    return None  # several sensors' metadata and no way to tell which is this capture's


def _imu_port(capture: CaptureSummary, info: SensorInfo, lidar_port: int) -> int | None:
    size = imu_packet_size(info.imu_profile, info.imu_measurements_per_packet)
    seen = [p for p in _ports_with(capture, size) if p != lidar_port]
    return seen[0] if seen else info.udp_port_imu or IMU_PORT


def guess_replay(capture: CaptureSummary) -> ReplayGuess | None:
    """The Ouster sensor block for ``capture``, or None when nothing in it is an Ouster's."""
    picked = _pick(capture)
    if picked is None:  # Ouster-sized packets on the default port can still be named
        sizes = sorted(s for s in capture.ports.get(LIDAR_PORT, {}) if guess_layouts(s))
        if not sizes:
            return None
        lays = ", ".join(f"{lay.channels} ch {lay.profile}" for lay in guess_layouts(sizes[0]))
        needs = ("its metadata JSON: give --metadata FILE (the sensor's "
                 "/api/v1/sensor/metadata)" if capture.metadata is None else
                 f"its metadata JSON, which {capture.metadata} is not")
        return ReplayGuess(0.5, f"{sizes[0]}-byte packets to {LIDAR_PORT} ({lays})",
                           needs=needs)
    path, info, ports = picked
    size = layout_for(info).size
    lidar_port = ports[0] if ports else info.udp_port_lidar or LIDAR_PORT
    imu_port = _imu_port(capture, info, lidar_port)
    confidence = (0.3 if capture.metadata is not None else 0.2) + (0.5 if ports else 0.0)
    options: dict[str, Any] = {"metadata": str(path)}
    if lidar_port != LIDAR_PORT:
        options["lidar_listen"] = f"0.0.0.0:{lidar_port}"
    if imu_port != IMU_PORT:
        options["imu_listen"] = f"0.0.0.0:{imu_port}"
    seen = (f"{capture.count(lidar_port, size)} {size}-byte lidar packets" if ports
            else f"no {size}-byte lidar packets among the first datagrams")
    return ReplayGuess(confidence, f"metadata {path.name} ({info.describe()}; {seen}; "
                                   f"ports {lidar_port}/{imu_port})", options)
