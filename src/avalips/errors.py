"""User-facing errors: one line that names the input and the problem."""

from __future__ import annotations

import importlib
from types import ModuleType


class AvalipsError(Exception):
    """An error the user caused (bad file, bad parameter); the CLI prints it as one line."""


class MissingExtraError(AvalipsError):
    """An optional dependency is not installed."""


def require(module: str, extra: str) -> ModuleType:
    """Import ``module`` or raise a one-line error naming the extra that provides it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtraError(
            f"this needs the Python package '{module.split('.')[0]}': pip install 'avalips[{extra}]'"
            f" ({exc})"
        ) from None
