#!/usr/bin/env python3
"""Run the mapper offline, as fast as it goes, on a CARMEN log or a simulator run; score it.

    bench/slam.py LOG [--reference REF] [--trajectory FILE] [--map FILE.png] [--json OUT]
    bench/slam.py --sim WORLD [--laps N] [--seed S] [--trajectory FILE] [--map FILE.png] [--json OUT]

LOG: a CARMEN log (plain or .gz): FLASER records give the scans and, in their
odom fields, the odometry. REF: ``timestamp x y theta`` per line (e.g.
perturb_log.py's OUT.ref.txt).

``--sim WORLD`` (``testbed``, ``house`` or a world.toml): the simulator drives
the robot around a fixed waypoint tour of the world ``--laps`` times (LDS-01
model: 360 beams at 5 Hz, 3.5 m; the sim's noisy encoders for odometry; a
scan is computed per revolution exactly as the daemon's SimLidar does, and
de-skewed and fed to the mapper exactly as ``MappingService`` does), faster
than real time; the reference is the simulator's exact ground truth. It also
scores odometry alone, and prints per lap the map's node and submap counts and
the bytes it holds (``Slam.memory_bytes``, and with ``--tracemalloc`` everything allocated from
``robotd/mapping`` code): on ground already mapped these should stop growing.
``--map X.png`` also writes ``X.odom.png``, the same scans placed by odometry.

Prints the relative-pose error (pairs 1 s and 10 m of travel apart, Kümmerle
et al. 2009) and the ATE after rigid alignment, the real-time factor (data
duration / the mapper's own processing time, one thread) and the peak RSS.
With a reference on a log it also scores both trajectories without it
(``evaluation.consistency``: how far each scan lies from the walls that scans
20 s or more away put there): a corrected log's poses are another SLAM
system's output, and where estimate and reference disagree this says which one
the scans bear out (``--no-consistency`` skips it).
"""

from __future__ import annotations

import argparse
import ast
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robotd.mapping import evaluation  # noqa: E402
from robotd.mapping.carmen import beam_angles, read_log, scan_points  # noqa: E402
from robotd.mapping.grid import ProbabilityGrid  # noqa: E402
from robotd.mapping.map_files import grid_to_image  # noqa: E402
from robotd.mapping.se2 import transform_points  # noqa: E402
from robotd.mapping.slam import Slam, SlamConfig  # noqa: E402

# Waypoint tours (world frame, metres), each a closed loop through free space with
# ≥ 0.25 m clearance for the 0.105 m robot. The testbed's goes round the central box;
# the house's visits all four rooms and closes the loop corridor → room A → door →
# room B → corridor, so odometry drift meets the map it left.
TOURS = {
    "testbed": [(0.6, 0.6), (1.6, 0.6), (3.45, 0.9), (3.45, 2.0), (3.2, 2.82), (2.3, 2.82), (1.5, 2.25),
                (0.9, 1.25)],
    "house": [(0.8, 3.1), (1.85, 3.1), (1.85, 2.0), (2.6, 1.3), (4.7, 1.3), (5.3, 1.6), (6.05, 2.0), (6.05, 3.1),
              (6.65, 3.1), (6.65, 4.7), (6.0, 5.1), (6.65, 4.3), (6.65, 3.1), (2.45, 3.1), (2.45, 4.5),
              (3.8, 4.4), (2.45, 4.3), (2.45, 3.1)],
}


