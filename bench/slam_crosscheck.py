#!/usr/bin/env python3
"""Which trajectory do the scans themselves bear out? A cross-check of SLAM output and its reference.

    bench/slam_crosscheck.py LOG REF EST [EST ...] [--fov DEG] [--max-range M] [--json OUT]

LOG: the CARMEN log the trajectories were made from (plain or .gz); REF and each
EST: ``timestamp x y theta`` per line, one per FLASER record in log order (as
``bench/slam.py --trajectory`` and ``perturb_log.py``'s ``.ref.txt`` write them).

A corrected log's poses are another SLAM system's output, so an error
"against the reference" is partly the reference's own. For pairs of scans,
this aligns the two scans directly (``evaluation.align_scans``: point-to-line
ICP, no code shared with the mapper) from each trajectory's relative pose;
where every start converges to the same answer, with enough overlap and
well-conditioned (not a bare corridor), that answer is the scans' own, and
each trajectory's relative pose is scored against it. Two sets of pairs:
consecutive scans 1 s apart (the relations' local set), and scans taken at
nearly the same place 8–12 m of travel apart (like the 10 m relations) or any
distance ≥ 8 m apart (revisits: where loop closure shows). The yardstick has noise of its own (~1 cm, a few tenths of a degree on
real scans): it says which trajectory is further off and by how much at
least, not how far either is from the truth — and that no estimate can score
much below the reference's own deviation when it is scored against that
reference.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from robotd.mapping import evaluation  # noqa: E402
from robotd.mapping.carmen import beam_angles, read_log, scan_points  # noqa: E402
from slam import read_pose_file  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log")
    ap.add_argument("reference")
    ap.add_argument("estimates", nargs="+")
    ap.add_argument("--fov", type=float, default=180.0, help="laser field of view, degrees (default 180)")
    ap.add_argument("--max-range", type=float, default=25.0, help="returns beyond this are dropped (m)")
    ap.add_argument("--json")
    a = ap.parse_args(argv)

    log = read_log(a.log)
    angles: dict[int, np.ndarray] = {}
    points = []
    for rec in log.lasers:
        n = len(rec.ranges)
        angles.setdefault(n, beam_angles(n, a.fov))
        points.append(scan_points(rec, angles[n], a.max_range))
    t, ref = read_pose_file(a.reference)
    trajs = {"reference": ref}
    for path in a.estimates:
        te, est = read_pose_file(path)
        if len(est) != len(ref) or not np.allclose(te, t, atol=1e-3):
            print(f"{path}: {len(est)} poses, the reference has {len(ref)}: both must hold one pose per scan, "
                  f"at the log's timestamps", file=sys.stderr)
            return 2
        trajs[path] = est
    if len(ref) != len(points):
        print(f"{a.reference}: {len(ref)} poses for {len(points)} scans in {a.log}", file=sys.stderr)
        return 2

    sets = {"1 s": evaluation.pairs_by_time(t, 1.0),
            "revisits 8-12 m apart": evaluation.overlapping_pairs(ref, 8.0, 12.0),
            "revisits >= 8 m apart": evaluation.overlapping_pairs(ref, 8.0, np.inf)}
    out = {"log": a.log, "sets": {}}
    for name, (i, j) in sets.items():
        res = evaluation.direct_check(points, trajs, i, j)
        out["sets"][name] = res
        print(f"{name}: {res['checked']} of {res['pairs']} pairs checkable")
        if not res["checked"]:
            continue
        print(f"  {'trajectory':<40} {'off (m), mean':>14} {'median':>8} {'off (deg)':>10} {'closest':>8}")
        for k in trajs:
            r = res[k]
            print(f"  {k[-40:]:<40} {r['trans_mean_m']:14.4f} {r['trans_median_m']:8.4f} {r['rot_mean_deg']:10.3f} {r['closest_share']:8.0%}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
