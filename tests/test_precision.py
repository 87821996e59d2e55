"""Precision chosen per machine: bf16 where the hardware has it, fp32 elsewhere, either way
fp32 weights, and model files that move between the two."""

import numpy as np
import pytest
import torch
from stable_baselines3.common.logger import configure

import oppo_sb.device
from oppo_sb import OPPO, OPPOError
from oppo_sb.device import acting_precision, resolve_device, resolve_precision
from tests.conftest import TINY

CPU = torch.device("cpu")


@pytest.fixture()
def bf16_cpu(monkeypatch):
    """Pretend this CPU has AMX: bf16 arithmetic is the same, only slower, without it."""
    monkeypatch.setattr(oppo_sb.device, "_cpu_flags", lambda: frozenset({"amx_bf16"}))


@pytest.mark.parametrize(("flags", "expected"), [({"amx_bf16", "avx2"}, "bf16"),
                                                 ({"avx512_bf16"}, "bf16"),
                                                 ({"avx2", "avx512f"}, "fp32"), (set(), "fp32")])
def test_auto_picks_bf16_only_where_the_cpu_has_it(monkeypatch, flags, expected):
    monkeypatch.setattr(oppo_sb.device, "_cpu_flags", lambda: frozenset(flags))
    assert resolve_precision("auto", CPU) == expected
    assert resolve_precision("fp32", CPU) == "fp32"


@pytest.mark.parametrize(("flags", "expected"), [
    ("fpu avx2 avx512f avx512_bf16", "AMD EPYC (CPU family 25; AVX2, AVX-512, AVX512-BF16)"),
    ("fpu avx2", "AMD EPYC (CPU family 25; AVX2)"), ("fpu", "AMD EPYC (CPU family 25)")])
def test_the_cpu_is_named_by_model_family_and_units(monkeypatch, flags, expected):
    info = {"processor": "0", "model name": "AMD EPYC", "cpu family": "25", "flags": flags}
    monkeypatch.setattr(oppo_sb.device, "_cpuinfo", lambda: info)
    assert oppo_sb.device.cpu_description() == expected


def test_bf16_without_hardware_support_is_one_line_naming_auto(monkeypatch):
    monkeypatch.setattr(oppo_sb.device, "_cpu_flags", lambda: frozenset({"avx2"}))
    with pytest.raises(OPPOError, match="no AMX or AVX512-BF16.*precision='auto'"):
        resolve_precision("bf16", CPU)
    with pytest.raises(OPPOError, match="precision must be one of auto, fp32, bf16"):
        resolve_precision("fp16", CPU)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_a_gpu_is_one_line():
    with pytest.raises(OPPOError, match="no CUDA GPU.*device='cpu'"):
        resolve_device("cuda")


def test_unknown_device_is_one_line():
    with pytest.raises(OPPOError, match="unknown device 'foo'"):
        resolve_device("foo")


def test_bf16_training_keeps_fp32_weights_and_loads_in_fp32(bf16_cpu, env, dataset, prefs,
                                                            tmp_path):
    model = OPPO(env, config=TINY, seed=0, device="cpu", precision="bf16")
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    model.learn(dataset, prefs, total_steps=20, log_interval=10)
    assert model.precision == model.trained_precision == "bf16"
    tensors = [*model.encoder.parameters(), *model.policy.parameters(), model.z_star]
    tensors += [v for s in model.optimizer.state.values() for v in s.values() if v.ndim]
    assert all(t.dtype == torch.float32 for t in tensors)
    log = (tmp_path / "log" / "progress.csv").read_text().splitlines()
    assert "train/precision" in log[0].split(",") and "bf16" in log[1]

    obs = np.random.default_rng(0).uniform(-1, 1, (3, 2)).astype(np.float32)
    bf16_actions, _ = model.predict(obs, episode_start=True)
    model.save(tmp_path / "m.zip")
    loaded = OPPO.load(tmp_path / "m.zip", precision="fp32")
    assert loaded.precision == "fp32" and loaded.trained_precision == "bf16"
    fp32_actions, _ = loaded.predict(obs, episode_start=True)
    assert not np.array_equal(fp32_actions, bf16_actions)  # bf16 really ran
    np.testing.assert_allclose(fp32_actions, bf16_actions, atol=0.05)
    again = OPPO.load(tmp_path / "m.zip", precision="bf16")
    np.testing.assert_array_equal(again.predict(obs, episode_start=True)[0], bf16_actions)


def test_fp32_model_acts_alike_in_bf16(bf16_cpu, env, dataset, prefs, tmp_path):
    trained = OPPO(env, config=TINY, seed=0, device="cpu", precision="fp32")
    trained.learn(dataset, prefs, total_steps=20, log_interval=0)
    trained.save(tmp_path / "m.zip")
    obs = np.random.default_rng(1).uniform(-1, 1, (4, 2)).astype(np.float32)
    bf16 = OPPO.load(tmp_path / "m.zip", precision="bf16")
    assert bf16.trained_precision == "fp32"
    np.testing.assert_allclose(bf16.predict(obs, episode_start=True)[0],
                               trained.predict(obs, episode_start=True)[0], atol=0.05)


def test_auto_acts_in_bf16_only_on_products_big_enough_to_pay():
    paper = dict(tokens=59, width=128)  # K 20: 3K - 1 tokens per action
    assert acting_precision("bf16", CPU, 1, **paper) == "fp32"
    assert acting_precision("bf16", CPU, 16, **paper) == "bf16"
    assert acting_precision("bf16", CPU, 64, tokens=59, width=64) == "bf16"
    assert acting_precision("fp32", CPU, 64, **paper) == "fp32"
    assert acting_precision("bf16", torch.device("cuda"), 1, **paper) == "bf16"


def test_auto_predicts_small_batches_in_fp32_and_large_ones_in_bf16(bf16_cpu, env, dataset,
                                                                   prefs, tmp_path,
                                                                   monkeypatch):
    trained = OPPO(env, config=TINY, seed=0, device="cpu", precision="fp32")
    trained.learn(dataset, prefs, total_steps=20, log_interval=0)
    trained.save(tmp_path / "m.zip")
    obs = np.random.default_rng(2).uniform(-1, 1, (4, 2)).astype(np.float32)
    fp32 = OPPO.load(tmp_path / "m.zip", precision="fp32").predict(obs, episode_start=True)[0]
    bf16 = OPPO.load(tmp_path / "m.zip", precision="bf16").predict(obs, episode_start=True)[0]
    assert not np.array_equal(fp32, bf16)
    auto = OPPO.load(tmp_path / "m.zip")
    assert auto.precision == "bf16"  # what it would train in here
    np.testing.assert_array_equal(auto.predict(obs, episode_start=True)[0], fp32)
    monkeypatch.setattr(oppo_sb.device, "BF16_ACTING_MIN_WORK", 0)  # every batch big enough
    np.testing.assert_array_equal(auto.predict(obs, episode_start=True)[0], bf16)