def read_pose_file(path: str) -> tuple[np.ndarray, np.ndarray]:
    rows = []
    with open(path) as fh:
        for line in fh:
            s = line.strip()
            if s and not s.startswith("#"):
                rows.append([float(v) for v in s.split()[:4]])
    a = np.array(rows)
    return a[:, 0], a[:, 1:4]


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def run(log_path: str, cfg: SlamConfig, fov_deg: float, max_range: float, limit: int | None = None):
    log = read_log(log_path)
    lasers = log.lasers[:limit] if limit else log.lasers
    slam = Slam(cfg)
    angles: dict[int, np.ndarray] = {}
    steps = []  # each scan's anchor (node, relative pose)
    rss0 = peak_rss_mb()
    t0 = time.process_time()
    w0 = time.perf_counter()
    for rec in lasers:
        n = len(rec.ranges)
        if n not in angles:
            angles[n] = beam_angles(n, fov_deg)
        pts = scan_points(rec, angles[n], max_range)
        res = slam.add_scan(rec.stamp, pts, rec.odom)
        steps.append(res.anchor)
    slam.optimize()
    cpu = time.process_time() - t0
    wall = time.perf_counter() - w0
    traj = np.array([slam.anchored_pose(a) for a in steps])
    duration = lasers[-1].stamp - lasers[0].stamp
    return slam, lasers, traj, {"cpu_s": cpu, "wall_s": wall, "duration_s": duration,
                                "rtf_cpu": duration / cpu, "rtf_wall": duration / wall,
                                "peak_rss_mb": peak_rss_mb(), "rss_before_mb": rss0}


def mapper_traced_bytes() -> int:
    """Bytes now allocated from robotd/mapping code (tracemalloc), not this script's own per-scan records."""
    snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(True, "*/robotd/mapping/*")])
    return sum(st.size for st in snap.statistics("filename"))


def _drive_command(pose, goal) -> tuple[float, float]:
    """Turn towards the waypoint on the spot when far off its bearing, else drive and steer (0.2 m/s)."""
    err = math.atan2(goal[1] - pose[1], goal[0] - pose[0]) - pose[2]
    err = math.atan2(math.sin(err), math.cos(err))
    if abs(err) > 0.35:
        return 0.0, math.copysign(max(0.4, min(1.2, 2.0 * abs(err))), err)
    return 0.2, 1.5 * err


class _TimeZero:
    """A clock that says 0: the simulation starts at time 0 whatever the wall clock says, so a run repeats
    exactly (from ``Clock()``'s few milliseconds since its creation, the people's walks and the scan
    timing shifted, and two runs with people of one seed differed 2.5× at 10 m)."""

    speed = 1.0

    def now(self) -> float:
        return 0.0


