"""Generated bad input: configs, preference sets and model-file fields either work or fail
with one OPPOError line (exit 2 and one stderr line from the CLI), writing nothing."""

import json
import zipfile
from dataclasses import fields

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from oppo_sb import OPPO, OPPOConfig, OPPOError, PreferenceSet
from oppo_sb.cli.main import app

FUZZ = settings(max_examples=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-3, 3), st.integers(-2**70, 2**70),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6))
JSON = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=4), inner, max_size=3)),
    max_leaves=8)
CONFIG_FIELDS = [f.name for f in fields(OPPOConfig)]


def one_line(exc: BaseException) -> None:
    assert isinstance(exc, OPPOError), f"{type(exc).__name__}: {exc}"
    assert str(exc).strip() and "\n" not in str(exc)


@FUZZ
@given(st.dictionaries(st.sampled_from([*CONFIG_FIELDS, "z-dim", "lr"]), JSON, max_size=4))
def test_configs_are_valid_or_one_line(values):
    try:
        cfg = OPPOConfig.from_dict(values)
    except Exception as exc:
        one_line(exc)
        return
    for f in fields(cfg):  # whatever was accepted has the field's type and a finite value
        value = getattr(cfg, f.name)
        assert type(value).__name__ == str(f.type) or (str(f.type) == "float"
                                                       and type(value) is int)
        if isinstance(value, float):
            assert np.isfinite(value)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    from oppo_sb.envs import toy_dataset
    from oppo_sb.preferences import scripted_preferences
    from tests.conftest import TINY

    root = tmp_path_factory.mktemp("fuzz")
    data = toy_dataset(12, seed=0)
    prefs = scripted_preferences(data, 30, 5, seed=0)
    prefs.save(root / "prefs")
    model = OPPO(data.observation_space, data.action_space, TINY, seed=0, device="cpu")
    model.learn(data, prefs, total_steps=2, log_interval=0)
    model.save(root / "model.zip")
    return root, data


def _mutated_set(root, target, metadata_key, metadata_value, cell, text, cut):
    meta = json.loads((root / "prefs" / "metadata.json").read_text())
    if metadata_key is not None:
        meta[metadata_key] = metadata_value
    rows = [line.split(",") for line in (root / "prefs" / "pairs.csv").read_text().splitlines()]
    if cell is not None:
        row, column = cell[0] % len(rows), cell[1] % len(rows[0])
        rows[row][column] = text
    pairs = "\n".join(",".join(r) for r in rows).encode()
    with zipfile.ZipFile(target, "w") as zf:
        zf.writestr("metadata.json", json.dumps(meta))
        zf.writestr("pairs.csv", pairs)
    if cut is not None:  # a truncated or damaged download
        blob = target.read_bytes()
        target.write_bytes(blob[:cut % len(blob)])
    return target


SET_CHANGES = (st.one_of(st.none(), st.sampled_from(
    ["format", "version", "source", "dataset_id", "dataset_total_episodes",
     "dataset_total_steps", "teacher"])), JSON,
    st.one_of(st.none(), st.tuples(st.integers(0, 40), st.integers(0, 6))),
    st.text(alphabet=st.characters(codec="utf-8", exclude_characters=",\n\r"), max_size=8),
    st.one_of(st.none(), st.integers(0, 10**6)))


@FUZZ
@given(*SET_CHANGES)
def test_preference_sets_load_and_validate_or_fail_in_one_line(saved, tmp_path_factory, key,
                                                               value, cell, text, cut):
    root, data = saved
    path = _mutated_set(root, tmp_path_factory.mktemp("set") / "p.zip", key, value, cell, text,
                        cut)
    try:
        PreferenceSet.load(path).validate(data)
    except Exception as exc:
        one_line(exc)


@settings(FUZZ, max_examples=12)
@given(*SET_CHANGES)
def test_train_on_a_bad_set_is_exit_2_and_keeps_the_old_model(saved, tmp_path_factory, key,
                                                              value, cell, text, cut):
    root, _ = saved
    work = tmp_path_factory.mktemp("cli")
    path = _mutated_set(root, work / "p.zip", key, value, cell, text, cut)
    keep = work / "keep.zip"
    keep.write_bytes(b"an earlier model")
    out = CliRunner().invoke(app, ["train", "-p", str(path), "--steps", "0", "--eval-episodes",
                                   "0", "-o", str(keep), "--context-len", "5",
                                   "--max-timestep", "64"])
    if out.exit_code == 0:  # the change left a valid set (for the embedded PointGoal data)
        return
    assert out.exit_code == 2 and len(out.stderr.strip().splitlines()) == 1, out.output
    assert out.stderr.startswith("error: ") and "unexpected" not in out.stderr, out.stderr
    assert keep.read_bytes() == b"an earlier model"
    assert sorted(p.name for p in work.iterdir()) == ["keep.zip", "p.zip"]


MODEL_FIELDS = ["config", "observation_space", "env_observation_space", "action_space",
                "state_mean", "state_std", "stats_fitted", "num_timesteps", "seed", "dataset_id",
                "env_id", "ref_scores", "rng_state", "trained_precision", "format_version",
                "kind"]


@FUZZ
@given(st.sampled_from(MODEL_FIELDS), st.one_of(JSON, st.none()), st.booleans())
def test_model_file_fields_load_or_fail_in_one_line(saved, tmp_path_factory, key, value,
                                                    nested):
    root, data = saved
    with zipfile.ZipFile(root / "model.zip") as zf:
        entries = {n: zf.read(n) for n in zf.namelist()}
    header = json.loads(entries["data"])
    if nested and isinstance(header.get(key), dict) and header[key]:
        inner = sorted(header[key])[len(str(value)) % len(header[key])]
        header[key][inner] = value  # one field inside the config, a space or the RNG state
    else:
        header[key] = value
    entries["data"] = json.dumps(header).encode()
    path = tmp_path_factory.mktemp("model") / "m.zip"
    with zipfile.ZipFile(path, "w") as zf:
        for name, blob in entries.items():
            zf.writestr(name, blob)
    try:
        model = OPPO.load(path, device="cpu")
    except Exception as exc:
        one_line(exc)
        return
    action, _ = model.predict(data.observations[0])  # what loads must act finitely
    assert np.isfinite(action).all()


ARRAYS = st.one_of(
    JSON, st.builds(np.zeros, st.lists(st.integers(0, 6), max_size=3).map(tuple)),
    st.builds(lambda n, v: np.full(n, v), st.integers(0, 4),
              st.floats(allow_nan=True, allow_infinity=True)))


@FUZZ
@given(st.integers(0, 5), st.one_of(st.none(), ARRAYS), st.integers(0, 4), ARRAYS,
       st.one_of(st.none(), st.booleans(), ARRAYS))
def test_predict_acts_or_fails_in_one_line(saved, replace_obs, obs, slot, part, start):
    """A valid observation and state with one piece replaced by generated junk."""
    root, data = saved
    model = OPPO.load(root / "model.zip", device="cpu")
    observation = data.observations[:2]
    _, state = model.predict(observation, episode_start=True)
    if slot < 4:
        state = tuple(part if k == slot else a for k, a in enumerate(state))
    kept = model._history.copy() if model._history is not None else None
    try:
        action, _ = model.predict(observation if replace_obs else obs, state, start)
    except Exception as exc:
        one_line(exc)
        return
    assert np.isfinite(action).all() and action.shape[-1] == data.act_dim
    if slot < 4:  # a changed state is the caller's: the model's own history stays as it was
        np.testing.assert_array_equal(model._history.observations, kept.observations)
