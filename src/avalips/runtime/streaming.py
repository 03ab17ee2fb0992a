"""Real-time animation: :class:`Streamer` (one stream) and :class:`BatchedStreamer` (many,
their network steps batched), on the chain of :mod:`avalips.runtime.chain`.

>>> s = avalips.Streamer(sample_rate=16000)
>>> for frame in s.push(chunk): ...          # float32 mono PCM, any length
>>> rest = s.flush()
"""

from __future__ import annotations

import abc
import collections
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from avalips.core.audio import Workspace, frames_features_many
from avalips.core.errors import AvalipsError
from avalips.core.timebase import SAMPLE_RATE, frame_time
from avalips.runtime.chain import Stream, check_chunk, check_rate, post_args, runtime
from avalips.runtime.postprocess import SILENCE_GATE_DB

# --------------------------------------------------------------------------- results


@dataclass
class Frame:
    """One streamed frame: its number, its time ``index / 25`` s and ``weights [K]``
    (in :attr:`Streamer.shapes` order)."""

    index: int
    time_s: float
    weights: np.ndarray


@dataclass
class Latency:
    """What a streamed frame waits for, in ms: the lookahead inside its feature window,
    audio held back before analysis (the resampler's filter), and the measured compute."""

    lookahead_ms: float
    buffering_ms: float
    compute_ms: float

    @property
    def total_ms(self) -> float:
        return self.lookahead_ms + self.buffering_ms + self.compute_ms


# --------------------------------------------------------------------------- streaming


class _Configured(abc.ABC):
    """What :class:`Streamer` and :class:`BatchedStreamer` share: their options (those of
    :func:`inference.animate`), checked, and the loaded runtime of that configuration."""

    def __init__(
        self,
        sample_rate: int = SAMPLE_RATE,
        *,
        model="default",
        avatar="default",
        viseme_set: str | None = None,
        smoothing_ms: float = 0.0,
        silence_gate_db: float | None = SILENCE_GATE_DB,
        gains: Mapping[str, float] | None = None,
        engine="numpy",
    ) -> None:
        rate = check_rate(sample_rate)
        self._rt = runtime(model, avatar, viseme_set, engine)
        self._post = post_args(self._rt, smoothing_ms, silence_gate_db, gains)
        self._start(rate)

    @abc.abstractmethod
    def _start(self, sample_rate: int) -> None:
        """Set up the subclass's streams at ``sample_rate`` (checked) once the runtime is loaded."""

    @property
    def shapes(self) -> list[str]:
        """Morph-target names, the order of every :attr:`Frame.weights`."""
        return list(self._rt.shapes)


