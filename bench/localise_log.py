"""Localisation on a saved map, on a real log: how well the tracker holds the robot on the map.

    .venv/bin/python -P bench/localise_log.py LOG --reference REF ["" "prior_sigma0=0,search_cost_trans=0" …] [--json OUT]

The saved map is the log's own scans placed at the reference poses (the corrected
log's trajectory), written as a ROS occupancy grid and read back as the daemon reads
a map file (``grid_from_occupancy``). The log's odometry — use a log with honest,
drifting odometry (``../shared/tools/perturb_log.py``; ``../shared/data/README.md``)
— then drives ``robotd.mapping.localization.Localizer.track`` from the first
reference pose, scan by scan, as the mapping service does in localisation mode
(relocalising when it declares itself lost). Each positional argument is a set of
``LocalizerConfig`` overrides ("" = the defaults), run on the same map and scans
one after the other. Prints per setting the position error against the reference
(mean, p95, max; the map is in the reference's frame, so no alignment), the
heading error, the scans declared lost, relocalisations (and how many of them landed > 1 m from
the reference: wrong), the global matches refused because a look-alike elsewhere scored
nearly as well (twin), the tracking's real-time factor
(log duration / tracking CPU time, one thread) and the CPU seconds the global relocalisations took.

``--kidnap N``: instead of tracking, a global relocalisation from each of N scans spread evenly
over the log, as for a robot switched on or carried somewhere unknown: per setting, how many
land within 0.3 m / 5° of the reference (right), land elsewhere (wrong: it would drive on a false
belief), or are refused (no confident match, or a look-alike place elsewhere: it stays lost and
says so), and the CPU seconds per try (median, max).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from robotd.mapping import evaluation  # noqa: E402
from robotd.mapping.carmen import beam_angles, read_log, scan_points  # noqa: E402
from robotd.mapping.localization import Localizer, LocalizerConfig, grid_from_occupancy  # noqa: E402
from robotd.mapping.se2 import between, compose, wrap  # noqa: E402
from slam import read_pose_file, render_scans, set_field  # noqa: E402


def parse_setting(text: str) -> LocalizerConfig:
    cfg = LocalizerConfig()
    for kv in (p for p in text.split(",") if p):
        set_field(cfg, kv)
    return cfg


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log")
    ap.add_argument("settings", nargs="*", default=[""])
    ap.add_argument("--reference", required=True)
    ap.add_argument("--fov", type=float, default=180.0, help="laser field of view (deg); CARMEN logs do not say")
    ap.add_argument("--max-range", type=float, default=25.0)
    ap.add_argument("--resolution", type=float, default=0.05)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--kidnap", type=int, default=0, metavar="N", help="global relocalisation from N scans instead of tracking")
    a = ap.parse_intermixed_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    log = read_log(a.log)
    t_ref, ref = read_pose_file(a.reference)
    idx = evaluation.match_by_time(t_ref, np.array([r.stamp for r in log.lasers]))
    lasers = [r for r, i in zip(log.lasers, idx) if i >= 0]
    truth = ref[idx[idx >= 0]]
    angles: dict[int, np.ndarray] = {}
    pts = []
    for rec in lasers:
        n = len(rec.ranges)
        angles.setdefault(n, beam_angles(n, a.fov))
        pts.append(scan_points(rec, angles[n], a.max_range))
    g = render_scans(truth, pts, np.zeros(2), a.resolution)
    occ = g.to_ros()
    grid = grid_from_occupancy(occ, a.resolution, g.origin_xy)
    duration = lasers[-1].stamp - lasers[0].stamp
    print(f"{a.log}: {len(lasers)} scans with a reference pose, {duration:.0f} s; map {occ.shape[1]}×{occ.shape[0]} cells "
          f"at {a.resolution} m from the reference poses")
    if a.kidnap:
        return kidnap(a, grid, lasers, pts, truth)
    print(f"{'setting':<44}{'mean m':>8}{'p95 m':>8}{'max m':>8}{'head p95°':>10}{'lost':>6}{'reloc':>6}{'wrong':>6}{'twin':>6}{'RTF':>8}{'reloc s':>9}")
    rows = []
    for text in a.settings:
        loc = Localizer(grid, parse_setting(text))
        pose = truth[0].copy()
        loc.pose = pose
        err, herr, lost, wrong = [0.0], [0.0], 0, 0
        t_track = t_reloc = 0.0
        for k in range(1, len(lasers)):
            pred = compose(pose, between(np.asarray(lasers[k - 1].odom, float), np.asarray(lasers[k].odom, float)))
            t0 = time.process_time()
            pose, _ = loc.track(pts[k], pred)
            t_track += time.process_time() - t0
            if loc.state == "lost":
                lost += 1
                t0 = time.process_time()
                found = loc.relocalise(pts[k])
                t_reloc += time.process_time() - t0
                if found is not None:
                    pose = found
                    wrong += math.hypot(pose[0] - truth[k, 0], pose[1] - truth[k, 1]) > 1.0
            err.append(math.hypot(pose[0] - truth[k, 0], pose[1] - truth[k, 1]))
            herr.append(abs(math.degrees(wrap(pose[2] - truth[k, 2]))))
        e = np.array(err)
        row = {"setting": text or "defaults", "mean_m": float(e.mean()), "p95_m": float(np.percentile(e, 95)),
               "max_m": float(e.max()), "heading_p95_deg": float(np.percentile(herr, 95)), "lost_scans": lost,
               "relocalisations": loc.relocalisations, "wrong_relocalisations": wrong,
               "refused_twin": loc.ambiguous, "track_rtf_cpu": duration / t_track, "relocalise_cpu_s": t_reloc}
        rows.append(row)
        print(f"{row['setting']:<44}{row['mean_m']:>8.3f}{row['p95_m']:>8.3f}{row['max_m']:>8.3f}{row['heading_p95_deg']:>10.2f}"
              f"{lost:>6}{loc.relocalisations:>6}{wrong:>6}{loc.ambiguous:>6}{row['track_rtf_cpu']:>7.0f}×{t_reloc:>9.1f}")
    if a.json:
        a.json.write_text(json.dumps({"log": a.log, "reference": a.reference, "scans": len(lasers), "rows": rows}, indent=2))
    return 0


def kidnap(a, grid, lasers, pts, truth) -> int:
    """Global relocalisation from N scans spread over the log, per setting."""
    picks = np.linspace(0, len(lasers) - 1, a.kidnap + 2)[1:-1].astype(int)
    print(f"{'setting':<44}{'right':>7}{'wrong':>7}{'refused':>9}{'cpu s p50':>11}{'max':>7}")
    rows = []
    for text in a.settings:
        loc = Localizer(grid, parse_setting(text))
        right = wrong = refused = 0
        secs, tries = [], []
        for k in picks:
            t0 = time.process_time()
            found = loc.relocalise(pts[k])
            secs.append(time.process_time() - t0)
            off = None if found is None else math.hypot(found[0] - truth[k, 0], found[1] - truth[k, 1])
            if found is None:
                refused += 1
                outcome = "refused"
            elif off <= 0.3 and abs(math.degrees(wrap(found[2] - truth[k, 2]))) <= 5.0:
                right += 1
                outcome = "right"
            else:
                wrong += 1
                outcome = "wrong"
            tries.append({"scan": int(k), "outcome": outcome, "error_m": off, "cpu_s": secs[-1]})
        row = {"setting": text or "defaults", "right": right, "wrong": wrong, "refused": refused,
               "cpu_s_p50": float(np.median(secs)), "cpu_s_max": float(np.max(secs)), "tries": tries}
        rows.append(row)
        print(f"{row['setting']:<44}{right:>7}{wrong:>7}{refused:>9}{row['cpu_s_p50']:>11.1f}{row['cpu_s_max']:>7.1f}", flush=True)
    if a.json:
        a.json.write_text(json.dumps({"log": a.log, "reference": a.reference, "kidnap": a.kidnap, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
