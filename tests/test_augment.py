"""Augmentation: each perturbation checked against a number it must reproduce."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from avalips.core.errors import AvalipsError
from avalips.core.timebase import SAMPLE_RATE
from avalips.training import augment as A


def _white(seconds=2.0, seed=0):
    return np.random.default_rng(seed).normal(0, 0.1, int(seconds * SAMPLE_RATE)).astype(np.float32)


def _band_power(x, lo, hi):
    # a Hann window: the clip's abrupt ends would leak the pass band ~-60 dB into the stop band
    X = np.abs(np.fft.rfft(np.asarray(x, np.float64) * np.hanning(len(x)))) ** 2
    f = np.fft.rfftfreq(len(x), 1 / SAMPLE_RATE)
    return float(X[(f >= lo) & (f < hi)].sum())


@pytest.mark.parametrize("rate", [8000, 16000])
def test_band_limit_removes_above_half_the_channel_rate_and_keeps_below(rate):
    x = _white()
    y = A.band_limit(x, rate)
    assert len(y) == len(x) and y.dtype == np.float32
    nyq = rate / 2
    # above the channel's Nyquist frequency: nothing left (soxr's stop band is > 100 dB down,
    # the 2 % above Nyquist allow for its transition band)
    assert _band_power(y, 1.02 * nyq, SAMPLE_RATE / 2) < 1e-6 * _band_power(x, 1.02 * nyq, 12500)
    # the pass band (up to 90 % of Nyquist) is untouched: within 0.1 dB
    ratio = _band_power(y, 50, 0.9 * nyq) / _band_power(x, 50, 0.9 * nyq)
    assert abs(10 * np.log10(ratio)) < 0.1


def test_band_limit_highpass_removes_the_low_band():
    x = _white()
    y = A.band_limit(x, 8000, highpass_hz=300)
    # a 4th-order Butterworth is −24 dB an octave below its corner (−3 dB at it)
    r = _band_power(y, 100, 150) / _band_power(x, 100, 150)
    assert 10 * np.log10(r) < -20
    r = _band_power(y, 1000, 3000) / _band_power(x, 1000, 3000)
    assert abs(10 * np.log10(r)) < 0.1


def _sine_gain_db(filt, f0, seconds=2.0):
    t = np.arange(int(seconds * SAMPLE_RATE)) / SAMPLE_RATE
    x = np.sin(2 * np.pi * f0 * t)
    y = filt(x)
    s = slice(len(x) // 4, 3 * len(x) // 4)  # steady state, away from the start transient
    return 20 * np.log10(np.sqrt(np.mean(y[s] ** 2)) / np.sqrt(np.mean(x[s] ** 2)))


@pytest.mark.parametrize("f0,gain,q", [(1000.0, 9.0, 1.4), (300.0, -12.0, 0.7), (5000.0, 6.0, 3.0)])
def test_peaking_eq_gain_at_the_centre_equals_the_design(f0, gain, q):
    sec = A.biquad_peaking(f0, gain, q)
    measured = _sine_gain_db(lambda x: A.mic_eq(x, [sec]), f0)
    assert measured == pytest.approx(gain, abs=0.05)
    # an octave and more away the filter leaves the signal alone (Q >= 0.7: < 1/4 of the gain)
    assert abs(_sine_gain_db(lambda x: A.mic_eq(x, [sec]), f0 * 8)) < abs(gain) / 4


def test_shelves_reach_their_gain_beyond_the_corner_and_half_at_it():
    lo = A.biquad_shelf(300.0, 8.0, high=False)
    hi = A.biquad_shelf(4000.0, -6.0, high=True)
    assert abs(A.biquad_response(*lo, [300.0])[0]) == pytest.approx(10 ** (4 / 20), rel=1e-6)
    assert _sine_gain_db(lambda x: A.mic_eq(x, [lo]), 30.0) == pytest.approx(8.0, abs=0.2)
    assert _sine_gain_db(lambda x: A.mic_eq(x, [hi]), 11000.0) == pytest.approx(-6.0, abs=0.2)


def test_mic_eq_equals_scipy_lfilter_of_the_cascade():
    signal = pytest.importorskip("scipy.signal")
    secs = A.random_eq(np.random.default_rng(3), max_db=12)
    x = _white(1.0).astype(np.float64)
    ref = x.copy()
    for b, a in secs:
        ref = signal.lfilter(b, a, ref)
    np.testing.assert_allclose(A.mic_eq(x, secs), ref, atol=1e-5)


def _schroeder_rt60(h):
    """RT60 from the Schroeder backward integral, the −5 … −25 dB line (T20) extrapolated."""
    edc = np.cumsum((h**2)[::-1])[::-1]
    db = 10 * np.log10(edc / edc[0])
    i = np.where((db <= -5) & (db >= -25))[0]
    slope = np.polyfit(i / SAMPLE_RATE, db[i], 1)[0]
    return -60 / slope


@pytest.mark.parametrize("rt60", [0.2, 0.5, 1.2])
def test_room_impulse_response_has_the_requested_rt60(rt60):
    for seed in range(3):
        h = A.room_impulse_response(rt60, np.random.default_rng(seed), drr_db=-6.0)
        assert _schroeder_rt60(h) == pytest.approx(rt60, rel=0.2)


@pytest.mark.parametrize("drr", [-3.0, 0.0, 10.0])
def test_room_impulse_response_direct_to_reverberant_ratio(drr):
    h = A.room_impulse_response(0.4, np.random.default_rng(0), drr_db=drr)
    assert 10 * np.log10(h[0] ** 2 / np.sum(h[1:] ** 2)) == pytest.approx(drr, abs=1e-6)


def test_reverb_keeps_power_length_and_the_direct_path_at_time_zero():
    x = _white(2.0)
    y = A.reverb(x, 0.6, np.random.default_rng(1), drr_db=3.0)
    assert len(y) == len(x)
    assert np.mean(y.astype(np.float64) ** 2) == pytest.approx(np.mean(x.astype(np.float64) ** 2))
    assert A._delay(x, y) == 0


@pytest.mark.parametrize("colour", ["white", "pink", "brown"])
@pytest.mark.parametrize("snr", [0.0, 10.0, 20.0])
def test_noise_snr_measured_equals_the_requested(colour, snr):
    x = _white(2.0, seed=5) * 3
    y = A.add_noise(x, snr, np.random.default_rng(0), colour=colour)
    n = y.astype(np.float64) - x
    measured = 10 * np.log10(np.mean(x.astype(np.float64) ** 2) / np.mean(n**2))
    assert measured == pytest.approx(snr, abs=0.01)


@pytest.mark.parametrize(
    "colour,db_per_decade", [("white", 0.0), ("pink", -10.0), ("brown", -20.0)]
)
def test_noise_colour_has_its_spectral_slope(colour, db_per_decade):
    n = A.coloured_noise(SAMPLE_RATE * 4, np.random.default_rng(0), colour)
    lo, hi = _band_power(n, 100, 200) / 100, _band_power(n, 1000, 2000) / 1000
    assert 10 * np.log10(hi / lo) == pytest.approx(db_per_decade, abs=1.0)


def test_mulaw_has_256_levels_and_g711_quantisation_snr():
    x = A.band_limit(_white(1.0), 8000)
    y = A.mulaw(x, 8000)
    levels = np.unique(np.round(y / np.max(np.abs(y)), 6))
    assert len(levels) <= 256
    e = y.astype(np.float64) - A.band_limit(x, 8000)  # its own band limit, then the quantiser
    snr = 10 * np.log10(np.mean(x.astype(np.float64) ** 2) / np.mean(e**2))
    # 8-bit µ-law is ~38 dB over a wide range of levels (G.711); above 30 dB here
    assert snr > 30


@pytest.mark.parametrize("name,kbps", [("opus", 24), ("mp3", 48)])
def test_codec_round_trip_is_aligned_and_close(name, kbps, speech_dir):
    pytest.importorskip("av")
    from avalips.core.audio import load_audio

    x = load_audio(str(speech_dir / "jfk.wav"))[: 4 * SAMPLE_RATE]
    y = A.codec(x, name, kbps)
    ref = A.band_limit(x, 16000 if name == "opus" else 24000)
    assert len(y) == len(x)
    assert A._delay(ref, y) == 0 and A._delay(y, ref) == 0
    e = y.astype(np.float64) - ref
    assert 10 * np.log10(np.mean(ref.astype(np.float64) ** 2) / np.mean(e**2)) > 10


def test_perturb_dispatches_and_rejects_unknown_kinds():
    x = _white(0.5)
    for kind, amount in [("band", 8000), ("eq", 6), ("reverb", 0.3), ("mulaw", 8000)]:
        y = A.perturb(x, kind, amount, np.random.default_rng(0))
        assert len(y) == len(x) and not np.allclose(y, x)
    with pytest.raises(AvalipsError, match="unknown perturbation 'tape'"):
        A.perturb(x, "tape", 1.0, np.random.default_rng(0))


# ---------------------------------------------------------------- random chains, the Augmenter


@dataclasses.dataclass
class _Utt:  # the fields of train.Utterance the Augmenter reads
    id: str
    speaker: str
    features: np.ndarray
    targets: np.ndarray
    valid: np.ndarray
    classes: np.ndarray
    source: str | None = None


def _cfg(**kw):
    base = dict(
        seed=0,
        aug_copies=2,
        aug_prob=0.5,
        aug_speed=False,
        aug_noise=False,
        aug_silence=False,
        aug_pitch=False,
        aug_formant=False,
        augment_kinds="pitch,reverb,noise,eq,band",
        augment_copies=3,
    )
    return SimpleNamespace(**{**base, **kw})


@pytest.fixture(scope="module")
def utts(tmp_path_factory, speech_dir):
    import soundfile as sf

    from avalips.core.audio import features, load_audio

    x = load_audio(str(speech_dir / "arctic_a0009.wav"))
    d = tmp_path_factory.mktemp("aug")
    out = []
    for i, (a, b) in enumerate([(0, 2), (1, 3)]):
        path = d / f"u{i}.wav"
        sf.write(path, x[a * SAMPLE_RATE : b * SAMPLE_RATE], SAMPLE_RATE)
        f = features(load_audio(str(path)))
        T = len(f)
        t = np.random.default_rng(i).normal(size=(T, 68, 2)).astype(np.float32)
        cls = np.arange(T) % 15
        out.append(_Utt(f"u{i}", "spk", f, t, np.ones(T, bool), cls, str(path)))
    return out


def test_chain_settings_read_the_config_and_refuse_unknown_names():
    kinds, probs, ranges = A.chain_settings(_cfg(augment_kinds=["band", "pitch"]))
    assert kinds == ("pitch", "band")  # in the physical order, not the given one
    assert probs == A.CHAIN_PROBS and ranges["band"] == [8000, 16000]
    _, probs, ranges = A.chain_settings(
        _cfg(augment_probs={"pitch": 1.0}, augment_ranges={"noise": (5, 10)})
    )
    assert probs["pitch"] == 1.0 and ranges["noise"] == [5, 10]
    with pytest.raises(AvalipsError, match="unknown tape"):
        A.chain_settings(_cfg(augment_kinds="pitch,tape"))
    with pytest.raises(AvalipsError, match="augment_probs: unknown key"):
        A.chain_settings(_cfg(augment_probs={"tape": 0.5}))
    with pytest.raises(AvalipsError, match="probability"):
        A.chain_settings(_cfg(augment_probs={"pitch": 1.5}))
    assert A.chain_settings(_cfg(augment_kinds=""))[0] == ()


def test_draw_chain_respects_probabilities_and_ranges():
    kinds, probs, ranges = A.chain_settings(_cfg(augment_kinds=",".join(A.CHAIN_KINDS)))
    rng = np.random.default_rng(0)
    chains = [A.draw_chain(kinds, probs, ranges, rng) for _ in range(2000)]
    assert all(chains)  # never empty
    for k in kinds:
        share = np.mean([any(s == k for s, _ in c) for c in chains])
        # present with its probability (plus the forced step of an otherwise empty chain:
        # at most prod(1 - p) / len(kinds) ≈ 0.2 %), binomial sd <= 1.1 % at n = 2000
        assert share == pytest.approx(probs[k], abs=0.04)
    for c in chains:
        assert [k for k, _ in c] == [k for k in kinds if k in dict(c)]  # physical order
        for k, p in c:
            if k == "pitch":
                assert -4 <= p["amount"] <= 4
            if k == "noise":
                assert 0 <= p["snr_db"] <= 20 and p["colour"] in ("white", "pink", "brown")
            if k == "band":
                assert p["rate"] in (8000, 16000)


def test_each_copy_has_its_own_seed():
    a = A._copy_rng(0, "u1", 2).random(3)
    assert np.array_equal(a, A._copy_rng(0, "u1", 2).random(3))
    assert not np.array_equal(a, A._copy_rng(0, "u1", 1).random(3))
    assert not np.array_equal(a, A._copy_rng(0, "u2", 2).random(3))
    assert not np.array_equal(a, A._copy_rng(1, "u1", 2).random(3))


def test_apply_chain_equals_the_steps_by_hand():
    x = _white(1.0)
    chain = [("gain", {"amount": 6.0}), ("band", {"rate": 16000})]
    y = A.apply_chain(x, chain, np.random.default_rng(0))
    np.testing.assert_array_equal(y, A.band_limit(x * np.float32(10 ** (6 / 20)), 16000))
    chain = [
        ("reverb", {"rt60": 0.4, "drr_db": 3.0}),
        ("noise", {"snr_db": 10.0, "colour": "pink"}),
    ]
    y = A.apply_chain(x, chain, np.random.default_rng(5))
    r = np.random.default_rng(5)
    ref = A.add_noise(A.reverb(x, 0.4, r, 3.0), 10.0, r, "pink")
    np.testing.assert_array_equal(y, ref)


def test_augmenter_chains_cached_and_the_same_in_parallel(utts, tmp_path):
    from avalips.core.audio import features, load_audio

    aug = A.Augmenter(_cfg(), tmp_path / "cache")
    aug.prepare(utts)
    for u in utts:
        copies = aug.copies[u.id]
        assert len(copies) == 3 and len(aug.chains[u.id]) == 3
        for c, desc in zip(copies, aug.chains[u.id], strict=True):
            assert isinstance(c, _Utt) and c.speaker == "spk"  # a full utterance
            assert c.features.shape == u.features.shape
            assert not np.allclose(c.features, u.features)
            assert np.array_equal(c.targets, u.targets)  # no speed step: frames unchanged
            assert desc != "clean"
    # copy 0 of u0 is its chain applied to the audio, by hand
    r = A._copy_rng(0, "u0", 0)
    kinds, probs, ranges = A.chain_settings(_cfg())
    chain = A.draw_chain(kinds, probs, ranges, r)
    assert A.describe_chain(chain) == aug.chains["u0"][0]
    f = features(A.apply_chain(load_audio(utts[0].source), chain, r))
    np.testing.assert_array_equal(aug.copies["u0"][0].features, f[: len(utts[0].features)])
    # the cache gives the same copies back, as full utterances
    again = A.Augmenter(_cfg(), tmp_path / "cache")
    again.prepare(utts)
    for u in utts:
        for a, b in zip(aug.copies[u.id], again.copies[u.id], strict=True):
            assert isinstance(b, _Utt) and b.speaker == "spk"
            np.testing.assert_array_equal(a.features, b.features)
    # two worker processes compute the same numbers
    par = A.Augmenter(_cfg(), None)
    par.prepare(utts, workers=2)
    for u in utts:
        for a, b in zip(aug.copies[u.id], par.copies[u.id], strict=True):
            np.testing.assert_array_equal(a.features, b.features)
        assert par.chains[u.id] == aug.chains[u.id]


def test_augmenter_speed_chain_moves_the_frames(utts):
    aug = A.Augmenter(
        _cfg(augment_kinds="speed", augment_probs={"speed": 1.0}, augment_copies=1), None
    )
    aug.prepare(utts[:1])
    (c,) = aug.copies["u0"]
    f = [
        p["amount"]
        for k, p in A.draw_chain(
            ("speed",), {"speed": 1.0}, A.CHAIN_RANGES, A._copy_rng(0, "u0", 0)
        )
    ][0]
    u = utts[0]
    T = len(c.features)
    assert abs(T - len(u.features) / f) <= 1
    # new frame t shows the face of original time t * f
    np.testing.assert_allclose(c.targets, A.resample_frames(u, f, T)[0])
