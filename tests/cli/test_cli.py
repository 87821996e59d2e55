"""The oppo-sb command, driven through typer's CliRunner on tiny data."""

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from oppo_sb import OPPO
from oppo_sb.cli.main import app

runner = CliRunner()
TINY = ["--context-len", "5", "--n-layer", "1", "--embed-dim", "16", "--z-dim", "4",
        "--batch-size", "16", "--pref-batch-size", "16", "--warmup-steps", "10",
        "--max-timestep", "64"]
BUILD = ["--max-train-steps", "6000", "--eval-every", "500", "--learning-starts", "200",
         "--net-arch", "32,32", "--medium-steps", "400", "--random-steps", "200"]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_version():
    from oppo_sb import __version__

    out = invoke("--version")
    assert out.exit_code == 0 and out.output.strip() == f"oppo-sb {__version__}"


def test_help_lists_every_command_and_config_field():
    out = invoke("--help").output
    for command in ("train", "evaluate", "label", "inspect", "datasets", "relabel"):
        assert command in out
    train_help = invoke("train", "--help").output
    for flag in ("--z-dim", "--alpha", "--warmup-steps", "--resume", "--log-dir"):
        assert flag in train_help
    alpha_help = train_help[train_help.index("--alpha"):train_help.index("--beta")]
    assert "(default: 0.1)" in alpha_help


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
    mp.setenv("HOME", str(root / "home"))
    yield root
    mp.undo()


def test_end_to_end_build_label_train_evaluate(store):
    built = invoke("datasets", "build", "pointgoal-medium", *BUILD)
    assert built.exit_code == 0, built.output
    assert "oppo-sb/pointgoal/medium-v0" in invoke("datasets", "list").output
    labelled = invoke("label", "minari:pointgoal-medium", "--queries", "50", "--segment-len",
                      "5", "-o", store / "prefs")
    assert labelled.exit_code == 0, labelled.output
    meta = json.loads((store / "prefs" / "metadata.json").read_text())
    assert meta["dataset_id"] == "oppo-sb/pointgoal/medium-v0" and meta["source"] == "scripted"
    trained = invoke("train", "--dataset", "minari:pointgoal-medium", "-p", store / "prefs",
                     "--steps", "20", "-o", store / "m.zip", "--eval-episodes", "2",
                     "--log-dir", store / "logs", *TINY)
    assert trained.exit_code == 0, trained.output
    assert "policy under z*" in trained.output and "dataset best" in trained.output
    assert re.search(r"Preferred segment nearer z\*: \d+\.\d% of the 45 training pairs and "
                     r"\d+\.\d% of the 5 held-out ones", " ".join(trained.output.split()))
    assert (store / "logs" / "progress.csv").exists()
    model = OPPO.load(store / "m.zip")
    assert model.num_timesteps == 20 and model.env_id == "oppo_sb/PointGoal-v0"
    np.save(store / "z.npy", np.zeros(4, np.float32))
    for context in ("z_star", "worst", "best-trajectory", store / "z.npy"):
        evaluated = invoke("evaluate", store / "m.zip", "--episodes", "2", "--context", context)
        assert evaluated.exit_code == 0, evaluated.output
        assert "normalised" in evaluated.output
    inspected = invoke("inspect", store / "m.zip", "--segments", "50", "--plot",
                       store / "z.png")
    assert inspected.exit_code == 0, inspected.output
    assert "z* percentile" in inspected.output and (store / "z.png").exists()
    assert "own z" in inspected.output and "deployed context" in inspected.output
    assert "same episode" in " ".join(inspected.output.split())  # rich wraps lines
    assert "observations: 2 numbers; actions: 2 numbers" in inspected.output
    assert "m.zip: 20 steps, dataset oppo-sb/pointgoal/medium-v0, env oppo_sb/PointGoal-v0" \
        in " ".join(inspected.output.split())
    ordered = invoke("inspect", store / "m.zip", "--segments", "50", "-p", store / "prefs")
    assert ordered.exit_code == 0, ordered.output
    assert re.search(r"Preferred segment nearer z\*: \d+\.\d% of the 50 pairs in ",
                     " ".join(ordered.output.split()))
    resumed = invoke("train", "--dataset", "minari:pointgoal-medium", "-p", store / "prefs",
                     "--steps", "30", "-o", store / "m2.zip", "--resume", store / "m.zip",
                     "--eval-episodes", "1")
    assert resumed.exit_code == 0, resumed.output
    assert OPPO.load(store / "m2.zip").num_timesteps == 30
    clash = invoke("train", "--resume", store / "m.zip", "--z-dim", "8", "-o", store / "m3.zip")
    assert clash.exit_code == 2 and "model file's own config" in clash.stderr


