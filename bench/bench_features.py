"""Feature extraction speed (DESIGN step 1) on one core: target at least 300x real time.

Times ``audio.features`` on the first 60 s of ../shared/data/speech/speech_long.flac (already
decoded and resampled to 25 kHz), and ``FeatureStream`` fed 20 ms chunks (a live
microphone's size) plus 0.5 s chunks. Prints one line per figure: the real-time ratio by
CPU time and by the wall clock.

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

from avalips import audio  # noqa: E402
from avalips.timebase import SAMPLE_RATE  # noqa: E402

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


if __name__ == "__main__":
    main()
