"""The causal per-stream normalisation: known answers, offline == streaming, torch == numpy."""

from __future__ import annotations

import numpy as np
import pytest

from avalips.core import streamnorm as S
from avalips.core.errors import AvalipsError

F = 65


def _x(n=400, seed=0, offset=0.0):
    rng = np.random.default_rng(seed)
    return (rng.normal(0.3, 1.7, (n, F)) + offset).astype(np.float32)


def test_warm_up_is_the_mean_of_the_prior_and_the_frames_so_far():
    sn = S.StreamNorm(tau_s=4.0, prior_s=0.4)  # tau 100 frames, prior 10
    x = _x(60).astype(np.float64)
    y, _ = S.apply(sn, x)
    for t in (0, 5, 59):  # k = 10 + t + 1 <= 100: the exact running mean with the prior
        k = 10 + t + 1
        m = x[: t + 1].sum(0) / k  # the prior's 10 frames have mean 0 …
        q = (10 * 1.0 + (x[: t + 1] ** 2).sum(0)) / k  # … and second moment 1
        ref = (x[t] - m) / np.sqrt(np.maximum(q - m * m, sn.floor))
        np.testing.assert_allclose(y[t], ref, rtol=2e-6, atol=1e-6)


def test_after_the_warm_up_it_is_an_exponential_average():
    sn = S.StreamNorm(tau_s=1.0, prior_s=0.2, scale=False)  # tau 25, prior 5
    x = _x(200).astype(np.float64)
    y, _ = S.apply(sn, x)
    m = np.zeros(F)
    for t in range(200):
        a = 1 / min(5 + t + 1, 25)
        m = (1 - a) * m + a * x[t]
    np.testing.assert_allclose(y[-1], x[-1] - m, rtol=1e-6, atol=1e-6)


def test_a_constant_channel_offset_is_removed_after_the_warm_up():
    """+c on every MFB dim (13 … 38). With W, p the recursion as a linear map (stats =
    W z + p · prior), m' = m + c(1 − p) and q' − m'² = q − m² + 2cmp + c²p(1 − p), so
    y' = (x − m + cp) / sqrt(var + 2cmp + c²p(1 − p)): the offset's trace is c·p, the prior's
    remaining weight, which decays by exp(−1/tau) a frame once warmed up."""
    sn = S.StreamNorm(tau_s=2.0, prior_s=1.0, floor=1e-6)
    x = _x(500)
    c = np.zeros(F)
    c[13:39] = 2.5
    y0, _ = S.apply(sn, x)
    y1, _ = S.apply(sn, x + c.astype(np.float32))
    W, p = S._weights(sn, 500)
    xd = x.astype(np.float64)
    m, q = W @ xd, W @ xd**2 + p[:, None]
    pc = p[:, None] * c
    ref = (xd - m + pc) / np.sqrt(q - m * m + 2 * m * pc + c * pc * (1 - p[:, None]))
    np.testing.assert_allclose(y1, ref, rtol=1e-5, atol=1e-5)
    # the prior's weight: 1/2 after the 1 s warm-up (k = tau = 50: 25 of 50 frames), then
    # (1 − 1/50) per frame
    assert p[24] == pytest.approx(0.5) and p[499] == pytest.approx(0.5 * 0.98**475)
    # so 20 s in the offset's trace is below 1e-3 of c, where at the start it was c itself
    assert np.abs(y1[-1] - y0[-1]).max() < 1e-3 * 2.5
    assert np.abs(y1[0, 13:39] - y0[0, 13:39]).min() > 0.5
    # the MFCC and SSC dims were not offset and are not touched
    np.testing.assert_array_equal(y1[:, :13], y0[:, :13])


@pytest.mark.parametrize("seed", range(4))
def test_streaming_equals_offline_bit_for_bit_for_any_chunking(seed):
    sn = S.StreamNorm(tau_s=1.5, prior_s=0.5)
    x = _x(300, seed)
    y, end = S.apply(sn, x)
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.choice(np.arange(1, 300), size=12, replace=False))
    state, parts = None, []
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, 300], strict=True):
        part, state = S.apply(sn, x[a:b], state)
        parts.append(part)
    np.testing.assert_array_equal(np.concatenate(parts), y)
    np.testing.assert_array_equal(state[1], end[1])
    # frame by frame with step, one stream
    state, rows = S.init_state(F), []
    for t in range(300):
        row, state = S.step(sn, x[t : t + 1], state)
        rows.append(row[0])
    np.testing.assert_array_equal(np.stack(rows), y)


