"""Offline animation: one code path with streaming, bounded memory, bad input, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import soundfile as sf

from avalips import AvalipsError
from avalips.cli import main
from avalips.core import audio as audio_mod
from avalips.core.timebase import n_frames
from avalips.network.engine import Engine
from avalips.runtime.inference import Streamer, animate


def _stream(x, rate, chunks, **kw):
    s = Streamer(rate, **kw)
    frames, i = [], 0
    for n in chunks:
        frames += s.push(x[i : i + n])
        i += n
    frames += s.push(x[i:])
    frames += s.flush()
    assert [f.index for f in frames] == list(range(len(frames)))
    return np.stack([f.weights for f in frames])


def test_engine_run_continues_the_streaming_state(speech_dir):
    eng = Engine("tiny-random")
    feats = audio_mod.features(audio_mod.load_audio(speech_dir / "jfk.wav"))[:120]
    state = eng.init_state(1)
    stepped = []
    for row in feats:
        a, state = eng.step(row[None], state)
        stepped.append(a[0])
    st = eng.init_state(1)
    a1, st = eng.run_stream(feats[:50], st)
    a2, st = eng.run_stream(feats[50:], st)
    np.testing.assert_allclose(np.concatenate([a1, a2]), np.stack(stepped), atol=1e-5)
    np.testing.assert_allclose(a1, eng.run(feats[:50]), atol=1e-5)
    for got, want in zip(st, state, strict=True):
        np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.parametrize("smoothing_ms", [0.0, 80.0])
def test_offline_equals_streaming_at_16k_in_random_chunks(speech_dir, smoothing_ms):
    path = speech_dir / "arctic_a0009.wav"
    x, rate = sf.read(path, dtype="float32")
    assert rate == 16000  # resampling is on the path
    kw = {"model": "tiny-random", "avatar": None, "smoothing_ms": smoothing_ms}
    offline = animate(path, **kw)
    assert offline.n_frames == n_frames(len(audio_mod.load_audio(path)))
    rng = np.random.default_rng(7)
    for _ in range(2):
        chunks = rng.integers(1, 4000, size=len(x) // 1500).tolist()
        np.testing.assert_allclose(_stream(x, rate, chunks, **kw), offline.weights, atol=1e-5)
    arr = animate(x, sample_rate=rate, **kw)  # an array goes the same way
    np.testing.assert_allclose(arr.weights, offline.weights, atol=1e-5)
    assert (offline.weights.std(axis=0) > 1e-3).any()  # it moves with the speech


def test_offline_streams_the_file_in_chunks(speech_dir, monkeypatch):
    path = speech_dir / "jfk.wav"
    whole = animate(path, model="tiny-random", avatar=None)

    def no_whole_file(*a, **k):
        raise AssertionError("animate must not load the whole file")

    monkeypatch.setattr(audio_mod, "load_audio", no_whole_file)
    pieces = animate(path, model="tiny-random", avatar=None, chunk_seconds=0.7)
    np.testing.assert_allclose(pieces.weights, whole.weights, atol=1e-6)
    assert whole.source["duration_s"] == pytest.approx(11.0, abs=0.01)
    assert whole.source["sample_rate"] == 16000


def test_default_avatar_shapes_sum_to_one(speech_dir):
    anim = animate(speech_dir / "english.wav", model="tiny-random")
    assert anim.shapes[0] == "viseme_sil" and anim.shapes[1] == "viseme_PP"
    assert len(anim.shapes) == len(anim.classes) == 15
    np.testing.assert_allclose(anim.weights.sum(axis=1), 1.0, atol=1e-5)
    assert anim.weights.min() >= 0 and anim.weights.max() <= 1
    assert anim.model_info["name"] == "tiny-random" and len(anim.model_info["sha256"]) == 64


def test_gain_by_shape_name(speech_dir):
    path = speech_dir / "english.wav"
    base = animate(path, model="tiny-random", avatar=None)
    muted = animate(path, model="tiny-random", avatar=None, gains={"viseme_aa": 0.0})
    k = base.shapes.index("viseme_aa")
    assert base.weights[:, k].max() > 0.01 and muted.weights[:, k].max() == 0
    np.testing.assert_allclose(
        muted.weights[:, 0], base.weights[:, 0] + base.weights[:, k], atol=1e-5
    )
    with pytest.raises(AvalipsError, match="no such shape"):
        animate(path, model="tiny-random", avatar=None, gains={"viseme_zz": 1.0})


def test_bad_input(tmp_path, speech_dir):
    with pytest.raises(AvalipsError, match="nothing.wav"):
        animate(tmp_path / "nothing.wav", model="tiny-random", avatar=None)
    corrupt = tmp_path / "corrupt.wav"
    corrupt.write_bytes(b"RIFF1234WAVEfmt garbage")
    with pytest.raises(AvalipsError, match="corrupt.wav"):
        animate(corrupt, model="tiny-random", avatar=None)
    with pytest.raises(AvalipsError, match="no samples"):
        animate(np.zeros(0, np.float32), model="tiny-random", avatar=None)
    with pytest.raises(AvalipsError, match="sample_rate"):
        animate(np.zeros(100, np.float32), sample_rate=0, model="tiny-random", avatar=None)
    with pytest.raises(AvalipsError, match="viseme set 'neti13': model 'tiny-random' predicts"):
        animate(speech_dir / "jfk.wav", model="tiny-random", avatar=None, viseme_set="neti13")
    for bad in (-1.0, float("nan"), "2"):
        with pytest.raises(AvalipsError, match=r"gain for 'viseme_aa' .*: must be a finite"):
            animate(speech_dir / "jfk.wav", model="tiny-random", gains={"viseme_aa": bad})
    with pytest.raises(AvalipsError, match="viseme map 'other': no such map"):
        animate(speech_dir / "jfk.wav", model="tiny-random", avatar=None, viseme_set="other")


def test_cli_animate_writes_json_and_refuses_missing_folder(tmp_path, speech_dir, capsys):
    out = tmp_path / "jfk.json"
    rc = main(
        [
            "animate",
            str(speech_dir / "jfk.wav"),
            "-o",
            str(out),
            "--model",
            "tiny-random",
            "--no-progress",
            "--smoothing-ms",
            "50",
            "--gain",
            "viseme_aa=1.5",
        ]
    )
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["format"] == "avalips.animation" and len(doc["weights"]) == 275
    bad = tmp_path / "missing" / "x.json"
    assert (
        main(
            [
                "animate",
                str(speech_dir / "jfk.wav"),
                "-o",
                str(bad),
                "--model",
                "tiny-random",
                "--no-progress",
            ]
        )
        == 1
    )
    assert "does not exist" in capsys.readouterr().err and not bad.parent.exists()
    assert main(["animate", "-o", str(tmp_path / "x.bin"), "--model", "tiny-random"]) == 1


def test_cli_animate_default_is_the_packaged_sample(tmp_path):
    out = tmp_path / "sample.csv"
    assert main(["animate", "-o", str(out), "--model", "tiny-random", "--no-progress"]) == 0
    rows = out.read_text().splitlines()
    want = n_frames(len(audio_mod.load_audio(audio_mod.sample_path())))
    assert len(rows) == want + 1 and rows[0].startswith("time_s,viseme_sil,viseme_PP")


def test_delayed_model_offline_equals_streaming_and_keeps_the_frame_count(speech_dir, tmp_path):
    """The 50 ms model (delay_frames = 2) on real speech: streamed in random chunk sizes it
    gives the offline weights, as many frames as the audio has, and records its lookahead."""
    path = speech_dir / "arctic_a0009.wav"
    x, rate = sf.read(path, dtype="float32")
    kw = {"model": "lowlat50", "avatar": None, "smoothing_ms": 40.0}
    offline = animate(path, **kw)
    assert offline.n_frames == n_frames(len(audio_mod.load_audio(path)))
    assert offline.lookahead_ms == 50
    rng = np.random.default_rng(11)
    for _ in range(2):
        chunks = rng.integers(1, 4000, size=len(x) // 1500).tolist()
        np.testing.assert_allclose(_stream(x, rate, chunks, **kw), offline.weights, atol=1e-5)
    assert (offline.weights.std(axis=0) > 1e-2).any()  # a trained model moving with speech
    # the network's frame t is the engine's: delayed by two frames against its features
    x25 = audio_mod.load_audio(path)  # at 25 kHz: no resampler on the path
    plain = animate(x25, model="lowlat50", avatar=None, silence_gate_db=None)
    np.testing.assert_allclose(
        plain.alpha(), Engine("lowlat50").run(audio_mod.features(x25)), atol=1e-5
    )
    out = offline.save(tmp_path / "a.json")
    assert json.loads(out.read_text())["lookahead_ms"] == 50
    for n in (1, 900, 2100):  # clips shorter than the delay: still n_frames(n) frames
        clip = np.zeros(n, np.float32)
        got = _stream(clip, 25000, [], model="lowlat50", avatar=None)
        assert len(got) == n_frames(n) == animate(clip, model="lowlat50", avatar=None).n_frames


@pytest.mark.parametrize("model", ["default", "lowlat50"])
def test_torch_engine_gives_the_numpy_engine_numbers(speech_dir, model):
    """The reference path (``engine="torch"``): offline in pieces (its run_stream) and
    streamed frame by frame, both within 1e-5 of the light engine."""
    pytest.importorskip("torch")
    path = speech_dir / "jfk.wav"
    kw = {"model": model, "avatar": None}
    light = animate(path, **kw)
    ref = animate(path, engine="torch", **kw)
    assert ref.n_frames == light.n_frames == 275
    np.testing.assert_allclose(ref.weights, light.weights, atol=1e-5)
    x, rate = sf.read(path, dtype="float32")
    chunks = np.random.default_rng(3).integers(200, 3000, size=len(x) // 800).tolist()
    streamed = _stream(x, rate, chunks, engine="torch", **kw)
    np.testing.assert_allclose(streamed, light.weights, atol=1e-5)
