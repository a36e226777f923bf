"""MJPEG over HTTP: one JPEG encode per frame, shared by every client.

Each client loop waits for a newer annotated frame than the last it sent, so
a slow client skips frames rather than queueing them; the stream ends cleanly
when the client goes away or the daemon shuts down.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Any

import cv2

BOUNDARY = "frame"


class JpegCache:
    """The newest frame, JPEG-encoded once (in a worker thread) for all viewers."""

    def __init__(self, quality: int) -> None:
        self.quality = quality
        self._key: int | None = None
        self._jpeg: bytes = b""
        self._lock = asyncio.Lock()

    async def get(self, seq: int, image: Any) -> bytes:
        async with self._lock:
            if self._key != seq:
                ok, buf = await asyncio.to_thread(cv2.imencode, ".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
                self._jpeg = buf.tobytes() if ok else b""
                self._key = seq
            return self._jpeg


async def mjpeg_stream(ctx: Any, cache: JpegCache, fps: float) -> AsyncIterator[bytes]:
    topic = ctx.bus.annotated
    seq = 0
    min_period = 1.0 / fps
    last = 0.0
    while not ctx.shutdown.is_set():
        try:
            seq, frame = await topic.wait_newer(seq, timeout=1.0)
        except (TimeoutError, asyncio.TimeoutError):
            continue  # no camera frames right now: keep the connection, check shutdown
        wait = min_period - (time.monotonic() - last)
        if wait > 0:
            await asyncio.sleep(wait)
        jpeg = await cache.get(seq, frame.image)
        if not jpeg:
            continue
        last = time.monotonic()
        yield (
            f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n".encode()
            + jpeg
            + b"\r\n"
        )
