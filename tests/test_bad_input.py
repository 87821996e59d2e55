"""Bad input reaching ``learn`` fails with one clear line, before any training happens."""

import json

import numpy as np
import pytest

from oppo_sb import OPPOError, PreferenceSet, TrajectoryDataset, scripted_preferences


def test_empty_preference_set(model, dataset, prefs):
    with pytest.raises(OPPOError, match="preference set is empty"):
        model.learn(dataset, prefs.subset(np.zeros(len(prefs), bool)), total_steps=1)
    assert model.num_timesteps == 0


def test_preferences_for_another_dataset(model, dataset, prefs):
    other = PreferenceSet(dict(prefs.pairs), {**prefs.metadata, "dataset_id": "a/b-v0"})
    with pytest.raises(OPPOError, match="made for dataset 'a/b-v0'"):
        model.learn(dataset, other, total_steps=1)


def test_preference_segments_longer_than_allowed(model, dataset, prefs):
    long = prefs.subset(np.arange(len(prefs)))
    long.pairs["length"][:] = 25
    long.pairs["start_i"][:] = 0
    long.pairs["start_j"][:] = 0
    with pytest.raises(OPPOError, match="exceed max_segment_len=20"):
        model.learn(dataset, long, total_steps=1)


def test_missing_preference_path(model, dataset, tmp_path):
    with pytest.raises(OPPOError, match="does not exist"):
        model.learn(dataset, tmp_path / "nope", total_steps=1)


def test_unknown_dataset_alias(model, prefs):
    with pytest.raises(OPPOError, match="unknown dataset alias 'hopper-mediocre'"):
        model.learn("minari:hopper-mediocre", prefs, total_steps=1)
    with pytest.raises(OPPOError, match="'hopper-mediun' \\(did you mean 'hopper-medium'\\?\\)"):
        model.learn("minari:hopper-mediun", prefs, total_steps=1)


def test_sb3_style_learn_without_data_names_what_is_missing(model, dataset):
    with pytest.raises(OPPOError, match="learn needs the dataset and preferences: OPPO "
                       "learns offline"):
        model.learn(total_timesteps=10)
    with pytest.raises(OPPOError, match=r"learn needs the preferences: .*scripted_preferences"):
        model.learn(dataset, total_steps=10)
    assert model.num_timesteps == 0


def test_all_tie_preferences(model, dataset, prefs):
    ties = prefs.subset(np.arange(len(prefs)))
    ties.pairs["y"][:] = 0.5
    with pytest.raises(OPPOError, match=r"every preference pair is a tie .*horizon=H"):
        model.learn(dataset, ties, total_steps=1)
    assert model.num_timesteps == 0
    from oppo_sb.reward import RewardModel

    reward = RewardModel.for_dataset(dataset, hidden=(8,), seed=0, device="cpu")
    with pytest.raises(OPPOError, match="every preference pair is a tie"):
        reward.fit(dataset, ties, steps=1)


def test_inf_in_dataset():
    with pytest.raises(OPPOError, match="actions contain NaN or inf"):
        TrajectoryDataset([np.zeros((3, 2))], [np.array([[0.0, np.inf]] * 3)])


def test_wrong_kind_of_dataset(model, prefs):
    with pytest.raises(OPPOError, match="cannot read a dataset from int"):
        model.learn(3, prefs, total_steps=1)


def test_non_integer_steps_and_bad_seeds_are_one_line(env, dataset, prefs):
    from oppo_sb import OPPO
    from tests.conftest import TINY

    with pytest.raises(OPPOError, match="total_steps must be an integer >= 0, got '5'"):
        OPPO(env, config=TINY, seed=0).learn(dataset, prefs, total_steps="5")
    for seed in (-1, 2**32, 1.5):
        with pytest.raises(OPPOError, match="seed must be an integer"):
            OPPO(env, config=TINY, seed=seed)
    with pytest.raises(OPPOError, match="segment_len must be >= 1"):
        scripted_preferences(dataset, 10, segment_len=0)


def _rewrite_model(source, target, change_data=None, change_weights=None):
    """Copy a model file, changing its data entry and / or its weights."""
    import json
    import zipfile

    from safetensors.torch import load, save

    with zipfile.ZipFile(source) as zf:
        entries = {n: zf.read(n) for n in zf.namelist()}
    if change_data is not None:
        data = json.loads(entries["data"])
        change_data(data)
        entries["data"] = json.dumps(data).encode()
    if change_weights is not None:
        weights = load(entries["weights.safetensors"])
        change_weights(weights)
        entries["weights.safetensors"] = save(weights)
    with zipfile.ZipFile(target, "w") as zf:
        for name, blob in entries.items():
            zf.writestr(name, blob)
    return target


