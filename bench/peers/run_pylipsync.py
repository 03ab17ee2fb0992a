"""Runs in the peers venv: pylipsync on wav files, one JSON answer.

    python run_pylipsync.py request.json answer.json

request: ``{"wavs": [path, ...], "fps": 60}``. answer: ``{"version", "classes", "files":
{path: {"start": [s], "end": [s], "weights": [[w per class]], "cpu_s"}}}`` with segment
times in seconds. ``cpu_s`` is the process CPU time of ``extract_phoneme_segments`` on
that file (reading the file is not included); the first file is analysed once beforehand
so one-off warm-up (librosa's lazy imports, filter design) is not charged to it.
"""

import json
import sys
import time
from importlib.metadata import version

import numpy as np
import pylipsync
import soundfile as sf


def main() -> None:
    request = json.load(open(sys.argv[1]))
    fps = int(request.get("fps", 60))
    analyzer = pylipsync.PhonemeAnalyzer()
    classes = list(analyzer.phoneme_mfccs)
    files = {}
    wavs = request["wavs"]
    if wavs:
        x, sr = sf.read(wavs[0], dtype="float32")
        analyzer.extract_phoneme_segments(x, sr, fps=fps)
    for path in wavs:
        x, sr = sf.read(path, dtype="float32")
        if x.ndim > 1:
            x = x.mean(axis=1)
        t0 = time.process_time()
        segments = analyzer.extract_phoneme_segments(x, sr, fps=fps, return_seconds=True)
        cpu = time.process_time() - t0
        weights = np.zeros((len(segments), len(classes)))
        for i, seg in enumerate(segments):
            for ph in seg.phonemes:
                weights[i, classes.index(ph.name)] = float(ph.target)
        files[path] = {
            "start": [float(s.start) for s in segments],
            "end": [float(s.end) for s in segments],
            "weights": weights.round(6).tolist(),
            "cpu_s": cpu,
        }
    answer = {"version": version("pylipsync"), "classes": classes, "fps": fps, "files": files}
    json.dump(answer, open(sys.argv[2], "w"))


if __name__ == "__main__":
    main()
