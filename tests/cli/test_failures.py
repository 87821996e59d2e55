"""A failing command is one stderr line and exit 2, and leaves every existing file as it was."""

import hashlib
import json
import os
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

from oppo_sb.cli.main import app
from oppo_sb.envs.toy import behaviour_episodes
from oppo_sb.minari_io import write_minari

runner = CliRunner()
DATASET = "minari:oppo-sb/pointgoal/medium-v0"
TINY = ["--context-len", "5", "--n-layer", "1", "--embed-dim", "16", "--z-dim", "4",
        "--batch-size", "8", "--pref-batch-size", "8", "--warmup-steps", "1",
        "--max-timestep", "64"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A store with one dataset, a preference set, a model, a reward model and a label file."""
    root = tmp_path_factory.mktemp("failures")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
    ep = behaviour_episodes(12, seed=1)
    write_minari("oppo-sb/pointgoal/medium-v0", ep["observations"], ep["actions"],
                 ep["rewards"], env="oppo_sb/PointGoal-v0", ref_min_score=-38.0,
                 ref_max_score=-9.0)
    for args in (["label", DATASET, "--queries", "40", "--segment-len", "5", "-o",
                  root / "prefs"],
                 ["train", "-d", DATASET, "-p", root / "prefs", "--steps", "2",
                  "--eval-episodes", "0", "-o", root / "model.zip", *TINY],
                 ["relabel", DATASET, "-p", root / "prefs", "--steps", "2", "--hidden", "8",
                  "--save-model", root / "reward.zip"]):
        out = invoke(*args)
        assert out.exit_code == 0, out.output
    np.savez(root / "labels.npz", indices_1=np.array([0, 5]), indices_2=np.array([10, 2]),
             human_label=np.array([1, 0]))
    (root / "notes.pkl").write_bytes(b"labels are in the spreadsheet\n")
    yield root
    mp.undo()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def snapshot(*folders: Path) -> dict[str, str]:
    """Every file under the folders (hidden ones too) -> its content's hash."""
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for folder in folders
            for p in sorted(folder.rglob("*")) if p.is_file()}


def one_line_failure(out, message: str) -> None:
    assert out.exit_code == 2, out.output
    assert message in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.output


# Each command fails late (after reading its inputs or training) onto an existing output.
LATE_FAILURES = {
    "train diverges": (["train", "-d", DATASET, "-p", "{root}/prefs", "--steps", "30",
                        "--learning-rate", "1e30", "--eval-episodes", "0", "-o",
                        "{root}/model.zip", *TINY], "training diverged at step"),
    "train on a bigger context": (["train", "-d", DATASET, "-p", "{root}/prefs", "--steps",
                                   "1", "-o", "{root}/model.zip", "--max-segment-len", "4",
                                   "--context-len", "4"], "exceed max_segment_len=4"),
    "label too long segments": (["label", DATASET, "--segment-len", "500", "-o",
                                 "{root}/prefs"], "no episode has 500 steps"),
    "import-labels out of range": (["import-labels", "{root}/labels.npz", "-d", DATASET, "--length",
                              "4000", "-o", "{root}/prefs"], "4000"),
    "import-labels without --length": (["import-labels", "{root}/labels.npz", "-d", DATASET,
                                        "-o", "{root}/prefs"],
                                       "give their segment length with --length"),
    "import-labels of a file it cannot read": (
        ["import-labels", "{root}/notes.pkl", "-d", DATASET, "-o", "{root}/prefs"],
        "notes.pkl is not a label file oppo-sb reads (unpickling failed"),
    "relabel, preferences of another dataset": (
        ["relabel", DATASET, "-p", "{root}/other.zip", "--steps", "2", "--save-model",
         "{root}/reward.zip", "--output-id", "oppo-sb/pointgoal/medium-x-v0"],
        "made for dataset"),
    "build onto an existing dataset": (["datasets", "build", "pointgoal-medium"],
                                       "already exists locally"),
}


@pytest.mark.parametrize("case", LATE_FAILURES)
def test_a_failing_command_leaves_every_file_byte_identical(world, case):
    args, message = LATE_FAILURES[case]
    if "other.zip" in " ".join(args) and not (world / "other.zip").exists():
        meta = json.loads((world / "prefs" / "metadata.json").read_text())
        meta["dataset_id"] = "someone/else-v0"
        with zipfile.ZipFile(world / "other.zip", "w") as zf:
            zf.writestr("metadata.json", json.dumps(meta))
            zf.writestr("pairs.csv", (world / "prefs" / "pairs.csv").read_text())
    before = snapshot(world)
    out = invoke(*(a.format(root=world) if isinstance(a, str) else a for a in args))
    one_line_failure(out, message)
    assert snapshot(world) == before


