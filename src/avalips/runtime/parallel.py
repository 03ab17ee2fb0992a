"""A second process for the features of offline animation.

Offline, the network (one core: its LSTM recurrence is a Python loop of small numpy calls)
and the features (FFTs and filter sums: about as much work again) cannot share one
process's two cores: each of the network's per-frame calls hands the GIL over, and with a
feature thread waiting for it each handover costs a thread wake-up, so two threads ran
*slower* than one (measured: the network took 84-99 ms beside a feature thread against
54 ms alone; beside a GIL-free FFT loop, 55 ms). So :class:`FeatureWorker` computes
:func:`audio.frames_features` in a forked child process, the samples in and the features
out through shared memory, while the parent decodes, resamples and runs the network.

The child is forked once, on first use, and serves every later call of the process; it
holds no state between jobs, so the numbers are those of :func:`audio.frames_features` in
the parent, bit for bit. Where fork is missing (Windows, and macOS, where forking a process
that has used Accelerate is unsafe), or the child cannot start or dies, the caller computes
the features itself: :func:`feature_worker` returns None and :meth:`FeatureWorker.result`
falls back.
"""

from __future__ import annotations

import atexit
import collections
import mmap
import os
import signal
import sys
import threading
import warnings

import numpy as np

from avalips.core.audio import FEATURE_DIM, Workspace, frames_features
from avalips.core.timebase import HOP, WINDOW

JOB_FRAMES = 128  # frames per job at most (a 4 s piece is 100 or 101)
SLOTS = 4  # jobs in flight: the child never waits while the parent decodes the next piece
_MAX_SAMPLES = (JOB_FRAMES - 1) * HOP + WINDOW
_OUT_COLS = FEATURE_DIM + 1  # the features, then the window RMS


def _serve(conn, parent_end, samples_buf, out_buf) -> None:
    """The child: compute each job ``(slot, n_samples, k)`` into its output slot, until the
    parent says stop or is gone (its end of the pipe closed: this copy of it is closed
    first, or the child would keep its own pipe open and wait for ever)."""
    parent_end.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        # the CLI's handlers (SystemExit, to clean up) are the parent's: here the default,
        # so that terminate() ends the child whatever it is doing
        if sig is not None:
            signal.signal(sig, signal.SIG_DFL)
    samples = np.frombuffer(samples_buf, np.float32).reshape(SLOTS, _MAX_SAMPLES)
    out = np.frombuffer(out_buf, np.float32).reshape(SLOTS, JOB_FRAMES, _OUT_COLS)
    work = Workspace()
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        slot, n, k = job
        try:
            feats, rms = frames_features(samples[slot, :n], k, work)
            out[slot, :k, :FEATURE_DIM] = feats
            out[slot, :k, FEATURE_DIM] = rms
            answer = (slot, None)
        except Exception as exc:  # the parent recomputes this job itself
            answer = (slot, f"{type(exc).__name__}: {exc}")
        try:
            conn.send(answer)
        except OSError:  # the parent is gone (killed): nobody to answer, nothing to report
            return


