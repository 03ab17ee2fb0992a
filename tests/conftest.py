"""Shared fixtures: the real data in ../shared (never copied into the repo)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

# torch's optimisers import torch._dynamo, which imports triton when it is installed (the
# PyPI torch wheel pulls it in). triton carries its own LLVM, which segfaults when Mesa's
# llvmpipe (loaded by the renderer tests) already holds libLLVM in the same process.
# avalips never uses torch.compile, so the suite runs with triton hidden.
sys.modules.setdefault("triton", None)

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("AVALIPS_SHARED", ROOT.parent / "shared")).resolve()
SPEECH = SHARED / "data" / "speech"
GRID = SHARED / "data" / "grid"
ASSETS = SHARED / "assets"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.fail(f"shared data missing: {path} (set AVALIPS_SHARED)")
    return path


@pytest.fixture(scope="session")
def shared() -> Path:
    return _need(SHARED)


@pytest.fixture(scope="session")
def speech_dir() -> Path:
    return _need(SPEECH)


@pytest.fixture(scope="session")
def grid_dir() -> Path:
    return _need(GRID)


@pytest.fixture(scope="session")
def assets_dir() -> Path:
    return _need(ASSETS)
