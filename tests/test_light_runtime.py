"""The light runtime (issue 10): `avalips animate` writes every format with no extra installed.

Each run is a fresh interpreter in which the extras cannot be imported (torch, dlib,
pocketsphinx, moderngl, websockets, onnx, and PyAV, which is the [video] extra): if any code
path of animate or an exporter reached for one, the command would fail here. Audio inside a
video file needs PyAV: without it the command says so in one line naming `avalips-lipsync[video]`
(the distribution's name on PyPI: "avalips" there is another project's).
"""

from __future__ import annotations

import importlib.metadata
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from avalips.core.errors import DISTRIBUTION, MissingExtraError, install_hint, require

_EXTRAS = ("torch", "dlib", "pocketsphinx", "moderngl", "websockets", "onnx", "onnxruntime")
_BLOCKED = (*_EXTRAS, "av")  # the light runtime: `pip install avalips-lipsync`, no extra


def _run(blocked: tuple[str, ...]) -> str:
    return (
        "import sys\n"
        f"for m in {blocked!r}: sys.modules[m] = None\n"
        "from avalips.cli import main\n"
        "code = main(sys.argv[1:])\n"
        f"assert not [m for m in {blocked!r} if sys.modules.get(m) is not None]\n"
        "raise SystemExit(code)\n"
    )


def _animate(*args: str, blocked: tuple[str, ...] = _BLOCKED) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", _run(blocked), "animate", *args, "--no-progress"]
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
        from avalips.core.audio import load_audio
        from avalips.core.timebase import n_frames

        samples = load_audio(speech_dir / "arctic_a0009.wav")
        assert len(anim["weights"]) == n_frames(len(samples))  # the time base: ceil(N / 1000)


def test_video_audio_with_only_the_video_extra(tmp_path, grid_dir):
    out = tmp_path / "grid.json"
    proc = _animate(str(grid_dir / "s1" / "bbaf2n.mkv"), "-o", str(out), blocked=_EXTRAS)
    assert proc.returncode == 0, proc.stderr
    assert len(json.loads(out.read_text())["weights"]) == 75  # 3 s of GRID video at 25 fps


def _m4a(path, seconds: float = 0.5):
    """A short AAC tone in an .m4a (a format soundfile cannot read), written with PyAV."""
    import av
    import numpy as np

    rate = 16000
    t = np.arange(int(seconds * rate)) / rate
    tone = (0.3 * np.sin(2 * np.pi * 220 * t)).astype(np.float32)
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream("aac", rate=rate, layout="mono")
        for i in range(0, len(tone), 1024):
            frame = av.AudioFrame.from_ndarray(
                tone[None, i : i + 1024], format="flt", layout="mono"
            )
            frame.sample_rate = rate
            for pkt in s.encode(frame):
                c.mux(pkt)
        for pkt in s.encode(None):
            c.mux(pkt)
    return path


@pytest.mark.parametrize("source", ["grid.mkv", "tone.m4a"])
def test_video_audio_without_the_video_extra_names_it(tmp_path, grid_dir, source):
    src = grid_dir / "s1" / "bbaf2n.mkv" if source == "grid.mkv" else _m4a(tmp_path / source)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    proc = _animate(str(src), "-o", str(out_dir / "a.json"))
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(src) in lines[0] and "pip install 'avalips-lipsync[video]'" in lines[0]
    assert not list(out_dir.iterdir())  # no output file, no temporary left


# ----------------------------------------------------------------- the distribution's name

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "avalips"


def _pyproject() -> dict:
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _req_name(req: str) -> str:
    """'dlib-bin>=19.24' → 'dlib-bin', normalised as PyPI does (PEP 503)."""
    return re.sub(r"[-_.]+", "-", re.match(r"[A-Za-z0-9._-]+", req).group(0)).lower()


def _sources() -> list[Path]:
    return [p for p in SRC.rglob("*.py") if "vendor" not in p.parts]


def test_pyproject_names_the_distribution_that_hints_name():
    project = _pyproject()["project"]
    assert project["name"] == DISTRIBUTION != "avalips"  # "avalips" on PyPI is not ours
    assert project["scripts"] == {"avalips": "avalips.cli:main"}  # the command keeps its name
    extras = project["optional-dependencies"]
    (everything,) = extras["all"]
    name, listed = re.fullmatch(r"([\w-]+)\[([\w,]+)\]", everything).groups()
    assert name == DISTRIBUTION
    assert set(listed.split(",")) == set(extras) - {"all", "test"}  # [all] is every extra


def test_every_install_hint_names_this_distribution_and_a_real_extra():
    """Hints are made only by errors.install_hint (no other "pip install" in the package),
    every require()/install_hint() call names an extra of pyproject.toml that provides the
    module it asks for, and the message a user sees names DISTRIBUTION."""
    extras = _pyproject()["project"]["optional-dependencies"]
    base = {_req_name(r) for r in _pyproject()["project"]["dependencies"]}
    literal = [p.name for p in _sources() if "pip install" in p.read_text()]
    assert literal == ["errors.py"]
    calls = set()
    for path in _sources():
        text = path.read_text()
        calls |= set(re.findall(r"require\(\s*\"([\w.]+)\",\s*\"(\w+)\"", text))
        calls |= {(None, e) for e in re.findall(r"install_hint\(\s*[\"'](\w+)[\"']", text)}
    assert ("av", "video") in calls and (None, "video") in calls  # the scan sees the calls
    dists = importlib.metadata.packages_distributions()  # import name -> distributions
    for module, extra in sorted(calls, key=str):
        assert extra in extras, f"{module}: no extra [{extra}] in pyproject.toml"
        if module is not None and module.split(".")[0] in dists:
            provided = base | {_req_name(r) for r in extras[extra]}
            owners = {_req_name(d) for d in dists[module.split(".")[0]]}
            assert owners & provided, f"require({module!r}, {extra!r}): [{extra}] lacks it"
        with pytest.raises(MissingExtraError) as exc:
            require("avalips_no_such_module", extra)
        assert f"pip install '{DISTRIBUTION}[{extra}]'" in str(exc.value)
    assert install_hint() == f"pip install {DISTRIBUTION}"


def test_readme_and_docs_install_this_distribution():
    """No `pip install` in the README and docs installs the other project called avalips:
    avalips is installed as this checkout (`.`, `-e .`) or as DISTRIBUTION, extras or not."""
    ours = 0
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"pip install\s+(?:-[-\w]+\s+)*([^\s`]+)", doc.read_text()):
            name = re.match(r"[\w.-]*", target.strip("'\"")).group(0)
            assert _req_name(name or "x") != "avalips", f"{doc.name}: pip install {target}"
            ours += name in (".", DISTRIBUTION)
    assert ours >= 3
