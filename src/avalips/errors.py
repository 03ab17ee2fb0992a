"""User-facing errors: one line that names the input and the problem."""

from __future__ import annotations

import importlib
import sys
from types import ModuleType


class AvalipsError(Exception):
    """An error the user caused (bad file, bad parameter); the CLI prints it as one line."""


class MissingExtraError(AvalipsError):
    """An optional dependency is not installed."""


def require(module: str, extra: str) -> ModuleType:
    """Import ``module`` or raise a one-line error naming the extra that provides it."""
    if module == "torch":
        # torch imports triton (pulled in by the PyPI wheel) when its optimisers or exporter
        # load torch._dynamo; triton's bundled LLVM segfaults next to Mesa's llvmpipe (the
        # renderer) in one process. avalips never uses torch.compile: keep triton out.
        sys.modules.setdefault("triton", None)
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtraError(
            f"this needs the Python package '{module.split('.')[0]}':"
            f" pip install 'avalips[{extra}]' ({exc})"
        ) from None
