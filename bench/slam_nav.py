#!/usr/bin/env python3
"""The mapper on what the daemon really feeds it: record a simulated house exploration, replay it offline.

    bench/slam_nav.py record OUT.npz [--seed S] [--episodes N] [--speed X]
    bench/slam_nav.py replay IN.npz [--odom-hold] [--set KEY=VALUE] [--trajectory PREFIX] [--json OUT]

``bench/slam.py --sim`` drives a fixed tour and hands the mapper scans and odometry in
lock-step. The daemon does not: its scans and odometry come from two driver loops, the
mapper takes the newest scan when it is free (skipping the rest), and the robot spins on
the spot to look round, stops for people and steps aside. ``record`` runs
``bench/nav.py``'s house world with ``--explore-first`` (``POST /api/explore`` in the
in-process daemon, walking people, then ``--episodes`` goals) and keeps, for every scan
the daemon's ``MappingService`` processed, the scan itself, the odometry it had at that
moment and the simulator's true pose at the scan's stamp. ``replay`` feeds exactly those
inputs to a fresh ``Slam`` (de-skewed as the service does) and scores the poses it
published scan by scan (``online``: what navigation drove on) and the optimised
trajectory at the end (``final``: the map) against the truth — relations 1 s / 10 m and
ATE, as bench/slam.py prints them — and counts the final map's *phantoms*: occupied cells
that no true wall or object explains (people the map kept). The same recording replays identically, so two
mapper settings are compared on the same inputs (``--odom-hold``: the newest odometry
pose held for beams after it, the mapper before 2026-12-24).

The recorder wraps two methods of the running daemon (``SimLidar.compute_scan`` for the
truth, ``MappingService._process`` for the inputs); nothing else changes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

from robotd import messages as m  # noqa: E402
from robotd.mapping import service  # noqa: E402
from robotd.mapping.evaluation import align_rigid  # noqa: E402
from robotd.mapping.se2 import interpolate  # noqa: E402
from robotd.mapping.slam import Slam, SlamConfig  # noqa: E402

PHANTOM_CLEAR = 0.15  # m: an occupied cell this far from every true surface is one the world does not explain
SCAN_FIELDS = ("stamp", "angle_min", "angle_increment", "range_min", "range_max", "time_increment", "scan_time")


def record(out: Path, seed: int, episodes: int, speed: float) -> int:
    import nav

    import drivers.sim.lidar as lidar

    truth: dict[float, list[float]] = {}
    compute_scan = lidar.SimLidar.compute_scan

    def recording_compute_scan(self, t0, history=None):
        hist = self.sim.history_array() if history is None else history
        truth[round(float(t0), 6)] = interpolate(t0, hist[:, 0], hist[:, 1:4]).tolist()
        return compute_scan(self, t0, hist)

    rec: list[tuple[m.Scan, np.ndarray, np.ndarray]] = []
    lidar_pose: list[np.ndarray] = []
    process = service.MappingService._process

    def recording_process(self, scan, odom_t, odom_p):
        lidar_pose[:] = [np.asarray(self.lidar_pose, float)]
        k = max(0, int(np.searchsorted(odom_t, scan.stamp)) - 10)  # the odometry de-skewing can reach
        rec.append((scan, np.array(odom_t[k:]), np.array(odom_p[k:])))
        return process(self, scan, odom_t, odom_p)

    lidar.SimLidar.compute_scan = recording_compute_scan
    service.MappingService._process = recording_process
    try:
        _, exploration = nav.run_world("house", episodes, seed, speed, people=True, explore_first=True)
    finally:
        lidar.SimLidar.compute_scan = compute_scan
        service.MappingService._process = process
    keep = [(s, t, p) for s, t, p in rec if round(float(s.stamp), 6) in truth]
    n_odom = np.array([len(t) for _, t, _ in keep])
    np.savez_compressed(
        out,
        ranges=np.stack([s.ranges for s, _, _ in keep]).astype(np.float32),
        **{f: np.array([getattr(s, f) for s, _, _ in keep], float) for f in SCAN_FIELDS},
        odom_t=np.concatenate([t for _, t, _ in keep]), odom_p=np.concatenate([p for _, _, p in keep]),
        odom_n=n_odom, lidar_pose=lidar_pose[0], truth=np.array([truth[round(float(s.stamp), 6)] for s, _, _ in keep]),
        meta=json.dumps({"world": "house", "seed": seed, "episodes": episodes, "speed": speed, "exploration": exploration}),
    )
    print(f"recorded {len(keep)} scans ({len(rec) - len(keep)} without a truth) to {out}; exploration: {json.dumps(exploration)}")
    return 0


def replay(path: Path, cfg: SlamConfig, hold: bool) -> dict:
    import slam as bench_slam

    ahead = 0.0 if hold else None  # (None: the service's own ODOM_EXTRAPOLATE_S)
    d = np.load(path)
    lidar_pose = d["lidar_pose"]  # base_link → laser, as the daemon had it
    ends = np.cumsum(d["odom_n"])
    slam = Slam(cfg)
    online, anchors, short = [], [], []
    for i in range(len(d["stamp"])):
        scan = m.Scan(ranges=d["ranges"][i], frame_id="laser", **{f: float(d[f][i]) for f in SCAN_FIELDS})
        ot, op = d["odom_t"][ends[i] - d["odom_n"][i]:ends[i]], d["odom_p"][ends[i] - d["odom_n"][i]:ends[i]]
        # how far the newest odometry the mapper had fell short of the scan's last beam
        last_beam = scan.stamp + max(0.0, scan.time_increment) * (len(scan.ranges) - 1)
        short.append(last_beam - ot[-1])
        pts = service.deskew(scan, lidar_pose, ot, op, ahead)
        odom = service.odom_at(scan.stamp, ot, op, ahead)
        if slam.stats["scans"] == 0:
            slam.cfg.max_range = min(25.0, float(scan.range_max))
        res = slam.add_scan(scan.stamp, pts, odom, origin=lidar_pose[:2])
        online.append(res.pose.copy())
        anchors.append(res.anchor)
    slam.optimize()
    final = np.array([slam.anchored_pose(a) for a in anchors])
    t, truth = d["stamp"], d["truth"]
    meta = json.loads(str(d["meta"]))
    gaps = np.diff(t)
    out = {"recording": str(path), "meta": meta, "scans": len(t), "odom_hold": hold,
           "odometry_short_of_last_beam_ms": {"median": round(float(np.median(short)) * 1e3, 1),
                                              "p90": round(float(np.percentile(short, 90)) * 1e3, 1)},
           "scans_skipped_gaps": int((gaps > 1.5 * np.median(gaps)).sum()),
           "online": bench_slam.scores(t, truth, np.array(online)), "final": bench_slam.scores(t, truth, final),
           "nodes": slam.stats["nodes"], "loops": slam.stats["loops"],
           "map": map_phantoms(slam.render(), final, truth, world) if (world := recorded_world(meta)) else None,
           "trajectories": {"stamp": t, "truth": truth, "online": np.array(online), "final": final}}
    return out


def recorded_world(meta: dict) -> str | None:
    """The simulator world a recording was made in (None: not made by ``record``, e.g. a synthetic one)."""
    return meta.get("world") or ("house" if "exploration" in meta else None)


def map_phantoms(grid, final: np.ndarray, truth: np.ndarray, world: str, clear: float = PHANTOM_CLEAR) -> dict:
    """The map's occupied cells (ROS ≥ 65 %) that no wall or object of the true world explains.

    The map is placed on the world by the rigid alignment of the optimised trajectory
    onto the truth (as the ATE is); a cell whose centre is farther than ``clear`` from every
    wall and object is a phantom: in a house with walking people, mostly where a person
    was when the scans that are nodes saw them (what navigation then plans round). An
    object the bench moved during the goals counts at its new place: compare recordings
    made without goals (``--episodes 0``, the default).
    """
    from drivers.sim.world import load_world

    w = load_world(world)
    R, tt = align_rigid(final[:, :2], truth[:, :2])
    occ = grid.to_ros() >= 65
    rows, cols = np.nonzero(occ)
    ox, oy = grid.origin_xy
    xy = np.stack([ox + (cols + 0.5) * grid.resolution, oy + (rows + 0.5) * grid.resolution], axis=1) @ R.T + tt
    phantom = np.array([w.touches_fixed(float(x), float(y), clear) is None for x, y in xy], bool)
    return {"occupied_cells": int(occ.sum()), "phantom_cells": int(phantom.sum()), "phantom_clear_m": clear,
            "phantom_xy": np.round(xy[phantom], 2).tolist()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    rp = sub.add_parser("record", help="a house exploration in the simulated daemon, every mapper input kept")
    rp.add_argument("out", type=Path)
    rp.add_argument("--seed", type=int, default=4)
    rp.add_argument("--episodes", type=int, default=0, help="goals after the exploration (bench/nav.py's)")
    rp.add_argument("--speed", type=float, default=2.0, help="sim clock speed (× real time)")
    pp = sub.add_parser("replay", help="the mapper on a recording, scored against its truth")
    pp.add_argument("recording", type=Path)
    pp.add_argument("--odom-hold", action="store_true",
                    help="hold the newest odometry pose for beams after it (the mapper before 2026-12-24)")
    pp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a SlamConfig field")
    pp.add_argument("--trajectory", metavar="PREFIX",
                    help="write PREFIX.online.txt, PREFIX.final.txt and PREFIX.truth.txt (timestamp x y theta a line)")
    pp.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.cmd == "record":
        return record(a.out, a.seed, a.episodes, a.speed)
    import slam as bench_slam

    if not a.recording.exists():
        raise SystemExit(f"{a.recording}: no such recording (make one with: bench/slam_nav.py record {a.recording})")
    cfg = SlamConfig()
    for s in a.set:
        bench_slam.set_field(cfg, s)
    out = replay(a.recording, cfg, a.odom_hold)
    print(f"{out['scans']} scans of {a.recording} ({json.dumps(out['meta'].get('exploration') or {})[:120]}…); "
          f"odometry short of each scan's last beam: median {out['odometry_short_of_last_beam_ms']['median']} ms, "
          f"p90 {out['odometry_short_of_last_beam_ms']['p90']} ms; {out['nodes']} nodes, {out['loops']} loop edges")
    bench_slam.print_scores("online (the pose published at each scan)", out["online"])
    bench_slam.print_scores("final (the optimised trajectory)", out["final"])
    mp = out["map"]
    if mp is not None:
        print(f"map: {mp['occupied_cells']} occupied cells, {mp['phantom_cells']} of them farther than "
              f"{mp['phantom_clear_m']} m from every true wall and object")
    tr = out.pop("trajectories")
    if a.trajectory:
        stamps = [f"{v:.6f}" for v in tr["stamp"]]
        for key in ("online", "final", "truth"):
            bench_slam.write_trajectory(f"{a.trajectory}.{key}.txt", stamps, tr[key])
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
