"""avalips: animate any blendshape avatar from speech.

>>> import avalips
>>> anim = avalips.animate("speech.wav")   # default model and avatar
>>> anim.save("out.json")
"""

from __future__ import annotations

import os
import sys

# avalips's matrix products are small (a frame, a 4097x52 filterbank): BLAS threads only
# add contention, and on a loaded 2-core machine they made feature extraction 10x slower
# and animate 14x (core/blas.py). Set before numpy loads; where the program loaded numpy
# first, its OpenBLAS is asked directly. A user's own setting wins.
_USER_BLAS_THREADS = os.environ.get("OPENBLAS_NUM_THREADS")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
if "numpy" in sys.modules:
    from avalips.core import blas as _blas

    _blas.limit(_USER_BLAS_THREADS)

from avalips.core.errors import AvalipsError  # noqa: E402  (after the BLAS setting)

__version__ = "0.1.0"
__all__ = ["AvalipsError", "animate", "Streamer", "Animation", "__version__"]


def __getattr__(name: str):
    # The inference stack is imported on first use so `import avalips` stays light.
    if name == "Animation":
        from avalips.runtime.animation import Animation

        return Animation
    if name in ("animate", "Streamer", "BatchedStreamer"):
        from avalips.runtime import inference

        return getattr(inference, name)
    raise AttributeError(f"module 'avalips' has no attribute {name!r}")
