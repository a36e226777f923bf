"""The real `robotd` process under a fake systemd: READY, WATCHDOG pings, clean SIGTERM."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from robotd import systemd


@pytest.fixture
def notify_socket(tmp_path):
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(0.2)
    yield s, str(path)
    s.close()


def read_all(sock, seconds):
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        try:
            out.append(sock.recv(4096).decode())
        except TimeoutError:
            pass
    return out


def test_ready_watchdog_and_sigterm(notify_socket, tmp_path):
    sock, path = notify_socket
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"}  # ping every 0.2 s
    cmd = [sys.executable, "-m", "robotd.cli", "--port", "0", "--data-dir", str(tmp_path / "data"), "--log-level", "warning"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=Path(__file__).parents[1])
    try:
        msgs = read_all(sock, 1.0)
        t_end = time.monotonic() + 60
        while "READY=1" not in msgs and time.monotonic() < t_end and proc.poll() is None:
            msgs += read_all(sock, 0.5)
        assert "READY=1" in msgs, (msgs, proc.poll())
        pings = read_all(sock, 2.0).count("WATCHDOG=1")
        assert pings >= 5  # 2 s at one ping per 0.2 s, from the event loop
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(15)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, proc.stdout.read().decode()[-2000:]
    assert took < 8
    assert "STOPPING=1" in read_all(sock, 0.3)  # queued in the socket before the process exited
    log = proc.stdout.read().decode()
    assert "Traceback" not in log, log[-3000:]


def test_watchdog_pings_stop_when_the_loop_stalls(notify_socket):
    import asyncio

    sock, path = notify_socket

    async def scenario():
        os.environ["NOTIFY_SOCKET"], os.environ["WATCHDOG_USEC"] = path, "100000"
        try:
            task = asyncio.create_task(systemd.watchdog_loop())
            await asyncio.sleep(0.3)
            before = read_all(sock, 0.05).count("WATCHDOG=1")
            time.sleep(0.5)  # the event loop is stalled: no pings can be sent
            during = read_all(sock, 0.05).count("WATCHDOG=1")
            task.cancel()
            return before, during
        finally:
            del os.environ["NOTIFY_SOCKET"], os.environ["WATCHDOG_USEC"]

    before, during = asyncio.run(scenario())
    assert before >= 3
    assert during <= 1  # at most the one queued as the stall began


def test_notify_is_a_noop_outside_systemd():
    assert systemd.notify("READY=1", env={}) is False
    assert systemd.watchdog_interval(env={}) is None
