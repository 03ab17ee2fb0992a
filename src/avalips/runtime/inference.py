"""Audio → viseme weights, offline or streaming, on one code path (DESIGN step 9).

Every sample goes the same way: (resampling to 25 kHz) → :class:`audio.FeatureStream` →
the engine (the numpy network of ``engine.py``, state carried across calls) →
:class:`postprocess.PostProcess` (stateful) → weights in the avatar's morph-target names.
:func:`animate` pushes a file through that pipeline in bounded chunks; :class:`Streamer`
pushes whatever the caller hands it. So the offline result *is* a streamed result, and a
file resampled by :func:`audio.iter_audio` meets the same low-delay stream resampler as a
:class:`Streamer` at the file's rate.

>>> import avalips
>>> anim = avalips.animate("speech.wav")
>>> anim.weights.shape, anim.shapes[:2], anim.fps
((275, 15), ['viseme_sil', 'viseme_PP'], 25)
>>> s = avalips.Streamer(sample_rate=16000)
>>> for frame in s.push(chunk): ...          # float32 mono PCM, any length
>>> rest = s.flush()
"""

from __future__ import annotations

import collections
import functools
import math
import sys
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from avalips.avatar import load_avatar
from avalips.core import streamnorm
from avalips.core.audio import (
    FeatureStream,
    StreamResampler,
    Workspace,
    declared_seconds,
    frames_features,
    frames_features_many,
    iter_audio,
    sample_path,
)
from avalips.core.errors import AvalipsError, require
from avalips.core.phonemes import load_viseme_map
from avalips.core.threads import thread_pool
from avalips.core.timebase import HOP, LOOKAHEAD, SAMPLE_RATE, frame_time
from avalips.network.checkpoint import load_checkpoint
from avalips.network.engine import Engine
from avalips.runtime import export
from avalips.runtime.animation import Animation
from avalips.runtime.parallel import SLOTS, feature_worker
from avalips.runtime.postprocess import SILENCE_GATE_DB, PostProcess

ENGINES = ("numpy", "torch")
CHUNK_SECONDS = 4.0  # offline: audio decoded per piece (bounded memory; both cores kept busy)
PIPELINE_SECONDS = 4.0  # offline: analysis of one piece overlaps the network on the one before
WORKER_SECONDS = 10.0  # offline: audio this long has its features computed in a child process
MAX_CHUNK_SECONDS = 3600.0  # a piece of an hour is 360 MB of samples: beyond, not "bounded"
_GENERIC_SIL = "viseme_sil"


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


# --------------------------------------------------------------------------- the pipeline


class _TorchEngine:
    """The torch reference network behind the numpy engine's interface (``--engine torch``).

    A model's per-stream normalisation (streamnorm.py) runs in numpy here as in the numpy
    engine; its state follows the network's: ``(*net state, k, stats)``."""

    def __init__(self, ckpt) -> None:
        self.torch = require("torch", "train")
        from avalips.network.model import AvalipsNet

        self.net = AvalipsNet.from_checkpoint(ckpt).eval()
        self.mean = ckpt.feature_mean.astype(np.float32)
        self.std = ckpt.feature_std.astype(np.float32)
        self.sn = ckpt.config.stream_norm
        self._n_net = ckpt.config.conv_layers + 2

    def _norm(self, raw: np.ndarray, sn_state=None, step: bool = False):
        """Raw features → (the network's inputs as torch, the stream normalisation's state)."""
        x = ((raw - self.mean) / self.std).astype(np.float32)
        if self.sn is not None:
            if step:
                x, sn_state = streamnorm.step(self.sn, x, sn_state)
            else:
                x, sn_state = streamnorm.apply(self.sn, x, sn_state)
        return self.torch.from_numpy(x), sn_state

    def _sn_init(self, batch: int) -> tuple:
        return () if self.sn is None else streamnorm.init_state(len(self.mean), batch)

    def run(self, raw: np.ndarray) -> np.ndarray:
        with self.torch.no_grad():
            return self.net(self._norm(raw)[0][None])[0][0].numpy()

    def init_state(self, batch: int = 1):
        return (*self.net.init_state(batch), *self._sn_init(batch))

    def lead_in(self, batch: int = 1):
        with self.torch.no_grad():
            alpha, state = self.net.lead_in(batch)
        return alpha.numpy(), (*state, *self._sn_init(batch))

    def step(self, raw: np.ndarray, state):
        net, sn = tuple(state[: self._n_net]), state[self._n_net :]
        x, sn = self._norm(raw, sn or None, step=True)
        with self.torch.no_grad():
            alpha, net = self.net.step(x, net)
        return alpha.numpy(), (*net, *(sn or ()))

    def run_stream(self, raw: np.ndarray, state):
        """``raw [T, F]`` continuing a one-stream ``state``: (alpha [T, C], state), equal to
        ``step`` frame by frame, at ``forward``'s speed (the convolutions left-padded with
        the state's buffers, the LSTM started from its h and c)."""
        if len(raw) <= 2:
            out = np.empty((len(raw), self.net.cfg.n_classes), np.float32)
            for i in range(len(raw)):
                a, state = self.step(raw[i : i + 1], state)
                out[i] = a[0]
            return out, state
        torch, net = self.torch, self.net
        *bufs, h, c = state[: self._n_net]
        x, sn = self._norm(raw, state[self._n_net :] or None)
        with torch.no_grad():
            y = x[None].transpose(1, 2)  # [1, F, T]
            new_bufs = []
            for conv, bn, buf in zip(net.conv, net.bn, bufs, strict=True):
                padded = torch.cat([buf.transpose(1, 2), y], dim=2)  # the last k-1 inputs first
                new_bufs.append(padded[:, :, padded.shape[2] - buf.shape[1] :].transpose(1, 2))
                y = torch.relu(bn(conv(padded)))
            out, (h, c) = net.lstm(y.transpose(1, 2), (h[None], c[None]))
            alpha = torch.softmax(net.alpha_head(out[0]), dim=-1)
        return alpha.numpy(), (*[b.contiguous() for b in new_bufs], h[0], c[0], *(sn or ()))


