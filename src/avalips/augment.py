"""Training-data augmentation: one training voice standing for many.

Every kind works on the waveform and recomputes the features (DESIGN step 1); each is
switched on by its own training option:

- ``speed``: the clip plays faster or slower (resampled, pitch moves with it, as in
  Kaldi's speed perturbation); landmarks and phones are interpolated to the new frame times.
- ``noise``: white noise at a random signal-to-noise ratio.
- ``silence``: clips of near-silence (faint noise) whose target is the face at rest, so the
  mouth learns to close when nobody speaks.
- ``pitch``: the pitch moves by a few semitones at the same duration (phase-vocoder time
  stretch, then resampling); formants move with it.
- ``formant``: the spectral envelope is warped along frequency (a shorter or longer vocal
  tract) while the harmonics stay, by liftering the cepstrum of each STFT frame.

The records hold features, not audio: the audio comes from the record's source file. The
augmented copies are computed once before training and kept in RAM (and in the run folder),
so that epochs stay fast.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from avalips.errors import AvalipsError
from avalips.timebase import SAMPLE_RATE

N_FFT = 1024
STFT_HOP = 256
LIFTER = 30  # cepstral coefficients kept as the spectral envelope (below any pitch period)

SPEED_RANGE = (0.9, 1.1)
SNR_RANGE_DB = (5.0, 25.0)
PITCH_RANGE_ST = (-5.0, 5.0)
FORMANT_RANGE = (0.85, 1.18)
SILENCE_SECONDS = (1.0, 3.0)


# ---------------------------------------------------------------- signal operations


def _stft(x: np.ndarray) -> np.ndarray:
    win = np.hanning(N_FFT + 1)[:-1]
    pad = np.pad(x.astype(np.float64), (N_FFT // 2, N_FFT // 2 + N_FFT))
    n = 1 + (len(pad) - N_FFT) // STFT_HOP
    idx = np.arange(N_FFT)[None] + STFT_HOP * np.arange(n)[:, None]
    return np.fft.rfft(pad[idx] * win, axis=1)


def _istft(X: np.ndarray, length: int) -> np.ndarray:
    win = np.hanning(N_FFT + 1)[:-1]
    frames = np.fft.irfft(X, n=N_FFT, axis=1) * win
    n = len(frames)
    out = np.zeros(N_FFT + STFT_HOP * (n - 1))
    norm = np.zeros_like(out)
    for i in range(n):
        s = i * STFT_HOP
        out[s : s + N_FFT] += frames[i]
        norm[s : s + N_FFT] += win**2
    out = out / np.maximum(norm, 1e-8)
    return out[N_FFT // 2 : N_FFT // 2 + length]


def time_stretch(x: np.ndarray, rate: float) -> np.ndarray:
    """Phase-vocoder time stretch: ``rate`` > 1 plays faster (shorter), pitch unchanged."""
    X = _stft(x)
    steps = np.arange(0, len(X) - 1, rate)
    omega = 2 * np.pi * STFT_HOP * np.arange(X.shape[1]) / N_FFT
    phase = np.angle(X[0])
    out = np.empty((len(steps), X.shape[1]), complex)
    for k, s in enumerate(steps):
        i = int(s)
        frac = s - i
        mag = (1 - frac) * np.abs(X[i]) + frac * np.abs(X[i + 1])
        out[k] = mag * np.exp(1j * phase)
        dphi = np.angle(X[i + 1]) - np.angle(X[i]) - omega
        dphi -= 2 * np.pi * np.round(dphi / (2 * np.pi))
        phase = phase + omega + dphi
    return _istft(out, int(round(len(x) / rate))).astype(np.float32)


def _resample(x: np.ndarray, rate_in: float, rate_out: float) -> np.ndarray:
    import soxr

    return soxr.resample(np.asarray(x, np.float32), rate_in, rate_out).astype(np.float32)


def speed(x: np.ndarray, factor: float) -> np.ndarray:
    """The clip played ``factor`` times as fast (length ``N / factor``)."""
    return _resample(x, SAMPLE_RATE * factor, SAMPLE_RATE)


def pitch_shift(x: np.ndarray, semitones: float) -> np.ndarray:
    """Pitch (and formants) moved by ``semitones`` at the same duration."""
    r = 2.0 ** (semitones / 12.0)
    y = _resample(time_stretch(x, 1.0 / r), SAMPLE_RATE * r, SAMPLE_RATE)
    return _fit_length(y, len(x))


def formant_shift(x: np.ndarray, factor: float) -> np.ndarray:
    """Spectral envelope scaled along frequency by ``factor`` (> 1: a shorter vocal tract),
    harmonics (pitch) kept, duration kept."""
    X = _stft(x)
    logmag = np.log(np.abs(X) + 1e-9)
    cep = np.fft.irfft(logmag, n=N_FFT, axis=1)
    cep[:, LIFTER:-LIFTER] = 0.0
    env = np.fft.rfft(cep, axis=1).real
    fine = logmag - env
    bins = np.arange(X.shape[1])
    warped = np.stack([np.interp(bins / factor, bins, e) for e in env])
    Y = np.exp(warped + fine) * np.exp(1j * np.angle(X))
    return _istft(Y, len(x)).astype(np.float32)


def add_noise(x: np.ndarray, snr_db: float, rng: np.random.Generator) -> np.ndarray:
    """White Gaussian noise at ``snr_db`` below the clip's mean power."""
    power = float(np.mean(np.asarray(x, np.float64) ** 2)) or 1e-10
    sigma = np.sqrt(power / 10 ** (snr_db / 10))
    return (x + rng.normal(0, sigma, len(x))).astype(np.float32)


