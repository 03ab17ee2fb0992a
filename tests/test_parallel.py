"""The forked feature worker: the same numbers as in-process, and a safe fallback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from avalips import AvalipsError
from avalips.core.audio import FeatureStream, frames_features, load_audio
from avalips.runtime import parallel
from avalips.runtime.inference import animate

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


_FORKS = """
import multiprocessing, os, sys
import numpy as np
from avalips.runtime import parallel
from avalips.network.engine import Engine
from avalips.runtime.inference import animate
from avalips.core.audio import features, load_audio

clip = sys.argv[1]
def run():
    os.environ.pop("AVALIPS_FEATURE_WORKER", None)
    a = animate(clip, model="tiny-random", avatar=None)  # the worker process
    os.environ["AVALIPS_FEATURE_WORKER"] = "0"
    b = animate(clip, model="tiny-random", avatar=None)  # the analysis thread
    os.environ.pop("AVALIPS_FEATURE_WORKER")
    raw = features(load_audio(clip))
    c = Engine("tiny-random").run(np.concatenate([raw, raw]))  # the conv-ahead thread
    return a.weights, b.weights, c

want = run()
worker = parallel._WORKER
pid = os.fork()  # a prefork server's worker
if pid == 0:
    got = run()
    ok = all(np.array_equal(g, w) for g, w in zip(got, want))
    print("forked child:", "same" if ok else "DIFFERENT", flush=True)
    sys.exit(0)  # atexit runs: it must leave the parent's worker alone
os.waitpid(pid, 0)
print("parent's worker after the child's exit:", "alive" if worker._proc.is_alive() else "DEAD")
with multiprocessing.get_context("fork").Pool(1) as pool:  # daemonic: may not fork
    got = pool.apply(run)
ok = all(np.array_equal(g, w) for g, w in zip(got, want))
print("pool worker:", "same" if ok else "DIFFERENT", flush=True)
"""


def test_forked_processes_and_pool_workers_start_afresh(speech_dir):
    """After a fork (a prefork server, a multiprocessing pool) the child has the parent's
    worker and thread pools but none of their processes or threads: it must start its own
    (or compute itself) and get the same numbers, and its exit must not stop the parent's
    worker."""
    proc = subprocess.run(
        [sys.executable, "-c", _FORKS, str(speech_dir / "jfk.wav")],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == [
        "forked child: same",
        "parent's worker after the child's exit: alive",
        "pool worker: same",
    ]
    assert "Traceback" not in proc.stderr, proc.stderr


def test_the_worker_ends_when_its_parent_is_killed(speech_dir):
    """SIGKILL leaves no atexit to stop the child: it must see the pipe close and exit."""
    script = (
        "import sys\n"
        "from avalips.runtime import parallel\n"
        "w = parallel.FeatureWorker()\n"
        "print(w._proc.pid, flush=True)\n"
        "sys.stdin.read()\n"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    child = int(parent.stdout.readline())
    parent.kill()
    parent.wait(10)
    for _ in range(100):  # up to 10 s
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        if Path(f"/proc/{child}/stat").read_text().split(") ")[1].startswith("Z"):
            break  # exited, waiting for init to reap it
        time.sleep(0.1)
    else:
        os.kill(child, signal.SIGKILL)
        raise AssertionError("the feature worker outlived its killed parent")


_DEAF_CHILD = """
import signal, sys, time
from avalips.runtime import parallel

def deaf(conn, parent_end, *buffers):
    # the child as a SIGTERM lost between fork() and its first instruction leaves it (CPython
    # drops signals pending across fork): it never sees the stop, never reads its pipe
    parent_end.close()
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    conn.send("deaf")
    time.sleep(90)  # (then gone, should this test fail: no stray process left for ever)

