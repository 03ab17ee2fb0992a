"""The forked feature worker: the same numbers as in-process, and a safe fallback."""

from __future__ import annotations

import os
import signal
import sys

import numpy as np
import pytest
import soundfile as sf

from avalips import AvalipsError, parallel
from avalips.audio import FeatureStream, frames_features, load_audio
from avalips.inference import animate

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="the feature worker forks (Linux only)"
)


def _jobs(x: np.ndarray, piece: int) -> list[tuple[np.ndarray, int]]:
    fs = FeatureStream()
    jobs = [fs.push_job(x[i : i + piece]) for i in range(0, len(x), piece)]
    return [*jobs, fs.flush_job()]


def test_worker_computes_the_in_process_features_bit_for_bit(speech_dir):
    x = load_audio(speech_dir / "jfk.wav", low_delay=True)
    jobs = _jobs(x, 100_000)  # 4 s pieces, as animate cuts them
    assert sum(k for _, k in jobs) > 250
    worker = parallel.FeatureWorker()
    try:
        got = []
        for job in jobs:  # keep every slot busy, as the pipeline does
            if len(worker) == parallel.SLOTS:
                got.append(worker.result())
            worker.submit(*job)
        while len(worker):
            got.append(worker.result())
        assert worker.alive
    finally:
        worker.close()
    for (feats, rms), job in zip(got, jobs, strict=True):
        want_feats, want_rms = frames_features(*job)
        np.testing.assert_array_equal(feats, want_feats)
        np.testing.assert_array_equal(rms, want_rms)


def test_animate_with_the_worker_equals_one_process(speech_dir, monkeypatch):
    path = speech_dir / "jfk.wav"  # 11 s: long enough for the worker
    used = []
    result = parallel.FeatureWorker.result

    def spy(self):
        used.append(1)
        return result(self)

    monkeypatch.setattr(parallel.FeatureWorker, "result", spy)
    with_worker = animate(path, model="tiny-random", avatar=None)
    assert used, "the worker was not used"
    monkeypatch.setenv("AVALIPS_FEATURE_WORKER", "0")
    used.clear()
    alone = animate(path, model="tiny-random", avatar=None)
    assert not used
    np.testing.assert_array_equal(with_worker.weights, alone.weights)


def test_a_killed_worker_is_replaced_by_computing_here(speech_dir):
    x = load_audio(speech_dir / "jfk.wav", low_delay=True)
    jobs = _jobs(x, 100_000)[:3]
    worker = parallel.FeatureWorker()
    try:
        worker.submit(*jobs[0])
        os.kill(worker._proc.pid, signal.SIGKILL)
        worker._proc.join(5)
        worker.submit(*jobs[1])
        worker.submit(*jobs[2])
        for job in jobs:  # the first may have been answered before the kill: either way
            feats, rms = worker.result()
            np.testing.assert_array_equal(feats, frames_features(*job)[0])
        assert not worker.alive
    finally:
        worker.close()


def test_a_dead_process_worker_is_restarted_and_a_busy_one_not_shared(speech_dir):
    first = parallel.feature_worker()
    assert first is not None
    try:
        assert parallel.feature_worker() is None  # held by this caller
        anim = animate(speech_dir / "jfk.wav", model="tiny-random", avatar=None)
        assert anim.n_frames == 275  # computed by a thread meanwhile
    finally:
        first.lock.release()
    os.kill(first._proc.pid, signal.SIGKILL)
    first._proc.join(5)
    second = parallel.feature_worker()
    assert second is not None and second is not first and second._proc.is_alive()
    second.lock.release()


def test_a_file_that_fails_midway_leaves_the_worker_in_step(tmp_path, speech_dir):
    """A long file corrupt in its middle fails with one error while the worker has jobs in
    flight; the next call gets the worker back, in step, and the right numbers."""
    x, rate = sf.read(speech_dir / "speech_long.flac", dtype="float32", frames=20 * 16000)
    bad = tmp_path / "bad.flac"
    sf.write(bad, x, rate)
    data = bytearray(bad.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 4000] = bytes(4000)  # a run of zeros: FLAC frames that fail to decode
    bad.write_bytes(bytes(data))
    with pytest.raises(AvalipsError, match="bad.flac"):
        animate(bad, model="tiny-random", avatar=None)
    worker = parallel.feature_worker()
    assert worker is not None and len(worker) == 0  # released, nothing left in flight
    worker.lock.release()
    good = speech_dir / "jfk.wav"
    again = animate(good, model="tiny-random", avatar=None)
    os.environ["AVALIPS_FEATURE_WORKER"] = "0"
    try:
        alone = animate(good, model="tiny-random", avatar=None)
    finally:
        del os.environ["AVALIPS_FEATURE_WORKER"]
    np.testing.assert_array_equal(again.weights, alone.weights)
