"""The mapper on a real log: a prefix of the Intel Research Lab log with honestly perturbed odometry."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import SHARED, shared_data
from robotd.mapping import evaluation
from robotd.mapping.slam import SlamConfig

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.realdata, pytest.mark.slow]


def test_intel_prefix_beats_its_perturbed_odometry(tmp_path):
    src = shared_data("carmen", "intel-corrected.log.gz")
    tool = SHARED / "tools" / "perturb_log.py"
    if not tool.exists():
        pytest.skip(f"{tool} is absent")
    out = tmp_path / "intel.s1.log"
    subprocess.run([sys.executable, str(tool), str(src), str(out), "--seed", "1"], check=True, capture_output=True)
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import slam as bench_slam
    finally:
        sys.path.pop(0)
    n = 200
    _, lasers, traj, perf = bench_slam.run(str(out), SlamConfig(), 180.0, 25.0, limit=n)
    ref = np.loadtxt(str(out) + ".ref.txt")[:n]
    odom = np.array([r.odom for r in lasers])
    t = ref[:, 0]
    est_m = evaluation.evaluate(t, ref[:, 1:], traj)
    odo_m = evaluation.evaluate(t, ref[:, 1:], odom)
    # locally and over 10 m the map-matched trajectory is far better than the wheels
    assert est_m["rel_1s"]["rot_mean_deg"] < 0.5 * odo_m["rel_1s"]["rot_mean_deg"]
    assert est_m["rel_10m"]["trans_mean_m"] < 0.5 * odo_m["rel_10m"]["trans_mean_m"]
    assert est_m["rel_10m"]["trans_mean_m"] < 0.2
    assert est_m["rel_1s"]["trans_mean_m"] < 0.04
