#!/usr/bin/env python3
"""Run the mapper offline on a CARMEN log as fast as it goes; score it against a reference.

    bench/slam.py LOG [--reference REF] [--trajectory FILE] [--map FILE.png] [--json OUT]

LOG: a CARMEN log (plain or .gz): FLASER records give the scans and, in their
odom fields, the odometry. REF: ``timestamp x y theta`` per line (e.g.
perturb_log.py's OUT.ref.txt). Prints the relative-pose error (pairs 1 s and
10 m of travel apart, Kümmerle et al. 2009) and the ATE after rigid
alignment, the real-time factor (log duration / processing time, one
thread) and the peak RSS.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robotd.mapping import evaluation  # noqa: E402
from robotd.mapping.carmen import beam_angles, read_log, scan_points  # noqa: E402
from robotd.mapping.map_files import grid_to_image  # noqa: E402
from robotd.mapping.se2 import between, compose  # noqa: E402
from robotd.mapping.slam import Slam, SlamConfig  # noqa: E402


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


def run(log_path: str, cfg: SlamConfig, fov_deg: float, max_range: float, limit: int | None = None):
    log = read_log(log_path)
    lasers = log.lasers[:limit] if limit else log.lasers
    slam = Slam(cfg)
    angles: dict[int, np.ndarray] = {}
    steps = []  # (last node id, local pose) per scan
    rss0 = peak_rss_mb()
    t0 = time.process_time()
    w0 = time.perf_counter()
    for rec in lasers:
        n = len(rec.ranges)
        if n not in angles:
            angles[n] = beam_angles(n, fov_deg)
        pts = scan_points(rec, angles[n], max_range)
        res = slam.add_scan(rec.stamp, pts, rec.odom)
        steps.append((len(slam.node_local) - 1, res.local))
    slam.optimize()
    cpu = time.process_time() - t0
    wall = time.perf_counter() - w0
    nodes = slam.graph.poses
    traj = np.array([compose(nodes[k], between(slam.node_local[k], loc)) for k, loc in steps])
    duration = lasers[-1].stamp - lasers[0].stamp
    return slam, lasers, traj, {"cpu_s": cpu, "wall_s": wall, "duration_s": duration,
                                "rtf_cpu": duration / cpu, "rtf_wall": duration / wall,
                                "peak_rss_mb": peak_rss_mb(), "rss_before_mb": rss0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log")
    ap.add_argument("--reference")
    ap.add_argument("--trajectory")
    ap.add_argument("--map")
    ap.add_argument("--json")
    ap.add_argument("--fov", type=float, default=180.0, help="laser field of view (deg); CARMEN logs do not say")
    ap.add_argument("--max-range", type=float, default=25.0)
    ap.add_argument("--limit", type=int, help="only the first N scans")
    ap.add_argument("--no-loops", action="store_true", help="front end only (for comparison)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a SlamConfig field")
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cfg = SlamConfig(max_range=a.max_range)
    for kv in a.set:
        k, v = kv.split("=", 1)
        cur = getattr(cfg, k)
        setattr(cfg, k, type(cur)(float(v)) if isinstance(cur, (int, float)) else v)
    if a.no_loops:
        cfg.loop_every = 10**9
    slam, lasers, traj, perf = run(a.log, cfg, a.fov, a.max_range, a.limit)
    out = {"log": a.log, "scans": len(lasers), "stats": slam.stats, "perf": perf}
    print(f"{a.log}: {len(lasers)} scans, {slam.stats['nodes']} nodes, {len(slam.submaps)} submaps, "
          f"{slam.stats['loops']} loop edges ({slam.loop_closer.tried} searches), {slam.stats['optimisations']} optimisations")
    print(f"  real-time factor {perf['rtf_cpu']:.1f}x (cpu) / {perf['rtf_wall']:.1f}x (wall) "
          f"over {perf['duration_s']:.0f} s of log; peak RSS {perf['peak_rss_mb']:.0f} MB")
    if a.trajectory:
        with open(a.trajectory, "w") as fh:
            for rec, p in zip(lasers, traj):
                fh.write(f"{rec.stamp_token} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}\n")
    if a.reference:
        t_ref, ref = read_pose_file(a.reference)
        t_est = np.array([r.stamp for r in lasers])
        idx = evaluation.match_by_time(t_ref, t_est)
        ok = idx >= 0
        m = evaluation.evaluate(t_ref[ok], ref[ok], traj[idx[ok]])
        m["coverage"] = float(ok.mean())
        out["metrics"] = m
        r1, r10, at = m["rel_1s"], m["rel_10m"], m["ate"]
        print(f"  {'metric':<18}{'trans (m)':>18}{'rot (deg)':>18}{'pairs':>8}")
        print(f"  {'relations 1 s':<18}{r1['trans_mean_m']:>9.4f} ± {r1['trans_std_m']:.4f}{r1['rot_mean_deg']:>10.3f} ± {r1['rot_std_deg']:.3f}{r1['n']:>8}")
        print(f"  {'relations 10 m':<18}{r10['trans_mean_m']:>9.4f} ± {r10['trans_std_m']:.4f}{r10['rot_mean_deg']:>10.3f} ± {r10['rot_std_deg']:.3f}{r10['n']:>8}")
        print(f"  {'ATE (rigid)':<18}{at['rmse_m']:>9.4f} rmse      {at['heading_rmse_deg']:>8.3f} rmse")
    if a.map:
        import cv2

        cv2.imwrite(a.map, grid_to_image(slam.render()))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
