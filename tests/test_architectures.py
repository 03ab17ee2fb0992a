"""The architecture seam: a network registered under a name is checkpointed, validated,
run by the engine offline and streaming, and animated, with no change anywhere else.

The toy architecture here (one linear layer over the current frame and the one before, then
a softmax) is small enough to check by hand: its outputs are computed again below with
plain numpy from the checkpoint's tensors.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

from avalips.core.errors import AvalipsError
from avalips.network import architectures, causal_conv_lstm
from avalips.network.checkpoint import ModelConfig, load_checkpoint, save_checkpoint, tiny_random
from avalips.network.engine import Engine


def _toy_module() -> types.ModuleType:
    """A second architecture: alpha_t = softmax(W [x_{t-1}, x_t] + b)."""

    def tensor_layout(cfg):
        return {"w": (cfg.n_classes, 2 * cfg.n_features), "b": (cfg.n_classes,)}

    def state_names(cfg):
        return ["prev"]

    class NumpyNet:
        def __init__(self, cfg, tensors):
            self.w, self.b = tensors["w"].T.copy(), tensors["b"]
            self.n_in = cfg.n_features

        def init_state(self, batch):
            return (np.zeros((batch, self.n_in), np.float32),)

        def step(self, x, state):
            z = np.concatenate([state[0], x], axis=1) @ self.w + self.b
            z = np.exp(z - z.max(axis=1, keepdims=True))
            return z / z.sum(axis=1, keepdims=True), (x.copy(),)

        def run(self, x, state, name, head="alpha"):
            out = np.empty((len(x), len(self.b)), np.float32)
            for t in range(len(x)):
                a, state = self.step(x[t : t + 1], state)
                out[t] = a[0]
            return out, state

    return types.SimpleNamespace(
        NAME="toy", tensor_layout=tensor_layout, state_names=state_names, NumpyNet=NumpyNet
    )


@pytest.fixture
def toy(tmp_path, monkeypatch):
    monkeypatch.setitem(architectures.ARCHITECTURES, "toy", _toy_module())
    cfg = ModelConfig(n_classes=15, phoneme_head=False, architecture="toy")
    rng = np.random.default_rng(3)
    tensors = {
        "w": (rng.standard_normal((15, 130)) * 0.1).astype(np.float32),
        "b": rng.standard_normal(15).astype(np.float32),
    }
    tiny = tiny_random()
    save_checkpoint(
        tmp_path / "toy",
        cfg,
        tensors,
        viseme_map=tiny.viseme_map,
        feature_mean=tiny.feature_mean,
        feature_std=tiny.feature_std,
    )
    return load_checkpoint(tmp_path / "toy")


def test_a_registered_architecture_checkpoints_and_runs(toy, tmp_path):
    import json

    assert json.loads((tmp_path / "toy" / "config.json").read_text())["model"]["architecture"]
    assert set(toy.tensors) == {"w", "b"}  # validated against the toy's layout
    raw = np.random.default_rng(0).normal(toy.feature_mean, 1.0, (40, 65)).astype(np.float32)
    x = ((raw - toy.feature_mean) * (1.0 / toy.feature_std)).astype(np.float32)
    prev = np.concatenate([np.zeros((1, 65), np.float32), x[:-1]])
    z = np.concatenate([prev, x], axis=1) @ toy.tensors["w"].T + toy.tensors["b"]
    want = np.exp(z - z.max(axis=1, keepdims=True))
    want /= want.sum(axis=1, keepdims=True)

    eng = Engine(toy)
    np.testing.assert_allclose(eng.run(raw), want, atol=1e-6)
    state, parts = eng.init_state(1), []
    for i in range(0, 40, 7):  # streaming, in chunks and frame by frame: the same numbers
        alpha, state = eng.run_stream(raw[i : i + 7], state)
        parts.append(alpha)
    np.testing.assert_allclose(np.concatenate(parts), want, atol=1e-6)


def test_a_registered_architecture_animates(toy):
    import avalips

    x = np.random.default_rng(1).standard_normal(25000).astype(np.float32) * 0.1
    anim = avalips.animate(x, model=toy, avatar=None, silence_gate_db=None)
    assert anim.weights.shape == (25, 15)
    np.testing.assert_allclose(anim.weights.sum(axis=1), 1.0, atol=1e-5)
    s = avalips.Streamer(model=toy, avatar=None, silence_gate_db=None)
    frames = s.push(x) + s.flush()
    np.testing.assert_allclose(np.stack([f.weights for f in frames]), anim.weights, atol=1e-6)


def test_unknown_architecture_is_one_line():
    with pytest.raises(AvalipsError, match=r"^model config: architecture 'toy' unknown \(known: "):
        ModelConfig(architecture="toy")
    assert architectures.get("causal_conv_lstm") is causal_conv_lstm