class Streamer(_Configured):
    """Real-time animation: push PCM as it arrives, get each frame once its lookahead is in.

    ``Streamer(sample_rate=16000)`` accepts float32 mono chunks of any length at that rate
    (resampled to 25 kHz by :class:`audio.StreamResampler`, a FIR with a 2 ms delay).
    :meth:`push` returns every frame whose 130 ms of lookahead (and that delay) has
    arrived; :meth:`flush` the rest at the end of the stream; :meth:`reset` starts a new one.
    Model, avatar and post-processing options are those of :func:`animate`, and so are the
    numbers: streaming a clip in any chunking gives the offline weights.

    A bad chunk (not float32, not 1-D, NaN/inf) raises AvalipsError and changes nothing:
    the next good chunk continues as if the bad one never came.

    Single-threaded: one stream is one sequence of pushes. A push, flush or reset while
    another thread is inside one of them on the same Streamer raises AvalipsError (frames
    would otherwise be numbered twice or lost); use one Streamer per thread or a lock.
    """

    def _start(self, sample_rate: int) -> None:
        self._stream = Stream(self._rt, sample_rate, self._post)
        self._compute = collections.deque(maxlen=512)  # seconds per frame, recent pushes
        self._busy = threading.Lock()  # held by the one call inside push/flush/reset

    def _enter(self, what: str) -> None:
        if not self._busy.acquire(blocking=False):
            raise AvalipsError(
                f"Streamer.{what}: another thread is inside push/flush/reset of this Streamer;"
                " a Streamer is single-threaded (one per thread, or a lock around it)"
            )

    @property
    def sample_rate(self) -> int:
        return self._stream.sample_rate

    @property
    def model_info(self) -> dict[str, str]:
        return self._rt.ckpt.info()

    @property
    def frames_emitted(self) -> int:
        return self._stream.frames

    def push(self, chunk: np.ndarray) -> list[Frame]:
        """Add float32 mono samples (any count); the frames now complete, oldest first."""
        chunk = check_chunk(chunk)
        self._enter("push")
        try:
            if self._stream.flushed:
                raise AvalipsError(
                    "Streamer.push after flush(): call reset() to start a new stream"
                )
            t0 = time.perf_counter()
            return self._emit(*self._stream.analyse(chunk), t0)
        finally:
            self._busy.release()

    @property
    def lookahead_ms(self) -> int:
        """The model's lookahead: 130 ms, less 40 ms per frame of its ``delay_frames``."""
        return self._rt.lookahead_ms

    def flush(self) -> list[Frame]:
        """End of stream: the remaining frames (the last windows padded with silence)."""
        self._enter("flush")
        try:
            if self._stream.flushed:
                return []
            t0 = time.perf_counter()
            return self._emit(*self._stream.analyse_end(), t0, last=True)
        finally:
            self._busy.release()

    def reset(self) -> None:
        """Forget everything: the next push starts a new stream at frame 0."""
        self._enter("reset")
        try:
            self._stream.reset()
        finally:
            self._busy.release()

    @property
    def latency(self) -> Latency:
        """Lookahead (the model's: 130 ms, less for a delayed model), buffering (the
        resampler's worst hold-back so far: its ~2 ms delay, 0 at 25 kHz) and the median
        measured compute per frame (resampling, features, network, post-processing) of
        recent pushes."""
        compute = float(np.median(self._compute)) * 1000 if self._compute else 0.0
        return Latency(self._rt.lookahead_ms, self._stream.held_ms, compute)

    def _emit(self, feats: np.ndarray, rms: np.ndarray, t0: float, last=False) -> list[Frame]:
        if len(feats) == 0 and not self._stream.lead_ready(last):
            return []
        first = self._stream.frames
        w = self._stream.run(feats, rms, last)
        if len(w) == 0:
            return []
        # compute per frame: resampling, features, network and post-processing of this push
        self._compute.append((time.perf_counter() - t0) / len(w))
        return [Frame(first + i, frame_time(first + i), w[i]) for i in range(len(w))]


# --------------------------------------------------------------------------- many streams


def _take(state, idx):
    if isinstance(state, np.ndarray):
        return state[idx]
    if isinstance(state, dict):
        return {k: _take(v, idx) for k, v in state.items()}
    return type(state)(_take(s, idx) for s in state)


def _put(state, idx, sub) -> None:
    if isinstance(state, np.ndarray):
        state[idx] = sub
    elif isinstance(state, dict):
        for k in state:
            _put(state[k], idx, sub[k])
    else:
        for s, t in zip(state, sub, strict=True):
            _put(s, idx, t)


def _cat(a, b):
    if isinstance(a, np.ndarray):
        return np.concatenate([a, b])
    if isinstance(a, dict):
        return {k: _cat(a[k], b[k]) for k in a}
    return type(a)(_cat(x, y) for x, y in zip(a, b, strict=True))


