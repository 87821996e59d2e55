"""The benchmark harness's bookkeeping: resumable results, configs and tables."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def _module(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


harness = _module("harness")
tables = _module("tables")


def _row(method, seed, normalized, dataset="hopper-medium", labels=1000, variant=""):
    return {"method": method, "dataset": dataset, "seed": seed, "steps": 1000,
            "labels": labels, "variant": variant, "preset": "cpu", "normalized": normalized,
            "machine": "test cpu", "command": "python benchmarks/harness.py run"}


def test_results_append_and_skip(tmp_path, monkeypatch):
    results = tmp_path / "r.jsonl"
    rows = [_row("oppo", 0, 50.0), _row("bc", 0, 40.0)]
    harness.append_results(rows, results)
    harness.append_results([_row("oppo", 1, 60.0)], results)
    loaded = harness.load_results(results)
    assert loaded == [*rows, _row("oppo", 1, 60.0)]
    assert key(_row("oppo", 1, 0.0)) in {key(r) for r in loaded}


def test_rows_of_another_build_of_a_dataset_are_not_mixed(tmp_path, monkeypatch):
    built = {"episodes": 1031, "steps": 1_031_000, "return_mean": 3977.3}
    rows = [{**_row("oppo", 0, 50.0), "data": built}, _row("bc", 0, 40.0),  # unstamped
            {**_row("bc", 0, 40.0, dataset="walker2d-medium"), "data": {**built, "steps": 2}}]
    harness.check_same_data(rows, "hopper-medium", dict(built), tmp_path / "r.jsonl")
    rebuilt = {**built, "return_mean": 3757.6}  # same counts, other data
    with pytest.raises(SystemExit, match=r"another build of it \(1031 episodes, 1031000 steps, "
                       r"mean return 3977.3; this one: .* mean return 3757.6\); pass --results"):
        harness.check_same_data(rows, "hopper-medium", rebuilt, tmp_path / "r.jsonl")


def test_each_results_file_keeps_its_own_figures(tmp_path):
    assert harness.figures_for(BENCHMARKS / "results.jsonl") == BENCHMARKS / "figures"
    assert harness.figures_for(BENCHMARKS / "results-xeon.jsonl") \
        == BENCHMARKS / "figures" / "results-xeon"


def test_a_dataset_stamp_counts_and_averages_its_episodes(monkeypatch):
    import oppo_sb.minari_io

    class Episode:
        def __init__(self, rewards):
            self.rewards = rewards

    class Data:
        total_episodes, total_steps = 2, 5
        spec = SimpleNamespace(env_spec=SimpleNamespace(id="Hopper-v5"))

        def iterate_episodes(self):
            return iter([Episode([1.0, 2.0]), Episode([3.0, 4.0, 5.04])])

    monkeypatch.setattr(oppo_sb.minari_io, "load_minari", lambda spec: Data())
    assert harness.data_stamp("x") == ({"episodes": 2, "steps": 5, "return_mean": 7.5},
                                       "Hopper-v5")


def test_an_unknown_dataset_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["harness.py", "run", "--datasets", "nosuch-medium",
                                      "--results", str(tmp_path / "r.jsonl")])
    with pytest.raises(SystemExit, match="unknown dataset alias 'nosuch-medium'"):
        harness.main()
    assert not (tmp_path / "r.jsonl").exists()


def key(row):
    return harness.RunSpec.of(row).key


def tag(row, seed=True):
    return harness.RunSpec.of(row).label_tag(seed)


def test_segment_length_separates_runs_and_label_files():
    default, longer = _row("oppo", 0, 0.0), {**_row("oppo", 0, 0.0), "segment_len": 50}
    assert key(default) == key({**default, "segment_len": 20})
    assert key(default) != key(longer)
    assert tag(default) == "l1000-s0"  # the files earlier runs wrote
    assert tag(longer) == "l1000-s0-k50"
    assert tag(longer, seed=False) == "l1000-k50"  # z-space figures (seed 0)


def test_the_teachers_horizon_separates_runs_and_label_files():
    default = _row("oppo", 0, 0.0)
    assert key(default) == key({**default, "horizon": None}) \
        == key({**default, "horizon": 20})  # rows from before the option
    far = {**default, "horizon": 200}
    assert key(far) != key(default)
    assert tag(far) == "l1000-s0-h200" and tag(default) == "l1000-s0"


def test_a_spec_round_trips_through_the_job_command_line():
    import dataclasses
    import json

    spec = harness.RunSpec.of({**_row("oppo", 2, 0.0), "track_best": True, "horizon": 200})
    assert harness.RunSpec(**json.loads(json.dumps(dataclasses.asdict(spec)))) == spec
    assert spec.final_model_file.name == "oppo-l1000-s2-h200-1000-cpu.zip"


def test_config_layers_paper_preset_variant_and_budget():
    import dataclasses

    spec = harness.RunSpec("oppo-a", "hopper-medium", 0, 1000, 1000, "z_dim=8,margin=2.0")
    cfg = harness.oppo_config(spec)
    assert cfg["embed_dim"] == 64 and cfg["n_layer"] == 2  # the preset
    assert cfg["alpha"] == 0.0 and cfg["z_dim"] == 8 and cfg["margin"] == 2.0
    assert cfg["warmup_steps"] == 100 and cfg["learning_rate"] == 1e-4  # paper value kept
    paper = harness.oppo_config(dataclasses.replace(spec, preset="paper", steps=10**6,
                                                    method="oppo", variant=""))
    assert paper["embed_dim"] == 128 and paper["warmup_steps"] == 10_000


def test_cells_mark_missing_seeds_and_runs():
    assert tables.cell([_row("oppo", s, v) for s, v in enumerate((50.0, 60.0, 70.0))]) \
        == "60.0 +- 8.2"
    assert tables.cell([_row("oppo", 0, 50.0)]) == "50.0 (n=1)"
    assert tables.cell([]) == "-"


def test_tables_have_every_claim_and_the_command(tmp_path):
    rows = [_row("oppo", 0, 50.0), _row("oppo@z_high", 0, 45.0), _row("oppo@z_low", 0, 5.0),
            _row("oppo-a", 0, 30.0), _row("iql+r", 0, 40.0), _row("oppo", 0, 20.0, labels=500),
            _row("oppo", 0, 55.0, variant="z_dim=8")]
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    text = out.read_text()
    for title in ("(a)", "(b)", "(c)", "(d)", "(e)"):
        assert title in text
    assert "| hopper-medium | 50.0 (n=1) | 40.0 (n=1) | - | - | - |" in text
    assert "| hopper-medium | 1000 | - | 50.0 (n=1) | 45.0 (n=1) | 5.0 (n=1) | - | - |" in text
    assert "| hopper-medium | 20.0 (n=1) | 50.0 (n=1) |" in text  # 500 vs 1000 labels
    assert "python benchmarks/harness.py run" in text and "test cpu" in text


def test_each_table_reads_the_notes_named_after_it(tmp_path):
    (tmp_path / "RESULTS-b_NOTES.md").write_text("About build b.")
    tables.write_tables([_row("oppo", 0, 50.0)], tmp_path / "RESULTS-b.md")
    tables.write_tables([_row("oppo", 0, 50.0)], tmp_path / "RESULTS.md")
    assert "About build b." in (tmp_path / "RESULTS-b.md").read_text()
    assert "About build b." not in (tmp_path / "RESULTS.md").read_text()


def test_a_budget_without_ablations_leaves_their_tables_out(tmp_path):
    longer = [{**_row(m, 0, 40.0), "steps": 10_000}
              for m in ("oppo", "oppo@z_high", "iql+r", "dt+r")]
    out = tmp_path / "RESULTS.md"
    tables.write_tables([_row("oppo", 0, 50.0), _row("oppo-a", 0, 30.0),
                         _row("oppo", 0, 20.0, labels=500), *longer], out)
    short, long = out.read_text().split("## Budget: 10000")
    assert "(c)" in short and "(d)" in short and "(e)" not in short  # no variant run
    assert "(b)" not in short  # no run measured z_high or z_low there
    assert "(a)" in long and "(b)" in long
    for title in ("(c)", "(d)", "(e)"):
        assert title not in long


def test_the_hyperparameter_table_has_a_column_only_for_the_runs_it_compares(tmp_path):
    rows = [_row("oppo", 0, 50.0), _row("oppo", 0, 55.0, variant="z_dim=8"),
            _row("iql+rpsi", 0, 40.0, variant="margin=2.0"),
            _row("oppo", 0, 30.0, labels=500, variant="beta=0.5")]
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    text = out.read_text()
    assert "| dataset | appendix (YAML) | z_dim=8 |\n" in text
    assert "| hopper-medium | 50.0 (n=1) | 55.0 (n=1) |\n" in text


def test_other_label_sets_compare_oppo_and_the_two_step_pipeline_on_the_same_labels(
        tmp_path):
    def labelled(method, score, horizon, variant=""):
        return {**_row(method, 0, score, labels=50000, variant=variant), "horizon": horizon,
                "segment_len": 20}

    rows = [_row("oppo", 0, 50.0), _row("iql+rpsi", 0, 45.0),
            labelled("oppo", 30.0, 200, "alpha=0.05"), labelled("iql+rpsi", 32.0, 200),
            labelled("oppo", 21.0, 20, "alpha=0.05"), labelled("iql+rpsi", 25.0, 500)]
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    text = out.read_text()
    assert "| hopper-medium | 50000 | 20 | alpha=0.05 | 21.0 (n=1) | - |\n" in text
    assert "| hopper-medium | 50000 | 200 | alpha=0.05 | 30.0 (n=1) | 32.0 (n=1) |\n" in text
    assert "| hopper-medium | 50000 | 500 | - | - | 25.0 (n=1) |\n" in text
    assert "| hopper-medium | 1000 |" not in text.split("(a')")[1].split("### (b)")[0]


@pytest.mark.parametrize("bad", ["ppo"])
def test_unknown_method_is_refused(bad, tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["harness.py", "run", "--methods", bad, "--results",
                                      str(tmp_path / "r.jsonl")])
    with pytest.raises(SystemExit, match="unknown method"):
        harness.main()


@pytest.mark.parametrize("flags, message", [
    (["--gpus-per-run", "0.5"], "--gpus-per-run reserves GPUs that runs on the CPU would not "
                                "use; add --device cuda"),
    (["--device", "cuda"], "--device cuda: this machine has no CUDA GPU that torch can use"),
])
def test_a_device_the_runs_cannot_use_is_one_line_before_any_run(flags, message, tmp_path,
                                                                  monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(harness, "launch", lambda argv, env: pytest.fail("a run started"))
    monkeypatch.setattr(sys, "argv", ["harness.py", "run", "--scheduler", "local", *flags,
                                      "--results", str(tmp_path / "r.jsonl")])
    with pytest.raises(SystemExit, match=message.replace("(", r"\(")):
        harness.main()
    assert not (tmp_path / "r.jsonl").exists()


def test_runs_train_on_the_device_asked_for_and_rows_name_it(tmp_path, monkeypatch):
    """--device reaches the job and OPPO's training; each row names the node the run ran
    on, measured by the job (a Ray worker's node, not the driver's)."""
    import dataclasses

    import oppo_sb.training

    spec = harness.RunSpec.of({**_row("bc", 0, 0.0), "device": "cuda", "machine": "driver"})
    assert harness.RunSpec.of(_row("bc", 0, 0.0)).device == "cpu"  # rows before the field
    seen = {}
    monkeypatch.setattr(harness, "machine", lambda device="cpu": f"node ({device})")
    monkeypatch.setattr(harness, "job_d3rlpy",
                        lambda s: [{"machine": s.machine, "device": s.device}])
    monkeypatch.setattr(harness, "job_oppo", lambda s: seen.setdefault("oppo", s) and [])
    assert harness.run_job(spec) == [{"machine": "node (cuda)", "device": "cuda"}]
    harness.run_job(dataclasses.replace(spec, method="oppo"))
    assert seen["oppo"].device == "cuda" and seen["oppo"].machine == "node (cuda)"
    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(oppo_sb.training, "train",
                        lambda *args, **kwargs: seen.setdefault("train", kwargs["device"]))
    harness.train_resumably(seen["oppo"], None, None, None)
    assert seen["train"] == "cuda"


def test_oppo_runs_train_in_the_precision_the_node_resolves_and_rows_name_it(tmp_path,
                                                                            monkeypatch):
    """--precision auto resolves where the run trains (bf16 on a node with bf16 arithmetic),
    reaches OPPO's training and is recorded; rows before the field trained in fp32."""
    import dataclasses

    import oppo_sb.device
    import oppo_sb.training

    assert harness.RunSpec.of(_row("oppo", 0, 0.0)).precision == "fp32"
    spec = dataclasses.replace(harness.RunSpec.of(_row("oppo", 0, 0.0)), precision="auto")
    seen = {}
    monkeypatch.setattr(harness, "job_oppo", lambda s: seen.setdefault("oppo", s) and [])
    monkeypatch.setattr(oppo_sb.device, "_cpu_flags", lambda: frozenset({"avx512_bf16"}))
    harness.run_job(spec)
    assert seen["oppo"].precision == "bf16"
    assert harness._row(seen["oppo"], "oppo", 1.0)["precision"] == "bf16"
    monkeypatch.setattr(oppo_sb.device, "_cpu_flags", lambda: frozenset({"avx2"}))
    harness.run_job(dataclasses.replace(spec, method="oppo-a"))
    assert seen["oppo"].precision == "bf16"  # the first call's spec is kept by setdefault
    seen.clear()
    harness.run_job(spec)
    assert seen["oppo"].precision == "fp32"
    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(oppo_sb.training, "train",
                        lambda *args, **kwargs: seen.setdefault("train", kwargs["precision"]))
    harness.train_resumably(dataclasses.replace(seen["oppo"], precision="bf16"), None, None,
                            None)
    assert seen["train"] == "bf16"