def _viseme_map(vm) -> Any:
    # checkpoint.py keeps a plain dict until phonemes.VisemeMap is importable
    if isinstance(vm, Mapping):
        return SimpleNamespace(
            name=vm["name"],
            classes=tuple(vm["classes"]),
            **{k: v for k, v in vm.items() if k not in ("name", "classes")},
        )
    return vm


class _Runtime:
    """A loaded model, engine and avatar: what every stream of one configuration shares."""

    def __init__(self, model, avatar, viseme_set, engine) -> None:
        self.ckpt = load_checkpoint(model)
        self.viseme_map = _viseme_map(self.ckpt.viseme_map)
        self.classes = tuple(self.viseme_map.classes)
        if viseme_set is not None and viseme_set != self.viseme_map.name:
            load_viseme_map(viseme_set)  # an unknown name or a bad file says so first
            raise AvalipsError(
                f"viseme set '{viseme_set}': model '{self.ckpt.name}' predicts the classes of "
                f"'{self.viseme_map.name}' (choose a model trained on '{viseme_set}')"
            )
        self.engine = _make_engine(self.ckpt, engine)
        self.delay = self.ckpt.config.delay_frames
        self.lookahead_ms = self.ckpt.config.lookahead_ms
        if self.delay and not hasattr(self.engine, "lead_in"):
            raise AvalipsError(
                f"model {self.ckpt.name}: delays its output by {self.delay} frames; the engine "
                f"{type(self.engine).__name__} has no lead_in to start its streams"
            )
        self.avatar = _load_avatar(avatar)
        if self.avatar is None:  # no avatar: the Oculus/ReadyPlayerMe naming
            targets = [f"viseme_{c}" for c in self.classes[1:]]
            sil = _GENERIC_SIL
        else:
            targets = list(self.avatar.viseme_shape_names(self.viseme_map))
            sil = self.avatar.silence_target
        self.shapes = ([sil] if sil else []) + targets
        # column k of the output carries class columns[k]
        self.columns = np.arange(0 if sil else 1, len(self.classes))
        self.column_slice = slice(0 if sil else 1, None)  # the same columns, as a view

    def gains(self, gains: Mapping[str, float] | None) -> np.ndarray | None:
        """Per-class gains from ``{shape or class name: gain}``."""
        if not gains:
            return None
        out = np.ones(len(self.classes), np.float32)
        for name, g in gains.items():
            if name in self.shapes:
                cls = int(self.columns[self.shapes.index(name)])
            elif name in self.classes:
                cls = self.classes.index(name)
            else:
                raise AvalipsError(
                    f"gain for '{name}': no such shape (shapes: {', '.join(self.shapes)})"
                )
            if not (isinstance(g, (int, float, np.number)) and math.isfinite(g) and g >= 0):
                raise AvalipsError(f"gain for '{name}' {g!r}: must be a finite number >= 0")
            out[cls] = float(g)
        return out

    def start(self, batch: int = 1) -> tuple[np.ndarray, Any]:
        """Where a stream starts: the output frames before its first feature frame
        (``[B, delay, C]``, the engine's ``lead_in``) and the state after them."""
        if self.delay:
            return self.engine.lead_in(batch)
        return np.zeros((batch, 0, len(self.classes)), np.float32), self.engine.init_state(batch)

    def advance(self, raw: np.ndarray, state) -> tuple[np.ndarray, Any]:
        """``alpha [k, C]`` of ``k`` consecutive frames of one stream, continuing ``state``."""
        if len(raw) == 0:
            return np.zeros((0, len(self.classes)), np.float32), state
        run_stream = getattr(self.engine, "run_stream", None)
        if run_stream is not None:
            return run_stream(raw, state)
        out = np.empty((len(raw), len(self.classes)), np.float32)
        for i in range(len(raw)):
            a, state = self.engine.step(raw[i : i + 1], state)
            out[i] = a[0]
        return out, state


