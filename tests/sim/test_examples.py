"""``examples/lerobot_eval_jacobi.py`` runs LeRobot's evaluator on the shipped policy, AR then Jacobi."""

import os
import subprocess
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "lerobot_eval_jacobi.py"


def test_lerobot_eval_example_reports_the_ar_actions_for_jacobi():
    done = subprocess.run(
        [sys.executable, str(EXAMPLE), "--episodes", "1", "--max-steps", "8"],
        capture_output=True, text=True, timeout=600, env={**os.environ, "MUJOCO_GL": "egl"},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    rows = [line for line in done.stdout.splitlines() if line.startswith(("| AR", "| Jacobi"))]
    assert len(rows) == 2 and all(row.endswith("| True |") for row in rows), done.stdout
    assert float(rows[0].split("|")[4]) == 20.0  # AR: one pass per token after the first, 21 tokens
