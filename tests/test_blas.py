"""avalips runs numpy's OpenBLAS on one thread whichever was imported first (core/blas.py),
and leaves a user's own OPENBLAS_NUM_THREADS alone."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from avalips.core import blas

REPORT = "from avalips.core import blas; print(blas.threads())"


def _threads(code: str, user_setting: str | None) -> int:
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if user_setting is not None:
        env["OPENBLAS_NUM_THREADS"] = user_setting
    out = subprocess.run(
        [sys.executable, "-c", f"{code}; {REPORT}"], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    return int(out.stdout.strip())


pytestmark = pytest.mark.skipif(
    blas.threads() is None or (os.cpu_count() or 1) < 2,
    reason="numpy is not on a bundled OpenBLAS, or one core: nothing to limit",
)


def test_a_user_setting_is_what_openblas_runs():
    # the reference: OpenBLAS reports the user's count, so a count other than 1 is seen
    assert _threads("import numpy; import avalips", "2") == 2


@pytest.mark.parametrize("order", ["import numpy; import avalips", "import avalips; import numpy"])
def test_one_thread_whichever_module_came_first(order):
    assert _threads(order, None) == 1