def perturb(x: np.ndarray, kind: str, amount: float, rng: np.random.Generator) -> np.ndarray:
    """One perturbation by name: ``pitch`` (semitones), ``formant`` (factor), ``noise`` (SNR dB),
    ``speed`` (factor)."""
    if kind == "pitch":
        return pitch_shift(x, amount)
    if kind == "formant":
        return formant_shift(x, amount)
    if kind == "noise":
        return add_noise(x, amount, rng)
    if kind == "speed":
        return speed(x, amount)
    raise AvalipsError(f"unknown perturbation '{kind}'")


def _fit_length(y: np.ndarray, n: int) -> np.ndarray:
    return y[:n] if len(y) >= n else np.pad(y, (0, n - len(y)))


def resample_frames(u, factor: float, n_new: int):
    """Targets ``[T,68,2]``, validity and classes of ``u`` at the frame times of a clip sped
    up by ``factor``: new frame ``t`` shows the face of original time ``t · factor``."""
    T = len(u.targets)
    pos = np.clip(np.arange(n_new) * factor, 0, T - 1)
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, T - 1)
    w = (pos - i0)[:, None, None]
    targets = (1 - w) * u.targets[i0] + w * u.targets[i1]
    valid = u.valid[i0] & u.valid[i1]
    classes = u.classes[np.clip(np.round(pos).astype(int), 0, T - 1)]
    return targets.astype(np.float32), valid, classes


# ---------------------------------------------------------------- the training-time cache


