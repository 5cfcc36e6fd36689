"""Replay recorded raw streams through the drivers' decoders into the daemon's routing.

Sources: MCAP recordings made by :mod:`edge.recording` (one file, a rotated set, or a
directory of them) and standard pcap/pcapng captures (Wireshark, tcpdump). An unfinished
MCAP file (a crash, a power cut) is read record by record with no index, in file order, up
to the first record that cannot be read: everything before the cut comes back, the cut
is counted (``truncated``), nothing is raised. Capture datagrams go to the sensor whose
options listen on their UDP destination port.

Each payload goes to ``driver.make_decoder().feed(stream, payload, rx_ns)`` of its sensor
and the messages to the same publish functions live drivers use, so the pipeline and the
sinks run unchanged. Pacing follows the recorded receive times (``speed`` x real time), or
``speed=None`` runs as fast as possible, waiting for the pipeline after each point cloud
so that no frame is dropped.

:meth:`ReplaySource.now_ns` is "now" on the recording's time scale, for the sinks: while
paced, the loop clock mapped through the pacing origin (recorded ns + elapsed x speed); as
fast as possible, the receive time of the latest packet fed. So a replayed feed describes
the recorded world at the (recorded) instant each sentence leaves.
"""

from __future__ import annotations

import asyncio
import heapq
import json
import logging
import time
from collections import Counter
from collections.abc import Awaitable, Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from mcap.exceptions import EndOfFile
from mcap.records import Attachment, Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader

from edge import tick_plan
from edge.config import Config, validate_config
from edge.driver import Decoder, Driver, Publish
from edge.errors import DecodeError
from edge.messages import Message as EdgeMessage
from edge.messages import PointCloud
from edge.pcap import PcapReader
from edge.plugins import Registry
from edge.recording import METADATA_NAME
from edge.tick_plan import PlannedTick, TickPlan
from edge.udp import parse_hostport

_LOG = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
REPLAY_SUFFIXES = (".mcap", ".pcap", ".pcapng", ".cap")
MAX_GAP_S = 5.0  # a longer pause in the recorded times is not waited out
Settle = Callable[[], Awaitable[None]]


class RawPacket(NamedTuple):
    sensor: str
    stream: str
    payload: bytes
    rx_ns: int