def test_bf16_asked_for_where_the_cpu_has_none_is_one_line_before_any_run(tmp_path,
                                                                          monkeypatch):
    import oppo_sb.device

    monkeypatch.setattr(oppo_sb.device, "_cpu_flags", lambda: frozenset({"avx2"}))
    monkeypatch.setattr(harness, "launch", lambda argv, env: pytest.fail("a run started"))
    monkeypatch.setattr(sys, "argv", ["harness.py", "run", "--scheduler", "local",
                                      "--precision", "bf16", "--results",
                                      str(tmp_path / "r.jsonl")])
    with pytest.raises(SystemExit, match="--precision bf16: .*auto"):
        harness.main()
    assert not (tmp_path / "r.jsonl").exists()


def test_a_run_begun_in_one_precision_is_never_finished_in_another(tmp_path, monkeypatch):
    import dataclasses

    import oppo_sb.training

    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs")
    spec = dataclasses.replace(harness.RunSpec.of(_row("oppo", 0, 0.0)), precision="bf16")
    progress = spec.final_model_file.with_name(spec.final_model_file.stem + ".progress.json")
    progress.parent.mkdir(parents=True)
    progress.write_text(json.dumps({"wall_s": 1.0, "step": 1000, "best": None}))  # no field
    monkeypatch.setattr(oppo_sb.training, "train", lambda *a, **k: pytest.fail("it trained"))
    with pytest.raises(SystemExit, match="began in fp32; resume it with --precision fp32"):
        harness.train_resumably(spec, None, None, None)
    progress.write_text(json.dumps({"wall_s": 1.0, "step": 1000, "best": None,
                                    "precision": "bf16"}))
    monkeypatch.setattr(oppo_sb.training, "train", lambda *a, **k: k["after_chunk"])
    record = harness.train_resumably(spec, None, None, None)[0]
    record(SimpleNamespace(num_timesteps=2000), 2.0)
    assert json.loads(progress.read_text())["precision"] == "bf16"


