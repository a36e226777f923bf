"""The simulated camera's renderer in a child process, so the daemon's event loop never waits for its GIL.

The renderer is numpy, but a frame is hundreds of small array operations with
Python between them; in a worker thread those hold the GIL often enough to
double the event loop's lag. ``RenderProcess`` runs the same ``Renderer`` in a
fresh interpreter instead:

* the child gets the world once, pickled at start (textures included, so
  programmatic worlds work too); each request then carries only what changes
  per frame: camera pose, brightness, the noise generator's state, the walking
  people's positions and, when ``World.version`` moved on, every object's pose;
* the image comes back through a double-buffered ``multiprocessing.shared_memory``
  segment and a small reply on a socket, never as a 900 KB pickle;
* ``render()`` is a coroutine: it waits for the reply with ``loop.add_reader``
  on the socket, so the event loop only ever does a small ``recv`` and one copy.

The child is started as ``python -c "…render_process.main()" FD`` (a fresh
interpreter, fork+exec, so no threads are ever forked). ``multiprocessing``'s
"spawn" would do the same but re-runs the parent's ``__main__`` in the child
(a benchmark script or test runner with all its imports), which costs start-up
time and memory for nothing. The child ignores SIGINT (a Ctrl-C is the daemon's
to handle), exits on a stop message, on EOF (the daemon is gone) or on SIGTERM.
"""

from __future__ import annotations

import asyncio
import copy
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
import weakref
from dataclasses import dataclass
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from drivers.sim.world import World
from robotd.messages import CameraIntrinsics

READY_TIMEOUT_S = 60.0  # interpreter + numpy start-up on a loaded 2-core machine takes seconds
STOP_TIMEOUT_S = 1.0  # how long a child gets to leave on its own before SIGTERM, then SIGKILL
_REPO = Path(__file__).resolve().parents[2]
# not ``-m``: that would load this module twice in the child (as __main__ and by its name)
_CHILD_MAIN = "import sys; from drivers.sim.render_process import main; sys.exit(main())"


class RenderProcessError(RuntimeError):
    """The renderer in the child raised (the message carries the child's traceback)."""


class RenderProcessDied(RuntimeError):
    """The child is gone, hung or unreachable; the message says which."""


@dataclass(frozen=True, slots=True)
class RenderReply:
    seq: int
    slot: int
    wall_s: float  # the child's wall time for the render
    cpu_s: float  # the child's CPU time for the render
    rng_state: dict  # the noise generator after the render (the parent carries it on)


def portable_world(world: World) -> World:
    """A copy of ``world`` that pickles small: textures as added, no compiled geometry or caches.

    The child rebuilds the flat atlas and the geometry from these (the texel
    offsets come out the same, so nothing else needs translating).
    """
    atlas = copy.copy(world.atlas)
    atlas._chunks = list(world.atlas._chunks)
    atlas._index = dict(world.atlas._index)
    atlas._flat = None
    atlas.__dict__.pop("_flat32", None)
    w = copy.copy(world)
    w.atlas = atlas
    w.render_cache = {}
    w._geometry = None
    w.objects = [copy.copy(o) for o in world.objects]
    w.people = [copy.copy(p) for p in world.people]
    return w


def _attach_untracked(name: str) -> shared_memory.SharedMemory:
    """Open the parent's segment without letting this process's resource tracker unlink it at exit."""
    try:
        return shared_memory.SharedMemory(name=name, track=False)  # type: ignore[call-arg]  # Python ≥ 3.13
    except TypeError:
        from multiprocessing import resource_tracker

        # Python < 3.13 registers every attach with this process's own resource tracker (starting
        # one: another interpreter), which would unlink the parent's segment when this child exits
        # and call it a leak. The parent owns the segment; its tracker cleans up after a crash.
        register = resource_tracker.register
        resource_tracker.register = lambda name, rtype: None  # single-threaded here: nothing else registers
        try:
            return shared_memory.SharedMemory(name=name)
        finally:
            resource_tracker.register = register