@pytest.mark.parametrize("args, message", [
    (["label", DATASET, "--queries", "-1", "-o", "{root}/p2"], "--queries must be >= 1"),
    (["label", DATASET, "--queries", str(10**9), "-o", "{root}/p2"], "num_queries must be in"),
    (["label", DATASET, "--seed", "-3", "-o", "{root}/p2"], "--seed must be >= 0"),
    (["label", DATASET, "--horizon", "0", "-o", "{root}/p2"], "--horizon must be >= 1"),
    (["label", "-o", "{root}/p2"], "label needs a dataset"),
    (["label", DATASET, "-d", "minari:hopper-medium", "-o", "{root}/p2"], "two datasets given"),
    (["relabel", "-p", "{root}/prefs"], "relabel needs a dataset"),
    (["evaluate", "{root}/model.zip", "--episodes", "0"], "--episodes must be >= 1"),
    (["inspect", "{root}/model.zip", "--segments", "0"], "--segments must be >= 2"),
    (["evaluate", "{root}/model.zip", "--episodes", "1", "--env", "CartPole-v1"],
     "CartPole-v1 takes actions Discrete(2), the model gives Box("),
    (["relabel", DATASET, "-p", "{root}/prefs", "--steps", "0"], "--steps must be >= 1"),
    (["relabel", DATASET, "-p", "{root}/prefs", "--batch-size", "0"], "--batch-size"),
    (["relabel", DATASET, "-p", "{root}/prefs", "--learning-rate", "nan"], "--learning-rate"),
    (["relabel", DATASET, "-p", "{root}/prefs", "--scale", "log"], "--scale must be one of"),
    (["datasets", "build", "pointgoal-random", "--random-steps", "-5"], "random_steps must"),
    (["datasets", "build", "pointgoal-random", "--n-envs", "0"], "n_envs must be"),
    (["datasets", "demos", "Lift", "--episodes", "0"], "--episodes must be >= 1"),
    (["train", "--steps", "1", "--checkpoint-freq", "-1"], "--checkpoint-freq must be >= 0"),
    (["train", "--steps", "1", "--checkpoint-every", "-5"], "--checkpoint-every must be >= 0"),
    (["train", "--steps", "1", "--device", "tpu"], "unknown device 'tpu'"),
    (["train", "--steps", "1", "--precision", "fp8"], "precision must be one of"),
    (["train", "--steps", "1", "--alpha", "inf"], "alpha must be a finite number"),
    (["train", "-d", DATASET, "-p", "{root}/prefs", "--resume", "{root}/model.zip", "-o",
      "{root}/m.zip", "--steps", "5", "-d", "minari:oppo-sb/pointgoal/medium-rpsi-v0"],
     "--resume continues training on the model's dataset"),
])
def test_bad_options_are_refused_before_any_work(world, args, message):
    before = snapshot(world)
    one_line_failure(invoke(*(a.format(root=world) for a in args)), message)
    assert snapshot(world) == before


def test_inspect_on_a_dataset_of_another_task_names_the_sizes(world):
    ep = behaviour_episodes(3, seed=2)
    wide = [np.concatenate([o, o[:, :1]], axis=1) for o in ep["observations"]]  # 3 numbers
    write_minari("oppo-sb/pointgoal/wide-v0", wide, ep["actions"], ep["rewards"], env=None,
                 spaces=(gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
                         gym.spaces.Box(-1, 1, (2,), np.float32)))
    one_line_failure(invoke("inspect", world / "model.zip", "-d",
                            "minari:oppo-sb/pointgoal/wide-v0"),
                     "observations of size 3 and actions of size 2, the model 2 and 2; inspect "
                     "the model on a dataset of its task")


def test_outputs_of_the_wrong_kind_are_refused_before_work(world, tmp_path):
    (tmp_path / "afile").write_text("x")
    one_line_failure(invoke("label", DATASET, "-o", tmp_path / "afile"), "not a preference set")
    (tmp_path / "adir.zip").mkdir()
    one_line_failure(invoke("train", "--steps", "1", "-o", tmp_path / "adir.zip"),
                     "is a folder")
    one_line_failure(invoke("inspect", world / "model.zip", "--plot", tmp_path),
                     "is a folder")
    one_line_failure(invoke("train", "--steps", "1", "-o", tmp_path / "afile" / "m.zip"),
                     "cannot write in")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir.zip", "afile"]


