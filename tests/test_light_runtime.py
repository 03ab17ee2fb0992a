"""The light runtime (issue 10): `avalips animate` writes every format with no extra installed.

Each run is a fresh interpreter in which the heavy extras cannot be imported (torch, dlib,
pocketsphinx, moderngl, websockets, onnx): if any code path of animate or an exporter reached
for one, the command would fail here.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

_BLOCKED = ("torch", "dlib", "pocketsphinx", "moderngl", "websockets", "onnx", "onnxruntime")
_RUN = (
    "import sys\n"
    f"for m in {_BLOCKED!r}: sys.modules[m] = None\n"
    "from avalips.cli import main\n"
    "code = main(sys.argv[1:])\n"
    f"assert not [m for m in {_BLOCKED!r} if sys.modules.get(m) is not None]\n"
    "raise SystemExit(code)\n"
)


def _animate(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", _RUN, "animate", *args, "--no-progress"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    "name, extra",
    [
        ("a.json", []),
        ("a.csv", []),
        ("a.glb", []),
        ("a.txt", ["--format", "arkit-csv"]),
        ("a.tsv", ["--format", "rhubarb-tsv"]),
        ("b.json", ["--format", "rhubarb-json"]),
    ],
)
def test_every_format_without_the_extras(tmp_path, speech_dir, name, extra):
    out = tmp_path / name
    proc = _animate(str(speech_dir / "arctic_a0009.wav"), "-o", str(out), *extra)
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 0
    if name == "a.json":
        anim = json.loads(out.read_text())
        assert anim["format"] == "avalips.animation" and anim["model"]["name"] == "default"
        from avalips.audio import load_audio
        from avalips.timebase import n_frames

        samples = load_audio(speech_dir / "arctic_a0009.wav")
        assert len(anim["weights"]) == n_frames(len(samples))  # the time base: ceil(N / 1000)


def test_video_audio_without_the_extras(tmp_path, grid_dir):
    out = tmp_path / "grid.json"
    proc = _animate(str(grid_dir / "s1" / "bbaf2n.mkv"), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert len(json.loads(out.read_text())["weights"]) == 75
