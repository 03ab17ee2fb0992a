"""Light runtime (issue 10): installed size, cold start and speed without torch.

Builds a fresh venv with `pip install .` (no extras) under a temporary folder, prints its
size (whole venv, what `pip install .` added to the empty venv, the largest distributions),
checks that torch and PyAV are absent there, builds a second venv with `pip install
'.[video]'` and prints its size, then times `avalips animate` on jfk.wav in the light venv and
in the full one (the repo's .venv), side by side.

`.` is a copy of the checkout's files that git tracks or would track (committed or not), not
the checkout itself: setuptools packs whatever a stale `build/lib` holds, which a fresh clone
does not have.

    .venv/bin/python bench/bench_light.py [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("AVALIPS_SHARED", ROOT.parent / "shared"))
JFK = SHARED / "data" / "speech" / "jfk.wav"


def _du(path: Path) -> int:
    total = 0
    for p in path.rglob("*"):
        if p.is_file() and not p.is_symlink():
            total += p.stat().st_size
    return total


# Run inside a venv's interpreter: bytes on disk of each installed distribution (its RECORD,
# compiled files and bundled libraries included).
_DIST_SIZES = """
import importlib.metadata as md, json, os, stat
sizes = {}
for d in md.distributions():
    total = 0
    for f in d.files or []:
        try:
            st = os.lstat(d.locate_file(f))
        except OSError:
            continue
        if stat.S_ISREG(st.st_mode):
            total += st.st_size
    name = d.metadata["Name"]
    sizes[name] = sizes.get(name, 0) + total
print(json.dumps(sizes))
"""


def _dist_sizes(venv: Path) -> dict[str, int]:
    out = subprocess.run(
        [str(venv / "bin" / "python"), "-c", _DIST_SIZES], check=True, capture_output=True
    )
    return json.loads(out.stdout)


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def _source_copy(dest: Path) -> Path:
    """The files of the checkout that git tracks or would track, copied to ``dest`` (the
    checkout itself where git cannot list them)."""
    ls = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
    )
    if ls.returncode != 0:
        return ROOT
    shutil.rmtree(dest, ignore_errors=True)
    for rel in filter(None, ls.stdout.decode().split("\0")):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


def _empty_size_file(venv: Path) -> Path:
    return venv.parent / f"{venv.name}.empty-bytes"


def _build_venv(venv: Path, spec: str) -> None:
    """Create ``venv`` with an up-to-date pip, note its size, then ``pip install spec``;
    nothing where ``venv`` already exists (--keep)."""
    if (venv / "bin" / "python").exists():
        return
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q"]
    subprocess.run([*pip, "--upgrade", "pip"], check=True)
    empty = _du(venv)
    subprocess.run([*pip, spec], check=True)
    _empty_size_file(venv).write_text(str(empty))


def _time_cmd(cmd: list[str], runs: int, cwd: Path) -> list[float]:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=cwd, stdout=subprocess.DEVNULL)
        times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--keep", type=Path, help="build the light venv here and keep it")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()

    work = args.keep or Path(tempfile.mkdtemp(prefix="avalips-light-"))
    work.mkdir(parents=True, exist_ok=True)
    venv = work / "venv"
    video = work / "venv-video"
    src = work / "src"
    if not (venv / "bin" / "python").exists() or not (video / "bin" / "python").exists():
        src = _source_copy(src)
    _build_venv(venv, str(src))
    size = _du(venv)
    print(f"light venv size: {size / 1e6:.1f} MB (target < 150 MB)")
    sizes = _dist_sizes(venv)
    own = ", ".join(f"{n} {_mb(sizes[n])}" for n in ("pip", "setuptools") if n in sizes)
    noted = _empty_size_file(venv)
    if noted.exists():
        empty = int(noted.read_text())
        added = f"pip install . added {_mb(size - empty)}"
        print(f"light venv parts: empty venv {_mb(empty)} ({own or 'no pip'}), {added}")
    else:
        print(f"light venv parts: empty venv not measured (venv reused; {own or 'no pip'})")
    top = sorted(sizes.items(), key=lambda kv: -kv[1])[:6]
    print("largest distributions (light venv): " + ", ".join(f"{n} {_mb(b)}" for n, b in top))
    py = str(venv / "bin" / "python")
    for module in ("torch", "av"):
        absent = subprocess.run([py, "-c", f"import {module}"], capture_output=True).returncode
        print(f"{module} importable in light venv: {'no' if absent else 'YES (wrong)'}")
    # [video] in a second fresh venv (the light one stays as `pip install .` left it).
    _build_venv(video, f"{src}[video]")
    vsize = _du(video)
    av_size = _dist_sizes(video).get("av", 0)
    print(
        f"light venv + [video] size: {vsize / 1e6:.1f} MB"
        f" (a second venv, pip install '.[video]'; av {_mb(av_size)})"
    )
    full = ROOT / ".venv"
    if full.exists():
        print(f"full venv size: {_du(full) / 1e6:.1f} MB")

    out = work / "out"
    out.mkdir(exist_ok=True)
    results = {}
    # The full install runs the torch reference path; the light one the numpy engine.
    runs = (("light", venv / "bin" / "python", "numpy"), ("full", full / "bin" / "python", "torch"))
    for label, py, engine in runs:
        if not py.exists():
            continue
        cmd = [
            str(py),
            "-m",
            "avalips",
            "animate",
            str(JFK),
            "-o",
            str(out / f"{label}.json"),
            "--no-progress",
            "--engine",
            engine,
        ]
        _time_cmd(cmd, 1, work)  # warm the file cache
        times = _time_cmd(cmd, args.runs, work)
        results[label] = statistics.median(times)
        print(
            f"cold start + animate jfk.wav ({label}): {results[label]:.2f} s median of {args.runs}"
        )
    if len(results) == 2:
        print(
            f"cold start ratio full/light: {results['full'] / results['light']:.1f}x (target >= 3x)"
        )
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