def test_a_budget_heading_names_oppos_precision_unless_it_is_fp32_alone(tmp_path):
    out = tmp_path / "RESULTS.md"
    tables.write_tables([_row("oppo", 0, 50.0), _row("bc", 0, 40.0)], out)
    assert "## Budget: 1000 gradient steps, `cpu` preset\n" in out.read_text()
    bf16 = [{**_row("oppo", 0, 50.0), "precision": "bf16"}, _row("bc", 0, 40.0)]
    tables.write_tables(bf16, out)
    assert "## Budget: 1000 gradient steps, `cpu` preset, OPPO in bf16\n" in out.read_text()
    tables.write_tables([*bf16, _row("oppo", 1, 50.0)], out)
    assert "`cpu` preset, OPPO in bf16 and fp32\n" in out.read_text()


def test_dt_on_a_manipulation_dataset_is_refused_before_the_grid_starts(tmp_path, monkeypatch,
                                                                          capsys):
    monkeypatch.setattr(harness, "data_stamp", lambda dataset: (
        {"episodes": 1, "steps": 1}, "oppo_sb/Lift-v0" if "lift" in dataset else "Hopper-v5"))
    ran = []

    def job_command(spec):
        ran.append(spec)
        return [], {}

    monkeypatch.setattr(harness, "job_command", job_command)
    monkeypatch.setattr(harness, "launch", lambda argv, env: [])
    monkeypatch.setattr(sys, "argv", [
        "harness.py", "run", "--datasets", "oppo-sb/lift/mixed-v0,hopper-medium", "--methods",
        "dt+r,bc", "--seeds", "0,1", "--scheduler", "local", "--results",
        str(tmp_path / "r.jsonl")])
    harness.main()
    out = capsys.readouterr().out.splitlines()
    assert [line for line in out if line.startswith("skip")] == [
        "skip dt+r on oppo-sb/lift/mixed-v0: DT acts through d3rlpy's stateful wrapper, which "
        "cannot leave d3rlpy's environment; use bc or iql+r there"]
    assert "6 runs to do" in out
    assert sorted((s.method, s.dataset) for s in ran) == sorted(
        [("bc", "oppo-sb/lift/mixed-v0")] * 2 + [(m, "hopper-medium") for m in ("dt+r", "bc")] * 2)


def test_manipulation_rows_get_a_success_table(tmp_path):
    rows = [{**_row("oppo", s, None, dataset="oppo-sb/lift/mixed-v0"), "success_rate": rate,
             "score": 20.0, "returns": [20.0] * 50} for s, rate in enumerate((0.5, 0.7))]
    rows.append({**_row("oppo@z_low", 0, None, dataset="oppo-sb/lift/mixed-v0"), "score": 3.0})
    rows.append({**_row("bc", 0, None, dataset="oppo-sb/lift/mixed-v0"), "success_rate": 0.3,
                 "score": 9.0, "returns": [9.0] * 50})
    rows.append({**_row("prefs", 0, None, dataset="oppo-sb/lift/mixed-v0"), "of": "oppo",
                 "accuracy": 0.75, "train_accuracy": 0.975, "pairs": 1000, "z_star_norm": 4.0,
                 "z_norm": 1.0})
    out = tmp_path / "RESULTS.md"
    tables.write_tables([*rows, _row("oppo", 0, 50.0)], out)
    text = out.read_text()
    section = text.split("## Manipulation")[1]
    # the learned preferences' ordering of fresh pairs is shown for the task too
    assert "| oppo-sb/lift/mixed-v0 | OPPO | 1000 | - | 75.0 | 97.5 | 4.00 | 1 |" in section
    assert "| oppo-sb/lift/mixed-v0 | OPPO | 1000 | cpu | 1000 | 60% +- 10 | 2 | 50 | 20.0 |" \
        in section
    assert "| oppo-sb/lift/mixed-v0 | BC | 1000 | cpu | 1000 | 30% | 1 | 50 | 9.0 |" in section
    assert section.index("| OPPO |") < section.index("| BC |")
    assert "lift" not in text.split("## Manipulation")[0]  # kept out of the D4RL tables
    # the OPPO runs under other contexts: z* from the rows above, the others as measured
    assert "| oppo-sb/lift/mixed-v0 | OPPO | 1000 | 1000 | - | 2 | 20.0 (60%) | - | 3.0 | " \
        "- | - | - | - | - |" in section


def test_manipulation_contexts_report_success_and_context_use(tmp_path):
    use = {"own": 0.1, "shuffled": 0.3, "deployed": 0.25, "action_variance": 0.4}
    lift = "oppo-sb/lift/mixed-v0"
    rows = [{**_row("oppo", 0, None, dataset=lift), "success_rate": 0.04, "score": 110.2,
             "returns": [110.2] * 50, "context_use": use},
            {**_row("oppo@z_high", 0, None, dataset=lift), "score": 40.0, "success_rate": 0.3},
            {**_row("oppo@z-nearest", 0, None, dataset=lift), "score": 16.4}]
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    assert "| 1 | 110.2 (4%) | 40.0 (30%) | - | - | - | - | 16.4 | 0.100 / - / 0.300 / 0.250 |" \
        in out.read_text().split("## Manipulation")[1]  # from before the same-episode figure
    rows[0]["context_use"] = {**use, "episode": 0.28}
    tables.write_tables(rows, out)
    assert "| 16.4 | 0.100 / 0.280 / 0.300 / 0.250 |" in out.read_text()


def test_manipulation_contexts_say_when_a_figure_covers_fewer_seeds(tmp_path):
    """Rows from before a figure was recorded lack it: the mean of the rest says how many."""
    lift = "oppo-sb/lift/mixed-v0"
    old_use = {"own": 0.1, "shuffled": 0.3, "deployed": 0.2, "action_variance": 0.4}
    rows = [{**_row("oppo", 0, None, dataset=lift), "success_rate": 0.0, "score": 1.0,
             "returns": [1.0] * 50, "context_use": old_use},
            {**_row("oppo", 1, None, dataset=lift), "success_rate": 0.1, "score": 3.0,
             "returns": [3.0] * 50, "context_use": {**old_use, "episode": 0.25}},
            {**_row("oppo@z_high", 0, None, dataset=lift), "score": 10.0},
            {**_row("oppo@z_high", 1, None, dataset=lift), "score": 30.0, "success_rate": 0.4}]
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    assert "| 2 | 2.0 (5%) | 20.0 (40%, n=1) | - | - | - | - | - | " \
        "0.100 / 0.250 (n=1) / 0.300 / 0.200 |" in out.read_text().split("## Manipulation")[1]


