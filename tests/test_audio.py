"""audio: loading, resampling, features (DESIGN step 1) against known answers.

The reference for the features is python_speech_features itself, called on the very window
DESIGN step 1 names; for resampling, the analytic tone and scipy's polyphase resampler.
"""

from __future__ import annotations

import numpy as np
import pytest
import soundfile

from avalips.core import audio
from avalips.core.audio import (
    FEATURE_DIM,
    FeatureStream,
    features,
    frame_rms,
    iter_audio,
    load_audio,
)
from avalips.core.errors import AvalipsError
from avalips.core.timebase import HOP, LOOKAHEAD, SAMPLE_RATE, WINDOW, frame_window, n_frames

psf = pytest.importorskip("python_speech_features")

GRID_CLIP = "s1/bbaf2n.mkv"


def _window(x: np.ndarray, t: int) -> np.ndarray:
    """Frame t's window, built from its definition: zeros outside the clip."""
    start, end = frame_window(t)
    w = np.zeros(end - start)
    lo, hi = max(start, 0), min(end, len(x))
    if hi > lo:
        w[lo - start : hi - start] = x[lo:hi]
    return w


def _psf_features(w: np.ndarray) -> np.ndarray:
    kw = dict(
        samplerate=SAMPLE_RATE, winlen=WINDOW / SAMPLE_RATE, winstep=HOP / SAMPLE_RATE,
        nfilt=26, nfft=8192, lowfreq=0, highfreq=12500, preemph=0.97,
    )  # fmt: skip
    mfcc = psf.mfcc(w, numcep=13, ceplifter=22, appendEnergy=True, **kw)
    fbank = psf.logfbank(w, **kw)
    ssc = psf.ssc(w, **kw)
    assert mfcc.shape[0] == fbank.shape[0] == ssc.shape[0] == 1  # one window, one frame
    return np.concatenate([mfcc[0], fbank[0], ssc[0]])