def test_batched_streams_at_different_ages_equal_each_alone():
    sn = S.StreamNorm()
    xs = [_x(120, s) for s in range(3)]
    alone = [S.apply(sn, x)[0] for x in xs]
    # stream 1 starts 40 frames late, stream 2 50: each tick steps those that have a frame
    starts = [0, 40, 50]
    k, stats = S.init_state(F, 3)
    out = [np.empty_like(x) for x in xs]
    for tick in range(170):
        rows = [i for i in range(3) if 0 <= tick - starts[i] < 120]
        if not rows:
            continue
        sub = (k[rows], stats[rows])
        raw = np.stack([xs[i][tick - starts[i]] for i in rows])
        y, (k_new, s_new) = S.step(sn, raw, sub)
        k[rows], stats[rows] = k_new, s_new
        for j, i in enumerate(rows):
            out[i][tick - starts[i]] = y[j]
    for a, b in zip(out, alone, strict=True):
        np.testing.assert_array_equal(a, b)


def test_step_leaves_its_input_state_alone():
    sn = S.StreamNorm()
    state = S.init_state(F, 2)
    before = [s.copy() for s in state]
    S.step(sn, _x(2), state)
    for a, b in zip(state, before, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("scale", [True, False])
def test_torch_equals_numpy(scale):
    torch = pytest.importorskip("torch")
    sn = S.StreamNorm(tau_s=2.0, prior_s=0.5, scale=scale)
    xs = np.stack([_x(250, s) for s in range(3)])
    ref = np.stack([S.apply(sn, x)[0] for x in xs])
    got = S.apply_torch(sn, torch.from_numpy(xs)).numpy()
    # float32 arithmetic on values of order 1-10: a few float32 ulps (1.2e-7 relative)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=2e-5)
    # the ONNX graph's step, frame by frame
    k, stats = S.init_state_torch(F, 3)
    rows = []
    for t in range(250):
        y, k, stats = S.step_torch(sn, torch.from_numpy(xs[:, t]), k, stats)
        rows.append(y.numpy())
    np.testing.assert_allclose(np.stack(rows, 1), ref, rtol=1e-5, atol=2e-5)


def test_torch_version_is_causal_and_differentiable():
    torch = pytest.importorskip("torch")
    sn = S.StreamNorm()
    x = torch.from_numpy(_x(80)[None]).requires_grad_(True)
    y = S.apply_torch(sn, x)
    y[0, 30].sum().backward()
    g = x.grad[0].abs().sum(1)
    assert (g[31:] == 0).all() and (g[:31] > 0).all()


def test_parse_and_validation():
    assert S.parse(None) is None and S.parse({}) is None and S.parse("") is None
    sn = S.parse("ema:tau_s=2,prior_s=0.5,scale=false")
    assert sn == S.StreamNorm(tau_s=2.0, prior_s=0.5, scale=False)
    assert S.parse(sn.to_dict()) == sn
    with pytest.raises(AvalipsError, match="kind 'cmvn' unknown"):
        S.parse({"kind": "cmvn"})
    with pytest.raises(AvalipsError, match="unknown key"):
        S.parse({"kind": "ema", "tau": 3})
    with pytest.raises(AvalipsError, match="prior_s"):
        S.StreamNorm(tau_s=1.0, prior_s=2.0)
    with pytest.raises(AvalipsError, match="not KEY=VALUE"):
        S.parse("ema:tau_s")


# ---------------------------------------------------------------- in the checkpoint and engines


@pytest.fixture(scope="module")
def speech(speech_dir):
    from avalips.core.audio import features, load_audio

    x = load_audio(speech_dir / "arctic_a0009.wav")
    return x, features(x)


SN = S.StreamNorm(tau_s=1.0, prior_s=0.4)


def _save(path, sn, feats, delay=1, seed=0):
    """tiny-random's shape with random weights large enough that alpha follows the input,
    ``feats``' own normalisation, ``delay`` frames of delay and the stage ``sn``."""
    import dataclasses

    from avalips.network.checkpoint import save_checkpoint, tiny_random

    base = tiny_random()
    rng = np.random.default_rng(seed)
    tensors = {}
    for name, t in base.tensors.items():
        if "running_var" in name:
            tensors[name] = np.ones_like(t)
        elif "running_mean" in name:
            tensors[name] = np.zeros_like(t)
        else:
            tensors[name] = rng.normal(0, 1.2 / np.sqrt(max(t.shape[-1], 1)), t.shape).astype(
                np.float32
            )
    cfg = dataclasses.replace(base.config, delay_frames=delay, stream_norm=sn)
    return save_checkpoint(
        path,
        cfg,
        tensors,
        viseme_map=base.viseme_map,
        feature_mean=feats.mean(0),
        feature_std=feats.std(0) + 1e-3,
    )


@pytest.fixture(scope="module")
def models(tmp_path_factory, speech):
    d = tmp_path_factory.mktemp("sn")
    return _save(d / "sn", SN, speech[1]), _save(d / "plain", None, speech[1])


def test_checkpoint_records_the_stage_and_old_checkpoints_load_unchanged(models, tmp_path):
    import json

    from avalips.network.checkpoint import load_checkpoint, tiny_random

    sn_ckpt, plain = models
    cfg_json = json.loads((sn_ckpt.path / "config.json").read_text())
    assert cfg_json["model"]["stream_norm"] == SN.to_dict()
    assert load_checkpoint(sn_ckpt.path).config.stream_norm == SN
    # without the stage the key is absent (not null), as in every checkpoint before it
    assert "stream_norm" not in json.loads((plain.path / "config.json").read_text())["model"]
    assert load_checkpoint(plain.path).config.stream_norm is None
    assert load_checkpoint("grid-s1").config.stream_norm is None  # shipped before the stage
    assert tiny_random().config.stream_norm is None
    # a bad stage is refused in one line naming the file
    cfg_json["model"]["stream_norm"] = {"kind": "cmvn"}
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps(cfg_json))
    (bad / "model.safetensors").write_bytes((sn_ckpt.path / "model.safetensors").read_bytes())
    with pytest.raises(AvalipsError, match=r"bad/config.json: .*kind 'cmvn' unknown"):
        load_checkpoint(bad)


