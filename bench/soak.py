"""Soak: simulated operation for N simulated minutes with exploration, goto loops and dashboard clients.

    .venv/bin/python bench/soak.py                       # 60 simulated minutes at 10x (6 wall minutes)
    .venv/bin/python bench/soak.py --minutes 10 --speed 5 --json soak.json

The daemon runs in its own process (this script with ``--child``), as ``robotd``
would, in the sim profile. Detections come from the simulator's truth
(``drivers.sim.oracle``) unless a recogniser model is installed,
so the object map is written throughout. This process drives it through the
HTTP API (explore, then goto every remembered object and back to the start,
then explore again; a map save every 5 simulated minutes) while 10 WebSocket
clients and 3 MJPEG clients read everything the dashboard would.

Sampled every few wall seconds: RSS of the daemon process and its children,
event-loop lag (the daemon's own monitor, /api/state), service restarts, the
simulator's achieved speed. At the end the daemon is stopped and every saved
map and the object database are checked. Targets (issue 7): RSS growth < 1 MB
per simulated hour once the map stops growing (fit over the second half),
loop-lag p99 < 20 ms, zero restarts, zero corrupt files.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


# ---------------------------------------------------------------------------- the daemon process


class LoopProfile:
    """Where the event loop's time goes (``--loop-profile``): every callback's wall and CPU time.

    Loop lag is the time a ready callback waits: behind other callbacks (the loop computes),
    or for the GIL and a core after the selector wakes (worker threads compute). Wall time
    per callback, grouped by the coroutine it steps, finds the first kind; a callback whose
    wall time far exceeds its thread CPU time was waiting for the GIL or a core; the
    selector's overshoot past its timeout (no events) measures the wake-up alone.
    """

    def __init__(self, slow_s: float = 0.005) -> None:
        self.slow_s = slow_s
        self.busy_s = 0.0
        self.n = 0
        self.by_name: dict[str, list[float]] = {}  # name -> [count, wall_s, cpu_s, count_slow, max_s]
        self.slow: list[tuple[float, float, str]] = []
        self.overshoot: list[float] = []
        self.select_s = 0.0
        self.t0 = time.perf_counter()
        self.sched0 = self._schedstat()

    @staticmethod
    def _schedstat() -> tuple[float, float]:
        """This thread's (on-CPU, waiting-for-a-CPU) seconds from Linux schedstat (zeros elsewhere)."""
        try:
            run_ns, wait_ns, _ = Path("/proc/thread-self/schedstat").read_text().split()
            return int(run_ns) / 1e9, int(wait_ns) / 1e9
        except (OSError, ValueError):
            return 0.0, 0.0

    @staticmethod
    def _name(handle: asyncio.Handle) -> str:
        cb = handle._callback  # noqa: SLF001 - a benchmark's look inside asyncio
        task = getattr(cb, "__self__", None)
        if isinstance(task, asyncio.Task):
            coro = task.get_coro()
            name = getattr(coro, "__qualname__", repr(coro))
            # the daemon names its supervised services' tasks ("sim", "mapping", …)
            return name if task.get_name().startswith("Task-") else f"{name} [{task.get_name()}]"
        return getattr(cb, "__qualname__", repr(cb))

    def install(self, loop: asyncio.AbstractEventLoop) -> None:
        import asyncio.events

        orig_run = asyncio.events.Handle._run
        prof = self

        def _run(handle: asyncio.Handle) -> None:
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                orig_run(handle)
            finally:
                dt, dc = time.perf_counter() - t0, time.thread_time() - c0
                prof.busy_s += dt
                prof.n += 1
                name = prof._name(handle)
                row = prof.by_name.setdefault(name, [0, 0.0, 0.0, 0, 0.0])
                row[0] += 1
                row[1] += dt
                row[2] += dc
                row[4] = max(row[4], dt)
                if dt >= prof.slow_s:
                    row[3] += 1
                    prof.slow.append((round(dt * 1e3, 2), round(dc * 1e3, 2), name))

        asyncio.events.Handle._run = _run
        sel = loop._selector  # noqa: SLF001
        orig_select = sel.select

        def select(timeout: float | None = None):
            t0 = time.perf_counter()
            events = orig_select(timeout)
            prof.select_s += time.perf_counter() - t0
            if not events and timeout:
                prof.overshoot.append(max(0.0, time.perf_counter() - t0 - timeout))
            return events

        sel.select = select

    def report(self) -> dict:
        """(Called on the loop's thread, after the loop ended.)"""
        wall = time.perf_counter() - self.t0
        run, wait = (a - b for a, b in zip(self._schedstat(), self.sched0))
        rows = sorted(self.by_name.items(), key=lambda kv: -kv[1][1])
        ov = np.array(self.overshoot) * 1e3 if self.overshoot else np.zeros(1)
        return {
            "wall_s": round(wall, 1), "callbacks": self.n, "busy_fraction": round(self.busy_s / wall, 3),
            # the loop thread's wall time: on a CPU, runnable but waiting for one (the machine or the
            # daemon's own threads take the cores), asleep (in the selector, idle, or waiting for the
            # GIL); in_select overlaps all three (the wake-up and the GIL after it are in it)
            "thread_s": {"on_cpu": round(run, 2), "waiting_for_cpu": round(wait, 2), "asleep": round(wall - run - wait, 2),
                         "in_select": round(self.select_s, 2)},
            "slow_threshold_ms": self.slow_s * 1e3, "slow_callbacks": len(self.slow),
            "select_overshoot_ms": {"n": len(self.overshoot), "p50": round(float(np.percentile(ov, 50)), 2),
                                    "p99": round(float(np.percentile(ov, 99)), 2), "max": round(float(ov.max()), 2)},
            "by_coroutine": [{"name": k, "count": v[0], "wall_s": round(v[1], 3), "cpu_s": round(v[2], 3),
                              "slow": v[3], "max_ms": round(v[4] * 1e3, 2)} for k, v in rows[:25]],
            "slowest": sorted(self.slow, reverse=True)[:30],
        }


