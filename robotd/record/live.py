"""The live Foxglove WebSocket server (extra ``foxglove``): the recorder's channels, streamed.

Foxglove connects to ``ws://<foxglove.host>:<foxglove.port>`` (8765) and sees
the same channels, schemas and JSON messages as in a recording, so one layout
serves both. The server comes from ``foxglove-sdk``; robotd advertises no
services or parameters on it, so it is read-only.

Access: the SDK's server cannot check robotd's API token, so it listens on
loopback only unless the owner opts in — on a non-loopback address it starts
only when no ``api.token`` is set *and* ``api.insecure`` is true (the API's own
rule for an open robot). With a token, reach it through an SSH tunnel.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from typing import Any

from robotd.config import ConfigError
from robotd.daemon import is_loopback
from robotd.record import schemas
from robotd.record.recorder import Recorder

log = logging.getLogger("robotd.foxglove")


def check_access(cfg: Any) -> None:
    host = cfg.foxglove.host
    if is_loopback(host):
        return
    if cfg.api.token:
        raise ConfigError(
            f"refusing to serve Foxglove on {host}: the Foxglove WebSocket cannot check api.token, so anyone on the "
            "network would see the robot's data. Keep foxglove.host = 127.0.0.1 and use an SSH tunnel."
        )
    if not cfg.api.insecure:
        raise ConfigError(
            f"refusing to serve Foxglove on {host} without api.insecure: anyone on the network could watch the robot. "
            "Set foxglove.host = 127.0.0.1, or pass --insecure if you really mean it."
        )


class FoxgloveSink:
    """The recorder's sink interface over foxglove-sdk channels (thread-safe: the SDK's log is)."""

    def __init__(self, foxglove: Any, context: Any) -> None:
        self._fg = foxglove
        self._ctx = context
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        pass  # a live connection has no file metadata

    def _channel(self, topic: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            with self._lock:
                ch = self._channels.get(topic)
                if ch is None:
                    schema = self._fg.Schema(name=schemas.schema_name(topic), encoding="jsonschema", data=schemas.schema_bytes(topic))
                    ch = self._fg.Channel(topic, schema=schema, message_encoding="json", context=self._ctx)
                    self._channels[topic] = ch
        return ch

    def write(self, topic: str, log_time_ns: int, payload: bytes, publish_time_ns: int | None = None) -> None:
        self._channel(topic).log(payload, log_time=int(log_time_ns))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def maybe_flush(self) -> None:
        pass

    def close(self) -> None:
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:
                pass


class FoxgloveLive:
    """The ``foxglove`` service: starts the server, then feeds it from the bus until cancelled."""

    def __init__(self, bus: Any, cfg: Any, clock: Any) -> None:
        check_access(cfg)  # at build time, so a refusal stops start-up with the reason
        try:
            import foxglove
        except ImportError:
            raise ConfigError("foxglove.enabled needs the foxglove extra: pip install 'robotd[foxglove]'") from None
        self._fg = foxglove
        self.bus, self.cfg, self.clock = bus, cfg, clock
        self.server: Any = None
        self.port: int | None = None
        self._feed = Recorder(bus, cfg, clock)

    async def run(self) -> None:
        fg = self._fg
        context = fg.Context()
        f = self.cfg.foxglove
        self.server = await asyncio.to_thread(fg.start_server, name="robotd", host=f.host, port=f.port, context=context)
        self.port = self.server.port
        log.info("Foxglove WebSocket on ws://%s:%d", f.host, self.port)
        try:
            await self._feed.start_sink(FoxgloveSink(fg, context), f"foxglove://{f.host}:{self.port}")
            await asyncio.Event().wait()
        finally:
            self._feed._stop_now()
            try:
                self.server.stop()
            except Exception:
                log.exception("stopping the Foxglove server failed")

    def status(self) -> dict[str, Any]:
        return {"port": self.port, **self._feed.status()}