def test_context_rows_carry_the_success_rate_of_envs_that_report_one(monkeypatch):
    import numpy as np

    outcomes = {"z_high": (np.array([5.0, 7.0]), np.array([True, False])),
                "z_low": (np.array([1.0, 1.0]), None)}
    monkeypatch.setattr(harness, "context_episodes", lambda *a, **k: outcomes)

    class Data:
        ref_scores = (0.0, 10.0)
        env_spec = type("Spec", (), {"id": "some-env"})

    spec = harness.RunSpec(method="oppo", dataset="hopper-medium", seed=0, steps=10, labels=1000)
    high, low = harness.context_rows(spec, None, Data(), 1.0, {"z_high": 0, "z_low": 0})
    assert (high["method"], high["score"], high["success_rate"]) == ("oppo@z_high", 6.0, 0.5)
    assert low["normalized"] == 10.0 and "success_rate" not in low


def test_context_use_gets_a_table(tmp_path):
    use = {"own": 0.1, "shuffled": 0.3, "deployed": 0.25, "action_variance": 0.4}
    rows = [{**_row("oppo", s, 50.0), "context_use": use} for s in (0, 1)]
    rows.append({**_row("zspace", 0, 50.0), "context_use": use, "percentile": 90.0,
                 "near_return": 1.0, "mean_window_return": 0.5})
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    assert "| hopper-medium | OPPO | 1000 | - | 0.1000 | - | 0.3000 | 0.2500 | 0.4000 | 2 |" \
        in out.read_text()  # rows from before the same-episode figure
    rows[1] = {**rows[1], "context_use": {**use, "episode": 0.28}}
    tables.write_tables(rows, out)
    assert "| OPPO | 1000 | - | 0.1000 | 0.2800 (n=1) | 0.3000 | 0.2500 | 0.4000 | 2 |" \
        in out.read_text()  # the seeds that measured it, counted


def test_preference_orderings_get_a_table_and_rerun_as_their_runs(tmp_path):
    rows = [{**_row("prefs", s, None), "of": "oppo", "accuracy": a, "pairs": 1000,
             "train_accuracy": 0.98, "z_star_norm": 4.0 + s, "z_norm": 1.0}
            for s, a in ((0, 0.75), (1, 0.85))]
    rows.append({**_row("prefs", 0, None), "of": "iql+rpsi", "accuracy": 0.98, "pairs": 1000})
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    text = out.read_text()
    assert "| hopper-medium | OPPO | 1000 | - | 80.0 +- 5.0 | 98.0 +- 0.0 | 4.50 | 2 |" in text
    assert "| hopper-medium | IQL+r_psi | 1000 | - | 98.0 | - | - | 1 |" in text  # older row
    assert tables.reproduce(rows).startswith(
        "python benchmarks/harness.py run --datasets hopper-medium --methods iql+rpsi,oppo ")


def test_every_run_on_a_dataset_is_scored_on_the_same_fresh_pairs(tmp_path, monkeypatch,
                                                                   trained, dataset):
    from oppo_sb import PreferenceSet

    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs")
    spec = harness.RunSpec.of({**_row("oppo", 0, 0.0), "segment_len": 5})
    first = harness.prefs_row(spec, trained, dataset, 1.0)
    files = sorted((tmp_path / "runs" / "prefs").iterdir())
    assert [f.name for f in files] == ["hopper-medium-l1000-s0-k5.zip",  # its own labels
                                       "hopper-medium-test-l1000-s10000-k5.zip"]
    files = files[1:]
    test = PreferenceSet.load(files[0])
    assert len(test) == harness.TEST_PAIRS and first["pairs"] == len(test)
    other = harness.prefs_row(harness.RunSpec.of({**_row("oppo", 2, 0.0), "segment_len": 5}),
                              trained, dataset, 1.0)
    assert other["accuracy"] == first["accuracy"]  # the same model on the same pairs
    assert (first["method"], first["of"], first["seed"], other["seed"]) == ("prefs", "oppo", 0, 2)
    assert "normalized" not in first and harness.describe(first).startswith("oppo orders ")
    from oppo_sb.analysis import preference_ordering

    own = harness.preferences_for(spec, dataset)  # the run's training labels
    assert first["train_accuracy"] == preference_ordering(trained, dataset, own).accuracy


def test_the_two_step_baseline_is_scored_by_its_reward_model_on_the_same_pairs(
        tmp_path, monkeypatch, dataset):
    from oppo_sb.reward import RewardModel

    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs")
    spec = harness.RunSpec.of({**_row("iql+rpsi", 0, 0.0), "segment_len": 5})
    labels = harness.preferences_for(spec, dataset)
    model = RewardModel.for_dataset(dataset, hidden=(32,), seed=0, device="cpu")
    model.fit(dataset, labels, steps=200, batch_size=32, learning_rate=1e-3)
    model.save(harness.reward_model_file(spec))
    row = harness.reward_prefs_row(spec, dataset, 1.0)
    fresh = harness.fresh_pairs(spec, dataset)
    assert (row["method"], row["of"], row["pairs"]) == ("prefs", "iql+rpsi", len(fresh))
    assert row["accuracy"] == model.accuracy(dataset, fresh)
    assert row["train_accuracy"] == model.accuracy(dataset, labels) > 0.7  # it learned them
    assert "z_star_norm" not in row


def test_deploy_adds_the_deployment_rows_of_saved_runs(tmp_path, monkeypatch, trained,
                                                       dataset):
    import argparse

    import oppo_sb.minari_io

    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(oppo_sb.minari_io, "as_trajectory_dataset", lambda spec: dataset)
    monkeypatch.setattr(harness, "data_stamp", lambda d: ({}, "oppo_sb/PointGoal-v0"))
    extra = {"segment_len": 5, "data": {}, "date": "today", "wall_s": 1.0, "horizon": 5}
    old, other = {**_row("oppo", 0, 50.0), **extra}, {**_row("bc", 0, 30.0), **extra}
    missing = {**_row("oppo", 2, 45.0), **extra}  # its model is gone: left as it is
    harness.RunSpec.of(old).final_model_file.parent.mkdir(parents=True)
    trained.save(harness.RunSpec.of(old).final_model_file)
    results = tmp_path / "r.jsonl"
    harness.append_results([old, other, missing], results)
    from oppo_sb import OPPO

    loads, load = [], OPPO.load
    monkeypatch.setattr(OPPO, "load", lambda path, **kw: loads.append(path) or load(path, **kw))
    harness.command_deploy(argparse.Namespace(threads=1, results=results))
    assert len(loads) == 1  # one read serves the deployment rows and the prefs row
    rows = harness.load_results(results)
    assert [r["method"] for r in rows] == [
        "oppo", "bc", "oppo", "oppo@z*-rescaled", "oppo@z-nearest", "oppo@z_high",
        "oppo@z_low", "oppo@z_high_traj", "oppo@z_low_traj", "prefs"]
    assert all(r["seed"] == 0 and len(r["returns"]) == 10 for r in rows[3:9])
    assert all(r["command"].startswith("python benchmarks/harness.py") for r in rows[3:])
    assert rows[3]["date"] != "today" and rows[3]["machine"] == "test cpu"
    assert rows[9]["of"] == "oppo" and rows[9]["pairs"] == harness.TEST_PAIRS
    assert 0.0 <= rows[9]["accuracy"] <= 1.0 and rows[9]["z_star_norm"] > 0
    harness.command_deploy(argparse.Namespace(threads=1, results=results))  # nothing to do
    assert len(harness.load_results(results)) == 10
    # a run that has the segment rows already gets only the trajectory rows
    segment_only = [r for r in rows if not r["method"].endswith("_traj")]
    results.write_text("".join(json.dumps(r) + "\n" for r in segment_only))
    harness.command_deploy(argparse.Namespace(threads=1, results=results))
    assert [r["method"] for r in harness.load_results(results)][8:] == [
        "oppo@z_high_traj", "oppo@z_low_traj"]
    rows = harness.load_results(results)
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    assert "(g) Where to deploy" in out.read_text()
    assert "(i) Do the learned preferences order pairs" in out.read_text()
    tables.write_tables([*rows[:3], {**rows[0], "method": "oppo@z_high"}], out)
    assert "(g) Where to deploy" not in out.read_text()  # z_high / z_low are table (b)