def child(args: argparse.Namespace) -> None:
    from robotd.config import load_config
    from robotd.daemon import Daemon
    from robotd.logs import setup_logging

    cfg = load_config(overrides={
        "data_dir": args.data_dir, "api": {"port": 0}, "log_level": "warning",
        "sim": {"speed": args.speed, "world": args.world, "seed": args.seed, "camera_process": args.camera_process},
        **({"malloc_arenas": 0, "malloc_trim_s": 0} if args.no_malloc_tuning else {}),
    })
    setup_logging(cfg.log_level)
    daemon = Daemon(cfg)

    prof = LoopProfile() if args.loop_profile_out else None
    if args.tracemalloc_out:
        trace_growth(Path(args.tracemalloc_out), args.tracemalloc_at)

    async def main() -> None:
        if prof is not None:
            prof.install(asyncio.get_running_loop())
        run = asyncio.create_task(daemon.run())
        while not daemon.ready.is_set():
            if run.done():
                run.result()
            await asyncio.sleep(0.05)
        extra = None
        if daemon.ctx.perception is None or not getattr(daemon.ctx.perception, "enabled", True):
            from drivers.sim.oracle import TruthDetector

            extra = asyncio.create_task(TruthDetector(daemon.ctx, seed=args.seed).run())
        Path(args.port_file).write_text(str(daemon.bound_port))
        try:
            await run
        finally:
            if extra is not None:
                extra.cancel()

    try:
        asyncio.run(main())
    finally:
        if prof is not None:
            Path(args.loop_profile_out).write_text(json.dumps(prof.report(), indent=1))


def trace_growth(out: Path, at_s: float) -> None:
    """``--tracemalloc``: what Python code allocated between ``at_s`` wall seconds and the end.

    RSS alone cannot say whether growth is live objects (a list that is never trimmed) or
    the C allocator keeping freed memory; a snapshot diff by source line answers the first,
    and the traced total against RSS bounds the second. Written at exit (SIGTERM included).
    """
    import atexit
    import tracemalloc

    tracemalloc.start(4)
    first: list = []
    timer = threading.Timer(at_s, lambda: first.append(tracemalloc.take_snapshot()))
    timer.daemon = True
    timer.start()

    def write() -> None:
        end = tracemalloc.take_snapshot()
        report: dict = {"traced_mb_end": round(tracemalloc.get_traced_memory()[0] / 2**20, 2)}
        if first:
            stats = end.compare_to(first[0], "traceback")
            report["growth_mb"] = round(sum(st.size_diff for st in stats) / 2**20, 2)
            report["top"] = [{"mb": round(st.size_diff / 2**20, 3), "count": st.count_diff,
                              "where": [f"{fr.filename}:{fr.lineno}" for fr in st.traceback]}
                             for st in stats[:25]]
        out.write_text(json.dumps(report, indent=1))

    atexit.register(write)