class Augmenter:
    """Precomputed augmented copies of the training utterances.

    ``prepare(train)`` reads each utterance's audio once and computes ``aug_copies`` copies per
    enabled kind (plus silence clips); ``pick(u, rng)`` returns ``u`` or, with probability
    ``aug_prob``, one of its copies; ``extra`` holds the silence clips, trained as utterances.
    """

    def __init__(self, cfg, cache_dir: Path | None = None, rest_target: np.ndarray | None = None):
        self.cfg = cfg
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.rest_target = rest_target
        self.copies: dict[str, list] = {}
        self.extra: list = []
        self.skipped = 0

    def kinds(self) -> list[str]:
        c = self.cfg
        names = ("speed", "noise", "pitch", "formant")
        return [k for k in names if getattr(c, f"aug_{k}")]

    def prepare(self, train: list, progress: bool = False) -> None:
        from avalips.audio import features, load_audio

        tqdm = __import__("tqdm").tqdm
        rng = np.random.default_rng(self.cfg.seed + 7)
        kinds = self.kinds()
        for u in tqdm(train, desc="augment", disable=not progress, leave=False):
            if not kinds:
                break
            cached = self._load(u.id)
            if cached is not None:
                self.copies[u.id] = cached
                continue
            if not u.source:
                self.skipped += 1
                continue
            try:
                x = load_audio(u.source)
            except AvalipsError:
                self.skipped += 1
                continue
            T = len(u.features)
            out = []
            for kind in kinds:
                for _ in range(self.cfg.aug_copies):
                    if kind == "speed":
                        f = float(rng.uniform(*SPEED_RANGE))
                        feats = features(speed(x, f))
                        tg, va, cl = resample_frames(u, f, len(feats))
                        out.append(
                            dataclasses.replace(u, features=feats, targets=tg, valid=va, classes=cl)
                        )
                        continue
                    if kind == "noise":
                        y = add_noise(x, float(rng.uniform(*SNR_RANGE_DB)), rng)
                    elif kind == "pitch":
                        y = pitch_shift(x, float(rng.uniform(*PITCH_RANGE_ST)))
                    else:
                        y = formant_shift(x, float(np.exp(rng.uniform(*np.log(FORMANT_RANGE)))))
                    feats = features(y)[:T]
                    if len(feats) < T:
                        feats = np.pad(feats, ((0, T - len(feats)), (0, 0)), mode="edge")
                    out.append(dataclasses.replace(u, features=feats.astype(np.float32)))
            self.copies[u.id] = out
            self._save(u.id, out)
        if self.cfg.aug_silence:
            self.extra = self._silence_clips(train, rng)

    def _silence_clips(self, train, rng) -> list:
        from avalips.audio import features
        from avalips.timebase import n_frames

        if self.rest_target is None:
            raise AvalipsError("silence augmentation needs the rest target")
        n = max(1, len(train) // 20)
        clips = []
        for k in range(n):
            N = int(rng.uniform(*SILENCE_SECONDS) * SAMPLE_RATE)
            level = 10 ** rng.uniform(-5, -2.5)
            x = rng.normal(0, level, N).astype(np.float32)
            T = n_frames(N)
            u0 = train[0]
            clips.append(
                dataclasses.replace(
                    u0,
                    id=f"silence-{k}",
                    features=features(x).astype(np.float32),
                    targets=np.broadcast_to(self.rest_target, (T, 68, 2)).astype(np.float32),
                    valid=np.ones(T, bool),
                    classes=np.zeros(T, np.int64),
                    source=None,
                )
            )
        return clips

    def pick(self, u, rng: np.random.Generator):
        copies = self.copies.get(u.id)
        if copies and rng.random() < self.cfg.aug_prob:
            return copies[int(rng.integers(len(copies)))]
        return u

    def _key(self, uid: str) -> Path | None:
        if self.cache_dir is None:
            return None
        c = self.cfg
        tag = "-".join(self.kinds()) + f"-n{c.aug_copies}-s{c.seed}"
        return self.cache_dir / tag / f"{uid}.npz"

    def _save(self, uid: str, copies: list) -> None:
        path = self._key(uid)
        if path is None or not copies:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {}
        for i, c in enumerate(copies):
            arrays[f"f{i}"], arrays[f"t{i}"] = c.features, c.targets
            arrays[f"v{i}"], arrays[f"c{i}"] = c.valid, c.classes
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)

    def _load(self, uid: str):
        path = self._key(uid)
        if path is None or not path.exists():
            return None
        return _read_cache(path)


def _read_cache(path: Path) -> list:
    from types import SimpleNamespace

    with np.load(path) as z:
        n = len([k for k in z.files if k.startswith("f")])
        return [
            SimpleNamespace(
                features=z[f"f{i}"], targets=z[f"t{i}"], valid=z[f"v{i}"], classes=z[f"c{i}"]
            )
            for i in range(n)
        ]
