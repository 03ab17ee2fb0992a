"""avalips: animate any blendshape avatar from speech.

>>> import avalips
>>> anim = avalips.animate("speech.wav")   # default model and avatar
>>> anim.save("out.json")
"""

from __future__ import annotations

import os

# avalips's matrix products are small (a frame, a 4097x52 filterbank): BLAS threads only
# add contention, and on a loaded 2-core machine they made feature extraction 10x slower.
# Set before numpy loads; a user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from avalips.core.errors import AvalipsError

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