class RenderProcess:
    """One child renderer. ``start``/``close`` block (call them from a worker thread); ``render`` is async."""

    def __init__(self, world: World, intrinsics: CameraIntrinsics, cam_z: float) -> None:
        self.world = world
        self.intrinsics = intrinsics
        self.cam_z = float(cam_z)
        self.H, self.W = intrinsics.height, intrinsics.width
        self.frame_bytes = self.H * self.W * 3
        self.world_version = -1  # the World.version the child has
        self.started_at: float | None = None  # time.monotonic() when the child said it was ready
        self.frames = 0
        self._seq = 0
        self._slot = 0
        self._popen: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._shm: shared_memory.SharedMemory | None = None
        self._views: list[np.ndarray] = []
        self._closed = False
        self._finalizer: weakref.finalize | None = None
        self._life = threading.Lock()  # start's spawning step vs. close from another thread

    # --- lifecycle ------------------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        return self._popen.pid if self._popen is not None else None

    @property
    def shm_name(self) -> str | None:
        return self._shm.name if self._shm is not None else None

    def returncode(self) -> int | None:
        """The child's exit status once it has ended (reaps it), else None."""
        return self._popen.poll() if self._popen is not None else None

    def alive(self) -> bool:
        return self._popen is not None and self._popen.poll() is None and not self._closed

    def start(self, timeout: float = READY_TIMEOUT_S) -> None:
        """Start the child and wait until it has the world loaded. Blocking."""
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(_REPO), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
        with self._life:
            if self._closed:
                raise RenderProcessDied("render process closed before it started")
            self._shm = shared_memory.SharedMemory(create=True, size=2 * self.frame_bytes)
            self._views = [np.ndarray((self.H, self.W, 3), np.uint8, self._shm.buf, offset=i * self.frame_bytes)
                           for i in range(2)]
            ours, theirs = socket.socketpair()
            try:
                self._popen = subprocess.Popen(
                    [sys.executable, "-c", _CHILD_MAIN, str(theirs.fileno())],
                    pass_fds=(theirs.fileno(),), env=env, cwd=str(_REPO), stdin=subprocess.DEVNULL,
                )
            except BaseException:
                ours.close()
                raise
            finally:
                theirs.close()  # the child has its copy; ours must go so its death reads as EOF here
            self._conn = Connection(ours.detach())
            self._finalizer = weakref.finalize(self, _cleanup, self._popen, self._conn, self._shm, self._views)
        version = self.world.version
        payload = pickle.dumps({"shm": self._shm.name, "intrinsics": self.intrinsics, "cam_z": self.cam_z,
                                "world": portable_world(self.world)}, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._conn.send_bytes(payload)
            if not self._conn.poll(timeout):
                raise RenderProcessDied(f"render process did not become ready within {timeout:.0f} s")
            msg = self._conn.recv()
        except (EOFError, OSError) as e:
            raise RenderProcessDied(f"{self._death_detail(e)} during start-up") from None
        if msg[0] == "error":
            raise RenderProcessDied(f"render process failed to start: {msg[1]}")
        self.world_version = version
        self.started_at = time.monotonic()

    def close(self, timeout: float = STOP_TIMEOUT_S) -> None:
        """Stop the child (politely, then SIGTERM, then SIGKILL), reap it, unlink the segment. Idempotent."""
        with self._life:
            self._closed = True
            if self._finalizer is not None:
                self._finalizer.detach()
            popen, conn, shm, views = self._popen, self._conn, self._shm, self._views
        # a child still starting up reads no stop message: terminate it at once
        _cleanup(popen, conn, shm, views, timeout, polite=self.started_at is not None)

    def kill(self) -> None:
        """SIGKILL the child now (a hung child; tests). ``close`` still has to be called."""
        if self._popen is not None and self._popen.poll() is None:
            self._popen.kill()

    # --- rendering ------------------------------------------------------------------------------

    async def render(
        self,
        pose: tuple[float, float, float],
        brightness: float,
        noise_std: float,
        rng_state: dict,
        timeout: float,
    ) -> tuple[np.ndarray, RenderReply]:
        """Render the view at ``pose`` in the child; returns a private copy of the image and the reply.

        Raises ``RenderProcessDied`` (gone, or no reply within ``timeout`` s of wall time) or
        ``RenderProcessError`` (the renderer raised in the child).
        """
        conn = self._conn
        if conn is None or self._closed:
            raise RenderProcessDied("render process is closed")
        w = self.world
        people = [(p.x, p.y) for p in w.people]
        objects = None
        version = w.version
        if version != self.world_version:
            objects = [(o.name, o.x, o.y, o.theta) for o in w.objects]
        self._seq += 1
        seq = self._seq
        self._slot ^= 1
        slot = self._slot
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()

        def on_readable() -> None:
            if fut.done():
                return
            try:
                msg = conn.recv()
            except (EOFError, OSError) as e:
                fut.set_exception(RenderProcessDied(self._death_detail(e)))
                return
            if msg[1] != seq:
                return  # the late reply to a request whose caller gave up (cancelled)
            fut.set_result(msg)

        try:
            conn.send(("render", seq, slot, pose, float(brightness), float(noise_std), rng_state, people,
                       version, objects))
        except OSError as e:
            raise RenderProcessDied(self._death_detail(e)) from None
        fd = conn.fileno()
        try:
            loop.add_reader(fd, on_readable)
            use_reader = True
        except NotImplementedError:  # an event loop without add_reader (Windows proactor)
            use_reader = False
        try:
            # asyncio.timeout, not wait_for: on 3.11 wait_for returns the result and swallows a
            # cancel that lands in the same loop turn as the reply, so a cancelled camera task
            # would stream on forever (it did, under load)
            async with asyncio.timeout(timeout):
                msg = await (fut if use_reader else asyncio.to_thread(self._recv_blocking, seq))
        except TimeoutError:
            raise RenderProcessDied(f"render process (pid {self.pid}) gave no frame within {timeout:.1f} s "
                                    "(hung or starved)") from None
        finally:
            if use_reader:
                loop.remove_reader(fd)
        if msg[0] == "error":
            raise RenderProcessError(f"the camera renderer raised in the render process:\n{msg[2]}")
        _, rseq, rslot, wall_s, cpu_s, new_state = msg
        self.world_version = version
        self.frames += 1
        img = self._views[rslot].copy()  # consumers keep frames long after the slot is reused
        return img, RenderReply(rseq, rslot, wall_s, cpu_s, new_state)

    def _recv_blocking(self, seq: int) -> tuple:
        assert self._conn is not None
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError) as e:
                raise RenderProcessDied(self._death_detail(e)) from None
            if msg[1] == seq:
                return msg

    def _death_detail(self, err: BaseException) -> str:
        rc = None
        if self._popen is not None:
            try:
                rc = self._popen.wait(timeout=0.05)  # after EOF it is gone or going: reap it, learn why
            except subprocess.TimeoutExpired:
                rc = None
        how = f"exit code {rc}" if rc is not None and rc >= 0 else (
            f"killed by {signal.Signals(-rc).name}" if rc is not None else "still running")
        return f"render process (pid {self.pid}) is gone ({how}; {type(err).__name__})"


