"""Shared fixtures: a whole daemon in a background thread, on a free port."""

from __future__ import annotations

import asyncio
import importlib.util
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from robotd.config import load_config
from robotd.daemon import Daemon

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SHARED_DATA = Path(os.environ.get("ROBOTD_SHARED_DATA", SHARED / "data"))
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"


def shared_data(*parts: str) -> Path:
    """A file in ../shared/data, or skip the test saying why."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data {p} is absent (../shared/data is not beside this checkout)")
    return p


def load_bench(name: str) -> Any:
    """A script of ``bench/`` (not a package) as a module: ``load_bench("slam")`` is bench/slam.py."""
    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


class RunningDaemon:
    """A daemon on its own event loop in a thread, so sync tests and Playwright can talk to it."""

    def __init__(self, overrides: dict[str, Any], profile: str | None = None, env: dict[str, str] | None = None) -> None:
        self.cfg = load_config(profile=profile, overrides=overrides, env=env or {})
        self.daemon = Daemon(self.cfg)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="daemon", daemon=True)

    def _main(self) -> None:
        try:
            asyncio.run(self._run())
        except BaseException as e:  # surfaced by start()/stop()
            self.error = e

    async def _run(self) -> None:
        self.loop = asyncio.get_running_loop()
        await self.daemon.run()

    def start(self, timeout: float = 60.0) -> RunningDaemon:
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self.daemon.ready.is_set():
            if self.error is not None or not self._thread.is_alive():
                raise RuntimeError(f"daemon failed to start: {self.error!r}")
            if time.monotonic() > deadline:
                raise TimeoutError("daemon did not become ready")
            time.sleep(0.02)
        return self

    @property
    def ctx(self) -> Any:
        return self.daemon.ctx

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.daemon.bound_port}"

    def client(self, **kw: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=10.0, **kw)

    def call(self, fn: Any, *args: Any) -> Any:
        """Run fn(*args) on the daemon's loop and return its result."""
        assert self.loop is not None

        async def _do() -> Any:
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(_do(), self.loop).result(10)

    def wait_for(self, predicate: Any, timeout: float = 20.0, interval: float = 0.05, what: str = "condition") -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            v = predicate()
            if v:
                return v
            time.sleep(interval)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def stop(self, timeout: float = 20.0) -> float:
        """Ask the daemon to stop; return how long it took (s)."""
        t0 = time.monotonic()
        if self.loop is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self.daemon.request_stop)
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise AssertionError("daemon did not shut down")
        return time.monotonic() - t0


def sim_overrides(tmp_path: Path, **sim: Any) -> dict[str, Any]:
    return {
        "data_dir": str(tmp_path / "data"),
        "api": {"port": 0},
        "sim": {"seed": 3, **sim},
        "log_level": "warning",
    }


@pytest.fixture
def sim_daemon(tmp_path: Path) -> Iterator[RunningDaemon]:
    d = RunningDaemon(sim_overrides(tmp_path)).start()
    try:
        yield d
    finally:
        d.stop()


@pytest.fixture
def make_daemon(tmp_path: Path) -> Iterator[Any]:
    """Factory for tests that need non-default settings; every daemon is stopped at the end."""
    started: list[RunningDaemon] = []

    def make(overrides: dict[str, Any] | None = None, profile: str | None = None, env: dict[str, str] | None = None, **sim: Any) -> RunningDaemon:
        base = sim_overrides(tmp_path, **sim)
        for k, v in (overrides or {}).items():
            if isinstance(v, dict) and isinstance(base.get(k), dict):
                base[k] = {**base[k], **v}
            else:
                base[k] = v
        d = RunningDaemon(base, profile=profile, env=env).start()
        started.append(d)
        return d

    yield make
    for d in started:
        if d._thread.is_alive():
            d.stop()
