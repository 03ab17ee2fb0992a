"""The numpy engine gives the torch model's numbers (≤ 1e-5) and needs no torch."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from avalips.core.audio import FeatureStream, features, load_audio
from avalips.core.errors import AvalipsError
from avalips.core.phonemes import load_viseme_map
from avalips.network.checkpoint import ModelConfig, load_checkpoint, save_checkpoint, tiny_random
from avalips.network.engine import Engine

torch = pytest.importorskip("torch")
from avalips.network.model import AvalipsNet  # noqa: E402

# numpy engine vs torch: the same float32 network summed in other orders (batch norm folded
# into the weights, other BLAS blocking, sigmoid as 0.5 * tanh(z / 2) + 0.5), so not equal.
# alpha lies in [0, 1]; float32's unit roundoff is u = 2**-24 = 6.0e-8, one ULP of values in
# [0.5, 1) is 2u. A dot product of n terms rounds with an error that grows like sqrt(n) * u
# times the sum of |terms| (a random walk; n * u is the worst case). The DESIGN model's
# longest sums have n = 3 * 256 = 768 (a conv window) and 256 + 256 (an LSTM gate): about
# sqrt(768) * u = 1.7e-6 relative per layer, over 4 convs and the LSTM whose cell carries
# errors from frame to frame, and through logits that reach |z| ~ 8 (the heads' weights are
# scaled up 8x here, one ULP at 8 is 9.5e-7) before the softmax. 1e-5 = 84 ULPs of 1.0 (168
# of 0.5) covers that with margin; measured: at most 4.8e-7 (4 ULPs of 1.0) in every test
# here under OpenBLAS's default, Haswell, Zen and Sandybridge kernels. A real fault (a wrong
# fold, a gate out of order, a shifted frame) shows at the size of alpha's own motion (std
# over frames > 0.02, asserted below), 2000 times TOL.
TOL = 1e-5


@pytest.fixture(scope="module")
def speech(speech_dir):
    """arctic_a0009 at 25 kHz and its raw features [T, 65]."""
    x = load_audio(speech_dir / "arctic_a0009.wav")
    return x, features(x)


def _random_net(cfg: ModelConfig, seed: int = 0) -> AvalipsNet:
    """A random net with batch-norm statistics far from the identity, in eval mode, with
    weights scaled up so that alpha moves with the audio."""
    torch.manual_seed(seed)
    net = AvalipsNet(cfg)
    with torch.no_grad():
        for bn in net.bn:
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.2, 2.0)
            bn.weight.uniform_(-1.5, 1.5)  # negative scales too: folding must keep the sign
            bn.bias.uniform_(-0.3, 0.3)
        net.lstm.weight_ih_l0.mul_(3.0)
        net.alpha_head.weight.mul_(8.0)
        if net.phone_head is not None:
            net.phone_head.weight.mul_(8.0)
    return net.eval()


@pytest.fixture(scope="module")
def design(tmp_path_factory, speech):
    """A DESIGN-size random model saved from torch, normalised by the clip's own statistics."""
    net = _random_net(ModelConfig())
    feats = speech[1]
    path = tmp_path_factory.mktemp("ckpt") / "design"
    ckpt = save_checkpoint(
        path,
        net.cfg,
        net.state_tensors(),
        viseme_map=tiny_random().viseme_map,
        feature_mean=feats.mean(0),
        feature_std=feats.std(0) + 1e-3,
    )
    return net, ckpt


def _torch_alpha(net, ckpt, raw):
    x = torch.from_numpy((raw - ckpt.feature_mean) / ckpt.feature_std).float()
    with torch.no_grad():
        alpha, logp = net(x[None])
    return alpha[0].numpy(), (None if logp is None else logp[0].exp().numpy())


def test_offline_equals_torch_on_real_speech(design, speech):
    net, ckpt = design
    raw = speech[1]
    want, want_p = _torch_alpha(net, ckpt, raw)
    assert want.std(axis=0).max() > 0.02  # alpha moves with the speech: not a trivial match
    engine = Engine(ckpt)
    got = engine.run(raw)
    assert got.dtype == np.float32 and got.shape == want.shape
    assert np.abs(got - want).max() <= TOL
    assert np.abs(engine.phone_probs(raw) - want_p).max() <= TOL


