"""The algorithm: losses, one training iteration, determinism, the OPPO-a ablation."""

import numpy as np
import pytest
import torch

from oppo_sb import OPPO, OPPOError
from oppo_sb.oppo import him_loss, norm_loss, order_pairs, preference_loss
from tests.conftest import TINY


def test_triplet_loss_matches_its_definition():
    z_star = torch.tensor([0.0, 0.0])
    z_pos = torch.tensor([[1.0, 0.0], [3.0, 0.0]])
    z_neg = torch.tensor([[2.0, 0.0], [0.0, 1.0]])
    loss = preference_loss(z_star, z_pos, z_neg, torch.ones(2), margin=1.0)
    assert loss.item() == pytest.approx(((1 - 2 + 1) + (3 - 1 + 1)) / 2)


def test_all_tie_batch_is_zero_and_finite():
    z = torch.randn(4, 3, requires_grad=True)
    z_pos, z_neg, w = order_pairs(z, z.flip(0), torch.full((4,), 0.5))
    loss = preference_loss(torch.zeros(3, requires_grad=True), z_pos, z_neg, w, 1.0)
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(z.grad).all()


def test_order_pairs_puts_the_preferred_segment_first():
    z_i, z_j = torch.zeros(3, 2), torch.ones(3, 2)
    z_pos, z_neg, w = order_pairs(z_i, z_j, torch.tensor([1.0, 0.0, 0.5]))
    assert z_pos[:, 0].tolist() == [1.0, 0.0, z_pos[2, 0].item()]
    assert z_neg[:, 0].tolist()[:2] == [0.0, 1.0]
    assert w.tolist() == [1.0, 1.0, 0.0]


def test_him_loss_ignores_padding():
    pred = torch.zeros(1, 3, 2)
    target = torch.tensor([[[100.0, 100.0], [1.0, 1.0], [1.0, 1.0]]])
    mask = torch.tensor([[False, True, True]])
    assert him_loss(pred, target, mask).item() == pytest.approx(1.0)


def test_norm_loss_is_zero_on_the_unit_shell():
    z = torch.nn.functional.normalize(torch.randn(5, 4), dim=-1)
    assert norm_loss(z).item() == pytest.approx(0.0, abs=1e-6)
    assert norm_loss(2 * z).item() == pytest.approx(1.0, abs=1e-5)


def test_training_lowers_the_reconstruction_loss(env, dataset, prefs):
    # PyTorch's init starts this tiny model far from the data's actions (GPT-2's starts at
    # about their variance, which this model does not beat within the test's budget).
    model = OPPO(env, config=TINY.replace(learning_rate=1e-3, init="torch"), seed=0,
                 device="cpu")
    torch.manual_seed(0)  # train_step's dropout draws from the global generator
    losses = [model.train_step(dataset, prefs)["him_loss"] for _ in range(160)]
    # averaged over batches, so one lucky minibatch cannot decide it; seeds 0-2 measured
    # ratios of 0.79, 0.78 and 0.72, an untrained model stays near 1
    assert np.mean(losses[-10:]) < 0.85 * np.mean(losses[:5])


def test_same_seed_gives_identical_weights(env, dataset, prefs):
    def run():
        m = OPPO(env, config=TINY, seed=3, device="cpu")
        m.learn(dataset, prefs, total_steps=15, log_interval=0)
        return m
    a, b = run(), run()
    for (name, pa), pb in zip(a.policy.state_dict().items(), b.policy.state_dict().values(),
                              strict=True):
        assert torch.equal(pa, pb), name
    assert torch.equal(a.z_star, b.z_star)
    c = OPPO(env, config=TINY, seed=4, device="cpu")
    assert not torch.equal(c.policy.head.weight, a.policy.head.weight)


def test_training_never_reads_rewards(env, dataset, prefs):
    import copy
    poisoned = copy.copy(dataset)
    poisoned.rewards = None
    m = OPPO(env, config=TINY, seed=0, device="cpu")
    m.learn(poisoned, prefs, total_steps=5, log_interval=0)


def test_oppo_a_gives_the_encoder_no_preference_gradient(env, dataset, prefs):
    def encoder_grad(alpha):
        m = OPPO(env, config=TINY.replace(alpha=alpha, beta=0.0, dropout=0.0), seed=0,
                 device="cpu")
        m._rng = np.random.default_rng(0)
        m.train_step(dataset, prefs)
        return m
    with_pm, without_pm = encoder_grad(0.5), encoder_grad(0.0)
    # With alpha = 0 the encoder still learns through the HIM loss, and z* still moves.
    start = OPPO(env, config=TINY, seed=0, device="cpu").z_star
    assert not torch.equal(without_pm.z_star, start)
    assert not torch.equal(with_pm.encoder.head.weight, without_pm.encoder.head.weight)