# ---------------------------------------------------------------------------- dashboard clients


class Clients:
    """10 WS readers + 3 MJPEG readers in a thread of their own, counting what they get."""

    def __init__(self, port: int, n_ws: int, n_video: int) -> None:
        self.port, self.n_ws, self.n_video = port, n_ws, n_video
        self.ws_messages = 0
        self.frames = 0
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _ws(self) -> None:
        import websockets

        while not self._stop.is_set():
            try:
                async with websockets.connect(f"ws://127.0.0.1:{self.port}/ws", max_size=None) as ws:
                    while not self._stop.is_set():
                        try:
                            await asyncio.wait_for(ws.recv(), 1.0)
                            self.ws_messages += 1
                        except (TimeoutError, asyncio.TimeoutError):
                            pass
            except Exception as e:  # noqa: BLE001 - counted and reconnected, as a browser would
                self.errors.append(f"ws: {type(e).__name__}: {e}")
                await asyncio.sleep(1.0)

    async def _video(self) -> None:
        import httpx

        while not self._stop.is_set():
            try:
                async with httpx.AsyncClient(timeout=10) as c, c.stream("GET", f"http://127.0.0.1:{self.port}/video.mjpg") as r:
                    async for chunk in r.aiter_bytes():
                        self.frames += chunk.count(b"Content-Type: image/jpeg")
                        if self._stop.is_set():
                            return
            except Exception as e:  # noqa: BLE001
                self.errors.append(f"video: {type(e).__name__}: {e}")
                await asyncio.sleep(1.0)

    async def _main(self) -> None:
        tasks = [asyncio.create_task(self._ws()) for _ in range(self.n_ws)]
        tasks += [asyncio.create_task(self._video()) for _ in range(self.n_video)]
        while not self._stop.is_set():
            await asyncio.sleep(0.2)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    def start(self) -> Clients:
        self._t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._t.join(10)


# ---------------------------------------------------------------------------- the operator


class Operator:
    """Explore, then visit every remembered object and come home, then explore again; save maps."""

    def __init__(self, client) -> None:
        self.c = client
        self.plan: list[tuple[str, dict]] = []
        self.goals = {"explore": 0, "goto": 0, "succeeded": 0, "failed": 0}
        self.saves_ok = 0
        self.saves_unavailable: str | None = None
        self.last_save_sim = 0.0
        self.active = False

    def _start(self, kind: str, params: dict) -> None:
        r = self.c.post("/api/explore" if kind == "explore" else "/api/goto", params=params)
        if r.status_code == 202:
            self.goals[kind] += 1
            self.active = True

    def step(self, sim_t: float) -> None:
        nav = self.c.get("/api/nav").json()
        if self.active and nav.get("final"):
            self.active = False
            self.goals["succeeded" if nav.get("state") == "succeeded" else "failed"] += 1
        if not self.active and nav.get("state") not in ("planning", "driving", "recovering", "verifying", "exploring",
                                                       "searching", "paused"):
            if not self.plan:
                objs = self.c.get("/api/objects").json().get("objects", [])
                self.plan = [("explore", {})] + [("goto", {"object": o["name"]}) for o in objs] + [("goto", {"x": 0.0, "y": 0.0})]
            kind, params = self.plan.pop(0)
            self._start(kind, params)
        if sim_t - self.last_save_sim >= 300.0 and self.saves_unavailable is None:
            self.last_save_sim = sim_t
            r = self.c.post("/api/map/save", params={"name": f"soak{int(sim_t // 300) % 3}"})
            if r.status_code == 200:
                self.saves_ok += 1
            elif r.status_code in (404, 503):
                self.saves_unavailable = r.json().get("detail", str(r.status_code))


# ---------------------------------------------------------------------------- checks and stats


