"""The offline pipeline: a whole recording through one :class:`chain.Stream`, its stages
overlapped on two cores.

Audio of :data:`WORKER_SECONDS` or more (or of unknown length) has its features computed by
:mod:`avalips.runtime.parallel`'s child process while this process decodes, resamples and
runs the network; shorter audio overlaps them in a thread. Each stage keeps its order, so
the result is the sequential one, bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from avalips.core.threads import thread_pool
from avalips.runtime.chain import Stream
from avalips.runtime.parallel import SLOTS, feature_worker

PIPELINE_SECONDS = 4.0  # offline: analysis of one piece overlaps the network on the one before
WORKER_SECONDS = 10.0  # offline: audio this long has its features computed in a child process


def worker_for(seconds: float | None):
    """The feature worker process (held: release its lock when done) for audio of
    :data:`WORKER_SECONDS` or more, or of unknown length; None for shorter audio or where
    there is none to have."""
    if seconds is not None and seconds < WORKER_SECONDS:
        return None

    return feature_worker()


def run(stream: Stream, chunks: Iterable[np.ndarray], bar, worker) -> list[np.ndarray]:
    """Push ``chunks`` through ``stream`` to the end: the weights of every frame, in pieces:
    the features computed by ``worker`` (:mod:`avalips.runtime.parallel`'s child process) while
    this process resamples and runs the network, or without one by a thread."""
    if worker is not None:
        return _pipeline_worker(stream, chunks, bar, worker)
    return _pipeline_thread(stream, chunks, bar)


def _pipeline_worker(stream: Stream, chunks: Iterable[np.ndarray], bar, worker):
    """:func:`run` with the features in the worker process: this process cuts each
    piece's windows (:meth:`audio.FeatureStream.push_job`) into a slot and runs the network
    on the oldest piece whenever every slot is full. Pieces are computed in order, so the
    result is the sequential one, bit for bit."""
    weights: list[np.ndarray] = []
    step = max(1, int(PIPELINE_SECONDS * stream.sample_rate))
    for chunk in chunks:
        for i in range(0, len(chunk), step):
            piece = chunk[i : i + step]
            job = stream.features.push_job_checked(stream.resample(piece))  # checked by the decoder
            if len(worker) == SLOTS:
                weights.append(stream.run(*worker.result()))
            worker.submit(*job)
            if bar is not None:
                bar.update(len(piece) / stream.sample_rate)
    end = stream.end_jobs()
    while len(worker):
        weights.append(stream.run(*worker.result()))
    for job in end:
        worker.submit(*job)
    parts = [worker.result() for _ in end]
    feats = np.concatenate([p[0] for p in parts])
    weights.append(stream.run(feats, np.concatenate([p[1] for p in parts]), last=True))
    return weights


def _pipeline_thread(stream: Stream, chunks: Iterable[np.ndarray], bar) -> list[np.ndarray]:
    """:func:`run` in one process: a worker thread analyses piece ``k + 1``
    (resampling, features) while this thread runs piece ``k`` through the network and
    post-processing. Each stage keeps its own order, so the result is the sequential one,
    bit for bit. The overlap is partial: the network's many small numpy calls and the
    features' hand the GIL to each other (see :mod:`avalips.runtime.parallel`)."""
    pool = _analysis_pool()
    weights: list[np.ndarray] = []
    pending = None  # the analysis of the piece before this one
    for chunk in chunks:
        step = max(1, int(PIPELINE_SECONDS * stream.sample_rate))
        for i in range(0, len(chunk), step):
            piece = chunk[i : i + step]
            job = pool.submit(stream.analyse, piece)
            if pending is not None:
                weights.append(stream.run(*pending.result()))
            pending = job
            if bar is not None:
                bar.update(len(piece) / stream.sample_rate)
    end = pool.submit(stream.analyse_end)
    if pending is not None:
        weights.append(stream.run(*pending.result()))
    weights.append(stream.run(*end.result(), last=True))
    return weights


def _analysis_pool():
    """The worker thread of :func:`_pipeline_thread`."""
    return thread_pool("avalips-analysis")