def test_z_star_moves_towards_preferred_segments(env, dataset, prefs):
    m = OPPO(env, config=TINY, seed=0, device="cpu")
    m.learn(dataset, prefs, total_steps=200, log_interval=0)
    data_prefs = prefs.subset(prefs["y"] != 0.5)
    seg_i, seg_j = m._pair_segments(dataset, data_prefs, np.arange(len(data_prefs)))
    z_i, z_j = m._encode_batch(seg_i), m._encode_batch(seg_j)
    z_pos, z_neg, _ = order_pairs(z_i, z_j, torch.as_tensor(data_prefs["y"]).float())
    nearer = ((z_pos - m.z_star).norm(dim=-1) < (z_neg - m.z_star).norm(dim=-1)).float().mean()
    assert nearer > 0.8


def test_warmup_is_linear(model, dataset, prefs):
    rates = []
    for _ in range(12):
        rates.append(model.train_step(dataset, prefs)["learning_rate"])
        model.num_timesteps += 1
    assert rates[0] == pytest.approx(TINY.learning_rate / 10)
    assert rates[4] == pytest.approx(TINY.learning_rate / 2)
    assert rates[-1] == pytest.approx(TINY.learning_rate)


def test_dataset_with_other_spaces_is_rejected(dataset, prefs):
    import gymnasium as gym
    m = OPPO(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (2,)), config=TINY)
    with pytest.raises(OPPOError, match="observations of size 2"):
        m.learn(dataset, prefs, total_steps=1)


def test_episodes_longer_than_max_timestep_are_rejected(env, dataset, prefs):
    m = OPPO(env, config=TINY.replace(max_timestep=10), seed=0)
    with pytest.raises(OPPOError, match="max_timestep"):
        m.learn(dataset, prefs, total_steps=1)


def test_unbounded_action_space_is_rejected():
    import gymnasium as gym
    with pytest.raises(OPPOError, match="bounded action space"):
        OPPO(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-np.inf, np.inf, (2,)))


def _losses(env, dataset, prefs, steps, **options):
    m = OPPO(env, config=TINY.replace(dropout=0.0, learning_rate=1e-3), seed=0, device="cpu",
             **options.pop("model", {}))
    if options.pop("plain_adamw", False):
        m.optimizer = torch.optim.AdamW(m.optimizer.param_groups[0]["params"], lr=1e-3,
                                        weight_decay=TINY.weight_decay)
    return np.array([[m.train_step(dataset, prefs)[k] for k in ("him_loss", "pm_loss")]
                     for _ in range(steps)])


def test_the_optimised_step_computes_what_the_plain_eager_step_does(env, dataset, prefs):
    # Same seed, same batches: the fused AdamW against PyTorch's for-loop AdamW.
    fused = _losses(env, dataset, prefs, 30)
    plain = _losses(env, dataset, prefs, 30, plain_adamw=True)
    np.testing.assert_allclose(fused, plain, rtol=1e-4, atol=1e-6)


def test_bf16_losses_stay_within_two_percent_of_fp32(env, dataset, prefs, monkeypatch):
    import oppo_sb.device
    monkeypatch.setattr(oppo_sb.device, "_cpu_flags", lambda: frozenset({"amx_bf16"}))
    fp32 = _losses(env, dataset, prefs, 5, model={"precision": "fp32"})
    bf16 = _losses(env, dataset, prefs, 5, model={"precision": "bf16"})
    assert not np.array_equal(fp32, bf16)
    np.testing.assert_allclose(bf16, fp32, rtol=0.02, atol=1e-3)


def test_gpt2_init_draws_weights_with_std_002_and_zero_biases(env):
    m = OPPO(env, config=TINY.replace(embed_dim=64), seed=0, device="cpu")
    fc = m.policy.body.blocks[0].mlp[0]
    assert abs(fc.weight.std().item() - 0.02) < 0.002 and torch.equal(fc.bias, torch.zeros(256))
    assert abs(m.encoder.embed.timestep.weight.std().item() - 0.02) < 0.002
    plain = OPPO(env, config=TINY.replace(embed_dim=64, init="torch"), seed=0, device="cpu")
    assert plain.policy.body.blocks[0].mlp[0].weight.std().item() > 0.05


