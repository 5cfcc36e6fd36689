"""A driver's decoder on a thread of its own, so that datagram callbacks stay cheap.

A LiDAR's datagram handler used to run its decoder on the event loop: each packet cheaply,
but the packet that closes a rotation decoded the whole rotation there (several ms, tens on
a loaded core), and every other callback (the sinks' bursts, the other sensors' packets,
the scheduler handing frames to the pipeline) waited behind it. With a
:class:`DecodeWorker` the callback only queues the payload (``submit``, microseconds); one
thread runs the decoder on the packets in order (so the results are the same as on the
loop, byte for byte), and what it completes is published back on the loop, in order, by
``call_soon_threadsafe``: publish functions and everything they touch stay loop-only.

The queue is bounded (``max_backlog`` packets): a decoder that cannot keep up drops the
newest packets, counted (``decode_backlog_drops``), rather than growing without end.
"""

from __future__ import annotations

import asyncio
import queue
import threading
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

Feed = Callable[[str, bytes, int], "Sequence[Any] | None"]
Deliver = Callable[[Any], None]

DEFAULT_MAX_BACKLOG = 50_000  # packets: ~20 s of an XT32 at 10 Hz, a few s of an OS1-128


class DecodeWorker:
    """Runs ``feed(stream, payload, rx_ns)`` on its own thread; hands each message it returns
    to ``deliver`` on ``loop``."""

    def __init__(self, name: str, feed: Feed, deliver: Deliver,
                 loop: asyncio.AbstractEventLoop, counters: Counter[str] | None = None,
                 max_backlog: int = DEFAULT_MAX_BACKLOG) -> None:
        self.name = name
        self._feed = feed
        self._deliver = deliver
        self._loop = loop
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self.max_backlog = max_backlog
        self._queue: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._work, name=f"{name}-decode", daemon=True)
        self._closed = False
        self._thread.start()

    def submit(self, stream: str, payload: bytes, rx_ns: int) -> None:
        """Queue one payload for the decoder (on the loop; returns at once)."""
        if self._closed:
            return
        if self._queue.qsize() >= self.max_backlog:
            self.counters["decode_backlog_drops"] += 1
            return
        self._queue.put((stream, payload, rx_ns))

    @property
    def backlog(self) -> int:
        """Payloads waiting for the decoder."""
        return self._queue.qsize()

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                messages = self._feed(*item)
            except Exception:  # noqa: BLE001 - the feed is guarded; never let the thread die
                self.counters["decode_worker_errors"] += 1
                continue
            if messages:
                try:
                    self._loop.call_soon_threadsafe(self._publish, list(messages))
                except RuntimeError:  # the loop is closed: we are shutting down
                    return

    def _publish(self, messages: list[Any]) -> None:
        if self._closed:
            return
        for msg in messages:
            self._deliver(msg)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread (after the packet it is decoding); queued payloads are dropped."""
        if self._closed:
            return
        self._closed = True
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._queue.put(None)
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)
