"""One BLAS thread for avalips's process, whichever module it imported first.

avalips's matrix products are small (a frame, a 4097 x 52 filterbank, a 4-second piece
through a convolution): OpenBLAS's threads gain nothing on them and, on a machine whose
cores are busy, each product waits for a thread that is not running. Measured on a 2-core
machine with both cores busy (two training processes), ``animate`` of 60 s took 3.36 s with
OpenBLAS's 2 threads against 0.24 s with one.

``import avalips`` sets ``OPENBLAS_NUM_THREADS=1`` for a numpy loaded after it. Most programs
import numpy first, and then the variable comes too late: :func:`limit` asks the OpenBLAS
that numpy loaded for one thread instead. Either way a user's own ``OPENBLAS_NUM_THREADS``
wins. A numpy on another BLAS (MKL, Accelerate) is left alone.
"""

from __future__ import annotations

import ctypes
import glob
import os

_SETTERS = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads",
)  # numpy >= 2 wheels (ILP64, LP64), older ones
_GETTERS = (
    "scipy_openblas_get_num_threads64_",
    "scipy_openblas_get_num_threads",
    "openblas_get_num_threads",
)


def _library():
    """numpy's bundled OpenBLAS (its wheels carry it beside the package), or None."""
    import numpy as np

    if not getattr(np, "__file__", None):
        return None
    here = os.path.dirname(np.__file__)
    for pattern in (here + ".libs/*openblas*", os.path.join(here, ".dylibs", "*openblas*")):
        for path in sorted(glob.glob(pattern)):
            try:
                return ctypes.CDLL(path)  # already loaded by numpy: the same library
            except OSError:
                continue
    return None


def _symbol(lib, names):
    for name in names:
        fn = getattr(lib, name, None)
        if fn is not None:
            return fn
    return None


def threads() -> int | None:
    """The number of threads numpy's OpenBLAS runs (None: not found)."""
    lib = _library()
    fn = _symbol(lib, _GETTERS) if lib is not None else None
    return int(fn()) if fn is not None else None


def limit(user_setting: str | None) -> bool:
    """One OpenBLAS thread for a numpy already loaded, unless ``user_setting`` (the
    ``OPENBLAS_NUM_THREADS`` the user had set, None: none) → whether it was set here."""
    if user_setting is not None:
        return False
    lib = _library()
    fn = _symbol(lib, _SETTERS) if lib is not None else None
    if fn is None:
        return False
    fn(ctypes.c_int(1))  # both widths take a C int: the ILP64 builds too
    return True
