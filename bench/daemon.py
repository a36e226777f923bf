"""Whole-daemon cost in the simulator: camera fps, loop lag, CPU, RSS — idle vs. with clients.

    .venv/bin/python -P bench/daemon.py [--seconds 30] [--json OUT] [--camera-process]

(``-P``: bench/drivers.py would otherwise shadow the ``drivers`` package.)

Phase "idle": the daemon runs with no client (the baseline). Phase "clients":
two MJPEG viewers and one dashboard WebSocket for the same duration. Both
phases run in the same process, one after the other, so they compare fairly.
``cpu_cores``/``rss_mb`` are the daemon process's own; ``child_*`` add up its
children (the camera's render process, multiprocessing's resource tracker).
``--camera-process`` renders the camera in a child process instead of a daemon
thread (``sim.camera_process = true``) for a side-by-side comparison.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import psutil
import websockets

# The repository root first: bench/drivers.py would otherwise shadow the drivers package.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from conftest import RunningDaemon, sim_overrides  # noqa: E402


def _video_client(url: str, stop: threading.Event, counts: list[int], i: int) -> None:
    with httpx.Client(timeout=30) as c, c.stream("GET", url + "/video.mjpg") as r:
        for chunk in r.iter_bytes():
            counts[i] += chunk.count(b"\xff\xd8\xff")
            if stop.is_set():
                return


def _ws_client(url: str, stop: threading.Event, counts: list[int]) -> None:
    async def run() -> None:
        async with websockets.connect(url.replace("http", "ws") + "/ws", max_size=2**24) as ws:
            while not stop.is_set():
                await asyncio.wait_for(ws.recv(), 5)
                counts[0] += 1

    try:
        asyncio.run(run())
    except websockets.ConnectionClosed:
        pass  # the daemon shut down first


def _children_cpu(proc: psutil.Process) -> dict[int, float]:
    out = {}
    for c in proc.children(recursive=True):
        try:
            t = c.cpu_times()
            out[c.pid] = t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return out


def _children_rss_mb(proc: psutil.Process) -> float:
    total = 0
    for c in proc.children(recursive=True):
        try:
            total += c.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return round(total / 2**20, 1)


def _p50_p95(lat: dict | None) -> str | None:
    return None if not lat else f"{lat.get('p50')}/{lat.get('p95')}"


def measure(d: RunningDaemon, seconds: float) -> dict[str, float]:
    proc = psutil.Process()
    bus = d.ctx.bus
    d.ctx.lag.samples.clear()
    f0, s0 = bus.frame.seq, bus.scan.seq
    c0 = proc.cpu_times()
    k0 = _children_cpu(proc)  # the camera's render process (sim.camera_process) and its helpers
    t0 = time.monotonic()
    time.sleep(seconds)
    dt = time.monotonic() - t0
    c1 = proc.cpu_times()
    k1 = _children_cpu(proc)
    lag = d.ctx.lag.percentiles()
    return {
        "camera_fps": round((bus.frame.seq - f0) / dt, 2),
        "lidar_hz": round((bus.scan.seq - s0) / dt, 2),
        "loop_lag_p50_ms": lag["p50_ms"],
        "loop_lag_p99_ms": lag["p99_ms"],
        "cpu_cores": round(((c1.user - c0.user) + (c1.system - c0.system)) / dt, 3),
        "rss_mb": round(proc.memory_info().rss / 2**20, 1),
        # a child that was restarted mid-phase only counts from its start
        "child_cpu_cores": round(sum(v - k0.get(pid, 0.0) for pid, v in k1.items()) / dt, 3),
        "child_rss_mb": _children_rss_mb(proc),
        # what the perception worker kept up with (its own rolling figures, from /api/state's source)
        "perception_fps": (d.ctx.perception.status.get("fps") if getattr(d.ctx, "perception", None) else None),
        "perception_ms": _p50_p95((d.ctx.perception.status.get("latency_ms") if getattr(d.ctx, "perception", None) else None)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--world", default="testbed")
    ap.add_argument("--json", metavar="OUT")
    ap.add_argument("--skeleton", action="store_true", help="mapping, perception and navigation off (the walking skeleton)")
    ap.add_argument("--camera-process", action="store_true",
                    help="render the camera in a child process (sim.camera_process = true) instead of a daemon thread")
    ap.add_argument("--perception-threads", type=int, choices=(1, 2), default=None,
                    help="perception.threads (default: the config's, 2)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        overrides = sim_overrides(Path(tmp), world=args.world, camera_process=args.camera_process)
        if args.perception_threads is not None:
            overrides.setdefault("perception", {})["threads"] = args.perception_threads
        if args.skeleton:  # issue 2's scope: the sim, the API and the clients, no mapper/perception/navigation
            overrides.update({k: {"enabled": False} for k in ("mapping", "perception", "navigation")})
        d = RunningDaemon(overrides).start()
        try:
            time.sleep(3.0)  # warm-up: first renders, JIT-free but caches
            idle = measure(d, args.seconds)
            stop = threading.Event()
            vcounts = [0, 0]
            wcount = [0]
            threads = [threading.Thread(target=_video_client, args=(d.url, stop, vcounts, i), daemon=True) for i in range(2)]
            threads.append(threading.Thread(target=_ws_client, args=(d.url, stop, wcount), daemon=True))
            for t in threads:
                t.start()
            t0 = time.monotonic()
            loaded = measure(d, args.seconds)
            dt = time.monotonic() - t0
            stop.set()
            loaded["video_fps_per_client"] = round(sum(vcounts) / 2 / dt, 2)
            loaded["ws_msgs_per_s"] = round(wcount[0] / dt, 1)
        finally:
            d.stop()
    rows = [("idle (baseline)", idle), ("2 video + 1 ws", loaded)]
    keys = ["camera_fps", "lidar_hz", "loop_lag_p50_ms", "loop_lag_p99_ms", "cpu_cores", "rss_mb", "child_cpu_cores",
            "child_rss_mb", "perception_fps", "perception_ms", "video_fps_per_client", "ws_msgs_per_s"]
    print(f"{'phase':<18}" + "".join(f"{k:>22}" for k in keys))
    for name, r in rows:
        print(f"{name:<18}" + "".join(f"{str(r.get(k, '-')):>22}" for k in keys))
    if args.json:
        Path(args.json).write_text(json.dumps({"seconds": args.seconds, "world": args.world,
                                               "camera_process": args.camera_process, "skeleton": args.skeleton,
                                               "perception_threads": args.perception_threads, "idle": idle, "clients": loaded}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
