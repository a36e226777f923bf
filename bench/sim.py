"""Simulator cost: camera render fps (one thread), lidar raycast per scan, physics step, per world.

    .venv/bin/python bench/sim.py [--worlds testbed house] [--frames 60] [--scans 100] [--json OUT]

The camera is rendered in the calling thread only, exactly as ``SimCamera``
renders in its worker thread, along a path through each world (so the numbers
include views full of objects and views down long corridors). "cpu ms" is the
thread's own CPU time per frame: on a loaded machine the wall time is longer,
the CPU time is what one core has to give. numpy's ops used here are single
threaded, so fps = 1000 / wall ms is what one core delivers.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from drivers.sim.simulation import Simulation  # noqa: E402
from robotd.clock import Clock  # noqa: E402
from robotd.config import load_config  # noqa: E402


def _path_poses(sim: Simulation, n: int) -> list[tuple[float, float, float]]:
    """n camera poses: a slow loop around the world's free space, turning as it goes."""
    x0, y0, x1, y1 = sim.world.bounds
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    rx, ry = (x1 - x0) * 0.3, (y1 - y0) * 0.3
    poses = []
    for i in range(n):
        a = 2 * math.pi * i / n
        poses.append((cx + rx * math.cos(a), cy + ry * math.sin(a), a + math.pi / 2 + 0.6 * math.sin(3 * a)))
    return poses


def _timed(fn, n: int) -> tuple[list[float], list[float]]:
    wall, cpu = [], []
    for i in range(n):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn(i)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return wall, cpu


def bench_world(world: str, frames: int, scans: int, steps: int) -> dict:
    cfg = load_config(env={}, overrides={"sim": {"world": world, "people": True}})
    sim = Simulation(cfg, Clock())
    cam = sim.camera
    poses = _path_poses(sim, frames)
    rng = np.random.default_rng(0)
    r = cam._renderer
    r.render(sim.world, poses[0], 1.0, cfg.sim.camera_noise, rng)  # warm-up: noise bank, atlas
    cw, cc = _timed(lambda i: r.render(sim.world, poses[i], 1.0, cfg.sim.camera_noise, rng), frames)

    sim.command(0.2, 0.8)
    sim.advance(1.0)
    hist = sim.history_array()
    t0 = sim.time - 0.2
    sim.lidar.compute_scan(t0, hist)
    lw, lc = _timed(lambda i: sim.lidar.compute_scan(t0, hist), scans)

    sw, scpu = _timed(lambda i: sim.step(0.01), steps)
    med = statistics.median
    return {
        "world": world,
        "segments": int(len(sim.world.geometry.p0)),
        "cylinders": int(len(sim.world.geometry.c_xy) + len(sim.world.people)),
        "camera_frames": frames,
        "camera_ms_median": med(cw) * 1e3,
        "camera_ms_p90": float(np.percentile(cw, 90)) * 1e3,
        "camera_cpu_ms_median": med(cc) * 1e3,
        "camera_fps_one_core": 1.0 / med(cc),
        "camera_fps_wall": 1.0 / med(cw),
        "lidar_scans": scans,
        "lidar_ms_median": med(lw) * 1e3,
        "lidar_cpu_ms_median": med(lc) * 1e3,
        "physics_steps": steps,
        "physics_us_median": med(sw) * 1e6,
        "physics_realtime_factor": 0.01 / med(scpu) if med(scpu) > 0 else float("inf"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", nargs="+", default=["testbed", "house"])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--scans", type=int, default=100)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--json", metavar="OUT", help="write the results as JSON here")
    args = ap.parse_args()
    rows = [bench_world(w, args.frames, args.scans, args.steps) for w in args.worlds]
    print(f"{'world':8} {'surf':>5} {'cam ms':>7} {'cam p90':>7} {'cam cpu':>7} {'fps/core':>8} "
          f"{'lidar ms':>8} {'lidar cpu':>9} {'step us':>7} {'RT x':>6}")
    for r in rows:
        print(f"{r['world']:8} {r['segments'] + r['cylinders']:5d} {r['camera_ms_median']:7.1f} "
              f"{r['camera_ms_p90']:7.1f} {r['camera_cpu_ms_median']:7.1f} {r['camera_fps_one_core']:8.1f} "
              f"{r['lidar_ms_median']:8.2f} {r['lidar_cpu_ms_median']:9.2f} {r['physics_us_median']:7.0f} "
              f"{r['physics_realtime_factor']:6.0f}")
    load = os.getloadavg()
    print(f"(640x480, 360 beams; load average {load[0]:.1f} on {os.cpu_count()} cores)")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "machine": {"cpus": os.cpu_count(), "loadavg": load, "python": platform.python_version(),
                        "numpy": np.__version__},
            "results": rows,
        }, indent=2))


if __name__ == "__main__":
    main()
