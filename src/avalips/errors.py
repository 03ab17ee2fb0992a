"""User-facing errors: one line that names the input and the problem."""

from __future__ import annotations

import importlib
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType

# The name on PyPI (the import name and the command stay ``avalips``): "avalips" there is
# an unrelated package, so every install hint names this one (tests/test_light_runtime.py checks).
DISTRIBUTION = "avalips-lipsync"


def install_hint(extra: str | None = None) -> str:
    """The command that installs avalips with ``extra``, e.g.
    ``pip install 'avalips-lipsync[video]'``."""
    if extra is None:
        return f"pip install {DISTRIBUTION}"
    return f"pip install '{DISTRIBUTION}[{extra}]'"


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
        mod = importlib.import_module(module)
    except ImportError as exc:
        reason = str(exc)
    else:
        if getattr(mod, "__file__", None) is not None:
            return mod
        # a folder of that name on the path (an implicit namespace package), not the package
        reason = f"'{module}' found only as the folder {list(mod.__path__)[0]}"
        del sys.modules[module]
    raise MissingExtraError(
        f"this needs the Python package '{module.split('.')[0]}': {install_hint(extra)} ({reason})"
    )


def check_output(path) -> Path:
    """``path`` as a Path when it can name a new output file: its folder exists and it is not
    itself a folder; AvalipsError naming it otherwise. Call before any work is done."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise AvalipsError(f"{path}: output folder {parent} does not exist")
    if path.is_dir():
        raise AvalipsError(f"{path}: is a folder, expected an output file name")
    return path


def write_error(path, exc: OSError) -> AvalipsError:
    """The one-line error for an output ``path`` that could not be written (raise it ``from
    None``): the OS's reason, not the temporary file's name."""
    return AvalipsError(f"{path}: cannot write ({exc.strerror or exc})")


def output_mode() -> int:
    """The permission bits of an ordinary new file under the current umask."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file beside it and a rename, so a reader
    sees the old file or the whole new one, never a part; a failure leaves nothing behind and
    is :func:`write_error` naming ``path``."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise write_error(path, exc) from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, output_mode())  # mkstemp makes 0600; an output is an ordinary file
        os.replace(tmp, path)
    except OSError as exc:
        raise write_error(path, exc) from None
    finally:
        Path(tmp).unlink(missing_ok=True)
