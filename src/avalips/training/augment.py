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

from avalips.core.audio import features, load_audio
from avalips.core.errors import AvalipsError, install_hint
from avalips.core.timebase import SAMPLE_RATE, n_frames
from avalips.training.dataset import save_npz

N_FFT = 1024
STFT_HOP = 256
LIFTER = 30  # cepstral coefficients kept as the spectral envelope (below any pitch period)

SPEED_RANGE = (0.9, 1.1)
SNR_RANGE_DB = (5.0, 25.0)
PITCH_RANGE_ST = (-5.0, 5.0)
FORMANT_RANGE = (0.85, 1.18)
SILENCE_SECONDS = (1.0, 3.0)
CHAIN_VERSION = 1  # in the cache key: bump when a step's arithmetic changes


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
    # Overlap-add in hop-sized pieces: piece j of frame i lands on output piece i + j.
    per = N_FFT // STFT_HOP
    out = np.zeros((n + per - 1, STFT_HOP))
    norm = np.zeros_like(out)
    pieces, w2 = frames.reshape(n, per, STFT_HOP), (win**2).reshape(per, STFT_HOP)
    for j in range(per):
        out[j : j + n] += pieces[:, j]
        norm[j : j + n] += w2[j]
    out = (out / np.maximum(norm, 1e-8)).reshape(-1)
    return out[N_FFT // 2 : N_FFT // 2 + length]


def time_stretch(x: np.ndarray, rate: float) -> np.ndarray:
    """Phase-vocoder time stretch: ``rate`` > 1 plays faster (shorter), pitch unchanged."""
    X = _stft(x)
    steps = np.arange(0, len(X) - 1, rate)
    omega = 2 * np.pi * STFT_HOP * np.arange(X.shape[1]) / N_FFT
    i = steps.astype(int)
    frac = (steps - i)[:, None]
    mag, ang = np.abs(X), np.angle(X)
    out_mag = (1 - frac) * mag[i] + frac * mag[i + 1]
    dphi = ang[i + 1] - ang[i] - omega
    dphi -= 2 * np.pi * np.round(dphi / (2 * np.pi))
    # output frame k takes the phase accumulated over the advances of frames 0 … k-1
    phase = np.cumsum(np.vstack([ang[:1], omega + dphi[:-1]]), axis=0)
    out = out_mag * np.exp(1j * phase)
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


def coloured_noise(n: int, rng: np.random.Generator, colour: str = "white") -> np.ndarray:
    """``n`` samples of unit-power Gaussian noise, ``white``, ``pink`` (power ∝ 1/f, the
    slope of most room and street noise) or ``brown`` (∝ 1/f², traffic, wind)."""
    w = rng.normal(0.0, 1.0, n)
    if colour == "white":
        # scaled to exactly unit power, so the SNR asked for is the SNR delivered
        return w / (np.sqrt(np.mean(w**2)) or 1.0)
    slope = {"pink": 0.5, "brown": 1.0}.get(colour)
    if slope is None:
        raise AvalipsError(f"unknown noise colour '{colour}' (white, pink, brown)")
    W = np.fft.rfft(w)
    f = np.arange(len(W), dtype=np.float64)
    f[0] = 1.0  # the DC bin keeps the first bin's weight instead of dividing by zero
    y = np.fft.irfft(W / f**slope, n=n)
    return y / (np.sqrt(np.mean(y**2)) or 1.0)


def add_noise(
    x: np.ndarray, snr_db: float, rng: np.random.Generator, colour: str = "white"
) -> np.ndarray:
    """Gaussian noise (``colour`` as in :func:`coloured_noise`) at ``snr_db`` below the
    clip's mean power."""
    power = float(np.mean(np.asarray(x, np.float64) ** 2)) or 1e-10
    sigma = np.sqrt(power / 10 ** (snr_db / 10))
    return (x + sigma * coloured_noise(len(x), rng, colour)).astype(np.float32)


# ---------------------------------------------------------------- channels: band, EQ, room, codec


def band_limit(x: np.ndarray, rate: float, highpass_hz: float = 0.0) -> np.ndarray:
    """The clip as a channel sampled at ``rate`` Hz delivers it (8000: a phone, 16000: VoIP):
    resampled down (soxr's anti-alias low-pass removes everything above ``rate / 2``) and
    back to 25 kHz, same length. ``highpass_hz`` > 0 also removes the band below it, as a
    phone's 300 Hz high-pass does (a 4th-order Butterworth magnitude)."""
    y = _fit_length(_resample(_resample(x, SAMPLE_RATE, rate), rate, SAMPLE_RATE), len(x))
    if highpass_hz > 0:
        y = _fft_filter(y, lambda f: 1.0 / np.sqrt(1.0 + (highpass_hz / np.maximum(f, 1e-3)) ** 8))
    return y.astype(np.float32)


def _fft_filter(x: np.ndarray, response, pad: int = SAMPLE_RATE // 2) -> np.ndarray:
    """``x`` through the linear filter whose frequency response at ``f`` Hz is
    ``response(f)`` (complex or real), by one FFT over the clip padded with ``pad`` zeros so
    that the impulse response's tail does not wrap around onto the start."""
    n = len(x) + pad
    n_fft = 1 << int(np.ceil(np.log2(max(n, 2))))
    f = np.fft.rfftfreq(n_fft, 1.0 / SAMPLE_RATE)
    y = np.fft.irfft(np.fft.rfft(np.asarray(x, np.float64), n_fft) * response(f), n_fft)
    return y[: len(x)]


def biquad_peaking(f0: float, gain_db: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """RBJ Audio-EQ-Cookbook peaking filter at 25 kHz: ``(b, a)``, gain ``gain_db`` at ``f0``
    Hz, bandwidth ``f0 / q``."""
    A = 10 ** (gain_db / 40)
    w0 = 2 * np.pi * f0 / SAMPLE_RATE
    alpha = np.sin(w0) / (2 * q)
    b = np.array([1 + alpha * A, -2 * np.cos(w0), 1 - alpha * A])
    a = np.array([1 + alpha / A, -2 * np.cos(w0), 1 - alpha / A])
    return b / a[0], a / a[0]


def biquad_shelf(f0: float, gain_db: float, high: bool) -> tuple[np.ndarray, np.ndarray]:
    """RBJ low (``high=False``) or high shelf at 25 kHz, slope 1: ``gain_db`` beyond ``f0``
    Hz, half of it (in dB) at ``f0``."""
    A = 10 ** (gain_db / 40)
    w0 = 2 * np.pi * f0 / SAMPLE_RATE
    c, alpha = np.cos(w0), np.sin(w0) / np.sqrt(2)
    s = 1 if high else -1
    sq = 2 * np.sqrt(A) * alpha
    b = A * np.array([(A + 1) + s * (A - 1) * c + sq, -2 * s * ((A - 1) + s * (A + 1) * c)])
    b = np.append(b, A * ((A + 1) + s * (A - 1) * c - sq))
    a = np.array([(A + 1) - s * (A - 1) * c + sq, 2 * s * ((A - 1) - s * (A + 1) * c)])
    a = np.append(a, (A + 1) - s * (A - 1) * c - sq)
    return b / a[0], a / a[0]


def biquad_response(b: np.ndarray, a: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Complex frequency response of one biquad at ``f`` Hz (25 kHz sampling)."""
    return _biquad_z(b, a, _unit_circle(f))


def _unit_circle(f) -> np.ndarray:
    """``z^-1 = exp(−iω)`` at ``f`` Hz, from cos and sin (numpy's complex exp is slower)."""
    w = 2 * np.pi * np.asarray(f, np.float64) / SAMPLE_RATE
    return np.cos(w) - 1j * np.sin(w)


def _biquad_z(b: np.ndarray, a: np.ndarray, z: np.ndarray) -> np.ndarray:
    return (b[0] + z * (b[1] + b[2] * z)) / (a[0] + z * (a[1] + a[2] * z))


def random_eq(rng: np.random.Generator, max_db: float = 10.0, n_peaks: int = 3) -> list:
    """A random microphone / device colouring: ``n_peaks`` peaking biquads (centres log-uniform
    in 150–8000 Hz, Q 0.7–3, gains uniform in ±``max_db``) and a low and a high shelf (±
    ``max_db`` / 2 at 80–400 Hz and 3–9 kHz). Returns the ``(b, a)`` sections."""
    secs = [
        biquad_peaking(
            float(np.exp(rng.uniform(np.log(150), np.log(8000)))),
            float(rng.uniform(-max_db, max_db)),
            float(rng.uniform(0.7, 3.0)),
        )
        for _ in range(n_peaks)
    ]
    secs.append(
        biquad_shelf(float(rng.uniform(80, 400)), float(rng.uniform(-1, 1)) * max_db / 2, False)
    )
    secs.append(
        biquad_shelf(float(rng.uniform(3000, 9000)), float(rng.uniform(-1, 1)) * max_db / 2, True)
    )
    return secs


def mic_eq(x: np.ndarray, sections: list) -> np.ndarray:
    """``x`` through the cascade of biquad ``sections`` (``(b, a)`` pairs, e.g. from
    :func:`random_eq`), the causal IIR filter applied exactly by FFT with a padded tail."""

    def response(f):
        z = _unit_circle(f)
        h = np.ones(len(f), complex)
        for b, a in sections:
            h *= _biquad_z(b, a, z)
        return h

    return _fft_filter(x, response).astype(np.float32)


def room_impulse_response(rt60: float, rng: np.random.Generator, drr_db: float = 0.0) -> np.ndarray:
    """A synthetic room impulse response at 25 kHz: a unit direct path at sample 0, then
    Gaussian noise from 2.5 ms on whose energy decays by 60 dB in ``rt60`` seconds (the
    statistical model of a diffuse late field, Polack's), scaled so that the direct sound is
    ``drr_db`` above the reverberant energy. Length: until the decay reaches −80 dB."""
    if rt60 <= 0:
        raise AvalipsError(f"reverberation time must be positive, got {rt60}")
    n = max(int(rt60 * 80 / 60 * SAMPLE_RATE), 2)
    t = np.arange(n) / SAMPLE_RATE
    tail = rng.normal(0.0, 1.0, n) * np.exp(-3 * np.log(10) * t / rt60)
    tail[: int(0.0025 * SAMPLE_RATE)] = 0.0
    tail *= np.sqrt(10 ** (-drr_db / 10) / max(float(np.sum(tail**2)), 1e-20))
    tail[0] = 1.0
    return tail


def reverb(x: np.ndarray, rt60: float, rng: np.random.Generator, drr_db: float = 0.0) -> np.ndarray:
    """``x`` in a room (:func:`room_impulse_response`), the direct path kept at time 0 so
    frames still line up with their labels; same length, same mean power as ``x``."""
    h = room_impulse_response(rt60, rng, drr_db)
    n_fft = 1 << int(np.ceil(np.log2(len(x) + len(h))))
    y = np.fft.irfft(np.fft.rfft(np.asarray(x, np.float64), n_fft) * np.fft.rfft(h, n_fft), n_fft)
    y = y[: len(x)]
    p_in, p_out = float(np.mean(np.square(x, dtype=np.float64))), float(np.mean(y**2))
    return (y * np.sqrt(p_in / p_out) if p_out > 0 else y).astype(np.float32)


MU = 255.0


def mulaw(x: np.ndarray, rate: float = 8000) -> np.ndarray:
    """G.711 µ-law telephony: band-limited to ``rate`` Hz, companded to 8 bits (µ = 255)
    and expanded back, at 25 kHz. The clip is scaled to peak 1 for the quantiser and back."""
    y = band_limit(x, rate).astype(np.float64)
    peak = float(np.max(np.abs(y))) or 1.0
    c = np.sign(y) * np.log1p(MU * np.abs(y / peak)) / np.log1p(MU)
    q = np.round(c * 127.5 - 0.5) + 0.5  # 256 levels, mid-rise
    c = np.clip(q / 127.5, -1, 1)
    return (np.sign(c) * np.expm1(np.abs(c) * np.log1p(MU)) / MU * peak).astype(np.float32)


def codec(x: np.ndarray, name: str, kbps: float) -> np.ndarray:
    """``x`` encoded and decoded by a lossy codec through PyAV: ``opus`` (libopus at 16 kHz,
    VoIP's wideband mode) or ``mp3`` (LAME at 24 kHz), at ``kbps`` kbit/s. The codec's delay
    is removed by cross-correlation so frames still line up with their labels."""
    try:
        import av
    except ImportError as e:
        raise AvalipsError(f"the codec perturbation needs PyAV: {install_hint('video')}") from e
    codecs = {"opus": ("libopus", 16000, "ogg"), "mp3": ("libmp3lame", 24000, "mp3")}
    if name not in codecs:
        raise AvalipsError(f"unknown codec '{name}' (opus, mp3)")
    lib, rate, fmt = codecs[name]
    import io

    y = _resample(x, SAMPLE_RATE, rate)
    peak = float(np.max(np.abs(y))) or 1.0
    buf = io.BytesIO()
    with av.open(buf, "w", format=fmt) as out:
        st = out.add_stream(lib, rate=rate)
        st.bit_rate = int(kbps * 1000)
        st.layout = "mono"
        frame_n = 960 if name == "opus" else 1152
        pcm = np.clip(y / peak, -1, 1).astype(np.float32)
        pcm = np.pad(pcm, (0, -len(pcm) % frame_n + frame_n))
        for i in range(0, len(pcm), frame_n):
            fr = av.AudioFrame.from_ndarray(pcm[None, i : i + frame_n], format="flt", layout="mono")
            fr.sample_rate, fr.pts = rate, i
            for pkt in st.encode(fr):
                out.mux(pkt)
        for pkt in st.encode(None):
            out.mux(pkt)
    buf.seek(0)
    with av.open(buf, "r") as inp:
        dec = list(inp.decode(audio=0))
    if not dec:
        return np.zeros(len(x), np.float32)
    # FFmpeg's Opus decoder always returns 48 kHz, whatever rate was encoded.
    z = np.concatenate([f.to_ndarray().astype(np.float32).reshape(-1) for f in dec]) * peak
    z = _resample(z, dec[0].sample_rate, SAMPLE_RATE)
    return _fit_length(z[_delay(x, z) :], len(x)).astype(np.float32)


def _delay(x: np.ndarray, y: np.ndarray, max_s: float = 0.2) -> int:
    """The lag in samples (0 … ``max_s``) at which ``y`` best matches ``x``."""
    n = len(x) + len(y)
    n_fft = 1 << int(np.ceil(np.log2(max(n, 2))))
    xc = np.fft.irfft(np.fft.rfft(y, n_fft) * np.conj(np.fft.rfft(x, n_fft)), n_fft)
    return int(np.argmax(xc[: int(max_s * SAMPLE_RATE) + 1]))


KINDS = ("pitch", "formant", "noise", "speed", "band", "eq", "reverb", "mulaw", "opus", "mp3")


def perturb(x: np.ndarray, kind: str, amount: float, rng: np.random.Generator) -> np.ndarray:
    """One perturbation by name and amount: ``pitch`` (semitones), ``formant`` (factor),
    ``noise`` (white, SNR dB), ``speed`` (factor), ``band`` (channel sample rate Hz: 8000,
    16000), ``eq`` (largest peak gain dB; the filters drawn from ``rng``), ``reverb`` (RT60
    s, direct-to-reverberant 0 dB, the room drawn from ``rng``), ``mulaw`` (sample rate Hz),
    ``opus`` / ``mp3`` (kbit/s, needs PyAV)."""
    if kind == "pitch":
        return pitch_shift(x, amount)
    if kind == "formant":
        return formant_shift(x, amount)
    if kind == "noise":
        return add_noise(x, amount, rng)
    if kind == "speed":
        return speed(x, amount)
    if kind == "band":
        return band_limit(x, amount)
    if kind == "eq":
        return mic_eq(x, random_eq(rng, amount))
    if kind == "reverb":
        return reverb(x, amount, rng)
    if kind == "mulaw":
        return mulaw(x, amount)
    if kind in ("opus", "mp3"):
        return codec(x, kind, amount)
    raise AvalipsError(f"unknown perturbation '{kind}' ({', '.join(KINDS)})")


REVERB_RT60_S = 0.5
# label -> (perturb kind, amount): the playbacks the reports measure a model on (eval's
# report, evaluate.PERTURBATIONS, takes five; the other-voices report all, in this order)
PLAYBACKS = {
    "pitch +4 semitones": ("pitch", 4.0),
    "pitch −4 semitones": ("pitch", -4.0),
    "formants ×0.87": ("formant", 0.87),
    "formants ×1.15": ("formant", 1.15),
    "band limit: 8 kHz sampling (phone)": ("band", 8000.0),
    "noise 20 dB SNR": ("noise", 20.0),
    "noise 10 dB SNR": ("noise", 10.0),
    "noise 0 dB SNR": ("noise", 0.0),
    f"reverberation RT60 {REVERB_RT60_S} s (DRR 0 dB)": ("reverb", REVERB_RT60_S),
}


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


# ---------------------------------------------------------------- random chains


# The order a voice meets them on its way to a recording: the speaker (rate, pitch, vocal
# tract), the room, noise in the room, the microphone's level and colouring, the channel.
CHAIN_KINDS = ("speed", "pitch", "formant", "reverb", "noise", "gain", "eq", "band", "codec")

# Chance that each enabled step is in one augmented copy (a copy with none gets one).
CHAIN_PROBS = {
    "speed": 0.3,
    "pitch": 0.5,
    "formant": 0.5,
    "reverb": 0.4,
    "noise": 0.5,
    "gain": 0.5,
    "eq": 0.5,
    "band": 0.3,
    "codec": 0.2,
}

# What each step draws: a ``[low, high]`` range, or (band, codec, noise colour) the choices.
CHAIN_RANGES = {
    "speed": [0.9, 1.1],  # factor, uniform
    "pitch": [-4.0, 4.0],  # semitones, uniform
    "formant": [0.85, 1.18],  # factor, log-uniform
    "reverb": [0.2, 1.0],  # RT60 s, uniform
    "reverb_drr": [-3.0, 12.0],  # direct-to-reverberant dB, uniform
    "noise": [0.0, 20.0],  # SNR dB, uniform
    "noise_colour": ["white", "pink", "brown"],
    "gain": [-10.0, 10.0],  # dB, uniform
    "eq": [3.0, 12.0],  # the EQ's largest peak gain dB, uniform
    "band": [8000, 16000],  # channel sample rates; 8 kHz gets the phone's 300 Hz high-pass
    "codec": ["mulaw", "opus", "mp3"],  # opus 8–32 kbit/s, mp3 24–64 kbit/s (PyAV)
}


def chain_settings(cfg) -> tuple[tuple[str, ...], dict, dict]:
    """``(kinds, probs, ranges)`` of the random chains a training config asks for.

    ``cfg.augment_kinds``: the steps in use (a list, or one comma-separated string; absent
    or empty: no chains); ``cfg.augment_probs`` / ``cfg.augment_ranges``: dicts overriding
    :data:`CHAIN_PROBS` / :data:`CHAIN_RANGES` key by key. Refuses unknown names."""
    kinds = getattr(cfg, "augment_kinds", None) or ()
    if isinstance(kinds, str):
        kinds = [k.strip() for k in kinds.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in CHAIN_KINDS]
    if unknown:
        raise AvalipsError(
            f"augment kinds: unknown {', '.join(unknown)} (known: {', '.join(CHAIN_KINDS)})"
        )
    probs = dict(CHAIN_PROBS)
    ranges = {k: list(v) for k, v in CHAIN_RANGES.items()}
    for name, given, into in (
        ("augment_probs", getattr(cfg, "augment_probs", None) or {}, probs),
        ("augment_ranges", getattr(cfg, "augment_ranges", None) or {}, ranges),
    ):
        bad = sorted(set(given) - set(into))
        if bad:
            raise AvalipsError(f"{name}: unknown key(s) {', '.join(bad)}")
        into.update({k: list(v) if isinstance(v, (list, tuple)) else v for k, v in given.items()})
    for k, p in probs.items():
        if not isinstance(p, (int, float)) or not 0 <= p <= 1:
            raise AvalipsError(f"augment_probs: {k} must be a probability in [0, 1], not {p!r}")
    codecs = set(ranges["codec"]) - {"mulaw"}
    if "codec" in kinds and codecs:
        try:
            import av  # noqa: F401
        except ImportError:
            raise AvalipsError(
                f"augment kind codec: {', '.join(sorted(codecs))} need PyAV "
                f"({install_hint('video')}), or set augment_ranges codec to ['mulaw']"
            ) from None
    order = tuple(k for k in CHAIN_KINDS if k in kinds)
    return order, probs, ranges


def draw_chain(kinds, probs: dict, ranges: dict, rng: np.random.Generator) -> list[tuple]:
    """One random chain: ``[(kind, params dict), ...]`` in :data:`CHAIN_KINDS` order, each
    step present with its probability, at least one step when ``kinds`` is not empty."""
    on = [k for k in kinds if rng.random() < probs[k]]
    if kinds and not on:
        on = [kinds[int(rng.integers(len(kinds)))]]
    chain = []
    for k in kinds:
        if k not in on:
            continue
        r = ranges[k]
        if k == "formant":
            p = {"factor": float(np.exp(rng.uniform(np.log(r[0]), np.log(r[1]))))}
        elif k == "reverb":
            p = {
                "rt60": float(rng.uniform(*r)),
                "drr_db": float(rng.uniform(*ranges["reverb_drr"])),
            }
        elif k == "noise":
            colours = ranges["noise_colour"]
            p = {
                "snr_db": float(rng.uniform(*r)),
                "colour": colours[int(rng.integers(len(colours)))],
            }
        elif k == "band":
            p = {"rate": int(r[int(rng.integers(len(r)))])}
        elif k == "codec":
            name = r[int(rng.integers(len(r)))]
            kbps = {"opus": (8, 32), "mp3": (24, 64)}.get(name, (64, 64))
            p = {"name": name, "kbps": float(rng.uniform(*kbps))}
        else:  # speed, pitch, gain, eq: one uniform amount
            p = {"amount": float(rng.uniform(*r))}
        chain.append((k, p))
    return chain


def apply_chain(x: np.ndarray, chain: list[tuple], rng: np.random.Generator) -> np.ndarray:
    """``x`` through the steps of :func:`draw_chain`'s ``chain`` in order (``rng`` draws the
    noise, the room and the EQ). ``speed`` changes the length; every other step keeps it."""
    y = np.asarray(x, np.float32)
    for k, p in chain:
        if k == "speed":
            y = speed(y, p["amount"])
        elif k == "pitch":
            y = pitch_shift(y, p["amount"])
        elif k == "formant":
            y = formant_shift(y, p["factor"])
        elif k == "reverb":
            y = reverb(y, p["rt60"], rng, p["drr_db"])
        elif k == "noise":
            y = add_noise(y, p["snr_db"], rng, p["colour"])
        elif k == "gain":
            y = (y * np.float32(10 ** (p["amount"] / 20))).astype(np.float32)
        elif k == "eq":
            y = mic_eq(y, random_eq(rng, p["amount"]))
        elif k == "band":
            y = band_limit(y, p["rate"], highpass_hz=300.0 if p["rate"] <= 8000 else 0.0)
        elif k == "codec":
            y = mulaw(y) if p["name"] == "mulaw" else codec(y, p["name"], p["kbps"])
        else:
            raise AvalipsError(f"unknown augmentation step '{k}'")
    return y


def describe_chain(chain: list[tuple]) -> str:
    """A chain in one line, e.g. ``pitch(amount=-2.1) > band(rate=8000)``."""

    def fmt(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    return (
        " > ".join(f"{k}({', '.join(f'{n}={fmt(v)}' for n, v in p.items())})" for k, p in chain)
        or "clean"
    )


def _copy_rng(seed: int, uid: str, index: int) -> np.random.Generator:
    """The generator of copy ``index`` of utterance ``uid``: the same copy whatever the order
    or the subset of utterances prepared (so caches and parallel workers agree)."""
    import zlib

    return np.random.default_rng([seed, zlib.crc32(uid.encode()), index, 19])


def _copy_arrays(u, y: np.ndarray, factor: float) -> dict:
    """The fields of ``u`` that change with the perturbed audio ``y``: the features, and
    after a speed ``factor`` != 1 the targets, validity and classes at the new frame times;
    otherwise the features cut or edge-padded to ``u``'s frame count."""
    feats = features(y).astype(np.float32)
    if factor != 1.0:
        tg, va, cl = resample_frames(u, factor, len(feats))
        return {"features": feats, "targets": tg, "valid": va, "classes": cl}
    T = len(u.features)
    feats = feats[:T]
    if len(feats) < T:
        feats = np.pad(feats, ((0, T - len(feats)), (0, 0)), mode="edge")
    return {"features": feats}


def _frames_of(u):
    """What a chain job needs of an utterance (picklable without the training module)."""
    from types import SimpleNamespace

    fields = ("id", "source", "features", "targets", "valid", "classes")
    return SimpleNamespace(**{k: getattr(u, k) for k in fields})


def _chain_copies(job) -> tuple[list[dict] | None, list[str]]:
    """The chain copies of one utterance: ``([changed fields], [descriptions])``, ``(None,
    [])`` when its audio cannot be read. Runs in a worker process or in the caller's."""
    u, (seed, kinds, probs, ranges, n) = job
    try:
        x = load_audio(u.source)
    except AvalipsError:
        return None, []
    arrays, described = [], []
    for i in range(n):
        r = _copy_rng(seed, u.id, i)
        chain = draw_chain(kinds, probs, ranges, r)
        factor = float(np.prod([p["amount"] for k, p in chain if k == "speed"]))
        arrays.append(_copy_arrays(u, apply_chain(x, chain, r), factor))
        described.append(describe_chain(chain))
    return arrays, described


class _pool:
    """``with _pool(n) as p``: a process pool of ``n`` spawned workers, or None for ``n`` <= 1.
    Spawned, not forked: the trainer that calls this holds torch's threads and CUDA."""

    def __init__(self, n: int) -> None:
        self.n, self.ex = n, None

    def __enter__(self):
        if self.n <= 1:
            return None
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        ctx = multiprocessing.get_context("spawn")
        self.ex = ProcessPoolExecutor(self.n, mp_context=ctx)
        return self.ex

    def __exit__(self, *exc) -> None:
        if self.ex is not None:
            self.ex.shutdown(cancel_futures=True)


# ---------------------------------------------------------------- the training-time cache


class Augmenter:
    """Precomputed augmented copies of the training utterances.

    ``prepare(train)`` reads each utterance's audio once and computes ``aug_copies`` copies per
    enabled single kind (``aug_speed`` …, the first augmentation) and ``augment_copies``
    random chains of the ``augment_kinds`` steps (:func:`chain_settings`; copy ``i`` of an
    utterance draws from its own seed, :func:`_copy_rng`), plus silence clips; ``pick(u,
    rng)`` returns ``u`` or, with probability ``aug_prob``, one of its copies (full
    Utterances); ``extra`` holds the silence clips, trained as utterances; ``chains[id]``
    describes each chain copy in one line.
    """

    def __init__(self, cfg, cache_dir: Path | None = None, rest_target: np.ndarray | None = None):
        self.cfg = cfg
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.rest_target = rest_target
        self.copies: dict[str, list] = {}
        self.chains: dict[str, list[str]] = {}
        self.extra: list = []
        self.skipped = 0
        self.chain_kinds, self.chain_probs, self.chain_ranges = chain_settings(cfg)

    def kinds(self) -> list[str]:
        c = self.cfg
        names = ("speed", "noise", "pitch", "formant")
        return [k for k in names if getattr(c, f"aug_{k}", False)]

    @property
    def n_chains(self) -> int:
        if not self.chain_kinds:
            return 0
        n = getattr(self.cfg, "augment_copies", None)
        return int(self.cfg.aug_copies if n is None else n)

    def prepare(self, train: list, progress: bool = False, workers: int = 1) -> None:
        """Compute (or read from the cache) every utterance's copies; ``workers`` > 1 computes
        the chains in that many processes (the same numbers: each copy has its own seed)."""
        tqdm = __import__("tqdm").tqdm
        rng = np.random.default_rng(self.cfg.seed + 7)
        kinds = self.kinds()
        todo = []
        for u in train if kinds or self.n_chains else ():
            cached = self._load(u.id)
            if cached is not None:
                self.copies[u.id] = [_as_copy(u, c) for c in cached]
            elif not u.source:
                self.skipped += 1
            else:
                todo.append(u)
        spec = (self.cfg.seed, self.chain_kinds, self.chain_probs, self.chain_ranges)
        spec += (self.n_chains,)
        jobs = [(_frames_of(u), spec) for u in todo] if self.n_chains else []
        with _pool(workers if len(jobs) > 1 else 1) as pool:
            chains = (
                pool.map(_chain_copies, jobs, chunksize=4) if pool else map(_chain_copies, jobs)
            )
            for u in tqdm(todo, desc="augment", disable=not progress, leave=False):
                out = []
                if kinds:
                    try:
                        x = load_audio(u.source)
                    except AvalipsError:
                        self.skipped += 1
                        if self.n_chains:
                            next(chains)
                        continue
                    for kind in kinds:
                        out += [self._single(u, x, kind, rng) for _ in range(self.cfg.aug_copies)]
                if self.n_chains:
                    arrays, described = next(chains)
                    if arrays is None:
                        self.skipped += 1
                        continue
                    out += [dataclasses.replace(u, **a) for a in arrays]
                    self.chains[u.id] = described
                self.copies[u.id] = out
                self._save(u.id, out)
        if getattr(self.cfg, "aug_silence", False):
            self.extra = self._silence_clips(train, rng)

    def _single(self, u, x: np.ndarray, kind: str, rng: np.random.Generator):
        """One copy of the single-kind augmentation (the draws of the first version)."""
        if kind == "speed":
            f = float(rng.uniform(*SPEED_RANGE))
            return dataclasses.replace(u, **_copy_arrays(u, speed(x, f), f))
        if kind == "noise":
            y = add_noise(x, float(rng.uniform(*SNR_RANGE_DB)), rng)
        elif kind == "pitch":
            y = pitch_shift(x, float(rng.uniform(*PITCH_RANGE_ST)))
        else:
            y = formant_shift(x, float(np.exp(rng.uniform(*np.log(FORMANT_RANGE)))))
        return dataclasses.replace(u, **_copy_arrays(u, y, 1.0))

    def _silence_clips(self, train, rng) -> list:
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
            more = {}
            if "video" in {f.name for f in dataclasses.fields(u0)}:
                more["video"] = True  # its targets are real: the rest face, every frame
            clips.append(
                dataclasses.replace(
                    u0,
                    id=f"silence-{k}",
                    features=features(x).astype(np.float32),
                    targets=np.broadcast_to(self.rest_target, (T, 68, 2)).astype(np.float32),
                    valid=np.ones(T, bool),
                    classes=np.zeros(T, np.int64),
                    source=None,
                    **more,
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
        if self.n_chains:
            import hashlib
            import json

            spec = [CHAIN_VERSION, self.chain_kinds, self.chain_probs, self.chain_ranges]
            spec.append(self.n_chains)
            digest = hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:10]
            tag += f"-chain{self.n_chains}-{digest}"
        return self.cache_dir / tag / f"{uid}.npz"

    def _save(self, uid: str, copies: list) -> None:
        path = self._key(uid)
        if path is None or not copies:
            return
        arrays = {}
        for i, c in enumerate(copies):
            arrays[f"f{i}"], arrays[f"t{i}"] = c.features, c.targets
            arrays[f"v{i}"], arrays[f"c{i}"] = c.valid, c.classes
        save_npz(path, **arrays)

    def _load(self, uid: str):
        path = self._key(uid)
        if path is None or not path.exists():
            return None
        return _read_cache(path)


def _as_copy(u, cached):
    """A cached copy as a full Utterance (``u``'s other fields: speaker, corpus, …)."""
    return dataclasses.replace(
        u,
        features=cached.features,
        targets=cached.targets,
        valid=cached.valid,
        classes=cached.classes,
    )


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
