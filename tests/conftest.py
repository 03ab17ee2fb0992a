"""Shared fixtures: the real data in ../shared (never copied into the repo)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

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