def test_each_network_is_clipped_on_its_own(env, dataset, prefs):
    def clipped(per_network):
        m = OPPO(env, config=TINY.replace(clip_per_network=per_network, grad_clip=1e-3,
                                          dropout=0.0), seed=0, device="cpu")
        m._rng = np.random.default_rng(0)
        metrics = m.train_step(dataset, prefs)
        grads = [torch.linalg.vector_norm(torch.stack(
            [p.grad.norm() for p in net.parameters() if p.grad is not None])).item()
            for net in (m.encoder, m.policy)]
        return metrics, grads
    metrics, (encoder, policy) = clipped(True)
    assert metrics["encoder_grad_norm"] > 1e-3 and metrics["policy_grad_norm"] > 1e-3
    assert encoder == pytest.approx(1e-3, rel=1e-3) and policy == pytest.approx(1e-3, rel=1e-3)
    metrics, (encoder, policy) = clipped(False)
    assert (encoder**2 + policy**2) ** 0.5 == pytest.approx(1e-3, rel=1e-3)
    assert min(encoder, policy) < 0.9e-3


def test_a_constant_encoder_rate_leaves_only_the_policy_warming_up(env, dataset, prefs,
                                                                 tmp_path):
    from oppo_sb import OPPO
    from tests.conftest import TINY

    model = OPPO(env, config=TINY.replace(encoder_warmup=False, warmup_steps=10), seed=0)
    model.learn(dataset, prefs, total_steps=2, log_interval=0)
    encoder, policy = model.optimizer.param_groups
    assert encoder["lr"] == TINY.learning_rate and policy["lr"] == TINY.learning_rate * 2 / 10
    assert {id(p) for p in encoder["params"]} == {id(p) for p in model.encoder.parameters()}
    model.save(tmp_path / "m.zip")
    again = OPPO.load(tmp_path / "m.zip").learn(dataset, prefs, 1, log_interval=0,
                                                reset_num_timesteps=False)
    model.learn(dataset, prefs, 1, log_interval=0, reset_num_timesteps=False)
    for a, b in zip(model.policy.parameters(), again.policy.parameters(), strict=True):
        assert torch.equal(a, b)


def test_predict_acts_with_the_weights_training_left(trained, dataset, prefs, tmp_path):
    """The fused optimizer bumps no version counter; acting must still see its steps."""
    obs = np.random.default_rng(0).uniform(-1, 1, (trained.config.context_len + 2, 2))
    obs = obs.astype(np.float32)

    def actions(model: OPPO) -> np.ndarray:
        model.reset()
        return np.stack([model.predict(o)[0] for o in obs])

    before = actions(trained)
    trained.learn(dataset, prefs, total_steps=10, reset_num_timesteps=False)
    after = actions(trained)
    assert not np.allclose(after, before, atol=1e-4)
    np.testing.assert_allclose(after, actions(OPPO.load(trained.save(tmp_path / "m"))),
                               atol=1e-6)


def test_batches_reach_the_networks_normalised_with_padded_steps_zeroed(trained):
    from oppo_sb.data import Batch

    K, S = TINY.context_len, trained.observation_space.shape[0]
    A = trained.action_space.shape[0]
    rng = np.random.default_rng(0)
    states = rng.normal(size=(2, K, S)).astype(np.float32)
    given = states.copy()
    mask = np.ones((2, K), bool)
    mask[1, :2] = False  # row 1: an episode's third step, two padded slots first
    timesteps = np.full((2, K), 999)  # beyond max_timestep: clipped to its last embedding
    batch = trained._to_torch(Batch(states, np.zeros((2, K, A), np.float32), timesteps, mask))
    expected = (states - trained.state_mean) / trained.state_std
    expected[1, :2] = 0.0
    assert batch.padded and torch.equal(batch.attention_mask, torch.from_numpy(mask))
    np.testing.assert_allclose(batch.states.numpy(), expected, rtol=1e-6)
    assert (batch.timesteps == TINY.max_timestep - 1).all()
    full = trained._to_torch(Batch(states[:1], np.zeros((1, K, A), np.float32),
                                   timesteps[:1], mask[:1]))
    assert not full.padded and full.attention_mask is None
    np.testing.assert_allclose(full.states.numpy(), expected[:1], rtol=1e-6)
    assert np.array_equal(states, given)  # the caller's arrays are left as they were
