"""The harness's grid on a real local Ray cluster: a head and a worker node on 127.0.0.1.

The runs are a stand-in job (a script that sleeps and prints its row) so the tests measure
the scheduling, not OPPO: every row lands once, runs spread over both nodes, a killed worker
is retried, a failing run is one line and the grid goes on.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # Ray on 127.0.0.1 only
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

from tests.benchmarks.test_harness import harness

JOB = textwrap.dedent('''
    import ctypes, json, os, signal, sys, time
    ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # dies with the Ray worker, as harness jobs do
    spec = json.loads(sys.argv[1])
    log = os.environ["FAKE_LOG"]
    attempt = sum(1 for line in open(log) if json.loads(line)["seed"] == spec["seed"]) + 1 \\
        if os.path.exists(log) else 1
    start = time.time()
    with open(log, "a") as fh:
        fh.write(json.dumps({"seed": spec["seed"], "attempt": attempt, "worker": os.getppid(),
                             "start": start}) + "\\n")
    behaviour = json.loads(os.environ["FAKE_BEHAVIOUR"]).get(str(spec["seed"]), "ok")
    if behaviour == "fail":
        sys.exit("error: no such dataset on this node")
    if behaviour == "meet":  # wait (up to 60 s) until the other seed has started too
        while time.time() < start + 60 and len({json.loads(line)["seed"]
                                                for line in open(log)}) < 2:
            time.sleep(0.1)
    time.sleep(30 if behaviour == "hang-first" and attempt == 1 else 3)
    print(json.dumps([{**spec, "score": 1.0, "normalized": 1.0, "end": time.time(),
                       "start": start}]))
''')


@pytest.fixture(scope="module")
def cluster():
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'oppo-sb[ray]')")
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 1, "include_dashboard": False, "node_ip_address": "127.0.0.1"})
    c.add_node(num_cpus=1, node_ip_address="127.0.0.1")
    yield c
    c.shutdown()


def grid(tmp_path, monkeypatch, seeds, behaviour=None, address=None, scheduler="ray"):
    job = tmp_path / "job.py"
    job.write_text(JOB)
    log = tmp_path / "attempts.jsonl"
    monkeypatch.setenv("FAKE_LOG", str(log))
    monkeypatch.setenv("FAKE_BEHAVIOUR", json.dumps(behaviour or {}))
    monkeypatch.setattr(harness, "data_stamp",
                        lambda dataset: ({"episodes": 1, "steps": 1}, "Hopper-v5"))

    def job_command(spec):
        import dataclasses

        return [sys.executable, str(job), json.dumps(dataclasses.asdict(spec))], dict(os.environ)

    monkeypatch.setattr(harness, "job_command", job_command)
    results = tmp_path / "results.jsonl"
    args = harness.arguments().parse_args([
        "run", "--methods", "bc", "--datasets", "hopper-medium", "--labels", "1000",
        "--seeds", ",".join(map(str, seeds)), "--steps", "10", "--checkpoint-every", "0",
        "--results", str(results), "--jobs", "2", "--scheduler", scheduler])
    args.address = address  # whatever RAY_ADDRESS says
    return args, results, log


def rows_of(results: Path) -> list[dict]:
    return harness.load_results(results) if results.exists() else []


def attempts(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()]


def test_a_grid_runs_on_both_nodes_and_each_row_lands_once(cluster, tmp_path, monkeypatch,
                                                          capsys):
    # Each run waits for the other to start, so under load a slow second worker still
    # overlaps; run one after the other, the first would wait 60 s and the check fail.
    args, results, log = grid(tmp_path, monkeypatch, [0, 1], {"0": "meet", "1": "meet"})
    args.address = cluster.address
    harness.command_run(args)
    rows = rows_of(results)
    assert sorted(r["seed"] for r in rows) == [0, 1]
    a, b = rows
    assert a["start"] < b["end"] and b["start"] < a["end"]  # at once: one CPU per node
    assert max(a["end"], b["end"]) - min(a["start"], b["start"]) < 50
    assert "Ray: 2 node(s), 2 CPUs" in capsys.readouterr().out
    harness.command_run(args)  # a rerun skips the finished rows
    assert len(rows_of(results)) == 2 and len(attempts(log)) == 2


def test_a_killed_worker_is_retried_and_no_row_is_lost_or_doubled(cluster, tmp_path,
                                                                 monkeypatch):
    args, results, log = grid(tmp_path, monkeypatch, [0, 1], {"0": "hang-first"},
                              cluster.address)
    killed = []

    def kill_first_attempt() -> None:
        deadline = time.time() + 120
        while time.time() < deadline:
            if log.exists():
                first = [a for a in attempts(log) if a["seed"] == 0]
                if first:
                    os.kill(first[0]["worker"], signal.SIGKILL)
                    killed.append(first[0]["worker"])
                    return
            time.sleep(0.2)

    watcher = threading.Thread(target=kill_first_attempt, daemon=True)
    watcher.start()
    harness.command_run(args)
    watcher.join()
    assert killed
    assert sorted(r["seed"] for r in rows_of(results)) == [0, 1]
    tries = attempts(log)
    assert [a["attempt"] for a in tries if a["seed"] == 0] == [1, 2]
    assert [a["attempt"] for a in tries if a["seed"] == 1] == [1]


def test_a_failing_run_is_one_line_and_the_grid_goes_on(cluster, tmp_path, monkeypatch,
                                                       capsys):
    args, results, _ = grid(tmp_path, monkeypatch, [0, 1], {"1": "fail"}, cluster.address)
    harness.command_run(args)
    out = capsys.readouterr().out
    assert [r["seed"] for r in rows_of(results)] == [0]
    assert "FAILED bc hopper-medium seed 1 labels 1000: on " in out
    assert "error: no such dataset on this node" in out
    assert "1 of 2 runs failed:" in out


def test_an_unreachable_cluster_is_one_line(tmp_path, monkeypatch):
    pytest.importorskip("ray", reason="Ray is not installed")
    args, results, _ = grid(tmp_path, monkeypatch, [0], address="127.0.0.1:1")
    started = time.perf_counter()
    with pytest.raises(SystemExit, match="cannot reach the Ray cluster at 127.0.0.1:1"):
        harness.command_run(args)
    assert time.perf_counter() - started < 30 and not results.exists()


def test_without_ray_the_grid_runs_here_with_a_hint(tmp_path, monkeypatch, capsys):
    args, results, _ = grid(tmp_path, monkeypatch, [0, 1], scheduler="auto")
    monkeypatch.setattr(harness, "ray_installed", lambda: False)
    harness.command_run(args)
    assert sorted(r["seed"] for r in rows_of(results)) == [0, 1]
    assert "hint: pip install 'oppo-sb[ray]'" in capsys.readouterr().out


def test_tune_finds_a_config_at_least_as_good_as_the_default(tmp_path, monkeypatch):
    pytest.importorskip("ray.tune", reason="Ray Tune is not installed")
    import numpy as np
    import torch
    from typer.testing import CliRunner

    from oppo_sb import OPPO, OPPOConfig, PreferenceSet
    from oppo_sb.cli.main import app
    from oppo_sb.config import read_yaml_fields
    from oppo_sb.envs.evaluation import evaluate_returns
    from oppo_sb.envs.toy import behaviour_episodes
    from oppo_sb.minari_io import as_trajectory_dataset, write_minari
    from tests.cli.test_failures import TINY

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ep = behaviour_episodes(12, seed=1)
    write_minari("oppo-sb/pointgoal/medium-v0", ep["observations"], ep["actions"],
                 ep["rewards"], env="oppo_sb/PointGoal-v0", ref_min_score=-38.0,
                 ref_max_score=-9.0)
    dataset = "minari:oppo-sb/pointgoal/medium-v0"
    runner = CliRunner()
    assert runner.invoke(app, ["label", dataset, "--queries", "40", "--segment-len", "5",
                               "-o", str(tmp_path / "prefs")]).exit_code == 0
    out = runner.invoke(app, ["tune", "-d", dataset, "-p", str(tmp_path / "prefs"), "--trials",
                              "3", "--steps", "40", "--rungs", "2", "--episodes", "3", "-o",
                              str(tmp_path / "tune"), *TINY])
    assert out.exit_code == 0, out.output
    trials = (tmp_path / "tune" / "trials.csv").read_text().splitlines()
    assert len(trials) == 4 and trials[0].startswith("trial,alpha,beta,z_star_lr,learning_rate")
    assert "best score" in out.output
    best = OPPOConfig.from_dict(read_yaml_fields(tmp_path / "tune" / "best.yaml"))
    default = OPPOConfig.from_dict(read_yaml_fields(tmp_path / "tune" / "best.yaml")
                                   | {k: getattr(OPPOConfig(), k) for k in
                                      ("alpha", "beta", "z_star_lr", "learning_rate")})
    data, prefs = as_trajectory_dataset(dataset), PreferenceSet.load(tmp_path / "prefs")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        scores = []
        for config in (best, default):
            model = OPPO(data.observation_space, data.action_space, config, seed=0,
                         device="cpu").learn(data, prefs, 40, log_interval=0)
            scores.append(float(np.mean(evaluate_returns(model, "oppo_sb/PointGoal-v0", 3,
                                                         1000))))
    finally:
        torch.set_num_threads(threads)
    assert scores[0] >= scores[1] - 1e-6, scores


def test_a_node_without_the_project_is_named(tmp_path):
    with pytest.raises(harness.RunError, match="has no /nowhere/harness.py: every node needs "
                       "the project at the same path"):
        harness.launch([sys.executable, "/nowhere/harness.py", "job", "{}"], {})


def test_tune_refuses_an_unreachable_cluster_in_one_line(tmp_path, monkeypatch):
    pytest.importorskip("ray.tune", reason="Ray Tune is not installed")
    from oppo_sb.cli.tuning import connect_ray
    from oppo_sb.errors import OPPOError

    started = time.perf_counter()
    with pytest.raises(OPPOError, match="cannot reach the Ray cluster at 127.0.0.1:1"):
        connect_ray("127.0.0.1:1")
    assert time.perf_counter() - started < 30
