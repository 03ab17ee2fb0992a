"""User-facing errors: one line that names the input and the problem."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import os
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterator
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


def _same_file(a: Path, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):  # one is missing: the same file only by the same name
        return os.path.realpath(a) == os.path.realpath(b)


def output_target(path) -> Path:
    """Where writing ``path`` puts the bytes: a symlink is written through (its target gets
    the new file, the link stays), anything else is itself."""
    path = Path(path)
    return Path(os.path.realpath(path)) if path.is_symlink() else path


def check_output(path, *, inputs=()) -> Path:
    """``path`` as a Path when it can name an output file, checked before any work is done;
    AvalipsError naming it otherwise. Refused: a folder; a device, FIFO or socket (outputs
    are regular files only); a folder that does not exist or where no file can be made (a
    probe file is made there and removed); the same file as any of ``inputs`` (by any name:
    an export never writes over its input). A symlink is written through: its target is
    checked and returned."""
    path = Path(path)
    target = output_target(path)
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise AvalipsError(f"{path}: output folder {parent} does not exist")
    try:
        info = os.stat(target)
    except FileNotFoundError:
        info = None
    except OSError as exc:
        raise AvalipsError(f"{path}: cannot write ({exc.strerror})") from None
    if info is not None and stat.S_ISDIR(info.st_mode):
        raise AvalipsError(f"{path}: is a folder, expected an output file name")
    if info is not None and not stat.S_ISREG(info.st_mode):
        raise AvalipsError(
            f"{path}: not a regular file (a device, FIFO or socket); avalips writes only files"
        )
    for source in inputs:
        if source is not None and str(source) and _same_file(target, source):
            raise AvalipsError(f"{path}: is the input {source}; an output never replaces an input")
    try:
        fd, probe = tempfile.mkstemp(prefix=TEMP_PREFIX + "probe-", dir=parent)
    except OSError as exc:
        raise AvalipsError(f"{path}: cannot write ({exc.strerror})") from None
    os.close(fd)
    os.unlink(probe)
    return target


def write_error(path, exc: OSError) -> AvalipsError:
    """The one-line error for an output ``path`` that could not be written (raise it ``from
    None``): the OS's reason, not the temporary file's name."""
    return AvalipsError(f"{path}: cannot write ({exc.strerror or exc})")


def output_mode() -> int:
    """The permission bits of an ordinary new file under the current umask."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


# Temporary files are named ".<output name>.avalips-<pid>-<random>.tmp" beside the output:
# ours by the name, and whose by the pid, so a run can remove what a killed one left.
TEMP_PREFIX = ".avalips-"


def temp_beside(path) -> str:
    """A new empty temporary file beside the output ``path`` (its name), after removing the
    ones a killed avalips process (``kill -9``: no cleanup ran) left for the same output."""
    path = Path(path)
    remove_stale_temps(path)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}{TEMP_PREFIX[:-1]}-{os.getpid()}-", suffix=".tmp", dir=path.parent
    )
    os.close(fd)
    return tmp


def remove_stale_temps(path) -> list[Path]:
    """Remove the temporary files of ``path`` (:func:`temp_beside`'s names) whose process is
    gone; those of a live process are its own. Returns the removed."""
    path = Path(path)
    removed = []
    stem = f".{path.name}{TEMP_PREFIX[:-1]}-"
    try:
        names = os.listdir(path.parent if str(path.parent) else ".")
    except OSError:
        return removed
    for name in names:
        if not (name.startswith(stem) and name.endswith(".tmp")):
            continue
        pid = name[len(stem) :].split("-", 1)[0]
        if not pid.isdigit() or _alive(int(pid)):
            continue
        stale = path.parent / name
        try:
            if stat.S_ISREG(os.lstat(stale).st_mode):
                stale.unlink()
                removed.append(stale)
        except OSError:
            pass
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process: alive
        return True
    return True


@contextlib.contextmanager
def atomic_output(path) -> Iterator[str]:
    """The name of a new temporary file beside ``path`` for the caller to write (by any
    library that takes a file name: PyAV, PIL, soundfile); a clean exit renames it to
    ``path`` with an ordinary file's mode, so a reader sees the old file or the whole new
    one, never a part. Any failure removes it, and an OSError (the caller's or the rename's)
    becomes :func:`write_error` naming ``path``. A symlink is written through; a device,
    FIFO or socket is refused (:func:`check_output`)."""
    shown = path
    path = output_target(path)
    if path.exists() and not path.is_file():
        check_output(shown)  # raises the one line that says what it is
    try:
        tmp = temp_beside(path)
    except OSError as exc:
        raise write_error(shown, exc) from None
    try:
        yield tmp
        os.chmod(tmp, output_mode())  # mkstemp makes 0600; an output is an ordinary file
        os.replace(tmp, path)
    except OSError as exc:
        raise write_error(shown, exc) from None
    finally:
        Path(tmp).unlink(missing_ok=True)


def write_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_output`: the old file or the whole
    new one, nothing left behind on a failure, which is :func:`write_error` naming ``path``."""
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def write_folder_atomic(path, files: dict[str, bytes]) -> None:
    """Write the folder ``path`` holding ``files`` (``{name: bytes}``) as one: built beside it
    under a temporary name and renamed into place, replacing a folder there, so a reader sees
    the old folder or the whole new one; a failure leaves the old one as it was, nothing else
    behind, and is :func:`write_error` naming ``path``."""
    path = Path(path)
    if not path.parent.is_dir():
        raise AvalipsError(f"{path}: folder {path.parent} does not exist")
    stem = f".{path.name}{TEMP_PREFIX[:-1]}-{os.getpid()}-"
    try:
        tmp = Path(tempfile.mkdtemp(prefix=stem, suffix=".tmp", dir=path.parent))
    except OSError as exc:
        raise write_error(path, exc) from None
    old = None
    try:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=stem + "old-", suffix=".tmp", dir=path.parent))
            os.replace(path, old)  # onto the empty folder: a rename of the old one
        os.replace(tmp, path)
    except OSError as exc:
        if old is not None and not path.exists() and any(old.iterdir()):
            os.replace(old, path)  # the new one did not arrive: the old one back
        raise write_error(path, exc) from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def from_json_object(cls, d, what: str):
    """``cls(**d)``, a dataclass from a parsed JSON object, refusing anything but an object
    and any key ``cls`` has no field for, in one line naming ``what``."""
    if not isinstance(d, dict):
        raise AvalipsError(f"{what} must be a JSON object, not {type(d).__name__}")
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise AvalipsError(f"{what}: unknown key(s) {', '.join(unknown)}")
    return cls(**d)
