"""Is a bare capture an XT32's? ``edge replay capture.pcap`` asks this without ``--driver``.

Evidence: 1080-byte datagrams that pass the protocol 6.1 checks (SOP, 32 lasers, 8 blocks,
a known return mode) on whatever port they were sent to, and an angle-correction CSV given
with ``--metadata`` or beside the capture (same stem first, else the one CSV there that
parses as XT32 angles). Without a CSV the nominal angles are used, and the reason says so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from drivers.hesai_xt32.calibration import CalibrationError, load_angles
from drivers.hesai_xt32.gps import DEFAULT_GPS_PORT, GPS_HEADER, GPS_PACKET_SIZE
from drivers.hesai_xt32.protocol import PACKET_SIZE, check_packet
from edge.sensor_guess import CaptureSummary, ReplayGuess

MAX_CALIBRATION_BYTES = 1 << 20


def _point_ports(capture: CaptureSummary) -> list[int]:
    """Ports whose 1080-byte datagrams are valid XT32 packets, busiest first."""
    ports = [port for (port, size), payloads in capture.samples.items()
             if size == PACKET_SIZE and any(check_packet(p) is None for p in payloads)]
    return sorted(ports, key=lambda p: -capture.count(p, PACKET_SIZE))


def _gps_port(capture: CaptureSummary) -> int | None:
    for (port, size), payloads in capture.samples.items():
        if size == GPS_PACKET_SIZE and any(p[:2] == GPS_HEADER for p in payloads):
            return port
    return None


def _parses(path: Path) -> bool:
    try:
        if path.stat().st_size > MAX_CALIBRATION_BYTES:
            return False
        load_angles(path)
    except (OSError, CalibrationError):
        return False
    return True


def _calibration(capture: CaptureSummary) -> Path | None:
    """The angle CSV to use: the given file, the same-stem one, or the only one that parses."""
    found = [p for p in capture.candidates(".csv") if _parses(p)]
    if not found:
        return None
    if found[0].stem == capture.path.stem or len(found) == 1:
        return found[0]
    return None  # several calibrations beside the capture: none is obviously its own


def guess_replay(capture: CaptureSummary) -> ReplayGuess | None:
    """The XT32 sensor block for ``capture``, or None when nothing in it is an XT32's."""
    ports = _point_ports(capture)
    calibration = _calibration(capture)
    given = capture.metadata is not None
    if not ports and calibration is None:
        return None
    confidence = (0.5 if ports else 0.0) + (0.0 if calibration is None else 0.3 if given else 0.2)
    options: dict[str, Any] = {}
    why = []
    if calibration is not None:
        options["calibration"] = str(calibration)
        why.append(f"calibration {calibration.name}")
    if ports:
        port = ports[0]
        n = capture.count(port, PACKET_SIZE)
        why.append(f"{n} {PACKET_SIZE}-byte protocol 6.1 packets to port {port}")
        options["listen"] = f"0.0.0.0:{port}"
    else:
        why.append("no XT32 packets among the first datagrams")
    gps = _gps_port(capture)
    if gps is not None and gps != DEFAULT_GPS_PORT:
        options["gps_listen"] = f"0.0.0.0:{gps}"
    if gps is not None:
        why.append(f"GPS packets to {gps}")
    if given and calibration is None:  # XT32 packets, but the file named is not for them
        return ReplayGuess(confidence, ", ".join(why), options,
                           needs=f"an XT32 angle-correction CSV, which {capture.metadata} is "
                                 "not (leave --metadata out for the nominal angles)")
    if calibration is None:
        why.append("nominal angles: no calibration CSV beside it")
    return ReplayGuess(confidence, ", ".join(why), options)
