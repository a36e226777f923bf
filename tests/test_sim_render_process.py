"""The simulated camera rendered in a child process: same pixels, world changes reach it, crashes heal."""

from __future__ import annotations

import asyncio
import gc
import math
import os
import signal
from multiprocessing import shared_memory

import numpy as np
import psutil
import pytest

from drivers.sim import Simulation
from drivers.sim.camera import SimCamera
from drivers.sim.world import load_world
from robotd.clock import Clock
from robotd.config import load_config
from robotd.messages import CameraIntrinsics

K = CameraIntrinsics.from_fov(640, 480, 62.2, 48.8)


def gone(pid: int) -> bool:
    """Exited and reaped (a zombie still counts as there)."""
    try:
        psutil.Process(pid).status()
    except psutil.NoSuchProcess:
        return True
    return False


async def wait_for(pred, seconds: float, what: str):
    for _ in range(int(seconds / 0.05)):
        v = pred()
        if v:
            return v
        await asyncio.sleep(0.05)
    pytest.fail(f"timed out after {seconds} s waiting for {what}")


def camera(world, poses: list, process: bool, clock: Clock, noise: float = 2.0) -> SimCamera:
    it = iter(poses)
    return SimCamera(world, K, clock, lambda: (clock.now(), next(it)), fps=30.0, noise_std=noise, brightness=1.05,
                     seed=7, process=process)


async def started(cam: SimCamera) -> SimCamera:
    await cam.start()
    await wait_for(cam.render_process_pid, 60, "the render process to start")
    return cam


async def test_frames_from_the_process_match_the_thread_renderer_pixel_for_pixel():
    clock = Clock()
    poses = [(0.6, 0.8, 0.2), (1.4, 1.6, 2.5), (2.0, 1.0, -1.2), (1.0, 2.0, math.pi)]
    world = load_world("testbed")
    proc_cam = await started(camera(world, poses, True, clock))
    thread_cam = camera(world, poses, False, clock)
    try:
        a, b = proc_cam.frames(), thread_cam.frames()
        for _ in poses:
            fa, fb = await a.__anext__(), await b.__anext__()
            assert fa.image.shape == (480, 640, 3) and fa.image.dtype == np.uint8
            # same seed, same poses: the same noise and lighting jitter, whichever renders it
            assert np.array_equal(fa.image, fb.image)
        assert proc_cam.frames_in_process == len(poses) and thread_cam.frames_in_process == 0
        assert proc_cam.render_cpu_seconds > 0  # the child's CPU is accounted for
        assert proc_cam.health().state == "ok" and "render process pid" in proc_cam.health().detail
    finally:
        await proc_cam.close()
        await thread_cam.close()


async def test_moved_objects_and_walking_people_reach_the_render_process():
    clock = Clock()
    world = load_world("testbed", people=True)
    assert world.people, "the testbed needs a walking person for this test"
    o = world.objects[[x.cls for x in world.objects].index("trash_can")]
    pose = (1.0, 1.5, 0.0)
    poses = [pose] * 4
    proc_cam = await started(camera(world, poses, True, clock, noise=0.0))
    thread_cam = camera(world, poses, False, clock, noise=0.0)
    try:
        a, b = proc_cam.frames(), thread_cam.frames()
        before = (await a.__anext__()).image
        assert np.array_equal(before, (await b.__anext__()).image)
        # put the trash can right in front of the camera: the child's copy of the world must follow
        world.move_object(o.name, pose[0] + 0.8, pose[1], 0.0)
        moved = (await a.__anext__()).image
        assert np.array_equal(moved, (await b.__anext__()).image)
        assert np.abs(moved.astype(int) - before).mean() > 5
        # and a person steps into view
        p = world.people[0]
        p.x, p.y = pose[0] + 0.6, pose[1] - 0.1
        person = (await a.__anext__()).image
        assert np.array_equal(person, (await b.__anext__()).image)
        assert np.abs(person.astype(int) - moved).mean() > 5
        assert proc_cam.frames_in_process == 3
    finally:
        await proc_cam.close()
        await thread_cam.close()