def test_engine_feeds_the_network_the_stream_normalised_features(models, speech):
    """Known answer: the engine with the stage equals the torch network fed
    streamnorm.apply's output (the network's float32 tolerance, test_engine.TOL)."""
    torch = pytest.importorskip("torch")
    from avalips.network.engine import Engine
    from avalips.network.model import AvalipsNet

    sn_ckpt, plain = models
    raw = speech[1]
    x = (raw - sn_ckpt.feature_mean) / sn_ckpt.feature_std
    y, _ = S.apply(SN, x)
    np.testing.assert_allclose(S.network_inputs(sn_ckpt, raw), y, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(S.network_inputs(plain, raw), x, rtol=1e-6, atol=1e-6)
    net = AvalipsNet.from_checkpoint(sn_ckpt).eval()
    with torch.no_grad():
        want = net(torch.from_numpy(y)[None])[0][0].numpy()
    assert want.std(axis=0).max() > 0.02  # alpha moves: the match is not trivial
    got = Engine(sn_ckpt).run(raw)
    assert np.abs(got - want).max() <= 1e-5
    # and the stage matters: without it the same weights give other numbers
    with torch.no_grad():
        other = net(torch.from_numpy(x.astype(np.float32))[None])[0][0].numpy()
    assert np.abs(other - want).max() > 0.05


def test_engine_streaming_equals_offline(models, speech):
    from avalips.network.engine import Engine

    sn_ckpt, _ = models
    raw = speech[1]
    eng = Engine(sn_ckpt)
    want = eng.run(raw)
    lead, state = eng.lead_in(1)
    assert len(state) == sn_ckpt.config.conv_layers + 4  # the network's, then k and stats
    parts, i = [lead[0]], 0
    rng = np.random.default_rng(1)
    while i < len(raw):
        n = int(rng.integers(0, 40))
        alpha, state = eng.run_stream(raw[i : i + n], state)
        parts.append(alpha)
        i += n
    got = np.concatenate(parts)[: len(raw)]
    assert np.abs(got - want).max() <= 1e-5
    # the stage's own state is bit for bit the offline one's
    x = (raw - eng._mean) * eng._inv_std
    _, (k, stats) = S.apply(SN, x)
    assert state[-2][0] == k[0] == len(raw)
    np.testing.assert_array_equal(state[-1], stats)


def test_streamers_batched_and_torch_engine_equal_animate(models, speech):
    from avalips.runtime.inference import BatchedStreamer, Streamer, animate

    sn_ckpt, _ = models
    x = speech[0]
    kw = {"model": sn_ckpt, "avatar": None, "silence_gate_db": None}
    want = animate(x, **kw).weights
    s = Streamer(25000, **kw)
    rng = np.random.default_rng(2)
    got, i = [], 0
    while i < len(x):
        n = int(rng.integers(1, 3000))
        got += s.push(x[i : i + n])
        i += n
    got += s.flush()
    np.testing.assert_allclose(np.stack([f.weights for f in got]), want, atol=1e-5)
    # two batched streams, the second opened 6 ticks later: each equals its own run
    bs = BatchedStreamer(25000, **kw)
    out, pos, sids = {}, {}, []
    for tick in range(10_000):
        if tick in (0, 6):
            sid = bs.open()
            sids.append(sid)
            out[sid], pos[sid] = [], 0
        live = [sid for sid in sids if pos[sid] < len(x)]
        if not live and tick > 6:
            break
        for sid in live:
            bs.push(sid, x[pos[sid] : pos[sid] + 4000])
            pos[sid] += 4000
        for sid, frames in bs.step().items():
            out[sid] += frames
    for sid in sids:
        out[sid] += bs.flush(sid)
        np.testing.assert_allclose(np.stack([f.weights for f in out[sid]]), want, atol=1e-5)
    pytest.importorskip("torch")
    t = animate(x, engine="torch", **kw).weights
    np.testing.assert_allclose(t, want, atol=1e-5)


def test_a_microphone_gain_is_forgotten_after_the_warm_up(models, speech):
    """A gain g scales every band's power by g²: +2 ln g on c0 and on every log filterbank
    energy (MFCC 1-12 are DCTs of the log energies: a constant is not in them; centroids
    are ratios: not either). With the stage (tau 1 s, prior 0.4 s) the offset's trace is
    c·p_t, p_t = 0.4 · 0.96^(t − 14) = 1.6e-3 at frame 150 (6 s): the weights no longer
    show it; without the stage they do."""
    from avalips.network.engine import Engine

    sn_ckpt, plain = models
    raw = np.concatenate([speech[1]] * 3)  # ~10 s
    louder = raw.copy()
    louder[:, 0] += 2 * np.log(3.0)
    louder[:, 13:39] += 2 * np.log(3.0)
    late = slice(150, None)
    d_sn = np.abs(Engine(sn_ckpt).run(louder) - Engine(sn_ckpt).run(raw))
    d_plain = np.abs(Engine(plain).run(louder) - Engine(plain).run(raw))
    assert d_plain[late].max() > 0.05
    assert d_sn[late].max() < 0.02 * d_plain[late].max()


def test_onnx_step_applies_the_stage(models, speech, tmp_path):
    """The exported step from zeros, the delayed model's lead-in keeping the stage's state
    (as its metadata says), equals the engine offline: float32 stage against float64, 1e-4."""
    import json

    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from avalips.network.engine import Engine
    from avalips.network.onnx_export import export_onnx

    sn_ckpt, _ = models
    raw = speech[1][:150]
    path = export_onnx(sn_ckpt, tmp_path / "m.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    names = json.loads(meta["avalips.state"])
    assert names[-2:] == ["sn_count", "sn_stats"]
    assert json.loads(meta["avalips.stream_norm"]) == SN.to_dict()
    inputs = sess.get_inputs()[1:]
    state = {n: np.zeros([1, *i.shape[1:]], np.float32) for n, i in zip(names, inputs, strict=True)}
    got = []
    mean = sn_ckpt.feature_mean[None].astype(np.float32)
    for _ in range(sn_ckpt.config.delay_frames):
        out = sess.run(None, {"features": mean, **state})
        got.append(out[0][0])
        new = dict(zip(names, out[1:], strict=True))
        state = {n: state[n] if n.startswith("sn_") else new[n] for n in names}
    for row in raw:
        out = sess.run(None, {"features": row[None], **state})
        got.append(out[0][0])
        state = dict(zip(names, out[1:], strict=True))
    want = Engine(sn_ckpt).run(raw)
    assert np.abs(np.array(got[: len(raw)]) - want).max() <= 1e-4


def test_model_config_takes_the_stage_as_a_string_or_a_dict():
    from avalips.network.checkpoint import ModelConfig

    want = S.StreamNorm(tau_s=2.0)
    assert ModelConfig(stream_norm="ema:tau_s=2").stream_norm == want
    assert ModelConfig(stream_norm={"kind": "ema", "tau_s": 2}).stream_norm == want
    assert ModelConfig(stream_norm="").stream_norm is None
    assert ModelConfig.from_dict(ModelConfig(stream_norm=want).to_dict()).stream_norm == want
    with pytest.raises(AvalipsError, match="model config: stream_norm: kind 'x' unknown"):
        ModelConfig(stream_norm={"kind": "x"})
