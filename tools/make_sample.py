"""Make the speech clip shipped in the package: src/avalips/data/sample/jfk.flac.

From ../shared/data/speech/jfk.wav (J. F. Kennedy's inaugural address, 1961: US public
domain), re-encoded losslessly as 16-bit FLAC at its own 16 kHz rate, so the package stays
small (about 200 KB). Run: python tools/make_sample.py [path/to/jfk.wav]
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import soundfile

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT.parent / "shared" / "data" / "speech" / "jfk.wav"
TARGET = ROOT / "src" / "avalips" / "data" / "sample" / "jfk.flac"


def main(source: Path = SOURCE) -> None:
    x, sr = soundfile.read(str(source), dtype="int16", always_2d=True)
    tmp = TARGET.with_suffix(".tmp.flac")
    soundfile.write(str(tmp), x, sr, format="FLAC", subtype="PCM_16")
    os.replace(tmp, TARGET)
    print(f"{TARGET}: {len(x) / sr:.2f} s, {sr} Hz, {TARGET.stat().st_size // 1024} KB")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else SOURCE)
