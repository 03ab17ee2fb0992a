"""Streaming: frames as soon as their lookahead arrived, bad chunks change nothing, batching."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

from avalips import AvalipsError
from avalips.core.timebase import HOP, LOOKAHEAD, SAMPLE_RATE
from avalips.runtime.inference import BatchedStreamer, Streamer

KW = {"model": "tiny-random", "avatar": None}


def _push_all(s, x, chunks):
    """Frames and, per frame, the input samples pushed when it came out."""
    frames, pushed_at, i = [], [], 0
    for n in chunks:
        got = s.push(x[i : i + n])
        i += n
        frames += got
        pushed_at += [i] * len(got)
    return frames, pushed_at, i


def test_frames_come_out_within_one_hop_of_their_lookahead(speech_dir):
    x = sf.read(speech_dir / "english.wav", dtype="float32")[0]
    from avalips.core.audio import resample

    x = resample(x, 8000, SAMPLE_RATE)  # at 25 kHz: no resampler on the path
    rng = np.random.default_rng(3)
    s = Streamer(SAMPLE_RATE, **KW)
    frames, pushed_at, _ = _push_all(s, x, rng.integers(1, HOP, size=len(x) // 400))
    assert len(frames) > 50
    for f, n in zip(frames, pushed_at, strict=True):
        need = f.index * HOP + LOOKAHEAD
        assert need <= n < need + HOP, (f.index, n)  # not before its audio, at most a hop late
        assert f.time_s == pytest.approx(f.index / 25)
    lat = s.latency
    assert lat.lookahead_ms == 130 and lat.buffering_ms == 0 and lat.compute_ms > 0


@pytest.mark.parametrize("rate", [16000, 48000])
def test_resampled_frames_come_out_within_one_hop_of_their_lookahead(speech_dir, rate):
    """At 16 and 48 kHz the resampler's own lookahead (its delay, ~2 ms) is all the streamer
    adds: frame t comes out once its 130 ms of lookahead and that delay have arrived, and no
    later than 130 ms + one 40 ms hop after its time; ``latency`` reports that delay."""
    from avalips.core.audio import StreamResampler, resample

    x, sr = sf.read(speech_dir / "arctic_a0009.wav", dtype="float32")
    x = resample(x, sr, rate)  # soxr: just a 48 kHz input signal
    delay = StreamResampler(rate).delay_ms / 1000
    assert 0 < delay <= 0.0022
    s = Streamer(rate, **KW)
    chunk = rate // 100  # 10 ms, a typical audio callback
    frames, pushed_at, _ = _push_all(s, x, [chunk] * (len(x) // chunk))
    assert len(frames) > 50
    for f, n in zip(frames, pushed_at, strict=True):
        arrived_s = n / rate
        assert arrived_s >= f.time_s + 0.130 + delay - 1e-9  # not before its audio
        assert arrived_s - chunk / rate < f.time_s + 0.130 + delay + 1 / SAMPLE_RATE  # asap
        assert arrived_s <= f.time_s + 0.130 + 0.040  # the bound: lookahead + a hop
    lat = s.latency
    assert lat.buffering_ms == pytest.approx(delay * 1000, abs=1000 / SAMPLE_RATE)


def test_bad_chunks_are_refused_and_change_nothing(speech_dir):
    x, rate = sf.read(speech_dir / "arctic_a0009.wav", dtype="float32")
    ref, _, _ = _push_all(Streamer(rate, **KW), x, [3000] * (len(x) // 3000 + 1))
    s = Streamer(rate, **KW)
    bad = [
        x[:100].astype(np.float64),
        (x[:100] * 32767).astype(np.int16),
        x[:200].reshape(2, -1),
        np.array([0.1, np.nan], np.float32),
        np.array([np.inf], np.float32),
        [0.0, 0.1],
    ]
    frames, i = [], 0
    while i < len(x):
        frames += s.push(x[i : i + 3000])
        i += 3000
        with pytest.raises(AvalipsError, match="audio chunk"):
            s.push(bad[(i // 3000) % len(bad)])
    assert len(frames) == len(ref)
    np.testing.assert_array_equal(
        np.stack([f.weights for f in frames]), np.stack([f.weights for f in ref])
    )


@pytest.mark.parametrize("rate", [0, -16000, 44100.5, True, "16000", float("nan")])
def test_bad_sample_rate(rate):
    with pytest.raises(AvalipsError, match="sample_rate"):
        Streamer(rate, **KW)


def test_reset_flush_and_push_after_flush(speech_dir):
    x, rate = sf.read(speech_dir / "jfk.wav", dtype="float32")
    x = x[: 2 * rate]
    s = Streamer(rate, **KW)
    first = s.push(x) + s.flush()
    assert len(first) == 50  # 2 s at 25 fps
    assert s.flush() == []
    with pytest.raises(AvalipsError, match="reset"):
        s.push(x)
    s.reset()
    again = s.push(x[:1000]) + s.push(x[1000:]) + s.flush()
    assert [f.index for f in again] == list(range(50))
    np.testing.assert_allclose(
        np.stack([f.weights for f in again]), np.stack([f.weights for f in first]), atol=1e-6
    )


def test_batched_streams_equal_their_own_streamers(speech_dir):
    files = ["jfk.wav", "arctic_a0009.wav", "english.wav", "jfk.wav", "english.wav"]
    clips = [sf.read(speech_dir / f, dtype="float32") for f in files]
    clips = [(x[: 3 * r], r) for x, r in clips]
    rng = np.random.default_rng(5)
    bs = BatchedStreamer(16000, **KW)
    ids = [bs.open(r) for _, r in clips]
    got = {i: [] for i in ids}
    pos = [0] * len(clips)
    while any(p < len(x) for p, (x, _) in zip(pos, clips, strict=True)):
        for k, (sid, (x, _)) in enumerate(zip(ids, clips, strict=True)):
            n = int(rng.integers(100, 2500))
            if pos[k] < len(x) and rng.random() < 0.8:
                bs.push(sid, x[pos[k] : pos[k] + n])
                pos[k] += n
        for sid, frames in bs.step().items():
            got[sid] += frames
    for sid in ids[:2]:  # end two streams; a new one reuses a slot from the start
        got[sid] += bs.flush(sid)
    late = bs.open(clips[0][1])
    bs.push(late, clips[0][0])
    late_frames = bs.step()[late] + bs.flush(late)
    for sid in ids[2:]:
        got[sid] += bs.flush(sid)
    assert len(bs) == 0
    for sid, (x, r) in zip(ids, clips, strict=True):
        s = Streamer(r, **KW)
        want = np.stack([f.weights for f in s.push(x) + s.flush()])
        frames = got[sid]
        assert [f.index for f in frames] == list(range(len(want)))
        np.testing.assert_allclose(np.stack([f.weights for f in frames]), want, atol=1e-5)
    np.testing.assert_allclose(
        np.stack([f.weights for f in late_frames]),
        np.stack([f.weights for f in got[ids[0]]]),
        atol=1e-5,
    )
    with pytest.raises(AvalipsError, match="no such open stream"):
        bs.push(ids[0], clips[0][0])


def test_delayed_model_frames_come_out_within_one_hop_of_its_shorter_lookahead(speech_dir):
    """The 50 ms model: frame t comes out once the audio reaches t * 40 + 50 ms (lead-in
    frames 0 and 1 included), at most a hop later; latency reports 50 ms."""
    x = sf.read(speech_dir / "english.wav", dtype="float32")[0]
    from avalips.core.audio import resample

    x = resample(x, 8000, SAMPLE_RATE)
    rng = np.random.default_rng(4)
    s = Streamer(SAMPLE_RATE, model="lowlat50", avatar=None)
    assert s.lookahead_ms == 50
    frames, pushed_at, n = _push_all(s, x, rng.integers(1, HOP, size=len(x) // 400))
    assert len(frames) > 50 and frames[0].index == 0
    for f, at in zip(frames, pushed_at, strict=True):
        need = f.index * HOP + LOOKAHEAD - 2 * HOP
        assert need <= at < need + HOP, (f.index, at)
    rest = s.flush()
    pushed = min(n, len(x))
    assert [f.index for f in frames + rest] == list(range(-(-pushed // HOP)))  # n_frames
    lat = s.latency
    assert lat.lookahead_ms == 50 and lat.buffering_ms == 0 and lat.compute_ms > 0
    assert Streamer(SAMPLE_RATE, **KW).latency.lookahead_ms == 130


def test_batched_delayed_streams_equal_their_own_streamers(speech_dir):
    clips = [sf.read(speech_dir / f, dtype="float32") for f in ("jfk.wav", "english.wav")]
    clips = [(x[: 2 * r], r) for x, r in clips]
    kw = {"model": "lowlat50", "avatar": None}
    bs = BatchedStreamer(16000, **kw)
    ids = [bs.open(r) for _, r in clips]
    got = {i: [] for i in ids}
    rng = np.random.default_rng(6)
    pos = [0, 0]
    while any(p < len(x) for p, (x, _) in zip(pos, clips, strict=True)):
        for k, (sid, (x, _)) in enumerate(zip(ids, clips, strict=True)):
            n = int(rng.integers(100, 2500))
            if pos[k] < len(x):
                bs.push(sid, x[pos[k] : pos[k] + n])
                pos[k] += n
        for sid, frames in bs.step().items():
            got[sid] += frames
    for sid, (x, r) in zip(ids, clips, strict=True):
        got[sid] += bs.flush(sid)
        s = Streamer(r, **kw)
        want = np.stack([f.weights for f in s.push(x) + s.flush()])
        assert [f.index for f in got[sid]] == list(range(len(want)))
        np.testing.assert_allclose(np.stack([f.weights for f in got[sid]]), want, atol=1e-5)


def test_a_second_thread_inside_push_is_refused_and_frames_stay_in_order(speech_dir):
    """A Streamer is single-threaded: while one thread is inside push, another's push (or
    flush, reset) is one AvalipsError, and the stream's frames stay 0, 1, 2, ... with no
    index twice (unguarded, two threads duplicated and dropped indices)."""
    import threading

    x = sf.read(speech_dir / "english.wav", dtype="float32")[0][: SAMPLE_RATE * 2]
    s = Streamer(**KW)
    inside, release = threading.Event(), threading.Event()
    analyse = s._stream.analyse

    def slow(chunk):  # the first push holds still inside, while the test pushes again
        inside.set()
        release.wait(10)
        return analyse(chunk)

    s._stream.analyse = slow
    got: list = []
    first = threading.Thread(target=lambda: got.extend(s.push(x[:SAMPLE_RATE])))
    first.start()
    assert inside.wait(10)
    for call in (lambda: s.push(x[:100]), s.flush, s.reset):
        with pytest.raises(AvalipsError, match="single-threaded"):
            call()
    release.set()
    first.join(10)
    s._stream.analyse = analyse
    got += s.push(x[SAMPLE_RATE:]) + s.flush()
    ref = Streamer(**KW)
    want = ref.push(x) + ref.flush()
    assert [f.index for f in got] == list(range(len(want)))
    np.testing.assert_allclose([f.weights for f in got], [f.weights for f in want], atol=1e-6)


def test_two_threads_pushing_at_once_never_duplicate_a_frame(speech_dir):
    import threading

    x = sf.read(speech_dir / "english.wav", dtype="float32")[0][: SAMPLE_RATE * 4]
    s = Streamer(**KW)
    indices: list[int] = []
    refused = []

    def pusher(part):
        for i in range(0, len(part), 400):
            try:
                indices.extend(f.index for f in s.push(part[i : i + 400]))
            except AvalipsError:
                refused.append(1)

    threads = [threading.Thread(target=pusher, args=(x,)) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(indices) == len(set(indices)) and indices == sorted(indices)