class FeatureWorker:
    """A forked child computing :func:`audio.frames_features` jobs, first in first out.

    ``submit(samples, k)`` queues a job (at most :data:`SLOTS` in flight: call ``result``
    first), ``result()`` returns ``(features [k, 65], rms [k])`` of the oldest. One caller at
    a time: :func:`feature_worker` hands the worker to one ``animate`` call and returns
    None to a concurrent one.
    """

    def __init__(self) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("fork")
        self._samples_buf = mmap.mmap(-1, SLOTS * _MAX_SAMPLES * 4)  # shared with the child
        self._out_buf = mmap.mmap(-1, SLOTS * JOB_FRAMES * _OUT_COLS * 4)
        self._samples = np.frombuffer(self._samples_buf, np.float32).reshape(SLOTS, _MAX_SAMPLES)
        self._out = np.frombuffer(self._out_buf, np.float32).reshape(SLOTS, JOB_FRAMES, _OUT_COLS)
        self._conn, child_conn = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve,
            args=(child_conn, self._conn, self._samples_buf, self._out_buf),
            name="avalips-features",
            daemon=True,
        )
        with warnings.catch_warnings():
            # Python 3.12+ warns of fork() in a process with threads (the engine's and the
            # progress bar's): a lock another thread held would stay locked in the child.
            # The child runs only _serve: numpy on its own buffers, no lock of the parent's.
            warnings.filterwarnings("ignore", ".*multi-threaded.*fork", DeprecationWarning)
            self._proc.start()
        child_conn.close()
        self._pending: collections.deque = collections.deque()  # (slot, samples, k)
        self._next = 0
        self.lock = threading.Lock()
        self.alive = True

    def __len__(self) -> int:
        return len(self._pending)

    def submit(self, samples: np.ndarray, k: int) -> None:
        if len(self._pending) >= SLOTS:
            raise RuntimeError("FeatureWorker.submit: every slot is in flight")
        slot = self._next
        self._next = (slot + 1) % SLOTS
        sent = False
        if self.alive and 0 < k <= JOB_FRAMES:  # a larger job is computed here, by result
            self._samples[slot, : len(samples)] = samples
            try:
                self._conn.send((slot, len(samples), k))
                sent = True
            except OSError:
                self.alive = False
        self._pending.append((slot, samples, k, sent))

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        slot, samples, k, sent = self._pending.popleft()
        if sent and self.alive:
            try:
                got, error = self._conn.recv()
            except (EOFError, OSError):
                self.alive = False
            else:
                if got != slot:  # cannot happen: jobs are answered in order
                    self.alive = False
                elif error is None:
                    out = self._out[slot, :k]
                    return out[:, :FEATURE_DIM].copy(), out[:, FEATURE_DIM].copy()
        return frames_features(samples, k)  # no child, or it failed: compute it here

    def drain(self) -> None:
        """Wait for (and drop) every job in flight: the worker is then free for a new call."""
        while self._pending:
            self.result()

    def close(self) -> None:
        """Stop the child and reap it: asked to stop, then (after a second) killed. SIGKILL,
        not multiprocessing's SIGTERM at exit: a SIGTERM that lands in the child between
        fork() and its first Python instruction is dropped (CPython clears signals pending
        from the parent), and the parent's exit would then wait for the child for ever."""
        self.alive = False
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._conn.close()  # the child's recv() ends (EOF) even if it missed the None
        self._proc.join(timeout=1.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()


_WORKER: FeatureWorker | None = None
_WORKER_LOCK = threading.Lock()


def feature_worker() -> FeatureWorker | None:
    """The process's feature worker, started on first use and held (its ``lock`` acquired)
    for the caller, who must release it; None where there is none to have: no fork on this
    platform, ``AVALIPS_FEATURE_WORKER=0``, the child failed, or another call holds it."""
    global _WORKER
    if not sys.platform.startswith("linux") or os.environ.get("AVALIPS_FEATURE_WORKER") == "0":
        return None
    import multiprocessing

    if multiprocessing.current_process().daemon:  # e.g. a Pool's worker: may not fork
        return None
    with _WORKER_LOCK:
        if _WORKER is not None and not (_WORKER.alive and _WORKER._proc.is_alive()):
            _WORKER = None  # it died: start another
        if _WORKER is None:
            try:
                _WORKER = FeatureWorker()
            except Exception:  # no fork, no memory, no processes left: compute here
                return None
            # after multiprocessing's own exit hook (imported by FeatureWorker), so run before
            # it (atexit is last in, first out): that hook would join the child unbounded
            atexit.register(_close_at_exit, _WORKER, os.getpid())
        worker = _WORKER
    if not worker.lock.acquire(blocking=False):
        return None
    return worker


def _close_at_exit(worker: FeatureWorker, owner: int) -> None:
    if os.getpid() == owner:  # not in a process forked since: the worker is not its own
        worker.close()


def _forget_in_child() -> None:
    """In a process forked from this one (a prefork server's worker, a multiprocessing
    child): the worker and its lock are the parent's, so start afresh (core.threads forgets
    its thread pools likewise)."""
    global _WORKER, _WORKER_LOCK
    if _WORKER is not None:
        # multiprocessing lists it among this process's children: left there, this
        # process's exit would terminate and join the parent's worker
        from multiprocessing import process

        process._children.discard(_WORKER._proc)
    _WORKER = None
    _WORKER_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_in_child)
