"""Light runtime (issue 10): installed size, cold start and speed without torch.

Builds a fresh venv with `pip install .` (no extras) under a temporary folder, prints its
size, checks that torch is absent there, then times `avalips animate` on jfk.wav in the light
venv and in the full one (the repo's .venv), side by side.

    .venv/bin/python bench/bench_light.py [--keep DIR]
"""

from __future__ import annotations

import argparse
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
    venv = work / "venv"
    if not (venv / "bin" / "python").exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "--upgrade", "pip"], check=True)
        subprocess.run([str(venv / "bin" / "pip"), "install", "-q", str(ROOT)], check=True)
    size = _du(venv)
    print(f"light venv size: {size / 1e6:.1f} MB (target < 150 MB)")
    no_torch = (
        subprocess.run(
            [str(venv / "bin" / "python"), "-c", "import torch"], capture_output=True
        ).returncode
        != 0
    )
    print(f"torch importable in light venv: {'no' if no_torch else 'YES (wrong)'}")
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
