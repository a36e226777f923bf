"""systemd notify protocol (sd_notify): READY=1, WATCHDOG=1, STOPPING=1.

Pings are sent from the event loop itself, so if the loop stalls, the pings stop
and systemd (WatchdogSec) restarts the daemon. A no-op outside systemd.
"""

from __future__ import annotations

import asyncio
import os
import socket


def notify(state: str, env: dict[str, str] | None = None) -> bool:
    env = os.environ if env is None else env
    addr = env.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):
        addr = "\0" + addr[1:]  # abstract socket namespace
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.connect(addr)
        s.sendall(state.encode())
    return True


def watchdog_interval(env: dict[str, str] | None = None) -> float | None:
    """Half of WATCHDOG_USEC, in seconds, or None when systemd asked for no watchdog."""
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and int(pid) != os.getpid():
        return None
    return int(usec) / 2e6


async def watchdog_loop() -> None:
    interval = watchdog_interval()
    if interval is None:
        await asyncio.Event().wait()  # nothing to do; park until cancelled
    while True:
        notify("WATCHDOG=1")
        await asyncio.sleep(interval)  # wall time on purpose: systemd's clock is the wall
