"""Which driver a bare capture is for: ``edge replay capture.pcap`` without ``--driver``.

Only drivers know their own packets and files, so the guess goes through the registry: a
driver whose options class has a ``guess_replay`` attribute (a :class:`ReplayGuesser`) is
asked about a :class:`CaptureSummary` of the capture and answers with a
:class:`ReplayGuess` or None; the most confident answer wins. Nothing here names a driver.

A third-party driver becomes findable by replay with one line in its options class
(``ClassVar`` keeps it out of the pydantic fields, also for mypy's pydantic plugin)::

    class MyLidarOptions(BaseModel):
        guess_replay: ClassVar = staticmethod(my_guess)  # (capture) -> ReplayGuess | None

``my_guess`` reads ``capture.ports`` (UDP destination port -> payload size -> count),
``capture.samples`` (the first payloads of each port and size) and ``capture.candidates``
(the metadata file given with ``--metadata``, else files beside the capture), and returns
the sensor's configuration block (without ``driver``), a confidence and a reason the user
reads. It must not raise (a guesser that does is skipped and logged) and should return
None quickly when the packets are not its device's.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from edge.errors import DecodeError
from edge.pcap import PcapReader
from edge.plugins import Registry

_LOG = logging.getLogger(__name__)

MAX_DATAGRAMS = 4096  # enough to see every stream of a LiDAR; a capture may be gigabytes
MAX_SAMPLES = 3  # payloads kept per (port, size)
MAX_CANDIDATES = 32  # files beside the capture a guesser is shown


class GuessError(ValueError):
    """No driver recognised the capture; the message says what was seen."""


@dataclass(frozen=True)
class CaptureSummary:
    """What a guesser may look at: the first datagrams of a capture and files beside it."""

    path: Path
    datagrams: int  # how many datagrams were looked at
    ports: Mapping[int, Mapping[int, int]]  # UDP destination port -> {payload size: count}
    samples: Mapping[tuple[int, int], tuple[bytes, ...]]  # (port, size) -> first payloads
    metadata: Path | None = None  # the file given with --metadata

    def count(self, port: int, size: int) -> int:
        return int(self.ports.get(port, {}).get(size, 0))

    def candidates(self, suffix: str) -> list[Path]:
        """Files a driver may read: the ``--metadata`` file when one was given (whatever its
        suffix), else the files beside the capture ending in ``suffix``, same stem first."""
        if self.metadata is not None:
            return [self.metadata]
        folder, stem = self.path.parent, self.path.stem
        try:
            found = sorted(p for p in folder.iterdir()
                           if p.is_file() and p.suffix.lower() == suffix.lower())
        except OSError:
            return []
        found.sort(key=lambda p: p.stem != stem)  # stable: same stem first, then by name
        return found[:MAX_CANDIDATES]

    def describe(self) -> str:
        """The sizes and ports seen, for an error message."""
        if not self.ports:
            return "no UDP datagrams"
        parts = []
        for port in sorted(self.ports, key=lambda p: -sum(self.ports[p].values())):
            sizes = sorted(self.ports[port].items(), key=lambda kv: -kv[1])
            shown = ", ".join(f"{n} x {size} B" for size, n in sizes[:4])
            more = f", {len(sizes) - 4} other sizes" if len(sizes) > 4 else ""
            parts.append(f"port {port}: {shown}{more}")
        return f"{self.datagrams} datagrams ({'; '.join(parts)})"


@dataclass(frozen=True)
class ReplayGuess:
    """A driver's answer: the sensor block to replay with, how sure it is and why.

    ``confidence`` is 0..1; the packets weigh most, so that a stray file cannot outvote
    them. By convention: 0.5 when the packets are the device's, plus 0.2 for a file beside
    the capture that parses as the driver's or 0.3 for one given with ``--metadata``.
    ``needs`` says what is missing to decode (e.g. "its metadata JSON: give --metadata
    FILE") when the packets are recognised but cannot be replayed.
    """

    confidence: float
    reason: str
    options: dict[str, Any] = field(default_factory=dict)
    needs: str | None = None
    driver: str = ""  # filled in from the registry


class ReplayGuesser(Protocol):
    """The ``guess_replay`` attribute of a driver's options class (a staticmethod)."""

    def __call__(self, capture: CaptureSummary) -> ReplayGuess | None:
        """This driver's guess for ``capture``, or None when it is not this driver's."""
        ...


def summarise_capture(path: Path, metadata: Path | None = None,
                      limit: int = MAX_DATAGRAMS) -> CaptureSummary:
    """Sizes and ports of the first ``limit`` UDP datagrams of a pcap/pcapng file."""
    ports: dict[int, Counter[int]] = {}
    samples: dict[tuple[int, int], list[bytes]] = {}
    n = 0
    with open(path, "rb") as f:
        for pkt in PcapReader(f):
            size = len(pkt.payload)
            ports.setdefault(pkt.dst_port, Counter())[size] += 1
            kept = samples.setdefault((pkt.dst_port, size), [])
            if len(kept) < MAX_SAMPLES:
                kept.append(pkt.payload)
            n += 1
            if n >= limit:
                break
    return CaptureSummary(path, n, {p: dict(c) for p, c in ports.items()},
                          {k: tuple(v) for k, v in samples.items()}, metadata)


def guessers(registry: Registry) -> dict[str, ReplayGuesser]:
    """Driver name -> its guesser, for every registered driver that has one."""
    out: dict[str, ReplayGuesser] = {}
    for entry in registry.drivers:
        guess = getattr(entry.options, "guess_replay", None)
        if callable(guess):
            out[entry.name] = guess
    return out


def guess_driver(capture: CaptureSummary, registry: Registry) -> ReplayGuess:
    """The most confident driver's guess; GuessError when none fits or two tie."""
    answers: list[ReplayGuess] = []
    asked = guessers(registry)
    for name, guess in asked.items():
        try:
            got = guess(capture)
        except Exception:  # a plugin's bug must not stop the others
            _LOG.warning("replay: the %s driver's guess failed", name, exc_info=True)
            continue
        if got is not None:
            answers.append(ReplayGuess(float(got.confidence), got.reason, dict(got.options),
                                       got.needs, name))
    answers.sort(key=lambda g: -g.confidence)
    known = ", ".join(registry.drivers.names())
    given = f" and {capture.metadata.name}" if capture.metadata is not None else ""
    if not answers:
        raise GuessError(
            f"edge replay: cannot tell which sensor {capture.path.name}{given} is from: "
            f"{capture.describe()}; no driver recognised them (asked: "
            f"{', '.join(asked) or 'none can tell'}). Give --driver NAME "
            f"[--metadata FILE] (drivers: {known}) or -c CONFIG")
    best = answers[0]
    if len(answers) > 1 and answers[1].confidence >= best.confidence:
        tied = " or ".join(f"{g.driver} ({g.reason})" for g in answers
                           if g.confidence >= best.confidence)
        raise GuessError(f"edge replay: {capture.path.name} could be {tied}; give --driver NAME")
    if best.needs is not None:
        raise GuessError(f"edge replay: {capture.path.name} looks like {best.driver} "
                         f"({best.reason}) but it needs {best.needs}")
    return best


def guess_sensor_block(path: Path, registry: Registry, metadata: Path | None = None
                       ) -> tuple[str, dict[str, Any], ReplayGuess]:
    """(sensor name, configuration block, the guess) for replaying one bare capture."""
    try:
        capture = summarise_capture(path, metadata)
    except (OSError, DecodeError) as err:
        raise GuessError(f"edge replay: cannot read {path}: {err}") from None
    guess = guess_driver(capture, registry)
    return guess.driver, {"driver": guess.driver, **guess.options}, guess
