"""A pseudo-terminal behind a fixed path, that can be unplugged and plugged back in."""

from __future__ import annotations

import os
import threading
import tty
from pathlib import Path


class FakePort:
    """The device side of a fake serial port. ``path`` is what the driver opens."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = str(path)
        self.master: int | None = None
        self._slave: int | None = None
        self.lock = threading.Lock()
        self.plugs = 0

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def plug(self) -> None:
        with self.lock:
            if self.master is not None:
                return
            m, s = os.openpty()
            # Raw before anyone opens it, so nothing the fake sends is echoed back or cooked.
            tty.setraw(s)
            os.set_blocking(m, False)
            tmp = f"{self.path}.tmp{os.getpid()}"
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            os.symlink(os.ttyname(s), tmp)
            os.replace(tmp, self.path)
            # Holding the slave open keeps the pty's settings while no driver has it open.
            self.master, self._slave = m, s
            self.plugs += 1

    def unplug(self) -> None:
        with self.lock:
            try:
                Path(self.path).unlink()
            except FileNotFoundError:
                pass
            for fd in (self.master, self._slave):
                if fd is not None:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
            self.master = self._slave = None

    def replug(self) -> None:
        self.unplug()
        self.plug()

    def write(self, data: bytes) -> int:
        """Send bytes to the driver; like a UART with nobody listening, what does not fit is lost."""
        m = self.master
        if m is None:
            return 0
        try:
            return os.write(m, data)
        except (BlockingIOError, OSError):
            return 0

    def read(self, n: int = 4096) -> bytes:
        m = self.master
        if m is None:
            return b""
        try:
            return os.read(m, n)
        except (BlockingIOError, OSError):
            return b""
