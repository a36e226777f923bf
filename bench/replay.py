"""Replay throughput: how fast a one-minute recording goes back through the source and the whole daemon.

    .venv/bin/python bench/replay.py [--recording FILE.mcap] [--sim-seconds 60] [--sim-speed 5] [--carmen LOG] [--json OUT]

Without ``--recording`` it first records ``--sim-seconds`` of the simulator
(driving an arc) with ``--record``. Then, on that file:

- ``source``: the replay source alone (MCAP read, JSON parse, JPEG decode), no daemon;
- ``daemon max``: ``robotd --replay FILE --replay-speed max``, the whole daemon
  (mapping/perception when present) with back-pressure: messages/s and the
  real-time factor (recorded seconds per wall second);
- ``daemon 1x``  (``--realtime``): the same at 1×, to show pacing holds;
- ``carmen``: with ``--carmen LOG`` (default: ../shared/data/carmen/intel-corrected.log.gz
  when present), the CARMEN log through the daemon at max speed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))
from conftest import RunningDaemon, sim_overrides  # noqa: E402

from robotd.record.sources import open_source  # noqa: E402

DEFAULT_CARMEN = Path(os.environ.get("ROBOTD_SHARED_DATA", REPO.parent / "shared" / "data")) / "carmen" / "intel-corrected.log.gz"


def record_sim(path: Path, tmp: Path, sim_seconds: float, speed: float) -> dict:
    over = sim_overrides(tmp, speed=speed)
    over["record"] = str(path)
    # the dead-man counts sim seconds: at 5× a command every 0.1 s wall would lapse between sends
    over["safety"] = {"deadman_s": 2.0}
    d = RunningDaemon(over).start()
    stop = threading.Event()

    def drive() -> None:
        with d.client() as c:
            while not stop.is_set():
                # an arc that reverses its turn every ~8 s of sim time, so the robot sweeps the room
                turn = 0.35 if (d.ctx.clock.now() // 8) % 2 == 0 else -0.35
                c.post("/api/cmd_vel", json={"linear": 0.15, "angular": turn})
                stop.wait(0.1)

    try:
        bus = d.ctx.bus
        d.wait_for(lambda: bus.scan.latest is not None and bus.frame.latest is not None, timeout=120, what="first sensor data")
        t0 = d.ctx.clock.now()
        th = threading.Thread(target=drive, daemon=True)
        th.start()
        d.wait_for(lambda: d.ctx.clock.now() >= t0 + sim_seconds, timeout=sim_seconds * 10 + 60, interval=0.2, what="the recording")
        stop.set()
        th.join(5)
    finally:
        d.stop()
    return d.ctx.recorder.status()


def bench_source(path: Path) -> dict:
    src = open_source(path)
    t0 = time.perf_counter()
    n = {"scan": 0, "odom": 0, "frame": 0}
    last = 0.0
    for ev in src.events():
        n[ev.kind] += 1
        last = ev.t
    wall = time.perf_counter() - t0
    total = sum(n.values())
    return {"phase": "source", "messages": total, "wall_s": wall, "msgs_per_s": total / wall, "rtf": last / wall, "counts": n, "timeouts": 0, "cpu_s": None}


def bench_daemon(path: Path, tmp: Path, speed: float, label: str) -> dict:
    over = sim_overrides(tmp)
    over.update({"replay": str(path), "replay_speed": speed})
    proc = psutil.Process()
    d = RunningDaemon(over).start()
    try:
        c0 = proc.cpu_times()
        d.wait_for(lambda: d.ctx.replay.state in ("finished", "failed"), timeout=3600, interval=0.05, what="the replay")
        c1 = proc.cpu_times()
        st = d.ctx.replay.status()
        mp = d.ctx.mapping
        mapper = None if mp is None else {"scans_in": mp.scans_in, "skipped": mp.scans_skipped, "done": mp.scans_done}
        services = sorted(k for k in d.ctx.services if k in ("mapping", "perception", "objects", "navigation") and d.ctx.services[k].running)
    finally:
        d.stop()
    total = sum(st["delivered"].values())
    return {
        "phase": label,
        "messages": total,
        "wall_s": st["wall_s"],
        "msgs_per_s": total / st["wall_s"],
        "rtf": st["real_time_factor"],
        "counts": st["delivered"],
        "timeouts": st["backpressure_timeouts"],
        "cpu_s": (c1.user + c1.system) - (c0.user + c0.system),
        "services": services,
        "mapper": mapper,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", type=Path, help="an existing robotd MCAP recording (default: record the simulator first)")
    ap.add_argument("--sim-seconds", type=float, default=60.0)
    ap.add_argument("--sim-speed", type=float, default=5.0)
    ap.add_argument("--realtime", action="store_true", help="also replay at 1x (takes the recording's duration)")
    ap.add_argument("--carmen", type=Path, default=DEFAULT_CARMEN if DEFAULT_CARMEN.exists() else None)
    ap.add_argument("--json", type=Path, help="write the results here")
    a = ap.parse_args(argv)

    results: list[dict] = []
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        rec = a.recording
        info: dict = {}
        if rec is None:
            rec = tmp / "sim.mcap"
            t0 = time.monotonic()
            st = record_sim(rec, tmp, a.sim_seconds, a.sim_speed)
            info = {"recorded_s": a.sim_seconds, "record_wall_s": round(time.monotonic() - t0, 1), "messages": st["messages"]}
        src = open_source(rec)
        info.update({"file": str(rec) if a.recording else "(simulator recording)", "bytes": rec.stat().st_size, "duration_s": src.info.duration})
        print(f"recording: {info}", flush=True)
        results.append(bench_source(rec))
        results.append(bench_daemon(rec, tmp, 0.0, "daemon max"))
        if a.realtime:
            results.append(bench_daemon(rec, tmp, 1.0, "daemon 1x"))
        if a.carmen is not None:
            results.append(bench_daemon(a.carmen, tmp, 0.0, f"carmen max ({a.carmen.name})"))

    print()
    print(f"{'phase':<38} {'messages':>8} {'wall s':>8} {'msgs/s':>9} {'× real time':>12} {'cpu s':>7} {'bp timeouts':>11} {'mapper skipped':>14}  services")
    for r in results:
        cpu = "" if r["cpu_s"] is None else f"{r['cpu_s']:.1f}"
        mapper = r.get("mapper")
        skipped = "" if not mapper else f"{mapper['skipped']}/{mapper['scans_in']}"
        print(
            f"{r['phase']:<38} {r['messages']:>8} {r['wall_s']:>8.2f} {r['msgs_per_s']:>9.0f} {r['rtf']:>12.1f} {cpu:>7} {r['timeouts']:>11} {skipped:>14}  "
            + ",".join(r.get("services", []))
        )
    if a.json:
        a.json.write_text(json.dumps({"recording": info, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