def _cleanup(popen: subprocess.Popen | None, conn: Connection | None, shm: shared_memory.SharedMemory | None,
             views: list, timeout: float = STOP_TIMEOUT_S, polite: bool = True) -> None:
    """Shared by ``close`` and the finalizer (a camera that was dropped without ``close``)."""
    if popen is not None and popen.poll() is None:
        if conn is not None and polite:
            try:
                conn.send(("stop",))
            except OSError:
                pass
        for step in ("wait", "terminate", "kill")[0 if polite else 1:]:
            if step == "terminate":
                popen.terminate()
            elif step == "kill":
                popen.kill()
            try:
                popen.wait(timeout=timeout)
                break
            except subprocess.TimeoutExpired:
                continue
    if conn is not None:
        try:
            conn.close()
        except OSError:
            pass
    views.clear()  # the segment cannot be closed while arrays still point into it
    if shm is not None:
        try:
            shm.close()
        except BufferError:
            pass  # a view escaped; the mapping goes with the process, the name still goes below
        try:
            shm.unlink()
        except FileNotFoundError:
            pass


# --- the child ----------------------------------------------------------------------------------


def _serve(conn: Connection) -> None:
    from drivers.sim.camera import Renderer

    init = pickle.loads(conn.recv_bytes())
    shm = _attach_untracked(init["shm"])
    try:
        intr: CameraIntrinsics = init["intrinsics"]
        H, W = intr.height, intr.width
        views = [np.ndarray((H, W, 3), np.uint8, shm.buf, offset=i * H * W * 3) for i in range(2)]
        world: World = init["world"]
        _ = world.geometry  # compile now, not on the first frame
        _ = world.atlas.flat
        renderer = Renderer(intr, init["cam_z"])
        rng = np.random.Generator(np.random.PCG64())
        conn.send(("ready", os.getpid()))
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return  # the daemon is gone
            if msg[0] == "stop":
                return
            _, seq, slot, pose, brightness, noise_std, rng_state, people, version, objects = msg
            try:
                t0, c0 = time.perf_counter(), time.thread_time()
                if objects is not None:
                    for name, x, y, th in objects:
                        o = world.object(name)
                        if (o.x, o.y, o.theta) != (x, y, th):
                            world.move_object(name, x, y, th)
                    world.version = version
                for p, (x, y) in zip(world.people, people):
                    p.x, p.y = x, y
                rng.bit_generator.state = rng_state
                img = renderer.render(world, pose, brightness, noise_std, rng)
                np.copyto(views[slot], img)
                reply = ("frame", seq, slot, time.perf_counter() - t0, time.thread_time() - c0,
                         rng.bit_generator.state)
            except Exception as e:
                reply = ("error", seq, "".join(traceback.format_exception(e)))
            conn.send(reply)
    finally:
        views = []
        shm.close()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the whole group; the daemon decides
    conn = Connection(int(argv[0]))
    try:
        _serve(conn)
    except Exception:
        err = traceback.format_exc()
        try:
            conn.send(("error", err))
        except OSError:
            pass
        print(err, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
