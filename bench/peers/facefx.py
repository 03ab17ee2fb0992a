"""openfacefx: text-driven procedural lip sync (what TalkingHead and JALI-like tools do).

Phone timings (from a forced aligner) → the 15 Oculus visemes with a dominance-blend
coarticulation model (per-articulator lead-in/out up to 0.45 s), optionally its JALI rules.
Its columns are the Oculus visemes in oculus15's order, so its curves go through the
avatar's projection ``g`` like avalips's weights.
"""

from __future__ import annotations

import numpy as np

from . import run_json

NAME = "openfacefx (text-driven, coarticulated)"
LOOKAHEAD_MS = 500.0  # its StreamingGenerator's default look_ahead (0.5 s)
STREAMS = "from phone timings (TTS) only: live audio needs the aligned transcript first"


def run(
    items: dict[str, list[tuple[str, float, float]]], fps: float = 25, jali: bool = False
) -> tuple[list[str], dict, str]:
    """``(visemes, {id: (times [S] s, matrix [S, 15], cpu_s)}, version)``."""
    request = {"fps": fps, "jali": jali, "items": {k: list(v) for k, v in items.items()}}
    answer = run_json("run_openfacefx.py", request)
    out = {}
    for key, it in answer["items"].items():
        times = np.asarray(it["times"], float)
        out[key] = (times, np.asarray(it["matrix"], float).reshape(len(times), -1), it["cpu_s"])
    return list(answer["visemes"]), out, answer["version"]
