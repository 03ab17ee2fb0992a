"""Post-processing: hand-computed gate, smoothing, gain and clamp; silence and noise give rest."""

from __future__ import annotations

import math

import numpy as np
import pytest

from avalips import AvalipsError
from avalips.core.timebase import SAMPLE_RATE
from avalips.runtime.inference import animate
from avalips.runtime.postprocess import PostProcess, clamp_simplex


def _db(levels):
    return (10.0 ** (np.asarray(levels, np.float64) / 20.0)).astype(np.float32)


def _onehot(t, c, k):
    a = np.zeros((t, c), np.float32)
    a[:, k] = 1.0
    return a


def test_gate_hysteresis_attack_release_by_hand():
    # opens at -40 dBFS, closes below -46; attack one frame, release three (40/120 ms)
    levels = [-60, -30, -30, -43, -43, -50, -50, -50, -50, -44, -39]
    want = [0, 1, 1, 1, 1, 2 / 3, 1 / 3, 0, 0, 0, 1]
    out = PostProcess()(_onehot(len(levels), 4, 3), _db(levels))
    np.testing.assert_allclose(out[:, 3], want, atol=1e-6)
    np.testing.assert_allclose(out[:, 0], 1 - np.asarray(want), atol=1e-6)


def test_gate_state_carries_across_calls():
    rng = np.random.default_rng(0)
    alpha = rng.dirichlet(np.ones(5), 200).astype(np.float32)
    rms = _db(rng.uniform(-70, -20, 200))
    whole = PostProcess(smoothing_ms=60)(alpha, rms)
    pp = PostProcess(smoothing_ms=60)
    cuts = [0, 1, 7, 50, 51, 130, 200]
    parts = [pp(alpha[a:b], rms[a:b]) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    np.testing.assert_allclose(np.concatenate(parts), whole, atol=1e-7)
    assert np.allclose(whole.sum(axis=1), 1, atol=1e-5) and (whole >= 0).all()


@pytest.mark.parametrize("gate_db", [-40.0, None])
def test_frame_by_frame_equals_whole(gate_db):
    """A live stream's one frame a call (the one-frame path) gives the whole clip's numbers;
    the hand-computed gate holds frame by frame too."""
    rng = np.random.default_rng(1)
    alpha = rng.dirichlet(np.ones(6), 300).astype(np.float32)
    alpha[::7] *= 1.5  # rows off the simplex: the clamp has work to do
    rms = _db(rng.uniform(-70, -20, 300))
    whole = PostProcess(silence_gate_db=gate_db)(alpha, rms)
    pp = PostProcess(silence_gate_db=gate_db)
    frames = np.concatenate([pp(alpha[i : i + 1], rms[i : i + 1]) for i in range(300)])
    np.testing.assert_array_equal(frames, whole)
    levels = [-60, -30, -30, -43, -43, -50, -50, -50, -50, -44, -39]
    want = [0, 1, 1, 1, 1, 2 / 3, 1 / 3, 0, 0, 0, 1]
    pp = PostProcess()
    one = _onehot(1, 4, 3)
    got = [pp(one, _db([db]))[0, 3] for db in levels]
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_smoothing_is_a_one_pole_from_rest():
    tau = 100.0
    out = PostProcess(silence_gate_db=None, smoothing_ms=tau)(_onehot(10, 3, 2), np.ones(10))
    a = math.exp(-40.0 / tau)
    want = 1 - a ** np.arange(1, 11)
    np.testing.assert_allclose(out[:, 2], want, rtol=1e-5)
    np.testing.assert_allclose(out[:, 0], 1 - want, rtol=1e-5, atol=1e-6)


def test_gain_moves_weight_to_and_from_neutral():
    pp = PostProcess(silence_gate_db=None, gains=[1.0, 0.5, 1.0])
    np.testing.assert_allclose(pp(np.array([[0.2, 0.6, 0.2]]), np.ones(1)), [[0.5, 0.3, 0.2]])
    pp = PostProcess(silence_gate_db=None, gains=[1.0, 3.0, 1.0])
    out = pp(np.array([[0.1, 0.5, 0.4]]), np.ones(1))  # 1.5 clipped to 1; 1 + 0.4 scaled to 1
    np.testing.assert_allclose(out, [[0.0, 1 / 1.4, 0.4 / 1.4]], rtol=1e-6)


def test_clamp_simplex():
    out = clamp_simplex(np.array([[0.5, -0.2, 1.4], [0.9, 0.05, 0.05]]))
    np.testing.assert_allclose(out, [[0.0, 0.0, 1.0], [0.9, 0.05, 0.05]], atol=1e-7)


@pytest.mark.parametrize(
    "kw",
    [
        {"smoothing_ms": -1},
        {"attack_ms": float("nan")},
        {"silence_gate_db": float("inf")},
        {"gains": [1, -1]},
    ],
)
def test_bad_parameters(kw):
    with pytest.raises(AvalipsError):
        PostProcess(**kw)


def _noise(db, seconds=3.0, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(int(seconds * SAMPLE_RATE))
    return (x / np.sqrt(np.mean(x**2)) * 10 ** (db / 20)).astype(np.float32)


@pytest.mark.parametrize("kind", ["silence", "noise-50dBFS"])
def test_silence_and_noise_give_the_neutral_face(kind):
    x = np.zeros(3 * SAMPLE_RATE, np.float32) if kind == "silence" else _noise(-50)
    anim = animate(x, model="tiny-random", avatar=None)
    assert anim.shapes[0] == "viseme_sil"
    assert anim.weights[:, 1:].max() < 1e-3
    np.testing.assert_allclose(anim.weights[:, 0], 1.0, atol=1e-3)
    # the known answer means something: without the gate the random model does move
    ungated = animate(x, model="tiny-random", avatar=None, silence_gate_db=None)
    assert ungated.weights[:, 1:].max() > 0.2