def test_train_without_preferences_says_it_is_scripted(tmp_path):
    out = invoke("train", "--steps", "5", "-o", tmp_path / "m.zip", "--eval-episodes", "1",
                 "--queries", "40", *TINY)
    assert out.exit_code == 0, out.output
    assert "SCRIPTED PREFERENCES" in out.output and "dataset mean" in out.output


def test_a_dataset_without_an_environment_trains_and_says_why_it_is_not_evaluated(store):
    import gymnasium as gym

    from oppo_sb.envs.toy import behaviour_episodes
    from oppo_sb.minari_io import write_minari

    ep = behaviour_episodes(8, seed=2)
    box = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    write_minari("oppo-sb/pointgoal/noenv-v0", ep["observations"], ep["actions"],
                 ep["rewards"], env=None, spaces=(box, gym.spaces.Box(-1, 1, (2,), np.float32)))
    out = invoke("train", "-d", "minari:oppo-sb/pointgoal/noenv-v0", "--steps", "2",
                 "--queries", "20", "-o", store / "m.zip", *TINY)
    assert out.exit_code == 0, out.output
    assert "Not evaluated: the dataset records no environment" in " ".join(out.output.split())
    evaluated = invoke("train", "-d", "minari:oppo-sb/pointgoal/noenv-v0", "--steps", "2",
                       "--queries", "20", "-o", store / "m.zip", "--eval-env",
                       "oppo_sb/PointGoal-v0", "--eval-episodes", "1", *TINY)
    assert evaluated.exit_code == 0, evaluated.output
    assert "policy under z*" in evaluated.output and "dataset best" in evaluated.output


def test_yaml_config_and_options(tmp_path):
    (tmp_path / "c.yaml").write_text("z_dim: 6\nalpha: 0.0\n")
    out = invoke("train", "--steps", "3", "-o", tmp_path / "m.zip", "--config",
                 tmp_path / "c.yaml", "--eval-episodes", "1", "--queries", "40",
                 *[a for a in TINY if a not in ("--z-dim", "4")])
    assert out.exit_code == 0, out.output
    cfg = OPPO.load(tmp_path / "m.zip").config
    assert cfg.z_dim == 6 and cfg.alpha == 0.0


@pytest.mark.parametrize("args, message", [
    (["evaluate", "missing.zip"], "does not exist"),
    (["train", "--dataset", "minari:hopper-mediocre"], "unknown dataset alias"),
    (["train", "--dataset", "not an id!"], "malformed dataset id"),
    (["train", "--steps", "1", "--preferences", "nowhere/"], "does not exist"),
    (["datasets", "build", "ant"], "unknown task or alias"),
    (["train", "--steps", "1", "--z-dim", "0"], "z_dim must be a positive integer"),
])
def test_user_errors_are_one_line_with_exit_code_2(args, message, tmp_path):
    out = runner.invoke(app, args)
    assert out.exit_code == 2, out.output
    assert message in out.stderr
    assert "Traceback" not in out.output and len(out.stderr.strip().splitlines()) == 1


def test_corrupt_model_file(tmp_path):
    (tmp_path / "bad.zip").write_bytes(b"PK\x03\x04 nonsense")
    out = runner.invoke(app, ["evaluate", str(tmp_path / "bad.zip")])
    assert out.exit_code == 2 and "corrupt" in out.stderr