class BatchedStreamer(_Configured):
    """Many independent streams, their network steps batched: one engine call per frame tick.

    >>> bs = BatchedStreamer(sample_rate=16000)
    >>> a, b = bs.open(), bs.open()
    >>> bs.push(a, chunk_a); bs.push(b, chunk_b)     # analyse (features) only
    >>> frames = bs.step()                           # {stream id: [Frame, ...]}
    >>> rest = bs.flush(a)                           # end stream a: its last frames

    Each stream gives exactly what its own :class:`Streamer` would (same options). The
    engine's state must be numpy arrays (nested in tuples, lists or dicts) with the batch
    on axis 0, as ``engine.Engine``'s are.
    """

    def _start(self, sample_rate: int) -> None:
        self.sample_rate = sample_rate
        self._streams: dict[int, Stream] = {}
        self._slot: dict[int, int] = {}  # stream id -> row of the batched state
        self._free: list[int] = []
        self._pending: dict[int, list[tuple[np.ndarray, int]]] = {}  # feature jobs
        self._state = None  # batched engine state, one row per slot
        self._rows = 0
        self._next_id = 0

        self._work = Workspace()  # the FFT buffers of the batched features

    def __len__(self) -> int:
        return len(self._streams)

    def open(self, sample_rate: int | None = None) -> int:
        """Start a stream (at ``sample_rate``, default the batch's); returns its id."""
        rate = self.sample_rate if sample_rate is None else check_rate(sample_rate)
        sid = self._next_id
        self._next_id += 1
        stream = Stream(self._rt, rate, self._post)
        if self._free:
            row = self._free.pop()
            _put(self._state, [row], stream.state)
        else:
            row = self._rows
            self._state = stream.state if self._state is None else _cat(self._state, stream.state)
            self._rows += 1
        self._streams[sid], self._slot[sid], self._pending[sid] = stream, row, []
        return sid

    def push(self, sid: int, chunk: np.ndarray) -> None:
        """Add a chunk of stream ``sid`` (resampled now); its frames come out of the next
        :meth:`step`, which computes the features of every stream's new frames at once."""
        stream = self._get(sid)
        job = stream.features.push_job_checked(stream.resample(check_chunk(chunk)))
        if job[1]:
            self._pending[sid].append(job)

    def _features(self, jobs: dict[int, list]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """``{stream id: feature jobs}`` (never an empty list) → ``{stream id: (features,
        rms)}``, the FFTs of all streams batched."""
        flat = [job for parts in jobs.values() for job in parts]
        results = iter(frames_features_many(flat, self._work))
        out = {}
        for sid, parts in jobs.items():
            got = [next(results) for _ in parts]
            out[sid] = (np.concatenate([g[0] for g in got]), np.concatenate([g[1] for g in got]))
        return out

    def step(self) -> dict[int, list[Frame]]:
        """Run every queued frame: tick ``j`` steps the ``j``-th queued frame of all streams
        that have one, in one batched engine call. Returns ``{stream id: [Frame, ...]}``."""
        jobs = {sid: parts for sid, parts in self._pending.items() if parts}
        for sid in jobs:
            self._pending[sid] = []
        queued = self._features(jobs)
        for sid, stream in self._streams.items():  # a delayed model's lead-in, when due
            if sid not in queued and stream.lead_ready():
                n_in = self._rt.ckpt.config.n_features
                queued[sid] = (np.zeros((0, n_in), np.float32), np.zeros(0, np.float32))
        return self._run(queued)

    def flush(self, sid: int) -> list[Frame]:
        """End stream ``sid``: its queued and remaining frames. The stream is then closed."""
        stream = self._get(sid)
        jobs = {sid: self._pending[sid] + stream.end_jobs()}
        self._pending[sid] = []
        frames = self._run(self._features(jobs), last=True).get(sid, [])
        self.close(sid)
        return frames

    def close(self, sid: int) -> None:
        """Drop stream ``sid`` (its queued frames are discarded)."""
        self._get(sid)
        self._free.append(self._slot.pop(sid))
        del self._streams[sid], self._pending[sid]

    def _get(self, sid: int) -> Stream:
        try:
            return self._streams[sid]
        except KeyError:
            raise AvalipsError(f"stream {sid!r}: no such open stream") from None

    def _run(self, queued: dict, last: bool = False) -> dict[int, list[Frame]]:
        """Step ``queued {stream id: (features, rms)}``; ``last``: they end their stream."""
        if not queued:
            return {}
        c = len(self._rt.classes)
        alphas = {sid: np.empty((len(f), c), np.float32) for sid, (f, _) in queued.items()}
        longest = max(len(f) for f, _ in queued.values())
        for j in range(longest):
            sids = [sid for sid, (f, _) in queued.items() if len(f) > j]
            rows = np.array([self._slot[s] for s in sids])
            everyone = len(rows) == self._rows and (rows == np.arange(self._rows)).all()
            state = self._state if everyone else _take(self._state, rows)
            raw = np.stack([queued[s][0][j] for s in sids])
            alpha, state = self._rt.engine.step(raw, state)
            if everyone:
                self._state = state
            else:
                _put(self._state, rows, state)
            for i, s in enumerate(sids):
                alphas[s][j] = alpha[i]
        out = {}
        for sid, (_, rms) in queued.items():
            stream = self._streams[sid]
            first = stream.frames
            w = stream.finish(alphas[sid], rms, last)
            out[sid] = [Frame(first + i, frame_time(first + i), w[i]) for i in range(len(w))]
        return out