def tree_rss(pid: int) -> float:
    import psutil

    p = psutil.Process(pid)
    total = p.memory_info().rss
    for ch in p.children(recursive=True):
        try:
            total += ch.memory_info().rss
        except psutil.Error:
            pass
    return total / 1e6


def check_files(data: Path) -> dict:
    from robotd.mapping.map_files import load_map

    maps, corrupt = [], []
    for d in sorted((data / "maps").glob("*")) if (data / "maps").exists() else []:
        if (d / "map.yaml").exists():
            try:
                m = load_map(d)
                maps.append({"name": d.name, "shape": list(m.occupancy.shape), "graph": m.graph is not None})
            except Exception as e:  # noqa: BLE001 - reported, that is the point
                corrupt.append(f"{d}: {e}")
    db = data / "objects.sqlite"
    n_objects = None
    if db.exists():
        con = sqlite3.connect(db)
        try:
            ok = con.execute("PRAGMA integrity_check").fetchone()[0]
            if ok != "ok":
                corrupt.append(f"{db}: {ok}")
            n_objects = con.execute("SELECT count(*) FROM objects").fetchone()[0]
        except sqlite3.DatabaseError as e:
            corrupt.append(f"{db}: {e}")
        finally:
            con.close()
    corrupt += [str(p) for p in data.rglob("*corrupt*")]
    return {"maps": maps, "objects_in_db": n_objects, "corrupt": corrupt}