def run_sim(world: str, laps: int, cfg: SlamConfig, seed: int = 1, sim_overrides: dict | None = None,
            trace: bool = False, odom_lag: float = 0.05, odom_hold: bool = False):
    """Drive the tour ``laps`` times in the simulator, mapping as the daemon does. Per scan: stamp, truth, odometry, anchor."""
    from drivers.sim.lidar import SCAN_TIME
    from drivers.sim.simulation import Simulation
    from robotd.config import load_config
    from robotd.mapping.service import deskew, odom_at

    name = Path(world).parent.name if world.endswith(".toml") else world
    tour = TOURS.get(name)
    if tour is None:
        raise SystemExit(f"no waypoint tour for world {world!r}; known: {', '.join(TOURS)}")
    sc = {"world": world, "seed": seed, "camera": False, "people": False, "start": [*tour[0], 0.0]}
    sc.update(sim_overrides or {})
    conf = load_config(env={}, overrides={"sim": sc})
    sim = Simulation(conf, _TimeZero())  # (advanced by hand: its clock only gives the start)
    r = conf.robot
    lidar_pose = np.array([r.lidar_x, r.lidar_y, r.lidar_yaw], float)
    slam = Slam(cfg)
    odom_t: list[float] = []
    odom_p: list[tuple[float, float, float]] = []
    out = {"stamp": [], "truth": [], "odom": [], "anchor": [], "points": []}
    laps_info = []
    cpu = 0.0
    goal_i = 1
    lap = 0
    scan_t0 = sim.time
    dt = 0.05  # odometry at 20 Hz, as the sim base publishes it
    if trace:
        tracemalloc.start()
    t_wall = time.perf_counter()
    while lap < laps:
        truth_now = sim.pose().as_tuple()
        goal = tour[goal_i]
        if math.hypot(goal[0] - truth_now[0], goal[1] - truth_now[1]) < 0.08:
            goal_i = (goal_i + 1) % len(tour)
            if goal_i == 1:
                lap += 1
                mem = slam.memory_bytes()
                laps_info.append({"lap": lap, "sim_s": sim.time, "scans": len(out["stamp"]), "nodes": len(slam.node_local),
                                  "submaps": len(slam.submaps), "loops": slam.stats["loops"],
                                  "revisit_scans": slam.stats["revisit_scans"], "map_bytes": int(sum(mem.values())),
                                  "traced_bytes": mapper_traced_bytes() if trace else None,
                                  "rss_mb": rss_mb(), "mapper_cpu_s": cpu})
            continue
        # steer by the true pose: the route is the experiment, not the mapper's output
        sim.command(*_drive_command(truth_now, goal))
        sim.advance(dt)
        o = sim.odometry_message()
        odom_t.append(o.stamp)
        odom_p.append(o.pose.as_tuple())
        if sim.time < scan_t0 + SCAN_TIME - 1e-9:
            continue
        scan = sim.lidar.compute_scan(scan_t0)
        h = sim.history_array()
        truth = np.array([np.interp(scan_t0, h[:, 0], h[:, k]) for k in (1, 2)] + [np.interp(scan_t0, h[:, 0], np.unwrap(h[:, 3]))])
        ot, op = np.array(odom_t[-60:]), np.array(odom_p[-60:])
        # the odometry the daemon's mapper has when the scan reaches it, at the end of the revolution:
        # the ticks before that end (a house exploration in the daemon: the newest was 47 ms short of it)
        seen = ot <= scan_t0 + SCAN_TIME - odom_lag + 1e-9
        ot, op = ot[seen], op[seen]
        c0 = time.process_time()
        ahead = 0.0 if odom_hold else None  # (held: the newest odometry pose for beams past it, the baseline)
        pts = deskew(scan, lidar_pose, ot, op, ahead)
        odom = odom_at(scan.stamp, ot, op, ahead)
        if slam.stats["scans"] == 0:
            slam.cfg.max_range = min(slam.cfg.max_range, float(scan.range_max))
        res = slam.add_scan(scan.stamp, pts, odom, origin=lidar_pose[:2])
        cpu += time.process_time() - c0
        out["stamp"].append(scan.stamp)
        out["truth"].append(truth)
        out["odom"].append(odom)
        out["anchor"].append(res.anchor)
        out["points"].append(pts.astype(np.float32))
        scan_t0 += SCAN_TIME
    c0 = time.process_time()
    slam.optimize()
    cpu += time.process_time() - c0
    wall = time.perf_counter() - t_wall
    if trace:
        tracemalloc.stop()
    traj = np.array([slam.anchored_pose(a) for a in out["anchor"]])
    duration = out["stamp"][-1] - out["stamp"][0]
    perf = {"cpu_s": cpu, "wall_s": wall, "duration_s": duration, "rtf_cpu": duration / cpu,
            "rtf_wall_incl_sim": duration / wall, "peak_rss_mb": peak_rss_mb(), "collisions": sim.collisions,
            "odometry_noise": {k: getattr(conf.sim, k) for k in ("wheel_noise", "slip")}}
    return slam, out, traj, perf, laps_info, lidar_pose


def scores(t, ref, est) -> dict:
    return evaluation.evaluate(t, ref, est)


def write_trajectory(path: str, stamps: list[str], poses: np.ndarray) -> None:
    """``timestamp x y theta`` a line, the format slam_eval.py and --reference read."""
    with open(path, "w") as fh:
        for stamp, p in zip(stamps, poses):
            fh.write(f"{stamp} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}\n")


