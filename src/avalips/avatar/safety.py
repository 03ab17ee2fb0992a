"""Loading an avatar as a sandbox: what a file may make the loader read and allocate.

An avatar file is input from anyone (downloaded, shared, crafted). The loaders therefore:

- read only regular files: the avatar itself, and files it names (glTF buffer and image
  ``uri``\\ s, the OBJ folder's ``*.obj``) only inside the avatar's own folder: a relative
  name without ``..``, no absolute path, no scheme other than ``data:``, no link that leads
  out of the folder, no device, FIFO or socket. A refusal quotes only the name the file
  gave, never a fact about anything outside the folder (whether it exists, its size);
- check every declared size (file and JSON sizes, JSON nesting, accessor and sparse counts,
  buffer lengths, image dimensions) against the file and against :data:`MEMORY_BUDGET`
  before allocating for it: one avatar may make the loader hold at most that many bytes of
  file contents, parsed JSON and decoded arrays at once;
- fail with one :class:`~avalips.core.errors.AvalipsError` line naming the file and the fault.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from avalips.core.errors import AvalipsError

MEMORY_BUDGET = 512 * 1024 * 1024  # bytes one avatar may take while it loads
MAX_JSON_DEPTH = 64  # glTF nests about 6 deep; extras a little more
MAX_ITEMS = 100_000  # entries of one glTF array (nodes, accessors, ...)
MAX_IMAGE_SIDE = 16384  # pixels, either side of a texture
# A parsed JSON value costs Python about this much (a float object and its list slot; an
# int, a short string or a dict entry cost less), so the JSON text predicts the parse's size.
_JSON_VALUE_BYTES = 48
_OBJ_EXPANSION = 16  # Python's lists of floats while an OBJ file is parsed, per byte of text
_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
_NOT_BRACKETS = bytes(c for c in range(256) if c not in b"[]{}")


class Budget:
    """A running count of the bytes a load holds, refused past :data:`MEMORY_BUDGET`."""

    def __init__(self, source, limit: int | None = None) -> None:
        self.source = source
        self.limit = MEMORY_BUDGET if limit is None else limit
        self.used = 0

    def charge(self, nbytes: int, what: str) -> None:
        """Count ``nbytes`` that stay held; raise before they would pass the budget."""
        self.check(nbytes, what)
        self.used += int(nbytes)

    def check(self, nbytes: int, what: str) -> None:
        """Raise if ``nbytes`` more (held or passing) would pass the budget."""
        if nbytes < 0 or self.used + nbytes > self.limit:
            raise AvalipsError(
                f"{self.source}: {what} needs {_mib(nbytes)}, over the avatar memory budget "
                f"({_mib(self.limit)}, {_mib(self.used)} in use)"
            )

    def release(self, nbytes: int) -> None:
        self.used = max(0, self.used - int(nbytes))


def _mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB"


def read_regular(
    path: Path,
    budget: Budget,
    what: str | None = None,
    size: int | None = None,
    limit: int | None = None,
) -> bytes:
    """The bytes of the regular file ``path`` (its first ``size`` bytes when given), charged
    to ``budget`` before they are read; a file of more than ``limit`` bytes is refused.
    Devices, FIFOs, sockets and folders are refused without reading (the open does not wait
    on a FIFO)."""
    what = what or str(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise AvalipsError(f"{what}: cannot read ({exc.strerror})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise AvalipsError(f"{what}: not a regular file")
        if limit is not None and info.st_size > limit:
            raise AvalipsError(f"{what}: {info.st_size} bytes (at most {limit})")
        want = info.st_size if size is None else size
        if want > info.st_size:
            raise AvalipsError(f"{what}: declares {want} bytes but holds {info.st_size}")
        budget.charge(want, what)
        with os.fdopen(fd, "rb", closefd=True) as f:
            fd = -1
            data = f.read(want)
    except OSError as exc:
        raise AvalipsError(f"{what}: cannot read ({exc.strerror})") from None
    finally:
        if fd >= 0:
            os.close(fd)
    if len(data) < want:  # shrank while being read
        raise AvalipsError(f"{what}: declares {want} bytes but holds {len(data)}")
    return data


def inside(folder: Path, uri: str, what: str) -> Path:
    """The file a relative ``uri`` names inside ``folder``; AvalipsError quoting only the uri
    for anything that could reach outside it (absolute, ``..``, a scheme, a link out)."""
    if not isinstance(uri, str) or not uri:
        raise AvalipsError(f"{what}: uri must be a non-empty string")
    name = unquote(uri)
    parts = name.replace("\\", "/").split("/")
    if (
        "\0" in name
        or _SCHEME.match(uri)
        or name.startswith(("/", "\\"))
        or ".." in parts
        or len(name) > 4096
    ):
        raise AvalipsError(
            f"{what}: uri {uri[:200]!r} is not a file inside the avatar's folder "
            "(only relative names without '..', or data: URIs)"
        )
    root = folder.resolve()
    target = _resolve(root / name)
    if target is None or (target != root and root not in target.parents):
        raise AvalipsError(f"{what}: uri {uri[:200]!r} leads out of the avatar's folder (a link)")
    return target


def file_inside(folder: Path, path: Path) -> bool:
    """Whether ``path`` (a link followed) is in ``folder``: OBJ shapes and landmark files."""
    target = _resolve(path)
    return target is not None and folder.resolve() in target.parents


def _resolve(path: Path) -> Path | None:
    """``path`` with every link followed; None for a link loop (nothing to read there)."""
    try:
        return path.resolve()
    except (RuntimeError, OSError):  # RuntimeError: Python < 3.13's "Symlink loop"
        return None


def check_json(text: bytes, budget: Budget, what: str) -> None:
    """Refuse JSON text nested deeper than :data:`MAX_JSON_DEPTH` or whose parse would pass
    the budget, before it is parsed (Python's parser recurses once per level); charge the
    parse's estimated size, held while the document is in use."""
    budget.check(len(text), what + " JSON")
    bare = _STRING.sub(b'""', text)  # brackets and commas inside strings do not nest
    n_strings = text.count(b'"') // 2
    brackets = np.frombuffer(bare.translate(None, _NOT_BRACKETS), np.uint8)
    opens = (brackets == ord("[")) | (brackets == ord("{"))
    depth = int(np.cumsum(np.where(opens, 1, -1)).max(initial=0))
    if depth > MAX_JSON_DEPTH:
        raise AvalipsError(f"{what}: JSON nested {depth} deep (at most {MAX_JSON_DEPTH})")
    values = bare.count(b",") + int(np.count_nonzero(opens)) + 1
    budget.charge(_JSON_VALUE_BYTES * values + 2 * (len(text) - len(bare)) + 64 * n_strings, what)


def charge_obj_text(nbytes: int, budget: Budget, what: str) -> None:
    """An OBJ file's parse holds ~16 bytes per byte of text for a moment: refuse a larger one."""
    budget.check(_OBJ_EXPANSION * nbytes, what)


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header; None when the bytes are neither."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] != b"\xff\xd8":
        return None
    pos = 2
    while pos + 9 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
            h = int.from_bytes(data[pos + 5 : pos + 7], "big")
            w = int.from_bytes(data[pos + 7 : pos + 9], "big")
            return w, h
        if length < 2:
            return None
        pos += 2 + length
    return None
