"""The examples run as a new user runs them (a fresh process in an empty folder) and the
policy they print beats what their data holds on average."""

import os
import re
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCORES = re.compile(r"policy under z\*: (-?[\d.]+) \+- [\d.]+ +dataset: best (-?[\d.]+), "
                    r"mean (-?[\d.]+), worst (-?[\d.]+)")


def run(example: str, cwd: Path) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    out = subprocess.run([sys.executable, str(EXAMPLES / example)], cwd=cwd, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def scores(stdout: str) -> tuple[float, float, float, float]:
    match = SCORES.search(stdout)
    assert match, stdout[-2000:]
    policy, best, mean, worst = (float(g) for g in match.groups())
    return policy, best, mean, worst


def test_quickstart(tmp_path):
    stdout = run("quickstart.py", tmp_path)
    policy, best, mean, _ = scores(stdout)
    assert policy > mean + 0.5 * (best - mean), stdout  # most of the way from mean to best
    assert (tmp_path / "pointgoal_oppo.zip").exists()
    assert "one episode in a plain predict loop" in stdout


def test_own_data_records_labels_and_trains_under_sb3_callbacks(tmp_path):
    from oppo_sb import PreferenceSet

    stdout = run("own_data.py", tmp_path)
    policy, best, mean, worst = scores(stdout)
    assert worst < mean < best
    assert policy >= mean + 0.8 * (best - mean), stdout
    root = tmp_path / "own_data_example"
    assert sorted(p.name for p in (root / "ckpt").iterdir()) == [
        "rl_model_1000_steps.zip", "rl_model_1500_steps.zip", "rl_model_500_steps.zip"]
    assert (root / "eval" / "evaluations.npz").exists()
    prefs = PreferenceSet.load(root / "prefs")  # the hand-written folder is a valid set
    assert len(prefs) == 400 and prefs.metadata["source"] == "human"

