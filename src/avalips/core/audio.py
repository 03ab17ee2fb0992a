"""Audio in, features out (DESIGN step 1).

Any audio or video file becomes mono float32 at 25 000 Hz (the mean of its channels,
resampled by soxr for training, by a low-delay polyphase FIR for animation). Frame ``t`` is
analysed on the 250 ms window of samples ``[t*1000 - 3000, t*1000 + 3250)`` (zeros outside
the clip) and gives 65 values: 13 MFCC, 26 log mel filterbank energies and 26 spectral
subband centroids, computed exactly as ``python_speech_features`` computes ``mfcc``,
``logfbank`` and ``ssc`` on that one window. :func:`features` does all frames at once;
:class:`FeatureStream` gives the same numbers from pushed chunks of any size.
"""

from __future__ import annotations

import functools
import importlib.resources
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from avalips.core.errors import AvalipsError, MissingExtraError, install_hint, require
from avalips.core.timebase import HISTORY, HOP, HOP_MS, LOOKAHEAD, SAMPLE_RATE, WINDOW, n_frames

N_MFCC = 13  # cepstra kept; c0 replaced by the log frame energy
N_FILT = 26  # mel filters (MFB and SSC)
NFFT = 8192  # FFT size: the next power of two above the 6250-sample window
LOW_HZ = 0.0
HIGH_HZ = SAMPLE_RATE / 2  # 12 500 Hz
PREEMPH = 0.97
CEPLIFTER = 22
FEATURE_DIM = N_MFCC + 2 * N_FILT  # 65: MFCC, MFB, SSC in that order

RESAMPLE_QUALITY = "HQ"  # soxr's high quality
_BLOCK_FRAMES = 16  # frames per FFT batch: FFT input and output (2 MB) stay in cache
_RMS_BLOCK = 250  # samples per partial sum of squares: divides HOP and WINDOW
_EPS = np.finfo(float).eps  # what python_speech_features puts in place of a zero energy
_SOUNDFILE_SUFFIXES = {".wav", ".flac", ".ogg", ".oga", ".mp3", ".aif", ".aiff", ".au", ".w64"}


# --------------------------------------------------------------------------- samples


def check_samples(x, name: str = "audio", *, min_samples: int = 0) -> np.ndarray:
    """``x`` as 1-D float32 samples, refusing what cannot be audio.

    Integer PCM is scaled by its type's full scale (int16 / 32768). Raises AvalipsError,
    naming ``name``, for non-1-D input, NaN or infinite samples, or fewer than
    ``min_samples`` samples (``load_audio`` asks for at least one hop, 40 ms).
    """
    a = np.asarray(x)
    if a.dtype.kind in "iu":
        info = np.iinfo(a.dtype)
        offset = (int(info.max) + 1) // 2 if a.dtype.kind == "u" else 0
        a = (a.astype(np.float64) - offset) / (int(info.max) + 1 - offset)
    elif a.dtype.kind != "f":
        raise AvalipsError(f"{name}: expected audio samples, got an array of {a.dtype}")
    if a.ndim != 1:
        raise AvalipsError(f"{name}: expected mono 1-D samples, got shape {a.shape}")
    a = np.asarray(a, dtype=np.float32)
    if not np.isfinite(a).all():
        raise AvalipsError(f"{name}: contains NaN or infinite samples")
    if len(a) < min_samples:
        if len(a) == 0:
            raise AvalipsError(f"{name}: no audio samples")
        raise AvalipsError(f"{name}: {len(a)} samples is shorter than one frame ({HOP_MS} ms)")
    return a


def resample(
    x: np.ndarray, sr_in: int, sr_out: int = SAMPLE_RATE, *, low_delay: bool = False
) -> np.ndarray:
    """Resample 1-D ``x`` from ``sr_in`` to ``sr_out`` Hz, float32.

    By default with soxr (high quality: what :func:`load_audio` and training use); with
    ``low_delay`` with the short FIR of :class:`StreamResampler` (what streaming and
    :func:`iter_audio` use), equal to pushing ``x`` through one in any chunks.
    """
    sr_in, sr_out = _check_rate(sr_in), _check_rate(sr_out)
    x = np.asarray(x, dtype=np.float32)
    if sr_in == sr_out or len(x) == 0:
        return x
    if low_delay:
        rs = StreamResampler(sr_in, sr_out)
        return np.concatenate([rs.push(x), rs.flush()])
    import soxr

    return soxr.resample(x, sr_in, sr_out, quality=RESAMPLE_QUALITY)


