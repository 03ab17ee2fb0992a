"""The one owner of avalips's rates and durations (DESIGN step 1).

Every other module imports these numbers; none repeats them. Divisions that must be exact
say so through :func:`exact_div`.
"""

from __future__ import annotations

import math

SAMPLE_RATE = 25_000  # Hz: the audio rate of all features
FPS = 25  # video and animation frames per second
GRID_UNITS_PER_SECOND = 25_000  # GRID .align files count time in 1/25 000 s


def exact_div(a: int, b: int) -> int:
    """``a // b``, refusing a remainder (a mistyped rate must fail loudly, not round)."""
    if a % b:
        raise ValueError(f"{a} is not divisible by {b}")
    return a // b


HOP = exact_div(SAMPLE_RATE, FPS)  # 1000 samples between frames
HOP_MS = exact_div(1000, FPS)  # 40 ms
WINDOW_MS = 250  # the analysis window
WINDOW = exact_div(SAMPLE_RATE * WINDOW_MS, 1000)  # 6250 samples
LOOKAHEAD_MS = 130  # audio after the frame time that its window covers
LOOKAHEAD = exact_div(SAMPLE_RATE * LOOKAHEAD_MS, 1000)  # 3250 samples
HISTORY = WINDOW - LOOKAHEAD  # 3000 samples of the window lie before the frame time


def n_frames(n_samples: int) -> int:
    """Frames of a clip of ``n_samples`` at SAMPLE_RATE: ``ceil(N / HOP)``."""
    if n_samples < 0:
        raise ValueError(f"negative sample count {n_samples}")
    return -(-n_samples // HOP)


def frame_window(t: int) -> tuple[int, int]:
    """Sample range ``[start, end)`` of frame ``t``'s analysis window (may pass the clip's ends)."""
    return t * HOP - HISTORY, t * HOP + LOOKAHEAD


def frame_time(t: int | float) -> float:
    """Seconds of frame ``t``."""
    return t / FPS


def seconds_to_samples(seconds: float) -> int:
    """Nearest sample index of a time in seconds."""
    return int(round(seconds * SAMPLE_RATE))


def samples_to_seconds(n: int) -> float:
    return n / SAMPLE_RATE


def seconds_to_frame(seconds: float) -> int:
    """Index of the frame whose time is the last one at or before ``seconds``."""
    return int(math.floor(seconds * FPS + 1e-9))


def frames_to_samples(t: int) -> int:
    return t * HOP


def grid_units_to_seconds(units: int) -> float:
    """GRID alignment time (1/25 000 s) to seconds."""
    return units / GRID_UNITS_PER_SECOND


def frames_needed_samples(t: int) -> int:
    """Samples that must have arrived before frame ``t`` can be computed (its window's end)."""
    return t * HOP + LOOKAHEAD
