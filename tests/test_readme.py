"""The README's code blocks run as written.

Every fenced ``bash`` and ``python`` block of README.md runs, unchanged, in a fresh folder
(the checkout's ``.venv`` linked there, so ``.venv/bin/avalips`` means what it says), except
the blocks that would change this machine or recurse: installs (``pip install``), the
machine set-up (``tools/setup.sh``, apt) and the test suite itself (``pytest``).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# why a block is not run here, by what it contains
NOT_RUN = {
    "pip install": "installs packages",
    "tools/setup.sh": "installs system packages and the venv",
    "pytest": "is the test suite itself",
}


def _blocks() -> list[tuple[str, str]]:
    """(language, code) of every fenced block of the README, in order."""
    text = (ROOT / "README.md").read_text()
    return re.findall(r"^```(\w+)\n(.*?)^```$", text, flags=re.S | re.M)


def _runnable() -> list[tuple[str, str]]:
    return [(lang, code) for lang, code in _blocks() if not any(k in code for k in NOT_RUN)]


def test_the_readme_has_the_blocks_this_test_expects():
    blocks = _blocks()
    assert {lang for lang, _ in blocks} == {"bash", "python"}
    skipped = [c for _, c in blocks if any(k in c for k in NOT_RUN)]
    assert len(skipped) == 3  # install, setup, test suite: the rest all run
    assert [lang for lang, _ in _runnable()] == ["bash", "python"]


@pytest.fixture()
def folder(tmp_path):
    """An empty folder where ``.venv`` is this interpreter's environment."""
    venv = Path(sys.prefix)
    if not (venv / "bin" / "avalips").exists():
        pytest.skip(f"{venv}: no avalips command here; run: pip install -e . (tools/setup.sh)")
    (tmp_path / ".venv").symlink_to(venv)
    return tmp_path


def test_the_main_job_block_runs_and_writes_outside_the_checkout(folder):
    (code,) = [c for lang, c in _runnable() if lang == "bash"]
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", code], cwd=folder,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr
    anim = json.loads((folder / "out" / "speech.json").read_text())
    assert anim["format"] == "avalips.animation" and anim["model"]["name"] == "default"
    assert len(anim["weights"]) == 275  # the bundled 11 s clip at 25 fps
    # the block's output is where .gitignore keeps it out of git in a checkout
    ignored = subprocess.run(["git", "check-ignore", "-q", "out/speech.json"], cwd=ROOT)
    assert ignored.returncode == 0


def test_the_python_block_runs_as_written(folder):
    """The API snippet: offline, then the same clip streamed in 20 ms chunks; with
    flush()'s frames the stream has every frame the offline pass has."""
    (code,) = [c for lang, c in _runnable() if lang == "python"]
    done = subprocess.run([sys.executable, "-c", code], cwd=folder, capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr
    first, last = done.stdout.strip().splitlines()
    assert first.startswith("(275, 15) ['viseme_sil', 'viseme_PP'] 25")
    streamed, offline = map(int, last.split())
    assert streamed == offline == 275
    assert json.loads((folder / "out" / "speech.json").read_text())["fps"] == 25


def test_ci_runs_the_readmes_test_command():
    """.ci/run's last line is the README's test command (the two must stay identical)."""
    (suite,) = [c for _, c in _blocks() if "pytest" in c]
    command = [line for line in suite.splitlines() if line and not line.startswith("#")]
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    assert command == [ci[-1]]