def test_long_offline_run_convolves_ahead_with_the_same_numbers(design, speech_dir, monkeypatch):
    """Past 2 blocks of frames a second thread convolves ahead of the recurrence: the
    result is the one-thread result bit for bit, and torch's within TOL. Identity holds by
    construction, on any BLAS: both paths make the same BLAS calls on the same blocks in the
    same order (one product over all 550 frames differs from the blocks' by up to 4e-7 under
    OpenBLAS's Haswell kernels, which is why the one-thread path blocks too)."""
    import threading

    from avalips.network import causal_conv_lstm

    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: the engine keeps to one thread")
    net, ckpt = design
    raw = features(load_audio(speech_dir / "jfk.wav"))
    raw = np.concatenate([raw, raw[::-1]])  # 550 frames: three blocks
    assert len(raw) > 2 * causal_conv_lstm._AHEAD_FRAMES
    engine = Engine(ckpt)
    calls = []
    block = engine.net._conv_block

    def spy(r, b):
        calls.append((len(r), threading.current_thread().name.startswith("avalips-conv")))
        return block(r, b)

    monkeypatch.setattr(engine.net, "_conv_block", spy)
    two = engine.run(raw)
    assert calls == [(250, True), (250, True), (50, True)]  # blocks, in order, in the thread
    monkeypatch.setenv("AVALIPS_ENGINE_THREADS", "1")
    calls.clear()
    one = engine.run(raw)
    assert calls == [(250, False), (250, False), (50, False)]
    np.testing.assert_array_equal(two, one)
    assert np.abs(two - _torch_alpha(net, ckpt, raw)[0]).max() <= TOL


def test_streaming_equals_torch_in_random_chunks(design, speech):
    """Audio pushed in random chunk sizes → FeatureStream → Engine.step, frame by frame."""
    net, ckpt = design
    x, raw = speech
    want, _ = _torch_alpha(net, ckpt, raw)
    engine = Engine(ckpt)
    rng = np.random.default_rng(5)
    fs, state, got, i = FeatureStream(), engine.init_state(1), [], 0
    while i < len(x):
        n = int(rng.integers(1, 4000))
        for row in fs.push(x[i : i + n]):
            alpha, state = engine.step(row[None], state)
            got.append(alpha[0])
        i += n
    for row in fs.flush():
        alpha, state = engine.step(row[None], state)
        got.append(alpha[0])
    assert np.abs(np.array(got) - want).max() <= TOL


def test_batched_streams_and_state(design, speech):
    """Two streams in one batch (the clip forwards and backwards) equal two separate runs;
    the state is a tuple laid out as the torch model's and step does not modify it."""
    net, ckpt = design
    raw = speech[1]
    engine = Engine(ckpt)
    both = np.stack([raw, raw[::-1]], axis=1)  # [T, 2, 65]
    state = engine.init_state(2)
    assert [s.shape for s in state] == [tuple(t.shape) for t in net.init_state(2)]
    out = []
    for frame in both:
        before = [s.copy() for s in state]
        alpha, new_state = engine.step(frame, state)
        assert all(np.array_equal(b, s) for b, s in zip(before, state, strict=True))
        state = new_state
        out.append(alpha)
    out = np.array(out)
    assert np.abs(out[:, 0] - engine.run(raw)).max() <= TOL
    assert np.abs(out[:, 1] - engine.run(raw[::-1].copy())).max() <= TOL


def test_run_stream_in_chunks_equals_run(design, speech):
    """Offline audio taken in chunks: run_stream carries the state across them."""
    _, ckpt = design
    raw = speech[1]
    engine = Engine(ckpt)
    state, parts, i = engine.init_state(1), [], 0
    for n in (1, 7, 0, 30, 2, 100):
        alpha, state = engine.run_stream(raw[i : i + n], state)
        parts.append(alpha)
        i += n
    assert i >= len(raw)
    assert np.abs(np.concatenate(parts) - engine.run(raw)).max() <= TOL
    # and its state is step's: one more frame from either gives the same alpha
    a_run, _ = engine.step(raw[:1], state)
    s2 = engine.init_state(1)
    for row in raw:
        _, s2 = engine.step(row[None], s2)
    a_step, _ = engine.step(raw[:1], s2)
    assert np.abs(a_run - a_step).max() <= TOL


def test_smaller_config_without_phoneme_head(tmp_path, speech):
    vm = load_viseme_map("neti13")
    cfg = ModelConfig(conv_layers=2, kernel_size=5, channels=32, lstm_hidden=24,
                      n_classes=vm.n_classes, phoneme_head=False)  # fmt: skip
    net = _random_net(cfg, seed=3)
    ckpt = save_checkpoint(
        tmp_path / "m",
        cfg,
        net.state_tensors(),
        viseme_map=vm,
        feature_mean=speech[1].mean(0),
        feature_std=speech[1].std(0) + 1e-3,
    )
    engine = Engine(ckpt)
    want, _ = _torch_alpha(net, ckpt, speech[1])
    assert np.abs(engine.run(speech[1]) - want).max() <= TOL
    with pytest.raises(AvalipsError, match="no phoneme head"):
        engine.phone_probs(speech[1])


