"""Record every raw datagram and chunk of every sensor, with its receive time, to MCAP.

One MCAP channel per (sensor, stream), topic ``/<sensor>/<stream>``, schema-less, message
encoding ``application/octet-stream``: the message data is the payload exactly as the device
sent it, ``log_time`` (and ``publish_time``) the host receive time in UTC ns. Each file
starts with a metadata record ``edge.recording`` holding the daemon configuration (sensor
names, drivers, mounts and validated options as JSON) and attachments with the files the
options name (calibration tables, sensor metadata), so one file replays with nothing else.

Crash safety (see ``edge.replay``): files rotate by size and age into a numbered set; the
open chunk is closed at least every ``flush_s`` (so a crash or power loss costs at most
that much, or one chunk), the file is fsynced every ``fsync_s``, and ``close()`` finishes
the file (index and summary). An unfinished file is still readable up to the cut.

``tap`` runs on the event loop for every packet and never blocks: it appends to a queue
bounded in bytes; a background thread does the writing. When the queue is full the packet
is dropped and counted.

``note_tick`` adds what the scheduler did with each master frame (``edge.tick_plan``) on the
``/edge/ticks`` channel, so that a replay ticks the same frames at the same quality.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

from mcap.writer import CompressionType, Writer

from edge import tick_plan
from edge.config import Config

_LOG = logging.getLogger(__name__)

FORMAT = "edge-raw/1"
METADATA_NAME = "edge.recording"
MESSAGE_ENCODING = "application/octet-stream"
LIBRARY = "edge-perception recorder"
MAX_ATTACHMENT = 16 * 1024 * 1024
RETRY_S = 5.0  # after a write error, how long until a new file is tried
_COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
                "zstd": CompressionType.ZSTD}
_STOP = object()


def topic(sensor: str, stream: str) -> str:
    return f"/{sensor}/{stream}"


def recording_metadata(config: Config, streams: Mapping[str, Iterable[str]] | None = None
                       ) -> tuple[dict[str, str], dict[str, bytes]]:
    """The ``edge.recording`` metadata and the attachments for a daemon configuration.

    ``files`` maps ``sensors.<name>.<option>`` to the attachment holding that file's bytes,
    for every option that names an existing file.
    """
    sensors: dict[str, Any] = {}
    attachments: dict[str, bytes] = {}
    files: dict[str, str] = {}
    for name, spec in config.sensors.items():
        options = spec.options.model_dump(mode="json")
        sensors[name] = {"driver": spec.driver, "mount": spec.mount.model_dump(mode="json"),
                         "options": options,
                         "streams": list(streams.get(name, ())) if streams else []}
        for key in type(spec.options).model_fields:
            value = getattr(spec.options, key, None)
            if not isinstance(value, Path):
                continue
            try:
                if value.is_file() and value.stat().st_size <= MAX_ATTACHMENT:
                    att = f"{name}/{key}/{value.name}"
                    attachments[att] = value.read_bytes()
                    files[f"sensors.{name}.{key}"] = att
            except OSError as err:
                _LOG.warning("cannot attach %s to the recording: %s", value, err)
    raw = config.raw.model_dump(mode="json")
    meta = {"format": FORMAT, "config": json.dumps(raw), "sensors": json.dumps(sensors),
            "master": config.master, "files": json.dumps(files)}
    return meta, attachments


class Recorder:
    """Writes tapped packets to a rotating set of MCAP files from a background thread.

    Files are ``<dir>/<prefix>_<UTC start>_<index>.mcap``, so the names sort in order.
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        rotate_mb: float = 512.0,
        rotate_s: float = 600.0,
        chunk_kib: int = 128,
        compression: str = "lz4",
        flush_s: float = 1.0,
        fsync_s: float = 5.0,
        queue_mib: float = 64.0,
        metadata: Mapping[str, str] | None = None,
        attachments: Mapping[str, bytes] | None = None,
        channels: Mapping[str, Iterable[str]] | None = None,
        prefix: str = "edge",
    ) -> None:
        self.directory = Path(directory)
        self.rotate_bytes = int(rotate_mb * 1024 * 1024)
        self.rotate_s = rotate_s
        self.chunk_bytes = chunk_kib * 1024
        self.compression = _COMPRESSION[compression]
        self.flush_s = flush_s
        self.fsync_s = fsync_s
        self.queue_bytes = int(queue_mib * 1024 * 1024)
        self.metadata = dict(metadata or {"format": FORMAT})
        self.attachments = dict(attachments or {})
        self.channels = {s: tuple(v) for s, v in (channels or {}).items()}
        self.prefix = prefix
        self.counters: Counter[str] = Counter()
        self.files: list[Path] = []
        self.last_error: str | None = None
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._queue: deque[Any] = deque()
        self._queued_bytes = 0
        self._thread: threading.Thread | None = None
        self._closed = False
        self._stamp = ""
        # writer-thread state
        self._file: BinaryIO | None = None
        self._writer: Writer | None = None
        self._ids: dict[tuple[str | None, str], int] = {}  # (None, "ticks"): tick records
        self._seq: Counter[int] = Counter()
        self._opened_mono = 0.0
        self._retry_mono = 0.0  # after a failure, no new file before this
        self._in_file = 0  # messages in the current file

    @classmethod
    def from_config(cls, config: Config, directory: str | Path | None = None,
                    channels: Mapping[str, Iterable[str]] | None = None) -> Recorder:
        """A recorder with the settings of ``config.raw.recording`` and its metadata."""
        rc = config.raw.recording
        meta, attachments = recording_metadata(config, channels)
        return cls(directory if directory is not None else rc.dir, rotate_mb=rc.rotate_mb,
                   rotate_s=rc.rotate_s, chunk_kib=rc.chunk_kib, compression=rc.compression,
                   flush_s=rc.flush_s, fsync_s=rc.fsync_s, queue_mib=rc.queue_mib,
                   metadata=meta, attachments=attachments, channels=channels)

    # -- on the event loop -----------------------------------------------------------------

    def start(self) -> None:
        """Create the directory and start the writer thread (which opens the first file)."""
        if self._thread is not None:
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        base = stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        k = 1
        while any(self.directory.glob(f"{self.prefix}_{stamp}_*.mcap")):  # a quick restart
            stamp, k = f"{base}-{k}", k + 1
        self._stamp = stamp
        self._thread = threading.Thread(target=self._work, name="edge-recorder", daemon=True)
        self._thread.start()

    def tap(self, sensor: str, stream: str, payload: bytes, rx_ns: int) -> None:
        """Queue one packet (``edge.driver.Tap``); never blocks, drops when full."""
        size = len(payload)
        with self._lock:
            if self._closed or self._queued_bytes + size > self.queue_bytes:
                self.counters["dropped"] += 1
                return
            self._queue.append((sensor, stream, bytes(payload), rx_ns))
            self._queued_bytes += size
            if len(self._queue) == 1:
                self._wake.notify()

    def note_tick(self, t_ns: int, quality: str, missing: Iterable[str],
                  made_ns: int | None = None) -> None:
        """Queue the record of one tick (``edge.tick_plan``); never blocks, drops when full."""
        payload = tick_plan.encode(t_ns, quality, missing, made_ns)
        with self._lock:
            if self._closed or self._queued_bytes + len(payload) > self.queue_bytes:
                self.counters["ticks_dropped"] += 1
                return
            self._queue.append((None, "ticks", payload, time.time_ns()))
            self._queued_bytes += len(payload)
            if len(self._queue) == 1:
                self._wake.notify()

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, finish the current file and stop the thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._queue.append(_STOP)
            self._wake.notify()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                _LOG.warning("recorder did not finish within %.1f s", timeout_s)

    def status(self) -> dict[str, Any]:
        with self._lock:
            queued = self._queued_bytes
        return {"dir": str(self.directory), "file": self.files[-1].name if self.files else None,
                "files": len(self.files), "counters": dict(self.counters),
                "queued_bytes": queued, "last_error": self.last_error}

    # -- the writer thread -----------------------------------------------------------------

    def _work(self) -> None:
        last_flush = last_sync = time.monotonic()
        self._guard(self._open_file)  # a directory we cannot write to shows at once
        stop = False
        while not stop:
            with self._lock:
                if not self._queue:
                    self._wake.wait(self.flush_s)
                batch = list(self._queue)
                self._queue.clear()
                self._queued_bytes = 0
            for item in batch:
                if item is _STOP:
                    stop = True
                    break
                self._write(*item)
                if self._file is not None and self._file.tell() >= self.rotate_bytes:
                    self._close_file()  # (the file grows a chunk at a time)
            now = time.monotonic()
            if self._writer is not None and (stop or now - last_flush >= self.flush_s):
                last_flush = now
                self._guard(self._writer.flush)
                if self.fsync_s and now - last_sync >= self.fsync_s:
                    last_sync = now
                    self._guard(self._fsync)
            if self._writer is not None and not stop and self._rotate_due(now):
                self._close_file()
        self._close_file()

    def _rotate_due(self, now: float) -> bool:
        return self._in_file > 0 and now - self._opened_mono >= self.rotate_s

    def _guard(self, fn: Any) -> bool:
        try:
            fn()
            return True
        except Exception as err:  # disk full, card pulled: count, say once, carry on
            self.counters["write_errors"] += 1
            if self.last_error is None:
                _LOG.error("recording failed: %s", err)
            self.last_error = f"{type(err).__name__}: {err}"
            self._abandon()
            return False

    def _fsync(self) -> None:
        assert self._file is not None
        os.fsync(self._file.fileno())

    def _write(self, sensor: str | None, stream: str, payload: bytes, rx_ns: int) -> None:
        """One packet (or, with ``sensor`` None, one tick record)."""
        if self._writer is None and (time.monotonic() < self._retry_mono
                                     or not self._guard(self._open_file)):
            self.counters["dropped" if sensor is not None else "ticks_dropped"] += 1
            return
        assert self._writer is not None
        key = (sensor, stream)
        cid = self._ids.get(key)
        if cid is None:
            cid = self._ids[key] = self._register(sensor, stream)
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        if self._guard(lambda: self._writer.add_message(  # type: ignore[union-attr]
                cid, log_time=rx_ns, data=payload, publish_time=rx_ns, sequence=seq)):
            if sensor is None:
                self.counters["ticks"] += 1
                return
            self.counters["messages"] += 1
            self._in_file += 1
            self.counters["bytes"] += len(payload)
        else:
            self.counters["dropped" if sensor is not None else "ticks_dropped"] += 1

    def _register(self, sensor: str | None, stream: str) -> int:
        assert self._writer is not None
        if sensor is None:
            return self._writer.register_channel(tick_plan.TOPIC, tick_plan.ENCODING, 0,
                                                 tick_plan.CHANNEL_METADATA)
        return self._writer.register_channel(
            topic(sensor, stream), MESSAGE_ENCODING, 0,
            {"sensor": sensor, "stream": stream})

    def _open_file(self) -> None:
        now_mono = time.monotonic()
        self._retry_mono = now_mono + RETRY_S  # if this fails, the next try waits
        path = self.directory / f"{self.prefix}_{self._stamp}_{len(self.files):04d}.mcap"
        f = open(path, "xb")  # noqa: SIM115 - kept open across calls, closed in _close_file
        self._opened_mono = now_mono
        try:
            writer = Writer(f, chunk_size=self.chunk_bytes, compression=self.compression)
            writer.start(library=LIBRARY)
            writer.add_metadata(METADATA_NAME, {**self.metadata, "file_index": str(len(self.files))})
            now = time.time_ns()
            for name, data in self.attachments.items():
                writer.add_attachment(now, now, name, "application/octet-stream", data)
        except Exception:
            f.close()
            raise
        self._file, self._writer = f, writer
        self._ids, self._seq, self._in_file = {}, Counter(), 0
        self.files.append(path)
        self._retry_mono = 0.0
        self.counters["files"] += 1
        for sensor, streams in self.channels.items():
            for stream in streams:
                self._ids[(sensor, stream)] = self._register(sensor, stream)
        _LOG.info("recording to %s", path)

    def _close_file(self) -> None:
        if self._writer is None:
            return
        writer, f = self._writer, self._file
        self._writer = None
        self._file = None
        try:
            writer.finish()  # type: ignore[no-untyped-call]
            assert f is not None
            f.flush()
            if self.fsync_s:
                os.fsync(f.fileno())
        except Exception as err:
            self.counters["write_errors"] += 1
            self.last_error = f"{type(err).__name__}: {err}"
            _LOG.error("cannot finish %s: %s", self.files[-1], err)
        finally:
            if f is not None:
                f.close()

    def _abandon(self) -> None:
        """After a write error: drop the broken file (readable up to the error) and reopen later."""
        f = self._file
        self._writer = None
        self._file = None
        if f is not None:
            with contextlib.suppress(Exception):  # it is broken already
                f.close()