def slope_per_hour(t_sim: np.ndarray, y: np.ndarray) -> float:
    if len(t_sim) < 3:
        return float("nan")
    return float(np.polyfit(t_sim / 3600.0, y, 1)[0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="simulated minutes (default 60)")
    ap.add_argument("--speed", type=float, default=10.0, help="sim speed (default 10)")
    ap.add_argument("--world", default="testbed")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--ws", type=int, default=10)
    ap.add_argument("--video", type=int, default=3)
    ap.add_argument("--camera-process", action="store_true",
                    help="render the simulated camera in a child process (sim.camera_process = true)")
    ap.add_argument("--sample-s", type=float, default=5.0, help="wall seconds between samples")
    ap.add_argument("--json", metavar="OUT")
    ap.add_argument("--loop-profile", action="store_true",
                    help="time every event-loop callback in the daemon (adds ~1 us each); the summary goes into the JSON")
    ap.add_argument("--tracemalloc", action="store_true",
                    help="trace the daemon's Python allocations; report what grew over the second half (slower)")
    ap.add_argument("--no-malloc-tuning", action="store_true",
                    help="glibc's default arenas and no malloc_trim (the baseline for robotd/allocator.py)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--tracemalloc-out", help=argparse.SUPPRESS)
    ap.add_argument("--tracemalloc-at", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--data-dir", help=argparse.SUPPRESS)
    ap.add_argument("--port-file", help=argparse.SUPPRESS)
    ap.add_argument("--loop-profile-out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args)
        return 0

    import httpx

    tmp = Path(tempfile.mkdtemp(prefix="soak-"))
    data, port_file = tmp / "data", tmp / "port"
    log = open(tmp / "robotd.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, __file__, "--child", "--data-dir", str(data), "--port-file", str(port_file), "--speed", str(args.speed),
         "--world", args.world, "--seed", str(args.seed)] + (["--camera-process"] if args.camera_process else []) + (["--no-malloc-tuning"] if args.no_malloc_tuning else []) + (["--loop-profile-out", str(tmp / "loop.json")] if args.loop_profile else [])
        + (["--tracemalloc-out", str(tmp / "trace.json"), "--tracemalloc-at", str(args.minutes * 30 / args.speed)] if args.tracemalloc else []),
        stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
    )
    deadline = time.monotonic() + 120
    while not port_file.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            print((tmp / "robotd.log").read_text()[-3000:])
            raise SystemExit("the daemon did not start")
        time.sleep(0.1)
    port = int(port_file.read_text())
    c = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30)
    clients = Clients(port, args.ws, args.video).start()
    op = Operator(c)
    samples: list[dict] = []
    wall0 = time.monotonic()
    sim0 = c.get("/api/sim/truth").json()["time"]
    next_sample = wall0
    try:
        while True:
            truth = c.get("/api/sim/truth").json()
            sim_t = truth["time"] - sim0
            if sim_t >= args.minutes * 60:
                break
            op.step(sim_t)
            if time.monotonic() >= next_sample:
                st = c.get("/api/state").json()
                samples.append({
                    "wall_s": round(time.monotonic() - wall0, 2), "sim_s": round(sim_t, 2), "rss_mb": round(tree_rss(proc.pid), 2),
                    "lag_p99_ms": st["loop_lag"]["p99_ms"], "lag_max_ms": st["loop_lag"]["max_ms"],
                    "restarts": sum(v["restarts"] for v in st["services"].values()),
                    "down": [k for k, v in st["services"].items() if not v["running"]],
                    "nav": (st.get("navigation") or {}).get("state"), "nav_reason": (st.get("navigation") or {}).get("reason"),
                    "stopped_reason": (st.get("motion") or {}).get("stopped_reason"), "collisions": truth["collisions"],
                    "scans_published": ((st.get("devices") or {}).get("lidar") or {}).get("counters", {}).get("scans"),
                    "mapping": {k: (st.get("mapping") or {}).get(k) for k in ("nodes", "submaps", "scans_processed", "scans_skipped")},
                })
                s = samples[-1]
                print(f"  wall {s['wall_s']:7.1f} s  sim {s['sim_s'] / 60:6.1f} min  rss {s['rss_mb']:7.1f} MB  "
                      f"lag p99 {s['lag_p99_ms']:6.1f} ms  restarts {s['restarts']}  nodes {s['mapping']['nodes']}  "
                      f"nav {s['nav']} {s['nav_reason'] or ''}", flush=True)
                next_sample = max(next_sample + args.sample_s, time.monotonic())  # no burst after a stall
            time.sleep(0.5)
        final_state = c.get("/api/state").json()
    finally:
        clients.stop()
        c.close()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
    wall = time.monotonic() - wall0
    files = check_files(data)

    t = np.array([s["sim_s"] for s in samples])
    rss = np.array([s["rss_mb"] for s in samples])
    half = t >= t[-1] / 2 if len(t) else np.array([], bool)
    lag = np.array([s["lag_p99_ms"] for s in samples])
    restarts = {k: v["restarts"] for k, v in final_state["services"].items() if v["restarts"]}
    result = {
        "command": "bench/soak.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "sim_minutes": round(float(t[-1]) / 60, 2) if len(t) else 0.0, "wall_s": round(wall, 1),
        "speed_requested": args.speed, "speed_achieved": round(float(t[-1]) / samples[-1]["wall_s"], 2) if samples else None,
        "rss_start_mb": float(rss[0]) if len(rss) else None, "rss_end_mb": float(rss[-1]) if len(rss) else None,
        "rss_max_mb": float(rss.max()) if len(rss) else None,
        "rss_slope_mb_per_sim_hour_second_half": round(slope_per_hour(t[half], rss[half]), 2),
        "rss_slope_mb_per_sim_hour_all": round(slope_per_hour(t, rss), 2),
        "lag_p99_ms_median": float(np.median(lag)) if len(lag) else None, "lag_p99_ms_max": float(lag.max()) if len(lag) else None,
        "scan_hz_per_sim_s": round((samples[-1]["scans_published"] - samples[0]["scans_published"]) / max(1e-9, t[-1] - t[0]), 2)
        if samples and samples[-1]["scans_published"] is not None else None,
        "mapping_end": samples[-1]["mapping"] if samples else None,
        "rss_mb_per_1000_nodes_second_half": round(1000 * float(np.polyfit([s["mapping"]["nodes"] or 0 for s, h in zip(samples, half) if h],
                                                                      rss[half], 1)[0]), 2)
        if samples and half.sum() > 3 and len({s["mapping"]["nodes"] for s, h in zip(samples, half) if h}) > 2 else None,
        "restarts": restarts, "services_down_at_end": [k for k, v in final_state["services"].items() if not v["running"]],
        "corrupt_files": files["corrupt"], "maps_saved": files["maps"], "map_saves_ok": op.saves_ok,
        "map_saves_unavailable": op.saves_unavailable, "objects_in_db": files["objects_in_db"], "goals": op.goals,
        "collisions": samples[-1]["collisions"] if samples else None,
        "ws_messages": clients.ws_messages, "video_frames": clients.frames, "client_errors": len(clients.errors),
        "cpus": os.cpu_count(), "loadavg_1min_end": round(os.getloadavg()[0], 2), "samples": samples,
    }
    lp = tmp / "loop.json"
    if lp.exists():
        result["loop_profile"] = json.loads(lp.read_text())
    tp = tmp / "trace.json"
    if tp.exists():
        result["tracemalloc"] = json.loads(tp.read_text())
    rows = [
        ("simulated minutes / wall s", f"{result['sim_minutes']} / {result['wall_s']}", ""),
        ("sim speed achieved (requested)", f"{result['speed_achieved']} ({args.speed:g})", ""),
        ("RSS start / end / max (MB)", f"{result['rss_start_mb']} / {result['rss_end_mb']} / {result['rss_max_mb']}", ""),
        ("RSS slope, 2nd half (MB / sim h)", result["rss_slope_mb_per_sim_hour_second_half"], "< 1"),
        ("RSS slope, whole run (MB / sim h)", result["rss_slope_mb_per_sim_hour_all"], ""),
        ("loop lag p99, median / max of samples (ms)", f"{result['lag_p99_ms_median']} / {result['lag_p99_ms_max']}", "< 20"),
        ("mapper nodes at end / RSS per 1000 nodes, 2nd half (MB)",
         f"{(result['mapping_end'] or {}).get('nodes')} / {result['rss_mb_per_1000_nodes_second_half']}", ""),
        ("lidar scans per simulated s (sim lidar 5 Hz)", result["scan_hz_per_sim_s"], ""),
        ("service restarts", sum(restarts.values()), "0"),
        ("corrupt files", len(files["corrupt"]), "0"),
        ("maps saved / objects in DB", f"{len(files['maps'])} / {files['objects_in_db']}", ""),
        ("goals explore / goto / ok / failed", " / ".join(str(op.goals[k]) for k in ("explore", "goto", "succeeded", "failed")), ""),
        ("WS messages / video frames / client errors", f"{clients.ws_messages} / {clients.frames} / {len(clients.errors)}", ""),
    ]
    w = max(len(r[0]) for r in rows)
    print(f"\nsoak: {args.world}, {args.ws} WS + {args.video} video clients, {os.cpu_count()} CPUs, load {result['loadavg_1min_end']}")
    for name, val, target in rows:
        print(f"  {name:<{w}}  {val!s:>24}  {('target ' + target) if target else ''}")
    if "loop_profile" in result:
        lpr = result["loop_profile"]
        ov = lpr["select_overshoot_ms"]
        print(f"\nevent loop: busy {100 * lpr['busy_fraction']:.1f} % of {lpr['wall_s']} s, {lpr['callbacks']} callbacks, "
              f"{lpr['slow_callbacks']} >= {lpr['slow_threshold_ms']:g} ms; selector wake-up overshoot p50/p99/max "
              f"{ov['p50']}/{ov['p99']}/{ov['max']} ms")
        th = lpr["thread_s"]
        print(f"  loop thread: on a CPU {th['on_cpu']} s, waiting for a CPU {th['waiting_for_cpu']} s, asleep "
              f"{th['asleep']} s (in the selector, with its wake-ups, {th['in_select']} s)")
        print(f"  {'coroutine or callback':<48} {'count':>8} {'wall s':>8} {'cpu s':>8} {'>=slow':>7} {'max ms':>8}")
        for row in lpr["by_coroutine"][:15]:
            print(f"  {row['name'][:48]:<48} {row['count']:>8} {row['wall_s']:>8} {row['cpu_s']:>8} {row['slow']:>7} {row['max_ms']:>8}")
    if "tracemalloc" in result:
        tm = result["tracemalloc"]
        print(f"\nPython allocations: {tm['traced_mb_end']} MB traced at the end, "
              f"{tm.get('growth_mb')} MB grown over the second half; largest growth:")
        for row in tm.get("top", [])[:12]:
            print(f"  {row['mb']:>8.3f} MB {row['count']:>7}  " + " < ".join(w.replace(str(REPO) + "/", "") for w in row["where"][:2]))
    if op.saves_unavailable:
        print(f"  map saves unavailable: {op.saves_unavailable}")
    if files["corrupt"]:
        print("  corrupt:", *files["corrupt"], sep="\n    ")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
