import pytest

from oppo_sb import OPPOConfig, OPPOError


def test_defaults_are_the_papers_appendix_but_alpha_the_measured_one():
    cfg = OPPOConfig()
    assert (cfg.context_len, cfg.batch_size, cfg.n_layer, cfg.embed_dim) == (20, 64, 3, 128)
    assert (cfg.encoder_heads, cfg.policy_heads, cfg.z_dim) == (2, 1, 16)
    assert (cfg.alpha, cfg.beta, cfg.margin, cfg.z_star_lr) == (0.1, 0.1, 1.0, 1e-3)
    assert (cfg.learning_rate, cfg.weight_decay, cfg.grad_clip) == (1e-4, 1e-4, 0.25)
    assert (cfg.warmup_steps, cfg.dropout, cfg.activation) == (10_000, 0.1, "relu")


def test_round_trips_through_a_dict():
    cfg = OPPOConfig(z_dim=8, alpha=0.5)
    assert OPPOConfig.from_dict(cfg.to_dict()) == cfg


def test_integers_are_accepted_for_float_fields():
    assert OPPOConfig.from_dict({"alpha": 0}).alpha == 0.0


@pytest.mark.parametrize("changes, match", [
    ({"z_dim": 0}, "z_dim"),
    ({"alpha": -1.0}, "alpha"),
    ({"activation": "tanh"}, "activation"),
    ({"embed_dim": 30, "encoder_heads": 4}, "divisible"),
    ({"dropout": 1.0}, "dropout"),
])
def test_rejects_bad_values(changes, match):
    with pytest.raises(OPPOError, match=match):
        OPPOConfig(**changes)


def test_unknown_fields_are_named():
    with pytest.raises(OPPOError, match="unknown config field.*zdim"):
        OPPOConfig.from_dict({"zdim": 8})


def test_benchmark_configs_are_the_appendix_values():
    from pathlib import Path

    import yaml

    files = sorted(Path(__file__).parent.parent.glob("benchmarks/configs/*.yaml"))
    assert len(files) == 6
    for path in files:
        # The benchmarks run the paper's configuration; the library differs only in alpha,
        # and the appendix gives HalfCheetah a z of 8.
        z_dim = 8 if path.name.startswith("halfcheetah") else 16
        assert OPPOConfig.from_dict(yaml.safe_load(path.read_text())) \
            == OPPOConfig(alpha=0.5, z_dim=z_dim)
