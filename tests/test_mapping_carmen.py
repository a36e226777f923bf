"""The CARMEN reader and bench/slam.py end to end on a small generated log (no real data needed)."""

from __future__ import annotations

import gzip
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from robotd.mapping import synthetic as syn
from robotd.mapping.carmen import CarmenError, beam_angles, read_log, scan_points
from robotd.mapping.slam import SlamConfig

ROOT = Path(__file__).resolve().parents[1]


def _write_log(path: Path, n_scans: int = 3, beams: int = 5, gz: bool = False) -> None:
    lines = ["# CARMEN Logfile", "PARAM robot_frontlaser_offset 0.0 nohost 0.0"]
    for k in range(n_scans):
        t = 10.0 + 0.5 * k
        lines.append(f"ODOM {0.1 * k} 0.0 0.0 0.2 0.0 0.0 {t - 0.1:.3f} host {t - 0.1:.3f}")
        rng = " ".join(f"{1.0 + 0.1 * i:.2f}" for i in range(beams))
        lines.append(f"FLASER {beams} {rng} 9 9 9 {0.1 * k} 0.0 {0.01 * k} {t:.3f} host {t:.3f}")
        lines.append("NEFF 30.0")
    text = "\n".join(lines) + "\n"
    if gz:
        with gzip.open(path, "wt") as fh:
            fh.write(text)
    else:
        path.write_text(text)


@pytest.mark.parametrize("gz", [False, True])
def test_reads_flaser_and_odom_records(tmp_path, gz):
    p = tmp_path / ("x.log.gz" if gz else "x.log")
    _write_log(p, gz=gz)
    log = read_log(p)
    assert len(log.lasers) == 3 and len(log.odom) == 3
    rec = log.lasers[2]
    assert rec.stamp == pytest.approx(11.0) and rec.stamp_token == "11.000"
    assert rec.ranges.tolist() == pytest.approx([1.0, 1.1, 1.2, 1.3, 1.4])
    assert rec.odom.tolist() == pytest.approx([0.2, 0.0, 0.02])
    assert log.duration == pytest.approx(1.0)


def test_first_beam_points_right_last_left():
    a = beam_angles(181, 180.0)
    assert a[0] == pytest.approx(-math.pi / 2) and a[-1] == pytest.approx(math.pi / 2) and a[90] == pytest.approx(0.0)


def test_max_range_readings_are_dropped(tmp_path):
    p = tmp_path / "x.log"
    _write_log(p)
    rec = read_log(p).lasers[0]
    rec.ranges[:] = [1.0, 81.83, 2.0, 0.0, 81.83]
    pts = scan_points(rec, beam_angles(5), max_range=80.0)
    assert len(pts) == 2


def test_malformed_lines_name_the_line(tmp_path):
    p = tmp_path / "bad.log"
    p.write_text("FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 5.0 host 5.0\nFLASER 4 1.0 2.0\n")
    with pytest.raises(CarmenError, match="bad.log:2"):
        read_log(p)
    p.write_text("FLASER 2 1.0 abc 0 0 0 0 0 0 5.0 host 5.0\n")
    with pytest.raises(CarmenError, match="non-numeric"):
        read_log(p)


def _synthetic_carmen(path: Path, ref_path: Path) -> None:
    """A drifting-odometry log of the synthetic loop world, 181 beams over 180°, and its reference."""
    world = syn.loop_world()
    rng = np.random.default_rng(4)
    truth = syn.drive_loop(laps=1.1, step=0.15)
    odom = syn.drifting_odometry(truth, rng, heading_bias=0.03)
    ang = beam_angles(181)
    with open(path, "w") as fh, open(ref_path, "w") as rf:
        for k, (t, o) in enumerate(zip(truth, odom)):
            r = syn.raycast(world, t, ang, 8.0, rng, 0.01)
            r[r == 0] = 8.1  # "no return"
            ts = f"{100 + 0.4 * k:.3f}"
            fh.write(f"FLASER 181 {' '.join(f'{v:.3f}' for v in r)} {o[0]:.5f} {o[1]:.5f} {o[2]:.5f} "
                     f"{o[0]:.5f} {o[1]:.5f} {o[2]:.5f} {ts} synth {ts}\n")
            rf.write(f"{ts} {t[0]:.6f} {t[1]:.6f} {t[2]:.6f}\n")


@pytest.mark.slow
def test_bench_maps_a_generated_log_better_than_its_odometry(tmp_path):
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import slam as bench_slam
    finally:
        sys.path.pop(0)
    log, ref = tmp_path / "synth.log", tmp_path / "synth.ref.txt"
    _synthetic_carmen(log, ref)
    traj, png, js = tmp_path / "traj.txt", tmp_path / "map.png", tmp_path / "out.json"
    rc = bench_slam.main([str(log), "--reference", str(ref), "--trajectory", str(traj), "--map", str(png),
                          "--json", str(js), "--max-range", "8.0"])
    assert rc == 0
    out = json.loads(js.read_text())
    lines = traj.read_text().split()
    # one pose per scan, with the log's own timestamp tokens
    assert len(lines) == 4 * len(ref.read_text().splitlines())
    assert lines[0] == "100.000"
    import cv2

    img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert img is not None and set(np.unique(img)) <= {0, 205, 254}
    m = out["metrics"]
    assert out["perf"]["rtf_cpu"] > 0 and out["perf"]["peak_rss_mb"] > 0
    # a result keeps what it was measured with (other library versions give other trajectories)
    env = out["environment"]
    assert env["numpy"] == np.__version__ and env["python"] and env["commit"]
    # the odometry alone, scored the same way
    from robotd.mapping import evaluation

    rl = read_log(log)
    t_ref = np.array([r.stamp for r in rl.lasers])
    refp = np.loadtxt(ref)[:, 1:]
    od = np.array([r.odom for r in rl.lasers])
    base = evaluation.evaluate(t_ref, refp, od)
    assert m["ate"]["rmse_m"] < 0.1 < base["ate"]["rmse_m"]
    assert m["rel_10m"]["trans_mean_m"] < 0.3 * base["rel_10m"]["trans_mean_m"]


def test_bench_set_reads_each_field_as_its_type_and_names_what_is_wrong():
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import slam as bench_slam
    finally:
        sys.path.pop(0)
    cfg = SlamConfig()
    for kv in ("revisit=False", "loop.min_score=0.6", "scans_per_submap=40", "seq_sigma=(0.01, 0.004)"):
        bench_slam.set_field(cfg, kv)
    assert cfg.revisit is False and cfg.loop.min_score == 0.6 and cfg.scans_per_submap == 40
    assert cfg.seq_sigma == (0.01, 0.004)
    for bad, says in (("revisit=maybe", "not a bool"), ("loop.nope=1", "no field 'nope'"), ("nope.x=1", "no 'nope'"),
                      ("resolution", "KEY=VALUE")):
        with pytest.raises(SystemExit, match=says):
            bench_slam.set_field(cfg, bad)