def _make_engine(ckpt, engine):
    if not isinstance(engine, str):
        return engine  # an object with run / init_state / step (tests, custom engines)
    if engine == "numpy":
        return Engine(ckpt)
    if engine == "torch":
        return _TorchEngine(ckpt)
    raise AvalipsError(f"engine '{engine}': expected one of {', '.join(ENGINES)}")


def _load_avatar(avatar):
    if avatar is None or not isinstance(avatar, (str, Path)):
        return avatar

    return load_avatar(avatar)


@functools.lru_cache(maxsize=8)
def _cached_runtime(model, avatar, viseme_set, engine) -> _Runtime:
    return _Runtime(model, avatar, viseme_set, engine)


_CKPT_RUNTIMES: dict[tuple, _Runtime] = {}  # runtimes of loaded Checkpoints, by content hash


def _runtime(model, avatar, viseme_set, engine) -> _Runtime:
    # Sessions of a server make one Streamer each: load model and avatar once per configuration.
    key = (model, avatar, viseme_set, engine)
    if all(isinstance(k, (str, type(None))) for k in key):
        return _cached_runtime(*key)
    sha = getattr(model, "sha256", None)
    if isinstance(sha, str) and all(isinstance(k, (str, type(None))) for k in key[1:]):
        # a loaded Checkpoint: the same weights need not be folded again for every call
        norm = (np.asarray(model.feature_mean).tobytes(), np.asarray(model.feature_std).tobytes())
        key = (sha, str(getattr(model, "path", "")), norm, str(model.config), *key[1:])
        if key not in _CKPT_RUNTIMES:
            if len(_CKPT_RUNTIMES) >= 8:
                _CKPT_RUNTIMES.pop(next(iter(_CKPT_RUNTIMES)))
            _CKPT_RUNTIMES[key] = _Runtime(model, avatar, viseme_set, engine)
        return _CKPT_RUNTIMES[key]
    return _Runtime(*key)


def _check_rate(sample_rate) -> float:
    ok = isinstance(sample_rate, (int, float, np.integer, np.floating)) and not isinstance(
        sample_rate, bool
    )
    if (
        not ok
        or not math.isfinite(sample_rate)
        or sample_rate <= 0
        or int(sample_rate) != sample_rate
    ):
        raise AvalipsError(f"sample_rate {sample_rate!r}: must be a positive whole number of Hz")
    return int(sample_rate)


def _check_chunk(chunk) -> np.ndarray:
    if not isinstance(chunk, np.ndarray):
        raise AvalipsError(
            f"audio chunk: expected a numpy float32 array, got {type(chunk).__name__}"
        )
    if chunk.dtype != np.float32:
        raise AvalipsError(f"audio chunk: expected float32 samples, got {chunk.dtype}")
    if chunk.ndim != 1:
        raise AvalipsError(f"audio chunk: expected mono 1-D samples, got shape {chunk.shape}")
    if not np.isfinite(chunk).all():
        raise AvalipsError("audio chunk: contains NaN or infinite samples")
    return chunk


