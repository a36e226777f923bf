"""The simulated camera's cost to an event loop: rendered in a worker thread vs. in a child process.

    .venv/bin/python -P bench/camera_process.py [--seconds 15] [--rounds 2] [--fps 15] [--json OUT]

Only the camera and a loop-lag sampler run (no API, no clients, no other
services), so what differs between the modes is where the render runs. Each
round runs the thread mode then the process mode for ``--seconds`` each, so a
machine whose load drifts affects both alike. The sampler sleeps 10 ms and
records how late it woke (more samples than the daemon's 50 ms monitor, so
the percentiles are steadier); ``control_*`` is the same sampler in a bare
process beside it, which feels the machine's load but shares no GIL: the
gap between the two is the camera's own cost to the loop. ``parent_cpu`` is the whole process's CPU
(render thread included in thread mode); ``child_*`` are the render process's.
(``-P``: bench/drivers.py would otherwise shadow the ``drivers`` package.)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

import subprocess

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from drivers.sim import Simulation  # noqa: E402
from robotd.clock import Clock  # noqa: E402
from robotd.config import load_config  # noqa: E402


# A bare asyncio loop in its own process, sampling lag the same way at the same time: it suffers the
# machine's CPU contention but shares no GIL with anything, so (mode − control) is what the camera costs.
_CONTROL = """
import asyncio, json, sys, time
async def main(seconds):
    lag = []
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a = time.perf_counter()
        await asyncio.sleep(0.01)
        lag.append(max(0.0, time.perf_counter() - a - 0.01))
    s = sorted(lag)
    print(json.dumps({q: round(s[min(len(s) - 1, int(float(q) * len(s)))] * 1e3, 2) for q in ("0.5", "0.9", "0.99")}))
asyncio.run(main(float(sys.argv[1])))
"""


def _pct(s: list[float], q: float) -> float:
    s = sorted(s)
    return round(s[min(len(s) - 1, int(q * len(s)))] * 1e3, 2) if s else 0.0


async def run_mode(process: bool, seconds: float, fps: float, world: str) -> dict:
    cfg = load_config(env={}, overrides={"sim": {"world": world, "camera_process": process}, "camera": {"fps": fps}})
    clock = Clock()
    sim = Simulation(cfg, clock)
    cam = sim.camera
    await cam.start()
    if process:
        while cam.render_process_pid() is None:  # measure the steady state, not the start-up
            await asyncio.sleep(0.05)
    frames = 0

    async def take() -> None:
        nonlocal frames
        async for _ in cam.frames():
            frames += 1

    lag: list[float] = []
    tasks = [asyncio.create_task(sim.run()), asyncio.create_task(take())]
    await asyncio.sleep(1.0)  # warm-up: first renders fill caches
    me = psutil.Process()
    child = psutil.Process(cam.render_process_pid()) if process else None
    f0, c0 = frames, me.cpu_times()
    k0 = child.cpu_times() if child else None
    control = subprocess.Popen([sys.executable, "-c", _CONTROL, str(seconds)], stdout=subprocess.PIPE, text=True)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a = time.perf_counter()
        await asyncio.sleep(0.01)
        lag.append(max(0.0, time.perf_counter() - a - 0.01))
    dt = time.perf_counter() - t0
    c1 = me.cpu_times()
    ctl = json.loads(control.communicate(timeout=60)[0])
    out = {
        "mode": "process" if process else "thread",
        "camera_fps": round((frames - f0) / dt, 2),
        "lag_p50_ms": _pct(lag, 0.5),
        "lag_p90_ms": _pct(lag, 0.9),
        "lag_p99_ms": _pct(lag, 0.99),
        "control_p50_ms": ctl["0.5"],
        "control_p90_ms": ctl["0.9"],
        "control_p99_ms": ctl["0.99"],
        "parent_cpu_cores": round((c1.user - c0.user + c1.system - c0.system) / dt, 3),
        "parent_rss_mb": round(me.memory_info().rss / 2**20, 1),
        "child_cpu_cores": 0.0,
        "child_rss_mb": 0.0,
        "load_avg_1m": round(psutil.getloadavg()[0], 2),
    }
    if child:
        k1 = child.cpu_times()
        out["child_cpu_cores"] = round((k1.user - k0.user + k1.system - k0.system) / dt, 3)
        out["child_rss_mb"] = round(child.memory_info().rss / 2**20, 1)
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    await cam.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--world", default="testbed")
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args()
    rows = []
    keys = ["round", "mode", "camera_fps", "lag_p50_ms", "lag_p90_ms", "lag_p99_ms", "control_p50_ms",
            "control_p90_ms", "control_p99_ms", "parent_cpu_cores",
            "parent_rss_mb", "child_cpu_cores", "child_rss_mb", "load_avg_1m"]
    print("".join(f"{k:>16}" for k in keys), flush=True)
    for r in range(args.rounds):
        for process in (False, True):
            row = asyncio.run(run_mode(process, args.seconds, args.fps, args.world))
            row["round"] = r + 1
            rows.append(row)
            print("".join(f"{str(row[k]):>16}" for k in keys), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"seconds": args.seconds, "fps": args.fps, "world": args.world,
                                               "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
