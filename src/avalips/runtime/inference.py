"""Audio → viseme weights, offline or streaming, on one code path (DESIGN step 9).

Every sample goes the same way (:mod:`avalips.runtime.chain`): (resampling to 25 kHz) →
:class:`audio.FeatureStream` → the engine (the numpy network of ``network/engine.py``, state
carried across calls) → :class:`postprocess.PostProcess` (stateful) → weights in the
avatar's morph-target names. :func:`animate` pushes a file through that chain in bounded
chunks (:mod:`avalips.runtime.pipeline` overlaps the stages on two cores); a
:class:`Streamer` (:mod:`avalips.runtime.streaming`, whose names this module offers too)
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

import itertools
import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import numpy as np

from avalips.core.audio import declared_seconds, iter_audio, sample_path
from avalips.core.errors import AvalipsError
from avalips.core.timebase import SAMPLE_RATE
from avalips.runtime import export, export_formats, pipeline
from avalips.runtime.animation import Animation
from avalips.runtime.chain import Stream, check_chunk, check_number, check_rate, post_args, runtime
from avalips.runtime.postprocess import SILENCE_GATE_DB
from avalips.runtime.streaming import BatchedStreamer, Frame, Latency, Streamer

__all__ = ["BatchedStreamer", "Frame", "Latency", "Streamer", "animate", "cli_animate"]

CHUNK_SECONDS = 4.0  # offline: audio decoded per piece (bounded memory; both cores kept busy)
MAX_CHUNK_SECONDS = 3600.0  # a piece of an hour is 360 MB of samples: beyond, not "bounded"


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
    chunk_seconds = check_number("chunk_seconds", chunk_seconds, high=MAX_CHUNK_SECONDS)
    rt = runtime(model, avatar, viseme_set, engine)
    post = post_args(rt, smoothing_ms, silence_gate_db, gains)
    if isinstance(audio, (str, Path)):
        path = Path(audio)
        chunks: Iterator[np.ndarray] = iter_audio(path, chunk_seconds=chunk_seconds)
        stream = Stream(rt, SAMPLE_RATE, post)  # iter_audio resampled with the same stream
        native = _native_rate(path)
        source = {"audio": str(audio), "sample_rate": native}
        total = _duration(path)
    else:
        rate = check_rate(SAMPLE_RATE if sample_rate is None else sample_rate)
        x = check_chunk(np.asarray(audio)) if isinstance(audio, np.ndarray) else None
        if x is None:
            raise AvalipsError(
                f"audio: expected a file path or a float32 array, got {type(audio).__name__}"
            )
        if len(x) == 0:
            raise AvalipsError("audio: no samples")
        step = max(1, int(chunk_seconds * rate))
        chunks = (x[i : i + step] for i in range(0, len(x), step))
        stream = Stream(rt, rate, post)
        source = {"audio": None, "sample_rate": rate}
        total = len(x) / rate
    # The first piece decoded before any worker starts: a file that cannot be read fails
    # here, with no child process forked for it.
    first = next(chunks, None)
    chunks = itertools.chain([] if first is None else [first], chunks)
    worker = pipeline.worker_for(total)  # before the progress bar's monitor thread starts
    bar = _progress(total, progress)
    finished = False
    try:
        weights = pipeline.run(stream, chunks, bar, worker)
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
    if export_formats.get(fmt).writes_audio:
        export.check_output(export.audio_beside(out, audio_out), inputs=(*inputs, target))
    elif audio_out:
        writers = ", ".join(f.name for f in export_formats.REGISTRY if f.writes_audio)
        raise AvalipsError(f"--audio-out {audio_out}: only a {writers} export writes audio")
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
