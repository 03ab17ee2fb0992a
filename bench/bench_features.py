"""Feature extraction speed (DESIGN step 1) on one core: target at least 300x real time.

Times ``audio.features`` on the first 60 s of ../shared/data/speech/speech_long.flac (already
decoded and resampled to 25 kHz), and ``FeatureStream`` fed 20 ms chunks (a live
microphone's size) plus 0.5 s chunks; then the two resamplers (soxr, what training uses, and
the low-delay FIR, what animation uses) on the same 60 s, and how far apart the features of
real speech are after each (mean |difference| in units of each feature's standard deviation
over the clips). Prints one line per figure: the real-time ratio by CPU time and by the wall
clock.

    python bench/bench_features.py [--repeat 5] [--seconds 60]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, set before numpy loads its BLAS

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import soundfile  # noqa: E402

from avalips.core import audio  # noqa: E402
from avalips.core.timebase import SAMPLE_RATE  # noqa: E402

SHARED = Path(os.environ.get("AVALIPS_SHARED", Path(__file__).resolve().parents[2] / "shared"))
CLIP = SHARED / "data" / "speech" / "speech_long.flac"


def _best(fn, repeat: int) -> tuple[float, float]:
    """Best wall-clock and best CPU time of ``repeat`` runs (CPU time is what one core
    spends; on a shared machine the wall clock also counts waiting for the core)."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)


def _line(name: str, wall: float, cpu: float, dur: float, extra: str = "") -> str:
    return (
        f"{name}: {dur / cpu:.0f}x real time on CPU time ({cpu * 1000:.1f} ms),"
        f" {dur / wall:.0f}x on the wall clock ({wall * 1000:.1f} ms){extra}"
    )


def _stream(x: np.ndarray, chunk: int) -> np.ndarray:
    fs = audio.FeatureStream()
    out = [fs.push(x[i : i + chunk]) for i in range(0, len(x), chunk)]
    out.append(fs.flush())
    return np.concatenate(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs per figure; the best is kept")
    ap.add_argument("--seconds", type=float, default=60.0, help="clip length")
    args = ap.parse_args()

    x = audio.load_audio(CLIP)[: int(args.seconds * SAMPLE_RATE)]
    dur = len(x) / SAMPLE_RATE
    offline = audio.features(x)  # warm-up: filter bank, FFT plans
    print(f"clip: {CLIP.name}, first {dur:.1f} s, {len(offline)} frames, 1 thread")

    wall, cpu = _best(lambda: audio.features(x), args.repeat)
    print(_line("features (offline)", wall, cpu, dur, "; target >= 300x"))
    for chunk_ms in (20, 500):
        chunk = SAMPLE_RATE * chunk_ms // 1000
        streamed = _stream(x, chunk)
        assert np.allclose(streamed, offline, rtol=1e-6, atol=1e-6)
        wall, cpu = _best(lambda chunk=chunk: _stream(x, chunk), args.repeat)
        per_frame = f"; {cpu / len(offline) * 1e6:.0f} us CPU per frame"
        print(_line(f"FeatureStream ({chunk_ms} ms chunks)", wall, cpu, dur, per_frame))
    wall, cpu = _best(lambda: audio.frame_rms(x), args.repeat)
    print(_line("frame_rms", wall, cpu, dur))

    x16, rate = soundfile.read(CLIP, dtype="float32", frames=int(args.seconds * 16000))
    for name, low_delay in (("soxr HQ", False), ("low-delay FIR", True)):
        fn = lambda low_delay=low_delay: audio.resample(x16, rate, low_delay=low_delay)  # noqa: E731
        wall, cpu = _best(fn, args.repeat)
        print(_line(f"resample {rate} -> {SAMPLE_RATE} Hz, {name}", wall, cpu, dur))
    _resampler_feature_difference()


def _resampler_feature_difference() -> None:
    """Features after soxr (training) vs after the low-delay FIR (animation) on real speech."""
    clips = [SHARED / "data" / "speech" / f for f in ("jfk.wav", "arctic_a0009.wav", "english.wav")]
    clips += sorted((SHARED / "data" / "grid" / "s1").glob("*.mkv"))[:5]
    pairs = {}
    for path in clips:
        a = audio.features(audio.load_audio(path))
        b = audio.features(audio.load_audio(path, low_delay=True))
        pairs[path] = (a, b)
    try:  # the training set's spread, as the network sees the features
        from avalips.network.checkpoint import load_checkpoint

        std, unit = load_checkpoint("default").feature_std, "the default model's training std"
    except Exception:  # noqa: BLE001 - no trained model installed: the clips' own spread
        std, unit = np.concatenate([a for a, _ in pairs.values()]).std(axis=0), "the clips' std"
    print(f"feature differences below are in units of {unit}")
    groups = {"MFCC": slice(0, 13), "MFB": slice(13, 39), "SSC": slice(39, 65)}
    by_rate: dict[int, list[np.ndarray]] = {}
    for path, (a, b) in pairs.items():
        rate = soundfile.info(str(path)).samplerate if path.suffix != ".mkv" else 44100
        by_rate.setdefault(rate, []).append(np.abs(a - b) / std)
    for rate, diffs in sorted(by_rate.items()):
        d = np.concatenate(diffs)
        parts = ", ".join(f"{g} {d[:, sl].mean():.3f}" for g, sl in groups.items())
        worst = int(d.mean(axis=0).argmax())
        print(
            f"features after soxr vs the low-delay FIR, {rate} Hz speech ({len(diffs)} clips, "
            f"{len(d)} frames): mean |delta| {d.mean():.3f} std ({parts}); worst dimension "
            f"{worst} at {d.mean(axis=0)[worst]:.2f} std"
        )


if __name__ == "__main__":
    main()