parallel._serve = deaf
w = parallel.feature_worker()
assert w._conn.recv() == "deaf"
print(w._proc.pid, flush=True)
w.lock.release()
sys.exit(1)  # as the CLI does after an error line
"""


def test_the_parents_exit_never_waits_for_a_deaf_child():
    """The CLI's failing run that hung CI for 120 s: the process exited only once its
    child did, and multiprocessing's exit hook (SIGTERM, then an unbounded join) waited for
    a child that had missed the signal. The worker's own exit hook asks, waits a second
    and kills."""
    # (the old code never returns: the timeout, below the deaf child's 90 s, is the hang guard)
    proc = subprocess.run(
        [sys.executable, "-c", _DEAF_CHILD], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 1, proc.stderr
    child = int(proc.stdout)  # killed, not left to sleep out its 90 s:
    stat = Path(f"/proc/{child}/stat")
    assert not stat.exists() or stat.read_text().split(") ")[1].startswith("Z")


def test_a_file_that_cannot_be_read_starts_no_worker(tmp_path, monkeypatch):
    """The first piece is decoded before the worker is asked for: an unreadable file of
    unknown length (which would get one) fails with no child forked for it."""
    bad = tmp_path / "bad.wav"
    bad.write_bytes(b"RIFF\x00\x00\x00\x00WAVEjunk")
    asked = []
    monkeypatch.setattr("avalips.runtime.pipeline.feature_worker", lambda: asked.append(1) or None)
    with pytest.raises(AvalipsError, match="bad.wav"):
        animate(bad, model="tiny-random", avatar=None)
    assert asked == []


def test_a_child_whose_parent_is_gone_ends_quietly(capfd):
    """Its answer cannot be sent (the pipe is broken): it returns, no traceback (the old
    child sent again from its except branch, and printed BrokenPipeError twice)."""
    import mmap
    import multiprocessing

    parent_end, child_end = multiprocessing.Pipe()
    samples = mmap.mmap(-1, parallel.SLOTS * parallel._MAX_SAMPLES * 4)
    out = mmap.mmap(-1, parallel.SLOTS * parallel.JOB_FRAMES * parallel._OUT_COLS * 4)
    x = np.frombuffer(samples, np.float32).reshape(parallel.SLOTS, -1)
    x[0, :7250] = np.random.default_rng(0).normal(size=7250) * 0.1
    parent_end.send((0, 7250, 2))  # one job waiting, then the parent dies
    parent_end.close()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        # (its copy of the parent's end, which it closes first, is a spare pipe's here)
        parallel._serve(child_end, multiprocessing.Pipe()[0], samples, out)  # no exception
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    assert "Traceback" not in capfd.readouterr().err
    feats = np.frombuffer(out, np.float32).reshape(parallel.SLOTS, parallel.JOB_FRAMES, -1)
    np.testing.assert_array_equal(feats[0, :2, :-1], frames_features(x[0, :7250], 2)[0])


def test_killing_the_worker_mid_file_falls_back_once_and_quietly(tmp_path, capfd):
    """kill -9 of the worker while a 2-minute file is animated: the same weights as a run
    without the worker, and nothing on stderr."""
    x = (np.random.default_rng(1).normal(size=25000 * 120) * 0.1).astype(np.float32)
    animate(x[: 25000 * 11], model="tiny-random", avatar=None)  # the worker is up
    pid = parallel._WORKER._proc.pid
    jobs = []

    def kill_after_two_jobs(*a, **k):
        jobs.append(1)
        if len(jobs) == 2:
            os.kill(pid, signal.SIGKILL)
        return submit(*a, **k)

    submit = parallel._WORKER.submit
    parallel._WORKER.submit = kill_after_two_jobs
    try:
        got = animate(x, model="tiny-random", avatar=None)
    finally:
        del parallel._WORKER.submit
    assert len(jobs) > 2
    os.environ["AVALIPS_FEATURE_WORKER"] = "0"
    try:
        ref = animate(x, model="tiny-random", avatar=None)
    finally:
        del os.environ["AVALIPS_FEATURE_WORKER"]
    np.testing.assert_array_equal(got.weights, ref.weights)
    assert capfd.readouterr().err == ""