def _assert_features_close(ours: np.ndarray, ref: np.ndarray) -> None:
    # float32 tolerance: relative 1e-5; MFCC/MFB near zero also get an absolute 1e-4
    np.testing.assert_allclose(ours[:, :39], ref[:, :39], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(ours[:, 39:], ref[:, 39:], rtol=1e-5)


@pytest.mark.parametrize("clip", ["jfk.wav", "arctic_a0009.wav", "english.wav"])
def test_features_equal_python_speech_features(speech_dir, clip):
    x = load_audio(speech_dir / clip)
    ours = features(x)
    assert ours.shape == (n_frames(len(x)), FEATURE_DIM) and ours.dtype == np.float32
    t = len(ours)
    frames = sorted({0, 1, 2, 3, t // 3, t // 2, t - 4, t - 3, t - 2, t - 1} | set(range(5, t, 7)))
    ref = np.stack([_psf_features(_window(x, f)) for f in frames])
    _assert_features_close(ours[frames], ref)


def test_silence_gives_finite_features_equal_to_psf():
    x = np.zeros(3 * SAMPLE_RATE, np.float32)
    x[40_000:40_100] = 0.1  # one click: windows around it are not silent, the others are
    ours = features(x)
    assert np.isfinite(ours).all()
    frames = [0, 10, 40, 41, 74]
    _assert_features_close(ours[frames], np.stack([_psf_features(_window(x, f)) for f in frames]))
    # silent frames: c0 and every MFB are log(eps), as in psf
    assert ours[0, 0] == pytest.approx(np.log(np.finfo(float).eps))


def test_all_silent_file_loads_and_gives_finite_features(tmp_path):
    path = tmp_path / "silence.wav"
    soundfile.write(str(path), np.zeros(16000, np.int16), 16000)
    x = load_audio(path)
    assert len(x) == SAMPLE_RATE and not x.any()
    f = features(x)
    assert f.shape == (25, FEATURE_DIM) and np.isfinite(f).all()
    assert not frame_rms(x).any()


def test_frame_count_of_a_grid_clip_is_the_timebase_and_video_count(grid_dir):
    x = load_audio(grid_dir / GRID_CLIP)
    # 131 328 samples per channel at 44.1 kHz (NOTES) -> 74 449 at 25 kHz -> 75 frames,
    # the clip's 75 video frames
    assert len(x) == round(131_328 * SAMPLE_RATE / 44_100)
    assert n_frames(len(x)) == 75
    assert features(x).shape == (75, FEATURE_DIM)
    assert frame_rms(x).shape == (75,)


def test_mkv_audio_is_the_mean_of_its_channels(grid_dir):
    import av

    path = grid_dir / GRID_CLIP
    native = load_audio(path, sample_rate=44_100)
    with av.open(str(path)) as c:
        rs = av.AudioResampler(format="fltp")  # float planar, channels kept apart
        planes = [f.to_ndarray() for fr in c.decode(audio=0) for f in rs.resample(fr)]
    stereo = np.concatenate(planes, axis=1)
    assert stereo.shape == (2, 131_328)
    np.testing.assert_allclose(native, stereo.mean(axis=0), atol=1e-7)
    # the clip peaks at full scale: the mean stays within ±1, (L+R)/√2 would not
    assert 0.9 < np.abs(native).max() <= 1.0
    assert np.abs(load_audio(path)).max() < 1.01  # resampling may ring a hair above


def test_resampled_16k_wav_equals_the_tone_and_resample_poly(tmp_path):
    from scipy.signal import resample_poly

    sr = 16_000
    n = 2 * sr
    tone = lambda t: 0.4 * np.sin(2 * np.pi * 440 * t) + 0.2 * np.sin(2 * np.pi * 3000 * t + 1)  # noqa: E731
    x = tone(np.arange(n) / sr).astype(np.float32)
    path = tmp_path / "tone16k.wav"
    soundfile.write(str(path), x, sr, subtype="FLOAT")
    y = load_audio(path)
    assert len(y) == n * SAMPLE_RATE // sr == 50_000
    inner = slice(500, -500)  # away from the edges, where any filter sees zeros
    truth = tone(np.arange(len(y)) / SAMPLE_RATE)
    np.testing.assert_allclose(y[inner], truth[inner], atol=1e-5)  # soxr HQ: ~3e-7 measured
    # scipy's default polyphase filter is shorter: it is itself ~5e-4 off the tone
    np.testing.assert_allclose(y[inner], resample_poly(x, 25, 16)[inner], atol=1e-3)
    np.testing.assert_allclose(audio.resample(x, sr), y, atol=1e-7)


@pytest.mark.parametrize("rate", [8000, 16000, 44100, 48000])
def test_stream_resampler_is_chunk_invariant(rate):
    """Any chunking, down to one sample per push, gives the one-shot samples (to 1 ULP), and
    every output comes out as soon as its inputs (delay_ms of lookahead) have arrived."""
    rng = np.random.default_rng(1)
    x = rng.standard_normal(rate).astype(np.float32)
    whole = audio.resample(x, rate, low_delay=True)
    assert len(whole) == SAMPLE_RATE  # round(n * 25000 / rate), as soxr
    for sizes in (rng.integers(1, 5000, 400), [1] * 3000 + [len(x)], [len(x)]):
        rs = audio.StreamResampler(rate)
        parts, i = [], 0
        for n in sizes:
            parts.append(rs.push(x[i : i + n]))
            i += n
            # outputs so far: those at times up to delay_ms before the input's end
            done = sum(len(p) for p in parts)
            t_end = min(i, len(x)) / rate - rs.delay_ms / 1000
            assert abs(done - max(0.0, t_end) * SAMPLE_RATE) <= 1, (i, done)
            if i >= len(x):
                break
        parts.append(rs.flush())
        # Each output is a float64 dot product rounded to float32. The chunking changes how
        # many rows each product has, and a BLAS may order a row's sum by the row count
        # (float64 rounding, ~1e-16 relative, 2**29 times below a float32 ULP): the rounding
        # to float32 can then land one ULP apart, never more. (Equal here on OpenBLAS's
        # default, Haswell, Zen and Sandybridge kernels; 1 ULP keeps other CPUs green.)
        np.testing.assert_array_max_ulp(np.concatenate(parts)[: len(whole)], whole, maxulp=1)
    assert rs.delay_ms <= (4.3 if rate == 8000 else 2.2)


@pytest.mark.parametrize("rate", [16000, 44100, 48000])
def test_low_delay_resampler_passband_and_stopband(rate):
    """Known answers: tones below the passband edge come out as the same tones at 25 kHz, in
    phase (linear phase, no shift); a tone above the lower Nyquist frequency is gone."""
    n = rate
    t_in, t_out = np.arange(n) / rate, np.arange(SAMPLE_RATE) / SAMPLE_RATE
    edge = min(rate, SAMPLE_RATE) / 2 - 1300  # the transition band is 1.25 kHz
    tones = [(0.3, 200.0, 0.0), (0.2, 1500.0, 1.0), (0.2, edge - 500, 2.0)]
    x = sum(a * np.sin(2 * np.pi * f * t_in + p) for a, f, p in tones).astype(np.float32)
    y = audio.resample(x, rate, low_delay=True)
    truth = sum(a * np.sin(2 * np.pi * f * t_out + p) for a, f, p in tones)
    inner = slice(200, -200)  # away from the edges, where the filter sees zeros
    assert np.abs(y - truth)[inner].max() < 1e-4  # 80 dB: ripple ~1e-4 near the edge
    stop = min(rate, SAMPLE_RATE) / 2 + 300
    if stop < rate / 2:  # a tone the input can carry but the output must not
        z = audio.resample(np.sin(2 * np.pi * stop * t_in).astype(np.float32), rate, low_delay=True)
        assert 20 * np.log10(np.abs(z[inner]).max()) < -70


@pytest.mark.parametrize(
    "clip, chunk_seconds",
    [("speech/jfk.wav", 1.3), ("speech/english.wav", 0.05), ("grid/" + GRID_CLIP, 0.7)],
)
def test_iter_audio_equals_load_audio(shared, clip, chunk_seconds):
    path = shared / "data" / clip
    chunks = list(iter_audio(path, chunk_seconds=chunk_seconds))
    whole = load_audio(path, low_delay=True)
    assert len(chunks) >= 2
    assert max(len(c) for c in chunks[:-1]) < 2 * chunk_seconds * SAMPLE_RATE + 5000
    # the stream resampler in pieces against in one go: 1 float32 ULP, as above
    np.testing.assert_array_max_ulp(np.concatenate(chunks), whole, maxulp=1)


def _stream(x: np.ndarray, sizes) -> tuple[np.ndarray, FeatureStream]:
    fs = FeatureStream()
    out, i = [], 0
    for n in sizes:
        chunk = x[i : i + n]
        i += len(chunk)
        got = fs.push(chunk)
        # every frame whose window has fully arrived, and no other
        ready = (i - LOOKAHEAD) // HOP + 1 if i >= LOOKAHEAD else 0
        assert fs.frames_emitted == ready and got.shape[1] == FEATURE_DIM
        out.append(got)
        if i >= len(x):
            break
    out.append(fs.flush())
    return np.concatenate(out), fs


def test_feature_stream_equals_offline_for_random_chunks(speech_dir):
    x = load_audio(speech_dir / "jfk.wav")[: 4 * SAMPLE_RATE + 321]
    offline = features(x)
    rng = np.random.default_rng(2024)
    cases = {
        "one sample": [1] * len(x),
        "random": rng.integers(1, 7000, size=len(x)).tolist(),
        "tiny and huge": [1, 2, 999, 1000, 1001, 3249, 1, 10**7],
        "all at once": [len(x)],
    }
    for name, sizes in cases.items():
        streamed, fs = _stream(x, sizes)
        assert streamed.shape == offline.shape, name
        np.testing.assert_allclose(streamed, offline, rtol=1e-6, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(fs.last_rms, frame_rms(x)[-len(fs.last_rms) :], rtol=1e-5)


@pytest.mark.parametrize("n", [0, 1, 999, 1000, 1001, 3250, 6251])
def test_feature_stream_frame_total_is_the_timebase(n):
    x = np.random.default_rng(n).standard_normal(n).astype(np.float32) * 0.1
    streamed, fs = _stream(x, [n])
    assert len(streamed) == n_frames(n) == fs.frames_emitted
    if n:
        np.testing.assert_allclose(streamed, features(x), rtol=1e-6, atol=1e-6)


def test_feature_stream_reset():
    x = np.random.default_rng(0).standard_normal(5000).astype(np.float32)
    fs = FeatureStream()
    fs.push(x)
    fs.flush()
    with pytest.raises(RuntimeError):
        fs.push(x)
    fs.reset()
    assert fs.frames_emitted == 0
    np.testing.assert_allclose(np.concatenate([fs.push(x), fs.flush()]), features(x), atol=1e-6)


def test_frame_rms_known_answer():
    x = np.full(10 * HOP, 0.5, np.float32)
    rms = frame_rms(x)
    # frame 0's window: 3000 zeros then 3250 samples of 0.5; frame 5's: all 0.5
    assert rms[0] == pytest.approx(0.5 * np.sqrt(3250 / 6250), rel=1e-6)
    assert rms[5] == pytest.approx(0.5, rel=1e-6)


def test_sample_clip_is_packaged_speech(speech_dir):
    path = audio.sample_path()
    assert path.is_file() and path.stat().st_size < 400_000
    np.testing.assert_array_equal(load_audio(path), load_audio(speech_dir / "jfk.wav"))


# --------------------------------------------------------------------------- bad input


def _write_no_audio_video(path):
    import av

    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=25)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for _ in range(5):
            frame = av.VideoFrame.from_ndarray(np.zeros((48, 64, 3), np.uint8), format="rgb24")
            for packet in s.encode(frame):
                c.mux(packet)
        for packet in s.encode():
            c.mux(packet)


def _bad_files(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "noise.wav").write_bytes(b"RIFF" + rng.bytes(3000))
    (tmp_path / "noise.flac").write_bytes(rng.bytes(3000))
    (tmp_path / "noise.mkv").write_bytes(rng.bytes(3000))
    (tmp_path / "empty_file.mp3").write_bytes(b"")
    soundfile.write(str(tmp_path / "empty.wav"), np.zeros(0, np.int16), 16000)
    nan = np.zeros(16000, np.float32)
    nan[100] = np.nan
    soundfile.write(str(tmp_path / "nan.wav"), nan, 16000, subtype="FLOAT")
    inf = np.zeros(16000, np.float32)
    inf[5] = np.inf
    soundfile.write(str(tmp_path / "inf.wav"), inf, 16000, subtype="FLOAT")
    soundfile.write(str(tmp_path / "short.wav"), np.ones(600, np.int16), 16000)  # 37.5 ms
    good = np.zeros(16000, np.int16)
    soundfile.write(str(tmp_path / "cut.flac"), good, 16000)
    data = (tmp_path / "cut.flac").read_bytes()
    (tmp_path / "cut.flac").write_bytes(data[: len(data) // 2] + rng.bytes(200))
    _write_no_audio_video(tmp_path / "video_only.mkv")
    (tmp_path / "a_folder.wav").mkdir()
    return {
        "missing.wav": "no such file",
        "noise.wav": "",
        "noise.flac": "",
        "noise.mkv": "",
        "empty_file.mp3": "",
        "empty.wav": "no audio samples",
        "nan.wav": "NaN",
        "inf.wav": "NaN or infinite",
        "short.wav": "shorter than one frame",
        "video_only.mkv": "no audio stream",
        "a_folder.wav": "folder",
    }


def test_bad_files_raise_one_line_naming_the_file(tmp_path):
    for name, problem in _bad_files(tmp_path).items():
        path = tmp_path / name
        for load in (load_audio, lambda p: np.concatenate(list(iter_audio(p)))):
            with pytest.raises(AvalipsError) as err:
                load(path)
            msg = str(err.value)
            assert str(path) in msg and problem in msg and "\n" not in msg, (name, msg)


def test_truncated_flac_is_refused_or_read_whole(tmp_path):
    # a FLAC cut in half may decode to its first part or fail; it must never crash otherwise
    _bad_files(tmp_path)
    path = tmp_path / "cut.flac"
    try:
        x = load_audio(path)
    except AvalipsError as exc:
        assert str(path) in str(exc)
    else:
        assert np.isfinite(x).all()


@pytest.mark.parametrize("keep", [0.15, 0.5])
def test_truncated_grid_video_is_refused_not_read_in_part(grid_dir, tmp_path, keep):
    # a cut .mkv decodes without error up to the cut; its header still says 3 s
    data = (grid_dir / GRID_CLIP).read_bytes()
    path = tmp_path / "cut.mkv"
    path.write_bytes(data[: int(len(data) * keep)])
    for load in (load_audio, lambda p: list(iter_audio(p))):
        with pytest.raises(AvalipsError, match=r"cut\.mkv: truncated or corrupt .* of the 3\.00 s"):
            load(path)


def test_check_samples():
    assert audio.check_samples(np.array([0, 16384, -32768], np.int16)).tolist() == [0, 0.5, -1]
    with pytest.raises(AvalipsError, match="mic: contains NaN"):
        audio.check_samples(np.array([0.0, np.nan]), "mic")
    with pytest.raises(AvalipsError, match="mono 1-D"):
        audio.check_samples(np.zeros((10, 2)), "mic")
    with pytest.raises(AvalipsError, match="shorter than one frame"):
        audio.check_samples(np.zeros(HOP - 1), "mic", min_samples=HOP)
    with pytest.raises(AvalipsError, match="sample rate"):
        audio.resample(np.zeros(10), 0)


def _write_m4a(path, x, sr):
    import av

    with av.open(str(path), "w") as c:
        s = c.add_stream("aac", rate=sr, layout="stereo")
        frame = av.AudioFrame.from_ndarray(
            np.ascontiguousarray(x.T), format="fltp", layout="stereo"
        )
        frame.sample_rate = sr
        for packet in s.encode(frame):
            c.mux(packet)
        for packet in s.encode(None):
            c.mux(packet)


@pytest.mark.parametrize("fmt", ["flac", "ogg", "mp3", "m4a"])
def test_compressed_stereo_44k_files_load_as_the_mean_tone(tmp_path, fmt):
    sr, n = 44_100, 44_100
    t = np.arange(n) / sr
    left = 0.5 * np.sin(2 * np.pi * 300 * t)
    right = 0.3 * np.sin(2 * np.pi * 300 * t)  # in phase: the mean is 0.4 sin
    x = np.stack([left, right], axis=1).astype(np.float32)
    path = tmp_path / f"tone.{fmt}"
    if fmt == "m4a":
        _write_m4a(path, x, sr)  # AAC: soundfile cannot, PyAV reads it
    else:
        soundfile.write(str(path), x, sr)
    y = load_audio(path)
    # lossy codecs pad and delay a little: length within 50 ms, the tone found by correlation
    assert abs(len(y) - n * SAMPLE_RATE // sr) < 0.05 * SAMPLE_RATE
    mid = y[len(y) // 4 : 3 * len(y) // 4]
    tt = np.arange(len(y)) / SAMPLE_RATE
    ref = np.stack([np.sin(2 * np.pi * 300 * tt), np.cos(2 * np.pi * 300 * tt)], 1)
    ref = ref[len(y) // 4 : 3 * len(y) // 4]
    coef, *_ = np.linalg.lstsq(ref, mid, rcond=None)
    assert np.hypot(*coef) == pytest.approx(0.4, rel=0.03)
    assert np.abs(mid - ref @ coef).max() < 0.05  # codec noise; (L+R)/√2 would be 0.57


def test_features_of_many_jobs_batched_equal_each_job_alone(speech_dir):
    """frames_features_many (a BatchedStreamer's tick): jobs of 0 to 38 frames from
    two clips, FFT blocks spanning jobs, the same features and RMS as one job at a time."""
    from avalips.core.audio import frames_features, frames_features_many

    jobs = []
    for name, sizes in (("jfk.wav", [1000, 40_000, 3000]), ("english.wav", [5000, 200, 1000])):
        fs = FeatureStream()
        x = load_audio(speech_dir / name)
        pos = 0
        for n in sizes:
            jobs.append(fs.push_job(x[pos : pos + n]))
            pos += n
    ks = [k for _, k in jobs]
    assert 0 in ks and 1 in ks and max(ks) >= 38 and sum(ks) > 16  # blocks span jobs
    for (feats, rms), job in zip(frames_features_many(jobs), jobs, strict=True):
        want_feats, want_rms = frames_features(*job)
        assert feats.shape == want_feats.shape == (job[1], FEATURE_DIM)
        np.testing.assert_allclose(feats, want_feats, rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(rms, want_rms)