def test_label_writes_a_valid_set(tmp_path, store):
    out = invoke("label", "minari:pointgoal-medium", "--queries", "30", "--segment-len", "4",
                 "--mistake-rate", "0.5", "-o", tmp_path / "p.zip")
    assert out.exit_code == 0, out.output
    from oppo_sb.preferences import PreferenceSet
    prefs = PreferenceSet.load(tmp_path / "p.zip")
    assert len(prefs) == 30 and np.all(prefs["length"] == 4)
    assert prefs.metadata["teacher"]["horizon"] == 4
    out = invoke("label", "minari:pointgoal-medium", "--queries", "30", "--segment-len", "4",
                 "--horizon", "25", "-o", tmp_path / "h.zip")
    assert out.exit_code == 0, out.output
    assert PreferenceSet.load(tmp_path / "h.zip").metadata["teacher"]["horizon"] == 25
    # train's --dataset form works here too, and writes the same set as the positional one
    out = invoke("label", "--dataset", "minari:pointgoal-medium", "--queries", "30",
                 "--segment-len", "4", "--mistake-rate", "0.5", "-o", tmp_path / "d.zip")
    assert out.exit_code == 0, out.output
    np.testing.assert_array_equal(PreferenceSet.load(tmp_path / "d.zip")["y"], prefs["y"])
    # a set of ties only is written, with a hint, and train refuses it in one line
    out = invoke("label", "minari:pointgoal-medium", "--queries", "30", "--segment-len", "4",
                 "--tie-threshold", "1e9", "-o", tmp_path / "t.zip")
    assert out.exit_code == 0 and "Every pair is a tie" in out.output, out.output
    out = invoke("train", "--dataset", "minari:pointgoal-medium", "-p", tmp_path / "t.zip",
                 "--steps", "1", "-o", tmp_path / "t-model.zip", *TINY)
    assert out.exit_code == 2 and "every preference pair is a tie" in out.stderr, out.output
    assert not (tmp_path / "t-model.zip").exists()
    # train's own scripted teacher takes the horizon too
    out = invoke("train", "--dataset", "minari:pointgoal-medium", "--queries", "20",
                 "--segment-len", "4", "--horizon", "30", "--steps", "0", "--eval-episodes",
                 "0", "-o", tmp_path / "h-model.zip", *TINY)
    assert out.exit_code == 0, out.output
    assert "the true return of the 30 steps from each start" in " ".join(out.output.split())


def test_ordering_reports_count_only_pairs_that_are_not_ties():
    from oppo_sb.analysis import PreferenceOrdering
    from oppo_sb.cli.main import _ordered

    some = PreferenceOrdering(0.75, 100, 20, 1.0, 1.0)
    assert _ordered(some, "training pairs") == "75.0% of the 80 training pairs (20 ties left out)"
    assert _ordered(PreferenceOrdering(0.5, 10, 0, 1.0, 1.0), "held-out ones") == \
        "50.0% of the 10 held-out ones"
    assert _ordered(PreferenceOrdering(0.5, 10, 1, 1.0, 1.0), "pairs") == \
        "50.0% of the 9 pairs (1 tie left out)"
    ties = PreferenceOrdering(float("nan"), 30, 30, 1.0, 1.0)
    assert _ordered(ties, "held-out ones") == "the 30 held-out ones are all ties, with nothing " \
        "to order"


def test_relabel_trains_a_reward_model_then_reuses_it(tmp_path, store):
    out = invoke("relabel", "minari:pointgoal-medium", "-p", store / "prefs", "--steps", "50",
                 "--hidden", "16,16", "--save-model", tmp_path / "r.zip")
    assert out.exit_code == 0, out.output
    assert "oppo-sb/pointgoal/medium-rpsi-v0" in out.output and "accuracy" in out.output
    again = invoke("relabel", "minari:pointgoal-medium", "-m", tmp_path / "r.zip",
                   "--output-id", "oppo-sb/pointgoal/medium-rpsi2-v0", "--scale", "none")
    assert again.exit_code == 0, again.output
    import minari
    first, second = (minari.load_dataset(f"oppo-sb/pointgoal/medium-{n}-v0")
                     for n in ("rpsi", "rpsi2"))
    r1, r2 = (np.concatenate([e.rewards for e in d.iterate_episodes()]) for d in (first, second))
    assert r1.min() == pytest.approx(0, abs=1e-6) and r1.max() == pytest.approx(1, abs=1e-6)
    np.testing.assert_allclose((r2 - r2.min()) / (r2.max() - r2.min()), r1, atol=1e-5)
    taken = runner.invoke(app, ["relabel", "minari:pointgoal-medium", "-p", str(store / "prefs"),
                                "--save-model", str(tmp_path / "r2.zip")])
    assert taken.exit_code == 2 and "already exists" in taken.stderr
    assert not (tmp_path / "r2.zip").exists()  # refused before training anything
    both = runner.invoke(app, ["relabel", "minari:pointgoal-medium", "-p", str(store / "prefs"),
                               "-m", str(tmp_path / "r.zip")])
    assert both.exit_code == 2 and "either --preferences" in both.stderr