def test_read_only_folders_are_refused_before_work(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as a user who can write anywhere")
        one_line_failure(invoke("train", "--steps", "1", "-o", locked / "m.zip"),
                         "cannot write in")
        one_line_failure(invoke("label", DATASET, "-o", locked / "p"), "cannot write in")
    finally:
        locked.chmod(0o700)


def test_a_relabel_run_overwrites_a_set_only_when_it_succeeds(world, tmp_path):
    """label onto an existing set replaces it whole; a failed label leaves no temp files."""
    target = tmp_path / "set"
    assert invoke("label", DATASET, "--queries", "10", "-o", target).exit_code == 0
    first = snapshot(target)
    assert invoke("label", DATASET, "--queries", "12", "--seed", "1", "-o", target
                  ).exit_code == 0
    assert snapshot(target) != first and len((target / "pairs.csv").read_text().split()) == 13
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


@pytest.mark.parametrize("name, content, message", [
    ("binary.yaml", b"\xff\xfe\x00\x01z_dim: 4", "is not valid YAML text"),
    ("types.yaml", b"z_dim: '8'\n", "z_dim must be a positive integer"),
    ("no.yaml", b"normalize_states: 'no'\n", "normalize_states must be true or false"),
    ("nan.yaml", b"learning_rate: .nan\n", "learning_rate must be a finite number"),
    ("list.yaml", b"- 1\n- 2\n", "must hold a mapping"),
])
def test_config_files_of_the_wrong_kind(tmp_path, name, content, message):
    (tmp_path / name).write_bytes(content)
    keep = tmp_path / "keep.zip"
    keep.write_bytes(b"earlier")
    one_line_failure(invoke("train", "--steps", "0", "-c", tmp_path / name, "-o", keep),
                     message)
    assert keep.read_bytes() == b"earlier"


def _set_with(root: Path, target: Path, metadata=None, files=None) -> Path:
    meta = json.loads((root / "prefs" / "metadata.json").read_text())
    meta.update(metadata or {})
    contents = {"metadata.json": json.dumps(meta).encode(),
                "pairs.csv": (root / "prefs" / "pairs.csv").read_bytes(), **(files or {})}
    target.mkdir()
    for name, blob in contents.items():
        if blob is not None:
            (target / name).write_bytes(blob)
    return target


@pytest.mark.parametrize("metadata, files, message", [
    ({}, {"pairs.csv": "y,x\n".encode("utf-16")}, "not UTF-8"),
    ({}, {"pairs.csv": None, "pairs.npz": b"not a zip at all"}, "not a readable .npz"),
    ({"dataset_total_steps": "many"}, {}, "dataset_total_steps must be a whole number"),
    ({"dataset_total_episodes": None}, {}, "dataset_total_episodes must be a whole number"),
    ({}, {"pairs.csv": b"episode_id_i,start_i,episode_id_j,start_j,length,y\n"
          b"99999999999999999999999,0,1,0,5,1\n"}, "is not an integer"),
    ({"teacher": json.loads("[" * 40 + "]" * 40)}, {}, "levels deep"),
])
def test_bad_preference_files_are_one_line(world, tmp_path, metadata, files, message):
    bad = _set_with(world, tmp_path / "bad", metadata, files)
    keep = tmp_path / "keep.zip"
    keep.write_bytes(b"earlier")
    one_line_failure(invoke("train", "-d", DATASET, "-p", bad, "--steps", "0", "-o", keep,
                            *TINY), message)
    assert keep.read_bytes() == b"earlier"


@pytest.mark.parametrize("save, message", [
    (lambda p: np.save(p, np.array([object()], dtype=object), allow_pickle=True),
     "not a .npy array of numbers"),
    (lambda p: p.write_bytes(b"garbage"), "not a .npy array of numbers"),
    (lambda p: np.save(p, np.array(["a", "b"])), "must hold one array of numbers"),
    (lambda p: np.save(p, np.zeros(7)), "a context must be 4 finite numbers"),
    (lambda p: np.save(p, np.full(4, np.nan)), "a context must be 4 finite numbers"),
])
def test_bad_context_files(world, tmp_path, save, message):
    save(tmp_path / "z.npy")
    one_line_failure(invoke("evaluate", world / "model.zip", "--episodes", "1", "--context",
                            tmp_path / "z.npy"), message)


def test_debug_keeps_the_traceback(world, tmp_path):
    (tmp_path / "z.npy").write_bytes(b"garbage")
    out = invoke("--debug", "evaluate", world / "model.zip", "--context", tmp_path / "z.npy")
    assert out.exit_code == 2 and "Traceback" in out.stderr


def test_an_unexpected_error_is_still_one_line(world, monkeypatch):
    import oppo_sb.cli.main as cli

    def broken(*_: object) -> None:
        raise KeyError("internal")

    monkeypatch.setattr(cli, "_dataset", broken)
    one_line_failure(invoke("label", DATASET, "-o", world / "p3"), "unexpected KeyError")
    assert not (world / "p3").exists()


def test_a_damaged_local_dataset_is_one_line(tmp_path, minari_store):
    ep = behaviour_episodes(3, seed=0)
    write_minari("oppo-sb/pointgoal/broken-v0", ep["observations"], ep["actions"],
                 ep["rewards"], env="oppo_sb/PointGoal-v0")
    for h5 in minari_store.rglob("*.hdf5"):
        h5.write_bytes(h5.read_bytes()[:200])
    one_line_failure(invoke("label", "minari:oppo-sb/pointgoal/broken-v0", "-o",
                            tmp_path / "p"), "damaged")
