"""The chain every sample of a stream goes through, and what streams of one configuration share.

(resampling to 25 kHz) → :class:`audio.FeatureStream` → the engine (the numpy network of
``network/engine.py``, state carried across calls) → :class:`postprocess.PostProcess`
(stateful) → weights in the avatar's morph-target names. :class:`Stream` is one signal
through that chain; :class:`Runtime` the loaded model, engine and avatar behind it, cached
per configuration by :func:`runtime` (a server's sessions load them once). ``animate``
(inference.py), ``Streamer`` and ``BatchedStreamer`` (streaming.py) are built on these, so
the offline result *is* a streamed result.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from avalips.avatar import load_avatar
from avalips.core.audio import FeatureStream, StreamResampler, frames_features
from avalips.core.errors import AvalipsError
from avalips.core.phonemes import load_viseme_map
from avalips.core.timebase import HOP, LOOKAHEAD, SAMPLE_RATE
from avalips.network.checkpoint import load_checkpoint
from avalips.network.engine import Engine
from avalips.runtime.postprocess import PostProcess

ENGINES = ("numpy", "torch")
_GENERIC_SIL = "viseme_sil"


class Runtime:
    """A loaded model, engine and avatar: what every stream of one configuration shares."""

    def __init__(self, model, avatar, viseme_set, engine) -> None:
        self.ckpt = load_checkpoint(model)
        self.viseme_map = self.ckpt.viseme_map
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
        from avalips.network.model import TorchEngine  # imports torch

        return TorchEngine(ckpt)
    raise AvalipsError(f"engine '{engine}': expected one of {', '.join(ENGINES)}")


def _load_avatar(avatar):
    if avatar is None or not isinstance(avatar, (str, Path)):
        return avatar

    return load_avatar(avatar)


@functools.lru_cache(maxsize=8)
def _cached_runtime(model, avatar, viseme_set, engine) -> Runtime:
    return Runtime(model, avatar, viseme_set, engine)


_CKPT_RUNTIMES: dict[tuple, Runtime] = {}  # runtimes of loaded Checkpoints, by content hash


def runtime(model, avatar, viseme_set, engine) -> Runtime:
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
            _CKPT_RUNTIMES[key] = Runtime(model, avatar, viseme_set, engine)
        return _CKPT_RUNTIMES[key]
    return Runtime(*key)


def check_rate(sample_rate) -> float:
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


def check_chunk(chunk) -> np.ndarray:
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


class Stream:
    """One signal through resampler → features → engine → post-processing.

    A model with ``delay_frames = d`` gives output frame ``t`` from feature frame ``t - d``:
    frames ``0 … d-1`` (the engine's lead-in) are released once the 25 kHz audio reaches
    their time plus the model's lookahead, as every other frame is; the silence gate of
    frame ``t`` reads the RMS of feature frame ``t - d`` (0, silence, for the lead-in), the
    newest audio the frame may see. At the end the ``d`` surplus frames are dropped, so a
    stream gives as many frames as its feature frames.
    """

    def __init__(self, rt: Runtime, sample_rate: int, post: dict) -> None:
        self.rt = rt
        self.sample_rate = sample_rate
        self.post_args = post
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
        # the chunk was checked (check_chunk), and what the resampler makes of it is finite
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


def check_number(name: str, value, *, low: float = 0.0, high: float = math.inf, low_ok=False):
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


def post_args(rt: Runtime, smoothing_ms, silence_gate_db, gains, clamp=True) -> dict:
    if silence_gate_db is not None:
        check_number("silence_gate_db", silence_gate_db, low=-math.inf)
    return {
        "clamp": clamp,
        "silence_gate_db": silence_gate_db,
        "smoothing_ms": check_number("smoothing_ms", smoothing_ms, low_ok=True),
        "gains": rt.gains(gains),
    }