def test_tiny_random_runs_and_rejects_bad_shapes(speech):
    engine = Engine("tiny-random")
    alpha = engine.run(speech[1])
    assert alpha.shape == (len(speech[1]), 15)
    np.testing.assert_allclose(alpha.sum(1), 1.0, atol=1e-6)
    assert alpha.std(axis=0).max() > 0.01  # tiny-random's output follows the audio
    with pytest.raises(AvalipsError, match=r"expected \[T, 65\]"):
        engine.run(speech[1][:, :64])
    with pytest.raises(AvalipsError, match=r"expected \[B, 65\]"):
        engine.step(speech[1][0], engine.init_state())
    assert engine.run(np.zeros((0, 65), np.float32)).shape == (0, 15)


def test_loads_without_torch(design, speech, tmp_path):
    """A checkpoint saved from torch loads and runs where torch cannot be imported."""
    net, ckpt = design
    raw = speech[1][:40]
    want, _ = _torch_alpha(net, ckpt, raw)
    np.save(tmp_path / "raw.npy", raw)
    np.save(tmp_path / "want.npy", want)
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["torch"] = None  # any "import torch" now raises ImportError
        import numpy as np
        from avalips.network.engine import Engine
        raw = np.load({str(tmp_path / "raw.npy")!r})
        want = np.load({str(tmp_path / "want.npy")!r})
        engine = Engine({str(ckpt.path)!r})
        diff = np.abs(engine.run(raw) - want).max()
        state, out = engine.init_state(), []
        for row in raw:
            a, state = engine.step(row[None], state)
            out.append(a[0])
        diff = max(diff, np.abs(np.array(out) - want).max())
        print(diff)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert float(out.stdout) <= TOL
    # and where torch is installed, the engine still does not import it
    code = (
        "import sys, numpy as np\n"
        "from avalips.network.engine import Engine\n"
        f"Engine({str(ckpt.path)!r}).run(np.zeros((5, 65), np.float32))\n"
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_engine_accepts_names_and_folders(design):
    _, ckpt = design
    assert Engine(ckpt.path).ckpt.sha256 == ckpt.sha256
    assert Engine("tiny-random").ckpt is load_checkpoint("tiny-random")


@pytest.fixture(scope="module")
def delayed(tmp_path_factory, speech):
    """A random 3 x 32 model with delay_frames = 2 (50 ms lookahead) saved from torch."""
    net = _random_net(ModelConfig(conv_layers=3, channels=32, lstm_hidden=24, delay_frames=2))
    feats = speech[1]
    ckpt = save_checkpoint(
        tmp_path_factory.mktemp("ckpt") / "delayed",
        net.cfg,
        net.state_tensors(),
        viseme_map=tiny_random().viseme_map,
        feature_mean=feats.mean(0),
        feature_std=feats.std(0) + 1e-3,
    )
    assert load_checkpoint(ckpt.path).config.delay_frames == 2
    return net, ckpt


def test_delayed_engine_equals_torch_offline_streaming_and_batched(delayed, speech):
    net, ckpt = delayed
    raw = speech[1]
    want, want_p = _torch_alpha(net, ckpt, raw)
    assert want.std(axis=0).max() > 0.005  # 500 x TOL: the match is not trivial
    engine = Engine(ckpt)
    assert engine.delay_frames == 2
    got = engine.run(raw)
    assert got.shape == want.shape and np.abs(got - want).max() <= TOL
    assert np.abs(engine.phone_probs(raw) - want_p).max() <= TOL
    # lead_in: frames 0 and 1, as torch's
    lead, state = engine.lead_in(1)
    t_lead, t_state = net.lead_in(1)
    assert lead.shape == (1, 2, 15) and np.abs(lead[0] - want[:2]).max() <= TOL
    assert np.abs(lead - t_lead.detach().numpy()).max() <= TOL
    for a, b in zip(state, t_state, strict=True):
        assert np.abs(a - b.detach().numpy()).max() <= TOL
    # run_stream in chunks after the lead-in: feature frame j gives frame j + 2
    parts, i = [lead[0]], 0
    for n in (1, 7, 0, 30, 2, len(raw)):
        alpha, state = engine.run_stream(raw[i : i + n], state)
        parts.append(alpha)
        i += n
    assert np.abs(np.concatenate(parts)[: len(raw)] - want).max() <= TOL
    # two streams in one batch, step by step
    both = np.stack([raw, raw[::-1]], axis=1)
    lead2, state2 = engine.lead_in(2)
    out = [lead2[:, 0], lead2[:, 1]]
    for frame in both[:-2]:
        alpha, state2 = engine.step(frame, state2)
        out.append(alpha)
    out = np.array(out)
    assert np.abs(out[:, 0] - want).max() <= TOL
    assert np.abs(out[:, 1] - engine.run(raw[::-1].copy())).max() <= TOL
    # and d = 0: lead_in is init_state with no frames
    lead0, s0 = Engine(tiny_random()).lead_in(3)
    assert lead0.shape == (3, 0, 15) and all(not s.any() for s in s0)
