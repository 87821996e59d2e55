import dataclasses

import pytest
import torch

from oppo_sb import OPPOConfig
from oppo_sb.nets import ContextPolicy, HindsightEncoder, Transformer

CFG = OPPOConfig(n_layer=2, embed_dim=16, encoder_heads=2, z_dim=4, dropout=0.0,
                 max_timestep=50)


def _inputs(B=3, T=6, S=5, A=2):
    g = torch.Generator().manual_seed(0)
    return (torch.randn(B, T, S, generator=g), torch.randn(B, T, A, generator=g),
            torch.arange(T).repeat(B, 1), torch.ones(B, T, dtype=torch.bool))


def test_encoder_ignores_padded_steps():
    enc = HindsightEncoder(5, 2, CFG).eval()
    s, a, t, m = _inputs()
    m[:, :2] = False
    z = enc(s, a, t, m)
    s2, a2 = s.clone(), a.clone()
    s2[:, :2] = 100.0
    a2[:, :2] = -100.0
    assert torch.allclose(z, enc(s2, a2, t, m), atol=1e-5)
    assert z.shape == (3, 4)


def test_encoder_accepts_segments_of_any_length():
    enc = HindsightEncoder(5, 2, CFG).eval()
    for T in (1, 7, 40):
        s, a, t, m = _inputs(T=T)
        assert enc(s, a, t, m).shape == (3, 4)


def test_encoder_is_bidirectional():
    enc = HindsightEncoder(5, 2, CFG).eval()
    s, a, t, m = _inputs()
    s2 = s.clone()
    s2[:, -1] += 1.0
    assert not torch.allclose(enc(s, a, t, m), enc(s2, a, t, m))


def test_policy_is_causal_and_ignores_the_current_action():
    pol = ContextPolicy(5, 2, CFG, -torch.ones(2), torch.ones(2)).eval()
    s, a, t, m = _inputs()
    z = torch.randn(3, 4)
    out = pol(s, a, z, t, m)
    s2, a2 = s.clone(), a.clone()
    s2[:, 4:] += 3.0
    a2[:, 3:] += 3.0  # a_3 may only change predictions from step 4 on
    out2 = pol(s2, a2, z, t, m)
    assert torch.allclose(out[:, :4], out2[:, :4], atol=1e-5)
    assert not torch.allclose(out[:, 4:], out2[:, 4:])


def test_policy_actions_respect_the_bounds():
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 0.5])
    pol = ContextPolicy(5, 2, CFG, low, high).eval()
    s, a, t, m = _inputs()
    out = pol(s * 100, a, torch.randn(3, 4) * 100, t, m)
    assert (out >= low).all() and (out <= high).all()


def test_policy_depends_on_the_context():
    pol = ContextPolicy(5, 2, CFG, -torch.ones(2), torch.ones(2)).eval()
    s, a, t, m = _inputs()
    assert not torch.allclose(pol(s, a, torch.zeros(3, 4), t, m),
                              pol(s, a, torch.ones(3, 4), t, m))


def test_left_padded_rows_give_no_nan_in_causal_mode():
    body = Transformer(16, 1, 1, 4, 0.0, "relu", causal=True)
    x = torch.randn(2, 6, 16)
    valid = torch.tensor([[False] * 5 + [True], [True] * 6])
    assert torch.isfinite(body(x, valid)).all()


def test_last_only_equals_the_full_forward():
    pol = ContextPolicy(5, 2, CFG, -torch.ones(2), torch.ones(2)).eval()
    s, a, t, m = _inputs()
    z = torch.randn(3, 4)
    m[0, :3] = False
    full = pol(s, a, z, t, m)[:, -1:]
    assert torch.allclose(pol(s, a, z, t, m, last_only=True), full, atol=1e-6)
    m[:] = True
    assert torch.allclose(pol(s, a, z, t, m, last_only=True), pol(s, a, z, t, m)[:, -1:],
                          atol=1e-6)


@pytest.mark.parametrize("training", [False, True])
def test_the_last_block_on_state_tokens_alone_equals_the_whole_block(training):
    """The policy's last block computes only the rows it reads (the state tokens): the same
    actions and gradients as computing every token and selecting, padded or not, in training
    (the explicit attention path, through a dropout too small to drop) and in eval mode."""
    cfg = dataclasses.replace(CFG, dropout=1e-9)
    pol = ContextPolicy(5, 2, cfg, -torch.ones(2), torch.ones(2)).train(training)
    s, a, t, m = _inputs()
    m[0, :3] = False
    z = torch.randn(3, 4)
    whole = pol.body.forward

    def every_token_then_select(x, valid=None, query=None):
        return whole(x, valid)[:, query]

    for mask in (m, None):
        for last_only in (False, True):
            fast = pol(s, a, z, t, mask, last_only=last_only)
            grads = torch.autograd.grad(fast.square().sum(), list(pol.parameters()))
            pol.body.forward = every_token_then_select
            try:
                slow = pol(s, a, z, t, mask, last_only=last_only)
                slow_grads = torch.autograd.grad(slow.square().sum(), list(pol.parameters()))
            finally:
                del pol.body.forward
            assert fast.shape == slow.shape == (3, 1 if last_only else 6, 2)
            assert torch.allclose(fast, slow, atol=1e-6)
            for g, h in zip(grads, slow_grads, strict=True):
                assert torch.allclose(g, h, atol=1e-5)