def print_scores(label: str | None, m: dict) -> None:
    """The relations and ATE table; under a ``label`` line (and indented) when one is given."""
    r1, r10, at = m["rel_1s"], m["rel_10m"], m["ate"]
    pad = "  "
    if label is not None:
        print(f"  {label}")
        pad = "    "
    print(f"{pad}{'metric':<18}{'trans (m)':>18}{'rot (deg)':>18}{'pairs':>8}")
    print(f"{pad}{'relations 1 s':<18}{r1['trans_mean_m']:>9.4f} ± {r1['trans_std_m']:.4f}{r1['rot_mean_deg']:>10.3f} ± {r1['rot_std_deg']:.3f}{r1['n']:>8}")
    print(f"{pad}{'relations 10 m':<18}{r10['trans_mean_m']:>9.4f} ± {r10['trans_std_m']:.4f}{r10['rot_mean_deg']:>10.3f} ± {r10['rot_std_deg']:.3f}{r10['n']:>8}")
    print(f"{pad}{'ATE (rigid)':<18}{at['rmse_m']:>9.4f} rmse      {at['heading_rmse_deg']:>8.3f} rmse")


def render_scans(poses: np.ndarray, points: list[np.ndarray], origin_xy: np.ndarray, resolution: float) -> ProbabilityGrid:
    g = ProbabilityGrid(resolution)
    for p, pts in zip(poses, points):
        g.insert_scan(transform_points(p, origin_xy[None])[0], transform_points(p, pts.astype(np.float64)))
    return g