async def test_a_killed_render_process_is_reported_frames_keep_coming_and_it_restarts():
    clock = Clock()
    world = load_world("testbed")
    poses = [(1.0 + 0.01 * i, 1.5, 0.3) for i in range(10_000)]
    cam = await started(camera(world, poses, True, clock))
    frames = []

    async def take():
        async for f in cam.frames():
            frames.append(f)

    task = asyncio.create_task(take())
    try:
        await wait_for(lambda: cam.frames_in_process >= 2, 30, "frames from the render process")
        old = cam.render_process_pid()
        os.kill(old, signal.SIGKILL)
        h = await wait_for(lambda: (h := cam.health()).state == "degraded" and h, 10, "health to say degraded")
        assert "killed by SIGKILL" in h.detail and "rendering in a thread" in h.detail
        n = len(frames)
        await wait_for(lambda: len(frames) >= n + 2, 30, "frames while the process is down")  # thread fallback
        assert gone(old)  # reaped, no zombie
        new = await wait_for(cam.render_process_pid, 60, "the render process to be restarted")
        assert new != old
        in_proc = cam.frames_in_process
        await wait_for(lambda: cam.frames_in_process > in_proc, 30, "frames from the new process")
        assert cam.health().state == "ok" and cam.health().counters["render_restarts"] == 1
        assert [f.seq for f in frames] == list(range(1, len(frames) + 1))
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await cam.close()


async def test_close_ends_the_child_and_unlinks_its_shared_memory():
    clock = Clock()
    cam = await started(camera(load_world("testbed"), [(1.0, 1.5, 0.3)] * 3, True, clock))
    frames = cam.frames()
    await frames.__anext__()
    pid = cam.render_process_pid()
    name = cam._proc.shm_name
    shared_memory.SharedMemory(name=name).close()  # there while the camera runs
    await cam.close()
    assert gone(pid)
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=name)
    assert cam.render_process_pid() is None
    with pytest.raises(StopAsyncIteration):
        await frames.__anext__()  # the stream ends after close()


async def test_a_camera_dropped_without_close_takes_its_child_with_it():
    clock = Clock()
    cam = await started(camera(load_world("testbed"), [(1.0, 1.5, 0.3)], True, clock))
    pid, name = cam.render_process_pid(), cam._proc.shm_name
    del cam
    gc.collect()
    await wait_for(lambda: gone(pid), 10, "the orphaned render process to end")
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=name)


async def test_camera_process_false_renders_in_a_thread_without_a_child():
    assert load_config(env={}).sim.camera_process is False  # one process by default (see config.py)
    cfg = load_config(env={}, overrides={"sim": {"camera_process": False}, "camera": {"fps": 10.0}})
    clock = Clock()
    sim = Simulation(cfg, clock)
    cam = sim.camera
    await cam.start()
    kids = {p.pid for p in psutil.Process().children()}
    try:
        frames = cam.frames()
        f = await frames.__anext__()
        assert f.image.shape == (480, 640, 3)
        assert cam.render_process_pid() is None and cam.frames_in_process == 0 and cam.frames_rendered == 1
        assert "thread" in cam.health().detail and cam.health().state == "ok"
        assert {p.pid for p in psutil.Process().children()} == kids  # nothing was started
    finally:
        await cam.close()


async def test_cancelling_the_consumer_mid_frame_ends_the_stream():
    # a cancel that lands while (or just as) the child's reply arrives must still end the task;
    # asyncio.wait_for on 3.11 could swallow it and keep the stream running forever
    clock = Clock()
    cam = await started(camera(load_world("testbed"), [(1.0, 1.5, 0.3)] * 10_000, True, clock))
    rng = np.random.default_rng(5)
    try:
        for _ in range(8):
            n = cam.frames_in_process

            async def take():
                async for _ in cam.frames():
                    pass

            task = asyncio.create_task(take())
            await wait_for(lambda: cam.frames_in_process > n, 30, "a frame")
            await asyncio.sleep(float(rng.uniform(0.0, 0.08)))  # somewhere inside the next render
            task.cancel()
            done, _ = await asyncio.wait([task], timeout=10)
            assert task in done and task.cancelled()
        assert cam.health().state == "ok"  # cancelling is not a crash: the same child serves on
    finally:
        await cam.close()


async def test_a_hung_render_process_is_replaced_and_frames_keep_coming():
    clock = Clock()
    cam = await started(camera(load_world("testbed"), [(1.0, 1.5, 0.3)] * 10_000, True, clock))
    frames = []

    async def take():
        async for f in cam.frames():
            frames.append(f)

    task = asyncio.create_task(take())
    try:
        await wait_for(lambda: cam.frames_in_process >= 1, 30, "frames from the render process")
        old = cam.render_process_pid()
        os.kill(old, signal.SIGSTOP)  # alive but never answers
        h = await wait_for(lambda: (h := cam.health()).state == "degraded" and h, 30, "the hang to be noticed")
        assert "gave no frame within" in h.detail
        n = len(frames)
        await wait_for(lambda: len(frames) >= n + 2, 30, "frames from the thread meanwhile")
        await wait_for(lambda: gone(old), 10, "the hung child to be killed and reaped")
        new = await wait_for(cam.render_process_pid, 60, "a new render process")
        assert new != old
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await cam.close()