def test_deploy_measures_the_same_episode_context_of_runs_made_before_it(
        tmp_path, monkeypatch, trained, dataset):
    import argparse
    import dataclasses

    import oppo_sb.minari_io
    from oppo_sb.analysis import context_use

    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(oppo_sb.minari_io, "as_trajectory_dataset", lambda spec: dataset)
    stamp = {"episodes": 30, "steps": 600, "return_mean": -20.0}  # the rows' build
    monkeypatch.setattr(harness, "data_stamp", lambda d: (stamp, "oppo_sb/PointGoal-v0"))
    use = dataclasses.asdict(context_use(trained, dataset))
    before = {k: v for k, v in use.items() if k != "episode"}
    extra = {"segment_len": 5, "data": stamp, "date": "today", "wall_s": 1.0}  # no horizon
    old = {**_row("oppo", 0, 50.0), **extra, "context_use": before}
    new = {**_row("oppo", 1, 50.0), **extra, "context_use": use}  # measured it: left alone
    for row in (old, new):
        harness.RunSpec.of(row).final_model_file.parent.mkdir(parents=True, exist_ok=True)
        trained.save(harness.RunSpec.of(row).final_model_file)
    results = tmp_path / "r.jsonl"
    harness.append_results([old, new], results)
    monkeypatch.setattr(harness, "deployment_rows", lambda *a: [])  # other passes: not here
    monkeypatch.setattr(harness, "extreme_rows", lambda *a: [])
    monkeypatch.setattr(harness, "prefs_row", lambda spec, *a: harness._row(
        spec, "prefs", 1, of=spec.method, accuracy=0.5, pairs=1))
    harness.command_deploy(argparse.Namespace(threads=1, results=results))
    rows = [r for r in harness.load_results(results) if r["method"] == "context"]
    assert [(r["of"], r["seed"]) for r in rows] == [("oppo", 0)]
    assert rows[0]["context_use"] == pytest.approx(use)  # the same model, windows and seed
    harness.command_deploy(argparse.Namespace(threads=1, results=results))  # nothing to do
    assert sum(r["method"] == "context" for r in harness.load_results(results)) == 1
    other_build = {"episodes": 9, "steps": 99, "return_mean": 1.0}  # saved models of it
    monkeypatch.setattr(harness, "data_stamp", lambda d: (other_build, "oppo_sb/PointGoal-v0"))
    with pytest.raises(SystemExit, match="another build of it"):
        harness.command_deploy(argparse.Namespace(threads=1, results=results))
    out = tmp_path / "RESULTS.md"
    tables.write_tables(harness.load_results(results), out)
    assert f"| {use['own']:.4f} | {use['episode']:.4f} | {use['shuffled']:.4f} |" \
        in out.read_text()  # both seeds have it now: no (n=1)


def test_deployment_contexts_are_z_star_sized_and_a_real_embedding(trained, dataset):
    import numpy as np

    from oppo_sb.analysis import deployment_contexts

    out = deployment_contexts(trained, dataset, windows=50)
    z = trained.encode(dataset.gather(*dataset.window_index(np.random.default_rng(0), 50, 5), 5))
    assert np.isclose(np.linalg.norm(out["z*-rescaled"]), np.linalg.norm(z, axis=1).mean(),
                      rtol=1e-5)
    assert np.allclose(out["z*-rescaled"] / np.linalg.norm(out["z*-rescaled"]),
                       trained.context / np.linalg.norm(trained.context), atol=1e-6)
    assert any(np.array_equal(out["z-nearest"], row) for row in z)


def _spec(**changes):
    return harness.RunSpec(**{"method": "oppo", "dataset": "pointgoal-mixed", "seed": 0,
                              "steps": 30, "labels": 60, "variant": "", "preset": "cpu",
                              "segment_len": 5, "checkpoint_every": 10, **changes})