class StreamResampler:
    """Low-delay streaming resampler: ``push`` chunks, then ``flush``.

    A polyphase FIR for the exact rational ratio ``sr_out / sr_in``: a Kaiser-windowed sinc
    (stopband RESAMPLE_STOPBAND_DB, starting at the lower rate's Nyquist frequency), linear
    phase, so output sample ``j`` is the signal at time ``j / sr_out`` with no shift. It
    needs input up to :attr:`delay_ms` after that time (2 ms; longer only where the lower
    Nyquist frequency is so low that the transition band would take more than 15 % of it:
    4.2 ms at 8 kHz) and emits each output as soon as that has arrived. Each output is
    computed from the same samples with the same weights whatever the chunking, in float64
    and rounded to float32, so any chunking gives :func:`resample` ``(low_delay=True)``'s
    samples: bit for bit where the BLAS sums a row alike whatever the product's row count
    (OpenBLAS's kernels tried), else within one float32 ULP (a float64 rounding apart);
    ``round(n_in * sr_out / sr_in)`` samples in all, as soxr gives.
    Passband ripple and stopband: 80 dB (1e-4); soxr's high quality is better (~3e-7 on a
    tone) and passes more of the band (to 91 % of the Nyquist frequency; this to 85-90 %).
    """

    def __init__(self, sr_in: int, sr_out: int = SAMPLE_RATE) -> None:
        self.sr_in, self.sr_out = _check_rate(sr_in), _check_rate(sr_out)
        self._fir = None if self.sr_in == self.sr_out else _polyphase(self.sr_in, self.sr_out)
        self.delay_ms = 0.0 if self._fir is None else 1000.0 * self._fir.k0 / self.sr_in
        self._reset()

    def _reset(self) -> None:
        k0 = 0 if self._fir is None else self._fir.k0
        self._buf = np.zeros(k0)  # inputs from index self._start on (zeros before the signal)
        self._start = -k0
        self._n_in = 0  # input samples received
        self._n_out = 0  # output samples emitted

    def push(self, x: np.ndarray) -> np.ndarray:
        """The output samples whose inputs have all arrived (float32)."""
        x = np.asarray(x, dtype=np.float32)
        if self._fir is None:
            return x
        self._buf = np.concatenate([self._buf, x])
        self._n_in += len(x)
        return self._emit(self._fir.ready(self._n_in))

    def flush(self) -> np.ndarray:
        """The outputs left (the signal continued by zeros); the resampler then starts over."""
        if self._fir is None:
            return np.zeros(0, np.float32)
        fir = self._fir
        total = (2 * self._n_in * fir.up + fir.down) // (2 * fir.down)  # round(n * up / down)
        y = self._emit(total)  # reading zeros past the end
        self._reset()
        return y

    def _emit(self, upto: int) -> np.ndarray:
        fir = self._fir
        j0 = self._n_out
        if upto <= j0:
            return np.zeros(0, np.float32)
        q0, q1 = j0 // fir.up, (upto - 1) // fir.up + 1  # periods touched
        # period q reads inputs q*down + [fir.lo, fir.hi): zeros past what has arrived, where
        # only outputs not emitted yet have non-zero weights
        need = (q1 - 1) * fir.down + fir.hi - self._start + fir.down  # + whole-period rows
        buf = self._buf
        if need > len(buf):
            buf = np.concatenate([buf, np.zeros(need - len(buf))])
        pieces = []
        for b0 in range(q0, q1, _RESAMPLE_BLOCK):
            b1 = min(b0 + _RESAMPLE_BLOCK, q1)
            nq = b1 - b0
            out = np.empty((nq, fir.up))
            for p0, p1, lo, w in fir.groups:
                # rows[q] = the group's inputs of period b0 + q: whole periods of the input
                # side by side (a view when the group reads less than one period)
                first = b0 * fir.down + lo - self._start
                # rows[q] = buf[first + q*down :][: len(w)], side by side (one copy)
                rows = np.ascontiguousarray(_frames_view(buf[first:], nq, len(w), fir.down))
                np.matmul(rows, w, out=out[:, p0:p1])
            pieces.append(out.astype(np.float32).reshape(-1))
        y = np.concatenate(pieces)[j0 - q0 * fir.up : upto - q0 * fir.up]
        self._n_out = upto
        keep = (upto // fir.up) * fir.down + fir.lo  # first input the next outputs read
        self._buf = self._buf[keep - self._start :].copy()
        self._start = keep
        return y


RESAMPLE_DELAY_MS = 2.0  # the low-delay resampler's lookahead, where the rate allows
RESAMPLE_STOPBAND_DB = 80.0
_TRANSITION_MAX = 0.15  # of the lower Nyquist frequency: wider costs too much of the band
_RESAMPLE_BLOCK = 256  # periods per matrix product: the copied input rows stay in cache


class _Polyphase:
    """Polyphase form of the Kaiser-windowed sinc from ``sr_in`` to ``sr_out``.

    ``up / down`` is the reduced ratio: each period of ``up`` outputs reads ``down`` new
    inputs. Output ``j = q*up + p`` is the signal at input time ``tau = q*down + p*down/up``;
    its ``2*k0 + 1`` taps are the inputs ``floor(tau) - k0 ... floor(tau) + k0``.
    ``groups`` are ``(p0, p1, lo, W)``: phases ``p0:p1`` of period ``q`` are the inputs
    ``q*down + lo + [0, len(W))`` times ``W [span, p1-p0]``; ``[lo, hi)`` covers all groups.
    """

    def __init__(self, sr_in: int, sr_out: int) -> None:
        g = math.gcd(sr_in, sr_out)
        self.up, self.down = sr_out // g, sr_in // g
        nyquist = min(sr_in, sr_out) / 2
        a = RESAMPLE_STOPBAND_DB
        # Kaiser's formula: length N = (A - 8) / (2.285 * 2 pi * transition / rate)
        delay_s = max(
            RESAMPLE_DELAY_MS / 1000, (a - 8) / (2.285 * 4 * np.pi * _TRANSITION_MAX * nyquist)
        )
        half = delay_s * sr_in  # half length, input samples
        transition = (a - 8) / (2.285 * 4 * np.pi * delay_s)
        cutoff = (nyquist - transition / 2) / sr_in  # cycles per input sample
        beta = 0.1102 * (a - 8.7)
        self.k0 = k0 = int(math.ceil(half))
        n_taps = 2 * k0 + 1
        phases = np.arange(self.up)
        base = phases * self.down // self.up  # floor(tau) - q*down of each phase
        u = (phases * self.down / self.up - base)[:, None] + k0 - np.arange(n_taps)  # tau - n
        inside = np.clip(1 - (u / half) ** 2, 0, None)
        taps = 2 * cutoff * np.sinc(2 * cutoff * u) * np.i0(beta * np.sqrt(inside)) / np.i0(beta)
        taps[np.abs(u) > half] = 0
        taps /= taps.sum(axis=1, keepdims=True)  # every phase passes DC exactly
        # Phases per product: fewer, wider groups copy less input into rows, narrower ones
        # multiply fewer zeros; this balances the two (a copied value ~ 4 multiply-adds).
        size = max(1, round(math.sqrt(4 * self.up * n_taps / self.down)))
        self.groups = []
        for p0 in range(0, self.up, size):
            p1 = min(p0 + size, self.up)
            span = base[p1 - 1] - base[p0] + n_taps
            w = np.zeros((span, p1 - p0))
            for c, p in enumerate(range(p0, p1)):
                r = base[p] - base[p0]
                w[r : r + n_taps, c] = taps[p]
            self.groups.append((p0, p1, int(base[p0]) - k0, w))
        self.lo = -k0
        self.hi = max(lo + len(w) for _, _, lo, w in self.groups)

    def ready(self, n_in: int) -> int:
        """How many outputs can be computed from the first ``n_in`` inputs."""
        # output j needs inputs up to floor(j * down / up) + k0
        return max(0, -(-(n_in - self.k0) * self.up // self.down))


@functools.lru_cache(maxsize=16)
def _polyphase(sr_in: int, sr_out: int) -> _Polyphase:
    return _Polyphase(sr_in, sr_out)


def _check_rate(sr) -> int:
    if int(sr) != sr or sr <= 0:
        raise AvalipsError(f"sample rate {sr!r}: must be a positive whole number of Hz")
    return int(sr)


# --------------------------------------------------------------------------- files


def load_audio(path, *, sample_rate: int = SAMPLE_RATE, low_delay: bool = False) -> np.ndarray:
    """Read any audio file or the audio track of a video: mono float32 ``[N]`` at ``sample_rate``.

    Mono is the mean of the channels. wav/flac/ogg/mp3 go through soundfile, everything else
    (and whatever soundfile refuses) through PyAV. Resampled by soxr (high quality, what
    training uses), or with ``low_delay`` by the :class:`StreamResampler` FIR (what
    :func:`iter_audio`, offline animation and streaming use). Raises AvalipsError naming the
    file when it is missing, unreadable, has no audio stream, is empty or shorter than one
    frame, or holds NaN/infinite samples.
    """
    path = Path(path)
    sr_in, blocks = _open_blocks(path, 60.0)
    x = np.concatenate([np.zeros(0, np.float32), *blocks])
    x = check_samples(x, str(path))
    y = resample(x, sr_in, sample_rate, low_delay=low_delay)
    return check_samples(y, str(path), min_samples=_min_samples(sample_rate))


def iter_audio(
    path, *, chunk_seconds: float = 30.0, sample_rate: int = SAMPLE_RATE
) -> Iterator[np.ndarray]:
    """The samples of ``load_audio(path, low_delay=True)`` in chunks of about
    ``chunk_seconds``, in bounded memory.

    Decodes and resamples incrementally (for hour-long files) with the low-delay
    :class:`StreamResampler`, the one a :class:`~avalips.runtime.inference.Streamer` uses, so that a
    file animated offline and the same audio streamed give the same frames. The same errors
    are raised as by :func:`load_audio`, a short clip's after its last chunk.
    """
    if not chunk_seconds > 0:
        raise AvalipsError(f"chunk_seconds {chunk_seconds!r}: must be positive")
    path = Path(path)
    sr_in, blocks = _open_blocks(path, chunk_seconds)
    rs = StreamResampler(sr_in, sample_rate)
    want = max(1, int(round(chunk_seconds * sample_rate)))
    pending: list[np.ndarray] = []
    n_pending = n_in = n_out = 0
    for block in blocks:
        n_in += len(block)
        y = rs.push(check_samples(block, str(path)))
        pending.append(y)
        n_pending += len(y)
        if n_pending >= want:
            out = np.concatenate(pending)
            pending, n_pending = [], 0
            n_out += len(out)
            yield out
    if n_in == 0:
        raise AvalipsError(f"{path}: no audio samples")
    out = np.concatenate([*pending, rs.flush()])
    n_out += len(out)
    if n_out < _min_samples(sample_rate):
        raise AvalipsError(f"{path}: {n_out} samples is shorter than one frame ({HOP_MS} ms)")
    if len(out):
        yield out


def sample_path() -> Path:
    """The speech clip shipped with the package (JFK, 11 s, US public domain)."""
    return Path(str(importlib.resources.files("avalips") / "data" / "sample" / "jfk.flac"))


def _min_samples(sample_rate: int) -> int:
    # one frame's hop at the output rate (40 ms)
    return -(-HOP * sample_rate // SAMPLE_RATE)


def _open_blocks(path: Path, block_seconds: float) -> tuple[int, Iterator[np.ndarray]]:
    """``(sample_rate, iterator of mono float32 blocks)``; opening errors raise here.

    soundfile blocks last ``block_seconds``; PyAV's are the codec's frames."""
    if not path.exists():
        raise AvalipsError(f"{path}: no such file")
    if path.is_dir():
        raise AvalipsError(f"{path}: is a folder, not an audio file")
    if path.suffix.lower() in _SOUNDFILE_SUFFIXES:
        import soundfile

        try:
            f = soundfile.SoundFile(str(path))
        except (RuntimeError, soundfile.LibsndfileError, OSError):
            pass  # e.g. an ogg/opus or a wav with an odd codec: PyAV may still read it
        else:
            block_frames = max(1, int(block_seconds * f.samplerate))
            return f.samplerate, _soundfile_blocks(path, f, block_frames)
    return _pyav_open(path)


def _soundfile_blocks(path: Path, f, block_frames: int) -> Iterator[np.ndarray]:
    import soundfile

    with f:
        try:
            while True:
                block = f.read(block_frames, dtype="float32", always_2d=True)
                if len(block) == 0:
                    return
                yield block.mean(axis=1, dtype=np.float32) if block.shape[1] > 1 else block[:, 0]
        except (RuntimeError, soundfile.LibsndfileError) as exc:
            raise AvalipsError(f"{path}: corrupt audio ({exc})") from None


def _pyav_open(path: Path) -> tuple[int, Iterator[np.ndarray]]:
    try:
        av = require("av", "video")
    except MissingExtraError:
        raise MissingExtraError(
            f"{path}: reading audio from this format needs PyAV: {install_hint('video')}"
            f" (without it: {', '.join(sorted(_SOUNDFILE_SUFFIXES))})"
        ) from None
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, UnicodeDecodeError) as exc:
        raise AvalipsError(f"{path}: cannot read as audio or video ({_one_line(exc)})") from None
    if not container.streams.audio:
        container.close()
        raise AvalipsError(f"{path}: no audio stream")
    stream = container.streams.audio[0]
    rate = stream.rate or stream.codec_context.sample_rate
    if not rate:
        container.close()
        raise AvalipsError(f"{path}: audio stream has no sample rate")
    return int(rate), _pyav_blocks(path, container, stream, int(rate))


def declared_seconds(container, stream) -> float | None:
    """The audio's duration as the file's header states it (the stream's, else the
    container's), or None where it states none."""
    if stream.duration is not None and stream.time_base is not None:
        return float(stream.duration * stream.time_base)
    if container.duration is not None and container.duration > 0:
        return container.duration / 1e6  # AV_TIME_BASE
    return None


def _pyav_blocks(path: Path, container, stream, rate: int) -> Iterator[np.ndarray]:
    import av

    with container:
        declared = declared_seconds(container, stream)
        n = 0
        try:
            for frame in container.decode(stream):
                if frame.sample_rate != rate:
                    raise AvalipsError(
                        f"{path}: sample rate changes inside the stream"
                        f" ({rate} → {frame.sample_rate} Hz)"
                    )
                block = _frame_mono(frame)
                n += len(block)
                yield block
        except av.error.FFmpegError as exc:
            raise AvalipsError(f"{path}: corrupt audio ({_one_line(exc)})") from None
        # A cut file decodes without complaint up to the cut: compare with its header. The
        # margin allows for codec priming and headers that round (a real cut loses far more).
        if declared is not None and n / rate < declared - max(0.5, 0.1 * declared):
            raise AvalipsError(
                f"{path}: truncated or corrupt (decoded {n / rate:.2f} s of the"
                f" {declared:.2f} s its header declares)"
            )


def _frame_mono(frame) -> np.ndarray:
    """Mean of the channels of a decoded PyAV frame, float32 at full scale ±1.

    Not PyAV's own mono downmix: that is (L+R)/√2 and exceeds ±1 on loud stereo.
    """
    a = frame.to_ndarray()
    channels = len(frame.layout.channels)
    if not frame.format.is_planar:
        a = a.reshape(-1, channels).T
    a = a[:channels, : frame.samples]
    if a.dtype.kind == "i":
        a = a.astype(np.float32) / np.float32(2 ** (8 * a.dtype.itemsize - 1))
    elif a.dtype.kind == "u":
        a = (a.astype(np.float32) - 128) / np.float32(128)
    return a.mean(axis=0, dtype=np.float32) if channels > 1 else a[0].astype(np.float32)


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# --------------------------------------------------------------------------- features


def features(x: np.ndarray) -> np.ndarray:
    """The 65 features of every frame of ``x`` (mono float32 at 25 kHz): ``[T, 65]`` float32.

    ``T = n_frames(len(x))``; frame ``t`` sees samples ``[t*1000 - 3000, t*1000 + 3250)``,
    zeros outside the clip. Columns: 13 MFCC (c0 = log frame energy), 26 log mel
    filterbank energies, 26 spectral subband centroids in Hz.
    """
    x = check_samples(x)
    t = n_frames(len(x))
    padded = _padded(x, t)
    return frames_features(padded, t)[0]


def frame_rms(x: np.ndarray) -> np.ndarray:
    """RMS of each frame's 6250-sample window (zeros outside the clip): ``[T]`` float32."""
    x = check_samples(x)
    t = n_frames(len(x))
    if t == 0:
        return np.zeros(0, np.float32)
    return _window_rms(_padded(x, t).astype(np.float64), t)


class FeatureStream:
    """Features from pushed chunks: the same numbers as :func:`features` for any chunking.

    ``push(x)`` returns the features of every frame whose window is complete (frame ``t``
    needs samples up to ``t*1000 + 3250``); ``flush()`` returns the remaining frames with
    zeros past the end, ``n_frames(total samples)`` in all. ``last_rms`` holds the window RMS
    of the frames the last ``push``/``flush`` returned (as :func:`frame_rms`).
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Start a new signal."""
        # _buf[:_fill] holds the samples from frames_emitted*HOP - HISTORY on (zeros before
        # the clip); it is preallocated and grows only for a chunk larger than any before
        self._buf = np.zeros(2 * WINDOW, np.float32)
        self._fill = HISTORY
        self._work = Workspace()
        self._total = 0
        self._flushed = False
        self.frames_emitted = 0
        self.last_rms = np.zeros(0, np.float32)

    @property
    def samples_received(self) -> int:
        return self._total

    def push(self, x: np.ndarray) -> np.ndarray:
        """Add samples (any count, even 0); ``[k, 65]`` features of the frames now complete."""
        return self.compute(self.push_job(x))

    def flush(self) -> np.ndarray:
        """``[k, 65]`` features of the frames left, zero-padded past the end of the signal."""
        return self.compute(self.flush_job())

    def push_job(self, x: np.ndarray) -> tuple[np.ndarray, int]:
        """:meth:`push` without the arithmetic: ``(samples, k)``, the windows of the ``k``
        frames now complete (a copy) for :func:`frames_features`, which gives what ``push``
        would have returned. For computing the features elsewhere (another process)."""
        return self.push_job_checked(check_samples(x, "audio chunk"))

    def push_job_checked(self, x: np.ndarray) -> tuple[np.ndarray, int]:
        """:meth:`push_job` of samples already checked (1-D float32, finite)."""
        if self._flushed:
            raise RuntimeError("FeatureStream.push after flush: call reset() first")
        self._append(x)
        ready = (self._total - LOOKAHEAD) // HOP + 1 if self._total >= LOOKAHEAD else 0
        return self._cut(ready)

    def flush_job(self) -> tuple[np.ndarray, int]:
        """:meth:`flush` as a job, as :meth:`push_job`."""
        if self._flushed:
            return np.zeros(0, np.float32), 0
        t = n_frames(self._total)
        k = t - self.frames_emitted
        need = (k - 1) * HOP + WINDOW - self._fill
        if k > 0 and need > 0:
            self._append(np.zeros(need, np.float32), count=False)
        job = self._cut(t)
        self._flushed = True
        return job

    def _append(self, x: np.ndarray, count: bool = True) -> None:
        end = self._fill + len(x)
        if end > len(self._buf):
            grown = np.zeros(max(end, 2 * len(self._buf)), np.float32)
            grown[: self._fill] = self._buf[: self._fill]
            self._buf = grown
        self._buf[self._fill : end] = x
        self._fill = end
        if count:
            self._total += len(x)

    def _cut(self, upto: int) -> tuple[np.ndarray, int]:
        k = upto - self.frames_emitted
        if k <= 0:
            return np.zeros(0, np.float32), 0
        samples = self._buf[: (k - 1) * HOP + WINDOW].copy()
        rest = self._fill - k * HOP
        self._buf[:rest] = self._buf[k * HOP : self._fill]  # memmove: the rest to the front
        self._fill = rest
        self.frames_emitted = upto
        return samples, k

    def compute(self, job: tuple[np.ndarray, int]) -> np.ndarray:
        """``[k, 65]`` features of a job of :meth:`push_job` (what :meth:`push` returns),
        :attr:`last_rms` set to its frames' window RMS."""
        if job[1] == 0:  # most pushes of a live stream complete no frame
            self.last_rms = _NO_RMS
            return _NO_FEATURES
        feats, self.last_rms = frames_features(*job, self._work)
        return feats


_NO_FEATURES = np.zeros((0, FEATURE_DIM), np.float32)
_NO_FEATURES.flags.writeable = False
_NO_RMS = np.zeros(0, np.float32)
_NO_RMS.flags.writeable = False


class Workspace:
    """FFT input and output buffers of :func:`frames_features`, kept by a stream between
    calls (the input's zero padding past the window stays zero)."""

    def __init__(self) -> None:
        self.block = np.zeros((0, NFFT))
        self.spec = np.empty((0, NFFT // 2 + 1), np.complex128)

    def get(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        if len(self.block) < n:
            self.block = np.zeros((n, NFFT))
            self.spec = np.empty((n, NFFT // 2 + 1), np.complex128)
        return self.block, self.spec


def _frames_view(a: np.ndarray, n: int, length: int, step: int) -> np.ndarray:
    """``[n, length]`` read-only view of rows ``a[i*step : i*step + length]`` of contiguous
    ``a`` (cheaper than numpy's stride tricks, which matters for one frame at a time)."""
    view = np.ndarray((n, length), a.dtype, buffer=a, strides=(step * a.itemsize, a.itemsize))
    view.flags.writeable = False
    return view


def _padded(x: np.ndarray, t: int) -> np.ndarray:
    """``x`` with HISTORY zeros before it and enough zeros after for frame ``t - 1``'s window."""
    length = max((t - 1) * HOP + WINDOW, HISTORY + len(x)) if t else HISTORY + len(x)
    padded = np.zeros(length, np.float32)
    padded[HISTORY : HISTORY + len(x)] = x
    return padded


def frames_features(
    padded: np.ndarray, t: int, work: Workspace | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Features ``[t, 65]`` and window RMS ``[t]`` of the ``t`` windows
    ``padded[j*HOP : j*HOP + WINDOW]`` (the jobs of :meth:`FeatureStream.push_job`)."""
    out = np.empty((t, FEATURE_DIM), np.float32)
    if t == 0:
        return out, np.zeros(0, np.float32)
    raw = padded[: (t - 1) * HOP + WINDOW].astype(np.float64)
    rms = _window_rms(raw, t)
    windows = _frames_view(raw, t, WINDOW, HOP)
    block, spec = (work or Workspace()).get(min(t, _BLOCK_FRAMES))
    for i in range(0, t, _BLOCK_FRAMES):
        w = windows[i : i + _BLOCK_FRAMES]
        e = block[: len(w)]
        _preemphasise(w, e)
        np.fft.rfft(e, out=spec[: len(w)])
        out[i : i + len(w)] = _spectrum_features(spec[: len(w)])
    return out, rms


def _preemphasise(windows: np.ndarray, out: np.ndarray) -> None:
    """psf's pre-emphasis of each window into the FFT rows ``out`` (their zero padding past
    WINDOW untouched), its first sample kept: ``w[1:] - 0.97 * w[:-1]``."""
    np.multiply(windows[:, :-1], -PREEMPH, out=out[:, 1:WINDOW])
    out[:, 1:WINDOW] += windows[:, 1:]
    out[:, 0] = windows[:, 0]


def frames_features_many(
    jobs: list[tuple[np.ndarray, int]], work: Workspace | None = None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`frames_features` of each job (the jobs of many streams), their FFTs and filter
    sums batched across jobs: a live stream's one frame costs what it costs in a file."""
    out_all = np.empty((sum(k for _, k in jobs), FEATURE_DIM), np.float32)
    block, spec = (work or Workspace()).get(min(len(out_all), _BLOCK_FRAMES))
    rms_all, views = [], []
    for samples, k in jobs:
        raw = samples[: (k - 1) * HOP + WINDOW].astype(np.float64) if k else samples
        rms_all.append(_window_rms(raw, k) if k else np.zeros(0, np.float32))
        views.append(_frames_view(raw, k, WINDOW, HOP) if k else None)
    done = filled = 0  # rows of out_all computed; rows of block filled

    def run(n: int) -> None:
        np.fft.rfft(block[:n], out=spec[:n])
        out_all[done : done + n] = _spectrum_features(spec[:n])

    for w in views:
        i = 0
        while w is not None and i < len(w):
            take = min(len(w) - i, _BLOCK_FRAMES - filled)
            _preemphasise(w[i : i + take], block[filled : filled + take])
            filled, i = filled + take, i + take
            if filled == _BLOCK_FRAMES:
                run(filled)
                done, filled = done + filled, 0
    if filled:
        run(filled)
    results, row = [], 0
    for (_, k), rms in zip(jobs, rms_all, strict=True):
        results.append((out_all[row : row + k], rms))
        row += k
    return results


def _window_rms(raw: np.ndarray, t: int) -> np.ndarray:
    """RMS of the ``t`` windows of ``raw`` (contiguous float64, from frame 0's window on).

    Sums of squares over 250-sample blocks (HOP and WINDOW are multiples of 250), then 25
    blocks per window: each window's value depends on its own samples only, so any chunking
    of a stream gives the same numbers."""
    sq = raw[: (t - 1) * HOP + WINDOW].reshape(-1, _RMS_BLOCK)
    blocks = np.einsum("ij,ij->i", sq, sq)
    per_window = _frames_view(blocks, t, WINDOW // _RMS_BLOCK, HOP // _RMS_BLOCK)
    return np.sqrt(per_window.sum(axis=1) / WINDOW).astype(np.float32)


def _spectrum_features(spec: np.ndarray) -> np.ndarray:
    """python_speech_features' mfcc, logfbank and ssc from ``spec [B, 4097]``, the rfft of one
    pre-emphasised rectangular frame per row zero-padded to NFFT (overwritten). ``[B, 65]``.

    psf's power spectrum is ``|X|^2 / NFFT``; its filter sums are dense products with the
    26 triangles, which are zero outside their two mel segments. Here ``spec`` is squared in
    place (re^2, im^2 side by side) and each band of bins is multiplied only with the
    filters that touch it, the 1/NFFT and the re/im pair folded into those weights.
    """
    b = len(spec)
    sq = spec.view(np.float64).reshape(b, -1)
    np.square(sq, out=sq)  # [B, 2*4097]: re^2, im^2 of each bin
    if b <= _SEGMENT_ROWS:
        mel, num, energy = _segment_sums(sq)
    else:
        bands, combine = _band_filters()
        parts = np.empty((b, len(combine)))
        for lo, hi, c0, c1, w in bands:
            np.matmul(sq[:, lo:hi], w, out=parts[:, c0:c1])
        parts[:, -1] = sq[:, :2].sum(axis=1) + sq[:, -2:].sum(axis=1)  # bins in no band
        sums = parts @ combine  # [B, 53]: filter energies, Hz-weighted sums, frame energy
        energy = sums[:, -1]
        mel = sums[:, :N_FILT]
        num = sums[:, N_FILT : 2 * N_FILT]
    with np.errstate(divide="ignore", invalid="ignore"):  # zero rows are redone just below
        ssc = num / mel
    # psf's ssc puts eps in every zero bin (its fbank only in zero filter sums). An FFT bin
    # of real audio is exactly zero essentially only in all-zero windows; look closer only
    # when some component is zero (the rfft's DC and Nyquist imaginary parts always are).
    sq[:, 1] = sq[:, -1] = 1.0
    if not sq.min() > 0:
        sq[:, 1] = sq[:, -1] = 0.0
        pspec = (sq[:, 0::2] + sq[:, 1::2]) / NFFT
        has_zero = ~(pspec > 0).all(axis=1)
        if has_zero.any():
            fb, fb_hz, _ = _filters()
            p0 = pspec[has_zero]
            p0[p0 == 0] = _EPS
            ssc[has_zero] = (p0 @ fb_hz.T) / (p0 @ fb.T)
    energy[energy == 0] = _EPS
    mel = np.where(mel == 0, _EPS, mel)
    logmel = np.log(mel)
    mfcc = logmel @ _filters()[2]
    mfcc[:, 0] = np.log(energy)
    return np.concatenate([mfcc, logmel, ssc], axis=1).astype(np.float32)


_SEGMENT_ROWS = 2  # spectra this few at a time take _segment_sums (a live stream's one frame)


def _segment_sums(sq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Filter energies ``[B, 26]``, Hz-weighted filter sums ``[B, 26]`` and frame energy
    ``[B]`` of the interleaved squared spectrum ``sq [B, 2*4097]`` by sums over mel segments.

    psf's filter ``j`` rises over bins ``[e_j, e_j+1)`` with weight ``r = (k - e_j) /
    (e_j+1 - e_j)`` and falls over ``[e_j+1, e_j+2)`` with weight ``1 - r`` of that segment,
    so with per-segment sums ``S(P)`` and ``S(P r)`` its energy is ``S_j(P r) + S_j+1(P) -
    S_j+1(P r)``. For one spectrum this reads 4 × 4097 weights where the band products of
    :func:`_band_filters` read ~5 × 2 × 4097 (measured: 39 vs 55 µs a frame, more once a
    network step has pushed them out of cache); for many the band products are faster. The
    two agree to float64 rounding (the features, float32, came out identical on 400 frames
    of speech)."""
    edges, weights = _segments()
    p = sq[:, 0::2] + sq[:, 1::2]  # |X|^2 of each bin
    q = p[:, None, :] * weights  # [B, 4, 4097]: P, P r, P f, P f r (f: psf's bin Hz)
    seg = np.add.reduceat(q[:, :, : edges[-1]], edges[:-1], axis=2)  # [B, 4, 27]
    sums = seg[:, 1::2, :-1] + seg[:, 0::2, 1:]
    sums -= seg[:, 1::2, 1:]  # [B, 2, 26]: rising part, then falling
    sums /= NFFT
    return sums[:, 0], sums[:, 1], p.sum(axis=1) / NFFT


@functools.cache
def _segments() -> tuple[np.ndarray, np.ndarray]:
    """psf's filter edges ``e_0 … e_27`` (bins) and the weights ``[4, 4097]`` of
    :func:`_segment_sums`: 1, r, bin Hz, bin Hz · r."""
    mel = np.linspace(_hz2mel(LOW_HZ), _hz2mel(HIGH_HZ), N_FILT + 2)
    edges = np.floor((NFFT + 1) * _mel2hz(mel) / SAMPLE_RATE).astype(np.intp)
    assert (np.diff(edges) > 0).all() and edges[-1] == NFFT // 2  # reduceat needs this
    k = np.arange(NFFT // 2 + 1)
    seg = np.clip(np.searchsorted(edges, k, side="right") - 1, 0, N_FILT)
    r = (k - edges[seg]) / (edges[seg + 1] - edges[seg])
    r[-1] = 0.0  # the Nyquist bin is in no filter
    bin_hz = np.linspace(1, SAMPLE_RATE / 2, NFFT // 2 + 1)  # psf's ssc frequency axis
    return edges, np.stack([np.ones_like(r), r, bin_hz, bin_hz * r])


@functools.cache
def _band_filters() -> tuple[list[tuple[int, int, int, int, np.ndarray]], np.ndarray]:
    """The filter bank cut into bands of bins, for :func:`_spectrum_features`.

    Returns ``(bands, combine)``: per band ``(lo, hi, c0, c1, W)``, where columns ``lo:hi`` of
    the interleaved squared spectrum times ``W`` give columns ``c0:c1`` of the band products
    (the band's share of the energies and Hz-weighted sums of the filters it touches, and
    of the frame energy; one last column is for the bins in no band); ``products @ combine
    [n, 53]`` sums them into 26 filter energies, 26 Hz-weighted sums and the frame energy.

    Bands are cut where filters start, choosing by dynamic programming the cuts that
    minimise the multiply-adds plus a fixed cost per product (measured: eight bands, a
    quarter of the dense product's time)."""
    fb, fb_hz, _ = _filters()
    nz = fb > 0
    first = nz.argmax(axis=1)
    last = nz.shape[1] - 1 - nz[:, ::-1].argmax(axis=1)
    cuts = sorted(set(first.tolist()) | {int(last.max()) + 1})

    def touched(a: int, b: int) -> np.ndarray:
        return np.nonzero((first < b) & (last >= a))[0]

    call_cost = 5000  # multiply-adds one more small matrix product is worth
    best, prev = [0.0] + [np.inf] * (len(cuts) - 1), [0] * len(cuts)
    for j in range(1, len(cuts)):
        for i in range(j):
            n_cols = 2 * len(touched(cuts[i], cuts[j])) + 1
            cost = best[i] + 2 * (cuts[j] - cuts[i]) * n_cols + call_cost
            if cost < best[j]:
                best[j], prev[j] = cost, i
    chosen = [len(cuts) - 1]
    while chosen[-1]:
        chosen.append(prev[chosen[-1]])
    bands, targets, c0 = [], [], 0
    for i, j in zip(chosen[:0:-1], chosen[-2::-1], strict=True):
        a, b = cuts[i], cuts[j]
        f = touched(a, b)
        w = np.concatenate([fb[f, a:b], fb_hz[f, a:b], np.ones((1, b - a))]).T / NFFT
        bands.append((2 * a, 2 * b, c0, c0 + len(w.T), np.repeat(w, 2, axis=0)))
        targets += [*f, *(f + N_FILT), 2 * N_FILT]
        c0 += len(w.T)
    assert cuts[0] == 1 and cuts[-1] == NFFT // 2  # bins 0 and NFFT/2 are in no band
    targets.append(2 * N_FILT)
    combine = np.zeros((len(targets), 2 * N_FILT + 1))
    combine[np.arange(len(targets)), targets] = 1.0
    combine[-1, -1] = 1.0 / NFFT
    return bands, combine


@functools.cache
def _filters() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(fb [26, 4097], fb * bin_hz [26, 4097], DCT-II·lifter [26, 13])`` as psf builds them."""
    mel = np.linspace(_hz2mel(LOW_HZ), _hz2mel(HIGH_HZ), N_FILT + 2)
    edges = np.floor((NFFT + 1) * _mel2hz(mel) / SAMPLE_RATE)
    fb = np.zeros((N_FILT, NFFT // 2 + 1))
    for j in range(N_FILT):
        lo, mid, hi = edges[j], edges[j + 1], edges[j + 2]
        rise = np.arange(int(lo), int(mid))
        fall = np.arange(int(mid), int(hi))
        fb[j, rise] = (rise - lo) / (mid - lo)
        fb[j, fall] = (hi - fall) / (hi - mid)
    bin_hz = np.linspace(1, SAMPLE_RATE / 2, NFFT // 2 + 1)  # psf's ssc frequency axis
    n = np.arange(N_FILT)
    k = np.arange(N_MFCC)[:, None]
    dct = np.sqrt(2.0 / N_FILT) * np.cos(np.pi * k * (2 * n + 1) / (2 * N_FILT))  # orthonormal
    dct[0] /= np.sqrt(2.0)
    lift = 1 + (CEPLIFTER / 2.0) * np.sin(np.pi * np.arange(N_MFCC) / CEPLIFTER)
    return fb, fb * bin_hz, (dct * lift[:, None]).T.copy()


def _hz2mel(hz):
    return 2595 * np.log10(1 + hz / 700.0)


def _mel2hz(mel):
    return 700 * (10 ** (mel / 2595.0) - 1)