def expand(paths: Iterable[str | Path]) -> list[Path]:
    """Files to replay, in order: each directory contributes its recordings sorted by name."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(f for f in p.iterdir()
                              if f.is_file() and f.suffix.lower() in REPLAY_SUFFIXES))
        else:
            out.append(p)
    return out


def is_mcap(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


def _records(path: Path, counters: Counter[str], *, emit_chunks: bool = False
             ) -> Iterator[Any]:
    """Every record of an MCAP file in file order; stops quietly (counted) at a cut."""
    with open(path, "rb") as f:
        try:
            yield from StreamReader(f, emit_chunks=emit_chunks,
                                    record_size_limit=1 << 30).records
        except EndOfFile:
            counters["truncated"] += 1
            _LOG.info("%s ends early (an unfinished recording): read up to the cut", path)
        except Exception as err:  # a cut inside a chunk, garbage: the file ends here for us
            counters["truncated"] += 1
            counters["read_errors"] += 1
            _LOG.info("%s unreadable past this point (%s): read up to it", path, err)


def _is_ticks(channel: Channel) -> bool:
    return channel.topic == tick_plan.TOPIC and channel.metadata.get("edge") == "ticks"


def read_mcap(path: Path, counters: Counter[str] | None = None) -> Iterator[RawPacket]:
    """The raw packets of one recording file, in the order they were written."""
    counters = counters if counters is not None else Counter()
    channels: dict[int, tuple[str, str]] = {}
    ticks: set[int] = set()
    for rec in _records(path, counters):
        if isinstance(rec, Message):
            key = channels.get(rec.channel_id)
            if key is None:
                counters["unknown_channel" if rec.channel_id not in ticks else "tick_records"] += 1
                continue
            counters["recorded"] += 1
            yield RawPacket(key[0], key[1], rec.data, rec.log_time)
        elif isinstance(rec, Channel) and _is_ticks(rec):
            ticks.add(rec.id)
        elif isinstance(rec, Channel):
            sensor = rec.metadata.get("sensor")
            stream = rec.metadata.get("stream")
            if sensor is None or stream is None:
                _, sensor, stream = (rec.topic.split("/", 2) + ["", ""])[:3]
            channels[rec.id] = (sensor, stream or "data")


def read_plan(paths: Sequence[Path], counters: Counter[str] | None = None) -> TickPlan | None:
    """The live scheduler's ticks recorded in these MCAP files (``edge.tick_plan``), or None
    when they hold none (an older recording, a pcap). A bad record is counted and skipped."""
    counters = counters if counters is not None else Counter()
    ticks: dict[int, PlannedTick] = {}
    for path in paths:
        if not is_mcap(path):
            continue
        ids: set[int] = set()
        for rec in _records(path, Counter()):
            if isinstance(rec, Channel) and _is_ticks(rec):
                ids.add(rec.id)
            elif isinstance(rec, Message) and rec.channel_id in ids:
                try:
                    t_ns, tick = tick_plan.decode(rec.data)
                except ValueError:
                    counters["bad_tick_records"] += 1
                    continue
                ticks[t_ns] = tick
    return TickPlan(ticks) if ticks else None


class RecordingInfo(NamedTuple):
    metadata: dict[str, str]
    attachments: dict[str, bytes]


def read_info(paths: Sequence[Path]) -> RecordingInfo | None:
    """The ``edge.recording`` metadata and attachments of the first MCAP file that has them."""
    for path in paths:
        if not is_mcap(path):
            continue
        meta: dict[str, str] | None = None
        attachments: dict[str, bytes] = {}
        for rec in _records(path, Counter(), emit_chunks=True):
            if isinstance(rec, Metadata) and rec.name == METADATA_NAME and meta is None:
                meta = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                attachments[rec.name] = rec.data
            elif isinstance(rec, (Chunk, Message)):
                break  # the recorder writes metadata and attachments before any data
        if meta is not None:
            return RecordingInfo(meta, attachments)
    return None


def recorded_config_data(info: RecordingInfo, workdir: Path, *, outputs: bool = True
                         ) -> dict[str, Any]:
    """The configuration a recording was made with, ready for ``validate_config``.

    Sensor options are the validated ones; files they named are written from the
    recording's attachments into ``workdir`` and the options pointed there. Recording and
    the status file are turned off (a replay must not overwrite the boat's status).
    """
    data: dict[str, Any] = json.loads(info.metadata["config"])
    sensors: dict[str, Any] = json.loads(info.metadata.get("sensors", "{}"))
    files: dict[str, str] = json.loads(info.metadata.get("files", "{}"))
    blocks = data.setdefault("sensors", {})
    for name, s in sensors.items():
        block = {"driver": s["driver"], "mount": s["mount"], **s["options"]}
        blocks[name] = block
    for key, att in files.items():
        _, name, option = key.split(".", 2)
        if att in info.attachments and name in blocks:
            target = workdir / att
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(info.attachments[att])
            blocks[name][option] = str(target)
    data["recording"] = {**data.get("recording", {}), "enabled": False}
    data["status"] = {**data.get("status", {}), "file": None}
    if not outputs:
        data["outputs"] = []
    return data


def config_from_recording(paths: Sequence[Path], registry: Registry, workdir: Path, *,
                          outputs: bool = True) -> Config | None:
    """The validated configuration stored in a recording (None when it holds none)."""
    info = read_info(paths)
    if info is None or "config" not in info.metadata:  # a Recorder used without a daemon
        return None
    return validate_config(recorded_config_data(info, workdir, outputs=outputs), registry,
                           source=f"{paths[0]} (recorded configuration)")


def stream_ports(driver: Driver) -> dict[int, str]:
    """UDP port -> stream name, from the driver's options.

    A driver may say so itself with ``stream_ports() -> {stream: port}``; otherwise
    ``listen`` (host:port) is its first stream, and ``<stream>_listen`` (host:port) or
    ``<stream>_port`` (int) name the port of another of its streams.
    """
    own = getattr(driver, "stream_ports", None)
    if callable(own):
        return {int(port): stream for stream, port in own().items()}
    opts = driver.spec.options
    out: dict[int, str] = {}
    streams = tuple(driver.streams)
    for key in type(opts).model_fields:
        value = getattr(opts, key, None)
        stream = None
        if key == "listen":
            stream = streams[0] if streams else "data"
        elif key.endswith(("_listen", "_port")):
            stream = key.rsplit("_", 1)[0]
            if stream not in streams:
                continue
        if stream is None:
            continue
        if isinstance(value, int) and not isinstance(value, bool) and 0 < value < 65536:
            out.setdefault(value, stream)
        elif isinstance(value, str):
            try:
                out.setdefault(parse_hostport(value)[1], stream)
            except ValueError:
                continue
    return out


def read_capture(path: Path, ports: Mapping[int, tuple[str, str]],
                 counters: Counter[str] | None = None) -> Iterator[RawPacket]:
    """The datagrams of a pcap/pcapng file addressed to one of ``ports`` (sensor, stream)."""
    counters = counters if counters is not None else Counter()
    with open(path, "rb") as f:
        reader = PcapReader(f)
        for pkt in reader:
            key = ports.get(pkt.dst_port)
            if key is None:
                counters["unmapped_datagrams"] += 1
                counters[f"unmapped_port_{pkt.dst_port}"] += 1
                continue
            counters["datagrams"] += 1
            yield RawPacket(key[0], key[1], pkt.payload, pkt.t_ns)
        if reader.counters["truncated"]:
            counters["truncated"] += 1


class ReplaySource:
    """Feeds recorded packets to the drivers' decoders; the daemon runs it instead of them.

    ``speed`` is the playback rate (1.0 = as recorded); None plays as fast as possible.
    ``on_message`` sees every decoded message before it is published (``--save``).
    ``follow_ticks``: the scheduler follows the live daemon's recorded ticks
    (``edge.tick_plan``) where the recording has them; False lets it decide afresh.
    """

    def __init__(self, paths: Sequence[str | Path], *, speed: float | None = 1.0,
                 on_message: Callable[[EdgeMessage], None] | None = None,
                 sensors: Iterable[str] | None = None, follow_ticks: bool = True) -> None:
        self.paths = expand(paths)
        if speed is not None and speed <= 0:
            raise ValueError("speed must be positive (or None for as fast as possible)")
        self.speed = speed
        self.on_message = on_message
        self.only = set(sensors) if sensors is not None else None
        self.counters: Counter[str] = Counter()
        self.current: Path | None = None
        self.done = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._anchor: tuple[int, float] | None = None  # (recorded ns, loop time) of pacing
        self._last_ns: int | None = None  # receive time of the latest packet fed
        self.follow_ticks = follow_ticks
        self._plan: TickPlan | None = None
        self._plan_read = False

    def plan(self) -> TickPlan | None:
        """The recorded ticks to follow (read once, before the replay starts), or None."""
        if self.follow_ticks and not self._plan_read:
            self._plan_read = True
            self._plan = read_plan(self.paths, self.counters)
            self.counters["planned_ticks"] = len(self._plan) if self._plan is not None else 0
        return self._plan

    def now_ns(self) -> int:
        """The recording's "now" (ns on its receive-time scale); the host clock before the
        first packet."""
        if self._last_ns is None:
            return time.time_ns()
        if self.speed is None or self._anchor is None or self._loop is None:
            return self._last_ns
        rec, at = self._anchor
        return rec + int((self._loop.time() - at) * self.speed * 1e9)

    def packets(self, drivers: Mapping[str, Driver]) -> Iterator[RawPacket]:
        """Every packet of every file, in order."""
        ports: dict[int, tuple[str, str]] = {}
        for name, drv in drivers.items():
            for port, stream in stream_ports(drv).items():
                if port in ports:
                    _LOG.warning("port %d is both %s and %s: %s wins", port, ports[port][0],
                                 name, ports[port][0])
                ports.setdefault(port, (name, stream))
        for path in self.paths:
            self.current = path
            self.counters["files"] += 1
            try:
                if is_mcap(path):
                    yield from read_mcap(path, self.counters)
                else:
                    yield from read_capture(path, ports, self.counters)
            except (OSError, DecodeError) as err:
                self.counters["unreadable_files"] += 1
                _LOG.error("cannot replay %s: %s", path, err)

    def decoders(self, drivers: Mapping[str, Driver]) -> dict[str, Decoder]:
        out: dict[str, Decoder] = {}
        for name, drv in drivers.items():
            if self.only is not None and name not in self.only:
                continue
            try:
                out[name] = drv.make_decoder()
            except Exception as err:  # cannot replay (or no metadata on this desk): the rest can
                self.counters["sensors_not_replayed"] += 1
                _LOG.warning("%s: not replayed (%s)", name, err)
        return out

    async def run(self, drivers: Mapping[str, Driver], publishers: Mapping[str, Publish],
                  settle: Settle | None = None) -> None:
        """Replay everything, then return (after the pipeline has caught up)."""
        loop = self._loop = asyncio.get_running_loop()
        decoders = self.decoders(drivers)
        c = self.counters
        anchor: tuple[int, float] | None = None  # (recorded ns, loop time) of the pacing origin
        last_ns = 0
        plan = self.plan()
        # a frame whose live tick made its bundle later than the frame came (a loaded daemon)
        # waits until every packet received by then is in: its GNSS fixes, its images
        held: list[tuple[int, int, EdgeMessage, Publish]] = []

        async def release(upto: int | None) -> None:
            while held and (upto is None or held[0][0] < upto):
                _, _, msg, publish = heapq.heappop(held)
                publish(msg)
                if settle is not None and self.speed is None:
                    await settle()

        for i, pkt in enumerate(self.packets(drivers)):
            if held:
                await release(pkt.rx_ns)
            decoder = decoders.get(pkt.sensor)
            if decoder is None:
                c["skipped_unknown_sensor" if pkt.sensor not in drivers else "skipped"] += 1
                continue
            if self.speed is not None:
                if anchor is None or not 0 <= pkt.rx_ns - last_ns <= MAX_GAP_S * 1e9:
                    anchor = self._anchor = (pkt.rx_ns, loop.time())
                due = anchor[1] + (pkt.rx_ns - anchor[0]) / 1e9 / self.speed
                wait = due - loop.time()
                if wait > 0.0005:
                    await asyncio.sleep(wait)
            elif i % 256 == 0:
                await asyncio.sleep(0)  # let sinks, the status and the pipeline run
            last_ns = self._last_ns = pkt.rx_ns
            c["packets"] += 1
            try:
                msgs = decoder.feed(pkt.stream, pkt.payload, pkt.rx_ns)
            except Exception:  # a decoder bug must not end the replay
                c["decode_errors"] += 1
                _LOG.debug("%s: decoding a packet failed", pkt.sensor, exc_info=True)
                continue
            cloud = False
            for msg in msgs:
                c["messages"] += 1
                if self.on_message is not None:
                    self.on_message(msg)
                publish = publishers.get(pkt.sensor)
                if publish is None:
                    continue
                tick = plan.get(msg.stamp_ns) if plan is not None and isinstance(
                    msg, PointCloud) else None
                if tick is not None and tick.made_ns is not None and tick.made_ns > pkt.rx_ns:
                    c["frames_held"] += 1
                    heapq.heappush(held, (tick.made_ns, c["frames_held"], msg, publish))
                    continue
                cloud = cloud or isinstance(msg, PointCloud)
                publish(msg)
            if cloud and settle is not None and self.speed is None:
                await settle()
        await release(None)
        if settle is not None:
            await settle()
        self.done = True
        _LOG.info("replay finished: %s", dict(c))

    def status(self) -> dict[str, Any]:
        return {"files": [str(p) for p in self.paths], "current": str(self.current or ""),
                "speed": self.speed, "done": self.done, "counters": dict(self.counters)}
