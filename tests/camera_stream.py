"""Helpers for the camera driver's tests: a tiny multipart/x-mixed-replace HTTP server on
loopback (every connected client gets each part ``send`` puts out after it connected) and
``collect``, the first frames a driver publishes."""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import cv2
import numpy as np

BOUNDARY = "testframe"
END = object()


async def collect(drv: Any, n: int, timeout: float = 10.0) -> list[Any]:
    """Run the driver until it has published ``n`` messages; return them."""
    got: list[Any] = []
    done = asyncio.Event()

    def publish(m: object) -> None:
        got.append(m)
        if len(got) >= n:
            done.set()

    task = asyncio.create_task(drv.run(publish))
    try:
        await asyncio.wait_for(done.wait(), timeout)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    return got


def jpeg(img: np.ndarray, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


class PartServer:
    def __init__(self) -> None:
        self.clients: list[queue.Queue[Any]] = []
        self.lock = threading.Lock()
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
                pass

            def do_GET(self) -> None:  # noqa: N802
                q: queue.Queue[Any] = queue.Queue()
                with owner.lock:
                    owner.clients.append(q)
                self.send_response(200)
                self.send_header("Content-Type",
                                 f"multipart/x-mixed-replace; boundary={BOUNDARY}")
                self.end_headers()
                try:
                    while (item := q.get()) is not END:
                        self.wfile.write(item)
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        threading.Thread(target=self.server.serve_forever, args=(0.05,), daemon=True).start()

    @property
    def url(self) -> str:
        host, port = self.server.server_address[:2]
        return f"http://{host}:{port}/stream"

    def wait_client(self, n: int = 1, timeout: float = 5.0) -> None:
        end = time.monotonic() + timeout
        while len(self.clients) < n:
            if time.monotonic() > end:
                raise TimeoutError("no client connected")
            time.sleep(0.01)

    def send(self, body: bytes, content_type: str | None = "image/jpeg",
             headers: dict[str, str] | None = None) -> None:
        head = f"--{BOUNDARY}\r\n"
        if content_type is not None:
            head += f"Content-Type: {content_type}\r\n"
        for k, v in (headers or {}).items():
            head += f"{k}: {v}\r\n"
        head += f"Content-Length: {len(body)}\r\n\r\n"
        data = head.encode() + body + b"\r\n"
        with self.lock:
            for q in self.clients:
                q.put(data)

    def end_streams(self) -> None:
        """Close every client's stream (the camera went away)."""
        with self.lock:
            for q in self.clients:
                q.put(END)

    def close(self) -> None:
        self.end_streams()
        self.server.shutdown()
        self.server.server_close()