def test_import_labels_from_a_preference_transformer_folder(tmp_path, store):
    import pickle
    folder = tmp_path / "pt"
    folder.mkdir()
    (folder / "indices_num2").write_bytes(pickle.dumps(np.array([0, 45])))
    (folder / "indices_2_num2").write_bytes(pickle.dumps(np.array([90, 3])))
    (folder / "label_human").write_bytes(pickle.dumps([1, -1]))
    out = invoke("import-labels", folder, "--dataset", "minari:pointgoal-medium", "--length", "5",
                 "-o", tmp_path / "prefs")
    assert out.exit_code == 0, out.output
    from oppo_sb.preferences import PreferenceSet
    prefs = PreferenceSet.load(tmp_path / "prefs")
    assert prefs["y"].tolist() == [1.0, 0.5] and prefs["start_i"].tolist() == [0, 5]


@pytest.mark.parametrize("args, message", [
    (["train", "--steps", "abc"], "Invalid value for '--steps'"),
    (["nosuch"], "No such command"),
    (["evaluate"], "Missing argument"),
])
def test_usage_errors_from_the_script_are_one_line(args, message):
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "oppo_sb.cli.main", *args], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.startswith("error: ") and message in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_the_old_convert_name_still_imports_and_needs_a_length(tmp_path, store):
    np.savez(tmp_path / "l.npz", indices_1=np.array([0]), indices_2=np.array([1]),
             human_label=np.array([1]))
    out = runner.invoke(app, ["convert", str(tmp_path / "l.npz"), "-d",
                              "minari:pointgoal-medium", "-o", str(tmp_path / "p")])
    assert out.exit_code == 2 and "--length" in out.stderr


def test_periodic_evaluation_and_checkpoints(tmp_path):
    out = invoke("train", "--steps", "20", "-o", tmp_path / "m.zip", "--eval-freq", "10",
                 "--eval-episodes", "1", "--checkpoint-freq", "10", "--queries", "40",
                 "--log-dir", tmp_path / "logs", *TINY)
    assert out.exit_code == 0, out.output
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "m_10_steps.zip", "m_20_steps.zip"]
    header = (tmp_path / "logs" / "progress.csv").read_text().splitlines()[0]
    assert "eval/mean_reward" in header


@pytest.mark.parametrize(("option", "value", "message"), [
    ("--steps", "-1", "--steps must be >= 0"), ("--eval-episodes", "-2", "--eval-episodes"),
    ("--seed", "-1", "--seed must be >= 0"), ("--segment-len", "0", "--segment-len must be"),
    ("--queries", "0", "--queries must be >= 1"),
    ("--eval-env", "NoSuchEnv-v9", "NoSuchEnv-v9")])
def test_bad_train_options_fail_before_training_and_keep_the_old_model(tmp_path, option,
                                                                       value, message):
    keep = tmp_path / "keep.zip"
    keep.write_bytes(b"an earlier model")
    out = invoke("train", "--steps", "5", option, value, "-o", keep)
    assert out.exit_code == 2 and message in out.stderr, out.output
    assert len(out.stderr.strip().splitlines()) == 1
    assert keep.read_bytes() == b"an earlier model"


def test_zero_steps_and_zero_eval_episodes_mean_zero(tmp_path):
    from oppo_sb import OPPO

    out = invoke("train", "--steps", "0", "--eval-episodes", "0", "-o", tmp_path / "m.zip")
    assert out.exit_code == 0, out.output
    assert OPPO.load(tmp_path / "m.zip").num_timesteps == 0
    assert "policy under z*" not in out.output


def test_a_checkpointed_run_continues_where_it_stopped(tmp_path):
    from oppo_sb.training import checkpoint_file

    out = tmp_path / "m.zip"
    checkpoint = checkpoint_file(out)
    args = ["train", "--steps", "20", "--checkpoint-every", "10", "--eval-episodes", "0",
            "--queries", "40", "-o", out, *TINY]
    first = invoke(*args)
    assert first.exit_code == 0, first.output
    assert OPPO.load(out).num_timesteps == 20 and not checkpoint.exists()
    # A stopped run leaves its checkpoint; the same command continues from it.
    OPPO.load(out).save(checkpoint)
    out.unlink()
    again = invoke(*[a if a != "20" else "30" for a in args])
    assert again.exit_code == 0 and "Continuing from" in again.output, again.output
    assert OPPO.load(out).num_timesteps == 30 and not checkpoint.exists()
