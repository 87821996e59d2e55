"""``compile=True``: predict through torch.compile acts as the eager network does."""

import numpy as np
import pytest
import torch

from oppo_sb import OPPO, OPPOError


@pytest.fixture(scope="module")
def inductor_works() -> None:
    """torch.compile on a CPU needs a C++ compiler and Python's headers; skip without them."""
    try:
        torch.compile(lambda x: x * 2 + 1)(torch.ones(3))
    except Exception as exc:
        pytest.skip(f"torch.compile does not work here: {str(exc).splitlines()[0][:120]}")


def _actions(model: OPPO, obs: np.ndarray) -> np.ndarray:
    """A padded start and a full window: the two graphs acting compiles."""
    model.reset()
    return np.stack([model.predict(o)[0] for o in obs])


def test_compiled_predict_equals_eager_and_follows_training(inductor_works, trained, dataset,
                                                            prefs, tmp_path):
    path = trained.save(tmp_path / "m.zip")
    compiled = OPPO.load(path, compile=True)
    obs = np.random.default_rng(0).uniform(-1, 1, (trained.config.context_len + 3, 2))
    obs = obs.astype(np.float32)
    np.testing.assert_allclose(_actions(compiled, obs), _actions(trained, obs), atol=1e-5)
    eager = OPPO.load(path)
    for model in (compiled, eager):  # training between calls: the graph reads the new weights
        model.learn(dataset, prefs, total_steps=20, reset_num_timesteps=False)
    after = _actions(compiled, obs)
    np.testing.assert_allclose(after, _actions(eager, obs), atol=1e-5)
    assert not np.allclose(after, _actions(trained, obs), atol=1e-4)


def test_a_machine_without_a_compiler_gets_one_line(trained, tmp_path, monkeypatch):
    import torch._inductor.config as inductor

    monkeypatch.setattr(inductor.cpp, "cxx", ("no-such-compiler",))
    monkeypatch.setattr(inductor, "fx_graph_cache", False)
    torch._dynamo.reset()
    model = OPPO.load(trained.save(tmp_path / "m.zip"), compile=True)
    with pytest.raises(OPPOError, match=r"install a C\+\+ compiler \(g\+\+\) or use "
                                        r"compile=False"):
        model.predict(np.zeros(2, np.float32))
    torch._dynamo.reset()
