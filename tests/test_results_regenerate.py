"""The arm tables of docs/results.md regenerate (issue #26 point 4): one row per table, rerun at seed 0 by the
command `confsm compare` runs, gives the committed per-seed figures of that row (the runs are deterministic)."""

import subprocess
import sys
from pathlib import Path

import pytest

from confsm.run.folder import read_metrics

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / "configs/experiments"

# Seed 0 of runs/compare_arm7 and runs/compare_arm10 (docs/results.md): (workspace_reach_error,
# workspace_reach_error_noise_free) at 300, 600 and 2,000 samples.
ROWS = {
    "arm7 table, arm7_confsm_goal": (
        EXP / "arm7_confsm_goal.yaml",
        [],
        {
            300: (0.01333892467702634, 0.004364777661145744),
            600: (0.011852530052536316, 0.0026929880397178474),
            2000: (0.012130108003502336, 0.0031300122631830376),
        },
    ),
    "ablation table, arm7_confsm_goal_passive": (
        EXP / "arm7_confsm_goal_passive.yaml",
        [],
        {
            300: (0.012558269322367945, 0.003907713960992542),
            600: (0.012078598141333345, 0.002631823807515917),
            2000: (0.011676021920785035, 0.002572418042546418),
        },
    ),
    "arm10 table, goal_babbling": (
        EXP / "arm10_passive.yaml",
        ["tasks.reach.exploration.mode=goal_babbling"],
        {
            300: (0.052240652751991794, 0.052240652751991794),
            600: (0.03930990576928722, 0.03930990576928722),
            2000: (0.030585062645688096, 0.030585062645688096),
        },
    ),
}


@pytest.mark.slow  # a whole run of 2,000 samples and 6 evaluations each: one to two minutes
@pytest.mark.parametrize("row", sorted(ROWS))
def test_a_row_of_each_arm_table_regenerates_at_seed_0(tmp_path, row):
    config, sets, expected = ROWS[row]
    out = tmp_path / "run"
    args = [sys.executable, "-m", "confsm.cli", "run", str(config), "--out", str(out), "--set", "seed=0"]
    for s in sets:
        args += ["--set", s]
    subprocess.run(args, check=True, cwd=ROOT, capture_output=True, timeout=900)
    got = {m["tasks"]["reach"]["samples"]: m["tasks"]["reach"] for m in read_metrics(out)}
    for n, (err, noise_free) in expected.items():
        assert got[n]["workspace_reach_error"] == pytest.approx(err, rel=1e-9), n
        assert got[n]["workspace_reach_error_noise_free"] == pytest.approx(noise_free, rel=1e-9), n
