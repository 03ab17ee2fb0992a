"""pylipsync (uLipSync's method): MFCC of a 64 ms window matched against phoneme templates.

Six classes (aa, ee, ih, oh, ou, silence), one weight vector per segment at ``fps``
(default 60). Each segment's window is centred on the segment, so a segment's value belongs
to the segment's centre and needs half a window (32 ms) of audio after it: uLipSync streams
that way in Unity; pylipsync itself only has the offline call.
"""

from __future__ import annotations

import numpy as np

from . import run_json

NAME = "pylipsync (uLipSync's method)"
FPS = 60
WINDOW_MS = 64.0
LOOKAHEAD_MS = WINDOW_MS / 2
STREAMS = "method yes (uLipSync in Unity); pylipsync's API offline only"


def parse(answer: dict) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """``run_pylipsync.py``'s answer → ``{wav: (centre times [S] s, weights [S, 6], cpu_s)}``."""
    out = {}
    for path, f in answer["files"].items():
        start, end = np.asarray(f["start"], float), np.asarray(f["end"], float)
        weights = np.asarray(f["weights"], float).reshape(len(start), len(answer["classes"]))
        out[path] = ((start + end) / 2, weights, float(f["cpu_s"]))
    return out


def run(wavs: list[str], fps: int = FPS) -> tuple[list[str], dict, str]:
    """``(classes, {wav: (times, weights, cpu_s)}, version)`` for every wav file."""
    answer = run_json("run_pylipsync.py", {"wavs": list(wavs), "fps": fps})
    return list(answer["classes"]), parse(answer), answer["version"]