@pytest.mark.parametrize("change_data, change_weights, message", [
    (None, lambda w: w["z_star"].fill_(float("nan")), "weight z_star holds NaN or inf"),
    (lambda d: d.update(state_std=[0.0] * len(d["state_std"])), None,
     "state_std must be a list of"),
    (lambda d: d.update(state_mean=d["state_mean"][:-1]), None, "state_mean must be a list of"),
    (lambda d: d.update(num_timesteps="12"), None, "num_timesteps must be a whole number"),
    (lambda d: d.update(stats_fitted="yes"), None, "stats_fitted must be true or false"),
    (lambda d: d["observation_space"].update(low=[0.0]), None, "observation_space must be"),
    (lambda d: d.update(env_id=["x"]), None, "env_id must be null or a string"),
    (lambda d: d.update(env_observation_space={"type": "Set"}), None,
     "env_observation_space must be null or a space"),
    (lambda d: d.update(env_observation_space={"type": "Dict", "spaces": [
        ["a", {**d["observation_space"], "shape": [1], "low": [0], "high": [1]}]]}), None,
     "env_observation_space does not flatten to observation_space"),
    (lambda d: d["config"].update(alpha=-1), None, "alpha must be a finite number >= 0"),
    (lambda d: d.update(rng_state=json.loads("[" * 50 + "]" * 50)), None, "levels deep"),
    (lambda d: d.pop("seed"), None, "lacks the field 'seed'"),
    (lambda d: d["rng_state"].update(bit_generator="Nope"), None, "model layout"),
])
def test_model_files_are_checked_field_by_field(trained, tmp_path, change_data,
                                                change_weights, message):
    from oppo_sb import OPPO

    source = trained.save(tmp_path / "m.zip")
    bad = _rewrite_model(source, tmp_path / "bad.zip", change_data, change_weights)
    with pytest.raises(OPPOError, match=message) as info:
        OPPO.load(bad)
    assert "\n" not in str(info.value)


def test_training_that_diverges_names_the_step_and_the_loss(env, dataset, prefs):
    from oppo_sb import OPPO
    from tests.conftest import TINY

    model = OPPO(env, config=TINY.replace(learning_rate=1e30, warmup_steps=1), seed=0)
    with pytest.raises(OPPOError, match=r"training diverged at step \d+: \w+ is (nan|inf)"):
        model.learn(dataset, prefs, total_steps=50, log_interval=0)


def test_bad_contexts_and_configs_are_one_line(trained):
    for z in ("abc", [object()] * 4, np.full(4, np.inf), np.zeros(5)):
        with pytest.raises(OPPOError, match="a context must be 4 finite numbers"):
            trained.set_context(z)
    from oppo_sb import OPPOConfig
    for field, value in (("beta", float("nan")), ("margin", float("inf")), ("dropout", "0.1"),
                         ("clip_per_network", 1), ("warmup_steps", -1), ("init", None)):
        with pytest.raises(OPPOError, match=f"config field {field}"):
            OPPOConfig(**{field: value})


def test_preference_archives_are_read_by_exact_path(prefs, tmp_path):
    import zipfile

    folder = prefs.save(tmp_path / "set")
    meta, pairs = ((folder / n).read_bytes() for n in ("metadata.json", "pairs.csv"))
    with zipfile.ZipFile(tmp_path / "foldered.zip", "w") as zf:  # as `zip -r` of a folder makes
        zf.writestr("set/metadata.json", meta)
        zf.writestr("set/pairs.csv", pairs)
    assert len(PreferenceSet.load(tmp_path / "foldered.zip")) == len(prefs)
    with zipfile.ZipFile(tmp_path / "smuggled.zip", "w") as zf:
        zf.writestr("metadata.json", meta)
        zf.writestr("elsewhere/deep/pairs.csv", pairs)
    with pytest.raises(OPPOError, match="has no pairs.csv"):
        PreferenceSet.load(tmp_path / "smuggled.zip")
    with zipfile.ZipFile(tmp_path / "two.zip", "w") as zf:
        for root in ("a/", "b/"):
            zf.writestr(root + "metadata.json", meta)
            zf.writestr(root + "pairs.csv", pairs)
    with pytest.raises(OPPOError, match="holds 2 preference sets"):
        PreferenceSet.load(tmp_path / "two.zip")
    (folder / "pairs.npz").write_bytes(b"ignored: pairs.csv comes first")
    (folder / "notes.bin").write_bytes(b"\xff" * 10)  # never read
    assert len(PreferenceSet.load(folder)) == len(prefs)
