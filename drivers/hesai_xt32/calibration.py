"""Hesai XT32 calibration files: per-channel angle corrections and firing times.

Angle file (the sensor serves its own over PTC 0x05): header ``Channel,Elevation,Azimuth``, then
32 lines ``<1-based channel>,<elevation deg>,<azimuth offset deg>``. As nebula does, any line
that does not have exactly 3 comma-separated fields is ignored; CRLF endings and a UTF-8 BOM
are tolerated. Firetime file: header ``Channel,fire time(us)``, then ``<channel>,<us>``.
Without a file the nominal values shipped with the Hesai SDK (in ``drivers/data``) are used.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import numpy.typing as npt

N_CHANNELS = 32
NOMINAL_ANGLES = "PandarXT32_nominal_angles.csv"
NOMINAL_FIRETIMES = "PandarXT32_firetimes.csv"


class CalibrationError(ValueError):
    """A calibration file is unreadable or invalid; the message names the file and line."""


@dataclass(frozen=True, eq=False)
class Xt32Calibration:
    """Per-channel angles (degrees, index = 0-based channel) and firing times (µs).

    The per-channel trigonometric constants the decoder needs are computed once here.
    """

    elevation_deg: npt.NDArray[np.float64]
    azimuth_offset_deg: npt.NDArray[np.float64]
    firetime_us: npt.NDArray[np.float64]
    source: str = "nominal"
    # Derived, shape (32,): cos(el) * exp(i * offset) as complex64, sin(el), cos(el).
    horizontal: npt.NDArray[np.complex64] = field(init=False, repr=False)
    sin_el: npt.NDArray[np.float32] = field(init=False, repr=False)
    cos_el: npt.NDArray[np.float32] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("elevation_deg", "azimuth_offset_deg", "firetime_us"):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != (N_CHANNELS,):
                raise CalibrationError(f"{self.source}: {name} must have {N_CHANNELS} values")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        el = np.deg2rad(self.elevation_deg)
        off = np.deg2rad(self.azimuth_offset_deg)
        object.__setattr__(self, "horizontal", (np.cos(el) * np.exp(1j * off)).astype(np.complex64))
        object.__setattr__(self, "sin_el", np.sin(el).astype(np.float32))
        object.__setattr__(self, "cos_el", np.cos(el).astype(np.float32))

    @classmethod
    def load(cls, angles: str | Path | None = None,
             firetimes: str | Path | None = None) -> Xt32Calibration:
        """Angles and firetimes from files; ``None`` picks the nominal packaged file."""
        el, az, asrc = load_angles(angles) if angles is not None else nominal_angles()
        ft, _ = load_firetimes(firetimes) if firetimes is not None else nominal_firetimes()
        return cls(el, az, ft, source=asrc)


def _lines(text: str) -> list[str]:
    return text.lstrip("\ufeff").replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _number(text: str, source: str, lineno: int, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise CalibrationError(f"{source}, line {lineno}: {what} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise CalibrationError(f"{source}, line {lineno}: {what} {text!r} is not finite")
    return value


def _channel(text: str, source: str, lineno: int, seen: set[int]) -> int:
    try:
        ch = int(text)
    except ValueError:
        raise CalibrationError(f"{source}, line {lineno}: channel {text!r} is not an integer") from None
    if not 1 <= ch <= N_CHANNELS:
        raise CalibrationError(f"{source}, line {lineno}: channel {ch} outside 1..{N_CHANNELS}")
    if ch in seen:
        raise CalibrationError(f"{source}, line {lineno}: channel {ch} appears twice")
    seen.add(ch)
    return ch


def _check_complete(seen: set[int], source: str) -> None:
    missing = sorted(set(range(1, N_CHANNELS + 1)) - seen)
    if missing:
        raise CalibrationError(f"{source}: no line for channel(s) {missing}")


def _is_header(first_field: str) -> bool:
    return not first_field.strip().lstrip("+-").isdigit()


def _channel_rows(text: str, source: str, keep: Callable[[list[str]], bool]
                  ) -> Iterator[tuple[int, int, list[str]]]:
    """(line number, 0-based channel, fields) of each data line; the header line is skipped,
    lines ``keep`` rejects are ignored, and every channel must appear exactly once."""
    seen: set[int] = set()
    header_done = False
    for lineno, line in enumerate(_lines(text), start=1):
        fields = [f.strip() for f in line.split(",")]
        if not keep(fields):
            continue
        if not header_done and _is_header(fields[0]):
            header_done = True
            continue
        header_done = True
        yield lineno, _channel(fields[0], source, lineno, seen) - 1, fields
    _check_complete(seen, source)


def parse_angles(text: str, source: str = "<text>") -> tuple[np.ndarray, np.ndarray]:
    """(elevation_deg, azimuth_offset_deg), each (32,) float64 indexed by 0-based channel."""
    el = np.zeros(N_CHANNELS)
    az = np.zeros(N_CHANNELS)
    # nebula skips any line without exactly 3 fields
    for lineno, ch, fields in _channel_rows(text, source, lambda f: len(f) == 3):
        e = _number(fields[1], source, lineno, "elevation")
        a = _number(fields[2], source, lineno, "azimuth offset")
        if not -90.0 <= e <= 90.0:
            raise CalibrationError(f"{source}, line {lineno}: elevation {e} outside -90..90 deg")
        if not -180.0 <= a <= 180.0:
            raise CalibrationError(f"{source}, line {lineno}: azimuth offset {a} outside ±180 deg")
        el[ch], az[ch] = e, a
    return el, az


def parse_firetimes(text: str, source: str = "<text>") -> np.ndarray:
    """Firing time of each channel in µs, (32,) float64 indexed by 0-based channel."""
    ft = np.zeros(N_CHANNELS)
    for lineno, ch, fields in _channel_rows(text, source, lambda f: len(f) >= 2 and f[0] != ""):
        t = _number(fields[1], source, lineno, "fire time")
        if not 0.0 <= t < 1000.0:
            raise CalibrationError(f"{source}, line {lineno}: fire time {t} µs outside 0..1000")
        ft[ch] = t
    return ft


def _read(path: str | Path) -> str:
    p = Path(path)
    try:
        return p.read_bytes().decode("utf-8")
    except OSError as err:
        raise CalibrationError(f"{p}: cannot read calibration file ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise CalibrationError(f"{p}: not UTF-8 text ({err.reason} at byte {err.start})") from None


def load_angles(path: str | Path) -> tuple[np.ndarray, np.ndarray, str]:
    """Parse an angle-correction CSV file: (elevation_deg, azimuth_offset_deg, source)."""
    el, az = parse_angles(_read(path), str(path))
    return el, az, str(path)


def load_firetimes(path: str | Path) -> tuple[np.ndarray, str]:
    """Parse a firetime CSV file: (firetime_us, source)."""
    return parse_firetimes(_read(path), str(path)), str(path)


def _packaged(name: str) -> tuple[str, str]:
    ref = resources.files("drivers").joinpath("data").joinpath(name)  # one part: Python 3.10
    return ref.read_text(encoding="utf-8"), f"drivers/data/{name}"


def nominal_angles() -> tuple[np.ndarray, np.ndarray, str]:
    """The Hesai SDK's nominal XT32 angles: +15 .. -16 deg in 1 deg steps, no offsets."""
    text, src = _packaged(NOMINAL_ANGLES)
    el, az = parse_angles(text, src)
    return el, az, src


def nominal_firetimes() -> tuple[np.ndarray, str]:
    """The Hesai SDK's nominal XT32 firing times: 6 + 1.512 * (ch - 1) µs."""
    text, src = _packaged(NOMINAL_FIRETIMES)
    return parse_firetimes(text, src), src
