"""Runs in the peers venv: openfacefx viseme curves from phone timings, one JSON answer.

    python run_openfacefx.py request.json answer.json

request: ``{"fps": 25, "jali": false, "items": {id: [[phone, start_s, end_s], ...]}}``.
answer: ``{"version", "visemes": [15 names], "items": {id: {"times": [s], "matrix":
[[w per viseme]], "cpu_s"}}}``: ``build_viseme_curves`` with the package's default
coarticulation (``CoartParams()``, or with its JALI rules when ``jali``), its CPU time per
item after one warm-up call.
"""

import json
import sys
import time
from importlib.metadata import version

from openfacefx import CoartParams, PhonemeSegment, build_viseme_curves
from openfacefx.visemes import VISEMES


def main() -> None:
    request = json.load(open(sys.argv[1]))
    fps = float(request.get("fps", 25))
    params = CoartParams(jali=bool(request.get("jali", False)))
    items = request["items"]
    out = {}
    for n, (key, phones) in enumerate(items.items()):
        segments = [PhonemeSegment(p, float(a), float(b)) for p, a, b in phones]
        if n == 0:
            build_viseme_curves(segments, fps=fps, params=params)
        t0 = time.process_time()
        times, matrix = build_viseme_curves(segments, fps=fps, params=params)
        cpu = time.process_time() - t0
        out[key] = {"times": times.tolist(), "matrix": matrix.round(6).tolist(), "cpu_s": cpu}
    answer = {"version": version("openfacefx"), "visemes": list(VISEMES), "items": out}
    json.dump(answer, open(sys.argv[2], "w"))


if __name__ == "__main__":
    main()