def environment() -> dict[str, str]:
    """What the numbers were measured with: the same code gives different trajectories under other numpy /
    scipy / OpenCV versions (Freiburg s1 moved 9 mm in ATE between two environments), so a result keeps them."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "machine": platform.machine()}
    for pkg in ("numpy", "scipy", "opencv-contrib-python-headless"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    try:
        out["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parent,
                                       capture_output=True, text=True, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        out["commit"] = "unknown"
    return out


def set_field(cfg, assignment: str) -> None:
    """``--set KEY=VALUE`` on a config dataclass: ``loop.min_score=0.6`` reaches a nested one.

    The value is read as the field's type: a bool from true/false/1/0, a tuple (or a field that
    may be None) as a Python literal, e.g. ``seq_sigma=(0.02, 0.0087)``.
    """
    if "=" not in assignment:
        raise SystemExit(f"--set wants KEY=VALUE, got {assignment!r}")
    key, v = assignment.split("=", 1)
    *path, name = key.strip().split(".")
    obj = cfg
    for part in path:
        obj = getattr(obj, part, None)
        if obj is None:
            raise SystemExit(f"--set {key}: {type(cfg).__name__} has no {part!r}")
    if not hasattr(obj, name):
        raise SystemExit(f"--set {key}: {type(obj).__name__} has no field {name!r}")
    cur = getattr(obj, name)
    try:
        if isinstance(cur, bool):
            low = v.strip().lower()
            if low not in ("true", "false", "1", "0"):
                raise ValueError(v)
            new = low in ("true", "1")
        elif isinstance(cur, (int, float)):
            new = type(cur)(float(v))
        elif cur is None or isinstance(cur, tuple):
            new = ast.literal_eval(v)
        else:
            new = v
    except (ValueError, SyntaxError):
        raise SystemExit(f"--set {key}: {v!r} is not a {type(cur).__name__}") from None
    setattr(obj, name, new)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", nargs="?")
    ap.add_argument("--sim", metavar="WORLD", help="a simulator run in this world instead of a log")
    ap.add_argument("--laps", type=int, default=3, help="--sim: times round the tour")
    ap.add_argument("--seed", type=int, default=1, help="--sim: the simulator's seed (noise, wheel radii)")
    ap.add_argument("--wheel-noise", type=float, help="--sim: relative std of wheel speed noise (sim default 0.01)")
    ap.add_argument("--slip", type=float, help="--sim: wheel slip (sim default 0.005)")
    ap.add_argument("--odom-lag", type=float, default=0.05, metavar="S",
                    help="--sim: the mapper has odometry only up to this long before each scan's end, as in the "
                    "daemon (0: odometry through the whole revolution, as no robot has it)")
    ap.add_argument("--odom-hold", action="store_true",
                    help="--sim: hold the newest odometry pose for beams past it instead of carrying it on at its "
                    "speed (the mapper before 2026-12-24: the baseline)")
    ap.add_argument("--people", action="store_true",
                    help="--sim: the world's people walk (blind: through the robot, so the tour never waits on them)")
    ap.add_argument("--tracemalloc", action="store_true", help="--sim: also count Python-allocated bytes per lap (slower)")
    ap.add_argument("--reference")
    ap.add_argument("--trajectory")
    ap.add_argument("--map")
    ap.add_argument("--json")
    ap.add_argument("--fov", type=float, default=180.0, help="laser field of view (deg); CARMEN logs do not say")
    ap.add_argument("--max-range", type=float, default=25.0)
    ap.add_argument("--limit", type=int, help="only the first N scans")
    ap.add_argument("--no-consistency", action="store_true",
                    help="with --reference: skip the reference-free consistency score of both trajectories")
    ap.add_argument("--no-loops", action="store_true", help="front end only (for comparison)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a SlamConfig field")
    a = ap.parse_args(argv)
    if (a.log is None) == (a.sim is None):
        ap.error("give a LOG or --sim WORLD")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cfg = SlamConfig(max_range=a.max_range)
    for kv in a.set:
        set_field(cfg, kv)
    if a.no_loops:
        cfg.loop_every, cfg.loop_spacing = 10**9, 0.0
    if a.sim:
        return main_sim(a, cfg)
    slam, lasers, traj, perf = run(a.log, cfg, a.fov, a.max_range, a.limit)
    out = {"log": a.log, "scans": len(lasers), "stats": slam.stats, "perf": perf, "environment": environment()}
    print(f"{a.log}: {len(lasers)} scans, {slam.stats['nodes']} nodes, {len(slam.submaps)} submaps, "
          f"{slam.stats['loops']} loop edges ({slam.loop_closer.tried} searches), {slam.stats['optimisations']} optimisations, "
          f"{slam.stats['revisit_scans']} scans tracked on finished submaps")
    print(f"  real-time factor {perf['rtf_cpu']:.1f}x (cpu) / {perf['rtf_wall']:.1f}x (wall) "
          f"over {perf['duration_s']:.0f} s of log; peak RSS {perf['peak_rss_mb']:.0f} MB")
    print("  measured with " + ", ".join(f"{k} {v}" for k, v in out["environment"].items()))
    if a.trajectory:
        write_trajectory(a.trajectory, [rec.stamp_token for rec in lasers], traj)
    if a.reference:
        t_ref, ref = read_pose_file(a.reference)
        t_est = np.array([r.stamp for r in lasers])
        idx = evaluation.match_by_time(t_ref, t_est)
        ok = idx >= 0
        m = evaluation.evaluate(t_ref[ok], ref[ok], traj[idx[ok]])
        m["coverage"] = float(ok.mean())
        out["metrics"] = m
        print_scores(None, m)
        if not a.no_consistency:
            # the reference is another SLAM system's output: which of the two do the scans agree with?
            angles = {}
            pts = [scan_points(r, angles.setdefault(len(r.ranges), beam_angles(len(r.ranges), a.fov)), a.max_range)
                   for r in lasers]
            sel = np.nonzero(ok)[0]
            ce = evaluation.consistency([pts[k] for k in idx[sel]], traj[idx[sel]], t_ref[sel])
            cr = evaluation.consistency([pts[k] for k in idx[sel]], ref[sel], t_ref[sel])
            out["consistency"] = {"estimate": ce, "reference": cr}
            print(f"  {'consistency':<18}{'median (m)':>12}{'mean':>9}{'p90':>9}{'walls':>8}   scans >= 20 s apart, point to wall")
            for label, c in (("  estimate", ce), ("  reference", cr)):
                print(f"  {label:<18}{c['median_m']:>12.4f}{c['mean_m']:>9.4f}{c['p90_m']:>9.4f}{c['n']:>8}")
    if a.map:
        import cv2

        cv2.imwrite(a.map, grid_to_image(slam.render()))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return 0


def main_sim(a, cfg: SlamConfig) -> int:
    over = {k: v for k, v in (("wheel_noise", a.wheel_noise), ("slip", a.slip)) if v is not None}
    if a.people:
        over |= {"people": True, "people_yield": False}
    slam, run_out, traj, perf, laps, lidar_pose = run_sim(a.sim, a.laps, cfg, a.seed, over, a.tracemalloc, a.odom_lag,
                                                          a.odom_hold)
    t = np.array(run_out["stamp"])
    truth = np.array(run_out["truth"])
    odom = np.array(run_out["odom"])
    m_slam = scores(t, truth, traj)
    m_odom = scores(t, truth, odom)
    travelled = float(np.hypot(*np.diff(truth[:, :2], axis=0).T).sum())
    print(f"sim {a.sim} seed {a.seed}: {a.laps} laps, {len(t)} scans over {perf['duration_s']:.0f} s and {travelled:.1f} m, "
          f"{perf['collisions']} collisions; {slam.stats['nodes']} nodes, {len(slam.submaps)} submaps, "
          f"{slam.stats['loops']} loop edges, {slam.stats['optimisations']} optimisations, "
          f"{slam.stats['revisit_scans']} scans tracked on finished submaps")
    print(f"  mapper real-time factor {perf['rtf_cpu']:.1f}x (cpu, one thread; simulator excluded), "
          f"{perf['rtf_wall_incl_sim']:.1f}x (wall, simulator included); peak RSS {perf['peak_rss_mb']:.0f} MB")
    print_scores("SLAM", m_slam)
    print_scores("odometry alone", m_odom)
    print(f"  {'lap':>4}{'scans':>7}{'nodes':>7}{'submaps':>9}{'loops':>7}{'revisit':>9}{'map MB':>9}{'traced MB':>11}{'RSS MB':>8}{'cpu s':>8}")
    for li in laps:
        tr = "-" if li["traced_bytes"] is None else f"{li['traced_bytes'] / 1e6:.2f}"
        print(f"  {li['lap']:>4}{li['scans']:>7}{li['nodes']:>7}{li['submaps']:>9}{li['loops']:>7}{li['revisit_scans']:>9}"
              f"{li['map_bytes'] / 1e6:>9.2f}{tr:>11}{li['rss_mb']:>8.0f}{li['mapper_cpu_s']:>8.1f}")
    if a.trajectory:
        write_trajectory(a.trajectory, [f"{s:.3f}" for s in t], traj)
        write_trajectory(a.trajectory + ".truth", [f"{s:.3f}" for s in t], truth)
    if a.map:
        import cv2

        cv2.imwrite(a.map, grid_to_image(slam.render()))
        # the same scans placed by odometry alone, in the odometry frame (= the map frame at the start)
        stem = a.map[:-4] if a.map.endswith(".png") else a.map
        cv2.imwrite(stem + ".odom.png", grid_to_image(render_scans(odom, run_out["points"], lidar_pose[:2], cfg.resolution)))
    if a.json:
        Path(a.json).write_text(json.dumps({"sim": a.sim, "seed": a.seed, "laps": a.laps, "scans": len(t),
                                            "travelled_m": travelled, "stats": slam.stats, "perf": perf,
                                            "environment": environment(),
                                            "metrics": m_slam, "odometry_metrics": m_odom, "per_lap": laps}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