def test_an_interrupted_oppo_run_resumes_bit_exact_from_its_checkpoint(
        tmp_path, monkeypatch, dataset, prefs):
    import torch

    from oppo_sb import OPPO
    from tests.conftest import TINY

    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs")
    whole, _ = harness.train_resumably(_spec(checkpoint_every=0), dataset, prefs, TINY)
    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs2")
    learn, calls = OPPO.learn, []

    def interrupted(self, *args, **kwargs):
        calls.append(self.num_timesteps)
        if len(calls) == 3:
            raise KeyboardInterrupt  # the session ends in the third chunk
        return learn(self, *args, **kwargs)

    monkeypatch.setattr(OPPO, "learn", interrupted)
    assert harness.checkpoint_state(_spec()) == "starts afresh"
    with pytest.raises(KeyboardInterrupt):
        harness.train_resumably(_spec(), dataset, prefs, TINY)
    assert harness.checkpoint_state(_spec()).startswith("resumes at step 20 of 30 (")
    final = _spec().final_model_file
    checkpoint = final.with_name(final.stem + ".ckpt.zip")
    assert not final.exists() and OPPO.load(checkpoint).num_timesteps == 20
    monkeypatch.setattr(OPPO, "learn", learn)
    resumed, progress = harness.train_resumably(_spec(), dataset, prefs, TINY)
    assert calls == [0, 10, 20] and progress["step"] == 30 and not checkpoint.exists()
    for (name, a), b in zip(whole.policy.state_dict().items(),
                            resumed.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    assert torch.equal(whole.z_star, resumed.z_star)
    again, _ = harness.train_resumably(_spec(), dataset, prefs, TINY)  # finished: no training
    assert again.num_timesteps == 30


def test_a_dry_run_lists_each_run_with_where_it_would_begin(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(harness, "data_stamp", lambda dataset: ({"steps": 1}, None))
    monkeypatch.setattr(harness, "cannot_run", lambda method, info: "")
    baseline = _spec(method="iql+r")
    meta = (harness.RUNS / "pointgoal-mixed" / f"iql+r-{baseline.run_tag()}").with_suffix(".json")
    meta.parent.mkdir(parents=True)
    meta.write_text(json.dumps({"steps": 30, "step": 20, "wall_s": 7200.0}))
    launched = []
    monkeypatch.setattr(harness, "launch", lambda *a: launched.append(a) or [])
    monkeypatch.setattr(sys, "argv", [
        "harness.py", "run", "--datasets", "pointgoal-mixed", "--methods", "oppo,iql+r",
        "--seeds", "0", "--steps", "30", "--labels", "60", "--segment-len", "5",
        "--scheduler", "local", "--results", str(tmp_path / "r.jsonl"), "--dry-run"])
    harness.main()
    out = capsys.readouterr().out
    assert "2 runs to do" in out and not launched
    assert "oppo pointgoal-mixed seed 0 labels 60: starts afresh" in out
    assert ("iql+r pointgoal-mixed seed 0 labels 60: resumes at step 20 of 30 (2.00 h so far, "
            "0.00278 steps/s; ") in out


def test_track_best_keeps_the_best_checkpoint_evaluation(tmp_path, monkeypatch, dataset,
                                                        prefs):
    from tests.conftest import TINY

    monkeypatch.setattr(harness, "RUNS", tmp_path / "runs")
    scores = iter([-30.0, -10.0, -20.0])
    monkeypatch.setattr("oppo_sb.envs.evaluation.evaluate_returns",
                        lambda *a, **k: __import__("numpy").array([next(scores)]))
    _, progress = harness.train_resumably(_spec(track_best=True), dataset, prefs, TINY,
                                          "oppo_sb/PointGoal-v0")
    assert progress["best"]["step"] == 20 and progress["best"]["score"] == -10.0
    from oppo_sb.minari_io import normalized_score

    assert progress["curve"] == [[step, normalized_score(score, dataset.ref_scores)]
                                 for step, score in ((10, -30.0), (20, -10.0), (30, -20.0))]
    # table f's errors at each checkpoint: the last one's are the final model's
    from oppo_sb import OPPO
    from oppo_sb.analysis import context_use

    assert [row[0] for row in progress["context_curve"]] == [10, 20, 30]
    final = context_use(OPPO.load(_spec(track_best=True).final_model_file), dataset)
    assert progress["context_curve"][-1][1:] == pytest.approx(
        [final.own, final.episode, final.shuffled], rel=1e-5)

    # a run begun before curves were kept resumes without one (no half-covered first half)
    spec = _spec(track_best=True, steps=40)
    spec.progress_file.write_text(json.dumps({"wall_s": 1.0, "step": 0, "best": None}))
    scores = iter([-5.0] * 4)
    _, progress = harness.train_resumably(spec, dataset, prefs, TINY, "oppo_sb/PointGoal-v0")
    assert progress["best"]["score"] == -5.0 and "curve" not in progress


def test_the_summary_marks_each_claim_at_its_longest_budget(tmp_path):
    rows = [_row("oppo", s, v) for s, v in enumerate((60.0, 62.0))]
    rows += [_row("dt+r", s, v) for s, v in enumerate((40.0, 41.0))]
    rows += [_row("oppo-a", s, v) for s, v in enumerate((55.0, 70.0))]
    rows += [{**_row("oppo", 0, 10.0), "steps": 30000}, {**_row("dt+r", 0, 50.0), "steps": 30000}]
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    text = out.read_text()
    summary = text.split("## Summary")[1].split("## Budget")[0]
    assert "| Table 3: OPPO >= DT+r | hopper-medium | 30000, cpu | not settled (under 2 seeds)" \
        in summary
    assert "| Table 4: OPPO > OPPO-a | hopper-medium | 1000, cpu | not settled (seed spreads " \
        "overlap) | 61.0 +- 1.0 (n=2) against 62.5 +- 7.5 (n=2) |" in summary
    # the single-seed longest budget is shown next to the longest one with two seeds
    assert "| Table 3: OPPO >= DT+r | hopper-medium | 1000, cpu | holds |" in summary
    assert summary.count("| Table 4: OPPO > OPPO-a |") == 1
    assert "| Table 6" not in summary  # one label count only
    assert tables.verdict(rows[:2], rows[2:4]) == "holds"
    assert tables.verdict(rows[2:4], rows[:2]) == "does not hold"
    assert text.index("## Summary") < text.index("## Budget")
    assert "    python benchmarks/harness.py run --datasets hopper-medium --methods oppo,oppo-a " \
        "--seeds 0,1 --steps 1000 --preset cpu\n" in text  # one reproduce line per table


def test_the_summary_compares_the_most_labels_with_the_fewest(tmp_path):
    rows = [_row("oppo", s, v, labels=n) for n, values in
            ((500, (30.0, 31.0)), (1000, (45.0, 50.0)), (50000, (60.0, 61.0)))
            for s, v in enumerate(values)]
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    summary = out.read_text().split("## Summary")[1].split("## Budget")[0]
    assert "| Table 6: 50000 labels > 500 | hopper-medium | 1000, cpu | holds | " \
        "60.5 +- 0.5 (n=2) against 30.5 +- 0.5 (n=2) |" in summary


def test_the_summary_compares_label_counts_only_on_one_teacher_and_one_config(tmp_path):
    def on(row, horizon):
        return {**row, "horizon": horizon, "segment_len": 20}

    rows = [_row("oppo", s, v, variant="alpha=0.05") for s, v in enumerate((20.0, 21.0))]
    rows += [on(_row("oppo", s, v, labels=n, variant="alpha=0.05"), 200) for n, values in
             ((5000, (30.0, 32.0)), (50000, (60.0, 62.0))) for s, v in enumerate(values)]
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    summary = out.read_text().split("## Summary")[1].split("## Budget")[0]
    assert "| Table 6: 50000 labels > 5000 (200-step teacher; OPPO alpha=0.05) | hopper-medium " \
        "| 1000, cpu | holds | 61.0 +- 1.0 (n=2) against 31.0 +- 1.0 (n=2) |" in summary
    # the 1000 labels came from another teacher: no line pits them against either count
    assert summary.count("| Table 6:") == 1


def test_the_summary_compares_oppo_with_iql_rpsi_on_each_other_label_set(tmp_path):
    def on(row, horizon):
        return {**row, "horizon": horizon, "segment_len": 20}

    rows = [_row("oppo", s, v) for s, v in enumerate((30.0, 31.0))]
    rows += [_row("iql+rpsi", s, v) for s, v in enumerate((40.0, 41.0))]
    rows += [on(_row("oppo", s, v, labels=50000, variant="alpha=0.05"), 200)
             for s, v in enumerate((60.0, 62.0))]
    rows += [on(_row("iql+rpsi", s, v, labels=50000), 200) for s, v in enumerate((40.0, 44.0))]
    rows += [on(_row("iql+rpsi", s, 99.0, labels=50000), 20) for s in (0, 1)]  # other teacher
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    summary = out.read_text().split("## Summary")[1].split("## Budget")[0]
    assert "| Table 3: OPPO >= IQL+r_psi | hopper-medium | 1000, cpu | does not hold |" in summary
    assert "| Table 3: OPPO >= IQL+r_psi (50000 labels, 200-step teacher; OPPO alpha=0.05) | " \
        "hopper-medium | 1000, cpu | holds | 61.0 +- 1.0 (n=2) against 42.0 +- 2.0 (n=2) |" \
        in summary
    assert "20-step teacher" not in summary  # OPPO did not run on those labels
    lines = summary.splitlines()
    assert lines.index(next(x for x in lines if "(50000 labels" in x)) == 1 + lines.index(
        next(x for x in lines if x.startswith("| Table 3: OPPO >= IQL+r_psi | ")))


def test_the_summary_names_the_best_alpha_and_whether_it_is_settled(tmp_path):
    # hopper-medium's YAML says alpha 0.5: the default runs are that alpha
    rows = [_row("oppo", s, v) for s, v in enumerate((60.0, 62.0, 61.0))]
    rows += [_row("oppo", s, v, variant="alpha=0.05") for s, v in enumerate((40.0, 44.0, 42.0))]
    rows += [_row("oppo", s, v, variant="alpha=0.1") for s, v in enumerate((50.0, 58.0))]
    rows += [_row("oppo", 0, 99.0, variant="alpha=0.1,z_dim=8")]  # not alpha alone
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    summary = out.read_text().split("## Summary")[1].split("## Budget")[0]
    assert "| alpha (the triplet weight): the best of 0.05, 0.1, 0.5 | hopper-medium | " \
        "1000, cpu | 0.5 leads | 0.05: 42.0 +- 1.6; 0.1: 54.0 +- 4.0 (n=2); 0.5: 61.0 +- 0.8 |" \
        in summary
    rows[-2]["normalized"] = 80.0  # 0.1 now leads, its spread overlapping 0.5's
    tables.write_tables(rows, out)
    summary = out.read_text().split("## Summary")[1].split("## Budget")[0]
    assert "| 1000, cpu | not settled (0.1 leads; seed spreads overlap) |" in summary
    tables.write_tables(rows[:3] + rows[6:7], out)  # one seed of 0.1
    summary = out.read_text().split("## Summary")[1].split("## Budget")[0]
    assert "not settled (0.1 leads; under 2 seeds)" not in summary  # 50.0 < 61.0
    assert "not settled (0.5 leads; under 2 seeds) | 0.1: 50.0 (n=1); 0.5: 61.0 +- 0.8 |" \
        in summary


def test_a_variant_restating_the_dataset_config_counts_as_the_default(tmp_path):
    assert tables.canonical_variant("hopper-medium", "alpha=0.5") == ""  # its YAML says 0.5
    assert tables.canonical_variant("hopper-medium", "alpha=0.5,z_dim=8") == "z_dim=8"
    assert tables.canonical_variant("hopper-medium", "alpha=0.1") == "alpha=0.1"
    assert tables.canonical_variant("oppo-sb/lift/mixed-v0", "alpha=0.5") == "alpha=0.5"
    rows = [{**_row("oppo", s, v, variant="alpha=0.5"), "steps": 30000}
            for s, v in enumerate((60.0, 62.0))]
    rows += [{**_row("bc", s, v), "steps": 30000} for s, v in enumerate((40.0, 41.0))]
    out = tmp_path / "RESULTS.md"
    tables.write_tables(rows, out)
    text = out.read_text()
    assert "| hopper-medium | 61.0 +- 1.0 (n=2) | - | - | - | 40.5 +- 0.5 (n=2) |" in text


def test_tracked_runs_show_final_and_best_apart(tmp_path):
    row = {**_row("oppo", 0, 20.0, variant="alpha=0.05"), "steps": 30000,
           "best_eval": {"step": 1000, "score": 999.0, "normalized": 31.3}}
    out = tmp_path / "RESULTS.md"
    tables.write_tables([row], out)
    text = out.read_text()
    assert "| hopper-medium | OPPO | 1000 | alpha=0.05 | 0 | 20.0 | 31.3 (1000) | - | - |" \
        in text
    # every evaluation kept: the halves of the run's steps are averaged apart, and table f's
    # errors shown at the first checkpoint that measured them and the last
    curved = {**row, "eval_curve": [[10000, 30.0], [15000, 32.0], [20000, 20.0],
                                    [30000, 18.0]],
              "context_curve": [[15000, 0.3, 0.45, 0.5], [20000, 0.29, 0.5, 0.52],
                                [30000, 0.27, 0.54, 0.56]]}
    tables.write_tables([curved], out)
    assert "| 0 | 20.0 | 31.3 (1000) | 31.0 / 19.0 | 0.300 / 0.450 / 0.500 -> 0.270 / 0.540 / " \
        "0.560 (from 15000) |" in out.read_text()
    assert "--datasets  " not in text  # tables without rows print no reproduce line
    # a z-space row copied from that run (as rows made before the fix did) is no second run
    space = {**row, "method": "zspace", "percentile": 99.0, "near_return": 1.0,
             "mean_window_return": 1.0}
    tables.write_tables([row, space], out)
    assert "| zspace |" not in out.read_text()


@pytest.mark.filterwarnings("ignore:`torch.jit.trace` is deprecated:DeprecationWarning")
def test_an_exported_policy_is_evaluated_here_on_the_projects_own_envs(tmp_path):
    """d3rlpy's environment cannot make oppo_sb/* envs: its TorchScript policy is scored
    here, on 50 episodes (a success rate needs more than the MuJoCo tables' 10)."""
    import torch

    from oppo_sb.envs.toy import GOAL  # importing oppo_sb.envs registers the env

    goal = torch.as_tensor(GOAL, dtype=torch.float32)
    toward = torch.jit.trace(lambda obs: (3 * (goal - obs)).clamp(-1, 1), torch.ones(1, 2))
    toward.save(str(tmp_path / "policy.pt"))
    away = torch.jit.trace(lambda obs: (3 * (obs - goal)).clamp(-1, 1), torch.ones(1, 2))
    away.save(str(tmp_path / "away.pt"))
    assert harness.local_env("oppo_sb/Lift-v0") and not harness.local_env("Hopper-v5")
    good, _ = harness.final_evaluation(harness.ScriptedPolicy(tmp_path / "policy.pt"),
                                       "oppo_sb/PointGoal-v0")
    bad, _ = harness.final_evaluation(harness.ScriptedPolicy(tmp_path / "away.pt"),
                                      "oppo_sb/PointGoal-v0")
    assert len(good) == len(bad) == harness.ROBOT_EVAL_EPISODES
    assert good.mean() > bad.mean()  # the policy's actions reach the env


_STOP_IN_SECOND_CHUNK = """
import runpy, sys
from d3rlpy.algos.qlearning.base import QLearningAlgoBase
fit, calls = QLearningAlgoBase.fit, []
def stopping(self, *args, **kwargs):
    calls.append(1)
    if len(calls) == 2:
        raise SystemExit(3)  # the session ends in the second chunk
    return fit(self, *args, **kwargs)
QLearningAlgoBase.fit = stopping
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


@pytest.mark.skipif(not harness.D3RLPY_PYTHON.exists(),
                    reason="d3rlpy's environment (benchmarks/minari_consumers.sh) is absent")
def test_an_interrupted_d3rlpy_baseline_resumes_bit_exact(tmp_path, minari_store, dataset):
    import os
    import subprocess

    import torch

    from oppo_sb.minari_io import write_minari

    k = range(dataset.num_episodes)
    cut = [slice(dataset.offsets[i], dataset.offsets[i + 1]) for i in k]
    write_minari("test/toy/mixed-v0",
                 [np.vstack([dataset.observations[c], dataset.observations[c][-1:]]) for c in cut],
                 [dataset.actions[c] for c in cut], [dataset.rewards[c] for c in cut],
                 "oppo_sb/PointGoal-v0")
    script = str(BENCHMARKS / "d3rlpy_baselines.py")
    env = {**os.environ, "MINARI_DATASETS_PATH": str(minari_store)}

    def run(name, *prefix):
        args = ["bc", "test/toy/mixed-v0", "--steps", "60", "--episodes", "0",
                "--checkpoint", str(tmp_path / name), "--checkpoint-every", "20"]
        return subprocess.run([str(harness.D3RLPY_PYTHON), *prefix, script, *args],
                              capture_output=True, text=True, env=env, timeout=300)

    whole = run("whole")
    assert whole.returncode == 0, whole.stderr[-2000:]
    stopped = run("resumed", "-c", _STOP_IN_SECOND_CHUNK)
    assert stopped.returncode == 3
    meta = json.loads((tmp_path / "resumed.json").read_text())
    assert meta["step"] == 20 and sorted(p.name for p in tmp_path.glob("resumed-*.pt")) == [
        "resumed-20.pt"]
    resumed = run("resumed")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert json.loads((tmp_path / "resumed.json").read_text())["step"] == 60

    def report(done):
        return json.loads([ln for ln in done.stdout.splitlines() if ln.startswith("{")][-1])

    # the first sitting's training still counts
    assert report(resumed)["earlier_train_wall_s"] == meta["wall_s"] > 0
    assert report(resumed)["train_wall_s"] > meta["wall_s"]
    assert report(whole)["earlier_train_wall_s"] == 0

    def tensors(saved, prefix=""):
        items = saved.items() if isinstance(saved, dict) else (
            enumerate(saved) if isinstance(saved, (list, tuple)) else ())
        out = {}
        for key, value in items:
            if torch.is_tensor(value):
                out[f"{prefix}{key}"] = value
            else:
                out.update(tensors(value, f"{prefix}{key}."))
        return out

    a = tensors(torch.load(tmp_path / "whole-60.pt", weights_only=False))
    b = tensors(torch.load(tmp_path / "resumed-60.pt", weights_only=False))
    assert a.keys() == b.keys() and len(a) > 4  # weights and optimiser state
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_runs_labelled_by_another_teacher_get_their_own_rows(tmp_path):
    plain = {**_row("oppo", 0, 20.0, variant="alpha=0.05"), "segment_len": 20, "horizon": 20}
    far = {**plain, "normalized": 30.0, "horizon": 200}
    out = tmp_path / "RESULTS.md"
    tables.write_tables([plain, far], out)
    text = out.read_text()
    assert "| dataset | appendix (YAML) | alpha=0.05 | alpha=0.05,horizon=200 |" in text
    assert "| hopper-medium | - | 20.0 (n=1) | 30.0 (n=1) |" in text
    command = tables.reproduce([tables.shown_variant(far) and {**far, "variant":
                                                                tables.shown_variant(far)}])
    assert command.endswith("--variant alpha=0.05 --horizon 200")


@pytest.mark.parametrize("results, table", [("results.jsonl", "RESULTS.md"),
                                            ("results-xeon.jsonl", "RESULTS-xeon.md"),
                                            ("results-epyc2.jsonl", "RESULTS-epyc2.md"),
                                            ("results-epyc3.jsonl", "RESULTS-epyc3.md")])
def test_the_committed_tables_are_what_the_harness_writes_from_the_committed_rows(
        results, table, tmp_path):
    committed = (BENCHMARKS / table).read_text()
    command, source = committed.split("Generated by `", 1)[1].split("` from `", 1)
    assert source.startswith(f"benchmarks/{results}`")
    notes = BENCHMARKS / f"{Path(table).stem}_NOTES.md"
    if notes.exists():
        (tmp_path / notes.name).write_text(notes.read_text())
    tables.write_tables(harness.load_results(BENCHMARKS / results), tmp_path / table,
                        command, f"benchmarks/{results}")
    assert (tmp_path / table).read_text() == committed, \
        f"run `{command}` to regenerate {table} from {results}"


def _aim_row(method, seed, normalized, steps, dataset="hopper-medium", own=None):
    row = {**_row(method, seed, normalized, dataset=dataset), "steps": steps}
    if own is not None:
        row["context_use"] = {"own": own, "shuffled": 0.2, "deployed": 0.2,
                              "action_variance": 0.3}
    return row


def test_the_aim_counts_each_dataset_at_its_longest_budget(tmp_path):
    long_win = [_aim_row("oppo", s, 50.0 + s, 30000, own=0.1) for s in (0, 1)] + \
        [_aim_row("iql+rpsi", s, 30.0 + s, 30000) for s in (0, 1)] + \
        [_aim_row("oppo@z_low", s, 5.0, 30000) for s in (0, 1)]
    later = _aim_row("context", 0, None, 30000, own=0.1)  # seed 0 measured again, by deploy
    long_win.append({**later, "of": "oppo", "context_use": {**later["context_use"],
                                                            "episode": 0.18}})
    # walker2d: OPPO ahead at 2000 steps in one file, behind at 30000 in another
    short_win = [_aim_row("oppo", s, 40.0 + s, 2000, "walker2d-medium", own=0.19)
                 for s in (0, 1)] + \
        [_aim_row("iql+rpsi", s, 20.0 + s, 2000, "walker2d-medium") for s in (0, 1)]
    long_loss = [_aim_row("oppo", s, 10.0 + s, 30000, "walker2d-medium", own=0.19)
                 for s in (0, 1)] + \
        [_aim_row("iql+rpsi", s, 20.0 + s, 30000, "walker2d-medium") for s in (0, 1)]
    out = tmp_path / "AIM.md"
    tables.write_aim({"a.jsonl": long_win + short_win, "b.jsonl": long_loss}, out, "cmd")
    text = out.read_text()
    assert "| hopper-medium | `a.jsonl` | 30000, cpu | 0.1000 / 0.1800 (n=1) / 0.2000 (50% " \
           "lower) | holds | holds |" in text
    assert "| walker2d-medium | `a.jsonl` | 2000, cpu |" in text
    assert "| walker2d-medium | `b.jsonl` | 30000, cpu | 0.1900 / - / 0.2000 (5% lower) | - " \
           "| does not hold |" in text
    # walker2d's longest budget (30000, file b) does not hold, so only hopper counts
    assert "At >= 30000 steps: OPPO >= IQL+r_psi holds on 1 of 6 datasets (hopper-medium;" \
           in text
    assert "At any budget: OPPO >= IQL+r_psi holds on 1 of 6 datasets (hopper-medium;" in text
    assert "walker2d-medium 10000, halfcheetah-medium-replay 10000, halfcheetah-medium " \
           "10000): OPPO >= IQL+r_psi holds on 1 of 6" in text
    assert "reads z on 1 of 2 rows and z* > z_low holds on 1 of 2. The aim is not met." in text


def test_the_aim_lists_other_label_sets_apart_and_does_not_count_them(tmp_path):
    def public(row):
        return {**row, "labels": 50000, "horizon": 200, "segment_len": 20}

    rows = [_aim_row("oppo", s, 20.0 + s, 30000, own=0.1) for s in (0, 1)]
    rows += [_aim_row("iql+rpsi", s, 30.0 + s, 30000) for s in (0, 1)]
    rows += [public({**_aim_row("oppo", s, 60.0 + s, 30000, own=0.12), "variant": "alpha=0.05"})
             for s in (0, 1)]
    rows += [public({**_aim_row("oppo@z_low", s, 5.0, 30000), "variant": "alpha=0.05"})
             for s in (0, 1)]
    rows += [public(_aim_row("iql+rpsi", s, 40.0 + s, 30000)) for s in (0, 1)]
    out = tmp_path / "AIM.md"
    tables.write_aim({"a.jsonl": rows}, out, "cmd")
    main, other = out.read_text().split("## The same figures on other label sets")
    assert "| hopper-medium | `a.jsonl` | 30000, cpu | 0.1000 / - / 0.2000 (50% lower) | - " \
           "| does not hold | 20.5 +- 0.5 (n=2) against 30.5 +- 0.5 (n=2) |" in main
    assert "At >= 30000 steps: OPPO >= IQL+r_psi holds on 0 of 6 datasets" in main
    assert "| hopper-medium | `a.jsonl` | 50000 labels, 200-step teacher; OPPO alpha=0.05 | " \
           "30000, cpu | 0.1200 / - / 0.2000 (40% lower) | holds | holds | 60.5 +- 0.5 (n=2) " \
           "against 40.5 +- 0.5 (n=2) |" in other


def test_the_committed_aim_is_what_the_harness_writes_from_the_committed_rows(tmp_path):
    committed = (BENCHMARKS / "AIM.md").read_text()
    command = committed.split("Generated by `", 1)[1].split("`", 1)[0]
    files = sorted(BENCHMARKS.glob("results*.jsonl"))
    tables.write_aim({f"benchmarks/{f.name}": harness.load_results(f) for f in files},
                     tmp_path / "AIM.md", command)
    assert (tmp_path / "AIM.md").read_text() == committed, \
        f"run `{command}` to regenerate benchmarks/AIM.md"