def test_dropout_drops_the_requested_share_and_keeps_the_mean():
    from oppo_sb.nets import dropout
    x = torch.ones(200_000)
    y = dropout(x, 0.1, training=True)
    assert abs((y == 0).float().mean().item() - 0.1) < 0.005
    assert abs(y.mean().item() - 1.0) < 0.01
    assert torch.equal(dropout(x, 0.1, training=False), x)


def test_no_padding_given_as_none_equals_an_all_true_mask():
    enc = HindsightEncoder(5, 2, CFG).eval()
    pol = ContextPolicy(5, 2, CFG, -torch.ones(2), torch.ones(2)).eval()
    s, a, t, m = _inputs()
    z = torch.randn(3, 4)
    assert torch.allclose(enc(s, a, t, m), enc(s, a, t, None), atol=1e-6)
    assert torch.allclose(pol(s, a, z, t, m), pol(s, a, z, t, None), atol=1e-6)
    assert torch.allclose(pol(s, a, z, t, m, last_only=True),
                          pol(s, a, z, t, None, last_only=True), atol=1e-6)


@pytest.mark.parametrize("heads,activation,batch", [(1, "relu", 1), (1, "relu", 3),
                                                    (2, "gelu", 1), (4, "relu", 3)])
def test_act_equals_the_last_step_of_the_forward(heads, activation, batch):
    cfg = dataclasses.replace(CFG, policy_heads=heads, activation=activation, dropout=0.1)
    pol = ContextPolicy(5, 2, cfg, -torch.ones(2), torch.ones(2))
    s, a, t, m = _inputs(B=batch, T=7)
    z = torch.randn(batch, 4)
    m[0, :4] = False  # a padded start, as the first steps of an episode
    for mask in (m, None):
        acted = pol.act(s, a, z, t, mask)  # dropout off whatever the module's mode
        assert acted.shape == (batch, 2)
        assert torch.allclose(acted, pol.eval()(s, a, z, t, mask, last_only=True)[:, -1],
                              atol=1e-6)
        pol.train()
    short = pol.act(s[:, :1], a[:, :1], z, t[:, :1], None)  # one step: a single token
    assert torch.allclose(short, pol.eval()(s[:, :1], a[:, :1], z, t[:, :1], None)[:, -1],
                          atol=1e-6)


def test_act_follows_every_change_of_the_weights():
    pol = ContextPolicy(5, 2, CFG, -torch.ones(2), torch.ones(2)).eval()
    s, a, t, _ = _inputs()
    z = torch.randn(3, 4)
    before = pol.act(s, a, z, t, None)
    optimizer = torch.optim.AdamW(pol.parameters(), lr=0.05, fused=True)
    pol(s, a, z, t, None).square().sum().backward()
    optimizer.step()  # in place, as training does, and with no version counter bumped,
    pol.weights_changed()  # so act is told (OPPO's optimizer tells it from a step hook)
    stepped = pol.act(s, a, z, t, None)
    assert not torch.allclose(stepped, before, atol=1e-4)
    assert torch.allclose(stepped, pol(s, a, z, t, None, last_only=True)[:, -1], atol=1e-6)
    other = ContextPolicy(5, 2, dataclasses.replace(CFG, init="torch"), -torch.ones(2),
                          torch.ones(2)).eval()
    with torch.no_grad():
        pol.head.bias.add_(1.0)  # any in-place change bumps the version counter
        pol.embed.state.weight.mul_(2.0)
    assert torch.allclose(pol.act(s, a, z, t, None), pol(s, a, z, t, None, last_only=True)[:, -1],
                          atol=1e-6)
    pol.load_state_dict(other.state_dict())  # as OPPO.load does
    assert torch.allclose(pol.act(s, a, z, t, None), other.act(s, a, z, t, None), atol=1e-6)
    pol.double()  # new storage: the copies are made again
    s, a, z = s.double(), a.double(), z.double()
    assert torch.allclose(pol.act(s, a, z, t, None), pol(s, a, z, t, None, last_only=True)[:, -1],
                          atol=1e-12)
