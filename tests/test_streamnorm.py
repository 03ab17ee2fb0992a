"""The causal per-stream normalisation: known answers, offline == streaming, torch == numpy."""

from __future__ import annotations

import numpy as np
import pytest

from avalips import streamnorm as S
from avalips.errors import AvalipsError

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