class _Stream:
    """One signal through resampler → features → engine → post-processing.

    A model with ``delay_frames = d`` gives output frame ``t`` from feature frame ``t - d``:
    frames ``0 … d-1`` (the engine's lead-in) are released once the 25 kHz audio reaches
    their time plus the model's lookahead, as every other frame is; the silence gate of
    frame ``t`` reads the RMS of feature frame ``t - d`` (0, silence, for the lead-in), the
    newest audio the frame may see. At the end the ``d`` surplus frames are dropped, so a
    stream gives as many frames as its feature frames.
    """

    def __init__(self, rt: _Runtime, sample_rate: int, post: dict) -> None:
        self.rt = rt
        self.sample_rate = sample_rate
        self._post_args = post
        self.features = FeatureStream()
        self.post = PostProcess(**post)
        self.reset()

    def reset(self) -> None:
        self.resampler = (
            StreamResampler(self.sample_rate) if self.sample_rate != SAMPLE_RATE else None
        )
        self.features.reset()
        self.post.reset()
        lead, self.state = self.rt.start(1)
        self.lead = lead[0]  # [d, C] the frames before the first feature frame
        self.lead_sent = 0
        self.feature_frames = 0
        self.frames = 0
        self.samples_in = 0
        self.samples_out = 0
        self.held_ms = 0.0
        self.flushed = False

    def resample(self, x: np.ndarray) -> np.ndarray:
        """The 25 kHz samples ``x`` completes (the resampler's delay held back)."""
        y = self.resampler.push(x) if self.resampler is not None else x
        self.samples_in += len(x)
        self.samples_out += len(y)
        self.held_ms = max(
            self.held_ms,
            1000.0 * (self.samples_in / self.sample_rate - self.samples_out / SAMPLE_RATE),
        )
        return y

    def analyse(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Features ``[k, 65]`` and window RMS ``[k]`` of the frames ``x`` completes."""
        # the chunk was checked (_check_chunk), and what the resampler makes of it is finite
        feats = self.features.compute(self.features.push_job_checked(self.resample(x)))
        return feats, self.features.last_rms

    def end_jobs(self) -> list[tuple[np.ndarray, int]]:
        """The feature jobs (:meth:`audio.FeatureStream.push_job`) of every frame left at
        the end of the signal."""
        jobs = []
        if self.resampler is not None:
            tail = self.resampler.flush()
            self.samples_out += len(tail)
            jobs.append(self.features.push_job(tail))
        jobs.append(self.features.flush_job())
        self.flushed = True
        return jobs

    def analyse_end(self) -> tuple[np.ndarray, np.ndarray]:
        """Features and RMS of every frame left at the end of the signal."""
        parts = [frames_features(*job) for job in self.end_jobs()]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def lead_ready(self, last: bool = False) -> int:
        """Lead-in frames due now and not yet sent: frame ``t < d`` is due once the audio
        reaches ``t * HOP + LOOKAHEAD - d * HOP`` samples (all of them at the ``last``)."""
        d = len(self.lead)
        if self.lead_sent == d:
            return 0
        if last:
            return d - self.lead_sent
        due = (self.samples_out - LOOKAHEAD + d * HOP) // HOP + 1
        return int(min(max(due, self.lead_sent), d)) - self.lead_sent

    def finish(self, alpha: np.ndarray, rms: np.ndarray, last: bool = False) -> np.ndarray:
        """``alpha [k, C]`` of the ``k`` feature frames just run → the weights ``[m, K]`` of
        the output frames now due: lead-in first, the surplus dropped when ``last`` (the
        frames of :meth:`analyse_end`; not ``flushed``, which the analysis thread sets)."""
        n_lead = self.lead_ready(last) if len(alpha) == 0 else len(self.lead) - self.lead_sent
        if n_lead:
            alpha = np.concatenate([self.lead[self.lead_sent : self.lead_sent + n_lead], alpha])
            rms = np.concatenate([np.zeros(n_lead, np.float32), rms])
            self.lead_sent += n_lead
        self.feature_frames += len(alpha) - n_lead
        if last:  # as many frames as feature frames
            keep = max(0, self.feature_frames - self.frames)
            alpha, rms = alpha[:keep], rms[:keep]
        w = self.post(alpha, rms)[:, self.rt.column_slice]
        self.frames += len(w)
        return w

    def run(self, feats: np.ndarray, rms: np.ndarray, last: bool = False) -> np.ndarray:
        alpha, self.state = self.rt.advance(feats, self.state)
        return self.finish(alpha, rms, last)


def _check_number(name: str, value, *, low: float = 0.0, high: float = math.inf, low_ok=False):
    """``value`` as a float when it is a real number in range, else AvalipsError naming
    ``name`` (NaN, infinities, strings, lists: a wrong parameter, not a crash later)."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    v = float(value) if ok else math.nan
    if not (math.isfinite(v) and (v >= low if low_ok else v > low) and v <= high):
        bound = "" if low == -math.inf else f" {'>=' if low_ok else '>'} {low:g}"
        bound += f" and <= {high:g}" if high < math.inf else ""
        text = repr(value)
        raise AvalipsError(
            f"{name} {text if len(text) <= 40 else text[:37] + '...'}: must be a finite number"
            + bound
        )
    return v


def _post_args(rt: _Runtime, smoothing_ms, silence_gate_db, gains, clamp=True) -> dict:
    if silence_gate_db is not None:
        _check_number("silence_gate_db", silence_gate_db, low=-math.inf)
    return {
        "clamp": clamp,
        "silence_gate_db": silence_gate_db,
        "smoothing_ms": _check_number("smoothing_ms", smoothing_ms, low_ok=True),
        "gains": rt.gains(gains),
    }


# --------------------------------------------------------------------------- offline


def animate(
    audio,
    *,
    model="default",
    avatar="default",
    viseme_set: str | None = None,
    sample_rate: int | None = None,
    smoothing_ms: float = 0.0,
    silence_gate_db: float | None = SILENCE_GATE_DB,
    gains: Mapping[str, float] | None = None,
    engine="numpy",
    progress: bool = False,
    chunk_seconds: float = CHUNK_SECONDS,
) -> Animation:
    """Animate a whole recording: the weights of every frame of ``audio``.

    ``audio`` is a path to any audio or video file (decoded and analysed in pieces of
    ``chunk_seconds``, so an hour-long file runs in bounded memory), or a 1-D float32
    array at ``sample_rate`` Hz (default 25 000). ``model``: checkpoint folder or name
    ("default", "tiny-random"); ``avatar``: avatar file, name or None (then the shapes are
    named ``viseme_sil``, ``viseme_PP``, ...); ``viseme_set``: must be the model's when given.
    Post-processing: ``smoothing_ms`` (0 = off), ``silence_gate_db`` (None = off),
    ``gains`` ``{shape or class name: gain}``. ``engine``: "numpy" (light runtime) or
    "torch" (the reference). ``progress`` reports the seconds decoded on stderr: a bar
    on a terminal, a plain line every 10 s in a log; the total where the header states one.

    Equal, to float precision, to pushing the same audio through a :class:`Streamer` at
    the same rate in any chunking and calling ``flush()``.
    """
    chunk_seconds = _check_number("chunk_seconds", chunk_seconds, high=MAX_CHUNK_SECONDS)
    rt = _runtime(model, avatar, viseme_set, engine)
    post = _post_args(rt, smoothing_ms, silence_gate_db, gains)
    if isinstance(audio, (str, Path)):
        path = Path(audio)
        chunks: Iterable[np.ndarray] = iter_audio(path, chunk_seconds=chunk_seconds)
        stream = _Stream(rt, SAMPLE_RATE, post)  # iter_audio resampled with the same stream
        native = _native_rate(path)
        source = {"audio": str(audio), "sample_rate": native}
        total = _duration(path)
    else:
        rate = _check_rate(SAMPLE_RATE if sample_rate is None else sample_rate)
        x = _check_chunk(np.asarray(audio)) if isinstance(audio, np.ndarray) else None
        if x is None:
            raise AvalipsError(
                f"audio: expected a file path or a float32 array, got {type(audio).__name__}"
            )
        if len(x) == 0:
            raise AvalipsError("audio: no samples")
        step = max(1, int(chunk_seconds * rate))
        chunks = (x[i : i + step] for i in range(0, len(x), step))
        stream = _Stream(rt, rate, post)
        source = {"audio": None, "sample_rate": rate}
        total = len(x) / rate
    worker = _feature_worker(total)  # before the progress bar's monitor thread starts
    bar = _progress(total, progress)
    finished = False
    try:
        weights = _pipeline(stream, chunks, bar, worker)
        finished = True
    finally:
        if worker is not None:
            worker.drain()
            worker.lock.release()
        if bar is not None:
            bar.close(finished)
    n_in = stream.samples_in
    source["duration_s"] = n_in / stream.sample_rate
    return Animation(
        weights=np.concatenate(weights).astype(np.float32),
        shapes=list(rt.shapes),
        lookahead_ms=rt.lookahead_ms,
        viseme_set=rt.viseme_map.name,
        classes=rt.classes,
        model_info=rt.ckpt.info(),
        source=source,
        avatar=rt.avatar,
    )


def _feature_worker(seconds: float | None):
    """The feature worker process (held: release its lock when done) for audio of
    :data:`WORKER_SECONDS` or more, or of unknown length; None for shorter audio or where
    there is none to have."""
    if seconds is not None and seconds < WORKER_SECONDS:
        return None

    return feature_worker()


def _pipeline(stream: _Stream, chunks: Iterable[np.ndarray], bar, worker) -> list[np.ndarray]:
    """Push ``chunks`` through ``stream`` to the end: the weights of every frame, in pieces:
    the features computed by ``worker`` (:mod:`avalips.runtime.parallel`'s child process) while
    this process resamples and runs the network, or without one by a thread."""
    if worker is not None:
        return _pipeline_worker(stream, chunks, bar, worker)
    return _pipeline_thread(stream, chunks, bar)


def _pipeline_worker(stream: _Stream, chunks: Iterable[np.ndarray], bar, worker):
    """:func:`_pipeline` with the features in the worker process: this process cuts each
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


def _pipeline_thread(stream: _Stream, chunks: Iterable[np.ndarray], bar) -> list[np.ndarray]:
    """:func:`_pipeline` in one process: a worker thread analyses piece ``k + 1``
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


def _native_rate(path: Path) -> int | None:
    try:
        import soundfile

        return int(soundfile.info(str(path)).samplerate)
    except Exception:  # not a soundfile format (video, mp4 audio): the rate is PyAV's business
        return None


def _duration(path: Path) -> float | None:
    """The seconds of audio ``path``'s header declares (soundfile's, else PyAV's for video
    and FFmpeg formats), or None where neither can say: the progress then counts seconds
    decoded without a total. Never raises: a bad file fails in the decoder, in one line."""
    try:
        import soundfile

        return float(soundfile.info(str(path)).duration)
    except Exception:
        pass
    try:
        import av  # the [video] extra: without it the file fails to decode anyway
    except ImportError:
        return None

    try:
        with av.open(str(path)) as container:
            if not container.streams.audio:
                return None
            return declared_seconds(container, container.streams.audio[0])
    except Exception:
        return None


PROGRESS_LOG_SECONDS = 10.0  # in a log (stderr not a terminal): one progress line this often


class _Progress:
    """The seconds of audio decoded so far, on ``stream`` (stderr): a tqdm bar on a
    terminal; elsewhere (a log, a pipe) plain lines, the first at the first update, then one
    every ``interval`` seconds of wall time and one at the end, since a bar redrawn with
    carriage returns shows as one line stuck at its first state in a log. ``total`` (s) may
    be None (unknown: a header without a duration): then seconds are counted without a
    percentage. ``clock`` is for tests."""

    def __init__(self, total: float | None, stream=None, *, interval: float = PROGRESS_LOG_SECONDS,
                 clock=time.monotonic) -> None:  # fmt: skip
        self.total = total
        self.n = 0.0
        self._stream = sys.stderr if stream is None else stream
        self._interval = interval
        self._clock = clock
        self._start = clock()
        self._next = None  # wall time of the next plain line; None: none written yet
        self._bar = None
        isatty = getattr(self._stream, "isatty", None)
        if isatty is not None and isatty():
            from tqdm import tqdm

            known = "{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]"
            self._bar = tqdm(
                total=total or None,
                file=self._stream,
                desc="animate",
                leave=False,
                bar_format=known if total else "{desc}: {n:.1f} s [{elapsed}]",
            )

    def update(self, seconds: float) -> None:
        self.n += seconds
        if self._bar is not None:
            self._bar.update(seconds)
            return
        now = self._clock()
        if self._next is None or now >= self._next:
            self._line(now)
            self._next = now + self._interval

    def _line(self, now: float, end: bool = False) -> None:
        elapsed = now - self._start
        if end:
            line = f"{self.n:.2f} s of audio animated in {elapsed:.1f} s"
        else:
            line = f"{self.n:.1f} s"
            if self.total:
                line += f" of {self.total:.1f} s ({min(100, 100 * self.n / self.total):.0f} %)"
            line += f" decoded, {elapsed:.1f} s elapsed"
        self._stream.write(f"animate: {line}\n")
        self._stream.flush()

    def close(self, finished: bool = False) -> None:
        """Remove the bar; in a log, write the closing line when ``finished`` (not after a
        failure: the error's one line follows alone)."""
        if self._bar is not None:
            self._bar.close()
        elif finished:
            self._line(self._clock(), end=True)


def _progress(total: float | None, enabled: bool) -> _Progress | None:
    return _Progress(total) if enabled else None


# --------------------------------------------------------------------------- streaming


class Streamer:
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
        rate = _check_rate(sample_rate)
        self._rt = _runtime(model, avatar, viseme_set, engine)
        self._stream = _Stream(
            self._rt, rate, _post_args(self._rt, smoothing_ms, silence_gate_db, gains)
        )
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
    def shapes(self) -> list[str]:
        """Morph-target names, the order of every :attr:`Frame.weights`."""
        return list(self._rt.shapes)

    @property
    def model_info(self) -> dict[str, str]:
        return self._rt.ckpt.info()

    @property
    def frames_emitted(self) -> int:
        return self._stream.frames

    def push(self, chunk: np.ndarray) -> list[Frame]:
        """Add float32 mono samples (any count); the frames now complete, oldest first."""
        chunk = _check_chunk(chunk)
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


class BatchedStreamer:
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
        self.sample_rate = _check_rate(sample_rate)
        self._rt = _runtime(model, avatar, viseme_set, engine)
        self._post = _post_args(self._rt, smoothing_ms, silence_gate_db, gains)
        self._streams: dict[int, _Stream] = {}
        self._slot: dict[int, int] = {}  # stream id -> row of the batched state
        self._free: list[int] = []
        self._pending: dict[int, list[tuple[np.ndarray, int]]] = {}  # feature jobs
        self._state = None  # batched engine state, one row per slot
        self._rows = 0
        self._next_id = 0

        self._work = Workspace()  # the FFT buffers of the batched features

    @property
    def shapes(self) -> list[str]:
        return list(self._rt.shapes)

    def __len__(self) -> int:
        return len(self._streams)

    def open(self, sample_rate: int | None = None) -> int:
        """Start a stream (at ``sample_rate``, default the batch's); returns its id."""
        rate = self.sample_rate if sample_rate is None else _check_rate(sample_rate)
        sid = self._next_id
        self._next_id += 1
        stream = _Stream(self._rt, rate, self._post)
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
        job = stream.features.push_job_checked(stream.resample(_check_chunk(chunk)))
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

    def _get(self, sid: int) -> _Stream:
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


# --------------------------------------------------------------------------- command line


def _parse_gains(items: Iterable[str]) -> dict[str, float]:
    gains = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            gains[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise AvalipsError(f"--gain {item!r}: expected SHAPE=GAIN, e.g. viseme_aa=1.2")
    return gains


def cli_animate(args) -> int:
    """``avalips animate [AUDIO] -o OUT``: animate a file (default: the packaged sample)."""
    audio = Path(args.audio) if args.audio else sample_path()
    out = Path(args.output) if args.output else Path(audio.stem + ".json")
    fmt = export.resolve_format(out, args.format)  # fail on a bad format before any work
    # Every output checked before any work: writable, a regular file, not an input.
    audio_out = getattr(args, "audio_out", None)
    inputs = (audio, None if args.avatar == "default" else args.avatar)
    target = export.check_output(out, inputs=inputs)
    if fmt == "glb":
        export.check_output(export.audio_beside(out, audio_out), inputs=(*inputs, target))
    elif audio_out:
        raise AvalipsError(f"--audio-out {audio_out}: only a .glb export writes audio")
    anim = animate(
        audio,
        model=args.model,
        avatar=args.avatar,
        viseme_set=args.viseme_set,
        smoothing_ms=args.smoothing_ms,
        silence_gate_db=None if args.no_silence_gate else SILENCE_GATE_DB,
        gains=_parse_gains(args.gain),
        engine=getattr(args, "engine", "numpy"),
        progress=not args.no_progress,
    )
    written = export.save(anim, out, format=fmt, audio_path=audio, audio_out=audio_out)
    print(f"{written}: {anim.n_frames} frames x {len(anim.shapes)} shapes ({fmt})")
    return 0
